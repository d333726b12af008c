//! Greedy and greedy-claim: each robot heads for the nearest interest waypoint by exact hop count.
//!
//! Per robot, one breadth-first search from its waypoint, bounded by the receptive field K, finds the
//! nearest interest waypoint (lowest id on ties). The same search carries, for every waypoint, the lowest-id
//! first hop over all shortest paths to it, so the step "to the lowest-id neighbour one hop closer to the
//! target" needs no second search and no all-pairs table.
//!
//! Greedy-claim coordinates in robot index order. A robot skips targets that a lower-index robot has
//! claimed in this step, and it also reserves its next waypoint: a later robot does not step onto a waypoint
//! that a lower-index robot will occupy, nor swap with one. Without the reservation, claims send robots
//! past each other, and under the conflict-free move rule two robots facing each other in a one-lane
//! corridor would block each other for the rest of the episode. Gym-flock's rule lets robots swap, so its
//! greedy-claim needs no reservation; ours restricts only the first hop, and the target is then the nearest
//! one reachable through an allowed first hop.

use super::{Controller, Result};
use crate::core::graph::BfsScratch;
use crate::core::snapshot::{Snapshot, WaypointId};

/// The greedy baseline; with `claim`, robots in index order skip targets already claimed this step.
#[derive(Debug, Clone, Default)]
pub struct Greedy {
    max_hops: Option<u32>,
    claim: bool,
    scratch: BfsScratch,
    first_hop: Vec<u32>,
    claimed: Vec<bool>,
    /// Greedy-claim: waypoints that lower-index robots occupy after this step.
    reserved: Vec<bool>,
    /// Greedy-claim: the robot standing on each waypoint and where it goes, for decided robots.
    leaving_to: Vec<u32>,
}

impl Greedy {
    /// Uncoordinated greedy with receptive field `max_hops` (None = unlimited).
    pub fn new(max_hops: Option<u32>) -> Self {
        Self { max_hops, ..Self::default() }
    }

    /// Greedy-claim: a robot skips any target a lower-index robot has claimed in this step.
    pub fn with_claims(max_hops: Option<u32>) -> Self {
        Self { max_hops, claim: true, ..Self::default() }
    }

    /// The target and first hop of the robot at `start`, or None when no eligible waypoint is in range.
    fn plan_robot(&mut self, snapshot: &Snapshot, start: u32) -> Option<(u32, u32)> {
        let graph = snapshot.graph();
        let limit = self.max_hops.unwrap_or(u32::MAX);
        let scratch = &mut self.scratch;
        scratch.begin(graph.len());
        if self.first_hop.len() != graph.len() {
            self.first_hop = vec![0; graph.len()];
        }
        scratch.visit(start, 0);
        self.first_hop[start as usize] = start;
        let mut best: Option<(u32, u32)> = None;
        let mut head = 0;
        while head < scratch.queue().len() {
            let u = scratch.queue()[head];
            head += 1;
            let du = scratch.dist(u).unwrap_or(0);
            if let Some((bd, _)) = best
                && du > bd
            {
                break;
            }
            // Every waypoint of level du is known, with its final first hop, once the first one is dequeued.
            if du > 0 && snapshot.is_interest(u) && !(self.claim && self.claimed[u as usize]) {
                best = Some(match best {
                    Some((bd, bv)) if bv < u => (bd, bv),
                    _ => (du, u),
                });
            }
            if du >= limit || best.is_some() {
                continue;
            }
            let hop_u = self.first_hop[u as usize];
            for &w in graph.neighbours(u) {
                // Greedy-claim: no first hop onto a decided robot's next waypoint, and no swap with one.
                if u == start
                    && self.claim
                    && (self.reserved[w as usize] || self.leaving_to[w as usize] == start)
                {
                    continue;
                }
                let hop = if u == start { w } else { hop_u };
                // A first visit, or another shortest path with a lower first hop.
                let improves = scratch.dist(w) == Some(du + 1) && hop < self.first_hop[w as usize];
                if scratch.visit(w, du + 1) || improves {
                    self.first_hop[w as usize] = hop;
                }
            }
        }
        best.map(|(_, target)| (target, self.first_hop[target as usize]))
    }
}

impl Controller for Greedy {
    fn name(&self) -> String {
        let base = if self.claim { "greedy-claim" } else { "greedy" };
        match self.max_hops {
            Some(k) => format!("{base}(k={k})"),
            None => base.to_string(),
        }
    }

    fn next_waypoints(&mut self, snapshot: &Snapshot) -> Result<Vec<WaypointId>> {
        if self.claim {
            for flags in [&mut self.claimed, &mut self.reserved] {
                flags.clear();
                flags.resize(snapshot.len(), false);
            }
            self.leaving_to.clear();
            self.leaving_to.resize(snapshot.len(), u32::MAX);
        }
        let mut out = Vec::with_capacity(snapshot.num_robots());
        for &at in snapshot.robot_waypoints() {
            let next = match self.plan_robot(snapshot, at) {
                Some((target, hop)) => {
                    if self.claim {
                        self.claimed[target as usize] = true;
                    }
                    hop
                }
                None => at,
            };
            if self.claim {
                self.reserved[next as usize] = true;
                if next != at {
                    self.leaving_to[at as usize] = next;
                }
            }
            out.push(snapshot.id(next));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::snapshot::{RobotState, WaypointState};

    /// A 3x3 grid (ids = row * 3 + col) with interest flags.
    fn grid(interest: &[u64], robots: &[u64]) -> Snapshot {
        let wps: Vec<WaypointState> = (0..9)
            .map(|id| WaypointState {
                id,
                position: [(id % 3) as f64, (id / 3) as f64],
                interest: interest.contains(&id),
                frontier: false,
            })
            .collect();
        let mut edges = Vec::new();
        for id in 0..9u64 {
            if id % 3 != 2 {
                edges.push((id, id + 1));
            }
            if id < 6 {
                edges.push((id, id + 3));
            }
        }
        let robots: Vec<RobotState> =
            robots.iter().enumerate().map(|(i, &w)| RobotState::at(i as u64, w)).collect();
        Snapshot::new(&wps, &edges, &robots).unwrap()
    }

    #[test]
    fn nearest_target_lowest_id_and_lowest_first_hop() {
        // From 0, interest 8 is 4 hops away; both 1 and 3 are one hop closer: take 1.
        assert_eq!(Greedy::new(None).next_waypoints(&grid(&[8], &[0])).unwrap(), vec![1]);
        // Interest 5 and 7 are both 3 hops from 0: take 5 (lowest id), first hop 1 (lowest id).
        assert_eq!(Greedy::new(None).next_waypoints(&grid(&[5, 7], &[0])).unwrap(), vec![1]);
        // Interest 6 only: path 0 -> 3 -> 6.
        assert_eq!(Greedy::new(None).next_waypoints(&grid(&[6], &[0])).unwrap(), vec![3]);
        // Out of range with K = 3: stay.
        assert_eq!(Greedy::new(Some(3)).next_waypoints(&grid(&[8], &[0])).unwrap(), vec![0]);
        assert_eq!(Greedy::new(Some(4)).next_waypoints(&grid(&[8], &[0])).unwrap(), vec![1]);
        // Nothing left: stay.
        assert_eq!(Greedy::new(None).next_waypoints(&grid(&[], &[4])).unwrap(), vec![4]);
    }

    #[test]
    fn claims_split_the_team() {
        // Robots at 0 and 2; interest at 1 (1 hop from both) and 8.
        let snap = grid(&[1, 8], &[0, 2]);
        assert_eq!(Greedy::new(None).next_waypoints(&snap).unwrap(), vec![1, 1]);
        assert_eq!(Greedy::with_claims(None).next_waypoints(&snap).unwrap(), vec![1, 5]);
    }

    #[test]
    fn claims_reserve_next_waypoints_and_avoid_swaps() {
        // Robots at 0 and 1 on the top row; interest at 2 and 6. Robot 0 heads for 2 via 1 (robot 1's
        // waypoint); robot 1 must not swap into 0, and 6 is then reached through 4.
        let snap = grid(&[2, 6], &[0, 1]);
        assert_eq!(Greedy::new(None).next_waypoints(&snap).unwrap(), vec![1, 2]);
        let claim = Greedy::with_claims(None).next_waypoints(&snap).unwrap();
        assert_eq!(claim, vec![1, 4]);
        // A robot with its only first hop reserved stays.
        let snap = grid(&[2], &[1, 0]);
        assert_eq!(Greedy::with_claims(None).next_waypoints(&snap).unwrap(), vec![2, 0]);
    }
}
