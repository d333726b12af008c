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

/// The search's named parameters (tuned on the benchmark sets; see `cargo bench --bench routing`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SearchParams {
    /// Construction passes over the unrouted keys (later passes reach keys that earlier insertions
    /// brought within the horizon).
    pub(crate) construction_passes: usize,
    /// Keys inserted between two quota checks during construction.
    pub(crate) check_every: usize,
    /// Annealing temperature at the start of a cycle.
    pub(crate) t_start: f64,
    /// Annealing temperature at the end of a cycle.
    pub(crate) t_end: f64,
    /// Most routes one ruin cuts a string of stops from.
    pub(crate) max_strings: usize,
    /// Longest string of stops one ruin removes.
    pub(crate) max_string_len: usize,
    /// Probability that recreate skips an insertion position (diversification).
    pub(crate) blink: f64,
}

impl Default for SearchParams {
    fn default() -> Self {
        Self {
            construction_passes: 3,
            check_every: 32,
            t_start: 0.6,
            t_end: 0.02,
            max_strings: 3,
            max_string_len: 10,
            blink: 0.01,
        }
    }
}

/// How long one search runs: `iterations` of ruin and recreate (one annealing cycle), or with
/// `until_stopped` cycle after cycle, each reheated from the best plan, until the quota stops it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Budget {
    /// Iterations of one annealing cycle.
    pub(crate) iterations: u64,
    /// Run cycles until the quota stops the search.
    pub(crate) until_stopped: bool,
}

/// One search's working state: the routes, the best plan so far and the scratch space of a move.
struct Search<'a> {
    inst: &'a Instance,
    params: SearchParams,
    rng: CoreRng,
    state: State<'a>,
    best: (Vec<Vec<u32>>, usize, u64),
    /// The weight of total length against stops: one stop outweighs any change in total length.
    lambda: f64,
    undo: Undo,
    removed: Vec<u32>,
    candidates: Vec<u32>,
    in_candidates: Vec<bool>,
    ruined: Vec<usize>,
    index: usize,
}

impl<'a> Search<'a> {
    fn new(inst: &'a Instance, seed: u64, params: SearchParams, index: usize) -> Self {
        let state = State::new(inst);
        Self {
            inst,
            params,
            rng: seeded(seed),
            best: (state.routes.clone(), 0, 0),
            state,
            lambda: 1.0 / (f64::from(inst.horizon) * inst.robots as f64 + 1.0),
            undo: Undo { saved: Vec::new(), saved_at: vec![u64::MAX; inst.robots] },
            removed: Vec::new(),
            candidates: Vec::new(),
            in_candidates: vec![false; inst.len()],
            ruined: Vec::new(),
            index,
        }
    }

    /// Cheapest insertion, nearest-to-the-team first, over a few passes so that waypoints far from every
    /// start become insertable once routes reach towards them. Stops early when the quota does.
    fn construct(&mut self, quota: &dyn Quota) -> Option<StopReason> {
        let (inst, robots, keys) = (self.inst, self.inst.robots as u32, self.inst.len() as u32);
        let mut order: Vec<u32> = (robots..keys).collect();
        order.sort_by_key(|&u| ((0..robots).map(|r| inst.d(r, u)).min().unwrap_or(FAR), u));
        for _pass in 0..self.params.construction_passes {
            let mut inserted = false;
            for (i, &u) in order.iter().enumerate() {
                if i % self.params.check_every == 0
                    && let Some(reason) = quota.stop_reason()
                {
                    return Some(reason);
                }
                if self.state.route_of[u as usize] != NONE {
                    continue;
                }
                if let Some((r, p, delta)) = self.state.best_insertion(u, &mut self.rng, 0.0) {
                    self.state.insert(r, p, u, delta);
                    inserted = true;
                }
            }
            if !inserted {
                break;
            }
        }
        self.best = (self.state.routes.clone(), self.state.stops, self.state.total);
        None
    }

    /// Removes up to `max_strings` strings of stops from routes near a random key; returns that key.
    fn ruin(&mut self, iteration: u64) -> u32 {
        let (inst, robots, keys) = (self.inst, self.inst.robots as u32, self.inst.len() as u32);
        let seed_key = self.rng.random_range(robots..keys);
        let max_strings = self.rng.random_range(1..=inst.robots.min(self.params.max_strings));
        self.removed.clear();
        self.ruined.clear();
        for &v in std::iter::once(&seed_key).chain(inst.near[seed_key as usize].iter()) {
            if self.ruined.len() >= max_strings {
                break;
            }
            let r = self.state.route_of[v as usize];
            if r == NONE || self.ruined.contains(&(r as usize)) {
                continue;
            }
            let r = r as usize;
            let len = self.state.routes[r].len();
            if len <= 1 {
                continue;
            }
            let length = self.rng.random_range(1..=(len - 1).min(self.params.max_string_len));
            let i = (self.state.idx_of[v as usize] as usize).max(1);
            let lo = (i + 1).saturating_sub(length).max(1);
            let hi = i.min(len - length);
            let a = if lo >= hi { lo.min(hi) } else { self.rng.random_range(lo..=hi) };
            self.undo.save(&self.state, r, iteration);
            self.state.remove_range(r, a, a + length, &mut self.removed);
            self.ruined.push(r);
        }
        seed_key
    }

    /// Re-inserts the removed keys and the unrouted ones near `seed_key`, in a random one of three
    /// orders, each at its cheapest position.
    fn recreate(&mut self, seed_key: u32, iteration: u64) {
        let (inst, robots) = (self.inst, self.inst.robots as u32);
        self.candidates.clear();
        let near = inst.near[seed_key as usize].iter();
        for &k in self.removed.iter().chain(std::iter::once(&seed_key)).chain(near) {
            if k >= robots && self.state.route_of[k as usize] == NONE && !self.in_candidates[k as usize] {
                self.in_candidates[k as usize] = true;
                self.candidates.push(k);
            }
        }
        match self.rng.random_range(0..3) {
            0 => self.candidates.shuffle(&mut self.rng),
            1 => self.candidates.sort_by_key(|&k| (inst.d(seed_key, k), k)),
            _ => self.candidates.sort_by_key(|&k| (std::cmp::Reverse(inst.d(seed_key, k)), k)),
        }
        for &u in &self.candidates {
            self.in_candidates[u as usize] = false;
            if let Some((r, p, delta)) = self.state.best_insertion(u, &mut self.rng, self.params.blink) {
                self.undo.save(&self.state, r, iteration);
                self.state.insert(r, p, u, delta);
            }
        }
    }

    /// The annealing acceptance of the move from a state that scored `before`: kept (and the best plan
    /// updated) or undone.
    fn accept(
        &mut self,
        before: f64,
        temperature: f64,
        iteration: u64,
        progress: &(dyn Fn(&Progress) + Sync),
    ) {
        let delta = self.state.score(self.lambda) - before;
        let accept = delta >= 0.0 || self.rng.random_bool((delta / temperature).exp().clamp(0.0, 1.0));
        if !accept {
            self.undo.restore(&mut self.state);
            return;
        }
        self.undo.saved.clear();
        if self.state.better_than(self.best.1, self.best.2) {
            let improved_stops = self.state.stops > self.best.1;
            self.best = (self.state.routes.clone(), self.state.stops, self.state.total);
            if improved_stops {
                progress(&Progress {
                    best_stops: self.state.stops,
                    iterations: iteration + 1,
                    search: self.index,
                });
            }
        }
    }

    /// Starts the next annealing cycle from the best plan.
    fn reheat(&mut self) {
        let mut state = State::new(self.inst);
        for r in 0..self.inst.robots {
            state.routes[r] = self.best.0[r].clone();
            state.len[r] = state.route_length(r);
            state.reindex(r);
        }
        (state.stops, state.total) = (self.best.1, self.best.2);
        self.state = state;
    }

    fn result(self, iterations: u64, stopped: Option<StopReason>) -> SearchResult {
        SearchResult {
            routes: self.best.0,
            stops: self.best.1,
            total_length: self.best.2,
            iterations,
            stopped,
        }
    }
}

/// One search: construction, then ruin and recreate under simulated annealing for the `budget`, or until
/// the quota stops it.
pub(crate) fn run(
    inst: &Instance,
    seed: u64,
    budget: Budget,
    search: usize,
    quota: &dyn Quota,
    progress: &(dyn Fn(&Progress) + Sync),
) -> SearchResult {
    run_with(inst, seed, budget, SearchParams::default(), search, quota, progress)
}

/// [`run`] with explicit search parameters.
pub(crate) fn run_with(
    inst: &Instance,
    seed: u64,
    budget: Budget,
    params: SearchParams,
    index: usize,
    quota: &dyn Quota,
    progress: &(dyn Fn(&Progress) + Sync),
) -> SearchResult {
    let mut s = Search::new(inst, seed, params, index);
    if inst.len() == inst.robots {
        return s.result(0, None);
    }
    if let Some(reason) = s.construct(quota) {
        // Stopped during construction: the routes so far are the plan.
        s.best = (s.state.routes.clone(), s.state.stops, s.state.total);
        return s.result(0, Some(reason));
    }
    progress(&Progress { best_stops: s.state.stops, iterations: 0, search: index });
    let cycle = budget.iterations.max(1);
    let (t_start, t_end) = (params.t_start, params.t_end);
    let mut stopped = None;
    let mut iteration = 0u64;
    loop {
        if iteration == budget.iterations && !budget.until_stopped {
            break;
        }
        if let Some(reason) = quota.stop_reason() {
            stopped = Some(reason);
            break;
        }
        let within = iteration % cycle;
        if within == 0 && iteration > 0 {
            s.reheat();
        }
        let temperature = t_start * (t_end / t_start).powf(within as f64 / cycle as f64);
        let before = s.state.score(s.lambda);
        let seed_key = s.ruin(iteration);
        s.recreate(seed_key, iteration);
        s.accept(before, temperature, iteration, progress);
        iteration += 1;
    }
    s.result(iteration, stopped)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::Snapshot;
    use crate::routing::Unlimited;
    use std::sync::atomic::{AtomicU64, Ordering};

    /// A quota that stops the search after `n` polls.
    struct Polls(AtomicU64, u64);

    impl Quota for Polls {
        fn stop_reason(&self) -> Option<StopReason> {
            (self.0.fetch_add(1, Ordering::Relaxed) >= self.1).then_some(StopReason::TimeLimit)
        }
    }

    fn instance(side: u64, robots: u64, horizon: u16) -> Instance {
        let snapshot = Snapshot::lattice(side, robots).unwrap();
        Instance::build(&snapshot, horizon, None, &Unlimited).unwrap()
    }

    /// Routes, lengths and indices agree with each other and with the totals.
    fn consistent(state: &State<'_>) {
        let mut stops = 0;
        let mut total = 0;
        for (r, route) in state.routes.iter().enumerate() {
            assert_eq!(route[0], r as u32, "route {r} starts at its robot");
            assert_eq!(state.len[r], state.route_length(r));
            assert!(state.len[r] <= u32::from(state.inst.horizon));
            for (i, &k) in route.iter().enumerate() {
                assert_eq!((state.route_of[k as usize], state.idx_of[k as usize]), (r as u32, i as u32));
            }
            stops += route.len() - 1;
            total += u64::from(state.len[r]);
        }
        assert_eq!((state.stops, state.total), (stops, total));
    }

    #[test]
    fn insertion_costs_respect_the_horizon() {
        let inst = instance(5, 1, 4);
        let state = State::new(&inst);
        // Appending key u after the start costs its distance from the start, when within the horizon.
        for u in 1..inst.len() as u32 {
            let d = inst.d(0, u);
            assert_eq!(state.insertion_delta(0, 1, u), (u32::from(d) <= 4).then_some(u32::from(d)));
        }
    }

    #[test]
    fn a_ruined_move_is_undone_exactly() {
        let inst = instance(6, 2, 12);
        let mut s = Search::new(&inst, 3, SearchParams::default(), 0);
        assert!(s.construct(&Unlimited).is_none());
        consistent(&s.state);
        let before = (s.state.routes.clone(), s.state.stops, s.state.total);
        for iteration in 0..50 {
            let seed_key = s.ruin(iteration);
            s.recreate(seed_key, iteration);
            consistent(&s.state);
            s.undo.restore(&mut s.state);
            consistent(&s.state);
            assert_eq!((s.state.routes.clone(), s.state.stops, s.state.total), before);
        }
    }

    #[test]
    fn construction_routes_what_fits_and_search_never_loses_the_best() {
        let inst = instance(6, 2, 12);
        let budget = Budget { iterations: 300, until_stopped: false };
        let result = run(&inst, 1, budget, 0, &Unlimited, &|_| {});
        assert_eq!(result.iterations, 300);
        assert!(result.stopped.is_none());
        let mut s = Search::new(&inst, 1, SearchParams::default(), 0);
        s.construct(&Unlimited);
        assert!(result.stops >= s.best.1, "{} < {}", result.stops, s.best.1);
        // Two robots with 12 moves each reach at most 24 stops.
        assert!(result.stops <= 24);
        // The same seed and budget give the same plan.
        assert_eq!(run(&inst, 1, budget, 0, &Unlimited, &|_| {}).routes, result.routes);
    }

    #[test]
    fn until_stopped_runs_cycles_from_the_best_until_the_quota_fires() {
        let inst = instance(6, 2, 12);
        let budget = Budget { iterations: 50, until_stopped: true };
        let result = run(&inst, 1, budget, 0, &Polls(AtomicU64::new(0), 400), &|_| {});
        assert_eq!(result.stopped, Some(StopReason::TimeLimit));
        assert!(result.iterations > 50, "{}", result.iterations);
        let one_cycle = run(&inst, 1, Budget { until_stopped: false, ..budget }, 0, &Unlimited, &|_| {});
        assert!(result.stops >= one_cycle.stops);
        // Reheating rebuilds a consistent state equal to the best plan.
        let mut s = Search::new(&inst, 1, SearchParams::default(), 0);
        s.construct(&Unlimited);
        s.reheat();
        consistent(&s.state);
        assert_eq!((s.state.routes.clone(), s.state.stops, s.state.total), s.best);
    }
}
