//! Construction and ruin-and-recreate local search over routes of stops.

use rand::Rng;
use rand::seq::SliceRandom;

use super::instance::{FAR, Instance};
use super::{Progress, Quota, StopReason};
use crate::core::rng::{CoreRng, seeded};

const NONE: u32 = u32::MAX;

/// What one search found.
#[derive(Debug, Clone)]
pub(crate) struct SearchResult {
    /// Per robot, its stops (keys) in visiting order; `routes[r][0] == r`, the start.
    pub(crate) routes: Vec<Vec<u32>>,
    pub(crate) stops: usize,
    pub(crate) total_length: u64,
    pub(crate) iterations: u64,
    pub(crate) stopped: Option<StopReason>,
}

/// Routes under construction, with the position of every routed key.
#[derive(Debug, Clone)]
struct State<'a> {
    inst: &'a Instance,
    routes: Vec<Vec<u32>>,
    len: Vec<u32>,
    route_of: Vec<u32>,
    idx_of: Vec<u32>,
    stops: usize,
    total: u64,
}

impl<'a> State<'a> {
    fn new(inst: &'a Instance) -> Self {
        let mut route_of = vec![NONE; inst.len()];
        let mut idx_of = vec![0; inst.len()];
        for r in 0..inst.robots {
            route_of[r] = r as u32;
            idx_of[r] = 0;
        }
        Self {
            inst,
            routes: (0..inst.robots as u32).map(|r| vec![r]).collect(),
            len: vec![0; inst.robots],
            route_of,
            idx_of,
            stops: 0,
            total: 0,
        }
    }

    fn reindex(&mut self, r: usize) {
        for (i, &k) in self.routes[r].iter().enumerate() {
            self.route_of[k as usize] = r as u32;
            self.idx_of[k as usize] = i as u32;
        }
    }

    /// Added length of inserting `u` before position `p` (1..=len) of route `r`, if it fits the horizon.
    #[inline]
    fn insertion_delta(&self, r: usize, p: usize, u: u32) -> Option<u32> {
        let route = &self.routes[r];
        let prev = route[p - 1];
        let dpu = self.inst.d(prev, u);
        if dpu == FAR {
            return None;
        }
        let delta = if p < route.len() {
            let next = route[p];
            let dun = self.inst.d(u, next);
            if dun == FAR {
                return None;
            }
            u32::from(dpu) + u32::from(dun) - u32::from(self.inst.d(prev, next))
        } else {
            u32::from(dpu)
        };
        (self.len[r] + delta <= u32::from(self.inst.horizon)).then_some(delta)
    }

    /// The cheapest feasible position for `u` next to one of its nearest routed keys. With `blink`, each
    /// position is skipped with that probability (diversification).
    fn best_insertion(&self, u: u32, rng: &mut CoreRng, blink: f64) -> Option<(usize, usize, u32)> {
        let mut best: Option<(u32, usize, usize)> = None;
        for &v in &self.inst.near[u as usize] {
            let r = self.route_of[v as usize];
            if r == NONE {
                continue;
            }
            let r = r as usize;
            let i = self.idx_of[v as usize] as usize;
            for p in [i + 1, i] {
                if p == 0 {
                    continue;
                }
                let Some(delta) = self.insertion_delta(r, p, u) else { continue };
                if blink > 0.0 && rng.random_bool(blink) {
                    continue;
                }
                if best.is_none_or(|b| (delta, r, p) < b) {
                    best = Some((delta, r, p));
                }
            }
        }
        best.map(|(delta, r, p)| (r, p, delta))
    }

    fn insert(&mut self, r: usize, p: usize, u: u32, delta: u32) {
        self.routes[r].insert(p, u);
        self.len[r] += delta;
        self.total += u64::from(delta);
        self.stops += 1;
        self.reindex(r);
    }

    fn route_length(&self, r: usize) -> u32 {
        self.routes[r].windows(2).map(|w| u32::from(self.inst.d(w[0], w[1]))).sum()
    }

    /// Removes stops `a..b` of route `r` into `out`.
    fn remove_range(&mut self, r: usize, a: usize, b: usize, out: &mut Vec<u32>) {
        for k in self.routes[r].drain(a..b) {
            self.route_of[k as usize] = NONE;
            out.push(k);
        }
        self.stops -= b - a;
        let new_len = self.route_length(r);
        self.total = self.total - u64::from(self.len[r]) + u64::from(new_len);
        self.len[r] = new_len;
        self.reindex(r);
    }

    fn score(&self, lambda: f64) -> f64 {
        self.stops as f64 - lambda * self.total as f64
    }

    fn better_than(&self, stops: usize, total: u64) -> bool {
        (self.stops, std::cmp::Reverse(self.total)) > (stops, std::cmp::Reverse(total))
    }
}

/// Saved routes of one iteration, to undo a rejected move.
#[derive(Debug, Default)]
struct Undo {
    saved: Vec<(usize, Vec<u32>, u32)>,
    saved_at: Vec<u64>,
}

impl Undo {
    fn save(&mut self, state: &State<'_>, r: usize, iteration: u64) {
        if self.saved_at[r] != iteration {
            self.saved_at[r] = iteration;
            self.saved.push((r, state.routes[r].clone(), state.len[r]));
        }
    }

    fn restore(&mut self, state: &mut State<'_>) {
        // Clear every touched route first: a key may have moved between two of them.
        for &(r, _, _) in &self.saved {
            for &k in &state.routes[r] {
                state.route_of[k as usize] = NONE;
            }
            state.stops -= state.routes[r].len() - 1;
            state.total -= u64::from(state.len[r]);
        }
        for (r, route, len) in self.saved.drain(..) {
            state.stops += route.len() - 1;
            state.total += u64::from(len);
            state.routes[r] = route;
            state.len[r] = len;
            state.reindex(r);
        }
    }
}

/// One search: construction, then ruin and recreate for `budget` iterations or until the quota stops it.
pub(crate) fn run(
    inst: &Instance,
    seed: u64,
    budget: u64,
    search: usize,
    quota: &dyn Quota,
    progress: &(dyn Fn(&Progress) + Sync),
) -> SearchResult {
    let mut rng = seeded(seed);
    let mut state = State::new(inst);
    let robots = inst.robots as u32;
    let keys = inst.len() as u32;
    let finish = |state: &State<'_>, iterations, stopped| SearchResult {
        routes: state.routes.clone(),
        stops: state.stops,
        total_length: state.total,
        iterations,
        stopped,
    };
    if keys == robots {
        return finish(&state, 0, None);
    }

    // Construction: cheapest insertion, nearest-to-the-team first, a few passes so that waypoints far from
    // every start become insertable once routes reach towards them.
    let mut order: Vec<u32> = (robots..keys).collect();
    order.sort_by_key(|&u| ((0..robots).map(|r| inst.d(r, u)).min().unwrap_or(FAR), u));
    for _pass in 0..3 {
        let mut inserted = false;
        for (i, &u) in order.iter().enumerate() {
            if i % 32 == 0
                && let Some(reason) = quota.stop_reason()
            {
                return finish(&state, 0, Some(reason));
            }
            if state.route_of[u as usize] != NONE {
                continue;
            }
            if let Some((r, p, delta)) = state.best_insertion(u, &mut rng, 0.0) {
                state.insert(r, p, u, delta);
                inserted = true;
            }
        }
        if !inserted {
            break;
        }
    }
    progress(&Progress { best_stops: state.stops, iterations: 0, search });

    // Ruin and recreate with simulated annealing. One stop outweighs any change in total length.
    let lambda = 1.0 / (f64::from(inst.horizon) * inst.robots as f64 + 1.0);
    let (t_start, t_end) = (0.6f64, 0.02f64);
    let mut best = (state.routes.clone(), state.stops, state.total);
    let mut undo = Undo { saved: Vec::new(), saved_at: vec![u64::MAX; inst.robots] };
    let mut removed = Vec::new();
    let mut candidates = Vec::new();
    let mut in_candidates = vec![false; inst.len()];
    let mut ruined: Vec<usize> = Vec::new();
    let mut stopped = None;
    let mut iteration = 0u64;
    while iteration < budget {
        if let Some(reason) = quota.stop_reason() {
            stopped = Some(reason);
            break;
        }
        let temperature = t_start * (t_end / t_start).powf(iteration as f64 / budget as f64);
        let before = state.score(lambda);
        let seed_key = rng.random_range(robots..keys);
        let max_strings = rng.random_range(1..=inst.robots.min(3));
        removed.clear();
        ruined.clear();
        for &v in std::iter::once(&seed_key).chain(inst.near[seed_key as usize].iter()) {
            if ruined.len() >= max_strings {
                break;
            }
            let r = state.route_of[v as usize];
            if r == NONE || ruined.contains(&(r as usize)) {
                continue;
            }
            let r = r as usize;
            let len = state.routes[r].len();
            if len <= 1 {
                continue;
            }
            let length = rng.random_range(1..=(len - 1).min(10));
            let i = (state.idx_of[v as usize] as usize).max(1);
            let lo = (i + 1).saturating_sub(length).max(1);
            let hi = i.min(len - length);
            let a = if lo >= hi { lo.min(hi) } else { rng.random_range(lo..=hi) };
            undo.save(&state, r, iteration);
            state.remove_range(r, a, a + length, &mut removed);
            ruined.push(r);
        }
        candidates.clear();
        for &k in removed.iter().chain(std::iter::once(&seed_key)).chain(inst.near[seed_key as usize].iter())
        {
            if k >= robots && state.route_of[k as usize] == NONE && !in_candidates[k as usize] {
                in_candidates[k as usize] = true;
                candidates.push(k);
            }
        }
        match rng.random_range(0..3) {
            0 => candidates.shuffle(&mut rng),
            1 => candidates.sort_by_key(|&k| (inst.d(seed_key, k), k)),
            _ => candidates.sort_by_key(|&k| (std::cmp::Reverse(inst.d(seed_key, k)), k)),
        }
        for &u in &candidates {
            in_candidates[u as usize] = false;
            if let Some((r, p, delta)) = state.best_insertion(u, &mut rng, 0.01) {
                undo.save(&state, r, iteration);
                state.insert(r, p, u, delta);
            }
        }
        let delta = state.score(lambda) - before;
        let accept = delta >= 0.0 || rng.random_bool((delta / temperature).exp().clamp(0.0, 1.0));
        if accept {
            undo.saved.clear();
            if state.better_than(best.1, best.2) {
                let improved_stops = state.stops > best.1;
                best = (state.routes.clone(), state.stops, state.total);
                if improved_stops {
                    progress(&Progress { best_stops: state.stops, iterations: iteration + 1, search });
                }
            }
        } else {
            undo.restore(&mut state);
        }
        iteration += 1;
    }
    SearchResult { routes: best.0, stops: best.1, total_length: best.2, iterations: iteration, stopped }
}
