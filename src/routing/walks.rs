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
            scratch.best_path(inst, snapshot, pair[0], pair[1], &mut taken, &mut walk);
        }
        walks.push(walk);
    }
    // Spend leftover moves walking to the nearest interest waypoints that no walk covers yet.
    for walk in &mut walks {
        loop {
            let slack = usize::from(inst.horizon).saturating_sub(walk.len() - 1);
            if slack == 0 || !scratch.extend_to_nearest(snapshot, walk, slack, &mut taken) {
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
                    if self.stamp[w as usize] != self.epoch {
                        self.stamp[w as usize] = self.epoch;
                        self.score[w as usize] = candidate;
                        self.parent[w as usize] = u;
                        self.next.push(w);
                    } else if candidate > self.score[w as usize]
                        || (candidate == self.score[w as usize] && u < self.parent[w as usize])
                    {
                        self.score[w as usize] = candidate;
                        self.parent[w as usize] = u;
                    }
                }
            }
            std::mem::swap(&mut self.layer, &mut self.next);
        }
        self.append_path(walk, src, dst, taken);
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
