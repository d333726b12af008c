//! Turning routes of stops into walks: the shortest path between stops that passes the most uncovered
//! interest waypoints, then leftover moves spent on the nearest uncovered ones.

use super::instance::{FAR, Instance};
use crate::core::snapshot::{Snapshot, WaypointId};

/// Expands `routes` (keys) into walks of snapshot waypoint ids and counts the interest waypoints covered.
pub(crate) fn expand(
    inst: &Instance,
    snapshot: &Snapshot,
    routes: &[Vec<u32>],
) -> (Vec<Vec<WaypointId>>, usize) {
    let graph = snapshot.graph();
    let n = graph.len();
    // Interest waypoints already visited or promised to some route: a path gains only by others.
    let mut taken = vec![false; n];
    for route in routes {
        for &k in route {
            taken[inst.keys[k as usize] as usize] = true;
        }
    }
    let mut scratch = Scratch::new(n);
    let mut walks: Vec<Vec<u32>> = Vec::with_capacity(routes.len());
    for route in routes {
        let mut walk = vec![inst.keys[route[0] as usize]];
        for pair in route.windows(2) {
            if inst.costs.is_some() {
                scratch.best_timed_path(inst, snapshot, pair[0], pair[1], &mut taken, &mut walk);
            } else {
                scratch.best_path(inst, snapshot, pair[0], pair[1], &mut taken, &mut walk);
            }
        }
        walks.push(walk);
    }
    // Spend leftover moves walking to the nearest interest waypoints that no walk covers yet.
    for walk in &mut walks {
        loop {
            let spent = if inst.costs.is_some() { walk_cost(inst, snapshot, walk) } else { walk.len() - 1 };
            let slack = usize::from(inst.horizon).saturating_sub(spent);
            let extended = if inst.costs.is_some() {
                scratch.extend_timed(inst, snapshot, walk, slack, &mut taken)
            } else {
                scratch.extend_to_nearest(snapshot, walk, slack, &mut taken)
            };
            if slack == 0 || !extended {
                break;
            }
        }
    }
    let mut covered = vec![false; n];
    for walk in &walks {
        for &w in walk {
            covered[w as usize] = true;
        }
    }
    let count = (0..n).filter(|&v| covered[v] && snapshot.is_interest(v as u32)).count();
    let ids = walks.into_iter().map(|w| w.into_iter().map(|v| snapshot.id(v)).collect()).collect();
    (ids, count)
}

/// A walk's cost in the instance's units (its moves, or the time units of its edges).
fn walk_cost(inst: &Instance, snapshot: &Snapshot, walk: &[u32]) -> usize {
    let graph = snapshot.graph();
    walk.windows(2)
        .map(|p| match graph.neighbours(p[0]).binary_search(&p[1]) {
            Ok(k) => usize::from(inst.cost(graph, p[0], k)),
            Err(_) => 0,
        })
        .sum()
}

/// Reusable per-waypoint buffers, reset by epoch stamps.
struct Scratch {
    stamp: Vec<u32>,
    epoch: u32,
    score: Vec<u32>,
    parent: Vec<u32>,
    layer: Vec<u32>,
    next: Vec<u32>,
}

impl Scratch {
    fn new(n: usize) -> Self {
        Self {
            stamp: vec![0; n],
            epoch: 0,
            score: vec![0; n],
            parent: vec![u32::MAX; n],
            layer: Vec::new(),
            next: Vec::new(),
        }
    }

    /// Appends to `walk` the shortest path from key `a` to key `b` (without `a`) that gains the most
    /// untaken interest waypoints (lowest ids on ties), marking them taken.
    fn best_path(
        &mut self,
        inst: &Instance,
        snapshot: &Snapshot,
        a: u32,
        b: u32,
        taken: &mut [bool],
        walk: &mut Vec<u32>,
    ) {
        let graph = snapshot.graph();
        let (row_a, row_b) = (inst.row(a), inst.row(b));
        let (src, dst) = (inst.keys[a as usize], inst.keys[b as usize]);
        let total = row_a[dst as usize];
        debug_assert!(total != FAR, "consecutive stops are within the horizon");
        self.epoch += 1;
        let gain = |v: u32, taken: &[bool]| u32::from(snapshot.is_interest(v) && !taken[v as usize]);
        self.stamp[src as usize] = self.epoch;
        self.score[src as usize] = 0;
        self.layer.clear();
        self.layer.push(src);
        for depth in 1..=total {
            self.next.clear();
            for i in 0..self.layer.len() {
                let u = self.layer[i];
                for &w in graph.neighbours(u) {
                    let on_path = row_a[w as usize] == depth
                        && row_b[w as usize] != FAR
                        && u32::from(depth) + u32::from(row_b[w as usize]) == u32::from(total);
                    if !on_path {
                        continue;
                    }
                    let candidate = self.score[u as usize] + gain(w, taken);
                    let first = self.stamp[w as usize] != self.epoch;
                    if first {
                        self.stamp[w as usize] = self.epoch;
                        self.next.push(w);
                    }
                    self.relax(u, w, candidate, first);
                }
            }
            std::mem::swap(&mut self.layer, &mut self.next);
        }
        self.append_path(walk, src, dst, taken);
    }

    /// Takes `u` as `w`'s predecessor on the best path so far when `w` has none yet (`first`), or when
    /// `u` gains more (the lower `u` on ties).
    fn relax(&mut self, u: u32, w: u32, candidate: u32, first: bool) {
        let (score, parent) = (self.score[w as usize], self.parent[w as usize]);
        if first || candidate > score || (candidate == score && u < parent) {
            self.score[w as usize] = candidate;
            self.parent[w as usize] = u;
        }
    }

    /// [`Scratch::best_path`] by edge costs: among the cheapest paths from key `a` to key `b`, the one
    /// that gains the most untaken interest waypoints (lowest predecessor on ties).
    fn best_timed_path(
        &mut self,
        inst: &Instance,
        snapshot: &Snapshot,
        a: u32,
        b: u32,
        taken: &mut [bool],
        walk: &mut Vec<u32>,
    ) {
        let graph = snapshot.graph();
        let (row_a, row_b) = (inst.row(a), inst.row(b));
        let (src, dst) = (inst.keys[a as usize], inst.keys[b as usize]);
        let total = u32::from(row_a[dst as usize]);
        debug_assert!(total != u32::from(FAR), "consecutive stops are within the horizon");
        // An edge u -> w lies on a cheapest path when it is tight from `a` and `w` is as far from `b` as
        // is left.
        let tight = |u: u32, k: usize, w: u32| {
            row_a[w as usize] != FAR
                && row_b[w as usize] != FAR
                && u32::from(row_a[u as usize]) + u32::from(inst.cost(graph, u, k))
                    == u32::from(row_a[w as usize])
                && u32::from(row_a[w as usize]) + u32::from(row_b[w as usize]) == total
        };
        self.epoch += 1;
        self.stamp[src as usize] = self.epoch;
        self.layer.clear();
        self.layer.push(src);
        let mut i = 0;
        while i < self.layer.len() {
            let u = self.layer[i];
            i += 1;
            for (k, &w) in graph.neighbours(u).iter().enumerate() {
                if tight(u, k, w) && self.stamp[w as usize] != self.epoch {
                    self.stamp[w as usize] = self.epoch;
                    self.layer.push(w);
                }
            }
        }
        // Every edge of a cheapest path costs at least one unit, so in this order a waypoint's score is
        // final before any waypoint after it reads it.
        self.layer.sort_unstable_by_key(|&v| (row_a[v as usize], v));
        for &v in &self.layer {
            self.score[v as usize] = 0;
            self.parent[v as usize] = u32::MAX;
        }
        let gain = |v: u32, taken: &[bool]| u32::from(snapshot.is_interest(v) && !taken[v as usize]);
        for i in 0..self.layer.len() {
            let u = self.layer[i];
            for (k, &w) in graph.neighbours(u).iter().enumerate() {
                if !tight(u, k, w) {
                    continue;
                }
                let candidate = self.score[u as usize] + gain(w, taken);
                let first = self.parent[w as usize] == u32::MAX;
                self.relax(u, w, candidate, first);
            }
        }
        self.append_path(walk, src, dst, taken);
    }

    /// [`Scratch::extend_to_nearest`] by edge costs: the cheapest untaken interest waypoint within
    /// `slack` time units (lowest id on ties).
    fn extend_timed(
        &mut self,
        inst: &Instance,
        snapshot: &Snapshot,
        walk: &mut Vec<u32>,
        slack: usize,
        taken: &mut [bool],
    ) -> bool {
        let graph = snapshot.graph();
        let end = *walk.last().expect("walks start at the robot");
        self.epoch += 1;
        self.stamp[end as usize] = self.epoch;
        self.score[end as usize] = 0;
        let mut heap = std::collections::BinaryHeap::new();
        heap.push(std::cmp::Reverse((0u32, end)));
        let mut found = None;
        while let Some(std::cmp::Reverse((d, u))) = heap.pop() {
            if d > self.score[u as usize] {
                continue;
            }
            if u != end && snapshot.is_interest(u) && !taken[u as usize] {
                found = Some(u);
                break;
            }
            for (k, &w) in graph.neighbours(u).iter().enumerate() {
                let next = d + u32::from(inst.cost(graph, u, k));
                let better = self.stamp[w as usize] != self.epoch || next < self.score[w as usize];
                if next as usize <= slack && better {
                    self.stamp[w as usize] = self.epoch;
                    self.score[w as usize] = next;
                    self.parent[w as usize] = u;
                    heap.push(std::cmp::Reverse((next, w)));
                }
            }
        }
        let Some(target) = found else { return false };
        self.append_path(walk, end, target, taken);
        true
    }

    /// Appends the path from `from` (exclusive) to `to` along the parent pointers of the last search, and
    /// marks its waypoints taken.
    fn append_path(&self, walk: &mut Vec<u32>, from: u32, to: u32, taken: &mut [bool]) {
        let start = walk.len();
        let mut v = to;
        while v != from {
            walk.push(v);
            v = self.parent[v as usize];
        }
        walk[start..].reverse();
        for &v in &walk[start..] {
            taken[v as usize] = true;
        }
    }

    /// Appends the path to the nearest untaken interest waypoint within `slack` moves of the walk's end
    /// (lowest id on ties). False when there is none.
    fn extend_to_nearest(
        &mut self,
        snapshot: &Snapshot,
        walk: &mut Vec<u32>,
        slack: usize,
        taken: &mut [bool],
    ) -> bool {
        let graph = snapshot.graph();
        let end = *walk.last().expect("walks start at the robot");
        self.epoch += 1;
        self.stamp[end as usize] = self.epoch;
        self.score[end as usize] = 0;
        self.layer.clear();
        self.layer.push(end);
        let mut found = None;
        for depth in 1..=slack as u32 {
            self.next.clear();
            for i in 0..self.layer.len() {
                let u = self.layer[i];
                for &w in graph.neighbours(u) {
                    if self.stamp[w as usize] != self.epoch {
                        self.stamp[w as usize] = self.epoch;
                        self.score[w as usize] = depth;
                        self.parent[w as usize] = u;
                        self.next.push(w);
                    }
                }
            }
            found =
                self.next.iter().copied().filter(|&w| snapshot.is_interest(w) && !taken[w as usize]).min();
            if found.is_some() || self.next.is_empty() {
                break;
            }
            std::mem::swap(&mut self.layer, &mut self.next);
        }
        let Some(target) = found else { return false };
        self.append_path(walk, end, target, taken);
        true
    }
}
