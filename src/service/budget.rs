//! Memory budgets: a byte count shared by every holder of one kind of allocation (plan solves, stored
//! missions, requests being decoded or waiting for a worker). A holder reserves its estimate before it
//! allocates and gives it back when dropped, so the total stays under the budget whatever clients send.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

/// One budget of bytes.
#[derive(Debug)]
pub struct MemoryBudget {
    name: &'static str,
    limit: usize,
    used: AtomicUsize,
}

/// Bytes held from a budget until dropped.
#[derive(Debug)]
pub struct Reservation {
    budget: Arc<MemoryBudget>,
    bytes: usize,
}

/// Why a reservation was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// The request alone needs more than the whole budget: it can never be served.
    OverLimit,
    /// Other holders have the rest; it may fit later.
    Busy,
}

impl MemoryBudget {
    /// A budget of `limit` bytes; `name` is the setting that sets it, for error messages.
    pub fn new(name: &'static str, limit: usize) -> Arc<Self> {
        Arc::new(Self { name, limit, used: AtomicUsize::new(0) })
    }

    /// The setting's name, e.g. `max_plan_memory`.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// The budget in bytes.
    pub fn limit(&self) -> usize {
        self.limit
    }

    /// Bytes held now.
    pub fn used(&self) -> usize {
        self.used.load(Ordering::Relaxed)
    }

    fn take(&self, bytes: usize) -> Result<(), Refusal> {
        if bytes > self.limit {
            return Err(Refusal::OverLimit);
        }
        let mut used = self.used.load(Ordering::Relaxed);
        loop {
            let next = used.checked_add(bytes).filter(|&n| n <= self.limit).ok_or(Refusal::Busy)?;
            match self.used.compare_exchange_weak(used, next, Ordering::AcqRel, Ordering::Relaxed) {
                Ok(_) => return Ok(()),
                Err(now) => used = now,
            }
        }
    }

    /// Holds `bytes` until the reservation is dropped, if they fit now.
    pub fn try_reserve(self: &Arc<Self>, bytes: usize) -> Result<Reservation, Refusal> {
        self.take(bytes)?;
        Ok(Reservation { budget: self.clone(), bytes })
    }
}

impl Reservation {
    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// A reservation of nothing from the same budget, to swap in where one is moved out.
    pub fn empty(&self) -> Reservation {
        Reservation { budget: self.budget.clone(), bytes: 0 }
    }

    /// Holds `more` bytes as well, if they fit now; on refusal nothing changes.
    pub fn grow(&mut self, more: usize) -> Result<(), Refusal> {
        self.budget.take(more)?;
        self.bytes += more;
        Ok(())
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.budget.used.fetch_sub(self.bytes, Ordering::AcqRel);
    }
}

/// `bytes` in MiB for messages, rounded up.
pub fn mib(bytes: usize) -> usize {
    bytes.div_ceil(1 << 20)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reservations_add_up_and_free_on_drop() {
        let budget = MemoryBudget::new("max_test_memory", 100);
        let a = budget.try_reserve(60).unwrap();
        assert_eq!(budget.try_reserve(50).unwrap_err(), Refusal::Busy);
        assert_eq!(budget.try_reserve(101).unwrap_err(), Refusal::OverLimit);
        let mut b = budget.try_reserve(40).unwrap();
        assert_eq!(b.grow(1).unwrap_err(), Refusal::Busy);
        assert_eq!(budget.used(), 100);
        drop(a);
        b.grow(30).unwrap();
        assert_eq!((b.bytes(), budget.used()), (70, 70));
        drop(b);
        assert_eq!(budget.used(), 0);
    }
}
