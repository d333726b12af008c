//! The expert planner: team routing plans that maximise the interest waypoints the walks pass through.
//!
//! # Model
//! Each robot gets a walk of at most `horizon` moves. The solver works on *stops*: every interest waypoint is
//! a stop of at most one route, and a route's length is the sum of hop distances between its consecutive
//! stops, starting at the robot's waypoint. An interest waypoint that a walk merely passes through costs
//! nothing to add as a stop (it lies on a shortest path), so the search finds those itself. Routes are
//! expanded into walks by choosing, among the shortest paths between stops, the one that passes the most
//! still-uncovered interest waypoints; leftover moves are spent walking to the nearest uncovered ones.
//!
//! # Search
//! Cheapest-insertion construction, then ruin and recreate: remove strings of stops from routes near a random
//! waypoint, reinsert the removed and nearby unrouted waypoints at their cheapest feasible positions (only
//! next to their nearest neighbours), and accept by simulated annealing on (stops, total length).
//!
//! # Budgets and determinism
//! No clock is read here: a [`Quota`] says when to stop (time limit, cancellation) and is polled between
//! small units of work, including during construction, so the best plan so far is returned quickly. With the
//! same seed, thread count and iteration budget the plan is the same; a time limit that stops the search
//! early makes the plan depend on how far it got.

mod instance;
mod search;
mod walks;

pub mod controllers;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

pub use controllers::{OpenLoopExpert, QuotaFactory, RecedingHorizonExpert};

use crate::core::rng::derive_seed;
use crate::core::snapshot::{Snapshot, WaypointId};

/// Result alias for the planner.
pub type Result<T> = std::result::Result<T, RoutingError>;

/// Why no plan could be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RoutingError {
    /// The request cannot be planned.
    #[error("invalid {field}: {reason}")]
    InvalidInput {
        /// The field at fault.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

/// Why a solve stopped before its iteration budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// The time limit fired.
    TimeLimit,
    /// The caller cancelled.
    Cancelled,
}

/// When to stop. Implementations read clocks or flags; the planner only polls.
pub trait Quota: Sync {
    /// `Some` once the solve must stop.
    fn stop_reason(&self) -> Option<StopReason>;
}

/// No limit besides the iteration budget.
#[derive(Debug, Clone, Copy, Default)]
pub struct Unlimited;

impl Quota for Unlimited {
    fn stop_reason(&self) -> Option<StopReason> {
        None
    }
}

/// A cancellation flag that can be shared with another thread or task.
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    /// A token that has not fired.
    pub fn new() -> Self {
        Self::default()
    }

    /// Fires the token.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// True once fired.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

impl Quota for CancelToken {
    fn stop_reason(&self) -> Option<StopReason> {
        self.is_cancelled().then_some(StopReason::Cancelled)
    }
}

/// Parallel searches one solve runs at most.
pub const MAX_SEARCHES: usize = 8;

/// How the solver runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SolverOptions {
    /// Seed of the search.
    pub seed: u64,
    /// Independent searches run in parallel (different derived seeds); the best plan wins. More than
    /// [`MAX_SEARCHES`] run as that many.
    pub threads: usize,
    /// Ruin-and-recreate iterations per search; `None` scales with the instance.
    pub max_iterations: Option<u64>,
    /// Keep searching after the iterations: another annealing cycle of as many iterations, reheated
    /// from the best plan, and so on until the quota stops the search (for callers that asked for a time
    /// rather than a budget).
    pub until_stopped: bool,
}

impl Default for SolverOptions {
    fn default() -> Self {
        Self { seed: 0, threads: 1, max_iterations: None, until_stopped: false }
    }
}

/// How a solve ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolveStatus {
    /// The iteration budget was used up.
    Completed,
    /// The time limit fired; the plan is the best found by then.
    TimeLimit,
    /// The caller cancelled; the plan is the best found by then.
    Cancelled,
}

/// Progress of a running solve, reported whenever the best plan improves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Interest waypoints routed as stops in the best plan so far (the walks may cover more).
    pub best_stops: usize,
    /// Iterations done by the reporting search.
    pub iterations: u64,
    /// Index of the reporting search (thread).
    pub search: usize,
}

/// A team plan.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plan {
    /// One walk per robot in snapshot order, as waypoint ids; `walks[i][0]` is robot i's waypoint and each
    /// later entry is a neighbour of the one before (at most `horizon` moves).
    pub walks: Vec<Vec<WaypointId>>,
    /// Distinct interest waypoints the walks pass through, start waypoints included.
    pub covered: usize,
    /// `min(interest waypoints, robots x horizon + robots on interest waypoints)`.
    pub upper_bound: usize,
    /// How the solve ended.
    pub status: SolveStatus,
    /// Iterations summed over the searches.
    pub iterations: u64,
}

/// Bytes a solve of `snapshot` needs at its peak, estimated before anything is allocated: the hop
/// distances from every key (robot starts and interest waypoints) to every waypoint and to every other
/// key (two bytes each), the nearest-key lists, and per-waypoint work arrays. Callers with a memory budget
/// check this first; it grows as keys x waypoints, so a large all-interest grid is refused up front.
pub fn memory_estimate(snapshot: &Snapshot) -> usize {
    let n = snapshot.len();
    let on_interest = snapshot.robot_waypoints().iter().filter(|&&w| snapshot.is_interest(w)).count();
    let interest = snapshot.interest_flags().iter().filter(|&&f| f).count();
    let keys = snapshot.num_robots() + interest - on_interest;
    let tables = keys.saturating_mul(n).saturating_add(keys.saturating_mul(keys)).saturating_mul(2);
    let near = keys.saturating_mul(instance::NEAR * 4 + 64);
    // The BFS queue, walk expansion and search state, a few words per waypoint and key.
    let work = n.saturating_mul(32).saturating_add(keys.saturating_mul(64));
    // A plan by time: a 2-byte cost per neighbour entry and a Dijkstra heap of up to one 8-byte entry per
    // entry (counted for every plan: it is small beside the tables).
    let timed = snapshot.graph().num_edges().saturating_mul(2 * (2 + 8));
    tables.saturating_add(near).saturating_add(work).saturating_add(timed)
}

/// Plans walks of at most `horizon` moves for every robot of `snapshot`.
///
/// A snapshot without interest waypoints gives walks that stay put (status completed). `progress` is called
/// from the solver threads whenever a search improves its best plan.
pub fn solve(
    snapshot: &Snapshot,
    horizon: u32,
    options: &SolverOptions,
    quota: &dyn Quota,
    progress: &(dyn Fn(&Progress) + Sync),
) -> Result<Plan> {
    if horizon == 0 {
        return Err(RoutingError::InvalidInput {
            field: "horizon".into(),
            reason: "must be at least 1 move".into(),
        });
    }
    if horizon > u32::from(instance::MAX_HORIZON) {
        return Err(RoutingError::InvalidInput {
            field: "horizon".into(),
            reason: format!("at most {} moves", instance::MAX_HORIZON),
        });
    }
    solve_in(snapshot, horizon as u16, None, horizon as usize, options, quota, progress)
}

/// A plan's budget in time rather than moves: every robot moves at `speed` along edges as long as their
/// lengths (metric edges, or the distances between their waypoints), for `seconds`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeBudget {
    /// The mission's duration in seconds.
    pub seconds: f64,
    /// Every robot's speed, metres per second.
    pub speed: f64,
}

/// At most this many time units in a plan by time.
pub const TIME_UNITS: u16 = instance::MAX_HORIZON;

/// [`solve`] by time: each robot's walk takes at most `budget.seconds` at `budget.speed` along the
/// edges' lengths. Time is counted in units of a whole fraction of the quickest edge's crossing, as fine
/// as [`TIME_UNITS`] units in the duration allow, and every edge costs the units its crossing takes,
/// rounded up, so the walks always fit. On edges of one length that is exact (as many moves as fit in
/// the duration); otherwise the rounding can only make a plan shorter than the duration allows, by less
/// than a unit per edge.
pub fn solve_timed(
    snapshot: &Snapshot,
    budget: TimeBudget,
    options: &SolverOptions,
    quota: &dyn Quota,
    progress: &(dyn Fn(&Progress) + Sync),
) -> Result<Plan> {
    for (field, value) in [("duration_s", budget.seconds), ("speed", budget.speed)] {
        if !(value.is_finite() && value > 0.0) {
            return Err(RoutingError::InvalidInput {
                field: field.into(),
                reason: format!("must be finite and positive, got {value}"),
            });
        }
    }
    let graph = snapshot.graph();
    let quickest =
        graph.edges().map(|(a, b)| graph.edge_length(a, b)).fold(f64::INFINITY, f64::min) / budget.speed;
    if !quickest.is_finite() {
        // No edges: nobody can move.
        return solve(snapshot, 1, options, quota, progress);
    }
    let per_quickest = (f64::from(TIME_UNITS) * quickest / budget.seconds).floor().max(1.0);
    let unit = quickest / per_quickest;
    let horizon = (budget.seconds / unit + 1e-9).floor().min(f64::from(TIME_UNITS)) as u16;
    let mut costs = Vec::with_capacity(graph.num_edges() * 2);
    for u in 0..graph.len() as u32 {
        for &w in graph.neighbours(u) {
            let units = (graph.edge_length(u, w) / budget.speed / unit - 1e-9).ceil();
            costs.push(units.clamp(1.0, f64::from(u16::MAX - 1)) as u16);
        }
    }
    let most_moves = usize::from(horizon) / per_quickest as usize;
    solve_in(snapshot, horizon, Some(costs), most_moves, options, quota, progress)
}

/// The one solve: `horizon` in moves (`costs` absent) or in the units of `costs` (per neighbour entry,
/// in the graph's row order); `most_moves` bounds the moves of a walk, for the upper bound.
fn solve_in(
    snapshot: &Snapshot,
    horizon: u16,
    costs: Option<Vec<u16>>,
    most_moves: usize,
    options: &SolverOptions,
    quota: &dyn Quota,
    progress: &(dyn Fn(&Progress) + Sync),
) -> Result<Plan> {
    if options.threads == 0 {
        return Err(RoutingError::InvalidInput {
            field: "threads".into(),
            reason: "must be at least 1".into(),
        });
    }
    let n_interest = snapshot.interest_flags().iter().filter(|&&f| f).count();
    let on_interest = snapshot.robot_waypoints().iter().filter(|&&w| snapshot.is_interest(w)).count();
    let upper_bound = n_interest.min(snapshot.num_robots().saturating_mul(most_moves) + on_interest);
    let Some(inst) = instance::Instance::build(snapshot, horizon, costs, quota) else {
        // Stopped while computing distances: every robot stays.
        let walks = snapshot.robot_waypoints().iter().map(|&w| vec![snapshot.id(w)]).collect();
        let status = status_of(quota.stop_reason());
        return Ok(Plan { walks, covered: on_interest, upper_bound, status, iterations: 0 });
    };
    let budget = search::Budget {
        iterations: options.max_iterations.unwrap_or_else(|| default_iterations(&inst)),
        until_stopped: options.until_stopped,
    };
    let threads = options.threads.min(MAX_SEARCHES);
    let results: Vec<search::SearchResult> = if threads == 1 {
        vec![search::run(&inst, options.seed, budget, 0, quota, progress)]
    } else {
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..threads)
                .map(|t| {
                    let inst = &inst;
                    let seed = derive_seed(options.seed, t as u64);
                    scope.spawn(move || search::run(inst, seed, budget, t, quota, progress))
                })
                .collect();
            handles.into_iter().map(|h| h.join().expect("search thread panicked")).collect()
        })
    };
    let iterations = results.iter().map(|r| r.iterations).sum();
    let stop = results.iter().find_map(|r| r.stopped);
    // The best by (stops, shorter total), the lowest search index on ties: deterministic.
    let best = results
        .into_iter()
        .enumerate()
        .max_by_key(|(i, r)| (r.stops, std::cmp::Reverse(r.total_length), std::cmp::Reverse(*i)))
        .map(|(_, r)| r)
        .expect("at least one search");
    let (walks, covered) = walks::expand(&inst, snapshot, &best.routes);
    Ok(Plan { walks, covered, upper_bound, status: status_of(stop), iterations })
}

fn status_of(stop: Option<StopReason>) -> SolveStatus {
    match stop {
        None => SolveStatus::Completed,
        Some(StopReason::TimeLimit) => SolveStatus::TimeLimit,
        Some(StopReason::Cancelled) => SolveStatus::Cancelled,
    }
}

/// Iterations that reach a good plan on the benchmark sizes without wasting time on small ones.
fn default_iterations(inst: &instance::Instance) -> u64 {
    (inst.num_interest() as u64 * 20).clamp(1_000, 1_000_000)
}
