//! The service's one error type, [`ServiceError`], mapped once to gRPC codes (`grpc.rs`) and once to HTTP
//! statuses (`http.rs`), and the bounded quoting of client text in its messages.

/// Why a request failed; mapped once to gRPC codes (`grpc.rs`) and once to HTTP statuses (`http.rs`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed or over a limit; nothing was done.
    #[error("invalid {field}: {reason}")]
    InvalidArgument {
        /// The field at fault, e.g. `snapshot.edges[3]`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A named thing does not exist.
    #[error("{0}")]
    NotFound(String),
    /// A thing with that name exists already.
    #[error("{0}")]
    AlreadyExists(String),
    /// A shared budget (worker slots, stored jobs, memory) is spent for now; retry later.
    #[error("{0}")]
    ResourceExhausted(String),
    /// The request body or message is larger than the server accepts.
    #[error("{0}")]
    TooLarge(String),
    /// A REST body that is not declared as JSON.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// Authentication is required or failed.
    #[error("{0}")]
    Unauthenticated(String),
    /// The request's deadline passed before the answer was ready; the work was abandoned.
    #[error("{0}")]
    DeadlineExceeded(String),
    /// The server is shutting down.
    #[error("{0}")]
    Unavailable(String),
    /// The server failed.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    /// An invalid-argument error; both parts are cut to a bounded length, since either may carry
    /// client text.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument { field: bounded(&field.into(), 128), reason: bounded(&reason.into(), 512) }
    }
}

/// `text` cut to at most `max` bytes (at a character boundary) with an ellipsis: error messages quote
/// client input, and a 1 MB model name must not come back in full.
pub fn bounded(text: &str, max: usize) -> String {
    if text.len() <= max {
        return text.to_string();
    }
    let mut end = max;
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}... ({} bytes)", &text[..end], text.len())
}

/// A client-given name as error messages quote it: at most 64 bytes.
pub fn quoted(name: &str) -> String {
    bounded(name, 64)
}

/// Checks a client-chosen name (a mission id, a job's request id): 1 to 64 ASCII letters, digits and
/// `punctuation` (not empty); the error names `field` and what is allowed.
pub fn check_name(field: &str, text: &str, punctuation: &[char]) -> Result<(), ServiceError> {
    let ok = !text.is_empty()
        && text.len() <= 64
        && text.chars().all(|c| c.is_ascii_alphanumeric() || punctuation.contains(&c));
    if ok {
        return Ok(());
    }
    let marks: Vec<String> = punctuation.iter().map(|c| format!("'{c}'")).collect();
    let allowed = match marks.split_last() {
        Some((last, [])) => last.clone(),
        Some((last, rest)) => format!("{} and {last}", rest.join(", ")),
        None => String::new(),
    };
    Err(ServiceError::invalid(field, format!("1 to 64 characters: letters, digits, {allowed}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_checked_and_the_error_says_what_is_allowed() {
        assert!(check_name("id", "site-a_1", &['-', '_']).is_ok());
        for bad in ["", "a b", "é", &"x".repeat(65)] {
            assert!(check_name("id", bad, &['-', '_']).is_err(), "{bad:?}");
        }
        assert!(check_name("id", "a.b", &['-', '_']).is_err());
        assert!(check_name("request_id", "a.b:c", &['-', '_', '.', ':']).is_ok());
        let message = |p: &[char]| match check_name("f", "?", p) {
            Err(ServiceError::InvalidArgument { field, reason }) => (field, reason),
            other => panic!("{other:?}"),
        };
        assert_eq!(
            message(&['-', '_']),
            ("f".into(), "1 to 64 characters: letters, digits, '-' and '_'".into())
        );
        assert_eq!(
            message(&['-', '_', '.', ':']).1,
            "1 to 64 characters: letters, digits, '-', '_', '.' and ':'"
        );
    }
}
