//! The expert as controllers: open loop (plan once, follow the walks) and receding horizon (replan each step).

use std::sync::Arc;

use super::{Plan, Quota, SolverOptions, Unlimited, solve};
use crate::control::{ControlError, Controller, Greedy, Result};
use crate::core::rng::derive_seed;
use crate::core::snapshot::{Snapshot, WaypointId};

/// Makes a fresh budget for each solve (e.g. a wall-clock deadline, which this module cannot read itself).
pub type QuotaFactory = Arc<dyn Fn() -> Box<dyn Quota> + Send + Sync>;

fn plan_for(
    snapshot: &Snapshot,
    horizon: u32,
    options: &SolverOptions,
    quota: Option<&QuotaFactory>,
    name: &str,
) -> Result<Plan> {
    let budget: Box<dyn Quota> = quota.map_or_else(|| Box::new(Unlimited) as Box<dyn Quota>, |f| f());
    solve(snapshot, horizon, options, budget.as_ref(), &|_| {})
        .map_err(|e| ControlError::InvalidInput { controller: name.to_string(), reason: e.to_string() })
}

/// Plans once at the first step over the whole horizon, then each robot follows its walk; a robot whose walk
/// has ended (or that was pushed off it) falls back to greedy.
#[derive(Clone)]
pub struct OpenLoopExpert {
    options: SolverOptions,
    quota: Option<QuotaFactory>,
    episode_seed: u64,
    horizon: u32,
    walks: Option<Vec<Vec<WaypointId>>>,
    cursor: Vec<usize>,
    fallback: Greedy,
}

impl OpenLoopExpert {
    /// An open-loop expert; `options.seed` is combined with each episode's seed.
    pub fn new(options: SolverOptions) -> Self {
        Self {
            options,
            quota: None,
            episode_seed: 0,
            horizon: 49,
            walks: None,
            cursor: Vec::new(),
            fallback: Greedy::new(None),
        }
    }

    /// Bounds every solve by a budget from `quota` (besides the iteration budget).
    pub fn with_quota(mut self, quota: QuotaFactory) -> Self {
        self.quota = Some(quota);
        self
    }

    /// The plan made at the first step of the current episode, if any.
    pub fn walks(&self) -> Option<&[Vec<WaypointId>]> {
        self.walks.as_deref()
    }
}

impl Controller for OpenLoopExpert {
    fn name(&self) -> String {
        "expert-open-loop".to_string()
    }

    fn reset(&mut self, seed: u64, horizon: u32) {
        self.episode_seed = seed;
        self.horizon = horizon;
        self.walks = None;
    }

    fn next_waypoints(&mut self, snapshot: &Snapshot) -> Result<Vec<WaypointId>> {
        if self.walks.is_none() {
            let options =
                SolverOptions { seed: derive_seed(self.options.seed, self.episode_seed), ..self.options };
            let plan = plan_for(snapshot, self.horizon, &options, self.quota.as_ref(), "expert-open-loop")?;
            self.cursor = vec![0; plan.walks.len()];
            self.walks = Some(plan.walks);
        }
        let walks = self.walks.as_ref().expect("planned above");
        if walks.len() != snapshot.num_robots() {
            return Err(ControlError::InvalidInput {
                controller: self.name(),
                reason: format!("planned for {} robots, snapshot has {}", walks.len(), snapshot.num_robots()),
            });
        }
        let mut greedy: Option<Vec<WaypointId>> = None;
        let mut out = Vec::with_capacity(walks.len());
        for (i, &at) in snapshot.robot_waypoints().iter().enumerate() {
            let here = snapshot.id(at);
            let walk = &walks[i];
            // A robot that was held back is still where it was; find it at or after its cursor.
            let found = (self.cursor[i]..walk.len()).find(|&k| walk[k] == here);
            match found {
                Some(k) if k + 1 < walk.len() => {
                    self.cursor[i] = k;
                    out.push(walk[k + 1]);
                }
                _ => {
                    if greedy.is_none() {
                        greedy = Some(self.fallback.next_waypoints(snapshot)?);
                    }
                    out.push(greedy.as_ref().expect("computed above")[i]);
                }
            }
        }
        Ok(out)
    }
}

/// Replans every step over the next `lookahead` moves (capped by the moves left) and takes each walk's
/// first move; robots with an empty walk fall back to greedy.
#[derive(Clone)]
pub struct RecedingHorizonExpert {
    lookahead: u32,
    options: SolverOptions,
    quota: Option<QuotaFactory>,
    episode_seed: u64,
    horizon: u32,
    step: u32,
    fallback: Greedy,
}

impl RecedingHorizonExpert {
    /// Default lookahead, as the paper's (19 moves).
    pub const DEFAULT_LOOKAHEAD: u32 = 19;

    /// A receding-horizon expert with lookahead `lookahead` (at least 1).
    pub fn new(lookahead: u32, options: SolverOptions) -> Self {
        Self {
            lookahead: lookahead.max(1),
            options,
            quota: None,
            episode_seed: 0,
            horizon: u32::MAX,
            step: 0,
            fallback: Greedy::new(None),
        }
    }

    /// Bounds every solve by a budget from `quota` (besides the iteration budget).
    pub fn with_quota(mut self, quota: QuotaFactory) -> Self {
        self.quota = Some(quota);
        self
    }
}

impl Controller for RecedingHorizonExpert {
    fn name(&self) -> String {
        format!("expert(h={})", self.lookahead)
    }

    fn reset(&mut self, seed: u64, horizon: u32) {
        self.episode_seed = seed;
        self.horizon = horizon;
        self.step = 0;
    }

    fn elapsed(&mut self, moves: u32) {
        self.step = moves;
    }

    fn next_waypoints(&mut self, snapshot: &Snapshot) -> Result<Vec<WaypointId>> {
        let left = self.horizon.saturating_sub(self.step).max(1);
        let seed = derive_seed(self.options.seed, derive_seed(self.episode_seed, u64::from(self.step)));
        let options = SolverOptions { seed, ..self.options };
        let plan = plan_for(snapshot, self.lookahead.min(left), &options, self.quota.as_ref(), "expert")?;
        self.step += 1;
        let mut greedy: Option<Vec<WaypointId>> = None;
        let mut out = Vec::with_capacity(plan.walks.len());
        for (i, walk) in plan.walks.iter().enumerate() {
            if let Some(&next) = walk.get(1) {
                out.push(next);
            } else {
                if greedy.is_none() {
                    greedy = Some(self.fallback.next_waypoints(snapshot)?);
                }
                out.push(greedy.as_ref().expect("computed above")[i]);
            }
        }
        Ok(out)
    }
}
