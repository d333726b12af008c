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

use super::api::{Planner, ServiceError, SnapshotInput, quoted};
use super::budget::{Reservation, mib};
use crate::control::{Controller, Greedy};
use crate::core::{Scenario, Simulator, Snapshot, Task};
use crate::gnn::GnnController;

/// Controllers a simulated mission can run.
pub const MISSION_CONTROLLERS: &[&str] = &["gnn", "greedy", "greedy-claim"];

/// Missions on a `ListMissions` page when the request gives no page size.
pub const DEFAULT_PAGE_SIZE: usize = 50;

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

/// Bytes one tracked interest id costs (it sits in the interest set and, once visited, the visited set).
const BYTES_PER_INTEREST: usize = 64;

/// The memory a mission holds, estimated before it is created: its tracker, and for a simulated mission
/// the graph, the simulator and the controller's workspace (the GNN's K-hop cone can span the graph).
fn mission_bytes(snapshot: &Snapshot, interest: usize, simulated: bool, gnn: bool) -> usize {
    let (n, e, r) = (snapshot.len(), snapshot.graph().num_edges(), snapshot.num_robots());
    let tracker = 1024 + r * 64 + interest * BYTES_PER_INTEREST;
    if !simulated {
        return tracker;
    }
    let graph_and_sim = n * 96 + e * 32 + r * 64;
    // Node and edge latents (16 floats), the observation graph's features and the cone's renumbering.
    let controller = if gnn { n * 16 * 4 * 3 + e * 2 * 16 * 4 + n * 64 + e * 32 } else { n * 16 };
    tracker + graph_and_sim + controller
}

#[derive(Debug)]
struct Tracker {
    interest: HashSet<u64>,
    visited: HashSet<u64>,
    /// The robots' start waypoints: visited at step 0 without reward, so never interest afterwards.
    starts: HashSet<u64>,
    /// The mission's share of the mission memory budget; grows as snapshots add interest waypoints.
    memory: Reservation,
    /// Interest ids `memory` has room for.
    interest_room: usize,
    last: MissionEvent,
    updated: Instant,
}

impl Tracker {
    fn new(id: &str, snapshot: &Snapshot, memory: Reservation) -> Self {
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
        let interest_room = interest.len();
        Self {
            interest,
            visited: HashSet::new(),
            starts: on,
            memory,
            interest_room,
            last,
            updated: Instant::now(),
        }
    }

    /// Interest waypoints of `snap` the mission does not track yet.
    fn new_interest(&self, snap: &Snapshot) -> usize {
        (0..snap.len() as u32)
            .filter(|&v| snap.is_interest(v))
            .map(|v| snap.id(v))
            .filter(|id| !self.interest.contains(id) && !self.starts.contains(id))
            .count()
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
                    // Admission (`Mission::admit`) reserved room for these; the cap holds even if two
                    // updates raced past it.
                    let room = self.interest.len() < self.interest_room;
                    if room && !self.visited.contains(&id) && !self.starts.contains(&id) {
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

impl Tracker {
    /// Starts the episode over from `snapshot`, keeping the mission's reservation.
    fn restart(&mut self, snapshot: &Snapshot) {
        let id = self.last.mission_id.clone();
        let empty = self.memory.empty();
        let memory = std::mem::replace(&mut self.memory, empty);
        let room = self.interest_room;
        *self = Self::new(&id, snapshot, memory);
        self.interest_room = self.interest_room.max(room);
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
        let state = self.lock().last.clone();
        self.info_with(state)
    }

    /// The list view: the state without robot positions and the step's new visits, so that a page of
    /// large missions stays small.
    fn summary(&self) -> MissionInfo {
        let state = {
            let t = self.lock();
            MissionEvent {
                robots: Vec::new(),
                newly_visited: Vec::new(),
                mission_id: t.last.mission_id.clone(),
                ..t.last
            }
        };
        self.info_with(state)
    }

    fn info_with(&self, state: MissionEvent) -> MissionInfo {
        MissionInfo {
            id: self.id.clone(),
            task: self.task.name().to_string(),
            controller: self.controller.clone(),
            model: self.model.clone(),
            simulated: self.simulated,
            state,
        }
    }

    fn publish(&self, event: MissionEvent) {
        // No watcher is not an error.
        let _ = self.events.send(event);
    }

    /// Checks, before a NextActions call computes anything, that `snapshot` may update this mission: the
    /// interest waypoints it adds fit the per-mission cap and the mission memory budget (which it then
    /// holds). A refusal changes nothing.
    pub(super) fn admit(&self, snapshot: &Snapshot, max_interest: usize) -> Result<(), ServiceError> {
        let mut t = self.lock();
        let new = t.new_interest(snapshot);
        if new == 0 {
            return Ok(());
        }
        let total = t.interest.len() + new;
        if total > max_interest {
            return Err(ServiceError::invalid(
                "snapshot.waypoints",
                format!(
                    "{new} new interest waypoints would make mission `{}` track {total}, over the \
                     max_mission_interest of {max_interest}",
                    self.id
                ),
            ));
        }
        let room = t.interest_room.saturating_sub(t.interest.len());
        let more = new.saturating_sub(room);
        if more > 0 {
            t.memory.grow(more * BYTES_PER_INTEREST).map_err(|_| {
                ServiceError::ResourceExhausted(
                    "the mission memory budget (max_mission_memory) is spent; delete missions or retry later"
                        .into(),
                )
            })?;
            t.interest_room += more;
        }
        Ok(())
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
            .ok_or_else(|| ServiceError::NotFound(format!("no mission `{}`", quoted(id))))
    }

    fn expire_missions(&self) {
        let ttl = self.limits.mission_ttl;
        self.missions.retain(|_, m| {
            let keep = m.idle_for() < ttl;
            if !keep {
                m.stop.cancel();
                let mut t = m.lock();
                t.memory = t.memory.empty();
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
        let mut on_robot = vec![false; snapshot.len()];
        for &w in snapshot.robot_waypoints() {
            on_robot[w as usize] = true;
        }
        let interest: Vec<u32> = (0..snapshot.len() as u32)
            .filter(|&v| snapshot.is_interest(v) && !on_robot[v as usize])
            .collect();
        if interest.len() > self.limits.max_mission_interest {
            return Err(ServiceError::invalid(
                "snapshot.waypoints",
                format!(
                    "{} interest waypoints, over the max_mission_interest of {}",
                    interest.len(),
                    self.limits.max_mission_interest
                ),
            ));
        }
        let need = mission_bytes(&snapshot, interest.len(), sim_steps.is_some(), controller == "gnn");
        let memory = self.mission_memory.try_reserve(need).map_err(|_| {
            ServiceError::ResourceExhausted(format!(
                "this mission needs about {} MiB; the mission memory budget (max_mission_memory, {} MiB) has \
                 {} MiB left: delete missions or retry later",
                mib(need),
                mib(self.mission_memory.limit()),
                mib(self.mission_memory.limit().saturating_sub(self.mission_memory.used()))
            ))
        })?;
        let sim = match sim_steps {
            None => None,
            Some((steps, _)) => {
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
            tracker: Mutex::new(Tracker::new(&id, &snapshot, memory)),
            events: broadcast::channel(64).0,
            stop: self.shutdown.child_token(),
        });
        match self.missions.entry(id.clone()) {
            dashmap::Entry::Occupied(_) => {
                return Err(ServiceError::AlreadyExists(format!("a mission `{id}` already exists")));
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

    /// One page of missions by id, without robot positions (see [`Planner::get_mission`] for those):
    /// at most `page_size` of them (0: [`DEFAULT_PAGE_SIZE`]; larger than `max_page_size`: that), after
    /// the mission `page_token` names (empty: from the first). Returns the page and the next page's
    /// token, empty after the last page.
    pub fn list_missions(
        &self,
        page_size: usize,
        page_token: &str,
    ) -> Result<(Vec<MissionInfo>, String), ServiceError> {
        let after = match page_token {
            "" => None,
            token => {
                let id = token.strip_prefix("after:").filter(|id| check_id(id).is_ok()).ok_or_else(|| {
                    ServiceError::invalid("page_token", "not a token from an earlier ListMissions page")
                })?;
                Some(id)
            }
        };
        let size =
            if page_size == 0 { DEFAULT_PAGE_SIZE } else { page_size }.min(self.limits.max_page_size).max(1);
        self.expire_missions();
        let mut ids: Vec<String> = self
            .missions
            .iter()
            .map(|m| m.key().clone())
            .filter(|id| after.is_none_or(|a| id.as_str() > a))
            .collect();
        ids.sort_unstable();
        let more = ids.len() > size;
        ids.truncate(size);
        let page: Vec<MissionInfo> =
            ids.iter().filter_map(|id| self.missions.get(id).map(|m| m.summary())).collect();
        let next = match (more, ids.last()) {
            (true, Some(last)) => format!("after:{last}"),
            _ => String::new(),
        };
        Ok((page, next))
    }

    /// Removes the mission, stops its simulation and ends its watchers' streams with a `deleted` event.
    pub fn delete_mission(&self, id: &str) -> Result<MissionInfo, ServiceError> {
        let (_, mission) = self
            .missions
            .remove(id)
            .ok_or_else(|| ServiceError::NotFound(format!("no mission `{}`", quoted(id))))?;
        mission.stop.cancel();
        let event = {
            let mut t = mission.lock();
            // Free its share of the budget now, not when the last watcher or the simulation lets go.
            t.memory = t.memory.empty();
            t.last.status = MissionStatus::Deleted;
            t.last.newly_visited.clear();
            t.last.clone()
        };
        mission.publish(event);
        Ok(mission.info())
    }

    /// The mission's state now, then one event per step, until it completes, fails or is deleted, or
    /// the server shuts down.
    /// When the server shuts down, the last item is `Unavailable`, so clients know to reconnect elsewhere.
    pub fn watch_mission(
        &self,
        id: &str,
    ) -> Result<mpsc::Receiver<Result<MissionEvent, ServiceError>>, ServiceError> {
        let mission = self.mission(id)?;
        // Subscribe before reading the state, so no step falls between the two.
        let mut events = mission.events.subscribe();
        let first = mission.lock().last.clone();
        let shutdown = self.shutdown.clone();
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(async move {
            let mut last_step = first.step;
            let mut last_status = first.status;
            if tx.send(Ok(first)).await.is_err() {
                return;
            }
            loop {
                let event = tokio::select! {
                    e = events.recv() => e,
                    () = shutdown.cancelled() => {
                        let why = "the server is shutting down; reconnect to another replica or retry later";
                        let _ = tx.send(Err(ServiceError::Unavailable(why.into()))).await;
                        break;
                    }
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
                        if tx.send(Ok(e)).await.is_err() || end {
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
        planner.sim_pool.spawn(move || {
            let mut s = st.lock().unwrap_or_else(PoisonError::into_inner);
            let _ = tx.send(s.step());
        });
        planner.metrics.observe_sim_step();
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
                let (tx, rx) = oneshot::channel();
                planner.sim_pool.spawn(move || {
                    let mut s = st.lock().unwrap_or_else(PoisonError::into_inner);
                    let _ = tx.send(s.restart().map(|()| s.initial.clone()));
                });
                let Ok(Ok(initial)) = rx.await else { return };
                let first = {
                    let mut t = mission.lock();
                    t.restart(&initial);
                    t.last.clone()
                };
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
