//! The waypoint graph: positions in metres, undirected edges in CSR form, hop distances and components.
//!
//! Waypoints are dense indices `0..n`. Neighbour lists are sorted ascending, so every "lowest id"
//! tie-break in the controllers is a plain scan in order.

use super::error::{CoreError, Result};

/// Marks an unreachable waypoint in hop-distance arrays.
pub const UNREACHABLE: u32 = u32::MAX;

/// Marks an unreachable pair in [`AllPairsHops`].
pub const UNREACHABLE_U16: u16 = u16::MAX;

/// An undirected waypoint graph with positions, stored as compressed sparse rows.
#[derive(Debug, Clone, PartialEq)]
pub struct WaypointGraph {
    positions: Vec<[f64; 2]>,
    offsets: Vec<u32>,
    neighbours: Vec<u32>,
    /// Metric edges: each neighbour entry's edge length (metres, or any traversal cost), beside
    /// `neighbours`; empty when every edge is as long as the distance between its waypoints.
    lengths: Vec<f64>,
}

impl WaypointGraph {
    /// Builds a graph from positions and undirected edges `(a, b)`.
    ///
    /// Duplicate edges (in either direction) are merged. Rejects non-finite positions, edges with an
    /// endpoint out of range and self-loops, naming the offending index.
    pub fn new(positions: Vec<[f64; 2]>, edges: &[(u32, u32)]) -> Result<Self> {
        Self::build(positions, edges, None)
    }

    /// A `side x side` lattice, `spacing` metres apart with 4-neighbour edges, waypoint `y * side + x` at
    /// `(x, y) * spacing`: the smallest map with room to move, for tests and examples.
    pub fn lattice(side: u32, spacing: f64) -> Result<Self> {
        let id = |x: u32, y: u32| y * side + x;
        let mut positions = Vec::new();
        let mut edges = Vec::new();
        for y in 0..side {
            for x in 0..side {
                positions.push([f64::from(x) * spacing, f64::from(y) * spacing]);
                if x + 1 < side {
                    edges.push((id(x, y), id(x + 1, y)));
                }
                if y + 1 < side {
                    edges.push((id(x, y), id(x, y + 1)));
                }
            }
        }
        Self::new(positions, &edges)
    }

    /// [`WaypointGraph::new`] with metric edges: `lengths[i]` is edge i's length (finite and positive:
    /// metres, or a traversal time). Of an edge given twice, the shorter length counts.
    pub fn with_lengths(positions: Vec<[f64; 2]>, edges: &[(u32, u32)], lengths: &[f64]) -> Result<Self> {
        if lengths.len() != edges.len() {
            return Err(CoreError::invalid(
                "edge_lengths",
                format!("{} lengths for {} edges", lengths.len(), edges.len()),
            ));
        }
        if let Some(i) = lengths.iter().position(|l| !(l.is_finite() && *l > 0.0)) {
            return Err(CoreError::invalid(
                format!("edges[{i}].length"),
                format!("must be finite and positive, got {}", lengths[i]),
            ));
        }
        Self::build(positions, edges, Some(lengths))
    }

    fn build(positions: Vec<[f64; 2]>, edges: &[(u32, u32)], lengths: Option<&[f64]>) -> Result<Self> {
        for (idx, p) in positions.iter().enumerate() {
            if !p[0].is_finite() || !p[1].is_finite() {
                return Err(CoreError::invalid(
                    format!("positions[{idx}]"),
                    format!("coordinates must be finite, got [{}, {}]", p[0], p[1]),
                ));
            }
        }
        let n = positions.len();
        if n >= u32::MAX as usize {
            return Err(CoreError::invalid("positions", format!("too many waypoints ({n})")));
        }
        let mut degree = vec![0u32; n];
        for (idx, &(a, b)) in edges.iter().enumerate() {
            for end in [a, b] {
                if end as usize >= n {
                    return Err(CoreError::invalid(
                        format!("edges[{idx}]"),
                        format!("waypoint {end} is out of range (graph has {n} waypoints)"),
                    ));
                }
            }
            if a == b {
                return Err(CoreError::invalid(
                    format!("edges[{idx}]"),
                    format!("self-loop on waypoint {a}"),
                ));
            }
            degree[a as usize] += 1;
            degree[b as usize] += 1;
        }
        let mut offsets = Vec::with_capacity(n + 1);
        offsets.push(0u32);
        for d in &degree {
            offsets.push(offsets.last().copied().unwrap_or(0) + d);
        }
        let mut fill: Vec<u32> = offsets[..n].to_vec();
        let entries = *offsets.last().unwrap_or(&0) as usize;
        let mut neighbours = vec![0u32; entries];
        let mut metric = if lengths.is_some() { vec![0.0f64; entries] } else { Vec::new() };
        // Each end's next free slot, advanced as its entries are placed. Separate loops for metric and
        // plain edges keep the plain one (the common case) free of a branch per entry.
        let mut place = |from: u32| {
            let slot = &mut fill[from as usize];
            let at = *slot as usize;
            *slot += 1;
            at
        };
        match lengths {
            None => {
                for &(a, b) in edges {
                    neighbours[place(a)] = b;
                    neighbours[place(b)] = a;
                }
            }
            Some(l) => {
                for (&(a, b), &length) in edges.iter().zip(l) {
                    for (from, to) in [(a, b), (b, a)] {
                        let at = place(from);
                        neighbours[at] = to;
                        metric[at] = length;
                    }
                }
            }
        }
        // Sort each row (rows are short: an insertion sort beats a call to the general sort, which took a
        // large snapshot's validation a tenth of its time), then compact only if some row repeats itself.
        let mut repeats = false;
        for v in 0..n {
            let range = offsets[v] as usize..offsets[v + 1] as usize;
            if metric.is_empty() && range.len() > 16 {
                neighbours[range.clone()].sort_unstable();
            } else {
                // Metric rows move their lengths along; rows of any length stay correct.
                for i in range.start + 1..range.end {
                    let mut j = i;
                    while j > range.start && neighbours[j - 1] > neighbours[j] {
                        neighbours.swap(j - 1, j);
                        if !metric.is_empty() {
                            metric.swap(j - 1, j);
                        }
                        j -= 1;
                    }
                }
            }
            repeats |= neighbours[range].windows(2).any(|p| p[0] == p[1]);
        }
        if !repeats {
            return Ok(Self { positions, offsets, neighbours, lengths: metric });
        }
        let mut compact = Vec::with_capacity(neighbours.len());
        let mut compact_lengths = Vec::with_capacity(metric.len());
        let mut new_offsets = Vec::with_capacity(n + 1);
        new_offsets.push(0u32);
        for v in 0..n {
            let start = compact.len();
            let range = offsets[v] as usize..offsets[v + 1] as usize;
            for (at, &w) in range.clone().zip(&neighbours[range]) {
                if compact.len() > start && compact.last() == Some(&w) {
                    if let (Some(last), Some(&l)) = (compact_lengths.last_mut(), metric.get(at)) {
                        *last = f64::min(*last, l);
                    }
                    continue;
                }
                compact.push(w);
                if let Some(&l) = metric.get(at) {
                    compact_lengths.push(l);
                }
            }
            new_offsets.push(compact.len() as u32);
        }
        Ok(Self { positions, offsets: new_offsets, neighbours: compact, lengths: compact_lengths })
    }

    /// Number of waypoints.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// True when the graph has no waypoints.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Number of undirected edges.
    pub fn num_edges(&self) -> usize {
        self.neighbours.len() / 2
    }

    /// All positions, indexed by waypoint.
    pub fn positions(&self) -> &[[f64; 2]] {
        &self.positions
    }

    /// Position of waypoint `v` in metres.
    pub fn position(&self, v: u32) -> [f64; 2] {
        self.positions[v as usize]
    }

    /// Sorted neighbours of waypoint `v`.
    pub fn neighbours(&self, v: u32) -> &[u32] {
        &self.neighbours[self.offsets[v as usize] as usize..self.offsets[v as usize + 1] as usize]
    }

    /// Where waypoint `v`'s neighbours start in the graph's one list of neighbour entries (all rows
    /// back to back, in waypoint order): for data kept beside each entry.
    pub fn row_start(&self, v: u32) -> usize {
        self.offsets[v as usize] as usize
    }

    /// Degree of waypoint `v`.
    pub fn degree(&self, v: u32) -> usize {
        self.neighbours(v).len()
    }

    /// True when `a` and `b` are adjacent.
    pub fn has_edge(&self, a: u32, b: u32) -> bool {
        self.neighbours(a).binary_search(&b).is_ok()
    }

    /// True when edges carry their own lengths ([`WaypointGraph::with_lengths`]).
    pub fn is_metric(&self) -> bool {
        !self.lengths.is_empty()
    }

    /// The length of edge `a - b` (which must exist; 0 from a waypoint to itself): its own, or the
    /// distance between its waypoints.
    pub fn edge_length(&self, a: u32, b: u32) -> f64 {
        if a == b {
            return 0.0;
        }
        if self.lengths.is_empty() {
            return distance(self.position(a), self.position(b));
        }
        let row = self.neighbours(a);
        let at = row.binary_search(&b).unwrap_or(0);
        self.lengths[self.offsets[a as usize] as usize + at]
    }

    /// Undirected edges as `(a, b)` with `a < b`, sorted.
    pub fn edges(&self) -> impl Iterator<Item = (u32, u32)> + '_ {
        (0..self.len() as u32)
            .flat_map(move |a| self.neighbours(a).iter().filter(move |&&b| a < b).map(move |&b| (a, b)))
    }

    /// Median Euclidean edge length, or `None` for a graph without edges.
    pub fn median_edge_length(&self) -> Option<f64> {
        // Squared lengths select the same edge (the square root is monotonic) without a square root per
        // edge; every large snapshot's features need this.
        // As bit patterns: metric lengths are finite and positive, squares of finite numbers never
        // negative nor NaN, and such doubles order as their bits do (faster than `f64::total_cmp`).
        if self.is_metric() {
            return median_of(self.edges().map(|(a, b)| self.edge_length(a, b).to_bits()))
                .map(f64::from_bits);
        }
        let squares = (0..self.len()).flat_map(|a| {
            let p = self.positions[a];
            self.neighbours(a as u32).iter().filter(move |&&b| b as usize > a).map(move |&b| {
                let q = self.positions[b as usize];
                let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
                (dx * dx + dy * dy).to_bits()
            })
        });
        median_of(squares).map(|square| f64::from_bits(square).sqrt())
    }

    /// Breadth-first hop distances from `source`, at most `max_hops` (None = unbounded).
    /// Waypoints further away, or unreachable, get [`UNREACHABLE`].
    pub fn hop_distances(&self, source: u32, max_hops: Option<u32>) -> Vec<u32> {
        let mut dist = vec![UNREACHABLE; self.len()];
        self.bfs_fill(source, max_hops.unwrap_or(UNREACHABLE - 1), &mut dist, &mut Vec::new());
        dist
    }

    /// The breadth-first search every hop-distance table here is made with. `dist` must hold
    /// [`HopCount::UNREACHED`] everywhere; on return it holds the hop count of every waypoint within
    /// `max_hops` of `source`. `queue` is scratch space. Returns the largest hop count reached.
    pub fn bfs_fill<D: HopCount>(
        &self,
        source: u32,
        max_hops: u32,
        dist: &mut [D],
        queue: &mut Vec<u32>,
    ) -> u32 {
        dist[source as usize] = D::from_hops(0);
        queue.clear();
        queue.push(source);
        let mut head = 0;
        let mut deepest = 0;
        while head < queue.len() {
            let u = queue[head];
            head += 1;
            let du = dist[u as usize].hops();
            deepest = deepest.max(du);
            if du >= max_hops {
                continue;
            }
            for &w in self.neighbours(u) {
                if dist[w as usize] == D::UNREACHED {
                    dist[w as usize] = D::from_hops(du + 1);
                    queue.push(w);
                }
            }
        }
        deepest
    }

    /// Hop distance between every pair of waypoints, computed on demand (n breadth-first searches).
    pub fn all_pairs_hops(&self) -> AllPairsHops {
        let n = self.len();
        let mut data = vec![UNREACHABLE_U16; n * n];
        let mut queue = Vec::with_capacity(n);
        for s in 0..n {
            self.bfs_fill(s as u32, u32::MAX, &mut data[s * n..(s + 1) * n], &mut queue);
        }
        AllPairsHops { n, data }
    }

    /// Connected component label of every waypoint (labels `0..count`, in order of lowest member) and the
    /// number of components.
    pub fn components(&self) -> (Vec<u32>, usize) {
        let mut label = vec![UNREACHABLE; self.len()];
        let mut count = 0u32;
        let mut stack = Vec::new();
        for s in 0..self.len() as u32 {
            if label[s as usize] != UNREACHABLE {
                continue;
            }
            label[s as usize] = count;
            stack.push(s);
            while let Some(u) = stack.pop() {
                for &w in self.neighbours(u) {
                    if label[w as usize] == UNREACHABLE {
                        label[w as usize] = count;
                        stack.push(w);
                    }
                }
            }
            count += 1;
        }
        (label, count as usize)
    }

    /// Members of the largest connected component, ascending (the lowest label wins ties).
    pub fn largest_component(&self) -> Vec<u32> {
        let (label, count) = self.components();
        let mut sizes = vec![0usize; count];
        for &l in &label {
            sizes[l as usize] += 1;
        }
        let best = (0..count).max_by_key(|&c| (sizes[c], std::cmp::Reverse(c))).unwrap_or(0) as u32;
        (0..self.len() as u32).filter(|&v| label[v as usize] == best).collect()
    }

    /// The subgraph induced by `keep` (ascending, distinct), re-indexed `0..keep.len()` in that order.
    pub fn induced_subgraph(&self, keep: &[u32]) -> WaypointGraph {
        let mut new_index = vec![UNREACHABLE; self.len()];
        for (i, &v) in keep.iter().enumerate() {
            new_index[v as usize] = i as u32;
        }
        let positions = keep.iter().map(|&v| self.position(v)).collect();
        let mut offsets = Vec::with_capacity(keep.len() + 1);
        offsets.push(0u32);
        let mut neighbours = Vec::new();
        let mut lengths = Vec::new();
        for &v in keep {
            // Rows stay sorted because `keep` is ascending and re-indexing preserves order.
            let start = self.offsets[v as usize] as usize;
            for (k, &w) in self.neighbours(v).iter().enumerate() {
                if new_index[w as usize] != UNREACHABLE {
                    neighbours.push(new_index[w as usize]);
                    if self.is_metric() {
                        lengths.push(self.lengths[start + k]);
                    }
                }
            }
            offsets.push(neighbours.len() as u32);
        }
        WaypointGraph { positions, offsets, neighbours, lengths }
    }

    /// The largest connected component as a graph of its own, with the original index of each waypoint.
    pub fn largest_component_graph(&self) -> (WaypointGraph, Vec<u32>) {
        let keep = self.largest_component();
        (self.induced_subgraph(&keep), keep)
    }

    /// The largest finite hop distance between two waypoints of one component (0 for an empty graph).
    pub fn diameter(&self) -> u32 {
        self.diameter_bounds(None, &mut |_| {}).0
    }

    /// [`Self::diameter`], exact, by iFUB in each component (Crescenzi, Grossi, Habib, Lanzi and
    /// Marino, "On computing the diameter of real-world undirected graphs", 2013): a breadth-first search
    /// from a central waypoint `u` (the middle of a double sweep's long path), then the eccentricities of
    /// the waypoints farthest from `u`, a level at a time, until the lower bound they give meets the upper
    /// bound `2 (i - 1)` that the levels left allow. On maps that takes a few dozen searches where one
    /// per waypoint took 513 s on nav2's 175 000-waypoint depot. Returns `(lower, upper)` bounds, equal
    /// unless `max_searches` cut the work short; `progress` hears after each search.
    pub fn diameter_bounds(
        &self,
        max_searches: Option<usize>,
        progress: &mut dyn FnMut(DiameterProgress),
    ) -> (u32, u32) {
        let n = self.len();
        let (label, count) = self.components();
        let mut sizes = vec![0usize; count];
        let mut first = vec![u32::MAX; count];
        for (v, &l) in label.iter().enumerate() {
            sizes[l as usize] += 1;
            if first[l as usize] == u32::MAX {
                first[l as usize] = v as u32;
            }
        }
        // Largest components first: a small one cannot beat a diameter already found.
        let mut order: Vec<usize> = (0..count).collect();
        order.sort_by_key(|&c| std::cmp::Reverse(sizes[c]));
        let mut search = Search {
            graph: self,
            dist: vec![UNREACHABLE; n],
            queue: Vec::with_capacity(n),
            done: 0,
            max: max_searches.unwrap_or(usize::MAX),
        };
        let (mut lower, mut upper) = (0u32, 0u32);
        for c in order {
            let most = (sizes[c] as u32).saturating_sub(1);
            if most <= lower {
                break;
            }
            if search.done >= search.max {
                // Not searched: at most its size.
                upper = upper.max(most);
                continue;
            }
            let (l, u) = search.component_diameter(first[c], lower, progress);
            lower = lower.max(l);
            upper = upper.max(u);
        }
        (lower, upper.max(lower))
    }
    /// Axis-aligned bounding box `([min_x, min_y], [max_x, max_y])`, or `None` when empty.
    pub fn bounding_box(&self) -> Option<([f64; 2], [f64; 2])> {
        let first = *self.positions.first()?;
        Some(self.positions.iter().fold((first, first), |(lo, hi), p| {
            ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
        }))
    }
}

/// Where an exact diameter computation stands ([`WaypointGraph::diameter_with_progress`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DiameterProgress {
    /// Breadth-first searches so far.
    pub searches: usize,
    /// The diameter is at least this, and (in the component being searched) at most `upper`.
    pub lower: u32,
    pub upper: u32,
}

/// Breadth-first searches sharing one distance table, which each search resets where it went.
struct Search<'g> {
    graph: &'g WaypointGraph,
    dist: Vec<u32>,
    queue: Vec<u32>,
    done: usize,
    /// Searches allowed in all.
    max: usize,
}

impl Search<'_> {
    /// Runs a search from `s`; afterwards `queue` holds what it reached, by distance, and `dist` their
    /// distances until [`Search::clear`]. Returns the eccentricity of `s`.
    fn run(&mut self, s: u32) -> u32 {
        self.done += 1;
        self.graph.bfs_fill(s, UNREACHABLE - 1, &mut self.dist, &mut self.queue)
    }

    fn clear(&mut self) {
        for &v in &self.queue {
            self.dist[v as usize] = UNREACHABLE;
        }
    }

    fn eccentricity(&mut self, s: u32) -> u32 {
        let e = self.run(s);
        self.clear();
        e
    }

    /// Bounds on the diameter of `s`'s component (iFUB; equal unless the searches ran out), reporting
    /// `known` (a diameter found elsewhere) as the lower bound while it is larger.
    fn component_diameter(
        &mut self,
        s: u32,
        known: u32,
        progress: &mut dyn FnMut(DiameterProgress),
    ) -> (u32, u32) {
        // Double sweep: the farthest waypoint `a` from `s`, then the farthest `b` from `a`.
        self.run(s);
        let a = *self.queue.last().unwrap_or(&s);
        self.clear();
        let lower = self.run(a);
        let b = *self.queue.last().unwrap_or(&a);
        let from_a: Vec<(u32, u32)> = self.queue.iter().map(|&v| (v, self.dist[v as usize])).collect();
        self.clear();
        // The middle of that long path: `d(a, x) = lower / 2` and `d(x, b) = lower - lower / 2`.
        self.run(b);
        let half = lower / 2;
        let u = from_a
            .iter()
            .find(|&&(v, da)| da == half && self.dist[v as usize] == lower - half)
            .map_or(a, |&(v, _)| v);
        self.clear();
        drop(from_a);
        let ecc_u = self.run(u);
        let levels: Vec<(u32, u32)> = self.queue.iter().map(|&v| (v, self.dist[v as usize])).collect();
        self.clear();
        let (mut lower, mut upper) = (lower.max(ecc_u), 2 * ecc_u);
        let report = |progress: &mut dyn FnMut(DiameterProgress), done, lower: u32, upper| {
            progress(DiameterProgress { searches: done, lower: lower.max(known), upper });
        };
        report(progress, self.done, lower, upper);
        // `levels` is in breadth-first order: each fringe is a contiguous run from the end.
        let mut end = levels.len();
        let mut i = ecc_u;
        while upper > lower && i > 0 {
            let start = levels[..end].iter().rposition(|&(_, d)| d < i).map_or(0, |p| p + 1);
            for &(x, _) in &levels[start..end] {
                if self.done >= self.max {
                    return (lower, upper);
                }
                lower = lower.max(self.eccentricity(x));
                // A pair with a waypoint of this level not searched yet is at most `2 i` apart.
                if lower >= 2 * i {
                    report(progress, self.done, lower, lower);
                    return (lower, lower);
                }
            }
            // Every pair left is within the levels below: at most `2 (i - 1)` apart.
            let bound = 2 * (i - 1);
            if lower > bound {
                report(progress, self.done, lower, lower);
                return (lower, lower);
            }
            upper = bound;
            report(progress, self.done, lower, upper);
            end = start;
            i -= 1;
        }
        (lower, lower)
    }
}

/// The element a sort of `values` would put at index `len / 2`, or `None` for none. A graph built from
/// a grid has one or two edge lengths: those are counted, in one pass and without holding every value;
/// past four distinct values they are selected from a vector.
fn median_of(values: impl Iterator<Item = u64>) -> Option<u64> {
    let mut distinct: Vec<(u64, usize)> = Vec::with_capacity(4);
    let mut many: Vec<u64> = Vec::new();
    // Runs of one value are counted in a register first: a count in memory bumped once per value was
    // a chain of dependent stores, half of this function's time.
    let mut run: Option<(u64, usize)> = None;
    let flush = |(v, count): (u64, usize), distinct: &mut Vec<(u64, usize)>, many: &mut Vec<u64>| {
        if !many.is_empty() {
            many.extend(std::iter::repeat_n(v, count));
        } else if let Some(entry) = distinct.iter_mut().find(|e| e.0 == v) {
            entry.1 += count;
        } else if distinct.len() < 4 {
            distinct.push((v, count));
        } else {
            many.extend(distinct.iter().flat_map(|&(v, count)| std::iter::repeat_n(v, count)));
            many.extend(std::iter::repeat_n(v, count));
        }
    };
    for v in values {
        match &mut run {
            Some((last, count)) if *last == v => *count += 1,
            _ => {
                if let Some(done) = run.replace((v, 1)) {
                    flush(done, &mut distinct, &mut many);
                }
            }
        }
    }
    if let Some(done) = run {
        flush(done, &mut distinct, &mut many);
    }
    if !many.is_empty() {
        let middle = many.len() / 2;
        return Some(*many.select_nth_unstable(middle).1);
    }
    distinct.sort_unstable();
    let mut middle = distinct.iter().map(|e| e.1).sum::<usize>() / 2;
    for (v, count) in distinct {
        if middle < count {
            return Some(v);
        }
        middle -= count;
    }
    None
}

/// Euclidean distance between two points.
pub fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// An integer type that hop-distance tables are stored in.
pub trait HopCount: Copy + PartialEq {
    /// The "not reached" marker.
    const UNREACHED: Self;
    /// `hops` in this type, saturating just below [`HopCount::UNREACHED`].
    fn from_hops(hops: u32) -> Self;
    /// The hop count held.
    fn hops(self) -> u32;
}

impl HopCount for u32 {
    const UNREACHED: Self = UNREACHABLE;
    fn from_hops(hops: u32) -> Self {
        hops.min(UNREACHABLE - 1)
    }
    fn hops(self) -> u32 {
        self
    }
}

impl HopCount for u16 {
    const UNREACHED: Self = UNREACHABLE_U16;
    fn from_hops(hops: u32) -> Self {
        hops.min(u32::from(UNREACHABLE_U16 - 1)) as u16
    }
    fn hops(self) -> u32 {
        u32::from(self)
    }
}

/// All-pairs hop distances, two bytes per pair.
#[derive(Debug, Clone)]
pub struct AllPairsHops {
    n: usize,
    data: Vec<u16>,
}

impl AllPairsHops {
    /// Hops from `a` to `b`, or [`UNREACHABLE_U16`].
    pub fn get(&self, a: u32, b: u32) -> u16 {
        self.data[a as usize * self.n + b as usize]
    }

    /// The row of hop distances from `a`.
    pub fn row(&self, a: u32) -> &[u16] {
        &self.data[a as usize * self.n..(a as usize + 1) * self.n]
    }
}

/// Reusable breadth-first search state, so that repeated searches on one graph allocate nothing.
#[derive(Debug, Default, Clone)]
pub struct BfsScratch {
    dist: Vec<u32>,
    stamp: Vec<u32>,
    epoch: u32,
    queue: Vec<u32>,
}

impl BfsScratch {
    /// Prepares for a search on a graph of `n` waypoints and returns the visit epoch.
    pub fn begin(&mut self, n: usize) {
        if self.stamp.len() != n || self.epoch == u32::MAX {
            self.dist = vec![0; n];
            self.stamp = vec![0; n];
            self.epoch = 0;
        }
        self.epoch += 1;
        self.queue.clear();
    }

    /// Hop distance of `v` found by the current search, if it was reached.
    pub fn dist(&self, v: u32) -> Option<u32> {
        (self.stamp[v as usize] == self.epoch).then(|| self.dist[v as usize])
    }

    /// Marks `v` reached at `d` hops and queues it; false when it was already reached.
    pub fn visit(&mut self, v: u32, d: u32) -> bool {
        if self.stamp[v as usize] == self.epoch {
            return false;
        }
        self.stamp[v as usize] = self.epoch;
        self.dist[v as usize] = d;
        self.queue.push(v);
        true
    }

    /// The queue of the current search in visiting order (a breadth-first order).
    pub fn queue(&self) -> &[u32] {
        &self.queue
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path(n: u32) -> WaypointGraph {
        let positions = (0..n).map(|i| [i as f64 * 5.0, 0.0]).collect();
        let edges: Vec<(u32, u32)> = (1..n).map(|i| (i - 1, i)).collect();
        WaypointGraph::new(positions, &edges).unwrap()
    }

    #[test]
    fn a_lattice_joins_each_waypoint_to_its_four_neighbours() {
        let g = WaypointGraph::lattice(3, 2.0).unwrap();
        assert_eq!(g.len(), 9);
        // 2 edges a row and a column, 3 rows and 3 columns.
        assert_eq!(g.num_edges(), 12);
        assert_eq!(g.position(5), [4.0, 2.0]);
        assert_eq!(g.neighbours(4), &[1, 3, 5, 7]);
        assert_eq!(g.neighbours(0), &[1, 3]);
    }

    #[test]
    fn csr_rows_are_sorted_and_deduplicated() {
        let g = WaypointGraph::new(vec![[0.0, 0.0]; 4], &[(2, 0), (0, 1), (1, 0), (3, 0)]).unwrap();
        assert_eq!(g.neighbours(0), &[1, 2, 3]);
        assert_eq!(g.num_edges(), 3);
        assert_eq!(g.edges().collect::<Vec<_>>(), vec![(0, 1), (0, 2), (0, 3)]);
        assert!(g.has_edge(3, 0));
        assert!(!g.has_edge(1, 2));
    }

    #[test]
    fn metric_edges_keep_their_lengths() {
        // Edges given out of order and one twice: lengths follow the sorted rows, the shorter one counts.
        let positions = vec![[0.0, 0.0], [3.0, 4.0], [6.0, 8.0], [0.0, 1.0]];
        let g = WaypointGraph::with_lengths(
            positions.clone(),
            &[(2, 0), (0, 1), (1, 0), (3, 0)],
            &[7.0, 9.0, 2.5, 1.5],
        )
        .unwrap();
        assert!(g.is_metric());
        assert_eq!(g.neighbours(0), &[1, 2, 3]);
        assert_eq!((g.edge_length(0, 1), g.edge_length(1, 0)), (2.5, 2.5));
        assert_eq!((g.edge_length(0, 2), g.edge_length(2, 0), g.edge_length(3, 0)), (7.0, 7.0, 1.5));
        assert_eq!(g.edge_length(2, 2), 0.0);
        assert_eq!(g.median_edge_length(), Some(2.5));
        let sub = g.induced_subgraph(&[0, 2, 3]);
        assert_eq!((sub.edge_length(0, 1), sub.edge_length(2, 0)), (7.0, 1.5));
        // Without lengths, an edge is as long as the distance between its waypoints.
        let plain = WaypointGraph::new(positions.clone(), &[(0, 1)]).unwrap();
        assert!(!plain.is_metric());
        assert_eq!(plain.edge_length(1, 0), 5.0);
        for (lengths, field) in [
            (&[1.0][..], "edge_lengths"),
            (&[0.0, 1.0][..], "edges[0].length"),
            (&[1.0, f64::NAN][..], "edges[1].length"),
        ] {
            let e = WaypointGraph::with_lengths(positions.clone(), &[(0, 1), (1, 2)], lengths).unwrap_err();
            assert!(e.to_string().contains(field), "{e}");
        }
    }

    #[test]
    fn rejects_bad_edges_and_positions() {
        let err = WaypointGraph::new(vec![[0.0, 0.0]; 2], &[(0, 2)]).unwrap_err();
        assert!(err.to_string().contains("edges[0]"), "{err}");
        let err = WaypointGraph::new(vec![[0.0, 0.0]; 2], &[(1, 1)]).unwrap_err();
        assert!(err.to_string().contains("self-loop"), "{err}");
        let err = WaypointGraph::new(vec![[0.0, f64::NAN]], &[]).unwrap_err();
        assert!(err.to_string().contains("positions[0]"), "{err}");
    }

    #[test]
    fn bounded_bfs_diameter_components() {
        let g = path(6);
        assert_eq!(g.hop_distances(0, None), vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(g.hop_distances(0, Some(2)), vec![0, 1, 2, UNREACHABLE, UNREACHABLE, UNREACHABLE]);
        assert_eq!(g.diameter(), 5);
        let apsp = g.all_pairs_hops();
        assert_eq!(apsp.get(1, 4), 3);
        assert_eq!(apsp.row(5)[0], 5);

        let two = WaypointGraph::new(vec![[0.0, 0.0]; 5], &[(0, 1), (2, 3), (3, 4)]).unwrap();
        let (labels, count) = two.components();
        assert_eq!(count, 2);
        assert_eq!(labels, vec![0, 0, 1, 1, 1]);
        assert_eq!(two.largest_component(), vec![2, 3, 4]);
        let (sub, keep) = two.largest_component_graph();
        assert_eq!(keep, vec![2, 3, 4]);
        assert_eq!(sub.neighbours(1), &[0, 2]);
        assert_eq!(two.all_pairs_hops().get(0, 2), UNREACHABLE_U16);
        assert_eq!(two.diameter(), 2);
    }

    /// The diameter by one search per waypoint: what iFUB must agree with.
    fn brute_diameter(g: &WaypointGraph) -> u32 {
        (0..g.len() as u32)
            .map(|s| g.hop_distances(s, None).into_iter().filter(|&d| d != UNREACHABLE).max().unwrap_or(0))
            .max()
            .unwrap_or(0)
    }

    #[test]
    fn median_of_is_what_a_sort_puts_in_the_middle() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for case in 0..2000 {
            // Few distinct values (the counted path) and many (the selected one).
            let spread = if case % 2 == 0 { 1 + case % 6 } else { 1000 };
            let values: Vec<u64> =
                (0..rng.random_range(0..40)).map(|_| rng.random_range(0..spread as u64)).collect();
            let mut sorted = values.clone();
            sorted.sort_unstable();
            assert_eq!(
                median_of(values.iter().copied()),
                sorted.get(sorted.len() / 2).copied(),
                "{values:?}"
            );
        }
    }

    #[test]
    fn ifub_diameter_is_exact_on_random_graphs() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for case in 0..2000 {
            let n = rng.random_range(1..90u32);
            let mut edges = Vec::new();
            match case % 4 {
                // Sparse random graphs, often in several components.
                0 => {
                    for _ in 0..rng.random_range(0..2 * n) {
                        let (a, b) = (rng.random_range(0..n), rng.random_range(0..n));
                        if a != b {
                            edges.push((a, b));
                        }
                    }
                }
                // Random trees: long paths, where a central start matters most.
                1 => edges.extend((1..n).map(|v| (rng.random_range(0..v), v))),
                // Grids with holes, as maps are.
                _ => {
                    let w = rng.random_range(1..8u32);
                    let free: Vec<bool> = (0..n).map(|_| rng.random_bool(0.8)).collect();
                    for v in 0..n {
                        for u in [v + 1, v + w] {
                            let beside = u != v + 1 || (v + 1) % w != 0;
                            if u < n && beside && free[v as usize] && free[u as usize] {
                                edges.push((v, u));
                            }
                        }
                    }
                }
            }
            let g = WaypointGraph::new(vec![[0.0, 0.0]; n as usize], &edges).unwrap();
            let exact = brute_diameter(&g);
            let mut last = None;
            let (lower, upper) = g.diameter_bounds(None, &mut |p| {
                assert!(p.lower <= exact, "{p:?}");
                last = Some(p);
            });
            assert_eq!((lower, upper), (exact, exact), "case {case}: n {n}, edges {edges:?}");
            if let Some(p) = last {
                assert!(p.searches >= 1, "{p:?}");
            }
            // Cut short, the bounds still hold.
            let (lower, upper) = g.diameter_bounds(Some(3), &mut |_| {});
            assert!(lower <= exact && exact <= upper, "case {case}: {lower} {exact} {upper}");
        }
    }

    #[test]
    fn scratch_bfs_reuses_state() {
        let mut s = BfsScratch::default();
        s.begin(3);
        assert!(s.visit(1, 0));
        assert!(!s.visit(1, 4));
        assert_eq!(s.dist(1), Some(0));
        s.begin(3);
        assert_eq!(s.dist(1), None);
    }
}
