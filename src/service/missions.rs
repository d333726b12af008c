//! Missions: one team's progress on one site. A mission tracks which interest waypoints were visited,
//! either from the snapshots of NextActions calls that carry its id or from the server's own simulator
//! (`simulate`), and streams one event per step to its watchers.
//!
//! Visits: a waypoint counts as visited once a robot stands on it in a snapshot (or a simulated step),
//! or once a snapshot reports a known interest waypoint as no longer of interest. Interest waypoints that
//! first appear in later snapshots (exploration) join the mission's interest set.

use std::collections::HashSet;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use tokio::sync::{broadcast, mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use super::api::{Planner, ServiceError, SnapshotInput};
use crate::control::{Controller, Greedy};
use crate::core::{Scenario, Simulator, Snapshot, Task};
use crate::gnn::GnnController;

/// Controllers a simulated mission can run.
pub const MISSION_CONTROLLERS: &[&str] = &["gnn", "greedy", "greedy-claim"];

/// Steps a simulated mission runs when the request gives none.
pub const DEFAULT_SIM_STEPS: u32 = 200;

/// Where a mission is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MissionStatus {
    /// Still running.
    Active,
    /// Nothing left to visit, or the simulated horizon reached.
    Completed,
    /// Deleted by a client (the last event its watchers get).
    Deleted,
    /// The simulation's controller failed.
    Failed,
}

impl MissionStatus {
    /// The name used on the wire.
    pub fn name(self) -> &'static str {
        match self {
            Self::Active => "active",
            Self::Completed => "completed",
            Self::Deleted => "deleted",
            Self::Failed => "failed",
        }
    }
}

/// One step of a mission (also its current state).
#[derive(Debug, Clone, PartialEq)]
pub struct MissionEvent {
    /// The mission's id.
    pub mission_id: String,
    /// Steps so far (NextActions calls, or simulated steps).
    pub step: u32,
    /// Interest waypoints visited.
    pub visited: usize,
    /// Interest waypoints still to visit.
    pub remaining: usize,
    /// `visited / (visited + remaining)`, 1 when there was nothing to visit.
    pub coverage: f64,
    /// `(robot id, waypoint id)` for every robot.
    pub robots: Vec<(u64, u64)>,
    /// Waypoints first visited in this step.
    pub newly_visited: Vec<u64>,
    /// The mission's status after this step.
    pub status: MissionStatus,
}

/// What a client asks for.
#[derive(Debug, Clone, Default)]
pub struct MissionSpec {
    /// A client-chosen id (letters, digits, `-`, `_`; at most 64); `None`: the server picks one.
    pub id: Option<String>,
    /// The initial snapshot (for a simulated mission: the whole site).
    pub snapshot: SnapshotInput,
    /// `coverage` (empty: coverage) or `exploration`.
    pub task: String,
    /// One of [`MISSION_CONTROLLERS`] (empty: `gnn`).
    pub controller: String,
    /// The model for `gnn` (empty: the task's default).
    pub model: String,
    /// Run the simulator on the server.
    pub simulate: Option<SimulateSpec>,
    /// Start over when a simulated episode ends (the `--demo` mission), instead of completing.
    pub repeat: bool,
}

/// How the server simulates a mission.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulateSpec {
    /// Steps per second.
    pub tick_hz: f64,
    /// Steps to run (0: [`DEFAULT_SIM_STEPS`]).
    pub horizon: u32,
}

/// A mission as clients see it.
#[derive(Debug, Clone)]
pub struct MissionInfo {
    /// Its id.
    pub id: String,
    /// `coverage` or `exploration`.
    pub task: String,
    /// The controller name.
    pub controller: String,
    /// The model that answers its NextActions calls (and drives a simulated `gnn` mission).
    pub model: String,
    /// Whether the server simulates it.
    pub simulated: bool,
    /// Its current state.
    pub state: MissionEvent,
}

#[derive(Debug)]
struct Tracker {
    interest: HashSet<u64>,
    visited: HashSet<u64>,
    last: MissionEvent,
    updated: Instant,
}

impl Tracker {
    fn new(id: &str, snapshot: &Snapshot) -> Self {
        let robots = robot_positions(snapshot);
        let on: HashSet<u64> = robots.iter().map(|&(_, w)| w).collect();
        // As in the simulator, start waypoints count as visited at step 0 and earn nothing.
        let interest: HashSet<u64> = (0..snapshot.len() as u32)
            .filter(|&v| snapshot.is_interest(v))
            .map(|v| snapshot.id(v))
            .filter(|w| !on.contains(w))
            .collect();
        let last = MissionEvent {
            mission_id: id.to_string(),
            step: 0,
            visited: 0,
            remaining: interest.len(),
            coverage: if interest.is_empty() { 1.0 } else { 0.0 },
            robots,
            newly_visited: Vec::new(),
            status: if interest.is_empty() { MissionStatus::Completed } else { MissionStatus::Active },
        };
        Self { interest, visited: HashSet::new(), last, updated: Instant::now() }
    }

    /// Applies one step: where the robots stand now and, for a fleet snapshot, the waypoints it knows.
    fn step(
        &mut self,
        robots: Vec<(u64, u64)>,
        known: Option<&Snapshot>,
        out_of_steps: bool,
    ) -> MissionEvent {
        let mut newly = Vec::new();
        if let Some(snap) = known {
            for v in 0..snap.len() as u32 {
                let id = snap.id(v);
                if snap.is_interest(v) {
                    if !self.visited.contains(&id) {
                        self.interest.insert(id);
                    }
                } else if self.interest.contains(&id) && self.visited.insert(id) {
                    newly.push(id);
                }
            }
        }
        for &(_, w) in &robots {
            if self.interest.contains(&w) && self.visited.insert(w) {
                newly.push(w);
            }
        }
        newly.sort_unstable();
        let visited = self.visited.len();
        let remaining = self.interest.len() - visited;
        let status =
            if remaining == 0 || out_of_steps { MissionStatus::Completed } else { MissionStatus::Active };
        self.last = MissionEvent {
            mission_id: self.last.mission_id.clone(),
            step: self.last.step + 1,
            visited,
            remaining,
            coverage: if self.interest.is_empty() {
                1.0
            } else {
                visited as f64 / self.interest.len() as f64
            },
            robots,
            newly_visited: newly,
            status,
        };
        self.updated = Instant::now();
        self.last.clone()
    }
}

fn robot_positions(snapshot: &Snapshot) -> Vec<(u64, u64)> {
    snapshot.robot_ids().iter().zip(snapshot.robot_waypoints()).map(|(&r, &w)| (r, snapshot.id(w))).collect()
}

/// One stored mission.
#[derive(Debug)]
pub(super) struct Mission {
    id: String,
    task: Task,
    controller: String,
    /// The model name that answers its NextActions calls.
    pub(super) model: String,
    pub(super) simulated: bool,
    repeat: bool,
    tracker: Mutex<Tracker>,
    events: broadcast::Sender<MissionEvent>,
    stop: CancellationToken,
}

impl Mission {
    fn lock(&self) -> std::sync::MutexGuard<'_, Tracker> {
        self.tracker.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn info(&self) -> MissionInfo {
        MissionInfo {
            id: self.id.clone(),
            task: self.task.name().to_string(),
            controller: self.controller.clone(),
            model: self.model.clone(),
            simulated: self.simulated,
            state: self.lock().last.clone(),
        }
    }

    fn publish(&self, event: MissionEvent) {
        // No watcher is not an error.
        let _ = self.events.send(event);
    }

    /// A NextActions call for this mission succeeded on `snapshot`.
    pub(super) fn observe_snapshot(&self, snapshot: &Snapshot) {
        let event = {
            let mut t = self.lock();
            if t.last.status != MissionStatus::Active {
                return;
            }
            t.step(robot_positions(snapshot), Some(snapshot), false)
        };
        self.publish(event);
    }

    fn idle_for(&self) -> Duration {
        self.lock().updated.elapsed()
    }
}

/// The server-side episode of a simulated mission; lives on a worker thread while it steps.
struct SimState {
    scenario: Scenario,
    task: Task,
    sim: Simulator,
    controller: Box<dyn Controller>,
    /// The mission's starting snapshot: its waypoint and robot ids, and what to start over from.
    initial: Arc<Snapshot>,
}

impl SimState {
    /// One step; returns where the robots are (user ids) and whether the horizon is reached.
    fn step(&mut self) -> Result<(Vec<(u64, u64)>, bool), String> {
        let snap = self.sim.snapshot();
        let targets = self.controller.next_waypoints(&snap).map_err(|e| e.to_string())?;
        self.sim.step(&targets).map_err(|e| e.to_string())?;
        // The simulator's dense indices are the starting snapshot's, so its ids map them back.
        let robots = self
            .initial
            .robot_ids()
            .iter()
            .zip(self.sim.positions())
            .map(|(&r, &p)| (r, self.initial.id(p)))
            .collect();
        Ok((robots, self.sim.steps_taken() >= self.sim.horizon()))
    }

    fn restart(&mut self) -> Result<(), String> {
        self.sim = Simulator::new(&self.scenario, self.task).map_err(|e| e.to_string())?;
        self.controller.reset(0, self.scenario.horizon);
        Ok(())
    }
}

fn check_id(id: &str) -> Result<(), ServiceError> {
    let ok = !id.is_empty()
        && id.len() <= 64
        && id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(ServiceError::invalid("id", "1 to 64 characters: letters, digits, '-' and '_'"))
    }
}

impl Planner {
    pub(super) fn mission(&self, id: &str) -> Result<Arc<Mission>, ServiceError> {
        self.missions
            .get(id)
            .map(|m| m.clone())
            .ok_or_else(|| ServiceError::NotFound(format!("no mission `{id}`")))
    }

    fn expire_missions(&self) {
        let ttl = self.limits.mission_ttl;
        self.missions.retain(|_, m| {
            let keep = m.idle_for() < ttl;
            if !keep {
                m.stop.cancel();
            }
            keep
        });
    }

    /// Creates a mission (and starts its simulation when asked); every field is checked first.
    pub fn create_mission(self: &Arc<Self>, spec: MissionSpec) -> Result<MissionInfo, ServiceError> {
        self.refuse_if_shutting_down()?;
        if let Some(id) = &spec.id {
            check_id(id)?;
        }
        let task = match spec.task.as_str() {
            "" | "coverage" => Task::Coverage,
            "exploration" => Task::exploration(),
            other => {
                return Err(ServiceError::invalid(
                    "task",
                    format!("unknown task `{other}` (coverage or exploration)"),
                ));
            }
        };
        let controller = if spec.controller.is_empty() { "gnn".to_string() } else { spec.controller.clone() };
        if !MISSION_CONTROLLERS.contains(&controller.as_str()) {
            return Err(ServiceError::invalid(
                "controller",
                format!("unknown controller `{controller}` (one of {})", MISSION_CONTROLLERS.join(", ")),
            ));
        }
        let model = if spec.model.is_empty() {
            let task_default = crate::gnn::ShippedModel::default_for(task.name()).name;
            // The server's default model answers when it serves this task; else the task's default.
            let default = &self.models[self.default_model];
            if default.task == task.name() { default.name.clone() } else { task_default.to_string() }
        } else {
            spec.model.clone()
        };
        let model_index = self.model_index(Some(&model), None)?;
        let sim_steps = match spec.simulate {
            None => None,
            Some(s) => {
                if !(s.tick_hz.is_finite() && s.tick_hz >= 0.1 && s.tick_hz <= self.limits.max_tick_hz) {
                    return Err(ServiceError::invalid(
                        "simulate.tick_hz",
                        format!("{} steps per second; must be 0.1 to {}", s.tick_hz, self.limits.max_tick_hz),
                    ));
                }
                let steps = if s.horizon == 0 { DEFAULT_SIM_STEPS } else { s.horizon };
                if steps > self.limits.max_sim_steps {
                    return Err(ServiceError::invalid(
                        "simulate.horizon",
                        format!("{steps} steps, the limit is {}", self.limits.max_sim_steps),
                    ));
                }
                Some((steps, s.tick_hz))
            }
        };
        let snapshot = Arc::new(spec.snapshot.validate(&self.limits)?);
        let sim = match sim_steps {
            None => None,
            Some((steps, _)) => {
                let interest: Vec<u32> = (0..snapshot.len() as u32)
                    .filter(|&v| snapshot.is_interest(v) && !snapshot.robot_waypoints().contains(&v))
                    .collect();
                let scenario = Scenario::new(
                    "mission".into(),
                    "service".into(),
                    snapshot.graph_arc().clone(),
                    snapshot.robot_waypoints().to_vec(),
                    interest,
                    steps,
                )
                .map_err(|e| ServiceError::invalid("snapshot", e.to_string()))?;
                let sim = Simulator::new(&scenario, task)
                    .map_err(|e| ServiceError::invalid("snapshot", e.to_string()))?;
                let mut ctrl: Box<dyn Controller> = match controller.as_str() {
                    "greedy" => Box::new(Greedy::new(None)),
                    "greedy-claim" => Box::new(Greedy::with_claims(None)),
                    // A copy of the loaded weights: the simulation owns its controller and workspace.
                    _ => Box::new(GnnController::new(
                        format!("gnn({model})"),
                        (*self.models[model_index].kernel).clone(),
                    )),
                };
                ctrl.reset(0, steps);
                Some(SimState { scenario, task, sim, controller: ctrl, initial: snapshot.clone() })
            }
        };
        self.expire_missions();
        if self.missions.len() >= self.limits.max_missions {
            return Err(ServiceError::ResourceExhausted(format!(
                "{} missions, the limit; delete one or wait {} s for idle ones to expire",
                self.limits.max_missions,
                self.limits.mission_ttl.as_secs()
            )));
        }
        let id = match &spec.id {
            Some(id) => id.clone(),
            None => self.new_id("mission"),
        };
        let mission = Arc::new(Mission {
            id: id.clone(),
            task,
            controller,
            model,
            simulated: sim.is_some(),
            repeat: spec.repeat && sim.is_some(),
            tracker: Mutex::new(Tracker::new(&id, &snapshot)),
            events: broadcast::channel(64).0,
            stop: self.shutdown.child_token(),
        });
        match self.missions.entry(id.clone()) {
            dashmap::Entry::Occupied(_) => {
                return Err(ServiceError::invalid("id", format!("a mission `{id}` already exists")));
            }
            dashmap::Entry::Vacant(v) => {
                v.insert(mission.clone());
            }
        }
        if let (Some(state), Some((_, tick_hz))) = (sim, sim_steps) {
            tokio::spawn(simulate(self.clone(), mission.clone(), state, tick_hz, spec.repeat));
        }
        Ok(mission.info())
    }

    /// The mission's state now.
    pub fn get_mission(&self, id: &str) -> Result<MissionInfo, ServiceError> {
        Ok(self.mission(id)?.info())
    }

    /// Every mission, by id.
    pub fn list_missions(&self) -> Vec<MissionInfo> {
        self.expire_missions();
        let mut all: Vec<MissionInfo> = self.missions.iter().map(|m| m.info()).collect();
        all.sort_by(|a, b| a.id.cmp(&b.id));
        all
    }

    /// Removes the mission, stops its simulation and ends its watchers' streams with a `deleted` event.
    pub fn delete_mission(&self, id: &str) -> Result<MissionInfo, ServiceError> {
        let (_, mission) =
            self.missions.remove(id).ok_or_else(|| ServiceError::NotFound(format!("no mission `{id}`")))?;
        mission.stop.cancel();
        let event = {
            let mut t = mission.lock();
            t.last.status = MissionStatus::Deleted;
            t.last.newly_visited.clear();
            t.last.clone()
        };
        mission.publish(event);
        Ok(mission.info())
    }

    /// The mission's state now, then one event per step, until it completes, fails or is deleted, or
    /// the server shuts down.
    pub fn watch_mission(&self, id: &str) -> Result<mpsc::Receiver<MissionEvent>, ServiceError> {
        let mission = self.mission(id)?;
        // Subscribe before reading the state, so no step falls between the two.
        let mut events = mission.events.subscribe();
        let first = mission.lock().last.clone();
        let shutdown = self.shutdown.clone();
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(async move {
            let mut last_step = first.step;
            let mut last_status = first.status;
            if tx.send(first).await.is_err() {
                return;
            }
            loop {
                let event = tokio::select! {
                    e = events.recv() => e,
                    () = shutdown.cancelled() => break,
                    () = tx.closed() => break,
                };
                match event {
                    // A slow watcher skips steps rather than holding the mission back.
                    Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(broadcast::error::RecvError::Closed) => break,
                    Ok(e) => {
                        // Already sent as the first item (or an older step): skip.
                        if e.step <= last_step && e.status == last_status && e.step != 0 {
                            continue;
                        }
                        last_step = e.step;
                        last_status = e.status;
                        let end = matches!(e.status, MissionStatus::Deleted | MissionStatus::Failed)
                            || (e.status == MissionStatus::Completed && !mission.repeat);
                        if tx.send(e).await.is_err() || end {
                            break;
                        }
                    }
                }
            }
        });
        Ok(rx)
    }
}

/// Steps a simulated mission at `tick_hz` on the worker pool until it completes, is deleted or the server
/// shuts down; with `repeat`, starts over a few seconds after each episode.
async fn simulate(planner: Arc<Planner>, mission: Arc<Mission>, state: SimState, tick_hz: f64, repeat: bool) {
    let state = Arc::new(Mutex::new(state));
    let mut ticks = tokio::time::interval(Duration::from_secs_f64(1.0 / tick_hz));
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = ticks.tick() => {}
            () = mission.stop.cancelled() => return,
        }
        let (tx, rx) = oneshot::channel();
        let st = state.clone();
        planner.pool.spawn(move || {
            let mut s = st.lock().unwrap_or_else(PoisonError::into_inner);
            let _ = tx.send(s.step());
        });
        let outcome = match rx.await {
            Ok(o) => o,
            Err(_) => Err("a worker stopped".to_string()),
        };
        if mission.stop.is_cancelled() {
            return;
        }
        let event = match outcome {
            Ok((robots, out_of_steps)) => mission.lock().step(robots, None, out_of_steps),
            Err(reason) => {
                tracing::warn!(mission = %mission.id, %reason, "simulated mission failed");
                let mut t = mission.lock();
                t.last.status = MissionStatus::Failed;
                t.last.clone()
            }
        };
        let status = event.status;
        mission.publish(event);
        match status {
            MissionStatus::Active => {}
            MissionStatus::Completed if repeat => {
                tokio::select! {
                    () = tokio::time::sleep(Duration::from_secs(3)) => {}
                    () = mission.stop.cancelled() => return,
                }
                let st = state.clone();
                let restarted = tokio::task::spawn_blocking(move || {
                    let mut s = st.lock().unwrap_or_else(PoisonError::into_inner);
                    s.restart().map(|()| s.initial.clone())
                })
                .await;
                let Ok(Ok(initial)) = restarted else { return };
                let fresh = Tracker::new(&mission.id, &initial);
                let first = fresh.last.clone();
                *mission.lock() = fresh;
                mission.publish(first);
            }
            _ => return,
        }
    }
}

/// The `--demo` mission: 10 robots covering the built-in city with the GNN, simulated at `tick_hz` and
/// started over after each episode, so that a new user sees progress at once.
pub fn demo_spec(tick_hz: f64) -> Result<MissionSpec, ServiceError> {
    use crate::core::map::{CITY_PERIMETER, CityOptions, GridOptions, city_grid};
    use crate::core::sim::{EpisodeOptions, generate_scenario};
    let internal = |e: crate::core::CoreError| ServiceError::Internal(format!("demo map: {e}"));
    let grid = city_grid(&CityOptions::default()).map_err(internal)?;
    let graph = grid
        .to_graph(&GridOptions { perimeter: Some(CITY_PERIMETER), largest_component: true })
        .map_err(internal)?
        .graph;
    let options = EpisodeOptions { robots: 10, horizon: 200, ..EpisodeOptions::default() };
    let scenario = generate_scenario(&graph, &options, 1, "demo".into(), "city".into()).map_err(internal)?;
    let start = Simulator::new(&scenario, Task::Coverage).map_err(internal)?.snapshot();
    let snapshot = SnapshotInput::from(&start);
    Ok(MissionSpec {
        id: Some("demo".into()),
        snapshot,
        task: "coverage".into(),
        controller: "gnn".into(),
        model: String::new(),
        simulate: Some(SimulateSpec { tick_hz, horizon: options.horizon }),
        repeat: true,
    })
}
