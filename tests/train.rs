//! Imitation learning end to end on small data: recording, the dataset format, behaviour cloning,
//! checkpoints and resuming, and the best model as a loadable model directory.

use covplan::core::sim::{EpisodeOptions, generate_scenario};
use covplan::core::{Scenario, Task};
use covplan::gnn::{Architecture, Decoder, FeatureSet, GnnConfig, Loss, load_model_dir};
use covplan::routing::{OpenLoopExpert, SolverOptions};
mod common;
use common::grid_graph;
use covplan::train::bc::read_train_state;
use covplan::train::{
    ExpertView, TrainOptions, demonstration_to_json_line, parse_demonstrations, record_episode, samples_of,
    train,
};

fn grid_scenarios(count: u64) -> Vec<Scenario> {
    let graph = grid_graph(6, 5, |_, _| false);
    let options = EpisodeOptions { robots: 2, horizon: 8, ..EpisodeOptions::default() };
    (0..count)
        .map(|s| generate_scenario(&graph, &options, s, format!("g{s}"), "grid".into()).unwrap())
        .collect()
}

fn demos(count: u64) -> Vec<covplan::train::Demonstration> {
    let mut expert =
        OpenLoopExpert::new(SolverOptions { max_iterations: Some(200), ..SolverOptions::default() });
    grid_scenarios(count)
        .iter()
        .map(|s| record_episode(s, Task::Coverage, &mut expert, ExpertView::Observed, None, 1).unwrap())
        .collect()
}

#[test]
fn demonstrations_round_trip_and_replay() {
    let recorded = demos(3);
    let text: String = recorded.iter().map(|d| demonstration_to_json_line(d) + "\n").collect();
    let parsed = parse_demonstrations(&text, "d.jsonl").unwrap();
    assert_eq!(parsed, recorded);
    for demo in &parsed {
        let samples = samples_of(demo, FeatureSet::Paper).unwrap();
        assert_eq!(samples.len(), demo.targets.len());
        // The distance features change what a node carries, not the candidates or the labels.
        let wide = samples_of(demo, FeatureSet::Distances).unwrap();
        for (a, b) in samples.iter().zip(&wide) {
            assert_eq!((a.graph.node_width, b.graph.node_width), (4, 7));
            assert_eq!((&a.labels, &a.graph.candidate_waypoints), (&b.labels, &b.graph.candidate_waypoints));
        }
        for s in &samples {
            for (r, &label) in s.labels.iter().enumerate() {
                assert!(label < s.graph.candidate_offsets[r + 1] - s.graph.candidate_offsets[r]);
            }
        }
        assert!(demo.reward > 0);
    }
    let err =
        parse_demonstrations(&format!("{text}{{\"scenario\": 1}}\n"), "d.jsonl").unwrap_err().to_string();
    assert!(err.starts_with("d.jsonl: line 4"), "{err}");
}

#[test]
fn behaviour_cloning_learns_checkpoints_and_resumes() {
    let data = demos(12);
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_nl2();
    let options = TrainOptions {
        epochs: 4,
        batch: 8,
        lr: 1e-2,
        val_fraction: 0.25,
        ..TrainOptions::paper(cfg.clone())
    };
    let history = train(&data, &options, dir.path(), &mut ()).unwrap();
    assert_eq!(history.len(), 4);
    assert!(history[3].train_loss < history[0].train_loss, "{history:?}");
    let best = load_model_dir(&dir.path().join("best")).unwrap();
    assert_eq!(best.config(), &cfg);

    // Asking for more epochs resumes after the fourth.
    let more = TrainOptions { epochs: 5, ..options.clone() };
    let resumed = train(&data, &more, dir.path(), &mut ()).unwrap();
    assert_eq!(resumed.len(), 5);
    assert_eq!(resumed[..4].iter().map(|r| r.epoch).collect::<Vec<_>>(), vec![1, 2, 3, 4]);
    assert_eq!(resumed[0].train_loss, history[0].train_loss);
    // The state records the options of the run as a whole, for the manifest.
    assert_eq!(read_train_state(dir.path()).unwrap().options.epochs, 5);

    // The same seed from scratch gives the same first epoch.
    let again_dir = tempfile::tempdir().unwrap();
    let again =
        train(&data, &TrainOptions { epochs: 1, ..options.clone() }, again_dir.path(), &mut ()).unwrap();
    assert_eq!(again[0].train_loss, history[0].train_loss);

    // Candle's autograd trains the same way from the same start.
    let hand_dir = tempfile::tempdir().unwrap();
    let hand = TrainOptions { epochs: 2, autograd: true, ..options.clone() };
    let hand_history = train(&data, &hand, hand_dir.path(), &mut ()).unwrap();
    assert!(hand_history[1].train_loss < hand_history[0].train_loss, "{hand_history:?}");
    assert!((hand_history[0].train_loss - history[0].train_loss).abs() < 1e-3 * history[0].train_loss);

    // A checkpoint of another model is refused.
    let other = TrainOptions { config: GnnConfig { k: 3, ..cfg }, ..options };
    let err = train(&data, &other, dir.path(), &mut ()).unwrap_err().to_string();
    assert!(err.contains("another model config"), "{err}");
}

/// The non-linear K = 2 model of latent 8 the DAgger tests train.
fn tiny_nl2() -> GnnConfig {
    GnnConfig { latent: 8, ..GnnConfig::paper(Architecture::NonLinear, 2) }
}

/// Options of one DAgger round on 4 of `demos(6)`'s episodes, no behaviour cloning first, a third held out.
fn one_dagger_round(cfg: GnnConfig) -> TrainOptions {
    TrainOptions {
        epochs: 0,
        batch: 4,
        val_fraction: 0.34,
        dagger_rounds: 1,
        dagger_epochs: 1,
        dagger_episodes: 4,
        ..TrainOptions::paper(cfg)
    }
}

#[test]
fn dagger_rounds_label_the_policys_states_and_resume() {
    let data = demos(6);
    let options = TrainOptions { epochs: 1, dagger_episodes: 2, ..one_dagger_round(tiny_nl2()) };
    let dir = tempfile::tempdir().unwrap();
    let history = train(&data, &options, dir.path(), &mut ()).unwrap();
    assert_eq!(history.len(), 2);
    let path = dir.path().join("dagger-1.jsonl");
    let text = std::fs::read_to_string(&path).unwrap();
    let rollouts = parse_demonstrations(&text, "dagger").unwrap();
    assert_eq!(rollouts.len(), 2);
    for demo in &rollouts {
        // The policy drove; the labels are the expert's, one per executed step, and replay into samples.
        let executed = demo.executed.as_ref().expect("executed moves");
        assert_eq!(executed.len(), demo.targets.len());
        assert_eq!(samples_of(demo, FeatureSet::Paper).unwrap().len(), demo.targets.len());
    }
    // Nothing is left to do: a second call resumes past both phases and returns the same history.
    let again = train(&data, &options, dir.path(), &mut ()).unwrap();
    assert_eq!(again.len(), 2);
    assert_eq!(again[1].train_loss, history[1].train_loss);
}

/// Options of a short run on `demos(8)`: 2 epochs of batches of 4, a quarter held out.
fn two_small_epochs(cfg: GnnConfig) -> TrainOptions {
    TrainOptions { epochs: 2, batch: 4, lr: 1e-2, val_fraction: 0.25, ..TrainOptions::paper(cfg) }
}

/// The tensors of a safetensors file, flattened, by name.
fn weights(path: &std::path::Path) -> std::collections::BTreeMap<String, Vec<f32>> {
    candle_core::safetensors::load(path, &candle_core::Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(name, t)| (name, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

/// With `ema` the policy is the moving average of the weights: the optimiser's steps are the same as
/// without one, the best model is the average (not the raw weights), a resumed run reads the average
/// back, and a decay outside [0, 1) is refused.
#[test]
fn a_moving_average_of_the_weights_is_the_policy_and_resumes() {
    let data = demos(8);
    let options = TrainOptions { ema: 0.9, ..two_small_epochs(tiny_nl2()) };
    let whole = tempfile::tempdir().unwrap();
    let history = train(&data, &options, whole.path(), &mut ()).unwrap();
    let checkpoint = |dir: &tempfile::TempDir, file: &str| weights(&dir.path().join("checkpoint").join(file));
    // A resume goes on from the checkpoint's average: one that cannot be read fails the run, naming it.
    let halves = tempfile::tempdir().unwrap();
    let first = train(&data, &TrainOptions { epochs: 1, ..options.clone() }, halves.path(), &mut ()).unwrap();
    assert_eq!(first[0].val_reward, history[0].val_reward);
    let average_file = halves.path().join("checkpoint/average.safetensors");
    std::fs::write(&average_file, b"not weights").unwrap();
    let err = train(&data, &options, halves.path(), &mut ()).unwrap_err().to_string();
    assert!(err.contains("average.safetensors") && err.contains("average"), "{err}");

    let raw = tempfile::tempdir().unwrap();
    let raw_history =
        train(&data, &TrainOptions { ema: 0.0, ..options.clone() }, raw.path(), &mut ()).unwrap();
    // Behaviour cloning's steps do not read the average: the raw weights and losses are the same.
    assert_eq!(
        raw_history.iter().map(|r| r.train_loss).collect::<Vec<_>>(),
        history.iter().map(|r| r.train_loss).collect::<Vec<_>>()
    );
    assert_eq!(checkpoint(&raw, "model.safetensors"), checkpoint(&whole, "model.safetensors"));
    assert!(!raw.path().join("checkpoint/average.safetensors").exists());
    let average = checkpoint(&whole, "average.safetensors");
    assert_ne!(average, checkpoint(&whole, "model.safetensors"));
    let best_epoch = history
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.val_reward.total_cmp(&b.1.val_reward).then(b.0.cmp(&a.0)))
        .unwrap()
        .0;
    if best_epoch + 1 == history.len() {
        assert_eq!(weights(&whole.path().join("best/model.safetensors")), average);
    }

    for decay in [1.0, -0.1, f64::NAN] {
        let dir = tempfile::tempdir().unwrap();
        let err = train(&data, &TrainOptions { ema: decay, ..options.clone() }, dir.path(), &mut ())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("ema: "), "{err}");
    }
}

/// The team loss trains with the hand-written gradients and every epoch says what share of the robots in
/// shared groups were in groups it scored robot by robot, and how many of those for rule-breaking labels;
/// the per-robot loss has no such share, and candle's autograd, which has no team loss, is refused.
#[test]
fn the_team_loss_trains_and_reports_its_fall_back() {
    let data = demos(12);
    let cfg = GnnConfig { decoder: Decoder::Joint, ..tiny_nl2() };
    let options = TrainOptions {
        epochs: 4,
        batch: 8,
        lr: 1e-2,
        val_fraction: 0.25,
        loss: Loss::Team,
        ..TrainOptions::paper(cfg.clone())
    };
    let history = train(&data, &options, tempfile::tempdir().unwrap().path(), &mut ()).unwrap();
    assert!(history[3].train_loss < history[0].train_loss, "{history:?}");
    for report in &history {
        let share = report.team_fallback.expect("the team loss reports its fall-back");
        assert!((0.0..=1.0).contains(&share), "{report:?}");
        let rule = report.team_rule_breaking.expect("and the part of it from rule-breaking labels");
        assert!((0.0..=share).contains(&rule), "{report:?}");
    }
    let plain = TrainOptions { epochs: 1, loss: Loss::Independent, ..options.clone() };
    let history = train(&data, &plain, tempfile::tempdir().unwrap().path(), &mut ()).unwrap();
    assert_eq!(history[0].team_fallback, None);
    assert_eq!(history[0].team_rule_breaking, None);
    let autograd = TrainOptions { autograd: true, ..options };
    let err = train(&data, &autograd, tempfile::tempdir().unwrap().path(), &mut ()).unwrap_err().to_string();
    assert!(err.contains("drop --autograd"), "{err}");
}

/// A model with the distance features trains, saves its feature set in `config.json` and drives episodes
/// (the controller observes with the model's feature set); a paper-feature model cannot warm-start it.
#[test]
fn a_distance_feature_model_trains_and_drives() {
    let data = demos(8);
    let cfg = GnnConfig { latent: 8, ..GnnConfig::paper(Architecture::NonLinear, 2) }
        .with_features(FeatureSet::Distances);
    let options = two_small_epochs(cfg.clone());
    let dir = tempfile::tempdir().unwrap();
    let history = train(&data, &options, dir.path(), &mut ()).unwrap();
    assert!(history[1].train_loss < history[0].train_loss, "{history:?}");
    assert!(history.iter().all(|r| r.val_reward > 0.0), "{history:?}");
    let text = std::fs::read_to_string(dir.path().join("best/config.json")).unwrap();
    assert_eq!(serde_json::from_str::<serde_json::Value>(&text).unwrap()["features"], "distances", "{text}");
    assert_eq!(load_model_dir(&dir.path().join("best")).unwrap().config(), &cfg);

    let paper = TrainOptions { config: cfg.clone().with_features(FeatureSet::Paper), ..options.clone() };
    let paper_dir = tempfile::tempdir().unwrap();
    train(&data, &TrainOptions { epochs: 1, ..paper.clone() }, paper_dir.path(), &mut ()).unwrap();
    let warm = TrainOptions { init: Some(paper_dir.path().join("best")), ..options };
    let err = train(&data, &warm, tempfile::tempdir().unwrap().path(), &mut ()).unwrap_err().to_string();
    assert!(err.starts_with("init: "), "{err}");
}

#[test]
fn a_run_can_start_from_a_model_directory_of_its_config_only() {
    let data = demos(8);
    let cfg = tiny_nl2();
    let options = two_small_epochs(cfg.clone());
    let first = tempfile::tempdir().unwrap();
    let history = train(&data, &options, first.path(), &mut ()).unwrap();
    let start = first.path().join("best");
    let weights = std::fs::read(start.join("model.safetensors")).unwrap();

    // With a learning rate of zero the warm-started run keeps the weights it started from, to the byte,
    // and its first epoch's loss is the starting model's, not a fresh model's.
    let warm = tempfile::tempdir().unwrap();
    let still = TrainOptions { epochs: 1, lr: 0.0, init: Some(start.clone()), ..options.clone() };
    let warm_history = train(&data, &still, warm.path(), &mut ()).unwrap();
    assert_eq!(std::fs::read(warm.path().join("best/model.safetensors")).unwrap(), weights);
    let fresh = tempfile::tempdir().unwrap();
    let fresh_history =
        train(&data, &TrainOptions { init: None, ..still.clone() }, fresh.path(), &mut ()).unwrap();
    assert_ne!(warm_history[0].val_loss, fresh_history[0].val_loss);
    assert!(history.iter().any(|r| r.val_loss == warm_history[0].val_loss), "{history:?} {warm_history:?}");

    // A model of another shape is refused, naming it.
    let other = TrainOptions { config: GnnConfig { k: 3, ..cfg }, init: Some(start), ..options };
    let err = train(&data, &other, tempfile::tempdir().unwrap().path(), &mut ()).unwrap_err().to_string();
    assert!(err.starts_with("init: ") && err.contains("best"), "{err}");
}

#[test]
fn the_dagger_lookahead_is_the_labelling_experts() {
    // On 8-move episodes a lookahead of one move labels differently from one of the whole episode.
    let cfg = tiny_nl2();
    let labels = |lookahead: u32| {
        dagger_labels(&TrainOptions { dagger_lookahead: lookahead, ..one_dagger_round(cfg.clone()) })
    };
    assert_eq!(labels(8), labels(8));
    assert_ne!(labels(1), labels(8));
    // Older training states, written before the option existed, read as the paper's 19.
    let old = options_of_an_old_state(&cfg);
    assert_eq!((old.dagger_lookahead, old.init), (19, None));
}

/// The expert's labels of the one DAgger round of `options` on `demos(6)` (no behaviour cloning first: the
/// round runs before any checkpoint was written).
fn dagger_labels(options: &TrainOptions) -> Vec<Vec<Vec<u64>>> {
    let dir = tempfile::tempdir().unwrap();
    train(&demos(6), options, dir.path(), &mut ()).unwrap();
    let text = std::fs::read_to_string(dir.path().join("dagger-1.jsonl")).unwrap();
    parse_demonstrations(&text, "dagger").unwrap().into_iter().map(|d| d.targets).collect()
}

/// A training state written before the DAgger options existed.
fn options_of_an_old_state(cfg: &GnnConfig) -> TrainOptions {
    serde_json::from_value(serde_json::json!({
        "config": cfg, "epochs": 1, "batch": 4, "lr": 0.001, "decay": 0.95, "decay_steps": 200, "seed": 0,
        "val_fraction": 0.1
    }))
    .unwrap()
}

#[test]
fn the_dagger_searches_are_the_labelling_experts() {
    let cfg = tiny_nl2();
    let labels = |searches: usize| {
        dagger_labels(&TrainOptions { dagger_searches: searches, ..one_dagger_round(cfg.clone()) })
    };
    // Deterministic for a number of searches, and the number reaches the expert.
    assert_eq!(labels(4), labels(4));
    assert_ne!(labels(1), labels(4));
    for searches in [0, 9] {
        let options = TrainOptions { dagger_searches: searches, ..one_dagger_round(cfg.clone()) };
        let dir = tempfile::tempdir().unwrap();
        let err = train(&demos(6), &options, dir.path(), &mut ()).unwrap_err().to_string();
        assert!(err.contains("dagger_searches") && err.contains(&searches.to_string()), "{err}");
        assert!(!dir.path().join("dagger-1.jsonl").exists());
    }
    // Older training states, written before the option existed, read as one search.
    assert_eq!(options_of_an_old_state(&cfg).dagger_searches, 1);
}

/// The rollout teacher labels DAgger states with the policy's own moves where no alternative's play-out
/// collects more, and with the better alternative where one does; it plays coverage only.
#[test]
fn the_rollout_teacher_labels_dagger_rounds_in_coverage_only() {
    use covplan::train::DaggerTeacher;
    let data = demos(6);
    let options = TrainOptions {
        dagger_teacher: DaggerTeacher::Rollout { alternatives: 2, margin: 1 },
        ..one_dagger_round(tiny_nl2())
    };
    let dir = tempfile::tempdir().unwrap();
    train(&data, &options, dir.path(), &mut ()).unwrap();
    let text = std::fs::read_to_string(dir.path().join("dagger-1.jsonl")).unwrap();
    let rounds = parse_demonstrations(&text, "dagger").unwrap();
    assert_eq!(rounds.len(), 4);
    // Random weights drive poorly, so somewhere an alternative collects more than the policy's move.
    let (mut same, mut changed) = (0, 0);
    for demo in &rounds {
        let executed = demo.executed.as_ref().expect("executed moves");
        for (label, moved) in demo.targets.iter().zip(executed) {
            for (l, m) in label.iter().zip(moved) {
                if l == m { same += 1 } else { changed += 1 }
            }
        }
    }
    assert!(same > 0 && changed > 0, "{same} labels kept the policy's move, {changed} changed it");
    // The teacher and its setting are part of the run's state.
    assert_eq!(read_train_state(dir.path()).unwrap().options.dagger_teacher, options.dagger_teacher);
    let exploration: Vec<_> = data
        .iter()
        .cloned()
        .map(|d| covplan::train::Demonstration { task: Task::exploration(), ..d })
        .collect();
    let err = train(&exploration, &options, tempfile::tempdir().unwrap().path(), &mut ()).unwrap_err();
    assert!(err.to_string().contains("coverage only"), "{err}");
    for (alternatives, margin) in [(0, 1), (2, 0)] {
        let none = TrainOptions {
            dagger_teacher: DaggerTeacher::Rollout { alternatives, margin },
            ..options.clone()
        };
        let err = train(&data, &none, tempfile::tempdir().unwrap().path(), &mut ()).unwrap_err();
        assert!(err.to_string().contains("at least 1 alternative and a margin of at least 1"), "{err}");
    }
}

#[test]
fn a_privileged_expert_labels_exploration_from_the_explorers_view() {
    let mut expert =
        OpenLoopExpert::new(SolverOptions { max_iterations: Some(200), ..SolverOptions::default() });
    let task = Task::Exploration { sensing_radius: 6.0 };
    for s in grid_scenarios(3) {
        let demo = record_episode(&s, task, &mut expert, ExpertView::Privileged, None, 1).unwrap();
        // Every label is a candidate of the explorer's own snapshot.
        assert_eq!(samples_of(&demo, FeatureSet::Paper).unwrap().len(), demo.targets.len());
        let observed = record_episode(&s, task, &mut expert, ExpertView::Observed, None, 1).unwrap();
        assert!(demo.reward >= observed.reward, "{} < {}", demo.reward, observed.reward);
    }
}

#[test]
fn a_dagger_cap_bounds_the_samples_of_each_dagger_epoch() {
    let data = demos(8);
    let cfg = tiny_nl2();
    let options = TrainOptions {
        epochs: 1,
        batch: 4,
        val_fraction: 0.25,
        dagger_rounds: 2,
        dagger_epochs: 1,
        dagger_episodes: 3,
        ..TrainOptions::paper(cfg)
    };
    let updates = |cap: usize| {
        let dir = tempfile::tempdir().unwrap();
        let history =
            train(&data, &TrainOptions { dagger_cap: cap, ..options.clone() }, dir.path(), &mut ()).unwrap();
        history.windows(2).map(|w| w[1].steps - w[0].steps).collect::<Vec<_>>()
    };
    // Uncapped, each DAgger epoch runs over the whole growing aggregate; under a cap of 10 samples each
    // takes ceil(10 / 4) updates.
    let uncapped = updates(0);
    assert!(uncapped[0] > 3 && uncapped[1] > uncapped[0], "{uncapped:?}");
    assert_eq!(updates(10), vec![3, 3]);
    // A cap above the aggregate changes nothing.
    assert_eq!(updates(1000), updates(0));
}

#[test]
fn fine_tuning_is_seeded_resumable_and_keeps_the_best_model() {
    use covplan::eval::evaluate;
    use covplan::gnn::{GnnController, load_kernel_dir};
    use covplan::train::reinforce::read_finetune_state;
    use covplan::train::{FinetuneOptions, Method, finetune};
    let data = demos(6);
    let cfg = tiny_nl2();
    let bc = tempfile::tempdir().unwrap();
    train(
        &data,
        &TrainOptions { epochs: 2, batch: 4, val_fraction: 0.34, ..TrainOptions::paper(cfg) },
        bc.path(),
        &mut (),
    )
    .unwrap();
    let init = bc.path().join("best");
    let scenarios = grid_scenarios(10);
    let (train_set, val) = scenarios.split_at(6);
    let options = FinetuneOptions {
        iterations: 2,
        scenarios_per_iteration: 3,
        group: 3,
        lr: 1e-2,
        batch: 8,
        method: Method::Reinforce,
        ..FinetuneOptions::new(init.clone())
    };
    let run = |options: &FinetuneOptions, dir: &std::path::Path| {
        finetune(train_set, &[], val, Task::Coverage, options, dir, &mut ()).unwrap()
    };
    let dir = tempfile::tempdir().unwrap();
    let history = run(&options, dir.path());
    assert_eq!(history.iter().map(|r| r.iteration).collect::<Vec<_>>(), vec![1, 2]);
    // The init model's validation reward is its evaluation on the validation scenarios.
    let state = read_finetune_state(dir.path()).unwrap();
    let mut init_policy = GnnController::new("init".into(), load_kernel_dir(&init).unwrap());
    let init_reward = evaluate(val, Task::Coverage, &mut init_policy, options.seed, |_, _| {}).unwrap().mean;
    assert_eq!(state.init_val_reward, init_reward);
    // best/ holds the model of the best validation reward, the init model's when nothing beat it.
    let best_reward = history.iter().map(|r| r.val_reward).fold(init_reward, f64::max);
    assert_eq!(state.best_val_reward, best_reward);
    let mut best = GnnController::new("best".into(), load_kernel_dir(&dir.path().join("best")).unwrap());
    assert_eq!(evaluate(val, Task::Coverage, &mut best, options.seed, |_, _| {}).unwrap().mean, best_reward);
    // The updates moved the weights.
    let weights = |d: &std::path::Path| std::fs::read(d.join("checkpoint/model.safetensors")).unwrap();
    assert_ne!(weights(dir.path()), std::fs::read(init.join("model.safetensors")).unwrap());

    // The same seed gives the same run; asking for more iterations resumes after the second.
    let again = tempfile::tempdir().unwrap();
    let same = run(&options, again.path());
    assert_eq!(weights(again.path()), weights(dir.path()));
    assert_eq!(
        same.iter().map(|r| r.rollout_reward).collect::<Vec<_>>(),
        history.iter().map(|r| r.rollout_reward).collect::<Vec<_>>()
    );
    let more = run(&FinetuneOptions { iterations: 3, ..options.clone() }, dir.path());
    assert_eq!(more.len(), 3);
    assert_eq!(more[1].val_reward, history[1].val_reward);
    // Self-imitation runs too, from the same start.
    let imitation = FinetuneOptions { method: Method::SelfImitation, ..options.clone() };
    assert_eq!(run(&imitation, tempfile::tempdir().unwrap().path()).len(), 2);

    // Bad options are refused, naming the option.
    let bad = FinetuneOptions { group: 1, ..options.clone() };
    let err =
        finetune(train_set, &[], val, Task::Coverage, &bad, tempfile::tempdir().unwrap().path(), &mut ())
            .unwrap_err()
            .to_string();
    assert!(err.starts_with("group must be at least 2"), "{err}");
    // A run directory of another init model is refused.
    let copy = bc.path().join("copy");
    std::fs::create_dir_all(&copy).unwrap();
    for file in ["config.json", "model.safetensors"] {
        std::fs::copy(init.join(file), copy.join(file)).unwrap();
    }
    let other = FinetuneOptions { init: copy, ..options };
    let err =
        finetune(train_set, &[], val, Task::Coverage, &other, dir.path(), &mut ()).unwrap_err().to_string();
    assert!(err.contains("another init model"), "{err}");
}
