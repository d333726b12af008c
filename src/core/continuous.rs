//! The continuous-time simulator: robots with a speed take seconds to cross an edge, a decision loop at a
//! fixed rate asks only the robots that stand, and exploration senses along the way.
//!
//! # Time
//! Time advances in ticks of `1 / decision_hz` seconds. At each tick the robots standing on a waypoint
//! decide (stay, or commit to a neighbour); a robot in transit keeps its commitment and holds the waypoint
//! it is committed to, exactly as a robot in transit does in a [`Snapshot`] a fleet sends. The move rule
//! of the lock-step simulator ([`resolve_moves`]) resolves the standing robots' requests with the robots
//! in transit as robots that stay, so nobody commits to a held waypoint and no two robots swap.
//!
//! A robot crossing an edge of length `L` at speed `V` arrives `ceil(L · hz / V)` ticks after it left
//! (at least one; an edge's length is its own on a metric graph, else the distance between its
//! waypoints): it arrives at the end
//! of the tick in which it would reach the waypoint and waits there for the next decision, as a robot
//! does whose ground station asks at a fixed rate. Arriving visits the waypoint (the reward: interest
//! waypoints visited within the duration). In exploration every robot senses at every tick from where it
//! is, on an edge or on a waypoint.
//!
//! With unit speed, unit edge lengths and one decision per second every robot crosses an edge in exactly
//! one tick, so an episode is the lock-step simulator's, move for move (tests check both tasks).

use std::sync::Arc;

use super::error::{CoreError, Result};
use super::graph::WaypointGraph;
use super::scenario::Scenario;
use super::sim::{Field, StepOutcome, Task, resolve_moves};
use super::snapshot::{Snapshot, WaypointId};

/// At most this many ticks per episode (a day at 100 Hz is 8.64 million).
pub const MAX_TICKS: u64 = 10_000_000;

/// How a continuous-time episode runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeOptions {
    /// Every robot's speed along an edge, metres per second.
    pub speed: f64,
    /// The episode's length in seconds, rounded down to whole ticks.
    pub duration: f64,
    /// Decisions per second: the tick rate.
    pub decision_hz: f64,
}

impl TimeOptions {
    /// Checks that every field is finite and positive and the episode has between 1 and [`MAX_TICKS`]
    /// ticks, naming the field at fault.
    pub fn validate(&self) -> Result<()> {
        for (field, value) in
            [("speed", self.speed), ("duration", self.duration), ("decision_hz", self.decision_hz)]
        {
            if !(value.is_finite() && value > 0.0) {
                return Err(CoreError::invalid(field, format!("must be finite and positive, got {value}")));
            }
        }
        let ticks = (self.duration * self.decision_hz + 1e-9).floor();
        if !(1.0..=MAX_TICKS as f64).contains(&ticks) {
            return Err(CoreError::invalid(
                "duration",
                format!(
                    "{} s at {} Hz is {ticks} ticks; an episode has 1 to {MAX_TICKS}",
                    self.duration, self.decision_hz
                ),
            ));
        }
        Ok(())
    }

    /// Ticks in the episode.
    pub fn ticks(&self) -> u32 {
        (self.duration * self.decision_hz + 1e-9).floor() as u32
    }

    /// Ticks to cross an edge of `length` metres (at least one).
    pub fn ticks_to_cross(&self, length: f64) -> u32 {
        ((length * self.decision_hz / self.speed - 1e-9).ceil() as u32).max(1)
    }

    /// How many moves along edges of `edge_length` metres fit in `seconds`: the horizon, in moves, of
    /// controllers that plan a number of moves ahead.
    pub fn moves_in(&self, seconds: f64, edge_length: f64) -> u32 {
        let per_move = f64::from(self.ticks_to_cross(edge_length)) / self.decision_hz;
        (seconds / per_move + 1e-9).floor() as u32
    }
}

/// Where a robot is: standing on `from` (`to == from`), or crossing from `from` to `to`, having left at
/// tick `departed` to arrive at tick `arrives`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Motion {
    /// The waypoint it stands on, or the one it left.
    pub from: u32,
    /// The waypoint it stands on, or the one it is committed to.
    pub to: u32,
    /// The tick it left `from` (in transit).
    pub departed: u32,
    /// The tick it reaches `to` (in transit).
    pub arrives: u32,
}

impl Motion {
    fn standing(at: u32) -> Self {
        Self { from: at, to: at, departed: 0, arrives: 0 }
    }

    /// True when the robot stands on a waypoint.
    pub fn is_standing(&self) -> bool {
        self.from == self.to
    }
}

/// A running continuous-time episode of one task on one scenario (the scenario's horizon is not used:
/// the duration bounds the episode).
#[derive(Debug, Clone)]
pub struct ContinuousSimulator {
    field: Field,
    options: TimeOptions,
    motions: Vec<Motion>,
    tick: u32,
    ticks: u32,
    /// The graph's median edge length, the length [`TimeOptions::moves_in`] counts moves along.
    edge: f64,
}

impl ContinuousSimulator {
    /// Starts an episode: robots standing on their start waypoints, which count as visited.
    pub fn new(scenario: &Scenario, task: Task, options: TimeOptions) -> Result<Self> {
        options.validate()?;
        let mut sim = Self {
            field: Field::new(scenario, task)?,
            options,
            motions: scenario.robots().iter().map(|&r| Motion::standing(r)).collect(),
            tick: 0,
            ticks: options.ticks(),
            edge: scenario.graph().median_edge_length().unwrap_or(1.0),
        };
        sim.sense();
        Ok(sim)
    }

    fn sense(&mut self) {
        let positions: Vec<(Option<u32>, [f64; 2])> = (0..self.motions.len())
            .map(|i| {
                let m = self.motions[i];
                (m.is_standing().then_some(m.to), self.position(i))
            })
            .collect();
        self.field.sense(positions.into_iter());
    }

    /// The options it runs with.
    pub fn options(&self) -> &TimeOptions {
        &self.options
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.field.task
    }

    /// The full graph (evaluation code only, never controllers).
    pub fn graph(&self) -> &Arc<WaypointGraph> {
        &self.field.graph
    }

    /// Ticks run so far.
    pub fn tick(&self) -> u32 {
        self.tick
    }

    /// Ticks in the episode.
    pub fn ticks(&self) -> u32 {
        self.ticks
    }

    /// Seconds since the start.
    pub fn time(&self) -> f64 {
        f64::from(self.tick) / self.options.decision_hz
    }

    /// Every robot's motion, by robot index.
    pub fn motions(&self) -> &[Motion] {
        &self.motions
    }

    /// Robot `i`'s position in metres, interpolated along the edge it is crossing.
    pub fn position(&self, i: usize) -> [f64; 2] {
        let m = self.motions[i];
        let (a, b) = (self.field.graph.position(m.from), self.field.graph.position(m.to));
        if m.is_standing() {
            return a;
        }
        let f = f64::from(self.tick - m.departed) / f64::from(m.arrives - m.departed);
        [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f]
    }

    /// Which robots decide at this tick: those standing on a waypoint.
    pub fn deciding(&self) -> Vec<bool> {
        self.motions.iter().map(Motion::is_standing).collect()
    }

    /// Reward collected so far.
    pub fn total_reward(&self) -> u32 {
        self.field.total_reward()
    }

    /// Interest waypoints not yet visited.
    pub fn remaining_interest(&self) -> usize {
        self.field.remaining()
    }

    /// Exploration: the waypoints the last tick discovered.
    pub fn newly_discovered(&self) -> &[u32] {
        self.field.newly_discovered()
    }

    /// True when the duration is used up or nothing is left to visit.
    pub fn done(&self) -> bool {
        self.tick >= self.ticks || self.field.remaining() == 0
    }

    /// What the controllers see: [`super::sim::Simulator::snapshot`]'s view, with each robot in transit
    /// held at the waypoint it is committed to and the one it left beside it. Its moves left are those
    /// the controllers are told: the moves along median edges in the duration less those in the time gone.
    pub fn snapshot(&mut self) -> Snapshot {
        let at: Vec<u32> = self.motions.iter().map(|m| m.to).collect();
        let left: Vec<Option<u32>> =
            self.motions.iter().map(|m| (!m.is_standing()).then_some(m.from)).collect();
        let moves = |seconds: f64| self.options.moves_in(seconds, self.edge);
        let moves_left = moves(self.options.duration).saturating_sub(moves(self.time()));
        self.field.snapshot(&at, &left).with_moves_left(Some(moves_left))
    }

    /// Runs one tick. `targets[i]` is the waypoint id robot i asks for: a standing robot its own or a
    /// neighbour's, a robot in transit the one it is committed to. An invalid request is rejected before
    /// anything changes.
    pub fn step(&mut self, targets: &[WaypointId]) -> Result<StepOutcome> {
        if self.tick >= self.ticks {
            return Err(CoreError::invalid("step", format!("the episode is over ({} ticks)", self.ticks)));
        }
        if targets.len() != self.motions.len() {
            return Err(CoreError::invalid(
                "targets",
                format!("{} targets for {} robots", targets.len(), self.motions.len()),
            ));
        }
        let mut dense = Vec::with_capacity(targets.len());
        for (i, (&t, m)) in targets.iter().zip(&self.motions).enumerate() {
            if m.is_standing() {
                dense.push(self.field.check_target(i, m.to, t)?);
            } else if t != u64::from(m.to) {
                return Err(CoreError::invalid(
                    format!("targets[{i}]"),
                    format!("robot {i} is in transit to waypoint {} and cannot change course to {t}", m.to),
                ));
            } else {
                dense.push(m.to);
            }
        }
        let held: Vec<u32> = self.motions.iter().map(|m| m.to).collect();
        let held_back = resolve_moves(&held, &mut dense);
        for (m, &t) in self.motions.iter_mut().zip(&dense) {
            if m.is_standing() && t != m.to {
                let length = self.field.graph.edge_length(m.from, t);
                *m = Motion {
                    from: m.from,
                    to: t,
                    departed: self.tick,
                    arrives: self.tick + self.options.ticks_to_cross(length),
                };
            }
        }
        self.tick += 1;
        let before = self.field.total_reward();
        for m in &mut self.motions {
            if !m.is_standing() && m.arrives == self.tick {
                *m = Motion::standing(m.to);
                self.field.visit(m.to);
            }
        }
        self.sense();
        Ok(StepOutcome { reward: self.field.total_reward() - before, held_back })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line() -> Scenario {
        // 0 - 1 - 2 - 3 along x, edges of 2 m, 2 m and 1 m.
        let g = WaypointGraph::new(
            vec![[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [5.0, 0.0]],
            &[(0, 1), (1, 2), (2, 3)],
        )
        .unwrap();
        Scenario::new("l".into(), "t".into(), Arc::new(g), vec![0, 3], vec![1, 2], 5).unwrap()
    }

    const ONE_HZ: TimeOptions = TimeOptions { speed: 1.0, duration: 10.0, decision_hz: 1.0 };

    #[test]
    fn options_are_checked_and_rounded() {
        assert_eq!(ONE_HZ.ticks(), 10);
        assert_eq!(ONE_HZ.ticks_to_cross(2.0), 2);
        assert_eq!(ONE_HZ.ticks_to_cross(2.5), 3);
        assert_eq!(ONE_HZ.ticks_to_cross(0.1), 1);
        let q = TimeOptions { speed: 1.0, duration: 400.0, decision_hz: 10.0 };
        assert_eq!((q.ticks(), q.ticks_to_cross(5.0), q.moves_in(400.0, 5.0)), (4000, 50, 80));
        for (bad, field) in [
            (TimeOptions { speed: 0.0, ..ONE_HZ }, "speed"),
            (TimeOptions { duration: f64::NAN, ..ONE_HZ }, "duration"),
            (TimeOptions { decision_hz: -1.0, ..ONE_HZ }, "decision_hz"),
            (TimeOptions { duration: 0.5, ..ONE_HZ }, "duration"),
            (TimeOptions { duration: 1e9, decision_hz: 100.0, ..ONE_HZ }, "duration"),
        ] {
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
    }

    #[test]
    fn robots_take_their_time_and_hold_their_target() {
        let mut sim = ContinuousSimulator::new(&line(), Task::Coverage, ONE_HZ).unwrap();
        // Robot 0 commits to 1 (2 m: two ticks); robot 1 asks for 2 (1 m: one tick).
        let out = sim.step(&[1, 2]).unwrap();
        assert_eq!(out.reward, 1);
        assert_eq!(sim.motions()[0], Motion { from: 0, to: 1, departed: 0, arrives: 2 });
        assert!(sim.motions()[1].is_standing() && sim.motions()[1].to == 2);
        assert_eq!(sim.position(0), [1.0, 0.0]);
        assert_eq!(sim.deciding(), vec![false, true]);
        let snap = sim.snapshot();
        assert_eq!(snap.robot_waypoints(), &[1, 2]);
        assert_eq!(snap.robot_left(0), Some(0));
        // A robot in transit cannot change course; robot 1 may not take 1, which robot 0 holds.
        let e = sim.step(&[0, 2]).unwrap_err().to_string();
        assert!(e.contains("targets[0]") && e.contains("in transit"), "{e}");
        assert_eq!(sim.tick(), 1);
        let out = sim.step(&[1, 1]).unwrap();
        assert_eq!(out.held_back, vec![false, true]);
        assert_eq!(out.reward, 1, "robot 0 reaches waypoint 1 at the second tick");
        assert!(sim.motions()[0].is_standing() && sim.motions()[0].to == 1);
        assert_eq!(sim.total_reward(), 2);
        assert!(sim.done(), "both interest waypoints are visited");
    }

    #[test]
    fn exploration_senses_along_the_edge() {
        // Waypoint 2 is 2.42 m from both 0 and 1 but 2.26 m from half a metre along 0 -> 1.
        let g = WaypointGraph::new(vec![[0.0, 0.0], [2.0, 0.0], [1.0, 2.2]], &[(0, 1), (1, 2)]).unwrap();
        let s = Scenario::new("e".into(), "t".into(), Arc::new(g), vec![0], vec![2], 5).unwrap();
        let task = Task::Exploration { sensing_radius: 2.3 };
        let mut sim =
            ContinuousSimulator::new(&s, task, TimeOptions { speed: 1.0, duration: 10.0, decision_hz: 2.0 })
                .unwrap();
        assert_eq!(sim.newly_discovered(), &[0, 1]);
        sim.step(&[1]).unwrap();
        assert_eq!(sim.newly_discovered(), &[2]);
        let e = ContinuousSimulator::new(&s, task, ONE_HZ).unwrap().step(&[2]).unwrap_err().to_string();
        assert!(e.contains("targets[0]"), "{e}");
    }
}
