//! The joint decoder: the conflict-free targets of the whole team that are most likely under the policy
//! (the largest sum of the robots' log-probabilities), where the greedy decoder lets the most confident
//! robot choose first and the others take what is left.
//!
//! Robots interact only through the waypoints they could take, so the team splits into components that
//! share no candidate waypoint, and each is an assignment problem (robots to distinct waypoints) solved
//! exactly by the Kuhn-Munkres algorithm. The move rule also forbids two robots swapping along an edge;
//! an assignment that swaps is split into the two problems that forbid one of the swap's moves each, and
//! the better is kept, until no swap is left (each split forbids a move for good, so this ends).

use pathfinding::kuhn_munkres::kuhn_munkres;
use pathfinding::matrix::Matrix;

use super::ObsGraph;

/// The largest component (robots that share candidate waypoints, directly or through others) solved
/// exactly; a larger one keeps the greedy decoder's targets. Kuhn-Munkres costs about robots² x
/// waypoints, so 64 robots with their neighbours stay within a millisecond or two, and a snapshot that
/// packs hundreds of robots together cannot make a decision slow.
pub const MAX_JOINT_COMPONENT: usize = 64;

/// The work one decision may spend in Kuhn-Munkres, in units of robots² x waypoints per solve (about
/// 20 ms here); components past it keep the greedy decoder's targets, so no snapshot (up to the service's
/// robot limit, every robot packed into groups of 64 that all swap) makes a decision slow.
const WORK_BUDGET: u64 = 20_000_000;

/// Fixed point for log-probabilities: Kuhn-Munkres needs an ordered (integer) weight.
const SCALE: f64 = (1u64 << 20) as f64;
/// The log-probability floor, so that a probability that rounds to zero still has a finite weight.
const LOG_FLOOR: f64 = -60.0;
/// The weight of a waypoint a robot may not take: below any sum of allowed weights.
const FORBIDDEN: i64 = -(1i64 << 50);

/// Each robot's target (a dense waypoint index): `greedy`'s (the greedy decoder's targets) replaced by the
/// most likely conflict-free assignment in every component of at least two and at most
/// [`MAX_JOINT_COMPONENT`] robots, first robot first, while the [`WORK_BUDGET`] lasts. Robots that
/// `deciding` does not mark keep their own waypoint.
pub(super) fn decode_joint(
    graph: &ObsGraph,
    probabilities: &[f32],
    deciding: Option<&[bool]>,
    greedy: Vec<u32>,
) -> Vec<u32> {
    decode_joint_within(graph, probabilities, deciding, greedy, WORK_BUDGET)
}

/// [`decode_joint`] with the work budget `budget`.
fn decode_joint_within(
    graph: &ObsGraph,
    probabilities: &[f32],
    deciding: Option<&[bool]>,
    greedy: Vec<u32>,
    mut budget: u64,
) -> Vec<u32> {
    let robots = graph.n_robots;
    let range = |r: usize| graph.candidate_offsets[r] as usize..graph.candidate_offsets[r + 1] as usize;
    let decides = |r: usize| deciding.is_none_or(|d| d[r]);
    // Per robot the candidates it may take, as (waypoint, weight), its own waypoint first (as a robot's
    // candidates come); a robot that does not decide may only stay.
    let options: Vec<Vec<(u32, i64)>> = (0..robots)
        .map(|r| {
            if !decides(r) {
                return vec![(graph.candidate_waypoints[range(r).start], 0)];
            }
            range(r)
                .map(|c| {
                    let log_p = f64::from(probabilities[c]).ln().max(LOG_FLOOR);
                    (graph.candidate_waypoints[c], (log_p * SCALE).round() as i64)
                })
                .collect()
        })
        .collect();
    let teams = components(robots, |r| options[r].iter().map(|&(w, _)| w));
    let mut targets = greedy;
    for team in teams.iter().filter(|t| t.len() >= 2 && t.len() <= MAX_JOINT_COMPONENT) {
        if let Some(assigned) = solve_component(team, &options, &mut budget) {
            for (&r, w) in team.iter().zip(assigned) {
                targets[r] = w;
            }
        }
    }
    targets
}

/// The most likely conflict-free targets of the robots `team`, or `None` when `budget` runs out first (or
/// no assignment avoids a forbidden move, which cannot happen: every robot may stay, and staying never
/// conflicts).
fn solve_component(team: &[usize], options: &[Vec<(u32, i64)>], budget: &mut u64) -> Option<Vec<u32>> {
    let mut columns: Vec<u32> = team.iter().flat_map(|&r| options[r].iter().map(|&(w, _)| w)).collect();
    columns.sort_unstable();
    columns.dedup();
    let column_of = |w: u32| columns.binary_search(&w).expect("every option is a column");
    // Moves forbidden so far, as (row, column), to break swaps.
    let mut forbidden: Vec<(usize, usize)> = Vec::new();
    let cost = (team.len() * team.len() * columns.len()) as u64;
    let mut allowed = vec![FORBIDDEN; team.len() * columns.len()];
    for (row, &r) in team.iter().enumerate() {
        for &(w, weight) in &options[r] {
            allowed[row * columns.len() + column_of(w)] = weight;
        }
    }
    let mut solve = |forbidden: &[(usize, usize)]| -> Option<(i64, Vec<usize>)> {
        *budget = budget.checked_sub(cost)?;
        let mut weights = allowed.clone();
        for &(row, col) in forbidden {
            weights[row * columns.len() + col] = FORBIDDEN;
        }
        let matrix = Matrix::from_vec(team.len(), columns.len(), weights).ok()?;
        let (total, assignment) = kuhn_munkres(&matrix);
        (total > FORBIDDEN / 2).then_some((total, assignment))
    };
    let own_column: Vec<usize> = team.iter().map(|&r| column_of(options[r][0].0)).collect();
    let mut best = solve(&forbidden)?;
    loop {
        // The first swap, by row order: row a takes b's waypoint and b takes a's.
        let swap = (0..team.len()).find_map(|a| {
            let b = own_column.iter().position(|&c| c == best.1[a])?;
            (b != a && best.1[b] == own_column[a]).then_some((a, b))
        });
        let Some((a, b)) = swap else { break };
        let mut without_a = forbidden.clone();
        without_a.push((a, best.1[a]));
        let mut without_b = forbidden.clone();
        without_b.push((b, best.1[b]));
        let (keep, solved) = match (solve(&without_a), solve(&without_b)) {
            (Some(x), Some(y)) if y.0 > x.0 => (without_b, y),
            (Some(x), _) => (without_a, x),
            (None, Some(y)) => (without_b, y),
            (None, None) => return None,
        };
        forbidden = keep;
        best = solved;
    }
    Some(best.1.into_iter().map(|c| columns[c]).collect())
}

/// The robots `0..robots` (robot r may take the waypoints `waypoints_of(r)`) grouped into components
/// that share no waypoint, directly or through others: each in index order, the components by their
/// first robot. The lists are read in place, as the decoder and the team loss hold them.
pub(super) fn components<I: IntoIterator<Item = u32>>(
    robots: usize,
    waypoints_of: impl Fn(usize) -> I,
) -> Vec<Vec<usize>> {
    let mut parent: Vec<usize> = (0..robots).collect();
    let mut first_with: std::collections::HashMap<u32, usize> = std::collections::HashMap::new();
    for r in 0..robots {
        for w in waypoints_of(r) {
            match first_with.get(&w) {
                Some(&other) => union(&mut parent, r, other),
                None => {
                    first_with.insert(w, r);
                }
            }
        }
    }
    let mut members: std::collections::BTreeMap<usize, Vec<usize>> = std::collections::BTreeMap::new();
    for r in 0..robots {
        let root = find(&mut parent, r);
        members.entry(root).or_default().push(r);
    }
    members.into_values().collect()
}

fn find(parent: &mut [usize], mut x: usize) -> usize {
    while parent[x] != x {
        parent[x] = parent[parent[x]];
        x = parent[x];
    }
    x
}

fn union(parent: &mut [usize], a: usize, b: usize) {
    let (ra, rb) = (find(parent, a), find(parent, b));
    // The smaller index as root, so components are keyed by their first robot.
    if ra != rb {
        parent[ra.max(rb)] = ra.min(rb);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A team where robot r stands on waypoint r and may also take a few random waypoints of `0..n`,
    /// with random probabilities (what the decoder reads of an observation graph).
    fn random_team(seed: u64, robots: usize, n: u32) -> (ObsGraph, Vec<f32>) {
        let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut offsets = vec![0u32];
        let mut waypoints = Vec::new();
        let mut probabilities = Vec::new();
        for r in 0..robots as u32 {
            let mut mine = vec![r];
            for _ in 0..next() % 4 {
                let w = (next() % u64::from(n)) as u32;
                if !mine.contains(&w) {
                    mine.push(w);
                }
            }
            let raw: Vec<f32> = mine.iter().map(|_| (next() % 1000) as f32 + 1.0).collect();
            let sum: f32 = raw.iter().sum();
            probabilities.extend(raw.iter().map(|p| p / sum));
            waypoints.extend(mine);
            offsets.push(waypoints.len() as u32);
        }
        let graph = ObsGraph::of_candidates(offsets, waypoints);
        (graph, probabilities)
    }

    fn weight(p: f32) -> i64 {
        (f64::from(p).ln().max(LOG_FLOOR) * SCALE).round() as i64
    }

    /// Distinct targets and no two robots swapping (robot r stands on waypoint r).
    fn conflict_free(targets: &[u32]) -> bool {
        let distinct = targets.iter().collect::<std::collections::HashSet<_>>().len() == targets.len();
        let swap = (0..targets.len())
            .any(|a| (targets[a] as usize) != a && targets.get(targets[a] as usize) == Some(&(a as u32)));
        distinct && !swap
    }

    /// The best total weight over every conflict-free choice of candidates, by enumeration.
    fn brute_force(graph: &ObsGraph, probabilities: &[f32]) -> i64 {
        fn go(graph: &ObsGraph, p: &[f32], r: usize, chosen: &mut Vec<u32>, total: i64, best: &mut i64) {
            if r == graph.n_robots {
                if conflict_free(chosen) {
                    *best = (*best).max(total);
                }
                return;
            }
            for c in graph.candidate_offsets[r] as usize..graph.candidate_offsets[r + 1] as usize {
                chosen.push(graph.candidate_waypoints[c]);
                go(graph, p, r + 1, chosen, total + weight(p[c]), best);
                chosen.pop();
            }
        }
        let mut best = i64::MIN;
        go(graph, probabilities, 0, &mut Vec::new(), 0, &mut best);
        best
    }

    fn total(graph: &ObsGraph, probabilities: &[f32], targets: &[u32]) -> i64 {
        (0..graph.n_robots)
            .map(|r| {
                let c = (graph.candidate_offsets[r]..graph.candidate_offsets[r + 1])
                    .find(|&c| graph.candidate_waypoints[c as usize] == targets[r])
                    .expect("a target is one of the robot's candidates");
                weight(probabilities[c as usize])
            })
            .sum()
    }

    /// Each robot's most likely candidate: what the greedy decoder gives a robot alone in its component.
    fn argmax(graph: &ObsGraph, probabilities: &[f32]) -> Vec<u32> {
        (0..graph.n_robots)
            .map(|r| {
                let range = graph.candidate_offsets[r] as usize..graph.candidate_offsets[r + 1] as usize;
                let best = range
                    .clone()
                    .fold(range.start, |b, c| if probabilities[c] > probabilities[b] { c } else { b });
                graph.candidate_waypoints[best]
            })
            .collect()
    }

    #[test]
    fn joint_targets_are_conflict_free_and_as_likely_as_the_best_by_enumeration() {
        for seed in 0..300 {
            let robots = 2 + (seed % 6) as usize;
            let (graph, probabilities) = random_team(seed, robots, robots as u32 + 2);
            let targets = decode_joint(&graph, &probabilities, None, argmax(&graph, &probabilities));
            assert!(conflict_free(&targets), "seed {seed}: {targets:?}");
            assert_eq!(
                total(&graph, &probabilities, &targets),
                brute_force(&graph, &probabilities),
                "seed {seed}"
            );
        }
    }

    #[test]
    fn a_component_past_the_work_budget_keeps_the_greedy_targets() {
        for seed in 0..200 {
            let robots = 4 + (seed % 5) as usize;
            let (graph, probabilities) = random_team(seed, robots, robots as u32 + 2);
            let greedy = argmax(&graph, &probabilities);
            // The greedy targets here may conflict; only the budget decides whether they are replaced.
            assert_eq!(decode_joint_within(&graph, &probabilities, None, greedy.clone(), 0), greedy);
            for budget in [50, 200, 1000] {
                let targets = decode_joint_within(&graph, &probabilities, None, greedy.clone(), budget);
                // Each component is either solved (conflict-free) or left as it was.
                let solved = decode_joint(&graph, &probabilities, None, greedy.clone());
                assert!(
                    (0..robots).all(|r| targets[r] == greedy[r] || targets[r] == solved[r]),
                    "seed {seed}, budget {budget}"
                );
            }
        }
    }

    #[test]
    fn robots_not_deciding_keep_their_waypoint_and_nobody_takes_it() {
        for seed in 0..200 {
            let robots = 3 + (seed % 5) as usize;
            let (graph, probabilities) = random_team(seed, robots, robots as u32 + 1);
            let deciding: Vec<bool> = (0..robots).map(|r| !(seed as usize + r).is_multiple_of(3)).collect();
            let greedy: Vec<u32> = (0..robots as u32).collect();
            let targets = decode_joint(&graph, &probabilities, Some(&deciding), greedy);
            assert!(conflict_free(&targets), "seed {seed}: {targets:?}");
            for r in (0..robots).filter(|&r| !deciding[r]) {
                assert_eq!(targets[r], r as u32, "seed {seed}: robot {r} was not asked");
            }
        }
    }
}
