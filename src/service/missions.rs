//! Missions: one team's progress on one site. A mission tracks which interest waypoints were visited,
//! either from the snapshots of NextActions calls that carry its id or from the server's own simulator
//! (`simulate`), and streams one event per step to its watchers.
//!
//! Durable state: with a durable store (`--store`), a mission's creation, every step and its deletion are
//! written through before they are acknowledged (a driven step whose write fails is undone and the call
//! answers `UNAVAILABLE`). On start, [`MissionRegistry::restore`] brings every stored mission back: a
//! driven one from its stored sets, a simulated one by replaying its deterministic episode to the stored
//! step, then ticking on.
//!
//! Shared state: with a shared store (PostgreSQL, [`super::store::SharedStore`]) every replica serves
//! every mission. Its map here is a cache: a mission it has not seen is read from its row, a driven step
//! takes the row's lock and first catches up with what other replicas stored, reads (`get`, `list`) and
//! watchers read the rows and the event log, woken by the store's change notifications. A simulated
//! mission runs on the replica that holds its lease; when that replica dies, another takes the lease and
//! replays the episode to the stored step.
//!
//! Visits: a waypoint counts as visited once a robot stands on it in a snapshot (or a simulated step),
//! or once a snapshot reports a known interest waypoint as no longer of interest. Interest waypoints that
//! first appear in later snapshots (exploration) join the mission's interest set.

use std::collections::HashSet;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

use dashmap::DashMap;
use serde::{Deserialize, Serialize};

use super::budget::{MemoryBudget, Reservation, mib};
use super::engine::{Engine, LoadedModel, SnapshotInput};
use super::error::{ServiceError, check_name, quoted};
use super::limits::Limits;
use super::store::{Change, MissionRow, Store, StoredSnapshot, decode, encode};
use crate::control::{Controller, ControllerKind};
use crate::core::continuous::{ContinuousSimulator, TimeOptions};
use crate::core::{Scenario, Simulator, Snapshot, Task, TaskKind};
use crate::registry::{ControllerSpec, build_controller};

/// Controllers a simulated mission can run.
pub const MISSION_CONTROLLERS: [ControllerKind; 3] =
    [ControllerKind::Gnn, ControllerKind::Greedy, ControllerKind::GreedyClaim];

/// Missions on a `ListMissions` page when the request gives no page size.
pub const DEFAULT_PAGE_SIZE: usize = 50;

/// Steps a simulated mission runs when the request gives none.
pub const DEFAULT_SIM_STEPS: u32 = 200;

/// Where a mission is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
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

/// One step of a mission (also its current state).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
    /// Exploration missions the server simulates: waypoints discovered in this step (the first event of
    /// an episode: those known at its start). Empty otherwise: in coverage every waypoint is known, and
    /// a driven mission's fleet says what it knows in its snapshots.
    #[serde(default)]
    pub newly_discovered: Vec<u64>,
    /// The mission's status after this step.
    pub status: MissionStatus,
    /// Its number in the mission's event log (1 at creation, one more per event).
    #[serde(default)]
    pub event_id: u64,
    /// Continuous-time simulated missions: each robot's motion, beside `robots` (whose waypoint is then
    /// the one it stands on or last left); empty otherwise.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub motion: Vec<RobotMotion>,
}

/// Where a robot of a continuous-time mission is: its position, interpolated along the edge it crosses,
/// and the waypoint it is committed to while it does.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotMotion {
    /// Position in metres.
    pub position: [f64; 2],
    /// In transit: the waypoint id it heads for.
    pub committed_to: Option<u64>,
}

impl MissionEvent {
    /// Forgets what the last step changed: for an event that changes nothing (a deletion, a failure)
    /// and for list views.
    fn clear_changes(&mut self) {
        self.newly_visited.clear();
        self.newly_discovered.clear();
    }
}

/// What a client asks for.
#[derive(Debug, Clone)]
pub struct MissionSpec {
    /// A client-chosen id (letters, digits, `-`, `_`; at most 64); `None`: the server picks one.
    pub id: Option<String>,
    /// The initial snapshot (for a simulated mission: the whole site).
    pub snapshot: SnapshotInput,
    /// The task.
    pub task: TaskKind,
    /// One of [`MISSION_CONTROLLERS`].
    pub controller: ControllerKind,
    /// The model for the GNN (`None`: the task's default).
    pub model: Option<String>,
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
    /// Steps to run (`None`: [`DEFAULT_SIM_STEPS`]).
    pub horizon: Option<u32>,
    /// Continuous time: `(speed in m/s, decisions per simulated second)`; a step is then one tick of
    /// the decision loop, and the simulation runs `tick_hz / decision_hz` times real time.
    pub continuous: Option<(f64, f64)>,
}

/// The most decisions per simulated second a continuous-time mission may ask for.
pub const MAX_DECISION_HZ: f64 = 100.0;

/// A simulated mission's checked plan: steps, steps per second, and continuous time.
#[derive(Debug, Clone, Copy, PartialEq)]
struct SimPlan {
    steps: u32,
    tick_hz: f64,
    continuous: Option<(f64, f64)>,
}

/// A mission as clients see it.
#[derive(Debug, Clone)]
pub struct MissionInfo {
    /// Its id.
    pub id: String,
    /// The task.
    pub task: TaskKind,
    /// The controller.
    pub controller: ControllerKind,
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
    let tracker = tracker_bytes(r, interest);
    if !simulated {
        return tracker;
    }
    let graph_and_sim = n * 96 + e * 32 + r * 64;
    // Node and edge latents (16 floats), the observation graph's features and the cone's renumbering.
    let controller = if gnn { n * 16 * 4 * 3 + e * 2 * 16 * 4 + n * 64 + e * 32 } else { n * 16 };
    tracker + graph_and_sim + controller
}

/// The memory of a mission's tracker alone (a driven mission).
fn tracker_bytes(robots: usize, interest: usize) -> usize {
    1024 + robots * 64 + interest * BYTES_PER_INTEREST
}

#[derive(Debug)]
struct Tracker {
    interest: HashSet<u64>,
    visited: HashSet<u64>,
    /// A simulated exploration: the waypoints discovered so far (empty otherwise).
    discovered: HashSet<u64>,
    /// The robots' start waypoints: visited at step 0 without reward, so never interest afterwards.
    starts: HashSet<u64>,
    /// The mission's share of the mission memory budget; grows as snapshots add interest waypoints.
    memory: Reservation,
    /// Interest ids `memory` has room for.
    interest_room: usize,
    last: MissionEvent,
    updated: Instant,
}

/// What a step changed, so that it can be undone when its write to the store fails.
struct Undo {
    last: MissionEvent,
    added_interest: Vec<u64>,
}

/// A mission's progress as stored: the tracked sets (sorted, so the row is deterministic) and the last
/// event.
#[derive(Serialize, Deserialize)]
struct StoredProgress {
    interest: Vec<u64>,
    visited: Vec<u64>,
    #[serde(default)]
    discovered: Vec<u64>,
    starts: Vec<u64>,
    interest_room: usize,
    last: MissionEvent,
}

/// What a mission was created with, without its snapshot: what reads need.
#[derive(Deserialize)]
struct SpecHead {
    task: String,
    controller: String,
    model: String,
    simulate: Option<(u32, f64)>,
    repeat: bool,
}

/// What a mission was created with, as stored (the snapshot only for a simulated one, which replays
/// from it).
#[derive(Serialize, Deserialize)]
struct StoredSpec {
    task: String,
    controller: String,
    model: String,
    /// `(steps, tick_hz)`.
    simulate: Option<(u32, f64)>,
    repeat: bool,
    snapshot: Option<StoredSnapshot>,
    /// Continuous time: `(speed, decision_hz)`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    continuous: Option<(f64, f64)>,
}

fn sorted(set: &HashSet<u64>) -> Vec<u64> {
    let mut v: Vec<u64> = set.iter().copied().collect();
    v.sort_unstable();
    v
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
            newly_discovered: Vec::new(),
            motion: Vec::new(),
            status: if interest.is_empty() { MissionStatus::Completed } else { MissionStatus::Active },
            event_id: 1,
        };
        let interest_room = interest.len();
        Self {
            interest,
            visited: HashSet::new(),
            discovered: HashSet::new(),
            starts: on,
            memory,
            interest_room,
            last,
            updated: Instant::now(),
        }
    }

    fn progress_json(&self) -> String {
        encode(&StoredProgress {
            interest: sorted(&self.interest),
            visited: sorted(&self.visited),
            discovered: sorted(&self.discovered),
            starts: sorted(&self.starts),
            interest_room: self.interest_room,
            last: self.last.clone(),
        })
    }

    /// A tracker as stored, holding `memory`.
    fn from_stored(p: StoredProgress, memory: Reservation) -> Self {
        Self {
            interest: p.interest.into_iter().collect(),
            visited: p.visited.into_iter().collect(),
            discovered: p.discovered.into_iter().collect(),
            starts: p.starts.into_iter().collect(),
            interest_room: p.interest_room,
            memory,
            last: p.last,
            updated: Instant::now(),
        }
    }

    /// Catches up with progress another replica stored, keeping this copy's reservation (grown, as far
    /// as the budget allows, to the stored interest room).
    fn reload(&mut self, p: StoredProgress) {
        let empty = self.memory.empty();
        let memory = std::mem::replace(&mut self.memory, empty);
        let room = self.interest_room;
        *self = Self::from_stored(p, memory);
        if self.interest_room > room {
            // Best effort: the replica that admitted the interest holds its share.
            let _ = self.memory.grow((self.interest_room - room) * BYTES_PER_INTEREST);
        }
    }

    /// A simulated exploration's start: what the robots discover where they stand.
    fn discover_start(&mut self, ids: Vec<u64>) {
        self.discovered = ids.iter().copied().collect();
        self.last.newly_discovered = ids;
    }

    /// The state now as a watch's first event: with every waypoint visited and discovered so far, so
    /// that a new watcher can draw the mission from it.
    fn state_now(&self) -> MissionEvent {
        MissionEvent {
            newly_visited: sorted(&self.visited),
            newly_discovered: sorted(&self.discovered),
            ..self.last.clone()
        }
    }

    /// Takes back a step (its write to the store failed).
    fn undo(&mut self, undo: Undo) {
        for id in &self.last.newly_visited {
            self.visited.remove(id);
        }
        for id in &undo.added_interest {
            self.interest.remove(id);
        }
        self.last = undo.last;
    }

    /// Interest waypoints of `snap` the mission does not track yet.
    fn new_interest(&self, snap: &Snapshot) -> usize {
        (0..snap.len() as u32)
            .filter(|&v| snap.is_interest(v))
            .map(|v| snap.id(v))
            .filter(|id| !self.interest.contains(id) && !self.starts.contains(id))
            .count()
    }

    /// Applies one step: where the robots stand now and, for a fleet snapshot, the waypoints it knows
    /// (for a simulated one, those the simulator discovered).
    fn step(
        &mut self,
        robots: Vec<(u64, u64)>,
        known: Option<&Snapshot>,
        (discovered, motion): (Vec<u64>, Vec<RobotMotion>),
        out_of_steps: bool,
    ) -> (MissionEvent, Undo) {
        let mut newly = Vec::new();
        let mut added_interest = Vec::new();
        if let Some(snap) = known {
            for v in 0..snap.len() as u32 {
                let id = snap.id(v);
                if snap.is_interest(v) {
                    // Admission (`Mission::admit`) reserved room for these; the cap holds even if two
                    // updates raced past it.
                    let room = self.interest.len() < self.interest_room;
                    if room
                        && !self.visited.contains(&id)
                        && !self.starts.contains(&id)
                        && self.interest.insert(id)
                    {
                        added_interest.push(id);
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
        self.discovered.extend(discovered.iter().copied());
        let visited = self.visited.len();
        let remaining = self.interest.len() - visited;
        let status =
            if remaining == 0 || out_of_steps { MissionStatus::Completed } else { MissionStatus::Active };
        let before = self.last.clone();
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
            newly_discovered: discovered,
            status,
            event_id: before.event_id + 1,
            motion,
        };
        self.updated = Instant::now();
        (self.last.clone(), Undo { last: before, added_interest })
    }
}

impl Tracker {
    /// Starts the episode over from `snapshot`, keeping the mission's reservation.
    fn restart(&mut self, snapshot: &Snapshot) {
        let id = self.last.mission_id.clone();
        let empty = self.memory.empty();
        let memory = std::mem::replace(&mut self.memory, empty);
        let (room, event_id) = (self.interest_room, self.last.event_id);
        *self = Self::new(&id, snapshot, memory);
        self.interest_room = self.interest_room.max(room);
        self.last.event_id = event_id + 1;
    }
}

/// `(robot id, waypoint id)` of every robot where it last stood: a robot in transit has not visited the
/// waypoint it is committed to yet.
fn robot_positions(snapshot: &Snapshot) -> Vec<(u64, u64)> {
    snapshot
        .robot_ids()
        .iter()
        .enumerate()
        .map(|(r, &id)| (id, snapshot.id(snapshot.robot_standing(r))))
        .collect()
}

/// One stored mission.
#[derive(Debug)]
pub struct Mission {
    id: String,
    task: Task,
    controller: ControllerKind,
    /// The model name that answers its NextActions calls.
    model: String,
    simulated: bool,
    repeat: bool,
    tracker: Mutex<Tracker>,
    events: broadcast::Sender<MissionEvent>,
    stop: CancellationToken,
    store: Arc<dyn Store>,
    /// With a shared store: this replica runs its simulation, holding its lease.
    leased: bool,
    /// The snapshot it was created with (empty for a mission stored before sites were kept).
    site: Arc<SnapshotInput>,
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
                newly_discovered: Vec::new(),
                motion: Vec::new(),
                mission_id: t.last.mission_id.clone(),
                ..t.last
            }
        };
        self.info_with(state)
    }

    fn info_with(&self, state: MissionEvent) -> MissionInfo {
        MissionInfo {
            id: self.id.clone(),
            task: self.task.kind(),
            controller: self.controller,
            model: self.model.clone(),
            simulated: self.simulated,
            state,
        }
    }

    fn publish(&self, event: MissionEvent) {
        // No watcher is not an error.
        let _ = self.events.send(event);
    }

    /// The model that answers its NextActions calls that name none.
    pub fn model(&self) -> &str {
        &self.model
    }

    /// Checks, before a NextActions call computes anything, that `snapshot` may update this mission: the
    /// interest waypoints it adds fit the per-mission cap and the mission memory budget (which it then
    /// holds). A refusal changes nothing.
    pub fn admit(&self, snapshot: &Snapshot, max_interest: usize) -> Result<(), ServiceError> {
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

    /// A NextActions call for this mission succeeded on `snapshot`: the step is applied and, with a
    /// durable store, written; a failed write undoes the step and fails the call.
    pub fn observe_snapshot(&self, snapshot: &Snapshot) -> Result<(), ServiceError> {
        if let Some(shared) = self.store.shared() {
            return self.observe_shared(shared, snapshot);
        }
        let event = {
            let mut t = self.lock();
            if t.last.status != MissionStatus::Active {
                return Ok(());
            }
            let (event, undo) =
                t.step(robot_positions(snapshot), Some(snapshot), (Vec::new(), Vec::new()), false);
            if let Err(e) = self.persist(&t) {
                t.undo(undo);
                return Err(e.into());
            }
            event
        };
        self.publish(event);
        Ok(())
    }

    /// [`Self::observe_snapshot`] on a shared store: under the row's lock, after catching up with what
    /// other replicas stored, so that steps through any replicas apply one at a time.
    fn observe_shared(
        &self,
        shared: &dyn super::store::SharedStore,
        snapshot: &Snapshot,
    ) -> Result<(), ServiceError> {
        let mut t = self.lock();
        let (mut stepped, mut corrupt) = (None, None);
        let seen = t.last.event_id;
        let found = shared.step_mission(&self.id, seen, &mut |stored| {
            if let Some(json) = stored {
                match decode::<StoredProgress>("mission progress", json) {
                    Ok(p) => t.reload(p),
                    Err(e) => {
                        corrupt = Some(e);
                        return None;
                    }
                }
            }
            if t.last.status != MissionStatus::Active {
                return None;
            }
            let (event, undo) =
                t.step(robot_positions(snapshot), Some(snapshot), (Vec::new(), Vec::new()), false);
            let row = (t.progress_json(), event.event_id, encode(&event));
            stepped = Some((event, undo));
            Some(row)
        });
        if let Some(e) = corrupt {
            return Err(e.into());
        }
        match found {
            Ok(true) => {}
            Ok(false) => {
                return Err(ServiceError::NotFound(format!("no mission `{}`", quoted(&self.id))));
            }
            Err(e) => {
                if let Some((_, undo)) = stepped {
                    t.undo(undo);
                }
                return Err(e.into());
            }
        }
        drop(t);
        if let Some((event, _)) = stepped {
            self.publish(event);
        }
        Ok(())
    }

    /// Writes the tracker's progress and last event (a no-op without a durable store). Called under the
    /// tracker's lock, so the stored steps of one mission are in order.
    fn persist(&self, t: &Tracker) -> Result<(), super::store::StoreError> {
        if !self.store.is_durable() {
            return Ok(());
        }
        self.store.update_mission(&self.id, &t.progress_json(), t.last.event_id, &encode(&t.last))
    }

    /// [`Self::persist`] for the server's own steps (simulation), which no client waits on: a failure is
    /// logged and the next step's write carries the whole state again.
    fn persist_or_warn(&self, t: &Tracker) {
        if let Err(e) = self.persist(t) {
            tracing::warn!(mission = %self.id, error = %e, "mission step not stored");
        }
    }

    /// Stops its simulation and frees its share of the mission memory budget now, not when the last
    /// watcher or the simulation lets go of it.
    fn retire(&self) {
        self.stop.cancel();
        let mut t = self.lock();
        t.memory = t.memory.empty();
    }

    fn idle_for(&self) -> Duration {
        self.lock().updated.elapsed()
    }
}

/// A simulated mission's episode: in lock-step moves, or in continuous time.
enum Episode {
    Steps(Simulator),
    Continuous(ContinuousSimulator),
}

impl Episode {
    fn new(scenario: &Scenario, task: Task, time: Option<TimeOptions>) -> Result<Self, String> {
        Ok(match time {
            None => Self::Steps(Simulator::new(scenario, task).map_err(|e| e.to_string())?),
            Some(t) => {
                Self::Continuous(ContinuousSimulator::new(scenario, task, t).map_err(|e| e.to_string())?)
            }
        })
    }
}

/// The server-side episode of a simulated mission; lives on a worker thread while it steps.
struct SimState {
    scenario: Scenario,
    task: Task,
    time: Option<TimeOptions>,
    /// The median edge length, the length of a move for controllers that count moves (continuous time);
    /// fixed with the graph, so found once.
    edge: f64,
    sim: Episode,
    controller: Box<dyn Controller>,
    /// The mission's starting snapshot: its waypoint and robot ids, and what to start over from.
    initial: Arc<Snapshot>,
}

/// One simulated step: every robot's waypoint (user ids), in continuous time each robot's motion, and
/// whether the episode's steps are used up.
type SimStep = (Vec<(u64, u64)>, Vec<RobotMotion>, bool);

impl SimState {
    /// One step (in continuous time, one tick of the decision loop).
    fn step(&mut self) -> Result<SimStep, String> {
        // The simulator's dense indices are the starting snapshot's, so its ids map them back.
        let ids = self.initial.clone();
        let with_ids = |at: &mut dyn Iterator<Item = u32>| -> Vec<(u64, u64)> {
            ids.robot_ids().iter().zip(at).map(|(&r, p)| (r, ids.id(p))).collect()
        };
        match &mut self.sim {
            Episode::Steps(sim) => {
                let targets = self.controller.next_waypoints(&sim.snapshot()).map_err(|e| e.to_string())?;
                sim.step(&targets).map_err(|e| e.to_string())?;
                let robots = with_ids(&mut sim.positions().iter().copied());
                Ok((robots, Vec::new(), sim.steps_taken() >= sim.horizon()))
            }
            Episode::Continuous(sim) => {
                let deciding = sim.deciding();
                let mut targets: Vec<u64> = sim.motions().iter().map(|m| u64::from(m.to)).collect();
                if deciding.iter().any(|&d| d) {
                    self.controller.elapsed(sim.options().moves_in(sim.time(), self.edge));
                    let asked = self
                        .controller
                        .next_waypoints_for(&sim.snapshot(), &deciding)
                        .map_err(|e| e.to_string())?;
                    for (i, t) in asked.into_iter().enumerate().filter(|&(i, _)| deciding[i]) {
                        targets[i] = t;
                    }
                }
                sim.step(&targets).map_err(|e| e.to_string())?;
                let robots = with_ids(&mut sim.motions().iter().map(|m| m.from));
                let motion = (0..sim.motions().len())
                    .map(|i| {
                        let m = sim.motions()[i];
                        RobotMotion {
                            position: sim.position(i),
                            committed_to: (!m.is_standing()).then(|| ids.id(m.to)),
                        }
                    })
                    .collect();
                Ok((robots, motion, sim.tick() >= sim.ticks()))
            }
        }
    }

    /// The waypoints (user ids) the episode's start or its last step discovered.
    fn discovered(&self) -> Vec<u64> {
        let fresh = match &self.sim {
            Episode::Steps(sim) => sim.newly_discovered(),
            Episode::Continuous(sim) => sim.newly_discovered(),
        };
        fresh.iter().map(|&v| self.initial.id(v)).collect()
    }

    fn restart(&mut self) -> Result<(), String> {
        self.sim = Episode::new(&self.scenario, self.task, self.time)?;
        self.controller.reset(0, self.horizon_moves());
        Ok(())
    }

    /// The episode's horizon in moves, as controllers are reset with it: its steps, or in continuous
    /// time the moves along median edges that fit in its duration.
    fn horizon_moves(&self) -> u32 {
        match self.time {
            None => self.scenario.horizon(),
            Some(t) => t.moves_in(t.duration, self.edge),
        }
    }
}

fn check_id(id: &str) -> Result<(), ServiceError> {
    check_name("id", id, &['-', '_'])
}

/// A mission spec's model name and model, and its simulation.
type CheckedSpec = (String, Arc<LoadedModel>, Option<SimPlan>);

/// A mission ready to be stored: checked, priced and, when simulated, its episode built.
struct Prepared {
    task: Task,
    model: String,
    snapshot: Arc<Snapshot>,
    /// The snapshot as sent, kept as the mission's site.
    site: Arc<SnapshotInput>,
    interest: usize,
    sim: Option<(SimState, f64)>,
}

/// The missions: their store, the mission memory budget and their limits.
#[derive(Debug)]
pub struct MissionRegistry {
    engine: Arc<Engine>,
    missions: Arc<DashMap<String, Arc<Mission>>>,
    /// With a shared store: what wakes each mission's watchers here (the store's change notifications).
    wakers: Arc<DashMap<String, watch::Sender<()>>>,
    /// Held by every stored mission.
    memory: Arc<MemoryBudget>,
    limits: Limits,
}

impl MissionRegistry {
    /// An empty registry on `engine`, with the mission limits of its `Limits`.
    pub fn new(engine: Arc<Engine>) -> Self {
        let limits = engine.limits().clone();
        Self {
            memory: MemoryBudget::new("max_mission_memory", limits.max_mission_memory),
            missions: Arc::new(DashMap::new()),
            wakers: Arc::new(DashMap::new()),
            engine,
            limits,
        }
    }

    /// Missions stored now.
    pub fn len(&self) -> usize {
        self.missions.len()
    }

    /// No mission is stored.
    pub fn is_empty(&self) -> bool {
        self.missions.is_empty()
    }

    fn mission(&self, id: &str) -> Result<Arc<Mission>, ServiceError> {
        self.missions
            .get(id)
            .map(|m| m.clone())
            .ok_or_else(|| ServiceError::NotFound(format!("no mission `{}`", quoted(id))))
    }

    /// The mission here, or with a shared store read from its row (and kept here from then on).
    async fn cached_or_load(&self, id: &str) -> Result<Arc<Mission>, ServiceError> {
        if let Some(m) = self.missions.get(id) {
            return Ok(m.clone());
        }
        if !self.engine.is_shared() {
            return self.mission(id);
        }
        self.expire();
        let row = self.read_row(id).await?;
        let mission = self.restore_one(row, false).await?;
        Ok(self.missions.entry(id.to_string()).or_insert(mission).clone())
    }

    /// The stored row of mission `id` (a shared store).
    async fn read_row(&self, id: &str) -> Result<MissionRow, ServiceError> {
        let key = id.to_string();
        self.engine
            .shared(move |s| s.mission(&key))
            .await?
            .ok_or_else(|| ServiceError::NotFound(format!("no mission `{}`", quoted(id))))
    }

    /// The mission `id` as a NextActions call updates it: not a simulated one.
    pub async fn driven(&self, id: &str) -> Result<Arc<Mission>, ServiceError> {
        let m = self.cached_or_load(id).await?;
        if m.simulated {
            return Err(ServiceError::invalid(
                "mission_id",
                format!(
                    "mission `{}` is simulated by the server; it takes no NextActions updates",
                    quoted(id)
                ),
            ));
        }
        Ok(m)
    }

    /// The most interest waypoints one mission tracks.
    pub fn max_interest(&self) -> usize {
        self.limits.max_mission_interest
    }

    fn expire(&self) {
        let ttl = self.limits.mission_ttl;
        let mut expired = Vec::new();
        // With a shared store this map is a cache: a copy idle here may be busy elsewhere, so only the
        // copy goes (and the stored rows expire by their own update time, `SharedStore::sweep`).
        let shared = self.engine.is_shared();
        let ttl = if shared { ttl.min(Duration::from_secs(300)) } else { ttl };
        self.missions.retain(|id, m| {
            let keep = m.idle_for() < ttl || (m.leased && !m.stop.is_cancelled());
            if !keep {
                m.retire();
                expired.push(id.clone());
            }
            keep
        });
        let store = self.engine.store().clone();
        if store.is_durable() && !shared && !expired.is_empty() {
            // Best effort: a mission that stays stored is expired again after the next restart.
            tokio::task::spawn_blocking(move || {
                for id in expired {
                    if let Err(e) = store.delete_mission(&id) {
                        tracing::warn!(mission = %id, error = %e, "expired mission not removed from the store");
                    }
                }
            });
        }
    }

    /// Checks what needs no snapshot: id, controller, model and simulation settings. Returns the model
    /// (resolved now) and the simulated steps and rate.
    fn check_spec(&self, spec: &MissionSpec) -> Result<CheckedSpec, ServiceError> {
        if let Some(id) = &spec.id {
            check_id(id)?;
        }
        if !MISSION_CONTROLLERS.contains(&spec.controller) {
            let known: Vec<&str> = MISSION_CONTROLLERS.iter().map(|c| c.name()).collect();
            return Err(ServiceError::invalid(
                "controller",
                format!("{} cannot run a mission (one of {})", spec.controller.name(), known.join(", ")),
            ));
        }
        let model = match &spec.model {
            Some(model) => model.clone(),
            None => self.engine.default_model_for(spec.task),
        };
        let loaded = self.engine.model(Some(&model), None)?;
        let sim = match spec.simulate {
            None => None,
            Some(s) => {
                let max_hz = self.limits.max_tick_hz;
                if !(s.tick_hz.is_finite() && s.tick_hz >= 0.1 && s.tick_hz <= max_hz) {
                    return Err(ServiceError::invalid(
                        "simulate.tick_hz",
                        format!("{} steps per second; must be 0.1 to {max_hz}", s.tick_hz),
                    ));
                }
                let steps = s.horizon.unwrap_or(DEFAULT_SIM_STEPS);
                if steps == 0 || steps > self.limits.max_sim_steps {
                    return Err(ServiceError::invalid(
                        "simulate.horizon",
                        format!("{steps} steps; must be 1 to {}", self.limits.max_sim_steps),
                    ));
                }
                if let Some((speed, hz)) = s.continuous {
                    if !(speed.is_finite() && speed > 0.0) {
                        return Err(ServiceError::invalid(
                            "simulate.speed",
                            format!("{speed} m/s; must be above 0"),
                        ));
                    }
                    if !(hz.is_finite() && hz > 0.0 && hz <= MAX_DECISION_HZ) {
                        return Err(ServiceError::invalid(
                            "simulate.decision_hz",
                            format!(
                                "{hz} decisions per second; must be above 0 and at most {MAX_DECISION_HZ}"
                            ),
                        ));
                    }
                }
                Some(SimPlan { steps, tick_hz: s.tick_hz, continuous: s.continuous })
            }
        };
        Ok((model, loaded, sim))
    }

    /// Creates a mission (and starts its simulation when asked); every field is checked first, the
    /// snapshot and the simulation are built on the worker pool by `deadline`.
    pub async fn create(&self, spec: MissionSpec, deadline: Instant) -> Result<MissionInfo, ServiceError> {
        self.engine.refuse_if_shutting_down()?;
        let (model, loaded, sim_steps) = self.check_spec(&spec)?;
        let (limits, task, controller) = (self.limits.clone(), spec.task.task(), spec.controller);
        let input = spec.snapshot;
        let prepared = self
            .engine
            .run(deadline, move || {
                // Only a simulated GNN mission owns a copy of the weights; it is made on the pool.
                let gnn = controller == ControllerKind::Gnn && sim_steps.is_some();
                let kernel = gnn.then(|| loaded.kernel());
                prepare(input, &limits, task, controller, kernel, model, sim_steps)
            })
            .await??;
        let simulated = prepared.sim.is_some();
        let need = mission_bytes(
            &prepared.snapshot,
            prepared.interest,
            simulated,
            controller == ControllerKind::Gnn,
        );
        let memory = self.memory.try_reserve(need).map_err(|_| {
            ServiceError::ResourceExhausted(format!(
                "this mission needs about {} MiB; the mission memory budget (max_mission_memory, {} MiB) has \
                 {} MiB left: delete missions or retry later",
                mib(need),
                mib(self.memory.limit()),
                mib(self.memory.limit().saturating_sub(self.memory.used()))
            ))
        })?;
        self.expire();
        if self.missions.len() >= self.limits.max_missions {
            return Err(ServiceError::ResourceExhausted(format!(
                "{} missions, the limit; delete one or wait {} s for idle ones to expire",
                self.limits.max_missions,
                self.limits.mission_ttl.as_secs()
            )));
        }
        let id = match &spec.id {
            Some(id) => id.clone(),
            None => self.engine.new_id("mission"),
        };
        // Shared: the row decides (a copy here may be of a mission deleted elsewhere).
        let shared = self.engine.is_shared();
        if !shared && self.missions.contains_key(&id) {
            return Err(ServiceError::AlreadyExists(format!("a mission `{id}` already exists")));
        }
        let mut tracker = Tracker::new(&id, &prepared.snapshot, memory);
        if let Some((sim, _)) = &prepared.sim {
            tracker.discover_start(sim.discovered());
        }
        let store = self.engine.store().clone();
        if store.is_durable() {
            let stored = StoredSpec {
                task: spec.task.name().into(),
                controller: controller.name().into(),
                model: prepared.model.clone(),
                simulate: sim_steps.map(|s| (s.steps, s.tick_hz)),
                repeat: spec.repeat,
                snapshot: None,
                continuous: sim_steps.and_then(|s| s.continuous),
            };
            let (site, store, id) = (prepared.site.clone(), store.clone(), id.clone());
            // The row grows with the snapshot: encoded on the blocking thread that writes it, and the
            // tracker handed back.
            let (back, inserted) = self
                .engine
                .blocking(move || {
                    // The site is stored for every mission: a simulated one replays from it, and any
                    // is drawn from it.
                    let stored = StoredSpec { snapshot: Some(StoredSnapshot::from(&*site)), ..stored };
                    let row = MissionRow {
                        id,
                        spec: encode(&stored),
                        progress: tracker.progress_json(),
                        seq: tracker.last.event_id,
                    };
                    let mut inserted = store.insert_mission(&row, &encode(&tracker.last));
                    if let (Ok(()), Some(shared), true) = (&inserted, store.shared(), simulated) {
                        inserted = shared.hold_mission(&row.id);
                    }
                    (tracker, inserted)
                })
                .await?;
            tracker = back;
            inserted?;
        }
        let mission = Arc::new(Mission {
            id: id.clone(),
            task: prepared.task,
            controller,
            model: prepared.model,
            simulated,
            repeat: spec.repeat && simulated,
            tracker: Mutex::new(tracker),
            events: broadcast::channel(64).0,
            stop: self.engine.shutdown_token().child_token(),
            leased: simulated && store.shared().is_some(),
            store,
            site: prepared.site,
        });
        match self.missions.entry(id.clone()) {
            dashmap::Entry::Occupied(mut stale) if shared => {
                stale.get().retire();
                stale.insert(mission.clone());
            }
            dashmap::Entry::Occupied(_) => {
                return Err(ServiceError::AlreadyExists(format!("a mission `{id}` already exists")));
            }
            dashmap::Entry::Vacant(v) => {
                v.insert(mission.clone());
            }
        }
        if let Some((state, tick_hz)) = prepared.sim {
            tokio::spawn(simulate(self.engine.clone(), mission.clone(), state, tick_hz, spec.repeat));
        }
        Ok(mission.info())
    }

    /// Brings back every stored mission (at start, before serving): a driven one from its stored sets, a
    /// simulated one by replaying its deterministic episode to the stored step, then ticking on. A mission
    /// that cannot come back (a model no longer served, a budget too small) is logged and stays stored.
    /// Returns how many came back.
    pub async fn restore(&self) -> Result<usize, ServiceError> {
        let store = self.engine.store().clone();
        if !store.is_durable() {
            return Ok(0);
        }
        if let Some(shared) = store.shared() {
            // Shared: nothing to bring back at once. Missions are read when asked for, and simulations
            // whose leases ran out are claimed by the lease loop (`claim`).
            let wakers = self.wakers.clone();
            shared.listen(Box::new(move |change| match change {
                Change::Mission(id) => {
                    if let Some(w) = wakers.get(&id) {
                        w.send_replace(());
                    }
                }
                Change::Reconnected => {
                    for w in wakers.iter() {
                        w.send_replace(());
                    }
                }
            }));
            return Ok(0);
        }
        let rows = self.engine.blocking(move || store.missions()).await??;
        let mut restored = 0;
        for row in rows {
            let id = row.id.clone();
            match self.restore_one(row, true).await {
                Ok(_) => restored += 1,
                Err(e) => tracing::error!(mission = %id, error = %e, "stored mission not restored"),
            }
        }
        Ok(restored)
    }

    /// Builds mission `row` here; `run`: also its simulation, replayed to the stored step (at start, or
    /// when this replica took its lease), else only its tracker (a copy of a shared mission).
    async fn restore_one(&self, row: MissionRow, run: bool) -> Result<Arc<Mission>, ServiceError> {
        let spec: StoredSpec = decode("mission spec", &row.spec)?;
        let progress: StoredProgress = decode("mission progress", &row.progress)?;
        let bad = |what: &str, name: &str| {
            ServiceError::Internal(format!("stored mission: unknown {what} `{name}`"))
        };
        let kind = TaskKind::parse(&spec.task).ok_or_else(|| bad("task", &spec.task))?;
        let controller =
            ControllerKind::parse(&spec.controller).ok_or_else(|| bad("controller", &spec.controller))?;
        let loaded = self.engine.model(Some(&spec.model), None)?;
        let status = progress.last.status;
        // A finished episode of a repeating mission starts over, as it would have a few seconds later.
        let restart = status == MissionStatus::Completed && spec.repeat;
        let simulated_elsewhere = spec.simulate.is_some() && !run;
        let mut site = None;
        let (prepared, need) = match (spec.simulate.filter(|_| run), spec.snapshot) {
            (None, snapshot) => {
                site = snapshot.map(|s| Arc::new(SnapshotInput::from(s)));
                (None, tracker_bytes(progress.last.robots.len(), progress.interest_room))
            }
            (Some(_), None) => {
                return Err(ServiceError::Internal("stored simulated mission without its snapshot".into()));
            }
            (Some((steps, tick_hz)), Some(snapshot)) => {
                let sim_steps = SimPlan { steps, tick_hz, continuous: spec.continuous };
                let replay_to = if status == MissionStatus::Active { progress.last.step } else { 0 };
                let (limits, model) = (self.limits.clone(), spec.model.clone());
                let prepared = self
                    .engine
                    .run_sim(move || -> Result<Prepared, ServiceError> {
                        let gnn = controller == ControllerKind::Gnn;
                        let kernel = gnn.then(|| loaded.kernel());
                        let input = SnapshotInput::from(snapshot);
                        let mut p =
                            prepare(input, &limits, kind.task(), controller, kernel, model, Some(sim_steps))?;
                        if let Some((state, _)) = p.sim.as_mut() {
                            for _ in 0..replay_to {
                                state.step().map_err(ServiceError::Internal)?;
                            }
                        }
                        Ok(p)
                    })
                    .await??;
                let need = mission_bytes(
                    &prepared.snapshot,
                    prepared.interest,
                    true,
                    controller == ControllerKind::Gnn,
                );
                (Some(prepared), need)
            }
        };
        let memory = self.memory.try_reserve(need).map_err(|_| {
            ServiceError::ResourceExhausted(format!(
                "the mission memory budget has no {} MiB left",
                mib(need)
            ))
        })?;
        let mut tracker = Tracker::from_stored(progress, memory);
        let (task, model, sim) = match prepared {
            Some(p) => {
                if restart {
                    tracker.restart(&p.snapshot);
                    if let Some((sim, _)) = &p.sim {
                        tracker.discover_start(sim.discovered());
                    }
                }
                site = Some(p.site);
                (p.task, p.model, p.sim)
            }
            None => (kind.task(), spec.model, None),
        };
        let simulated = sim.is_some() || simulated_elsewhere;
        let store = self.engine.store().clone();
        let mission = Arc::new(Mission {
            id: row.id.clone(),
            task,
            controller,
            model,
            simulated,
            repeat: spec.repeat && simulated,
            tracker: Mutex::new(tracker),
            events: broadcast::channel(64).0,
            stop: self.engine.shutdown_token().child_token(),
            leased: run && sim.is_some() && store.shared().is_some(),
            store,
            site: site.unwrap_or_default(),
        });
        if !run {
            return Ok(mission);
        }
        self.missions.insert(row.id, mission.clone());
        let runs = status == MissionStatus::Active || restart;
        match sim {
            Some((state, tick_hz)) if runs => {
                tokio::spawn(simulate(self.engine.clone(), mission.clone(), state, tick_hz, spec.repeat));
            }
            _ if mission.leased => {
                // Nothing left to run: nobody needs to hold it.
                let id = mission.id.clone();
                let _ = self.engine.shared(move |s| s.release_mission(&id)).await;
            }
            _ => {}
        }
        Ok(mission)
    }

    /// The simulated missions this replica runs by lease (a shared store), for the lease loop to renew.
    pub fn leased(&self) -> Vec<String> {
        self.missions.iter().filter(|m| m.leased && !m.stop.is_cancelled()).map(|m| m.key().clone()).collect()
    }

    /// Stops the simulations among `held` whose leases did not hold (`kept` are those that did): another
    /// replica took them over, or they were deleted.
    pub fn drop_lost(&self, held: &[String], kept: &[String]) {
        for id in held.iter().filter(|id| !kept.contains(id)) {
            if let Some((_, m)) = self.missions.remove(id) {
                tracing::warn!(mission = %id, "lease on a simulated mission lost; another replica runs it");
                m.retire();
            }
        }
    }

    /// Takes over simulated missions whose leases ran out (their replica died): each is replayed to its
    /// stored step and ticks on here. Returns how many.
    pub async fn claim(&self) -> Result<usize, ServiceError> {
        let rows = self.engine.shared(|s| s.claim_missions(4)).await?;
        let mut claimed = 0;
        for row in rows {
            let id = row.id.clone();
            // A copy read earlier (a watcher here) gives way to the running one.
            if let Some((_, old)) = self.missions.remove(&id) {
                old.retire();
            }
            match self.restore_one(row, true).await {
                Ok(_) => {
                    tracing::info!(mission = %id, "took over a simulated mission whose lease ran out");
                    claimed += 1;
                }
                Err(e) => tracing::error!(mission = %id, error = %e, "simulated mission not taken over"),
            }
        }
        Ok(claimed)
    }

    /// The site mission `id` was created on.
    pub async fn site(&self, id: &str) -> Result<Arc<SnapshotInput>, ServiceError> {
        let site = if self.engine.is_shared() {
            let row = self.read_row(id).await?;
            let spec: StoredSpec = decode("mission spec", &row.spec)?;
            Arc::new(spec.snapshot.map(SnapshotInput::from).unwrap_or_default())
        } else {
            self.mission(id)?.site.clone()
        };
        if site.waypoints.is_empty() {
            return Err(ServiceError::NotFound(format!(
                "mission `{}` was stored before its site was kept",
                quoted(id)
            )));
        }
        Ok(site)
    }

    /// The mission's state now.
    pub async fn get(&self, id: &str) -> Result<MissionInfo, ServiceError> {
        if self.engine.is_shared() {
            let row = self.read_row(id).await?;
            return info_of_row(&row, false);
        }
        Ok(self.mission(id)?.info())
    }

    /// One page of missions by id, without robot positions (see [`Planner::get_mission`] for those):
    /// at most `page_size` of them (0: [`DEFAULT_PAGE_SIZE`]; larger than `max_page_size`: that), after
    /// the mission `page_token` names (empty: from the first). Returns the page and the next page's
    /// token, empty after the last page.
    pub async fn list(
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
        if self.engine.is_shared() {
            let from = after.unwrap_or("").to_string();
            let mut rows = self.engine.shared(move |s| s.mission_page(&from, size + 1)).await?;
            let more = rows.len() > size;
            rows.truncate(size);
            let page = rows.iter().map(|r| info_of_row(r, true)).collect::<Result<Vec<_>, _>>()?;
            let next = match (more, rows.last()) {
                (true, Some(last)) => format!("after:{}", last.id),
                _ => String::new(),
            };
            return Ok((page, next));
        }
        self.expire();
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

    /// Removes the mission (from the store first: a failed removal changes nothing), stops its
    /// simulation and ends its watchers' streams with a `deleted` event.
    pub async fn delete(&self, id: &str) -> Result<MissionInfo, ServiceError> {
        if self.engine.is_shared() {
            // The row is the mission: its last state answers, and every replica's watchers see it go.
            let row = self.read_row(id).await?;
            let mut info = info_of_row(&row, false)?;
            let (key, store) = (id.to_string(), self.engine.store().clone());
            self.engine.blocking(move || store.delete_mission(&key)).await??;
            if let Some((_, m)) = self.missions.remove(id) {
                m.retire();
            }
            info.state.status = MissionStatus::Deleted;
            info.state.clear_changes();
            info.state.event_id += 1;
            return Ok(info);
        }
        self.mission(id)?;
        let store = self.engine.store().clone();
        if store.is_durable() {
            let id = id.to_string();
            self.engine.blocking(move || store.delete_mission(&id)).await??;
        }
        let (_, mission) = self
            .missions
            .remove(id)
            .ok_or_else(|| ServiceError::NotFound(format!("no mission `{}`", quoted(id))))?;
        mission.retire();
        let event = {
            let mut t = mission.lock();
            t.last.status = MissionStatus::Deleted;
            t.last.clear_changes();
            t.last.event_id += 1;
            t.last.clone()
        };
        mission.publish(event);
        Ok(mission.info())
    }

    /// The mission's state now (listing every waypoint visited and discovered so far, where a step's
    /// event lists that step's), then one event per step, until it completes, fails or is deleted, or
    /// the server shuts down. With `after` (an `event_id` a watcher saw last), the stored events after it
    /// come first instead of the state now (a durable store keeps the last
    /// [`super::store::EVENT_LOG_LEN`], replayed [`REPLAY_PAGE`] at a time; without
    /// one, or when `after` is older than the log, the stream starts from the oldest event there is,
    /// which is the state now without a store): a reconnecting watcher misses nothing the store kept and
    /// sees nothing twice.
    /// When the server shuts down, the last item is `Unavailable`, so clients know to reconnect elsewhere.
    pub async fn watch(
        &self,
        id: &str,
        after: Option<u64>,
    ) -> Result<mpsc::Receiver<Result<MissionEvent, ServiceError>>, ServiceError> {
        if self.engine.is_shared() {
            return self.watch_shared(id, after).await;
        }
        let mission = self.mission(id)?;
        // Subscribe before reading the state (and the log), so no step falls between them; the live
        // loop skips what was already sent by event id.
        let mut events = mission.events.subscribe();
        let now = mission.lock().state_now();
        let mut first = vec![now.clone()];
        // The log is read a page at a time (events carry every robot's position), the first page before
        // answering, so that a store that does not answer fails the call.
        let mut replay = None;
        if let Some(after) = after.filter(|&a| a < now.event_id) {
            let store = self.engine.store().clone();
            if store.is_durable() {
                let page = read_events(store.clone(), id.to_string(), after).await?;
                if !page.is_empty() {
                    replay = (page.len() == REPLAY_PAGE).then_some(store);
                    first = page;
                }
            }
        } else if after.is_some() {
            // Nothing after what the watcher saw: go on live.
            first.clear();
        }
        let shutdown = self.engine.shutdown_token();
        let repeat = mission.repeat;
        let ends = move |e: &MissionEvent| ends_stream(e, repeat);
        let (tx, rx) = mpsc::channel(16);
        let id = id.to_string();
        tokio::spawn(async move {
            let mut last_id = after.unwrap_or(0);
            let mut page = first;
            loop {
                for e in std::mem::take(&mut page) {
                    last_id = e.event_id;
                    let end = ends(&e);
                    if tx.send(Ok(e)).await.is_err() || end {
                        return;
                    }
                }
                // A full page: the log may hold more.
                let Some(store) = replay.take() else { break };
                match read_events(store.clone(), id.clone(), last_id).await {
                    Ok(next) => {
                        replay = (next.len() == REPLAY_PAGE).then_some(store);
                        page = next;
                    }
                    Err(e) => {
                        let _ = tx.send(Err(e)).await;
                        return;
                    }
                }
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
                    // Already sent (the first items): skip.
                    Ok(e) if e.event_id <= last_id => continue,
                    Ok(e) => {
                        last_id = e.event_id;
                        let end = ends(&e);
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

impl MissionRegistry {
    /// [`Self::watch`] on a shared store: the events table is the stream, read again whenever the
    /// store announces a change to the mission (whichever replica made it), and every 2 s in case an
    /// announcement was lost; a mission whose row is gone ends the stream with a `deleted` event.
    async fn watch_shared(
        &self,
        id: &str,
        after: Option<u64>,
    ) -> Result<mpsc::Receiver<Result<MissionEvent, ServiceError>>, ServiceError> {
        // Woken from before the row is read, so no change falls between them.
        let mut wake = self.wakers.entry(id.to_string()).or_insert_with(|| watch::channel(()).0).subscribe();
        let row = self.read_row(id).await?;
        let (now, repeat) = state_of_row(&row)?;
        let store = self.engine.store().clone();
        let mut first = vec![now.clone()];
        if let Some(after) = after {
            first = if after < now.event_id {
                let page = read_events(store.clone(), id.to_string(), after).await?;
                if page.is_empty() { first } else { page }
            } else {
                Vec::new()
            };
        }
        let ends = move |e: &MissionEvent| ends_stream(e, repeat);
        let (tx, rx) = mpsc::channel(16);
        let (id, shutdown, wakers) = (id.to_string(), self.engine.shutdown_token(), self.wakers.clone());
        tokio::spawn(async move {
            // The last event sent (what a `deleted` event is made from) and its number.
            let (mut last, mut last_id) = (now, after.unwrap_or(0));
            let mut page = first;
            let mut woken = true;
            'stream: loop {
                let full = page.len() == REPLAY_PAGE;
                for e in std::mem::take(&mut page) {
                    if e.event_id <= last_id {
                        continue;
                    }
                    (last, last_id) = (e.clone(), e.event_id);
                    let end = ends(&e);
                    if tx.send(Ok(e)).await.is_err() || end {
                        break 'stream;
                    }
                }
                if !full {
                    tokio::select! {
                        changed = wake.changed(), if woken => woken = changed.is_ok(),
                        () = tokio::time::sleep(Duration::from_secs(2)) => {}
                        () = shutdown.cancelled() => {
                            let why = "the server is shutting down; reconnect to another replica or retry later";
                            let _ = tx.send(Err(ServiceError::Unavailable(why.into()))).await;
                            break;
                        }
                        () = tx.closed() => break,
                    }
                }
                match read_events(store.clone(), id.clone(), last_id).await {
                    Ok(next) if !next.is_empty() => page = next,
                    Ok(_) => {
                        let (key, s) = (id.clone(), store.clone());
                        let gone =
                            tokio::task::spawn_blocking(move || s.shared().map(|s| s.mission_seq(&key)))
                                .await;
                        if let Ok(Some(Ok(None))) = gone {
                            let mut deleted = last.clone();
                            deleted.status = MissionStatus::Deleted;
                            deleted.clear_changes();
                            deleted.event_id = last_id + 1;
                            let _ = tx.send(Ok(deleted)).await;
                            break;
                        }
                    }
                    // The store is down: say so, and the client reconnects with the last event id.
                    Err(e) => {
                        let _ = tx.send(Err(e)).await;
                        break;
                    }
                }
            }
            drop(wake);
            wakers.remove_if(&id, |_, w| w.receiver_count() == 0);
        });
        Ok(rx)
    }
}

/// A stored mission as clients see it (`summary`: the list view, without robot positions and the step's
/// new visits).
fn info_of_row(row: &MissionRow, summary: bool) -> Result<MissionInfo, ServiceError> {
    #[derive(Deserialize)]
    struct Last {
        last: MissionEvent,
    }
    let head: SpecHead = decode("mission spec", &row.spec)?;
    let Last { mut last } = decode("mission progress", &row.progress)?;
    let bad =
        |what: &str, name: &str| ServiceError::Internal(format!("stored mission: unknown {what} `{name}`"));
    let task = TaskKind::parse(&head.task).ok_or_else(|| bad("task", &head.task))?;
    let controller =
        ControllerKind::parse(&head.controller).ok_or_else(|| bad("controller", &head.controller))?;
    if summary {
        last.robots = Vec::new();
        last.clear_changes();
    }
    let simulated = head.simulate.is_some();
    Ok(MissionInfo { id: row.id.clone(), task, controller, model: head.model, simulated, state: last })
}

/// A stored mission's state now as a watch's first event ([`Tracker::state_now`]), and whether it starts
/// over after each episode.
fn state_of_row(row: &MissionRow) -> Result<(MissionEvent, bool), ServiceError> {
    #[derive(Deserialize)]
    struct Sets {
        last: MissionEvent,
        visited: Vec<u64>,
        #[serde(default)]
        discovered: Vec<u64>,
    }
    let head: SpecHead = decode("mission spec", &row.spec)?;
    let Sets { last, visited, discovered } = decode("mission progress", &row.progress)?;
    let repeat = head.repeat && head.simulate.is_some();
    Ok((MissionEvent { newly_visited: visited, newly_discovered: discovered, ..last }, repeat))
}

/// Whether `e` is the last event of a watch: the mission was deleted or failed, or completed and does not
/// start over (`repeat`).
fn ends_stream(e: &MissionEvent, repeat: bool) -> bool {
    matches!(e.status, MissionStatus::Deleted | MissionStatus::Failed)
        || (e.status == MissionStatus::Completed && !repeat)
}

/// Stored events replayed to a watcher at a time.
const REPLAY_PAGE: usize = 32;

/// Up to [`REPLAY_PAGE`] of mission `id`'s stored events after event `after`, oldest first.
async fn read_events(
    store: Arc<dyn Store>,
    id: String,
    after: u64,
) -> Result<Vec<MissionEvent>, ServiceError> {
    let rows = tokio::task::spawn_blocking(move || store.events_after(&id, after, REPLAY_PAGE))
        .await
        .map_err(|e| ServiceError::Internal(format!("store call: {e}")))??;
    rows.iter().map(|(_, json)| decode::<MissionEvent>("mission event", json).map_err(Into::into)).collect()
}

/// Checks and builds a mission's snapshot and, for a simulated one, its episode: on a pool thread.
fn prepare(
    input: SnapshotInput,
    limits: &Limits,
    task: Task,
    controller: ControllerKind,
    kernel: Option<crate::gnn::Kernel>,
    model: String,
    sim_steps: Option<SimPlan>,
) -> Result<Prepared, ServiceError> {
    let snapshot = Arc::new(input.validate(limits)?);
    let site = Arc::new(SnapshotInput::from(&*snapshot));
    if sim_steps.is_some() && snapshot.has_transit() {
        let r = (0..snapshot.num_robots()).find(|&r| snapshot.robot_left(r).is_some()).unwrap_or(0);
        return Err(ServiceError::invalid(
            format!("snapshot.robots[{r}].committed_to"),
            "a simulated mission moves its robots in steps from waypoints: send them standing",
        ));
    }
    // As the tracker counts: where the robots last stood is visited, without reward.
    let mut on_robot = vec![false; snapshot.len()];
    for r in 0..snapshot.num_robots() {
        on_robot[snapshot.robot_standing(r) as usize] = true;
    }
    let interest: Vec<u32> =
        (0..snapshot.len() as u32).filter(|&v| snapshot.is_interest(v) && !on_robot[v as usize]).collect();
    if interest.len() > limits.max_mission_interest {
        return Err(ServiceError::invalid(
            "snapshot.waypoints",
            format!(
                "{} interest waypoints, over the max_mission_interest of {}",
                interest.len(),
                limits.max_mission_interest
            ),
        ));
    }
    let count = interest.len();
    let sim = match sim_steps {
        None => None,
        Some(SimPlan { steps, tick_hz, continuous }) => {
            let scenario = Scenario::new(
                "mission".into(),
                "service".into(),
                snapshot.graph_arc().clone(),
                snapshot.robot_waypoints().to_vec(),
                interest,
                steps,
            )
            .map_err(|e| ServiceError::invalid("snapshot", e.to_string()))?;
            // Continuous time: a step is one tick of the decision loop.
            let time = continuous.map(|(speed, decision_hz)| TimeOptions {
                speed,
                duration: f64::from(steps) / decision_hz,
                decision_hz,
            });
            let sim =
                Episode::new(&scenario, task, time).map_err(|e| ServiceError::invalid("snapshot", e))?;
            // The simulation owns its controller, its copy of the weights and its workspace.
            let spec = ControllerSpec {
                kind: controller,
                model: Some(model.clone()),
                kernel,
                task,
                ..Default::default()
            };
            let controller = build_controller(&spec).map_err(ServiceError::Internal)?;
            let edge = scenario.graph().median_edge_length().unwrap_or(1.0);
            let mut state =
                SimState { scenario, task, time, edge, sim, controller, initial: snapshot.clone() };
            state.controller.reset(0, state.horizon_moves());
            Some((state, tick_hz))
        }
    };
    Ok(Prepared { task, model, snapshot, site, interest: count, sim })
}

/// Steps a simulated mission at `tick_hz` on the simulation pool until it completes, is deleted or the
/// server shuts down; with `repeat`, starts over a few seconds after each episode.
async fn simulate(engine: Arc<Engine>, mission: Arc<Mission>, state: SimState, tick_hz: f64, repeat: bool) {
    let state = Arc::new(Mutex::new(state));
    let mut ticks = tokio::time::interval(Duration::from_secs_f64(1.0 / tick_hz));
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = ticks.tick() => {}
            () = mission.stop.cancelled() => return,
        }
        let st = state.clone();
        let outcome = engine
            .run_sim(move || {
                let mut s = st.lock().unwrap_or_else(PoisonError::into_inner);
                s.step()
                    .map(|(robots, motion, out_of_steps)| (robots, (s.discovered(), motion), out_of_steps))
            })
            .await
            .unwrap_or_else(|e| Err(e.to_string()));
        engine.metrics().observe_sim_step();
        if mission.stop.is_cancelled() {
            return;
        }
        let event = match outcome {
            Ok((robots, discovered, out_of_steps)) => {
                let m = mission.clone();
                let stepped = engine.run_sim(move || {
                    let mut t = m.lock();
                    let (event, _) = t.step(robots, None, discovered, out_of_steps);
                    m.persist_or_warn(&t);
                    event
                });
                match stepped.await {
                    Ok(event) => event,
                    Err(_) => return,
                }
            }
            Err(reason) => {
                tracing::warn!(mission = %mission.id, %reason, "simulated mission failed");
                // The store write blocks: on the simulation pool, like the steps'.
                let m = mission.clone();
                let failed = engine.run_sim(move || {
                    let mut t = m.lock();
                    t.last.status = MissionStatus::Failed;
                    t.last.clear_changes();
                    t.last.event_id += 1;
                    m.persist_or_warn(&t);
                    t.last.clone()
                });
                match failed.await {
                    Ok(event) => event,
                    Err(_) => return,
                }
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
                let restarted = engine
                    .run_sim(move || {
                        let mut s = st.lock().unwrap_or_else(PoisonError::into_inner);
                        s.restart().map(|()| (s.initial.clone(), s.discovered()))
                    })
                    .await;
                let Ok(Ok((initial, discovered))) = restarted else { return };
                // The tracker's restart walks the whole snapshot: simulation work, on its pool.
                let m = mission.clone();
                let Ok(first) = engine
                    .run_sim(move || {
                        let mut t = m.lock();
                        t.restart(&initial);
                        t.discover_start(discovered);
                        m.persist_or_warn(&t);
                        t.last.clone()
                    })
                    .await
                else {
                    return;
                };
                mission.publish(first);
            }
            _ => {
                // Ended: nobody needs to hold it (a failed release lets the lease run out instead).
                if mission.leased {
                    let id = mission.id.clone();
                    let _ = engine.shared(move |s| s.release_mission(&id)).await;
                }
                return;
            }
        }
    }
}

/// The `--demo` mission: the `city` site's 10 robots covering it with the GNN, simulated at `tick_hz`
/// and started over after each episode, so that a new user sees progress at once (the planner's
/// `demo_spec` hands it the site).
pub fn demo_spec(city: &SnapshotInput, tick_hz: f64) -> MissionSpec {
    MissionSpec {
        id: Some("demo".into()),
        snapshot: city.clone(),
        task: TaskKind::Coverage,
        controller: ControllerKind::Gnn,
        model: None,
        simulate: Some(SimulateSpec { tick_hz, horizon: Some(200), continuous: None }),
        repeat: true,
    }
}
