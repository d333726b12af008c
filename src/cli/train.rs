//! `covplan train`: behaviour cloning of a GNN on recorded demonstrations.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use covplan::gnn::{Aggregation, Architecture, Decoder, FeatureSet, GnnConfig, Loss};
use covplan::routing::{MAX_SEARCHES, RecedingHorizonExpert};
use covplan::train::{
    DaggerTeacher, Demonstration, EpochReport, TrainObserver, TrainOptions, parse_demonstrations, train,
};
use indicatif::{ProgressBar, ProgressStyle};

/// Options of `covplan train`.
#[derive(Debug, Args)]
pub(crate) struct TrainCmd {
    /// Dataset files written by `covplan record`.
    #[arg(long, required = true, num_args = 1..)]
    pub(super) data: Vec<PathBuf>,
    /// Architecture: linear or non-linear.
    #[arg(long, default_value = "non-linear", value_parser = super::parse_architecture)]
    pub(super) arch: Architecture,
    /// Receptive field (message-passing steps).
    #[arg(long, default_value_t = 19)]
    pub(super) k: usize,
    /// Epochs.
    #[arg(long, default_value_t = 100)]
    pub(super) epochs: usize,
    /// Graphs per batch.
    #[arg(long, default_value_t = 32)]
    pub(super) batch: usize,
    /// Initial learning rate (decays by 0.95 every 200 updates).
    #[arg(long, default_value_t = 1e-3)]
    pub(super) lr: f64,
    /// Seed of the weights and the batch order.
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    /// Use candle's autograd instead of the hand-written backward pass (same gradients, several times
    /// slower; kept as the reference).
    #[arg(long)]
    pub(super) autograd: bool,
    /// DAgger rounds after behaviour cloning: the policy drives on training episodes, the receding-horizon
    /// expert labels the states it visits, and training continues on the aggregate.
    #[arg(long, default_value_t = 0)]
    pub(super) dagger: usize,
    /// Epochs after each DAgger round.
    #[arg(long, default_value_t = 4)]
    pub(super) dagger_epochs: usize,
    /// Training episodes rolled out per DAgger round (0: all).
    #[arg(long, default_value_t = 200)]
    pub(super) dagger_episodes: usize,
    /// DAgger's expert sees the whole map (exploration; see `covplan record --privileged`).
    #[arg(long)]
    pub(super) privileged: bool,
    /// Lookahead H of the expert that labels DAgger states (49, an episode's moves, replans all that is
    /// left, like the open-loop expert of the demonstrations).
    #[arg(long, default_value_t = RecedingHorizonExpert::DEFAULT_LOOKAHEAD)]
    pub(super) dagger_lookahead: u32,
    /// Independent searches of the expert per DAgger label, the best plan winning (1 to 8): a stronger
    /// teacher for about that many times the labelling work.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=MAX_SEARCHES as i64))]
    pub(super) dagger_searches: u16,
    /// Samples per DAgger epoch at most (0: all): the newest round's and a seeded draw of the older
    /// ones, so that late rounds cost no more than early ones.
    #[arg(long, default_value_t = 0)]
    pub(super) dagger_cap: usize,
    /// Who labels DAgger states: expert (the receding-horizon expert) or rollout (coverage only: the
    /// current policy, each robot's move replaced by the alternative whose play-out to the episode's
    /// end collects the most, when one beats the policy's own).
    #[arg(long, value_enum, default_value_t = TeacherArg::Expert)]
    pub(super) dagger_teacher: TeacherArg,
    /// The rollout teacher's alternatives per robot: its best-scoring candidates besides the policy's.
    #[arg(long, default_value_t = 2)]
    pub(super) rollout_alternatives: usize,
    /// The rollout teacher replaces the policy's move only by one that collects at least this much more.
    #[arg(long, default_value_t = 1)]
    pub(super) rollout_margin: u32,
    /// Start from this model directory's weights (same architecture, K and latent) instead of fresh ones.
    #[arg(long)]
    pub(super) init: Option<PathBuf>,
    /// Decay of a moving average of the weights, in [0, 1) (0: none): with one, validation, DAgger's
    /// rollouts and the best model use the average of the weights over about `1 / (1 - DECAY)` updates.
    #[arg(long, default_value_t = 0.0)]
    pub(super) ema: f64,
    /// Node features: paper (the paper's four flags), distances (also each waypoint's hop distance to
    /// the nearest interest waypoint, frontier waypoint and robot), rivals (and to the second-nearest
    /// robot), territory (distances and the nearest robot's region's work), clock (territory and the
    /// mission's moves left on every node) or neighbours (territory and the work of the neighbouring
    /// regions).
    #[arg(long, default_value = "paper", value_parser = parse_features)]
    pub(super) features: FeatureSet,
    /// How the non-linear core aggregates a node's received edge states: mean (the paper's) or mean-max
    /// (the mean and the elementwise maximum side by side).
    #[arg(long, default_value = "mean", value_parser = parse_aggregation)]
    pub(super) aggregation: Aggregation,
    /// How the policy's logits become targets, in its DAgger rounds and validation and wherever the model
    /// runs: greedy (the most confident robot first) or joint (the team's most likely conflict-free
    /// targets).
    #[arg(long, default_value = "greedy", value_parser = parse_decoder)]
    pub(super) decoder: Decoder,
    /// What the updates minimise: independent (each robot's cross-entropy over its candidates, the
    /// paper's), team (the cross-entropy of the team's moves over the joint moves the move rule allows,
    /// the distribution `--decoder joint` decodes) or team-partial (team, except that where labels break
    /// the move rule the robots of the conflicting labels are scored on their own and the rest of their
    /// group jointly, the conflicting robots' moves summed out, instead of the whole group on its own).
    #[arg(long, default_value = "independent", value_parser = parse_loss)]
    pub(super) loss: Loss,
    /// Latent width (the kernel runs 4, 8, 16, 32 and 64).
    #[arg(long, default_value_t = 16)]
    pub(super) latent: usize,
    /// Layers per MLP (the paper's 3; 1 to 8). Each layer adds about a third of the kernel's time per
    /// step at 3 layers, and capacity without widening the latent.
    #[arg(long, default_value_t = 3)]
    pub(super) mlp_layers: usize,
    /// Use only the first N episodes of the data.
    #[arg(long)]
    pub(super) limit: Option<usize>,
    /// Output directory: `checkpoint/` (resumed when present) and `best/` (the model to ship).
    #[arg(long)]
    pub(super) out: PathBuf,
}

/// `--dagger-teacher`: who labels DAgger states (its settings come from the `--rollout-*` flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum TeacherArg {
    /// The receding-horizon expert.
    Expert,
    /// The current policy improved by play-outs.
    Rollout,
}

/// The one of `all` spelled `text` (by `name`), or an error listing every spelling.
fn parse_named<T: Copy>(text: &str, all: &[T], name: fn(T) -> &'static str) -> Result<T, String> {
    all.iter().copied().find(|&x| name(x) == text).ok_or_else(|| {
        let known: Vec<&str> = all.iter().map(|&x| name(x)).collect();
        format!("`{text}`: expected one of {}", known.join(", "))
    })
}

pub(super) fn parse_features(text: &str) -> Result<FeatureSet, String> {
    parse_named(text, &FeatureSet::ALL, FeatureSet::name)
}

fn parse_decoder(text: &str) -> Result<Decoder, String> {
    parse_named(text, &Decoder::ALL, Decoder::name)
}

fn parse_loss(text: &str) -> Result<Loss, String> {
    parse_named(text, &Loss::ALL, Loss::name)
}

fn parse_aggregation(text: &str) -> Result<Aggregation, String> {
    parse_named(text, &Aggregation::ALL, Aggregation::name)
}

/// Every demonstration of the dataset files `paths`, in order.
pub(super) fn read_demonstrations(paths: &[PathBuf]) -> anyhow::Result<Vec<Demonstration>> {
    let mut demos = Vec::new();
    for path in paths {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        demos.extend(parse_demonstrations(&text, &path.display().to_string())?);
    }
    Ok(demos)
}

pub(crate) fn run(cmd: TrainCmd) -> anyhow::Result<()> {
    let mut demos = read_demonstrations(&cmd.data)?;
    if let Some(limit) = cmd.limit {
        demos.truncate(limit);
    }
    let architecture = cmd.arch;
    let options = TrainOptions {
        epochs: cmd.epochs,
        batch: cmd.batch,
        lr: cmd.lr,
        seed: cmd.seed,
        autograd: cmd.autograd,
        dagger_rounds: cmd.dagger,
        dagger_epochs: cmd.dagger_epochs,
        dagger_episodes: cmd.dagger_episodes,
        privileged: cmd.privileged,
        dagger_lookahead: cmd.dagger_lookahead,
        dagger_searches: usize::from(cmd.dagger_searches),
        init: cmd.init.clone(),
        dagger_cap: cmd.dagger_cap,
        ema: cmd.ema,
        loss: cmd.loss,
        dagger_teacher: match cmd.dagger_teacher {
            TeacherArg::Rollout => {
                DaggerTeacher::Rollout { alternatives: cmd.rollout_alternatives, margin: cmd.rollout_margin }
            }
            TeacherArg::Expert => DaggerTeacher::Expert,
        },
        ..TrainOptions::paper(
            GnnConfig {
                latent: cmd.latent,
                mlp_layers: cmd.mlp_layers,
                aggregation: cmd.aggregation,
                decoder: cmd.decoder,
                ..GnnConfig::paper(architecture, cmd.k)
            }
            .with_features(cmd.features),
        )
    };
    eprintln!("training {architecture:?} K={} on {} episodes -> {}", cmd.k, demos.len(), cmd.out.display());
    let bar = ProgressBar::new(0);
    bar.set_style(ProgressStyle::with_template(
        "epoch batches [{bar:30}] {pos}/{len}, loss {msg} ({elapsed}, eta {eta})",
    )?);
    let history = train(&demos, &options, &cmd.out, &mut BarObserver { bar: &bar })?;
    bar.finish_and_clear();
    let best = history.iter().map(|r| r.val_reward).fold(f64::NEG_INFINITY, f64::max);
    eprintln!(
        "done: {} epochs, best validation reward {best:.2}; model in {}",
        history.len(),
        cmd.out.join("best").display()
    );
    Ok(())
}

/// Prints epochs and DAgger rounds above a progress bar of the epoch's batches.
struct BarObserver<'a> {
    bar: &'a ProgressBar,
}

impl TrainObserver for BarObserver<'_> {
    fn epoch(&mut self, r: &EpochReport, best: bool) {
        self.bar.suspend(|| {
            eprintln!(
                "epoch {:3}: train loss {:.4}, val loss {:.4}, val reward {:.2}{}, {:.1} s, {} updates{}",
                r.epoch,
                r.train_loss,
                r.val_loss,
                r.val_reward,
                if best { " (best)" } else { "" },
                r.seconds,
                r.steps,
                r.team_fallback.map_or(String::new(), |f| format!(
                    ", {:.1} % of the robots in shared groups past the enumeration bound or with labels \
                     that break the move rule ({:.1} % the rule)",
                    100.0 * f,
                    100.0 * r.team_rule_breaking.unwrap_or(0.0)
                ))
            )
        });
    }

    fn batch(&mut self, done: usize, total: usize, loss: f64) {
        self.bar.set_length(total as u64);
        self.bar.set_position(done as u64);
        self.bar.set_message(format!("{loss:.4}"));
    }

    fn dagger(&mut self, round: usize, episodes: usize, policy_reward: f64) {
        self.bar.suspend(|| {
            eprintln!(
                "DAgger round {round}: {episodes} episodes labelled, policy mean reward {policy_reward:.2}"
            )
        });
    }
}
