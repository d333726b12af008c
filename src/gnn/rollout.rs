//! The rollout teacher: one step of policy improvement on a GNN policy, by simulation. For every robot it
//! tries the policy's next-best candidates in place of its choice (the other robots keep theirs), plays
//! the deterministic policy to the end of the episode from each, and keeps the move that collected the
//! most. Coverage only: a coverage snapshot is the whole state (where the robots are, what still needs a
//! visit), so the rest of the episode can be played from it; an exploration snapshot does not hold the
//! map yet unseen.
//!
//! As a controller it is strong and slow: on the first 6 episodes of `arl-sub-4r` with `coverage-nl19-v2`
//! (2 alternatives, margin 1) the policy collects 90.7 and the teacher 98.7, at about 170 ms a decision
//! against the policy's 0.6 ms (a play-out per alternative and robot). So it is a DAgger teacher
//! (`covplan train --dagger-teacher rollout`), whose labels say where the student's own continuation does
//! better; `docs/results.md` (policy-ablation) has what training on them bought.

use std::sync::Arc;

use super::{Kernel, Workspace, decide};
use crate::control::{ControlError, Controller};
use crate::core::sim::resolve_moves;
use crate::core::snapshot::{Snapshot, WaypointId};
use crate::core::{Scenario, Simulator, Task};

/// A controller that improves a GNN policy's every decision by rollouts (see the module docs).
#[derive(Clone)]
pub struct RolloutTeacher {
    kernel: Kernel,
    alternatives: usize,
    margin: u32,
    horizon: u32,
    step: u32,
    workspace: Workspace,
}

impl RolloutTeacher {
    /// Improves `kernel`'s decisions, trying per robot its `alternatives` best-scoring candidates other
    /// than the one the policy takes, and taking one that collects at least `margin` (1 or more) more.
    /// The kernel runs on one thread (teachers run in parallel episodes).
    pub fn new(kernel: Kernel, alternatives: usize, margin: u32) -> Self {
        Self {
            kernel: kernel.with_threads(1),
            alternatives,
            margin: margin.max(1),
            horizon: u32::MAX,
            step: 0,
            workspace: Workspace::default(),
        }
    }

    /// The coverage reward the deterministic policy collects from `sim` to its end.
    fn play_out(&mut self, mut sim: Simulator) -> Result<u32, String> {
        while !sim.done() {
            let snapshot = sim.snapshot();
            let decision = decide(&self.kernel, &snapshot, &mut self.workspace);
            let ids: Vec<WaypointId> = decision.targets.iter().map(|&w| snapshot.id(w)).collect();
            sim.step(&ids).map_err(|e| e.to_string())?;
        }
        Ok(sim.total_reward())
    }

    /// The improved targets (dense indices) for `snapshot` with `left` moves to go.
    fn improve(&mut self, snapshot: &Snapshot, left: u32) -> Result<Vec<u32>, String> {
        let decision = decide(&self.kernel, snapshot, &mut self.workspace);
        let policy = decision.targets.clone();
        let here = snapshot.robot_waypoints();
        let interest: Vec<u32> = (0..snapshot.len() as u32).filter(|&v| snapshot.is_interest(v)).collect();
        let scenario = Scenario::new(
            "rollout".into(),
            String::new(),
            Arc::clone(snapshot.graph_arc()),
            here.to_vec(),
            interest,
            left,
        )
        .map_err(|e| e.to_string())?;
        let start = Simulator::new(&scenario, Task::Coverage).map_err(|e| e.to_string())?;
        let value = |me: &mut Self, targets: &[u32]| -> Result<u32, String> {
            let mut sim = start.clone();
            let ids: Vec<WaypointId> = targets.iter().map(|&w| snapshot.id(w)).collect();
            sim.step(&ids).map_err(|e| e.to_string())?;
            me.play_out(sim)
        };
        let base = value(self, &policy)?;
        // Per robot its best alternative and what it gains over the policy's move.
        let mut gains: Vec<(u32, usize, u32)> = Vec::new();
        for r in 0..policy.len() {
            let mut cands: Vec<(f32, u32)> = decision.candidates(r).map(|(w, logit, _)| (logit, w)).collect();
            // Stable: among equal logits the earlier candidate first, as the decoder ranks them.
            cands.sort_by(|a, b| b.0.total_cmp(&a.0));
            let tried = cands.into_iter().map(|(_, w)| w).filter(|&w| w != policy[r]).take(self.alternatives);
            let mut best: Option<(u32, u32)> = None;
            for w in tried.collect::<Vec<_>>() {
                let mut targets = policy.clone();
                targets[r] = w;
                // A move the rule would hold back is not an alternative: it is the policy's stay.
                if holds_back(here, &targets) {
                    continue;
                }
                let v = value(self, &targets)?;
                if v >= base + self.margin && best.is_none_or(|(bv, _)| v > bv) {
                    best = Some((v, w));
                }
            }
            if let Some((v, w)) = best {
                gains.push((v - base, r, w));
            }
        }
        // The largest gains first; an improvement that would clash with one already taken is dropped.
        gains.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        let Some(&(best_gain, best_r, best_w)) = gains.first() else { return Ok(policy) };
        let mut single = policy.clone();
        single[best_r] = best_w;
        let mut joint = single.clone();
        for &(_, r, w) in &gains[1..] {
            let mut trial = joint.clone();
            trial[r] = w;
            if !holds_back(here, &trial) {
                joint = trial;
            }
        }
        // Each gain was measured with the other robots on the policy's moves; together they may undo
        // each other. The joint moves are kept only when they collect at least the best single change,
        // so the teacher's move is never worth less than the policy's own, and by the policy improvement
        // theorem (a deterministic policy, exact play-outs) its episodes never collect less.
        if joint != single && value(self, &joint)? < base + best_gain {
            return Ok(single);
        }
        Ok(joint)
    }
}

/// Whether the simulator's move rule would hold any robot back from `targets`.
fn holds_back(here: &[u32], targets: &[u32]) -> bool {
    resolve_moves(here, &mut targets.to_vec()).iter().any(|&h| h)
}

impl Controller for RolloutTeacher {
    fn name(&self) -> String {
        format!("rollout-teacher({}, margin {})", self.alternatives, self.margin)
    }

    fn reset(&mut self, _seed: u64, horizon: u32) {
        self.horizon = horizon;
        self.step = 0;
    }

    fn elapsed(&mut self, moves: u32) {
        self.step = moves;
    }

    fn next_waypoints(&mut self, snapshot: &Snapshot) -> crate::control::Result<Vec<WaypointId>> {
        // Play-outs run to the episode's end, so without a horizon they would not end.
        if self.horizon == u32::MAX {
            return Err(ControlError::Internal {
                controller: self.name(),
                reason: "no episode horizon: reset the controller with the episode's moves first".into(),
            });
        }
        let left = self.horizon.saturating_sub(self.step).max(1);
        self.step += 1;
        let targets = self
            .improve(snapshot, left)
            .map_err(|reason| ControlError::Internal { controller: self.name(), reason })?;
        Ok(targets.into_iter().map(|w| snapshot.id(w)).collect())
    }
}
