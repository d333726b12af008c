//! The routing instance: key waypoints (robot starts, interest), their distances (in hops, or in time
//! units of edge costs) and neighbour lists.

use super::Quota;
use crate::core::graph::WaypointGraph;
use crate::core::snapshot::Snapshot;

/// Longest horizon a plan may have (hop distances are stored in 16 bits).
pub(crate) const MAX_HORIZON: u16 = 10_000;

/// Marks a pair further apart than the horizon (or disconnected).
pub(crate) const FAR: u16 = crate::core::graph::UNREACHABLE_U16;

/// Keys are dense: `0..robots` are the robots' start waypoints, the rest the interest waypoints that no
/// robot stands on.
#[derive(Debug)]
pub(crate) struct Instance {
    pub(crate) robots: usize,
    pub(crate) horizon: u16,
    /// Snapshot waypoint (dense index) of each key.
    pub(crate) keys: Vec<u32>,
    /// Hop distance from each key to every snapshot waypoint, `FAR` beyond the horizon.
    rows: Vec<u16>,
    /// Hop distance between keys, `FAR` beyond the horizon.
    dist: Vec<u16>,
    /// Per key, the nearest interest keys (and robot starts) within the horizon, nearest first.
    pub(crate) near: Vec<Vec<u32>>,
    n_waypoints: usize,
    /// Planning by time: each edge's cost in time units, per neighbour entry of the snapshot's graph
    /// (beside its rows: [`WaypointGraph::row_start`]); `None` when every move costs one (hops).
    pub(crate) costs: Option<Vec<u16>>,
}

/// How many nearest keys each key remembers: the granularity of insertion and removal.
pub(crate) const NEAR: usize = 40;

impl Instance {
    /// Builds the instance; `None` when the quota stopped the distance computation. With `costs` (per
    /// neighbour entry, in the graph's row order), distances are sums of costs and `horizon` is in the
    /// same units.
    pub(crate) fn build(
        snapshot: &Snapshot,
        horizon: u16,
        costs: Option<Vec<u16>>,
        quota: &dyn Quota,
    ) -> Option<Self> {
        let graph = snapshot.graph();
        let robots = snapshot.num_robots();
        let mut keys: Vec<u32> = snapshot.robot_waypoints().to_vec();
        let mut is_start = vec![false; graph.len()];
        for &w in &keys {
            is_start[w as usize] = true;
        }
        keys.extend((0..graph.len() as u32).filter(|&v| snapshot.is_interest(v) && !is_start[v as usize]));
        let n = graph.len();
        let k = keys.len();
        // Rows are appended one at a time to reserved (untouched) memory, with a quota check between rows,
        // so stopping is quick even on large instances. A zeroed allocation would not do: once the allocator
        // reuses heap memory for it, it clears the whole table up front.
        let mut rows: Vec<u16> = Vec::with_capacity(k * n);
        let mut dist: Vec<u16> = Vec::with_capacity(k * k);
        let mut queue = Vec::with_capacity(n);
        let mut heap = std::collections::BinaryHeap::new();
        for (ki, &src) in keys.iter().enumerate() {
            if quota.stop_reason().is_some() {
                return None;
            }
            rows.extend(std::iter::repeat_n(FAR, n));
            let row = &mut rows[ki * n..(ki + 1) * n];
            match &costs {
                None => {
                    graph.bfs_fill(src, u32::from(horizon), row, &mut queue);
                }
                Some(c) => dijkstra_fill(graph, c, src, horizon, row, &mut heap),
            }
            dist.extend(keys.iter().map(|&key| row[key as usize]));
        }
        let mut near = Vec::with_capacity(k);
        let mut order: Vec<u32> = Vec::with_capacity(k);
        for a in 0..k {
            if a % 64 == 0 && quota.stop_reason().is_some() {
                return None;
            }
            order.clear();
            order.extend((0..k as u32).filter(|&b| b as usize != a && dist[a * k + b as usize] != FAR));
            let take = order.len().min(NEAR);
            if take < order.len() {
                order.select_nth_unstable_by_key(take, |&b| (dist[a * k + b as usize], b));
                order.truncate(take);
            }
            order.sort_unstable_by_key(|&b| (dist[a * k + b as usize], b));
            near.push(order.clone());
        }
        Some(Self { robots, horizon, keys, rows, dist, near, n_waypoints: n, costs })
    }

    /// The cost of the move from `u` to its `k`-th neighbour in `graph` (the snapshot's): 1, or its time
    /// units.
    #[inline]
    pub(crate) fn cost(&self, graph: &WaypointGraph, u: u32, k: usize) -> u16 {
        match &self.costs {
            None => 1,
            Some(c) => c[graph.row_start(u) + k],
        }
    }

    /// Number of keys (starts plus interest).
    pub(crate) fn len(&self) -> usize {
        self.keys.len()
    }

    /// Number of interest keys.
    pub(crate) fn num_interest(&self) -> usize {
        self.keys.len() - self.robots
    }

    /// Hop distance between keys `a` and `b`, [`FAR`] beyond the horizon.
    #[inline]
    pub(crate) fn d(&self, a: u32, b: u32) -> u16 {
        self.dist[a as usize * self.keys.len() + b as usize]
    }

    /// Distances from key `a` to every snapshot waypoint.
    pub(crate) fn row(&self, a: u32) -> &[u16] {
        &self.rows[a as usize * self.n_waypoints..(a as usize + 1) * self.n_waypoints]
    }
}

/// Shortest distances by edge cost from `src`, at most `horizon` (further ones stay [`FAR`]).
fn dijkstra_fill(
    graph: &WaypointGraph,
    costs: &[u16],
    src: u32,
    horizon: u16,
    row: &mut [u16],
    heap: &mut std::collections::BinaryHeap<std::cmp::Reverse<(u16, u32)>>,
) {
    heap.clear();
    row[src as usize] = 0;
    heap.push(std::cmp::Reverse((0, src)));
    while let Some(std::cmp::Reverse((d, u))) = heap.pop() {
        if d > row[u as usize] {
            continue;
        }
        let start = graph.row_start(u);
        for (k, &w) in graph.neighbours(u).iter().enumerate() {
            let next = u32::from(d) + u32::from(costs[start + k]);
            if next <= u32::from(horizon) && (next as u16) < row[w as usize] {
                row[w as usize] = next as u16;
                heap.push(std::cmp::Reverse((next as u16, w)));
            }
        }
    }
}
