//! The coverage and exploration task simulator: conflict-free moves, visits, sensing and rewards.
//!
//! # The move rule
//! Every step each robot asks for its own waypoint (stay) or a neighbour. Moves are resolved so that after
//! the step no two robots share a waypoint and no two robots have swapped along an edge:
//! 1. Robots that ask to stay hold their waypoint.
//! 2. The movers are scanned in robot index order. A mover is held back (it stays) when its target is held
//!    by a robot that stays, is already taken by a lower-index mover, or is the waypoint of a robot that is
//!    moving onto the mover's own waypoint (a swap: both are held back).
//! 3. A held-back robot now holds its own waypoint, which may block movers that were heading there, so the
//!    scan repeats until nothing changes (at most one scan per robot).
//!
//! Priority therefore goes to the lower robot index, and a held-back robot never moves in that step. This
//! differs from gym-flock's rule (reference 2.4), which lets robots swap and lets a blocked robot fall back
//! onto a waypoint that another robot has just entered.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;

use rand::Rng;
use rand::seq::index::sample;

use super::error::{CoreError, Result};
use super::graph::{WaypointGraph, distance};
use super::map::window::{WindowOptions, sample_window};
use super::rng::seeded;
use super::scenario::Scenario;
use super::snapshot::{Snapshot, WaypointId};

/// The default exploration sensing radius in metres (reference 2.6: 4 x 5.5 m).
pub const DEFAULT_SENSING_RADIUS: f64 = 22.0;

/// Which task an episode runs.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Task {
    /// Every waypoint is known; visit as many interest waypoints as possible.
    #[default]
    Coverage,
    /// Waypoints are hidden until a robot comes within `sensing_radius` metres (Euclidean).
    Exploration {
        /// Sensing radius in metres; a robot always senses its own waypoint.
        sensing_radius: f64,
    },
}

impl Task {
    /// Exploration with the default sensing radius.
    pub fn exploration() -> Self {
        Self::Exploration { sensing_radius: DEFAULT_SENSING_RADIUS }
    }

    /// `coverage` or `exploration`.
    pub fn name(&self) -> &'static str {
        self.kind().name()
    }

    /// Which of the two tasks this is, without its parameters.
    pub fn kind(&self) -> TaskKind {
        match self {
            Self::Coverage => TaskKind::Coverage,
            Self::Exploration { .. } => TaskKind::Exploration,
        }
    }
}

/// The task without its parameters: what models are trained for and what requests name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum TaskKind {
    /// See [`Task::Coverage`].
    #[default]
    Coverage,
    /// See [`Task::Exploration`].
    Exploration,
}

impl TaskKind {
    /// Both tasks.
    pub const ALL: [TaskKind; 2] = [TaskKind::Coverage, TaskKind::Exploration];

    /// Its one spelling: `coverage` or `exploration`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Coverage => "coverage",
            Self::Exploration => "exploration",
        }
    }

    /// The task of that spelling.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }

    /// The task with its default parameters (exploration: the default sensing radius).
    pub fn task(self) -> Task {
        match self {
            Self::Coverage => Task::Coverage,
            Self::Exploration => Task::exploration(),
        }
    }
}

/// What one step did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StepOutcome {
    /// Interest waypoints newly visited in this step.
    pub reward: u32,
    /// For each robot, true when it asked to move and was held back by the move rule.
    pub held_back: Vec<bool>,
}

/// Resolves requested moves into conflict-free ones (see the module docs). `targets[i]` is robot i's
/// requested waypoint; on return it is where robot i ends up. Returns which robots were held back.
/// `current` must hold distinct waypoints.
pub fn resolve_moves(current: &[u32], targets: &mut [u32]) -> Vec<bool> {
    let n = current.len();
    let mut held = vec![false; n];
    let mut stays: Vec<bool> = (0..n).map(|i| targets[i] == current[i]).collect();
    let robot_on: HashMap<u32, usize> = current.iter().copied().zip(0..n).collect();
    let mut claimed: HashSet<u32> = HashSet::with_capacity(n);
    loop {
        let mut changed = false;
        claimed.clear();
        claimed.extend((0..n).filter(|&i| stays[i]).map(|i| current[i]));
        for i in 0..n {
            if stays[i] {
                continue;
            }
            let t = targets[i];
            let swap = robot_on.get(&t).is_some_and(|&j| !stays[j] && targets[j] == current[i]);
            // `claimed` holds the waypoints of robots that stay and the targets of lower-index movers.
            if swap || !claimed.insert(t) {
                stays[i] = true;
                held[i] = true;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    for i in 0..n {
        if stays[i] {
            targets[i] = current[i];
        }
    }
    held
}

/// What an episode knows and has done, whatever moves the robots: the interest, visited and discovered
/// waypoints, sensing, and the snapshot controllers see. The lock-step [`Simulator`] and the
/// continuous-time one (`super::continuous`) both keep their robots' motion beside one of these.
#[derive(Debug, Clone)]
pub(crate) struct Field {
    pub(crate) graph: Arc<WaypointGraph>,
    pub(crate) task: Task,
    is_interest: Vec<bool>,
    visited: Vec<bool>,
    discovered: Vec<bool>,
    n_discovered: usize,
    /// Waypoints the last sensing discovered, in discovery order.
    fresh: Vec<u32>,
    remaining: usize,
    total_reward: u32,
    /// The graph over discovered waypoints and their ids, rebuilt only when discovery grows.
    visible: Option<(usize, Arc<WaypointGraph>, Vec<WaypointId>)>,
    /// Exploration: waypoints bucketed by position, so sensing looks only near each robot.
    buckets: Option<Buckets>,
}

impl Field {
    /// The state at the start: the start waypoints count as visited (without reward); nothing is sensed
    /// yet.
    pub(crate) fn new(scenario: &Scenario, task: Task) -> Result<Self> {
        if let Task::Exploration { sensing_radius } = task
            && !(sensing_radius.is_finite() && sensing_radius >= 0.0)
        {
            return Err(CoreError::invalid(
                "sensing_radius",
                format!("must be non-negative, got {sensing_radius}"),
            ));
        }
        let n = scenario.graph().len();
        let mut is_interest = vec![false; n];
        for &w in scenario.interest() {
            is_interest[w as usize] = true;
        }
        let mut visited = vec![false; n];
        for &w in scenario.robots() {
            visited[w as usize] = true;
        }
        let remaining = (0..n).filter(|&v| is_interest[v] && !visited[v]).count();
        Ok(Self {
            graph: scenario.graph().clone(),
            task,
            is_interest,
            visited,
            discovered: vec![matches!(task, Task::Coverage); n],
            n_discovered: if matches!(task, Task::Coverage) { n } else { 0 },
            fresh: Vec::new(),
            remaining,
            total_reward: 0,
            visible: None,
            buckets: match task {
                Task::Coverage => None,
                Task::Exploration { sensing_radius } => Some(Buckets::new(scenario.graph(), sensing_radius)),
            },
        })
    }

    /// Exploration: discovers what robots sense, each standing on waypoint `on` (which it always senses)
    /// or in transit with no waypoint under it, at position `at`. `fresh` then lists what this sensing
    /// discovered.
    pub(crate) fn sense(&mut self, robots: impl Iterator<Item = (Option<u32>, [f64; 2])>) {
        self.fresh.clear();
        let (Task::Exploration { sensing_radius }, Some(buckets)) = (self.task, &self.buckets) else {
            return;
        };
        for (on, p) in robots {
            if let Some(r) = on
                && !self.discovered[r as usize]
            {
                self.discovered[r as usize] = true;
                self.n_discovered += 1;
                self.fresh.push(r);
            }
            for v in buckets.near(p) {
                if !self.discovered[v as usize] && distance(p, self.graph.position(v)) <= sensing_radius {
                    self.discovered[v as usize] = true;
                    self.n_discovered += 1;
                    self.fresh.push(v);
                }
            }
        }
    }

    /// A robot reached `v`: true when that earned a reward.
    pub(crate) fn visit(&mut self, v: u32) -> bool {
        if self.visited[v as usize] {
            return false;
        }
        self.visited[v as usize] = true;
        if self.is_interest[v as usize] {
            self.remaining -= 1;
            self.total_reward += 1;
            return true;
        }
        false
    }

    pub(crate) fn newly_discovered(&self) -> &[u32] {
        &self.fresh
    }

    pub(crate) fn total_reward(&self) -> u32 {
        self.total_reward
    }

    pub(crate) fn remaining(&self) -> usize {
        self.remaining
    }

    pub(crate) fn is_visited(&self, v: u32) -> bool {
        self.visited[v as usize]
    }

    pub(crate) fn is_discovered(&self, v: u32) -> bool {
        self.discovered[v as usize]
    }

    /// What the controllers see (see [`Simulator::snapshot`]), with each robot at the scenario waypoint
    /// `robot_at` (in transit: the one it is committed to) and, in transit, `robot_left` the one it left
    /// (empty when every robot stands).
    pub(crate) fn snapshot(&mut self, robot_at: &[u32], robot_left: &[Option<u32>]) -> Snapshot {
        let robot_ids: Vec<u64> = (0..robot_at.len() as u64).collect();
        let n = self.graph.len();
        let flags = |v: usize| self.is_interest[v] && !self.visited[v];
        // A scenario waypoint's dense index among `ids` (exploration's discovered waypoints; robots always
        // stand on, head for or have left discovered ones), or itself when every waypoint is known.
        let dense = |ids: Option<&[u64]>, p: u32| {
            ids.map_or(p, |ids| ids.binary_search(&u64::from(p)).unwrap_or(0) as u32)
        };
        let (snapshot, known) = match self.task {
            Task::Coverage => {
                let ids = (0..n as u64).collect();
                let interest = (0..n).map(flags).collect();
                let snapshot = Snapshot::from_parts(
                    ids,
                    self.graph.clone(),
                    interest,
                    vec![false; n],
                    robot_ids,
                    robot_at.to_vec(),
                );
                (snapshot, None)
            }
            Task::Exploration { .. } => {
                let fresh = self.visible.as_ref().is_some_and(|(count, _, _)| *count == self.n_discovered);
                if !fresh {
                    let keep: Vec<u32> = (0..n as u32).filter(|&v| self.discovered[v as usize]).collect();
                    let sub = self.graph.induced_subgraph(&keep);
                    let ids = keep.iter().map(|&v| u64::from(v)).collect();
                    self.visible = Some((self.n_discovered, Arc::new(sub), ids));
                }
                let (_, sub, ids) = self.visible.as_ref().expect("visible graph was just built");
                let interest = ids.iter().map(|&v| flags(v as usize)).collect();
                let frontier = ids
                    .iter()
                    .map(|&v| self.graph.neighbours(v as u32).iter().any(|&w| !self.discovered[w as usize]))
                    .collect();
                let robot_at = robot_at.iter().map(|&p| dense(Some(ids), p)).collect();
                let snapshot =
                    Snapshot::from_parts(ids.clone(), sub.clone(), interest, frontier, robot_ids, robot_at);
                (snapshot, Some(ids))
            }
        };
        // The simulator's own state is always a valid snapshot.
        let snapshot = snapshot.expect("simulator state forms a valid snapshot");
        if robot_left.iter().all(Option::is_none) {
            return snapshot;
        }
        let left = robot_left.iter().map(|l| l.map(|v| dense(known.map(Vec::as_slice), v))).collect();
        snapshot.with_transit(left).expect("a robot in transit left a neighbour of its target")
    }

    /// Checks that robot `i`, standing on `at`, may ask for waypoint id `t`; returns it dense.
    pub(crate) fn check_target(&self, i: usize, at: u32, t: WaypointId) -> Result<u32> {
        let ok = t < self.graph.len() as u64 && (t == u64::from(at) || self.graph.has_edge(at, t as u32));
        if !ok {
            return Err(CoreError::invalid(
                format!("targets[{i}]"),
                format!("waypoint {t} is neither robot {i}'s waypoint {at} nor a neighbour of it"),
            ));
        }
        if !self.discovered[t as usize] {
            return Err(CoreError::invalid(
                format!("targets[{i}]"),
                format!("waypoint {t} is not discovered"),
            ));
        }
        Ok(t as u32)
    }
}

/// A running episode of one task on one scenario, in lock-step: every robot moves (or stays) once per
/// step.
#[derive(Debug, Clone)]
pub struct Simulator {
    field: Field,
    horizon: u32,
    positions: Vec<u32>,
    step: u32,
}

/// Waypoints in square buckets of side `size` (at least the sensing radius).
#[derive(Debug, Clone)]
struct Buckets {
    size: f64,
    cells: HashMap<(i64, i64), Vec<u32>>,
}

impl Buckets {
    fn new(graph: &WaypointGraph, radius: f64) -> Self {
        // A bucket no smaller than the radius keeps every sensed waypoint within the 3 x 3 block.
        let size = radius.max(graph.median_edge_length().unwrap_or(1.0)).max(1e-6);
        let mut cells: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for v in 0..graph.len() as u32 {
            cells.entry(Self::key(size, graph.position(v))).or_default().push(v);
        }
        Self { size, cells }
    }

    fn key(size: f64, p: [f64; 2]) -> (i64, i64) {
        ((p[0] / size).floor() as i64, (p[1] / size).floor() as i64)
    }

    /// Waypoints in the 3 x 3 buckets around `p`.
    fn near(&self, p: [f64; 2]) -> impl Iterator<Item = u32> + '_ {
        let (bx, by) = Self::key(self.size, p);
        (-1..=1)
            .flat_map(move |dx| (-1..=1).map(move |dy| (bx + dx, by + dy)))
            .filter_map(|k| self.cells.get(&k))
            .flatten()
            .copied()
    }
}

impl Simulator {
    /// Starts an episode: robots on their start waypoints, which count as visited (without reward).
    pub fn new(scenario: &Scenario, task: Task) -> Result<Self> {
        let mut sim = Self {
            field: Field::new(scenario, task)?,
            horizon: scenario.horizon(),
            positions: scenario.robots().to_vec(),
            step: 0,
        };
        sim.sense();
        Ok(sim)
    }

    fn sense(&mut self) {
        let graph = self.field.graph.clone();
        self.field.sense(self.positions.iter().map(|&r| (Some(r), graph.position(r))));
    }

    /// Exploration: the waypoints discovered at the start ([`Simulator::new`]) or by the last step; in
    /// coverage always empty, since every waypoint is known from the start.
    pub fn newly_discovered(&self) -> &[u32] {
        self.field.newly_discovered()
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.field.task
    }

    /// The full graph (simulator internals: evaluation code only, never controllers).
    pub fn graph(&self) -> &Arc<WaypointGraph> {
        &self.field.graph
    }

    /// Robot waypoints, by robot index.
    pub fn positions(&self) -> &[u32] {
        &self.positions
    }

    /// Moves made so far.
    pub fn steps_taken(&self) -> u32 {
        self.step
    }

    /// Moves per robot in the episode.
    pub fn horizon(&self) -> u32 {
        self.horizon
    }

    /// Reward collected so far.
    pub fn total_reward(&self) -> u32 {
        self.field.total_reward()
    }

    /// Interest waypoints not yet visited.
    pub fn remaining_interest(&self) -> usize {
        self.field.remaining()
    }

    /// True when waypoint `v` has been visited.
    pub fn is_visited(&self, v: u32) -> bool {
        self.field.is_visited(v)
    }

    /// True when waypoint `v` has been discovered (always in coverage).
    pub fn is_discovered(&self, v: u32) -> bool {
        self.field.is_discovered(v)
    }

    /// True when the horizon is used up or nothing is left to visit.
    pub fn done(&self) -> bool {
        self.step >= self.horizon || self.field.remaining() == 0
    }

    /// What the controllers see: in coverage the whole graph; in exploration only discovered waypoints and
    /// the edges between them, with frontier flags. Waypoint ids are the scenario's waypoint indices and
    /// robot ids are robot indices; its moves left are the horizon's.
    pub fn snapshot(&mut self) -> Snapshot {
        let left = self.horizon.saturating_sub(self.step);
        self.field.snapshot(&self.positions, &[]).with_moves_left(Some(left))
    }

    /// Applies one step. `targets[i]` is the waypoint id robot i asks for (its own or a neighbour's).
    /// An invalid request is rejected before anything changes.
    pub fn step(&mut self, targets: &[WaypointId]) -> Result<StepOutcome> {
        if self.step >= self.horizon {
            return Err(CoreError::invalid("step", format!("the episode is over ({} moves)", self.horizon)));
        }
        if targets.len() != self.positions.len() {
            return Err(CoreError::invalid(
                "targets",
                format!("{} targets for {} robots", targets.len(), self.positions.len()),
            ));
        }
        let mut dense = Vec::with_capacity(targets.len());
        for (i, &t) in targets.iter().enumerate() {
            dense.push(self.field.check_target(i, self.positions[i], t)?);
        }
        let held_back = resolve_moves(&self.positions, &mut dense);
        self.positions = dense;
        let before = self.field.total_reward();
        for &p in &self.positions {
            self.field.visit(p);
        }
        self.step += 1;
        self.sense();
        Ok(StepOutcome { reward: self.field.total_reward() - before, held_back })
    }
}

/// How generated episodes are laid out (the paper's defaults, reference 2.2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeOptions {
    /// Team size.
    pub robots: usize,
    /// Fraction of waypoints that are interest waypoints (0.5).
    pub interest_fraction: f64,
    /// Moves per robot (49).
    pub horizon: u32,
    /// Start robots in a breadth-first ball around a random waypoint (true) or anywhere (false).
    pub nearby_starts: bool,
    /// The ball holds at least `robots x nearby_density` waypoints (5).
    pub nearby_density: usize,
    /// Draw a sub-map window per episode.
    pub window: Option<WindowOptions>,
}

impl Default for EpisodeOptions {
    fn default() -> Self {
        Self {
            robots: 4,
            interest_fraction: 0.5,
            horizon: 49,
            nearby_starts: true,
            nearby_density: 5,
            window: None,
        }
    }
}

/// Generates one scenario on `graph` from `seed` (window, then starts, then interest, from one stream).
pub fn generate_scenario(
    graph: &WaypointGraph,
    options: &EpisodeOptions,
    seed: u64,
    name: String,
    source: String,
) -> Result<Scenario> {
    if !(0.0..=1.0).contains(&options.interest_fraction) {
        return Err(CoreError::invalid(
            "interest_fraction",
            format!("must be in [0, 1], got {}", options.interest_fraction),
        ));
    }
    if options.robots == 0 {
        return Err(CoreError::invalid("robots", "at least one robot is needed"));
    }
    let mut rng = seeded(seed);
    let sub;
    let graph = match &options.window {
        Some(w) => {
            sub = sample_window(graph, w, &mut rng)?.0;
            &sub
        }
        None => graph,
    };
    let n = graph.len();
    if options.robots > n {
        return Err(CoreError::invalid(
            "robots",
            format!("{} robots do not fit on {n} waypoints", options.robots),
        ));
    }
    let pool: Vec<u32> = if options.nearby_starts {
        nearby_ball(graph, rng.random_range(0..n as u32), options.robots * options.nearby_density.max(1))
    } else {
        (0..n as u32).collect()
    };
    // A small component may hold fewer waypoints than robots; fall back to the whole graph then.
    let pool = if pool.len() < options.robots { (0..n as u32).collect() } else { pool };
    let robots: Vec<u32> =
        sample(&mut rng, pool.len(), options.robots).into_iter().map(|i| pool[i]).collect();
    let n_interest = (n as f64 * options.interest_fraction).floor() as usize;
    let mut interest: Vec<u32> = sample(&mut rng, n, n_interest)
        .into_iter()
        .map(|i| i as u32)
        .filter(|w| !robots.contains(w))
        .collect();
    interest.sort_unstable();
    Scenario::new(name, source, Arc::new(graph.clone()), robots, interest, options.horizon)
}

/// Grows a breadth-first ball around `seed`, one whole ring at a time, until it holds `target` waypoints
/// or its component is exhausted. Returned ascending.
pub fn nearby_ball(graph: &WaypointGraph, seed: u32, target: usize) -> Vec<u32> {
    let mut in_ball = vec![false; graph.len()];
    in_ball[seed as usize] = true;
    let mut ball = vec![seed];
    let mut ring = vec![seed];
    while ball.len() < target && !ring.is_empty() {
        let mut next = Vec::new();
        for &u in &ring {
            for &w in graph.neighbours(u) {
                if !in_ball[w as usize] {
                    in_ball[w as usize] = true;
                    next.push(w);
                }
            }
        }
        ball.extend_from_slice(&next);
        ring = next;
    }
    ball.sort_unstable();
    ball
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn move_rule() {
        // Two robots swapping: both held back.
        let mut t = vec![1, 0];
        assert_eq!(resolve_moves(&[0, 1], &mut t), vec![true, true]);
        assert_eq!(t, vec![0, 1]);
        // Same target: lower index wins.
        let mut t = vec![2, 2];
        assert_eq!(resolve_moves(&[0, 1], &mut t), vec![false, true]);
        assert_eq!(t, vec![2, 1]);
        // A chain: robot 1 blocked by a stayer, which then blocks robot 0 moving onto robot 1's waypoint.
        let mut t = vec![1, 2, 2];
        assert_eq!(resolve_moves(&[0, 1, 2], &mut t), vec![true, true, false]);
        assert_eq!(t, vec![0, 1, 2]);
        // A rotation of three is no swap: all move.
        let mut t = vec![1, 2, 0];
        assert_eq!(resolve_moves(&[0, 1, 2], &mut t), vec![false, false, false]);
        assert_eq!(t, vec![1, 2, 0]);
        // Following a leader into the waypoint it leaves is fine.
        let mut t = vec![1, 2];
        assert_eq!(resolve_moves(&[0, 1], &mut t), vec![false, false]);
    }

    fn line_scenario(robots: Vec<u32>, interest: Vec<u32>) -> Scenario {
        let positions = (0..6).map(|i| [i as f64 * 10.0, 0.0]).collect();
        let edges: Vec<(u32, u32)> = (1..6).map(|i| (i - 1, i)).collect();
        let graph = Arc::new(WaypointGraph::new(positions, &edges).unwrap());
        Scenario::new("t".into(), "t".into(), graph, robots, interest, 3).unwrap()
    }

    #[test]
    fn coverage_rewards_and_errors() {
        let mut sim = Simulator::new(&line_scenario(vec![0], vec![0, 1, 2]), Task::Coverage).unwrap();
        assert_eq!(sim.remaining_interest(), 2);
        assert_eq!(sim.step(&[1]).unwrap().reward, 1);
        assert_eq!(sim.step(&[0]).unwrap().reward, 0);
        let err = sim.step(&[3]).unwrap_err();
        assert!(err.to_string().contains("targets[0]"), "{err}");
        assert_eq!(sim.positions(), &[0]);
        assert_eq!(sim.step(&[1]).unwrap().reward, 0);
        assert!(sim.done());
        assert!(sim.step(&[1]).is_err());
        assert_eq!(sim.total_reward(), 1);
    }

    #[test]
    fn exploration_reveals_within_radius() {
        let mut sim =
            Simulator::new(&line_scenario(vec![0], vec![3]), Task::Exploration { sensing_radius: 15.0 })
                .unwrap();
        let snap = sim.snapshot();
        assert_eq!(snap.ids(), &[0, 1]);
        assert!(snap.is_frontier(1) && !snap.is_frontier(0));
        assert!(!snap.interest_flags().iter().any(|&f| f));
        assert_eq!(sim.newly_discovered(), &[0, 1]);
        sim.step(&[1]).unwrap();
        assert_eq!(sim.newly_discovered(), &[2]);
        let snap = sim.snapshot();
        assert_eq!(snap.ids(), &[0, 1, 2]);
        assert_eq!(snap.robot_waypoints(), &[1]);
        assert_eq!(snap.graph().num_edges(), 2);
    }

    #[test]
    fn generated_scenarios_follow_the_options() {
        let g = WaypointGraph::lattice(10, 5.0).unwrap();
        let opts = EpisodeOptions { robots: 4, ..EpisodeOptions::default() };
        let a = generate_scenario(&g, &opts, 9, "a".into(), "grid".into()).unwrap();
        let b = generate_scenario(&g, &opts, 9, "a".into(), "grid".into()).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.robots().len(), 4);
        assert!(a.interest().len() <= 50 && a.interest().len() >= 46);
        assert!(a.robots().iter().all(|r| !a.interest().contains(r)));
        let c = generate_scenario(&g, &opts, 10, "a".into(), "grid".into()).unwrap();
        assert_ne!(a, c);
        assert!(
            generate_scenario(&g, &EpisodeOptions { robots: 101, ..opts }, 1, "x".into(), "g".into())
                .is_err()
        );
    }
}
