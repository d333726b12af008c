//! The training loss over the team's moves: the cross-entropy of the expert's moves of the whole team
//! under the distribution the joint decoder maximises, where the default loss scores each robot's move
//! on its own.
//!
//! Why: the per-robot loss asks every robot's softmax to avoid the waypoints the others will take, which
//! a robot can only guess, and then the decoder resolves the conflicts the guesses leave. Under the team
//! loss a joint move has probability proportional to `exp` of the sum of its robots' logits, over the
//! joint moves the move rule allows (no two robots on one waypoint, no swap along an edge), so the rule is
//! part of the model: a contested waypoint may score high for both robots, and the loss teaches which
//! of them should have it given that the other cannot. The joint decoder takes exactly this
//! distribution's most likely move, so training and decoding agree.
//!
//! Robots interact only through shared candidate waypoints, so the distribution factors over the
//! components the joint decoder also splits the team into, and each component's normaliser and
//! marginals come from enumerating its joint moves. A component with more joint moves than
//! [`MAX_ENUMERATED`], or whose expert move breaks the rule (which the simulator's own moves never do),
//! is scored robot by robot, as under the default loss.

use serde::{Deserialize, Serialize};

use super::ObsGraph;
use super::joint::components;

/// What training minimises.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Loss {
    /// Each robot's cross-entropy against its own softmax over its candidates (the paper's).
    #[default]
    Independent,
    /// The team's cross-entropy over the conflict-free joint moves ([`team_cross_entropy`]).
    Team,
    /// [`Loss::Team`], except where a component's labels break the move rule: there the robots of the
    /// conflicting labels are scored on their own and the component's other robots jointly, the
    /// conflicting robots' moves summed out of their joint probability (where the team loss scores the
    /// whole component robot by robot). Why: a fifth of the shared robots' expert labels break the rule
    /// (two robots' plans entering one waypoint, or crossing an edge, in the same move), and under the
    /// team loss all their teammates lose the joint term with them.
    TeamPartial,
}

impl Loss {
    /// Both.
    pub const ALL: [Loss; 3] = [Loss::Independent, Loss::Team, Loss::TeamPartial];

    /// Its one spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Independent => "independent",
            Self::Team => "team",
            Self::TeamPartial => "team-partial",
        }
    }

    /// Whether the loss scores the team's joint moves (the joint decoder's distribution).
    pub fn is_team(self) -> bool {
        self != Self::Independent
    }

    /// The loss of that spelling.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|l| l.name() == name)
    }
}

/// The most joint moves (the product of the robots' candidate counts) one component enumerates. Four
/// robots with 9 candidates each are 6561; the bound keeps a graph's loss within a fraction of its
/// backward pass while a cluster of robots at the start of an episode falls back to the per-robot loss.
pub const MAX_ENUMERATED: usize = 1 << 14;

/// One robot's cross-entropy of `logits` (its candidates) against `label`; with `d`, writes the gradient of
/// `scale` times it at each logit.
pub(super) fn robot_cross_entropy(logits: &[f32], label: usize, scale: f32, d: Option<&mut [f32]>) -> f64 {
    let max = logits.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let sum: f32 = logits.iter().map(|&v| (v - max).exp()).sum();
    if let Some(d) = d {
        for (dc, &v) in d.iter_mut().zip(logits) {
            *dc = (v - max).exp() / sum * scale;
        }
        d[label] -= scale;
    }
    f64::from(max + sum.ln() - logits[label])
}

/// The team loss of one graph: the sum over its components of `-log P(labels)`, `P` the distribution
/// over the component's conflict-free joint moves with weights `exp(sum of logits)`; with `d`, writes the
/// gradient of `scale` times it at each logit (each candidate's marginal probability, less one on the
/// label's). A component [`classify`] does not find [`Scoring::Joint`] is scored robot by robot
/// ([`team_coverage`] counts how often); with `partial` ([`Loss::TeamPartial`]) a component within the bound whose labels break the
/// rule is scored by [`partial_component_loss`] instead, when some conflict-free joint move agrees with
/// its other robots' labels.
pub(super) fn team_cross_entropy(
    g: &ObsGraph,
    logits: &[f32],
    labels: &[u32],
    scale: f32,
    partial: bool,
    mut d: Option<&mut Vec<f32>>,
) -> f64 {
    if let Some(d) = d.as_deref_mut() {
        d.clear();
        d.resize(logits.len(), 0.0);
    }
    let offsets = &g.candidate_offsets;
    let range = |r: usize| offsets[r] as usize..offsets[r + 1] as usize;
    let mut loss = 0.0;
    for team in components(labels.len(), |r| g.candidate_waypoints[range(r)].iter().copied()) {
        let chosen: Vec<usize> = team.iter().map(|&r| labels[r] as usize).collect();
        match classify(g, &team, &chosen) {
            Scoring::Joint => {
                loss += component_loss(g, logits, &team, &chosen, scale, d.as_deref_mut());
                continue;
            }
            Scoring::RuleBreaking if partial => {
                if let Some(l) = partial_component_loss(g, logits, &team, &chosen, scale, d.as_deref_mut()) {
                    loss += l;
                    continue;
                }
            }
            _ => {}
        }
        for &r in &team {
            let grad = d.as_deref_mut().map(|d| &mut d[range(r)]);
            loss += robot_cross_entropy(&logits[range(r)], labels[r] as usize, scale, grad);
        }
    }
    loss
}

/// How a team loss may score a component: the one decision both [`team_cross_entropy`] and
/// [`team_coverage`] read, so that the loss and its report cannot disagree.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scoring {
    /// One robot: nothing to score jointly.
    Alone,
    /// More than [`MAX_ENUMERATED`] joint moves.
    PastBound,
    /// Within the bound, but the labels break the move rule.
    RuleBreaking,
    /// Enumerated, labels and all.
    Joint,
}

/// [`Scoring`] of the component `team` with the labels `chosen` (a candidate index per robot).
fn classify(g: &ObsGraph, team: &[usize], chosen: &[usize]) -> Scoring {
    let count = |r: usize| (g.candidate_offsets[r + 1] - g.candidate_offsets[r]) as usize;
    let joint_moves = team.iter().try_fold(1usize, |n, &r| n.checked_mul(count(r))).unwrap_or(usize::MAX);
    if team.len() < 2 {
        Scoring::Alone
    } else if joint_moves > MAX_ENUMERATED {
        Scoring::PastBound
    } else if !allowed(g, team, chosen) {
        Scoring::RuleBreaking
    } else {
        Scoring::Joint
    }
}

/// How the team loss scores a set of labelled graphs: the robots in components of two or more, and how
/// many of them it scores on their own ([`team_cross_entropy`]'s fall-back), so that a training run can
/// say how often [`MAX_ENUMERATED`] or a rule-breaking label turns the team loss into the per-robot one.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TeamCoverage {
    /// Robots that share a candidate waypoint with another robot, directly or through others.
    pub shared: usize,
    /// Of those, the robots [`Loss::Team`] scores on their own.
    pub fallback: usize,
    /// Of the fall-back, the robots of components within [`MAX_ENUMERATED`] whose labels break the move
    /// rule (the rest are past the bound).
    pub rule_breaking: usize,
}

impl TeamCoverage {
    /// The fall-back's share of the shared robots (0 when none share).
    pub fn fallback_fraction(&self) -> f64 {
        self.share(self.fallback)
    }

    /// The rule-breaking labels' share of the shared robots (0 when none share).
    pub fn rule_breaking_fraction(&self) -> f64 {
        self.share(self.rule_breaking)
    }

    fn share(&self, robots: usize) -> f64 {
        if self.shared == 0 { 0.0 } else { robots as f64 / self.shared as f64 }
    }
}

/// [`TeamCoverage`] of `graphs`, each with its labels (a candidate index per robot). It depends only on
/// the graphs and labels, not on any weights.
pub fn team_coverage<'a>(graphs: impl IntoIterator<Item = (&'a ObsGraph, &'a [u32])>) -> TeamCoverage {
    let mut out = TeamCoverage::default();
    for (g, labels) in graphs {
        let range = |r: usize| g.candidate_offsets[r] as usize..g.candidate_offsets[r + 1] as usize;
        for team in components(labels.len(), |r| g.candidate_waypoints[range(r)].iter().copied()) {
            let chosen: Vec<usize> = team.iter().map(|&r| labels[r] as usize).collect();
            let scoring = classify(g, &team, &chosen);
            if scoring == Scoring::Alone {
                continue;
            }
            out.shared += team.len();
            if scoring != Scoring::Joint {
                out.fallback += team.len();
            }
            if scoring == Scoring::RuleBreaking {
                out.rule_breaking += team.len();
            }
        }
    }
    out
}

/// Whether the moves `chosen` (a candidate index per robot of `team`) keep the move rule: no waypoint
/// taken twice and no two robots swapping.
fn allowed(g: &ObsGraph, team: &[usize], chosen: &[usize]) -> bool {
    let at = |r: usize| g.candidate_waypoints[g.candidate_offsets[r] as usize];
    let to = |i: usize| g.candidate_waypoints[g.candidate_offsets[team[i]] as usize + chosen[i]];
    (0..team.len()).all(|i| (0..i).all(|j| !conflict(to(j), at(team[j]), to(i), at(team[i]))))
}

/// Whether a robot at `at_a` moving to `to_a` and one at `at_b` moving to `to_b` break the move rule.
fn conflict(to_a: u32, at_a: u32, to_b: u32, at_b: u32) -> bool {
    to_a == to_b || (to_a == at_b && to_b == at_a)
}

/// `-log P(chosen)` over the joint moves of `team`, enumerated depth first; adds the gradient of `scale`
/// times it to `d`.
fn component_loss(
    g: &ObsGraph,
    logits: &[f32],
    team: &[usize],
    chosen: &[usize],
    scale: f32,
    d: Option<&mut Vec<f32>>,
) -> f64 {
    let offsets = &g.candidate_offsets;
    let lo = |i: usize| offsets[team[i]] as usize;
    let mut all = Tally::new(g, team);
    let best = enumerate(g, logits, team, |pick, weight| all.add(pick, weight));
    if let Some(d) = d {
        for (i, m) in all.marginal.iter().enumerate() {
            for (k, &p) in m.iter().enumerate() {
                d[lo(i) + k] = (p / all.z) as f32 * scale;
            }
            d[lo(i) + chosen[i]] -= scale;
        }
    }
    let label_score: f64 = (0..team.len()).map(|i| f64::from(logits[lo(i) + chosen[i]])).sum();
    all.z.ln() + best - label_score
}

/// The [`Loss::TeamPartial`] loss of a component whose labels `chosen` break the move rule: each robot
/// of a conflicting pair of labels is scored on its own, and the others by `-log` of the probability that
/// they take their labels, summing over the conflicting robots' moves (the conflict-free joint moves
/// that agree with the others' labels, against all of them). Adds the gradient of `scale` times it to
/// `d`. None when no conflict-free joint move agrees with the others' labels.
fn partial_component_loss(
    g: &ObsGraph,
    logits: &[f32],
    team: &[usize],
    chosen: &[usize],
    scale: f32,
    mut d: Option<&mut Vec<f32>>,
) -> Option<f64> {
    let offsets = &g.candidate_offsets;
    let lo = |i: usize| offsets[team[i]] as usize;
    let hi = |i: usize| offsets[team[i] + 1] as usize;
    let at = |i: usize| g.candidate_waypoints[lo(i)];
    let to = |i: usize| g.candidate_waypoints[lo(i) + chosen[i]];
    let n = team.len();
    let free: Vec<bool> =
        (0..n).map(|i| (0..n).any(|j| j != i && conflict(to(j), at(j), to(i), at(i)))).collect();
    let (mut all, mut agree) = (Tally::new(g, team), Tally::new(g, team));
    enumerate(g, logits, team, |pick, weight| {
        all.add(pick, weight);
        if (0..n).all(|i| free[i] || pick[i] == chosen[i]) {
            agree.add(pick, weight);
        }
    });
    if agree.z <= 0.0 {
        return None;
    }
    let mut loss = all.z.ln() - agree.z.ln();
    let mut own = Vec::new();
    for i in 0..n {
        if let Some(d) = d.as_deref_mut() {
            for k in 0..hi(i) - lo(i) {
                d[lo(i) + k] = ((all.marginal[i][k] / all.z - agree.marginal[i][k] / agree.z) as f32) * scale;
            }
        }
        if free[i] {
            own.clear();
            own.resize(hi(i) - lo(i), 0.0);
            let grad = d.is_some().then_some(own.as_mut_slice());
            loss += robot_cross_entropy(&logits[lo(i)..hi(i)], chosen[i], scale, grad);
            if let Some(d) = d.as_deref_mut() {
                for (dk, ok) in d[lo(i)..hi(i)].iter_mut().zip(&own) {
                    *dk += ok;
                }
            }
        }
    }
    Some(loss)
}

/// A sum of joint moves' weights: the total `z` and each candidate's share of it (unnormalised
/// marginals, per robot of the component).
struct Tally {
    z: f64,
    marginal: Vec<Vec<f64>>,
}

impl Tally {
    /// An empty tally for the component `team`.
    fn new(g: &ObsGraph, team: &[usize]) -> Self {
        let count = |r: usize| (g.candidate_offsets[r + 1] - g.candidate_offsets[r]) as usize;
        Tally { z: 0.0, marginal: team.iter().map(|&r| vec![0.0; count(r)]).collect() }
    }

    /// Adds the joint move `pick` (a candidate index per robot) of weight `weight`.
    fn add(&mut self, pick: &[usize], weight: f64) {
        self.z += weight;
        for (m, &k) in self.marginal.iter_mut().zip(pick) {
            m[k] += weight;
        }
    }
}

/// Visits the conflict-free joint moves of `team` depth first, each with its candidate index per robot
/// and its weight `exp(sum of logits - best)`; returns `best`, the sum of the robots' best logits, which
/// no joint move exceeds, so that no weight overflows.
fn enumerate(g: &ObsGraph, logits: &[f32], team: &[usize], mut visit: impl FnMut(&[usize], f64)) -> f64 {
    let offsets = &g.candidate_offsets;
    let lo = |i: usize| offsets[team[i]] as usize;
    let count = |i: usize| offsets[team[i] + 1] as usize - lo(i);
    let at: Vec<u32> = (0..team.len()).map(|i| g.candidate_waypoints[lo(i)]).collect();
    let best: f64 = (0..team.len())
        .map(|i| f64::from(logits[lo(i)..lo(i) + count(i)].iter().fold(f32::MIN, |m, &v| m.max(v))))
        .sum();
    let mut pick = vec![0usize; team.len()];
    let mut score = vec![0.0f64; team.len() + 1];
    // Iterative depth-first enumeration: `depth` robots have a move in `pick`; `pick[depth]` is the next
    // candidate to try for robot `depth`.
    let mut depth = 0;
    loop {
        if pick[depth] == count(depth) {
            if depth == 0 {
                break;
            }
            pick[depth] = 0;
            depth -= 1;
            pick[depth] += 1;
            continue;
        }
        let c = lo(depth) + pick[depth];
        let to = g.candidate_waypoints[c];
        let clash =
            (0..depth).any(|j| conflict(g.candidate_waypoints[lo(j) + pick[j]], at[j], to, at[depth]));
        if clash {
            pick[depth] += 1;
            continue;
        }
        score[depth + 1] = score[depth] + f64::from(logits[c]);
        if depth + 1 < team.len() {
            depth += 1;
            continue;
        }
        visit(&pick, (score[depth + 1] - best).exp());
        pick[depth] += 1;
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A graph of `robots`' candidates (waypoint lists, each robot's own waypoint first) with nothing else.
    fn graph(robots: &[&[u32]]) -> ObsGraph {
        let mut offsets = vec![0u32];
        let mut waypoints = Vec::new();
        for r in robots {
            waypoints.extend_from_slice(r);
            offsets.push(waypoints.len() as u32);
        }
        ObsGraph::of_candidates(offsets, waypoints)
    }

    fn logits_of(n: usize, seed: u32) -> Vec<f32> {
        (0..n).map(|i| (((i as u32 * 7 + seed * 13) % 11) as f32 - 5.0) * 0.4).collect()
    }

    /// Asserts that `d` is the gradient of the team loss (`partial` or not) at `logits`, against central
    /// finite differences.
    fn assert_gradient(g: &ObsGraph, logits: &[f32], labels: &[u32], partial: bool, d: &[f32]) {
        for c in 0..logits.len() {
            let mut up = logits.to_vec();
            up[c] += 1e-2;
            let mut down = logits.to_vec();
            down[c] -= 1e-2;
            let numeric = (team_cross_entropy(g, &up, labels, 1.0, partial, None)
                - team_cross_entropy(g, &down, labels, 1.0, partial, None))
                / 2e-2;
            assert!((numeric - f64::from(d[c])).abs() < 1e-3, "candidate {c}: {numeric} against {}", d[c]);
        }
    }

    #[test]
    fn robots_that_share_no_waypoint_are_scored_as_by_the_independent_loss() {
        let g = graph(&[&[0, 1, 2], &[5, 6], &[9, 10, 11, 12]]);
        let logits = logits_of(9, 1);
        let labels = [2, 0, 3];
        let mut d = Vec::new();
        let loss = team_cross_entropy(&g, &logits, &labels, 0.5, false, Some(&mut d));
        assert_eq!(team_coverage([(&g, &labels[..])]), TeamCoverage::default());
        let mut expected = 0.0;
        let mut d_expected = vec![0.0; 9];
        for (r, &label) in labels.iter().enumerate() {
            let (lo, hi) = (g.candidate_offsets[r] as usize, g.candidate_offsets[r + 1] as usize);
            expected +=
                robot_cross_entropy(&logits[lo..hi], label as usize, 0.5, Some(&mut d_expected[lo..hi]));
        }
        assert!((loss - expected).abs() < 1e-9, "{loss} against {expected}");
        assert_eq!(d, d_expected);
    }

    #[test]
    fn the_team_loss_normalises_over_conflict_free_joint_moves_only() {
        // Robot 0 at waypoint 0 may go to 1; robot 1 at 1 may go to 0 or 2. Of the six joint moves three
        // keep the rule: both stay, 0 stays and 1 goes to 2, 0 goes to 1 and 1 to 2; (stay, 0) and
        // (1, stay) put two robots on one waypoint and (1, 0) is a swap.
        let g = graph(&[&[0, 1], &[1, 0, 2]]);
        let logits = [0.3f32, -0.2, 0.5, 1.1, -0.7];
        let s = |a: usize, b: usize| f64::from(logits[a] + logits[2 + b]);
        let z = s(0, 0).exp() + s(0, 2).exp() + s(1, 2).exp();
        let mut d = Vec::new();
        let loss = team_cross_entropy(&g, &logits, &[1, 2], 1.0, false, Some(&mut d));
        assert_eq!(
            team_coverage([(&g, &[1u32, 2][..])]),
            TeamCoverage { shared: 2, fallback: 0, rule_breaking: 0 }
        );
        assert!((loss - (z.ln() - s(1, 2))).abs() < 1e-6, "{loss}");
        // Gradient: marginals less the labels'.
        let p = |a: usize, b: usize| s(a, b).exp() / z;
        let expected = [p(0, 0) + p(0, 2), p(1, 2) - 1.0, p(0, 0), 0.0, p(0, 2) + p(1, 2) - 1.0];
        for (got, want) in d.iter().zip(expected) {
            assert!((f64::from(*got) - want).abs() < 1e-6, "{d:?} against {expected:?}");
        }
        // A labelled swap breaks the rule: both robots are scored on their own.
        let swap = team_coverage([(&g, &[1u32, 1][..])]);
        assert_eq!(swap, TeamCoverage { shared: 2, fallback: 2, rule_breaking: 2 });
        assert_eq!(swap.rule_breaking_fraction(), 1.0);
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        // Three robots sharing waypoints in a chain, so that one component holds them all.
        let g = graph(&[&[0, 1, 2], &[3, 2, 4], &[5, 4, 1, 6]]);
        let logits = logits_of(10, 3);
        let labels = [1, 2, 0];
        let mut d = Vec::new();
        let loss = team_cross_entropy(&g, &logits, &labels, 1.0, false, Some(&mut d));
        assert!(loss > 0.0);
        assert_gradient(&g, &logits, &labels, false, &d);
    }

    #[test]
    fn a_component_past_the_enumeration_bound_is_scored_robot_by_robot() {
        // Eight robots all sharing waypoint 100, with 4 candidates each: 65536 joint moves.
        let lists: Vec<Vec<u32>> = (0..8u32).map(|r| vec![r * 10, 100, r * 10 + 1, r * 10 + 2]).collect();
        let refs: Vec<&[u32]> = lists.iter().map(|l| l.as_slice()).collect();
        let g = graph(&refs);
        let logits = logits_of(32, 2);
        let labels = [0u32; 8];
        let coverage = team_coverage([(&g, &labels[..])]);
        assert_eq!(coverage, TeamCoverage { shared: 8, fallback: 8, rule_breaking: 0 });
        assert_eq!(coverage.fallback_fraction(), 1.0);
        assert_eq!(coverage.rule_breaking_fraction(), 0.0);
        // Robots scored robot by robot get the per-robot loss.
        let range = |r: usize| 4 * r..4 * r + 4;
        let expected: f64 = (0..8).map(|r| robot_cross_entropy(&logits[range(r)], 0, 1.0, None)).sum();
        assert!((team_cross_entropy(&g, &logits, &labels, 1.0, false, None) - expected).abs() < 1e-9);
    }

    #[test]
    fn the_partial_loss_scores_conflicting_robots_alone_and_sums_them_out_of_the_rest() {
        // Robots 0 and 1 both labelled onto waypoint 2 (a rule-breaking pair); robot 2 at waypoint 4,
        // which robot 1 could also reach, labelled to 6: one component, and only robot 2's label keeps
        // the rule with everyone's.
        let g = graph(&[&[0, 2, 3], &[1, 2, 4], &[4, 5, 6]]);
        let logits = logits_of(9, 5);
        let labels = [1u32, 1, 2];
        assert_eq!(team_coverage([(&g, &labels[..])]).rule_breaking, 3);
        let mut d = Vec::new();
        let loss = team_cross_entropy(&g, &logits, &labels, 1.0, true, Some(&mut d));
        // By hand: robots 0 and 1 on their own, and -log P(robot 2 takes its label) under the joint
        // distribution, summing over the others' moves.
        let (mut z, mut z2) = (0.0f64, 0.0f64);
        for a in 0..3 {
            for b in 0..3 {
                for c in 0..3 {
                    let (ta, tb, tc) = (
                        g.candidate_waypoints[a],
                        g.candidate_waypoints[3 + b],
                        g.candidate_waypoints[6 + c],
                    );
                    let clash = conflict(ta, 0, tb, 1) || conflict(ta, 0, tc, 4) || conflict(tb, 1, tc, 4);
                    if clash {
                        continue;
                    }
                    let w = f64::from(logits[a] + logits[3 + b] + logits[6 + c]).exp();
                    z += w;
                    if c == 2 {
                        z2 += w;
                    }
                }
            }
        }
        let own: f64 = [(0..3, 1), (3..6, 1)]
            .into_iter()
            .map(|(range, label)| robot_cross_entropy(&logits[range], label, 1.0, None))
            .sum();
        assert!((loss - (own + z.ln() - z2.ln())).abs() < 1e-6, "{loss} against {}", own + z.ln() - z2.ln());
        // The team loss falls back for the whole component, robot 2 included.
        let fallback = team_cross_entropy(&g, &logits, &labels, 1.0, false, None);
        let alone: f64 = [(0..3, 1), (3..6, 1), (6..9, 2)]
            .into_iter()
            .map(|(range, label)| robot_cross_entropy(&logits[range], label, 1.0, None))
            .sum();
        assert!((fallback - alone).abs() < 1e-9);
        // The gradient against finite differences.
        assert_gradient(&g, &logits, &labels, true, &d);
        // Labels that keep the rule: the partial loss is the team loss, to the bit.
        let keep = [0u32, 2, 2];
        let mut d_team = Vec::new();
        let mut d_partial = Vec::new();
        let team = team_cross_entropy(&g, &logits, &keep, 1.0, false, Some(&mut d_team));
        assert_eq!(team, team_cross_entropy(&g, &logits, &keep, 1.0, true, Some(&mut d_partial)));
        assert_eq!(d_team, d_partial);
    }
}
