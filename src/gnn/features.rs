//! The observation graph: a snapshot as GNN input (nodes, edges, features, candidate edges per robot).
//!
//! Nodes are the robots (`0..R`) then the waypoints (`R..R+N`, in snapshot order). Node features are
//! `[robot, waypoint, interest, frontier]` for both tasks. Edges are the motion edges in both directions,
//! then for each robot and each of its candidates (its own waypoint first, then its neighbours) an edge
//! candidate -> robot and one robot -> candidate. The edge feature is the length divided by the median
//! motion-edge length, so maps of other scales look alike. Candidate counts vary; nothing is padded.

use crate::core::snapshot::Snapshot;

/// Node feature width.
pub const NODE_FEATURES: usize = 4;

/// Edge feature width.
pub const EDGE_FEATURES: usize = 1;

/// A snapshot as arrays a GNN consumes.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsGraph {
    /// Number of robots (the first nodes).
    pub n_robots: usize,
    /// Number of nodes (robots plus waypoints).
    pub n_nodes: usize,
    /// Row-major `[n_nodes, NODE_FEATURES]`.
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
    /// Builds the observation graph of `snapshot`.
    pub fn from_snapshot(snapshot: &Snapshot) -> Self {
        let r = snapshot.num_robots() as u32;
        Self::over(snapshot, 0..snapshot.len() as u32, |v| Some(v + r))
    }

    /// The part of [`ObsGraph::from_snapshot`] a `k`-layer model reads: the robots and the waypoints
    /// within `k + 1` hops of one (the model's cone is `k`; one more keeps every in-edge of the cone's
    /// nodes), with the edges among them, in the same order as the whole graph has them, so that a
    /// `k`-layer model's logits are the same to the bit (candidate waypoints keep the snapshot's dense
    /// indices). A decision on a 175 000-waypoint map then reads a few thousand waypoints.
    pub fn near_robots(snapshot: &Snapshot, k: usize) -> Self {
        let graph = snapshot.graph();
        let (r, n) = (snapshot.num_robots(), graph.len());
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
            if hops[u as usize] as usize > k {
                continue;
            }
            for &w in graph.neighbours(u) {
                if hops[w as usize] == u32::MAX {
                    hops[w as usize] = hops[u as usize] + 1;
                    queue.push(w);
                }
            }
        }
        if queue.len() == n {
            return Self::from_snapshot(snapshot);
        }
        // Kept waypoints in snapshot order, renumbered after the robots.
        queue.sort_unstable();
        let mut node = vec![u32::MAX; n];
        for (i, &v) in queue.iter().enumerate() {
            node[v as usize] = (r + i) as u32;
        }
        Self::over(snapshot, queue.iter().copied(), |v| Some(node[v as usize]).filter(|&i| i != u32::MAX))
    }

    /// The observation graph on the waypoints `kept` (ascending dense indices; each robot's candidates
    /// among them), `node(v)` being waypoint `v`'s node (after the robots' `0..R`) and `None` for one
    /// left out, whose edges are left out too. Edge features are scaled by the whole graph's median
    /// edge length, whatever is kept.
    fn over(
        snapshot: &Snapshot,
        kept: impl Iterator<Item = u32> + Clone,
        node: impl Fn(u32) -> Option<u32>,
    ) -> Self {
        let graph = snapshot.graph();
        let r = snapshot.num_robots();
        let scale = graph.median_edge_length().filter(|&m| m > 0.0).unwrap_or(1.0);
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let mut node_features = Vec::with_capacity((r + kept.clone().count()) * NODE_FEATURES);
        for _ in 0..r {
            node_features.extend_from_slice(&[1.0, 0.0, 0.0, 0.0]);
        }
        for v in kept.clone() {
            node_features.extend_from_slice(&[
                0.0,
                1.0,
                flag(snapshot.is_interest(v)),
                flag(snapshot.is_frontier(v)),
            ]);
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
            n_nodes: node_features.len() / NODE_FEATURES,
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
