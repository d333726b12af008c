//! The error type of the domain core: malformed inputs and impossible requests, never I/O.

/// Result alias for the domain core.
pub type Result<T> = std::result::Result<T, CoreError>;

/// Everything the domain core can reject. Each variant names where the problem is and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CoreError {
    /// A map or scenario file could not be read as its format.
    #[error("{file}: {location}: {reason}")]
    Format {
        /// The file (or other source label) being read.
        file: String,
        /// Where in the file: a line, a field, a header key.
        location: String,
        /// What is wrong there.
        reason: String,
    },
    /// A graph, snapshot or scenario value is inconsistent.
    #[error("invalid {field}: {reason}")]
    Invalid {
        /// The field or value at fault, e.g. `edges[3]` or `robots[1].waypoint`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A random construction (sub-map window, start set) could not be satisfied.
    #[error("sampling failed: {0}")]
    Sampling(String),
}

impl CoreError {
    /// Shorthand for [`CoreError::Format`].
    pub fn format(file: &str, location: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Format { file: file.to_string(), location: location.into(), reason: reason.into() }
    }

    /// Shorthand for [`CoreError::Invalid`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid { field: field.into(), reason: reason.into() }
    }

    /// Re-labels an [`CoreError::Invalid`] as a format error in `file` (validation of a parsed file).
    pub fn in_file(self, file: &str, location_prefix: &str) -> Self {
        match self {
            Self::Invalid { field, reason } => {
                let location =
                    if location_prefix.is_empty() { field } else { format!("{location_prefix}: {field}") };
                Self::Format { file: file.to_string(), location, reason }
            }
            Self::Format { .. } | Self::Sampling(_) => self,
        }
    }
}
