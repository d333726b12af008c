//! The observation graph: a snapshot as GNN input (nodes, edges, features, candidate edges per robot).
//!
//! Nodes are the robots (`0..R`) then the waypoints (`R..R+N`, in snapshot order). Node features are
//! `[robot, waypoint, interest, frontier]` for both tasks (the paper's set); the `distances` set adds three
//! hop distances per waypoint (see [`FeatureSet`]). Edges are the motion edges in both directions,
//! then for each robot and each of its candidates (its own waypoint first, then its neighbours) an edge
//! candidate -> robot and one robot -> candidate. The edge feature is the length divided by the median
//! motion-edge length, so maps of other scales look alike. Candidate counts vary; nothing is padded.

use serde::{Deserialize, Serialize};

use crate::core::snapshot::Snapshot;

/// Node feature width of the paper's set.
pub const NODE_FEATURES: usize = 4;

/// How far the `distances` features look: a hop distance beyond it reads as "none".
pub const DISTANCE_CAP: u32 = 24;

/// What a node carries.
///
/// `distances` adds, per waypoint, `1 / (1 + d)` for `d` the hop distance to the nearest interest
/// waypoint, the nearest frontier waypoint and the nearest robot (0 when there is none within
/// [`DISTANCE_CAP`] hops); robots carry 0 there. Why: the mean over neighbours that a message-passing step
/// takes cannot keep a minimum over 19 steps, and a minimum distance is what routing to the nearest work,
/// away from the other robots, needs; three breadth-first searches, linear in the waypoints searched,
/// give it exactly.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum FeatureSet {
    /// The paper's four flags.
    #[default]
    #[serde(rename = "paper")]
    Paper,
    /// The flags and three hop distances.
    #[serde(rename = "distances")]
    Distances,
}

impl FeatureSet {
    /// Both sets.
    pub const ALL: [FeatureSet; 2] = [FeatureSet::Paper, FeatureSet::Distances];

    /// Node feature width.
    pub fn node_width(self) -> usize {
        match self {
            Self::Paper => NODE_FEATURES,
            Self::Distances => NODE_FEATURES + 3,
        }
    }

    /// Its one spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Distances => "distances",
        }
    }

    /// The set of that spelling.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name)
    }

    /// Hops beyond a node that its features depend on.
    fn reach(self) -> u32 {
        match self {
            Self::Paper => 0,
            Self::Distances => DISTANCE_CAP,
        }
    }
}

/// Edge feature width.
pub const EDGE_FEATURES: usize = 1;

/// A snapshot as arrays a GNN consumes.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsGraph {
    /// Number of robots (the first nodes).
    pub n_robots: usize,
    /// Number of nodes (robots plus waypoints).
    pub n_nodes: usize,
    /// Node feature width (its [`FeatureSet`]'s).
    pub node_width: usize,
    /// Row-major `[n_nodes, node_width]`.
    pub node_features: Vec<f32>,
    /// Sender node of each edge.
    pub senders: Vec<u32>,
    /// Receiver node of each edge.
    pub receivers: Vec<u32>,
    /// `[n_edges, EDGE_FEATURES]`.
    pub edge_features: Vec<f32>,
    /// Index (into the edges) of each candidate -> robot edge, grouped by robot.
    pub candidate_edges: Vec<u32>,
    /// Robot r's candidates are `candidate_offsets[r]..candidate_offsets[r + 1]`.
    pub candidate_offsets: Vec<u32>,
    /// Snapshot waypoint (dense index) of each candidate.
    pub candidate_waypoints: Vec<u32>,
}

impl ObsGraph {
    /// Builds the observation graph of `snapshot` with the paper's features.
    pub fn from_snapshot(snapshot: &Snapshot) -> Self {
        Self::with_features(snapshot, FeatureSet::Paper)
    }

    /// Builds the observation graph of `snapshot` with `features`.
    pub fn with_features(snapshot: &Snapshot, features: FeatureSet) -> Self {
        let r = snapshot.num_robots() as u32;
        let extra = distance_features(snapshot, features, None);
        Self::over(snapshot, 0..snapshot.len() as u32, |v| Some(v + r), features, &extra)
    }

    /// The part of [`ObsGraph::with_features`] a `k`-layer model reads: the robots and the waypoints
    /// within `k + 1` hops of one (the model's cone is `k`; one more keeps every in-edge of the cone's
    /// nodes), with the edges among them, in the same order as the whole graph has them, so that a
    /// `k`-layer model's logits are the same to the bit (candidate waypoints keep the snapshot's dense
    /// indices). A decision on a 175 000-waypoint map then reads a few thousand waypoints. The distance
    /// features are searched within [`DISTANCE_CAP`] hops more, which holds every path they can take, so
    /// they too are the whole graph's.
    pub fn near_robots(snapshot: &Snapshot, k: usize, features: FeatureSet) -> Self {
        let graph = snapshot.graph();
        let (r, n) = (snapshot.num_robots(), graph.len());
        let keep = k as u32 + 1;
        let depth = keep + features.reach();
        // A robot's candidates are one hop from it: a waypoint `h >= 1` hops from a robot's waypoint is
        // `h` hops from the robot, and the waypoint itself one.
        let mut hops = vec![u32::MAX; n];
        let mut queue: Vec<u32> = Vec::new();
        for &w in snapshot.robot_waypoints() {
            if hops[w as usize] == u32::MAX {
                hops[w as usize] = 0;
                queue.push(w);
            }
        }
        let mut head = 0;
        while head < queue.len() {
            let u = queue[head];
            head += 1;
            if hops[u as usize] >= depth {
                continue;
            }
            for &w in graph.neighbours(u) {
                if hops[w as usize] == u32::MAX {
                    hops[w as usize] = hops[u as usize] + 1;
                    queue.push(w);
                }
            }
        }
        let mut kept: Vec<u32> = queue.iter().copied().filter(|&v| hops[v as usize] <= keep).collect();
        if kept.len() == n {
            return Self::with_features(snapshot, features);
        }
        let extra = distance_features(snapshot, features, Some(&hops));
        // Kept waypoints in snapshot order, renumbered after the robots.
        kept.sort_unstable();
        let mut node = vec![u32::MAX; n];
        for (i, &v) in kept.iter().enumerate() {
            node[v as usize] = (r + i) as u32;
        }
        Self::over(
            snapshot,
            kept.iter().copied(),
            |v| Some(node[v as usize]).filter(|&i| i != u32::MAX),
            features,
            &extra,
        )
    }

    /// The observation graph on the waypoints `kept` (ascending dense indices; each robot's candidates
    /// among them), `node(v)` being waypoint `v`'s node (after the robots' `0..R`) and `None` for one
    /// left out, whose edges are left out too. Edge features are scaled by the whole graph's median
    /// edge length, whatever is kept.
    fn over(
        snapshot: &Snapshot,
        kept: impl Iterator<Item = u32> + Clone,
        node: impl Fn(u32) -> Option<u32>,
        features: FeatureSet,
        extra: &[[f32; 3]],
    ) -> Self {
        let graph = snapshot.graph();
        let r = snapshot.num_robots();
        let scale = graph.median_edge_length().filter(|&m| m > 0.0).unwrap_or(1.0);
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let width = features.node_width();
        let distances = features == FeatureSet::Distances;
        let mut node_features = Vec::with_capacity((r + kept.clone().count()) * width);
        for _ in 0..r {
            node_features.extend_from_slice(&[1.0, 0.0, 0.0, 0.0]);
            if distances {
                node_features.extend_from_slice(&[0.0; 3]);
            }
        }
        for v in kept.clone() {
            node_features.extend_from_slice(&[
                0.0,
                1.0,
                flag(snapshot.is_interest(v)),
                flag(snapshot.is_frontier(v)),
            ]);
            if distances {
                node_features.extend_from_slice(&extra[v as usize]);
            }
        }
        let n_motion: usize = kept.clone().map(|v| graph.degree(v)).sum();
        let n_candidates: usize = snapshot.robot_waypoints().iter().map(|&w| graph.degree(w) + 1).sum();
        let n_edges = n_motion + 2 * n_candidates;
        let mut senders = Vec::with_capacity(n_edges);
        let mut receivers = Vec::with_capacity(n_edges);
        let mut edge_features = Vec::with_capacity(n_edges);
        for u in kept {
            let Some(from) = node(u) else { continue };
            for &w in graph.neighbours(u) {
                if let Some(to) = node(w) {
                    senders.push(from);
                    receivers.push(to);
                    edge_features.push((graph.edge_length(u, w) / scale) as f32);
                }
            }
        }
        let mut candidate_edges = Vec::with_capacity(n_candidates);
        let mut candidate_offsets = Vec::with_capacity(r + 1);
        let mut candidate_waypoints = Vec::with_capacity(n_candidates);
        candidate_offsets.push(0);
        for robot in 0..r {
            let at = snapshot.robot_waypoints()[robot];
            for c in snapshot.candidates(robot) {
                let cn = node(c).expect("a robot's candidates are kept");
                let length = (graph.edge_length(at, c) / scale) as f32;
                candidate_edges.push(senders.len() as u32);
                candidate_waypoints.push(c);
                senders.push(cn);
                receivers.push(robot as u32);
                edge_features.push(length);
                senders.push(robot as u32);
                receivers.push(cn);
                edge_features.push(length);
            }
            candidate_offsets.push(candidate_edges.len() as u32);
        }
        Self {
            n_robots: r,
            n_nodes: node_features.len() / width,
            node_width: width,
            node_features,
            senders,
            receivers,
            edge_features,
            candidate_edges,
            candidate_offsets,
            candidate_waypoints,
        }
    }

    /// Number of edges.
    pub fn n_edges(&self) -> usize {
        self.senders.len()
    }

    /// `1 / in-degree` of every node (0 for a node without incoming edges: the mean of nothing is 0).
    pub fn inverse_in_degree(&self) -> Vec<f32> {
        let mut degree = vec![0u32; self.n_nodes];
        for &r in &self.receivers {
            degree[r as usize] += 1;
        }
        degree.into_iter().map(|d| if d == 0 { 0.0 } else { 1.0 / d as f32 }).collect()
    }
}

/// Per waypoint (dense index), the `distances` set's three features (empty for the paper's set). With
/// `from_robots` (each waypoint's hops from the nearest robot, `u32::MAX` beyond a search's depth, as
/// [`ObsGraph::near_robots`] has them) the searches stay within what it reached and its hops are the
/// robot distances; without, they cover the whole graph.
fn distance_features(
    snapshot: &Snapshot,
    features: FeatureSet,
    from_robots: Option<&[u32]>,
) -> Vec<[f32; 3]> {
    if features != FeatureSet::Distances {
        return Vec::new();
    }
    let n = snapshot.len() as u32;
    let inside = |v: u32| from_robots.is_none_or(|h| h[v as usize] != u32::MAX);
    let mut out = vec![[0.0f32; 3]; n as usize];
    let mut hops = vec![u32::MAX; n as usize];
    let interest: Vec<u32> = (0..n).filter(|&v| inside(v) && snapshot.is_interest(v)).collect();
    capped_search(snapshot, &inside, interest, &mut hops, |v, d| out[v][0] = closeness(d));
    let frontier: Vec<u32> = (0..n).filter(|&v| inside(v) && snapshot.is_frontier(v)).collect();
    capped_search(snapshot, &inside, frontier, &mut hops, |v, d| out[v][1] = closeness(d));
    match from_robots {
        Some(from_robots) => {
            for (row, &d) in out.iter_mut().zip(from_robots) {
                row[2] = closeness(d);
            }
        }
        None => {
            let robots = snapshot.robot_waypoints().to_vec();
            capped_search(snapshot, &inside, robots, &mut hops, |v, d| out[v][2] = closeness(d));
        }
    }
    out
}

/// `1 / (1 + d)` within [`DISTANCE_CAP`] hops, 0 beyond.
fn closeness(d: u32) -> f32 {
    if d <= DISTANCE_CAP { 1.0 / (1.0 + d as f32) } else { 0.0 }
}

/// Breadth-first search from `sources` over the waypoints `inside` admits, to [`DISTANCE_CAP`] hops:
/// `found(v, d)` for every waypoint reached, `d` its hops from the nearest source. `hops` is scratch.
fn capped_search(
    snapshot: &Snapshot,
    inside: &impl Fn(u32) -> bool,
    mut queue: Vec<u32>,
    hops: &mut [u32],
    mut found: impl FnMut(usize, u32),
) {
    hops.fill(u32::MAX);
    for &v in &queue {
        hops[v as usize] = 0;
    }
    let mut head = 0;
    while head < queue.len() {
        let u = queue[head];
        head += 1;
        let d = hops[u as usize];
        found(u as usize, d);
        if d >= DISTANCE_CAP {
            continue;
        }
        for &w in snapshot.graph().neighbours(u) {
            if hops[w as usize] == u32::MAX && inside(w) {
                hops[w as usize] = d + 1;
                queue.push(w);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::snapshot::{RobotState, WaypointState};

    #[test]
    fn layout_and_features() {
        let wps: Vec<WaypointState> = (0..3)
            .map(|id| WaypointState {
                id,
                position: [id as f64 * 10.0, 0.0],
                interest: id == 2,
                frontier: id == 0,
            })
            .collect();
        let snap = Snapshot::new(&wps, &[(0, 1), (1, 2)], &[RobotState::at(5, 1)]).unwrap();
        let g = ObsGraph::from_snapshot(&snap);
        assert_eq!((g.n_robots, g.n_nodes, g.n_edges()), (1, 4, 4 + 6));
        assert_eq!(&g.node_features[..8], &[1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0]);
        assert_eq!(g.candidate_waypoints, vec![1, 0, 2]);
        assert_eq!(g.candidate_offsets, vec![0, 3]);
        let first = g.candidate_edges[0] as usize;
        assert_eq!((g.senders[first], g.receivers[first], g.edge_features[first]), (2, 0, 0.0));
        let second = g.candidate_edges[1] as usize;
        assert_eq!((g.senders[second], g.receivers[second], g.edge_features[second]), (1, 0, 1.0));
        assert_eq!(g.inverse_in_degree()[0], 1.0 / 3.0);
    }
}
