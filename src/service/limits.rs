//! [`Limits`]: every size and concurrency bound the service enforces (their defaults are the settings
//! table's, `settings.rs`).

use std::time::Duration;

/// Sizes the service accepts, and its concurrency bounds.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Most waypoints in a snapshot.
    pub max_waypoints: usize,
    /// Most robots in a snapshot.
    pub max_robots: usize,
    /// Most edges in a snapshot.
    pub max_edges: usize,
    /// Largest request body in bytes (gRPC message or JSON body).
    pub max_request_bytes: usize,
    /// Requests computing or waiting for a worker at once; beyond it requests fail at once with
    /// `RESOURCE_EXHAUSTED` / 429.
    pub max_in_flight: usize,
    /// Longest expert solve a request may ask for.
    pub max_plan_time: Duration,
    /// Solve time when a request gives none.
    pub default_plan_time: Duration,
    /// Longest plan horizon.
    pub max_horizon: u32,
    /// Plan jobs kept at once (queued, running, or finished and not yet expired).
    pub max_jobs: usize,
    /// Plan jobs solving at once (each on its own thread of the job pool); the rest wait, queued.
    pub max_running_jobs: usize,
    /// Solve time of a plan job that gives none.
    pub default_job_time: Duration,
    /// Longest solve a plan job may ask for.
    pub max_job_time: Duration,
    /// How long a finished plan job stays readable.
    pub job_ttl: Duration,
    /// Missions kept at once.
    pub max_missions: usize,
    /// A mission with no update (no NextActions call, no simulated step) for this long is removed.
    pub mission_ttl: Duration,
    /// Fastest simulation tick rate, steps per second.
    pub max_tick_hz: f64,
    /// Longest simulated mission, in steps.
    pub max_sim_steps: u32,
    /// Deadline of a request that carries none (`grpc-timeout` or `X-Timeout-Ms`).
    pub request_timeout: Duration,
    /// Memory all expert solves together may hold (PlanRoutes calls and running plan jobs), by
    /// [`crate::routing::memory_estimate`]; a solve that alone needs more is refused.
    pub max_plan_memory: usize,
    /// Memory all stored missions together may hold (their snapshots, visited sets and simulations).
    pub max_mission_memory: usize,
    /// Most interest waypoints one mission tracks (its starting ones and those later snapshots add).
    pub max_mission_interest: usize,
    /// Memory all requests being decoded and served together may hold for their bodies and decoded
    /// snapshots (estimated from the body size and, for gRPC, the counts in the raw message).
    pub max_decode_memory: usize,
    /// Most missions one `ListMissions` page holds.
    pub max_page_size: usize,
    /// Threads solving PlanRoutes calls (at low priority, so NextActions keeps its workers).
    pub plan_workers: usize,
    /// PlanRoutes calls solving or queued at once; more are refused at once.
    pub max_plans_in_flight: usize,
    /// Threads stepping simulated missions (at low priority).
    pub sim_workers: usize,
}

impl Limits {
    /// The longest list any snapshot may hold: the largest of the three size limits. JSON parsing stops a
    /// longer list while reading it; each list is then checked against its own limit.
    pub fn max_list_len(&self) -> usize {
        // `edge_pairs` lists two ids per edge.
        self.max_waypoints.max(self.max_edges.saturating_mul(2)).max(self.max_robots)
    }
}
