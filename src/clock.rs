//! Wall-clock budgets for the planner: a deadline plus an optional cancellation token, as a [`Quota`].
//!
//! The planner itself never reads the clock (it stays deterministic and testable); callers that need
//! time limits (the CLI, the service) hand it one of these.

use std::time::{Duration, Instant};

use crate::routing::{CancelToken, Quota, StopReason};

/// Stops a solve when `limit` has passed since creation or when the token fires.
#[derive(Debug, Clone)]
pub struct Deadline {
    start: Instant,
    limit: Option<Duration>,
    cancel: Option<CancelToken>,
}

impl Deadline {
    /// A deadline `limit` from now (None = no time limit).
    pub fn new(limit: Option<Duration>) -> Self {
        Self { start: Instant::now(), limit, cancel: None }
    }

    /// The same deadline, also stopped by `token`.
    pub fn with_cancel(mut self, token: CancelToken) -> Self {
        self.cancel = Some(token);
        self
    }

    /// Time since the deadline was created.
    pub fn elapsed(&self) -> Duration {
        self.start.elapsed()
    }
}

impl Quota for Deadline {
    fn stop_reason(&self) -> Option<StopReason> {
        if self.cancel.as_ref().is_some_and(CancelToken::is_cancelled) {
            return Some(StopReason::Cancelled);
        }
        match self.limit {
            Some(limit) if self.start.elapsed() >= limit => Some(StopReason::TimeLimit),
            _ => None,
        }
    }
}
