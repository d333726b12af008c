//! Snapshots: what fleet software sends the planner and the only thing controllers ever see.
//!
//! A snapshot is validated when it is built, so holding one means its ids are unique, its edges join
//! known waypoints, its positions are finite and no two robots share a waypoint.
//!
//! A robot in transit (a fleet's robots do not move in lock-step) left one waypoint for a neighbour it is
//! committed to. Controllers see it where it will arrive, on the waypoint it is committed to, which it
//! holds as a robot standing there would: nobody else may move there. The waypoint it left is free.

use std::sync::Arc;

use super::error::{CoreError, Result};
use super::graph::WaypointGraph;

/// External waypoint identifier.
pub type WaypointId = u64;

/// External robot identifier.
pub type RobotId = u64;

/// One waypoint as sent by a client.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WaypointState {
    /// Identifier, unique in the snapshot.
    pub id: WaypointId,
    /// Position in metres.
    pub position: [f64; 2],
    /// Still needs a visit.
    pub interest: bool,
    /// Borders unexplored space (exploration); always false in coverage.
    pub frontier: bool,
}

/// One robot as sent by a client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RobotState {
    /// Identifier, unique in the snapshot.
    pub id: RobotId,
    /// The waypoint it is on, or in transit the one it left.
    pub waypoint: WaypointId,
    /// In transit: the neighbour of `waypoint` it is committed to.
    pub committed_to: Option<WaypointId>,
}

impl RobotState {
    /// A robot standing on `waypoint`.
    pub fn at(id: RobotId, waypoint: WaypointId) -> Self {
        Self { id, waypoint, committed_to: None }
    }
}

/// A validated mission graph snapshot. Waypoints are held in ascending id order, so dense index order is
/// id order and "lowest id" tie-breaks are "lowest index".
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    ids: Vec<WaypointId>,
    graph: Arc<WaypointGraph>,
    interest: Vec<bool>,
    frontier: Vec<bool>,
    robot_ids: Vec<RobotId>,
    /// Where each robot stands, or in transit the waypoint it is committed to.
    robot_at: Vec<u32>,
    /// In transit: the waypoint each robot left (empty when no robot is in transit).
    robot_left: Vec<Option<u32>>,
    /// Moves the mission has left, when the fleet says (see [`Snapshot::moves_left`]).
    moves_left: Option<u32>,
}

impl Snapshot {
    /// A `side x side` lattice (1 m apart, 4-neighbour edges) with every waypoint of interest and
    /// `robots` robots spread evenly over it (at least one, at most one per waypoint): the expert's worst
    /// case for memory and time at a given size, for benchmarks and tests.
    pub fn lattice(side: u64, robots: u64) -> Result<Self> {
        let id = |x: u64, y: u64| y * side + x;
        let mut waypoints = Vec::new();
        let mut edges = Vec::new();
        for y in 0..side {
            for x in 0..side {
                waypoints.push(WaypointState {
                    id: id(x, y),
                    position: [x as f64, y as f64],
                    interest: true,
                    frontier: false,
                });
                if x + 1 < side {
                    edges.push((id(x, y), id(x + 1, y)));
                }
                if y + 1 < side {
                    edges.push((id(x, y), id(x, y + 1)));
                }
            }
        }
        let n = side * side;
        let robots = robots.clamp(1, n.max(1));
        let robots: Vec<RobotState> = (0..robots).map(|r| RobotState::at(r + 1, r * n / robots)).collect();
        Self::new(&waypoints, &edges, &robots)
    }

    /// Validates client input and builds the snapshot. Waypoints may come in any order.
    pub fn new(
        waypoints: &[WaypointState],
        edges: &[(WaypointId, WaypointId)],
        robots: &[RobotState],
    ) -> Result<Self> {
        Self::with_lengths(waypoints, edges, &[], robots)
    }

    /// [`Snapshot::new`] with metric edges: `lengths[i]` is edge i's length (empty: every edge is as long
    /// as the distance between its waypoints).
    pub fn with_lengths(
        waypoints: &[WaypointState],
        edges: &[(WaypointId, WaypointId)],
        lengths: &[f64],
        robots: &[RobotState],
    ) -> Result<Self> {
        if waypoints.is_empty() {
            return Err(CoreError::invalid("waypoints", "at least one waypoint is needed"));
        }
        // Most fleets send their waypoints in id order: then there is nothing to sort, and no order to
        // gather through.
        let order: Option<Vec<usize>> = if waypoints.windows(2).all(|p| p[0].id < p[1].id) {
            None
        } else {
            let mut order: Vec<usize> = (0..waypoints.len()).collect();
            order.sort_by_key(|&i| waypoints[i].id);
            for pair in order.windows(2) {
                if waypoints[pair[0]].id == waypoints[pair[1]].id {
                    let second = pair[0].max(pair[1]);
                    return Err(CoreError::invalid(
                        format!("waypoints[{second}].id"),
                        format!("id {} is used twice", waypoints[second].id),
                    ));
                }
            }
            Some(order)
        };
        // Named in the order sent: the first bad waypoint of the request.
        if let Some(i) =
            waypoints.iter().position(|w| !(w.position[0].is_finite() && w.position[1].is_finite()))
        {
            let p = waypoints[i].position;
            return Err(CoreError::invalid(
                format!("waypoints[{i}].position"),
                format!("coordinates must be finite, got [{}, {}]", p[0], p[1]),
            ));
        }
        // The columns in id order, each gathered by one tight loop (several columns per loop, or the
        // flags through an index vector, was a tenth of a large snapshot's decode-to-decision time).
        fn column<T>(
            waypoints: &[WaypointState],
            order: Option<&[usize]>,
            field: impl Fn(&WaypointState) -> T,
        ) -> Vec<T> {
            match order {
                None => waypoints.iter().map(field).collect(),
                Some(order) => order.iter().map(|&i| field(&waypoints[i])).collect(),
            }
        }
        let order = order.as_deref();
        let ids: Vec<WaypointId> = column(waypoints, order, |w| w.id);
        let positions = column(waypoints, order, |w| w.position);
        let interest = column(waypoints, order, |w| w.interest);
        let frontier = column(waypoints, order, |w| w.frontier);
        // Ids numbered without gaps (as most fleets number them) index directly; others by search, which
        // cost a fifth of a large snapshot's decode-to-decision time.
        let first = ids[0];
        let contiguous = ids[ids.len() - 1] - first == (ids.len() - 1) as WaypointId;
        let n = ids.len() as WaypointId;
        let direct = |id: WaypointId| {
            let v = id.wrapping_sub(first);
            (v < n).then_some(v as u32)
        };
        let search = |id: WaypointId| ids.binary_search(&id).ok().map(|v| v as u32);
        let lookup = |id: WaypointId| if contiguous { direct(id) } else { search(id) };
        // Each lookup monomorphised into its own loop: the direct one is the common case, and a test of
        // `contiguous` per end in it was a tenth of a large snapshot's validation.
        fn densify(
            edges: &[(WaypointId, WaypointId)],
            dense: impl Fn(WaypointId) -> Option<u32>,
        ) -> std::result::Result<Vec<(u32, u32)>, usize> {
            let mut out = Vec::with_capacity(edges.len());
            for (i, &(a, b)) in edges.iter().enumerate() {
                match (dense(a), dense(b)) {
                    (Some(da), Some(db)) if da != db => out.push((da, db)),
                    _ => return Err(i),
                }
            }
            Ok(out)
        }
        let dense_edges = if contiguous { densify(edges, direct) } else { densify(edges, search) };
        let dense_edges = match dense_edges {
            Ok(dense) => dense,
            Err(i) => {
                let (a, b) = edges[i];
                return Err(match [a, b].into_iter().find(|&id| lookup(id).is_none()) {
                    Some(missing) => CoreError::invalid(
                        format!("edges[{i}]"),
                        format!("waypoint {missing} is not in the snapshot"),
                    ),
                    None => CoreError::invalid(format!("edges[{i}]"), format!("self-loop on waypoint {a}")),
                });
            }
        };
        let graph = if lengths.is_empty() {
            WaypointGraph::new(positions, &dense_edges)?
        } else {
            WaypointGraph::with_lengths(positions, &dense_edges, lengths)?
        };
        let mut robot_ids = Vec::with_capacity(robots.len());
        let mut robot_at = Vec::with_capacity(robots.len());
        let mut robot_left = Vec::new();
        for (i, r) in robots.iter().enumerate() {
            let Some(from) = lookup(r.waypoint) else {
                return Err(CoreError::invalid(
                    format!("robots[{i}].waypoint"),
                    format!("waypoint {} is not in the snapshot", r.waypoint),
                ));
            };
            let at = match r.committed_to {
                None => from,
                Some(to) => {
                    let to_index = lookup(to).filter(|&t| graph.has_edge(from, t)).ok_or_else(|| {
                        CoreError::invalid(
                            format!("robots[{i}].committed_to"),
                            format!("waypoint {to} is not a neighbour of waypoint {}", r.waypoint),
                        )
                    })?;
                    if robot_left.is_empty() {
                        robot_left = vec![None; robots.len()];
                    }
                    robot_left[i] = Some(from);
                    to_index
                }
            };
            robot_ids.push(r.id);
            robot_at.push(at);
        }
        if !robot_left.is_empty() {
            // A robot in transit that would arrive where another robot is (or arrives) is the one named.
            let mut holder: std::collections::HashMap<u32, usize> =
                (0..robots.len()).filter(|&i| robot_left[i].is_none()).map(|i| (robot_at[i], i)).collect();
            for i in (0..robots.len()).filter(|&i| robot_left[i].is_some()) {
                if let Some(&j) = holder.get(&robot_at[i]) {
                    return Err(CoreError::invalid(
                        format!("robots[{i}].committed_to"),
                        format!(
                            "waypoint {} already holds robot {}",
                            ids[robot_at[i] as usize], robot_ids[j]
                        ),
                    ));
                }
                holder.insert(robot_at[i], i);
            }
        }
        let mut snapshot = Self::from_parts(ids, Arc::new(graph), interest, frontier, robot_ids, robot_at)?;
        snapshot.robot_left = robot_left;
        Ok(snapshot)
    }

    /// Builds a snapshot from dense parts (the simulator's fast path). `ids` must be strictly increasing.
    pub fn from_parts(
        ids: Vec<WaypointId>,
        graph: Arc<WaypointGraph>,
        interest: Vec<bool>,
        frontier: Vec<bool>,
        robot_ids: Vec<RobotId>,
        robot_at: Vec<u32>,
    ) -> Result<Self> {
        let n = graph.len();
        if n == 0 {
            return Err(CoreError::invalid("waypoints", "at least one waypoint is needed"));
        }
        if ids.len() != n || interest.len() != n || frontier.len() != n {
            return Err(CoreError::invalid("waypoints", "ids, flags and graph disagree in length"));
        }
        if ids.windows(2).any(|p| p[0] >= p[1]) {
            return Err(CoreError::invalid("waypoints", "ids must be strictly increasing"));
        }
        if robot_ids.is_empty() {
            return Err(CoreError::invalid("robots", "at least one robot is needed"));
        }
        if robot_ids.len() != robot_at.len() {
            return Err(CoreError::invalid("robots", "ids and waypoints disagree in length"));
        }
        let mut seen_ids = robot_ids.clone();
        seen_ids.sort_unstable();
        if let Some(p) = seen_ids.windows(2).find(|p| p[0] == p[1]) {
            let i = robot_ids.iter().rposition(|&r| r == p[0]).unwrap_or(0);
            return Err(CoreError::invalid(
                format!("robots[{i}].id"),
                format!("robot id {} is used twice", p[0]),
            ));
        }
        let mut holder = vec![usize::MAX; n];
        for (i, &at) in robot_at.iter().enumerate() {
            if at as usize >= n {
                return Err(CoreError::invalid(
                    format!("robots[{i}].waypoint"),
                    "waypoint index out of range",
                ));
            }
            if holder[at as usize] != usize::MAX {
                return Err(CoreError::invalid(
                    format!("robots[{i}].waypoint"),
                    format!(
                        "waypoint {} already holds robot {}",
                        ids[at as usize], robot_ids[holder[at as usize]]
                    ),
                ));
            }
            holder[at as usize] = i;
        }
        Ok(Self {
            ids,
            graph,
            interest,
            frontier,
            robot_ids,
            robot_at,
            robot_left: Vec::new(),
            moves_left: None,
        })
    }

    /// This snapshot with robots in transit: `left[i]` is the dense waypoint robot `i` left for the one it
    /// is committed to (where it is held now), `None` for a robot that stands.
    pub fn with_transit(mut self, left: Vec<Option<u32>>) -> Result<Self> {
        if left.len() != self.robot_at.len() {
            return Err(CoreError::invalid("robots", "transit and robots disagree in length"));
        }
        for (i, l) in left.iter().enumerate() {
            if let Some(from) = *l
                && !((from as usize) < self.len() && self.graph.has_edge(from, self.robot_at[i]))
            {
                return Err(CoreError::invalid(
                    format!("robots[{i}].waypoint"),
                    "a robot in transit must have left a neighbour of the waypoint it is committed to",
                ));
            }
        }
        self.robot_left = if left.iter().any(Option::is_some) { left } else { Vec::new() };
        Ok(self)
    }

    /// This snapshot with `moves_left` moves left in its mission (`None`: not known).
    pub fn with_moves_left(mut self, moves_left: Option<u32>) -> Self {
        self.moves_left = moves_left;
        self
    }

    /// Moves the mission has left (its time budget, counted in moves along median edges), when known:
    /// the simulators know it, a fleet may say it. A planner that looks a number of moves ahead plans
    /// for no more than this, so a policy that imitates one needs it to act as it does near the end.
    pub fn moves_left(&self) -> Option<u32> {
        self.moves_left
    }

    /// The graph over dense waypoint indices.
    pub fn graph(&self) -> &WaypointGraph {
        &self.graph
    }

    /// The shared graph handle.
    pub fn graph_arc(&self) -> &Arc<WaypointGraph> {
        &self.graph
    }

    /// Number of waypoints.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// Always false: a snapshot has at least one waypoint.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Id of dense waypoint `v`.
    pub fn id(&self, v: u32) -> WaypointId {
        self.ids[v as usize]
    }

    /// Ids of all waypoints, ascending.
    pub fn ids(&self) -> &[WaypointId] {
        &self.ids
    }

    /// Dense index of waypoint `id`, if present.
    pub fn index_of(&self, id: WaypointId) -> Option<u32> {
        self.ids.binary_search(&id).ok().map(|v| v as u32)
    }

    /// True when dense waypoint `v` still needs a visit.
    pub fn is_interest(&self, v: u32) -> bool {
        self.interest[v as usize]
    }

    /// True when dense waypoint `v` is a frontier waypoint.
    pub fn is_frontier(&self, v: u32) -> bool {
        self.frontier[v as usize]
    }

    /// Interest flags by dense index.
    pub fn interest_flags(&self) -> &[bool] {
        &self.interest
    }

    /// Frontier flags by dense index.
    pub fn frontier_flags(&self) -> &[bool] {
        &self.frontier
    }

    /// Number of robots.
    pub fn num_robots(&self) -> usize {
        self.robot_ids.len()
    }

    /// Robot ids in snapshot order.
    pub fn robot_ids(&self) -> &[RobotId] {
        &self.robot_ids
    }

    /// Dense waypoint of every robot, in snapshot order: where it stands, or in transit the waypoint it is
    /// committed to.
    pub fn robot_waypoints(&self) -> &[u32] {
        &self.robot_at
    }

    /// In transit, the dense waypoint robot `robot` left; `None` when it stands on its waypoint.
    pub fn robot_left(&self, robot: usize) -> Option<u32> {
        self.robot_left.get(robot).copied().flatten()
    }

    /// The dense waypoint robot `robot` last stood on: its own, or in transit the one it left.
    pub fn robot_standing(&self, robot: usize) -> u32 {
        self.robot_left(robot).unwrap_or(self.robot_at[robot])
    }

    /// Whether any robot is in transit.
    pub fn has_transit(&self) -> bool {
        self.robot_left.iter().any(Option::is_some)
    }

    /// The waypoints as client-facing records, ascending by id.
    pub fn waypoint_states(&self) -> impl Iterator<Item = WaypointState> + '_ {
        (0..self.len() as u32).map(|v| WaypointState {
            id: self.id(v),
            position: self.graph.position(v),
            interest: self.is_interest(v),
            frontier: self.is_frontier(v),
        })
    }

    /// Candidate next waypoints of robot `robot` (dense): its own waypoint first, then its neighbours.
    pub fn candidates(&self, robot: usize) -> impl Iterator<Item = u32> + '_ {
        let at = self.robot_at[robot];
        std::iter::once(at).chain(self.graph.neighbours(at).iter().copied())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wp(id: u64, x: f64) -> WaypointState {
        WaypointState { id, position: [x, 0.0], interest: id == 10, frontier: false }
    }

    #[test]
    fn sorts_by_id_and_validates() {
        let s = Snapshot::new(
            &[wp(30, 10.0), wp(10, 0.0), wp(20, 5.0)],
            &[(10, 20), (30, 20)],
            &[RobotState::at(7, 20)],
        )
        .unwrap();
        assert_eq!(s.ids(), &[10, 20, 30]);
        assert_eq!(s.robot_waypoints(), &[1]);
        assert_eq!(s.candidates(0).collect::<Vec<_>>(), vec![1, 0, 2]);
        assert!(s.is_interest(0) && !s.is_interest(1));

        let e = |w: &[WaypointState], ed: &[(u64, u64)], r: &[RobotState]| {
            Snapshot::new(w, ed, r).unwrap_err().to_string()
        };
        let r = [RobotState::at(1, 10)];
        assert!(e(&[], &[], &r).contains("waypoints"));
        assert!(e(&[wp(10, 0.0), wp(10, 1.0)], &[], &r).contains("waypoints[1].id"));
        assert!(e(&[wp(10, f64::NAN)], &[], &r).contains("waypoints[0].position"));
        assert!(e(&[wp(10, 0.0)], &[(10, 11)], &r).contains("edges[0]: waypoint 11"));
        assert!(e(&[wp(10, 0.0)], &[], &[RobotState::at(1, 99)]).contains("robots[0].waypoint"));
        assert!(e(&[wp(10, 0.0)], &[], &[]).contains("robots"));
        let two = [RobotState::at(1, 10), RobotState::at(2, 10)];
        assert!(
            e(&[wp(10, 0.0)], &[], &two).contains("robots[1].waypoint: waypoint 10 already holds robot 1")
        );
        let dup = [RobotState::at(1, 10), RobotState::at(1, 20)];
        assert!(e(&[wp(10, 0.0), wp(20, 5.0)], &[], &dup).contains("robots[1].id"));
    }

    #[test]
    fn robots_in_transit_hold_the_waypoint_they_are_committed_to() {
        let w = [wp(10, 0.0), wp(20, 5.0), wp(30, 10.0)];
        let edges = [(10, 20), (20, 30)];
        let moving = RobotState { id: 1, waypoint: 10, committed_to: Some(20) };
        // Robot 2 stands on the waypoint robot 1 left: that is free.
        let s = Snapshot::new(&w, &edges, &[moving, RobotState::at(2, 10)]).unwrap();
        assert_eq!(s.robot_waypoints(), &[1, 0]);
        assert_eq!((s.robot_left(0), s.robot_left(1)), (Some(0), None));
        assert_eq!((s.robot_standing(0), s.robot_standing(1)), (0, 0));
        assert!(s.has_transit());
        let e = |r: &[RobotState]| Snapshot::new(&w, &edges, r).unwrap_err().to_string();
        let far = RobotState { committed_to: Some(30), ..moving };
        assert!(e(&[far]).contains("robots[0].committed_to: waypoint 30 is not a neighbour of waypoint 10"));
        let unknown = RobotState { committed_to: Some(99), ..moving };
        assert!(e(&[unknown]).contains("robots[0].committed_to"));
        // Arriving where a robot stands, or where another arrives: the one in transit is named.
        assert!(
            e(&[RobotState::at(2, 20), moving])
                .contains("robots[1].committed_to: waypoint 20 already holds robot 2")
        );
        let other = RobotState { id: 3, waypoint: 30, committed_to: Some(20) };
        assert!(e(&[moving, other]).contains("robots[1].committed_to: waypoint 20 already holds robot 1"));
    }

    #[test]
    fn ids_without_gaps_index_directly_and_the_same_as_with_gaps() {
        // 5..9 (contiguous, looked up by offset) and 5, 7, ..., 13 (searched): the same graph.
        let build = |step: u64| {
            let w: Vec<WaypointState> = (0..5).rev().map(|i| wp(5 + step * i, i as f64)).collect();
            let edges: Vec<(u64, u64)> = (0..4).map(|i| (5 + step * i, 5 + step * (i + 1))).collect();
            Snapshot::new(&w, &edges, &[RobotState::at(1, 5 + step * 2)]).unwrap()
        };
        let (dense, sparse) = (build(1), build(2));
        assert_eq!(dense.ids(), &[5, 6, 7, 8, 9]);
        assert_eq!(dense.robot_waypoints(), sparse.robot_waypoints());
        for v in 0..5 {
            assert_eq!(dense.graph().neighbours(v), sparse.graph().neighbours(v));
        }
        // Outside the contiguous range, below and above, is not in the snapshot.
        let w: Vec<WaypointState> = (5..10).map(|i| wp(i, i as f64)).collect();
        let r = [RobotState::at(1, 5)];
        for missing in [4, 10] {
            let err = Snapshot::new(&w, &[(5, missing)], &r).unwrap_err().to_string();
            assert!(err.contains(&format!("edges[0]: waypoint {missing} is not")), "{err}");
        }
    }
}
