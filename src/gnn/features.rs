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
    /// `distances` and, per waypoint, `1 / (1 + d)` for `d` the hop distance to the second-nearest robot
    /// (another robot than the nearest; 0 when there is none within [`DISTANCE_CAP`] hops). Why: with the
    /// nearest robot's distance alone a waypoint cannot say whether it is contested, and which robot
    /// should go where the work is, given where the others are, is the decision the expert makes jointly.
    #[serde(rename = "rivals")]
    Rivals,
    /// `distances` and three features of each waypoint's territory, the waypoints whose nearest robot is
    /// its nearest robot (ties to the lowest robot index; none beyond [`DISTANCE_CAP`] hops): `1 / (1 +
    /// d)` for `d` the hops to the nearest interest waypoint and to the nearest frontier waypoint of the
    /// same territory along a path inside it, and `n / (n + 16)` for `n` the territory's interest
    /// waypoints. Why: the students of every recipe so far cross covered ground more than the expert
    /// (a third of their moves land on visited waypoints, a fifth of the open-loop expert's), and
    /// splitting the work by territory is the classic team coverage rule; whether a robot's own region
    /// still holds work, and which way it lies, is the split that a mean over 19 hops cannot compute.
    #[serde(rename = "territory")]
    Territory,
    /// `territory` and, on every node, the mission's clock: `min(m, CLOCK_CAP) / CLOCK_CAP` for `m` the
    /// snapshot's moves left ([`Snapshot::moves_left`]; 1 when it is not known, as for a mission far
    /// from its end). Why: the expert plans `min(H, m)` moves ahead, so near the end it takes the work
    /// it can still reach rather than the richer work beyond (dropping its clock costs it 2.7 of 91.2 on
    /// a validation set), and a student that cannot tell the end from the middle learns an average of
    /// the two.
    #[serde(rename = "clock")]
    Clock,
    /// `territory` and two features of the neighbouring territories: `n / (n + 16)` for `n` the interest
    /// waypoints of the territory of the waypoint's nearest robot other than its owner (0 when none is
    /// within [`DISTANCE_CAP`] hops), and `1 / (1 + d)` for `d` the hops to the nearest interest waypoint
    /// of another territory than its own (or of none). Why: with its own territory's features alone a
    /// robot whose region is spent cannot tell a neighbour that has more work than it can do from one
    /// that is nearly done, nor which way the work it could take over lies; splitting the team's work
    /// unevenly is where the students' gap to the expert grows with the team (`arl-full-10r`,
    /// 100 robots).
    #[serde(rename = "neighbours")]
    Neighbours,
}

impl FeatureSet {
    /// Every set.
    pub const ALL: [FeatureSet; 6] = [
        FeatureSet::Paper,
        FeatureSet::Distances,
        FeatureSet::Rivals,
        FeatureSet::Territory,
        FeatureSet::Clock,
        FeatureSet::Neighbours,
    ];

    /// Node feature width.
    pub fn node_width(self) -> usize {
        match self {
            Self::Paper => NODE_FEATURES,
            Self::Distances => NODE_FEATURES + 3,
            Self::Rivals => NODE_FEATURES + 4,
            Self::Territory => NODE_FEATURES + TERRITORY_FEATURES,
            Self::Clock => NODE_FEATURES + TERRITORY_FEATURES + 1,
            Self::Neighbours => NODE_FEATURES + EXTRA_FEATURES,
        }
    }

    /// Its one spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Distances => "distances",
            Self::Rivals => "rivals",
            Self::Territory => "territory",
            Self::Clock => "clock",
            Self::Neighbours => "neighbours",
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
            Self::Distances | Self::Rivals | Self::Territory | Self::Clock | Self::Neighbours => DISTANCE_CAP,
        }
    }

    /// Whether the set ends every node with the clock.
    fn has_clock(self) -> bool {
        self == Self::Clock
    }

    /// Whether the set carries the territory features.
    fn has_territory(self) -> bool {
        matches!(self, Self::Territory | Self::Clock | Self::Neighbours)
    }
}

/// Features a waypoint carries after the four flags from the `territory` set's searches.
const TERRITORY_FEATURES: usize = 6;

/// Most features a waypoint carries after the four flags from its searches (the `neighbours` set's).
const EXTRA_FEATURES: usize = TERRITORY_FEATURES + 2;

/// Moves left at and beyond which the `clock` feature reads 1: above the expert's lookahead (19), so
/// that every horizon it cuts short reads differently.
pub const CLOCK_CAP: u32 = DISTANCE_CAP;

/// The `clock` feature of `snapshot`.
fn clock(snapshot: &Snapshot) -> f32 {
    snapshot.moves_left().map_or(1.0, |m| m.min(CLOCK_CAP) as f32 / CLOCK_CAP as f32)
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

#[cfg(test)]
impl ObsGraph {
    /// A graph of robots' candidates only (`offsets` into `waypoints`, each robot's own waypoint first),
    /// with no features or edges: for tests of what reads only the candidates (decoders, the team loss).
    pub(crate) fn of_candidates(offsets: Vec<u32>, waypoints: Vec<u32>) -> Self {
        let robots = offsets.len().saturating_sub(1);
        Self {
            n_robots: robots,
            n_nodes: robots,
            node_width: 0,
            node_features: Vec::new(),
            senders: Vec::new(),
            receivers: Vec::new(),
            edge_features: Vec::new(),
            candidate_edges: Vec::new(),
            candidate_offsets: offsets,
            candidate_waypoints: waypoints,
        }
    }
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
        extra: &[[f32; EXTRA_FEATURES]],
    ) -> Self {
        let graph = snapshot.graph();
        let r = snapshot.num_robots();
        let scale = graph.median_edge_length().filter(|&m| m > 0.0).unwrap_or(1.0);
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let width = features.node_width();
        // Extra features after the four flags: 3 distances, then a fourth for `rivals`, three for
        // `territory` or five for `neighbours`; then the clock.
        let clock = features.has_clock().then(|| clock(snapshot));
        let n_extra = width - NODE_FEATURES - usize::from(clock.is_some());
        let mut node_features = Vec::with_capacity((r + kept.clone().count()) * width);
        for _ in 0..r {
            node_features.extend_from_slice(&[1.0, 0.0, 0.0, 0.0]);
            node_features.extend(std::iter::repeat_n(0.0, n_extra));
            node_features.extend(clock);
        }
        for v in kept.clone() {
            node_features.extend_from_slice(&[
                0.0,
                1.0,
                flag(snapshot.is_interest(v)),
                flag(snapshot.is_frontier(v)),
            ]);
            if n_extra > 0 {
                node_features.extend_from_slice(&extra[v as usize][..n_extra]);
            }
            node_features.extend(clock);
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
) -> Vec<[f32; EXTRA_FEATURES]> {
    if features == FeatureSet::Paper {
        return Vec::new();
    }
    let n = snapshot.len() as u32;
    let inside = |v: u32| from_robots.is_none_or(|h| h[v as usize] != u32::MAX);
    let mut out = vec![[0.0f32; EXTRA_FEATURES]; n as usize];
    let mut hops = vec![u32::MAX; n as usize];
    let interest: Vec<u32> = (0..n).filter(|&v| inside(v) && snapshot.is_interest(v)).collect();
    let step = |_: u32, w: u32| inside(w);
    capped_search(snapshot, &step, interest, &mut hops, |v, d| out[v][0] = closeness(d));
    let frontier: Vec<u32> = (0..n).filter(|&v| inside(v) && snapshot.is_frontier(v)).collect();
    capped_search(snapshot, &step, frontier, &mut hops, |v, d| out[v][1] = closeness(d));
    match from_robots {
        // The nearest robot's distance comes with the second-nearest's.
        _ if features == FeatureSet::Rivals => {
            let robots = robot_sources(snapshot);
            two_nearest_search(snapshot, &inside, &robots, |v, rank, _, d| out[v][2 + rank] = closeness(d));
        }
        Some(from_robots) => {
            for (row, &d) in out.iter_mut().zip(from_robots) {
                row[2] = closeness(d);
            }
        }
        None => {
            let robots = snapshot.robot_waypoints().to_vec();
            capped_search(snapshot, &step, robots, &mut hops, |v, d| out[v][2] = closeness(d));
        }
    }
    if features.has_territory() {
        territory_features(snapshot, &inside, features == FeatureSet::Neighbours, &mut out);
    }
    out
}

/// The `territory` set's three features into `out[v][3..6]`: each waypoint's owner is its nearest robot
/// within [`DISTANCE_CAP`] hops, ties to the lowest index (one breadth-first search from all robots at
/// once); then searches from the interest and from the
/// frontier waypoints that have an owner, stepping only between waypoints of one owner, give the hops to
/// the territory's nearest work along a path inside it. Every waypoint these read is within
/// [`DISTANCE_CAP`] hops of a robot, so the part of the graph [`ObsGraph::near_robots`] searches holds
/// them all. With `neighbours`, also the `neighbours` set's two into `out[v][6..8]`: one more search
/// from every robot finds each waypoint's nearest robot other than its owner, and one from every
/// interest waypoint, labelled by its owner, the nearest interest waypoint of another territory; the
/// latter reads interest waypoints up to [`DISTANCE_CAP`] hops beyond the robots' reach, which the part
/// [`ObsGraph::near_robots`] searches (twice that from a robot) holds too.
fn territory_features(
    snapshot: &Snapshot,
    inside: &impl Fn(u32) -> bool,
    neighbours: bool,
    out: &mut [[f32; EXTRA_FEATURES]],
) {
    let graph = snapshot.graph();
    let n = snapshot.len();
    let mut owner = vec![u32::MAX; n];
    let mut hops = vec![u32::MAX; n];
    let mut queue: Vec<u32> = Vec::new();
    for (r, &w) in snapshot.robot_waypoints().iter().enumerate() {
        if owner[w as usize] == u32::MAX {
            owner[w as usize] = r as u32;
            hops[w as usize] = 0;
            queue.push(w);
        }
    }
    let mut head = 0;
    while head < queue.len() {
        let u = queue[head];
        head += 1;
        if hops[u as usize] >= DISTANCE_CAP {
            continue;
        }
        for &w in graph.neighbours(u) {
            if owner[w as usize] == u32::MAX && inside(w) {
                owner[w as usize] = owner[u as usize];
                hops[w as usize] = hops[u as usize] + 1;
                queue.push(w);
            } else if hops[w as usize] == hops[u as usize] + 1 {
                // Every waypoint one hop nearer is expanded before `w` is, so `w`'s owner is final then.
                owner[w as usize] = owner[w as usize].min(owner[u as usize]);
            }
        }
    }
    let owned = |v: u32| owner[v as usize] != u32::MAX;
    let mut work = vec![0u32; snapshot.num_robots()];
    for v in (0..n as u32).filter(|&v| owned(v) && snapshot.is_interest(v)) {
        work[owner[v as usize] as usize] += 1;
    }
    for v in (0..n as u32).filter(|&v| owned(v)) {
        out[v as usize][5] = work_share(work[owner[v as usize] as usize]);
    }
    let same_owner = |u: u32, w: u32| owner[w as usize] == owner[u as usize];
    let interest: Vec<u32> = (0..n as u32).filter(|&v| owned(v) && snapshot.is_interest(v)).collect();
    capped_search(snapshot, &same_owner, interest, &mut hops, |v, d| out[v][3] = closeness(d));
    let frontier: Vec<u32> = (0..n as u32).filter(|&v| owned(v) && snapshot.is_frontier(v)).collect();
    capped_search(snapshot, &same_owner, frontier, &mut hops, |v, d| out[v][4] = closeness(d));
    if !neighbours {
        return;
    }
    let mut other = vec![u32::MAX; n];
    two_nearest_search(snapshot, inside, &robot_sources(snapshot), |v, _, robot, _| {
        if robot != owner[v] && other[v] == u32::MAX {
            other[v] = robot;
        }
    });
    for (row, robot) in out.iter_mut().zip(other) {
        if robot != u32::MAX {
            row[6] = work_share(work[robot as usize]);
        }
    }
    // Interest waypoints beyond every robot's reach belong to no territory: one label for them all.
    let interest: Vec<(u32, u32)> = (0..n as u32)
        .filter(|&v| inside(v) && snapshot.is_interest(v))
        .map(|v| (v, owner[v as usize]))
        .collect();
    let mut foreign = vec![u32::MAX; n];
    two_nearest_search(snapshot, inside, &interest, |v, _, label, d| {
        if label != owner[v] && foreign[v] == u32::MAX {
            foreign[v] = d;
        }
    });
    for (row, d) in out.iter_mut().zip(foreign) {
        row[7] = closeness(d);
    }
}

/// Breadth-first search from labelled `sources` (waypoint, label) at once, over the waypoints `inside`
/// admits, to [`DISTANCE_CAP`] hops, where a waypoint takes the first two distinct labels that reach it:
/// `found(v, rank, label, d)` for every waypoint a source reaches, `d` its hops from the nearest source
/// (`rank` 0) and, when a source of another label reaches it, from the nearest of those (`rank` 1).
/// Breadth-first order makes the first two arrivals of distinct labels the two nearest, so the cost is at
/// most two searches'. With the robots' waypoints labelled by robot these are the two nearest robots.
fn two_nearest_search(
    snapshot: &Snapshot,
    inside: &impl Fn(u32) -> bool,
    sources: &[(u32, u32)],
    mut found: impl FnMut(usize, usize, u32, u32),
) {
    let n = snapshot.len();
    // Per waypoint the labels that reached it, at most two.
    let mut reached: Vec<[u32; 2]> = vec![[NO_LABEL; 2]; n];
    let mut queue: Vec<(u32, u32, u32)> = Vec::new();
    let mut arrive = |w: u32, label: u32, d: u32, queue: &mut Vec<(u32, u32, u32)>| {
        let slot = &mut reached[w as usize];
        let rank = if slot[0] == NO_LABEL {
            0
        } else if slot[1] == NO_LABEL && slot[0] != label {
            1
        } else {
            return;
        };
        slot[rank] = label;
        found(w as usize, rank, label, d);
        queue.push((w, label, d));
    };
    for &(w, label) in sources {
        arrive(w, label, 0, &mut queue);
    }
    let mut head = 0;
    while head < queue.len() {
        let (u, label, d) = queue[head];
        head += 1;
        if d >= DISTANCE_CAP {
            continue;
        }
        for &w in snapshot.graph().neighbours(u) {
            if inside(w) {
                arrive(w, label, d + 1, &mut queue);
            }
        }
    }
}

/// A label no source carries in [`two_nearest_search`].
const NO_LABEL: u32 = u32::MAX - 1;

/// The robots' waypoints as [`two_nearest_search`]'s sources, each labelled by its robot.
fn robot_sources(snapshot: &Snapshot) -> Vec<(u32, u32)> {
    snapshot.robot_waypoints().iter().enumerate().map(|(r, &w)| (w, r as u32)).collect()
}

/// `n / (n + 16)` for a territory of `n` interest waypoints.
fn work_share(n: u32) -> f32 {
    n as f32 / (n as f32 + 16.0)
}

/// `1 / (1 + d)` within [`DISTANCE_CAP`] hops, 0 beyond.
fn closeness(d: u32) -> f32 {
    if d <= DISTANCE_CAP { 1.0 / (1.0 + d as f32) } else { 0.0 }
}

/// Breadth-first search from `sources` to [`DISTANCE_CAP`] hops, stepping from `u` to a neighbour `w`
/// where `step(u, w)` allows it: `found(v, d)` for every waypoint reached, `d` its hops from the nearest
/// source. `hops` is scratch.
fn capped_search(
    snapshot: &Snapshot,
    step: &impl Fn(u32, u32) -> bool,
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
            if hops[w as usize] == u32::MAX && step(u, w) {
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
    use std::sync::Arc;

    /// A `w` x `h` grid snapshot with unit spacing, the `holes` cut off from their neighbours, the robots
    /// at `robots` and each waypoint's flags from `flags(id)` (interest, frontier).
    fn holed_grid(
        w: u64,
        h: u64,
        holes: &[u64],
        robots: &[u64],
        flags: impl Fn(u64) -> (bool, bool),
    ) -> Snapshot {
        let cell = |x: u64, y: u64| y * w + x;
        let wps: Vec<WaypointState> = (0..w * h)
            .map(|id| {
                let (interest, frontier) = flags(id);
                WaypointState { id, position: [(id % w) as f64, (id / w) as f64], interest, frontier }
            })
            .collect();
        let mut edges = Vec::new();
        for y in 0..h {
            for x in 0..w {
                if x + 1 < w {
                    edges.push((cell(x, y), cell(x + 1, y)));
                }
                if y + 1 < h {
                    edges.push((cell(x, y), cell(x, y + 1)));
                }
            }
        }
        edges.retain(|(a, b)| !holes.contains(a) && !holes.contains(b));
        let states: Vec<RobotState> =
            robots.iter().enumerate().map(|(i, &c)| RobotState::at(i as u64, c)).collect();
        Snapshot::new(&wps, &edges, &states).unwrap()
    }

    /// Hops from `start` to every waypoint over the waypoints `allowed` admits (`u32::MAX`: unreached).
    fn hops_from(snap: &Snapshot, start: u32, allowed: &dyn Fn(u32) -> bool) -> Vec<u32> {
        let graph = snap.graph();
        let mut d = vec![u32::MAX; snap.len()];
        d[start as usize] = 0;
        let mut queue = std::collections::VecDeque::from([start]);
        while let Some(u) = queue.pop_front() {
            for &v in graph.neighbours(u) {
                if d[v as usize] == u32::MAX && allowed(v) {
                    d[v as usize] = d[u as usize] + 1;
                    queue.push_back(v);
                }
            }
        }
        d
    }

    /// Hops from each robot to every waypoint, and each waypoint's owner by those searches: its nearest
    /// robot within [`DISTANCE_CAP`] hops, ties to the lowest index.
    fn owners(snap: &Snapshot) -> (Vec<Vec<u32>>, Vec<Option<usize>>) {
        let each: Vec<Vec<u32>> =
            snap.robot_waypoints().iter().map(|&r| hops_from(snap, r, &|_| true)).collect();
        let owner = (0..snap.len())
            .map(|v| {
                let (d, r) = (0..each.len()).map(|r| (each[r][v], r)).min().unwrap();
                (d <= DISTANCE_CAP).then_some(r)
            })
            .collect();
        (each, owner)
    }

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

    /// The `rivals` feature against a search from each robot alone, on the whole graph and on the part a
    /// 3-layer model reads.
    #[test]
    fn rivals_is_the_second_nearest_robot() {
        // A 30 x 4 grid with a few cells left out, robots spread along it.
        let w = 30u64;
        let cell = |x: u64, y: u64| y * w + x;
        let holes = [cell(5, 1), cell(5, 2), cell(17, 0), cell(17, 1), cell(17, 2)];
        let robots = [cell(1, 0), cell(3, 3), cell(12, 2), cell(29, 1)];
        let snap = holed_grid(w, 4, &holes, &robots, |id| (id % 7 == 0, false));
        let n = snap.len();
        let each: Vec<Vec<u32>> =
            snap.robot_waypoints().iter().map(|&r| hops_from(&snap, r, &|_| true)).collect();
        let expect = |v: usize| {
            let mut ds: Vec<u32> = each.iter().map(|d| d[v]).collect();
            ds.sort_unstable();
            closeness(ds[1])
        };
        let width = FeatureSet::Rivals.node_width();
        let whole = ObsGraph::with_features(&snap, FeatureSet::Rivals);
        let distances = ObsGraph::with_features(&snap, FeatureSet::Distances);
        let dw = FeatureSet::Distances.node_width();
        let r = snap.num_robots();
        for v in 0..n {
            let row = &whole.node_features[(r + v) * width..(r + v + 1) * width];
            assert_eq!(row[width - 1], expect(v), "waypoint {v}");
            assert_eq!(&row[..dw], &distances.node_features[(r + v) * dw..(r + v + 1) * dw], "waypoint {v}");
        }
        assert!((0..n).any(|v| expect(v) > 0.0) && (0..n).any(|v| expect(v) == 0.0));
        let near = ObsGraph::near_robots(&snap, 3, FeatureSet::Rivals);
        assert!(near.n_nodes < whole.n_nodes);
        // The kept waypoints are in snapshot order; each keeps its whole-graph features.
        let kept: Vec<usize> = (0..n).filter(|&v| each.iter().any(|d| d[v] <= 4)).collect();
        assert_eq!(near.n_nodes, r + kept.len());
        for (i, &v) in kept.iter().enumerate() {
            let row = &near.node_features[(r + i) * width..(r + i + 1) * width];
            assert_eq!(
                row,
                &whole.node_features[(r + v) * width..(r + v + 1) * width],
                "cut graph, waypoint {v}"
            );
        }
    }

    /// The `territory` features against searches from each robot and each waypoint alone, on the whole
    /// graph; the cut graph's are checked by the logits test in `tests/gnn.rs`.
    #[test]
    fn territory_is_the_nearest_robots_region() {
        let (w, h) = (26u64, 5u64);
        let cell = |x: u64, y: u64| y * w + x;
        let holes = [cell(6, 1), cell(6, 2), cell(6, 3), cell(15, 0), cell(15, 1), cell(15, 3)];
        // Robots 0 and 1 tie on the waypoint between them, robots 2 and 3 on the column between them.
        let robots = [cell(1, 0), cell(3, 0), cell(12, 2), cell(14, 2), cell(24, 4)];
        let snap = holed_grid(w, h, &holes, &robots, |id| (id % 5 == 0 && id % w > 8, id % 11 == 0));
        let n = snap.len();
        let (_, owner) = owners(&snap);
        assert!((0..robots.len()).all(|r| owner.contains(&Some(r))));
        // The tied column goes to the lower index.
        assert!((0..h).all(|y| owner[cell(13, y) as usize] == Some(2)));
        let width = FeatureSet::Territory.node_width();
        let whole = ObsGraph::with_features(&snap, FeatureSet::Territory);
        let r = snap.num_robots();
        let mut some_zero = false;
        for v in 0..n {
            let row = &whole.node_features[(r + v) * width..(r + v + 1) * width];
            let Some(o) = owner[v] else {
                assert_eq!(&row[7..], &[0.0, 0.0, 0.0], "waypoint {v} has no owner");
                continue;
            };
            let mine = hops_from(&snap, v as u32, &|u| owner[u as usize] == Some(o));
            let nearest = |is: &dyn Fn(u32) -> bool| {
                (0..n as u32)
                    .filter(|&u| is(u) && mine[u as usize] != u32::MAX)
                    .map(|u| mine[u as usize])
                    .min()
            };
            let expect = |d: Option<u32>| d.map_or(0.0, closeness);
            let work = (0..n as u32).filter(|&u| owner[u as usize] == Some(o) && snap.is_interest(u)).count();
            assert_eq!(row[7], expect(nearest(&|u| snap.is_interest(u))), "waypoint {v}");
            assert_eq!(row[8], expect(nearest(&|u| snap.is_frontier(u))), "waypoint {v}");
            assert_eq!(row[9], work as f32 / (work as f32 + 16.0), "waypoint {v}");
            some_zero |= row[7] == 0.0;
        }
        // Robots 0 and 1 hold no interest waypoints (all are beyond the first hole).
        assert!(some_zero);
        for robot in 0..r {
            assert!(whole.node_features[robot * width..(robot + 1) * width][4..].iter().all(|&x| x == 0.0));
        }
    }

    /// The `neighbours` features against searches from each robot and each waypoint alone, on the whole
    /// graph (the cut graph's are checked by the logits test in `tests/gnn.rs`); its first features are
    /// the `territory` set's.
    #[test]
    fn neighbours_are_the_next_territories() {
        let (w, h) = (30u64, 5u64);
        let cell = |x: u64, y: u64| y * w + x;
        let holes = [cell(6, 1), cell(6, 2), cell(6, 3), cell(15, 0), cell(15, 1), cell(15, 3), cell(22, 2)];
        let robots = [cell(1, 0), cell(3, 0), cell(12, 2), cell(14, 2), cell(24, 4)];
        // Interest waypoints only right of the first hole, so robots 0 and 1 hold none; the holes are
        // waypoints without edges, which no robot reaches.
        let snap = holed_grid(w, h, &holes, &robots, |id| (id % 4 == 0 && id % w > 8, id % 11 == 0));
        let n = snap.len();
        let (each, owner) = owners(&snap);
        let work: Vec<usize> = (0..robots.len())
            .map(|r| (0..n as u32).filter(|&u| owner[u as usize] == Some(r) && snap.is_interest(u)).count())
            .collect();
        let fraction = |r: usize| work[r] as f32 / (work[r] as f32 + 16.0);
        let (width, tw) = (FeatureSet::Neighbours.node_width(), FeatureSet::Territory.node_width());
        let whole = ObsGraph::with_features(&snap, FeatureSet::Neighbours);
        let territory = ObsGraph::with_features(&snap, FeatureSet::Territory);
        let r = snap.num_robots();
        let (mut rich_neighbour, mut no_foreign) = (false, false);
        for v in 0..n {
            let row = &whole.node_features[(r + v) * width..(r + v + 1) * width];
            assert_eq!(&row[..tw], &territory.node_features[(r + v) * tw..(r + v + 1) * tw], "waypoint {v}");
            // The nearest robot other than the owner (any of those tied for it).
            let others: Vec<usize> = (0..robots.len()).filter(|&o| Some(o) != owner[v]).collect();
            let d = others.iter().map(|&o| each[o][v]).min().unwrap();
            if d <= DISTANCE_CAP {
                let allowed: Vec<f32> =
                    others.iter().filter(|&&o| each[o][v] == d).map(|&o| fraction(o)).collect();
                assert!(allowed.contains(&row[tw]), "waypoint {v}: {} not in {allowed:?}", row[tw]);
                rich_neighbour |= row[tw] > 0.0 && owner[v].is_some_and(|o| work[o] == 0);
            } else {
                assert_eq!(row[tw], 0.0, "waypoint {v}");
            }
            let from = hops_from(&snap, v as u32, &|_| true);
            let foreign = (0..n as u32)
                .filter(|&u| snap.is_interest(u) && owner[u as usize] != owner[v])
                .map(|u| from[u as usize])
                .min();
            assert_eq!(row[tw + 1], foreign.map_or(0.0, closeness), "waypoint {v}");
            no_foreign |= row[tw + 1] == 0.0;
        }
        // Some waypoint of a spent territory borders one with work, and some has no foreign work near.
        assert!(rich_neighbour && no_foreign);
        assert!(owner.contains(&None));
    }

    /// The `clock` set is the `territory` set with the moves left, capped and scaled, on every node;
    /// the simulators' snapshots carry their horizon's moves left.
    #[test]
    fn clock_is_territory_and_moves_left() {
        let robots = [3u64, 40, 77];
        let snap = holed_grid(20, 5, &[25, 26, 45], &robots, |id| (id % 3 == 0, id % 7 == 0));
        let territory = ObsGraph::with_features(&snap, FeatureSet::Territory);
        let (tw, cw) = (FeatureSet::Territory.node_width(), FeatureSet::Clock.node_width());
        assert_eq!(cw, tw + 1);
        for (moves_left, expect) in
            [(None, 1.0), (Some(0), 0.0), (Some(6), 0.25), (Some(24), 1.0), (Some(500), 1.0)]
        {
            let snap = snap.clone().with_moves_left(moves_left);
            for g in [
                ObsGraph::with_features(&snap, FeatureSet::Clock),
                ObsGraph::near_robots(&snap, 2, FeatureSet::Clock),
            ] {
                assert_eq!(g.node_width, cw);
                for node in 0..g.n_nodes {
                    assert_eq!(g.node_features[node * cw + tw], expect, "{moves_left:?}, node {node}");
                }
            }
            let whole = ObsGraph::with_features(&snap, FeatureSet::Clock);
            for node in 0..whole.n_nodes {
                let row = &whole.node_features[node * cw..node * cw + tw];
                assert_eq!(row, &territory.node_features[node * tw..(node + 1) * tw], "node {node}");
            }
            assert_eq!(ObsGraph::with_features(&snap, FeatureSet::Territory), territory);
        }
        let scenario = crate::core::scenario::Scenario::new(
            "clock".into(),
            String::new(),
            Arc::clone(snap.graph_arc()),
            snap.robot_waypoints().to_vec(),
            (0..snap.len() as u32).collect(),
            3,
        )
        .unwrap();
        let mut sim = crate::core::sim::Simulator::new(&scenario, crate::core::sim::Task::Coverage).unwrap();
        for left in [3, 2, 1] {
            let s = sim.snapshot();
            assert_eq!(s.moves_left(), Some(left));
            sim.step(&s.robot_waypoints().iter().map(|&w| s.id(w)).collect::<Vec<_>>()).unwrap();
        }
        assert_eq!(sim.snapshot().moves_left(), Some(0));
    }
}
