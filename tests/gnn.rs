//! The GNN policy: weight files (and every way they can be wrong), batching, the receptive field, and the
//! controller in a checked episode. Models here are tiny and generated from seeds.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use covplan::core::{RobotState, Simulator, Snapshot, Task, WaypointState};
use covplan::eval::{check_episode, run_episode};
use covplan::gnn::{
    Aggregation, Architecture, FeatureSet, GnnConfig, GnnController, GraphTensors, Kernel, ObsGraph,
    Workspace, load_model_dir, policy_from_tensors, random_tensors, save_model_dir,
};

mod common;

fn tiny(arch: Architecture, k: usize) -> GnnConfig {
    GnnConfig { latent: 8, ..GnnConfig::paper(arch, k) }
}

fn line_snapshot(n: u64, interest: &[u64], robots: &[u64]) -> Snapshot {
    let wps: Vec<WaypointState> = (0..n)
        .map(|id| WaypointState {
            id,
            position: [id as f64 * 5.0, 0.0],
            interest: interest.contains(&id),
            frontier: false,
        })
        .collect();
    let edges: Vec<(u64, u64)> = (1..n).map(|i| (i - 1, i)).collect();
    let robots: Vec<RobotState> =
        robots.iter().enumerate().map(|(i, &w)| RobotState::at(i as u64, w)).collect();
    Snapshot::new(&wps, &edges, &robots).unwrap()
}

fn logits(cfg: &GnnConfig, seed: u64, graphs: &[&ObsGraph]) -> Vec<f32> {
    scaled_logits(cfg, seed, 1.0, graphs)
}

/// Logits with every random weight multiplied by `gain`.
fn scaled_logits(cfg: &GnnConfig, seed: u64, gain: f64, graphs: &[&ObsGraph]) -> Vec<f32> {
    let tensors =
        random_tensors(cfg, seed).unwrap().into_iter().map(|(k, t)| (k, (t * gain).unwrap())).collect();
    let policy = policy_from_tensors(cfg, tensors, "mem").unwrap();
    policy.forward(&GraphTensors::batch(graphs, &Device::Cpu).unwrap()).unwrap().to_vec1().unwrap()
}

#[test]
fn save_load_round_trip_and_every_load_error() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(Architecture::NonLinear, 3);
    let tensors = random_tensors(&cfg, 1).unwrap();
    let model_dir = dir.path().join("m");
    save_model_dir(&model_dir, &cfg, &tensors).unwrap();
    let graph = ObsGraph::from_snapshot(&line_snapshot(8, &[6], &[1, 3]));
    let loaded = load_model_dir(&model_dir).unwrap();
    let reloaded: Vec<f32> =
        loaded.forward(&GraphTensors::batch(&[&graph], &Device::Cpu).unwrap()).unwrap().to_vec1().unwrap();
    assert_eq!(reloaded, logits(&cfg, 1, &[&graph]));

    let err = |d: &std::path::Path| load_model_dir(d).unwrap_err().to_string();
    let missing = dir.path().join("absent");
    assert!(err(&missing).contains("config.json"), "{}", err(&missing));

    // Truncated weights.
    let weights = model_dir.join("model.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &bytes[..bytes.len() / 2]).unwrap();
    let e = err(&model_dir);
    assert!(e.contains("model.safetensors") && e.contains("truncated"), "{e}");

    // A config that does not match the weights (K = 5 needs a wider output layer).
    save_model_dir(&model_dir, &cfg, &tensors).unwrap();
    std::fs::write(
        model_dir.join("config.json"),
        serde_json::to_string(&GnnConfig { k: 5, ..cfg.clone() }).unwrap(),
    )
    .unwrap();
    let e = err(&model_dir);
    assert!(e.contains("tensor `output.weight`") && e.contains("does not match"), "{e}");
    let e = covplan::gnn::load_kernel_dir(&model_dir).unwrap_err().to_string();
    assert!(e.contains("tensor `output.weight`") && e.contains("does not match"), "kernel loader: {e}");

    // A tensor of the wrong shape, a missing tensor, an extra tensor.
    let mut wrong: HashMap<String, Tensor> = tensors.clone();
    wrong.insert(
        "core.edge.0.weight".into(),
        Tensor::zeros((8, 5), candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let e = policy_from_tensors(&cfg, wrong, "w.safetensors").unwrap_err().to_string();
    assert!(e.starts_with("w.safetensors: tensor `core.edge.0.weight`: shape [8, 5]"), "{e}");
    let mut short = tensors.clone();
    short.remove("decoder.edge.2.bias");
    let e = policy_from_tensors(&cfg, short, "w.safetensors").unwrap_err().to_string();
    assert!(e.contains("`decoder.edge.2.bias`: missing"), "{e}");
    let mut extra = tensors.clone();
    extra.insert("value.head".into(), Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu).unwrap());
    let e = policy_from_tensors(&cfg, extra, "w.safetensors").unwrap_err().to_string();
    assert!(e.contains("`value.head`: not part of the configured model"), "{e}");
    // A linear model's weights under a non-linear config: the core is missing.
    let linear = random_tensors(&tiny(Architecture::Linear, 3), 1).unwrap();
    let e = policy_from_tensors(&cfg, linear, "w.safetensors").unwrap_err().to_string();
    assert!(e.contains("core.edge.0.weight") && e.contains("missing"), "{e}");

    // A config that is not valid JSON for the schema.
    std::fs::write(model_dir.join("config.json"), "{\"architecture\": \"deep\", \"k\": 3}").unwrap();
    let e = err(&model_dir);
    assert!(e.contains("config.json") && e.contains("unknown variant"), "{e}");
}

#[test]
fn a_batch_gives_the_same_logits_as_its_graphs() {
    for arch in [Architecture::Linear, Architecture::NonLinear] {
        let cfg = tiny(arch, 4);
        let a = ObsGraph::from_snapshot(&line_snapshot(7, &[5], &[0]));
        let b = ObsGraph::from_snapshot(&line_snapshot(9, &[2, 8], &[4, 6]));
        let mut separate = logits(&cfg, 3, &[&a]);
        separate.extend(logits(&cfg, 3, &[&b]));
        let together = logits(&cfg, 3, &[&a, &b]);
        assert_eq!(separate.len(), together.len());
        for (x, y) in separate.iter().zip(&together) {
            assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs()), "{arch:?}: {x} vs {y}");
        }
    }
}

#[test]
fn logits_see_exactly_k_hops() {
    // A robot at 0 on a line. After K steps its candidate edges can depend on features up to K hops from its
    // waypoint: a flag further away must never change a logit, whatever the weights. Whether a flag K hops
    // away visibly changes them depends on the weights: at the usual init the signal shrinks about a hundred
    // times per hop and rounds away in f32, and a ReLU can gate a path off. So the weights are scaled up and
    // the change must show for some of a few seeds.
    let with_flag = |cfg: &GnnConfig, seed: u64, at: &[u64]| {
        scaled_logits(cfg, seed, 3.0, &[&ObsGraph::from_snapshot(&line_snapshot(12, at, &[0]))])
    };
    for arch in [Architecture::Linear, Architecture::NonLinear] {
        let k = 3;
        let cfg = GnnConfig::paper(arch, k);
        let mut reached = false;
        for seed in 0..6 {
            let base = with_flag(&cfg, seed, &[]);
            for far in [k as u64 + 1, k as u64 + 2, 9] {
                assert_eq!(
                    base,
                    with_flag(&cfg, seed, &[far]),
                    "{arch:?}, seed {seed}: a flag {far} hops away counted"
                );
            }
            reached |= base != with_flag(&cfg, seed, &[k as u64]);
        }
        assert!(reached, "{arch:?}: no seed let a flag {k} hops away change the logits");
    }
}

#[test]
fn gnn_controller_runs_checked_episodes_deterministically() {
    let scenario = common::bench_scenarios("arl-sub-4r", 1).remove(0);
    let cfg = tiny(Architecture::NonLinear, 3);
    let make =
        || GnnController::from_tensors("tiny".into(), &cfg, &random_tensors(&cfg, 9).unwrap()).unwrap();
    for task in [Task::Coverage, Task::exploration()] {
        let a = run_episode(&scenario, task, &mut make(), 0).unwrap();
        let b = run_episode(&scenario, task, &mut make(), 0).unwrap();
        assert_eq!(a.trajectory, b.trajectory);
        assert_eq!(check_episode(&scenario, task, &a.trajectory).unwrap().reward, a.simulated_reward);
    }
    // Every chosen waypoint is one of the robot's candidates.
    let snapshot = Simulator::new(&scenario, Task::Coverage).unwrap().snapshot();
    let moves = covplan::control::Controller::next_waypoints(&mut make(), &snapshot).unwrap();
    for (r, m) in moves.iter().enumerate() {
        let dense = snapshot.index_of(*m).unwrap();
        assert!(snapshot.candidates(r).any(|c| c == dense));
    }
}

/// A `w` x `h` grid, jittered, with edges missing in a pattern set by `seed`.
fn jittered_grid(w: u32, h: u32, seed: u32) -> covplan::core::graph::WaypointGraph {
    let positions = (0..w * h)
        .map(|i| [f64::from(i % w) * 5.0 + f64::from(i % 3) * 0.3, f64::from(i / w) * 4.0])
        .collect();
    let mut edges = Vec::new();
    for i in 0..w * h {
        if i % w + 1 < w && !(i * 7 + seed).is_multiple_of(5) {
            edges.push((i, i + 1));
        }
        if i + w < w * h && !(i * 3 + seed).is_multiple_of(7) {
            edges.push((i, i + w));
        }
    }
    covplan::core::graph::WaypointGraph::new(positions, &edges).unwrap()
}

#[test]
fn the_kernel_matches_the_candle_model() {
    use covplan::core::sim::{EpisodeOptions, generate_scenario};
    let mut ws = Workspace::default();
    let (mean, max, att) = (Aggregation::Mean, Aggregation::MeanMax, Aggregation::MeanMaxAttention);
    for (arch, k, latent, aggregation) in [
        (Architecture::NonLinear, 19, 16, mean),
        (Architecture::Linear, 19, 16, mean),
        (Architecture::NonLinear, 4, 8, mean),
        (Architecture::NonLinear, 19, 16, max),
        (Architecture::NonLinear, 4, 8, max),
        (Architecture::NonLinear, 19, 16, att),
        (Architecture::NonLinear, 4, 8, att),
    ] {
        let cfg = GnnConfig { latent, aggregation, ..GnnConfig::paper(arch, k) };
        for seed in 0..4u64 {
            // A jittered grid with missing edges, several robots, random interest and frontier flags.
            let graph = jittered_grid(9 + seed as u32, 7, seed as u32);
            let options = EpisodeOptions { robots: 3, ..EpisodeOptions::default() };
            let scenario = generate_scenario(&graph, &options, seed, "k".into(), "kernel".into()).unwrap();
            for task in [Task::Coverage, Task::Exploration { sensing_radius: 12.0 }] {
                let snapshot = Simulator::new(&scenario, task).unwrap().snapshot();
                let obs = ObsGraph::from_snapshot(&snapshot);
                let tensors = random_tensors(&cfg, seed).unwrap();
                let kernel = Kernel::from_tensors(&cfg, &tensors).unwrap();
                let reference = logits(&cfg, seed, &[&obs]);
                let fast = kernel.logits(&obs, &mut ws).to_vec();
                assert_eq!(fast.len(), reference.len());
                for (a, b) in fast.iter().zip(&reference) {
                    let rel = (a - b).abs() / b.abs().max(1e-3);
                    assert!(
                        rel <= 1e-4,
                        "{arch:?} {aggregation:?} K={k} seed {seed}: kernel {a} vs candle {b}"
                    );
                }
            }
        }
    }
}

#[test]
fn the_kernel_gives_the_same_logits_on_two_threads() {
    use covplan::core::sim::{EpisodeOptions, generate_scenario};
    use covplan::gnn::{Kernel, Workspace};
    // Large enough that the steps are split across threads, and with enough candidate edges (80 robots,
    // up to 5 each) that the taps are split too.
    let graph = common::grid_graph(40, 40, |_, _| false);
    let options = EpisodeOptions { robots: 80, nearby_starts: false, ..EpisodeOptions::default() };
    let scenario = generate_scenario(&graph, &options, 4, "t".into(), "threads".into()).unwrap();
    let obs = ObsGraph::from_snapshot(&Simulator::new(&scenario, Task::Coverage).unwrap().snapshot());
    let mean_max =
        GnnConfig { aggregation: Aggregation::MeanMax, ..GnnConfig::paper(Architecture::NonLinear, 6) };
    let attention = GnnConfig { aggregation: Aggregation::MeanMaxAttention, ..mean_max.clone() };
    for cfg in [
        GnnConfig::paper(Architecture::NonLinear, 6),
        GnnConfig::paper(Architecture::Linear, 6),
        mean_max,
        attention,
    ] {
        let arch = cfg.architecture;
        let tensors = random_tensors(&cfg, 2).unwrap();
        let one = Kernel::from_tensors(&cfg, &tensors).unwrap();
        let two = one.clone().with_threads(2);
        let mut ws = Workspace::default();
        let a = one.logits(&obs, &mut ws).to_vec();
        let b = two.logits(&obs, &mut ws).to_vec();
        assert_eq!(a, b, "{arch:?}");
        let reference = logits(&cfg, 2, &[&obs]);
        for (x, y) in a.iter().zip(&reference) {
            assert!((x - y).abs() / y.abs().max(1e-3) <= 1e-4, "{arch:?}: {x} vs {y}");
        }
    }
}

#[test]
fn hand_written_gradients_match_candle_autograd() {
    // Random weights scaled up: at the initialiser's own scale the core's gradients vanish to f32 noise
    // (1e-7 to 1e-11 of the decoder's), where no tolerance could tell a wrong one from a right one.
    const GAIN: f64 = 2.0;
    use candle_core::Var;
    use candle_nn::{VarBuilder, VarMap};
    use covplan::gnn::GnnPolicy;
    use covplan::gnn::grad::loss_and_grads;
    use covplan::train::Sample;
    use covplan::train::bc::batch_loss;
    // Two line graphs and two real ARL sub-maps (K-hop cones cut at K = 3, whole at K = 19).
    let mut snaps = vec![line_snapshot(9, &[3, 7], &[1, 5]), line_snapshot(6, &[0, 4], &[2])];
    for scenario in common::bench_scenarios("arl-sub-4r", 2) {
        snaps.push(Simulator::new(&scenario, Task::Coverage).unwrap().snapshot());
    }
    let samples_with = |features: FeatureSet| -> Vec<Sample> {
        snaps
            .iter()
            .map(|s| {
                let graph = ObsGraph::with_features(s, features);
                let labels = (0..graph.n_robots)
                    .map(|r| ((r + 1) as u32) % (graph.candidate_offsets[r + 1] - graph.candidate_offsets[r]))
                    .collect();
                Sample { graph, labels }
            })
            .collect()
    };
    let (paper, distances) = (FeatureSet::Paper, FeatureSet::Distances);
    let (mean, max, att) = (Aggregation::Mean, Aggregation::MeanMax, Aggregation::MeanMaxAttention);
    for (arch, latent, k, features, aggregation, layers) in [
        (Architecture::NonLinear, 8, 3, paper, mean, 3),
        (Architecture::Linear, 8, 3, paper, mean, 3),
        (Architecture::NonLinear, 16, 19, paper, mean, 3),
        (Architecture::Linear, 16, 19, paper, mean, 3),
        (Architecture::NonLinear, 8, 3, distances, mean, 3),
        (Architecture::Linear, 16, 19, distances, mean, 3),
        (Architecture::NonLinear, 8, 3, paper, max, 3),
        (Architecture::NonLinear, 16, 6, distances, max, 3),
        (Architecture::NonLinear, 8, 3, distances, max, 4),
        (Architecture::Linear, 8, 3, paper, mean, 2),
        (Architecture::NonLinear, 8, 3, paper, att, 3),
        (Architecture::NonLinear, 16, 6, distances, att, 3),
    ] {
        let samples = samples_with(features);
        let cfg = GnnConfig { latent, aggregation, mlp_layers: layers, ..GnnConfig::paper(arch, k) }
            .with_features(features);
        let tensors: HashMap<String, Tensor> =
            random_tensors(&cfg, 11).unwrap().into_iter().map(|(k, t)| (k, (t * GAIN).unwrap())).collect();
        let varmap = VarMap::new();
        let mut vars = HashMap::new();
        for (name, t) in &tensors {
            let var = Var::from_tensor(t).unwrap();
            vars.insert(name.clone(), var.clone());
            varmap.data().lock().unwrap().insert(name.clone(), var);
        }
        let policy =
            GnnPolicy::new(&cfg, VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &Device::Cpu))
                .unwrap();
        let refs: Vec<&Sample> = samples.iter().collect();
        let loss = batch_loss(&policy, &refs, &Device::Cpu).unwrap();
        let candle_grads = loss.backward().unwrap();
        let flat = flat_of(&tensors);
        let batch: Vec<(&ObsGraph, &[u32])> =
            samples.iter().map(|s| (&s.graph, s.labels.as_slice())).collect();
        let (my_loss, my_grads) = loss_and_grads(&cfg, &flat, &batch).unwrap();
        let candle_loss = loss.to_scalar::<f32>().unwrap();
        assert!(
            (my_loss - candle_loss).abs() <= 1e-5 * (1.0 + candle_loss.abs()),
            "{arch:?}: loss {my_loss} vs {candle_loss}"
        );
        let reference_of = |var: &Var| -> Vec<f32> {
            candle_grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        };
        let largest = |values: &[f32]| values.iter().fold(0f32, |m, v| m.max(v.abs()));
        let scale = vars.values().map(|var| largest(&reference_of(var))).fold(0f32, f32::max);
        for (name, var) in &vars {
            let reference = reference_of(var);
            assert_eq!(my_grads[name].len(), reference.len(), "{name}");
            for (i, (a, b)) in my_grads[name].iter().zip(&reference).enumerate() {
                // Relative 1e-3, with a floor for entries near zero: 1e-4 of the tensor's largest
                // gradient, and no less than 1e-5 of the largest of all (where a tensor's gradients
                // vanish at random weights, as deep in the core, they are f32 noise). Per tensor because
                // the core's gradients are orders of magnitude below the decoder's, so one floor for all
                // would let a wrong core gradient pass. The output bias's true gradient is exactly 0
                // (probabilities sum to one per robot), so both sides are f32 rounding of a sum over every
                // candidate: an absolute 1e-6 there. So is the decoder's last bias in the non-linear model,
                // whose last layer has no ReLU: it reaches every logit of a robot alike.
                let last_decoder_bias = format!("decoder.edge.{}.bias", cfg.mlp_layers - 1);
                let exact_zero =
                    name == "output.bias" || (arch == Architecture::NonLinear && *name == last_decoder_bias);
                let floor = if exact_zero { 1e-6 } else { (1e-4 * largest(&reference)).max(1e-5 * scale) };
                let tol = 1e-3 * b.abs() + floor;
                assert!(
                    (a - b).abs() <= tol,
                    "{arch:?} {aggregation:?} K={k} layers={layers} {name}[{i}]: hand {a} vs candle {b}"
                );
            }
        }
    }
}

/// `tensors` as flat vectors by name, as the hand-written backward pass takes them.
fn flat_of(tensors: &HashMap<String, Tensor>) -> HashMap<String, Vec<f32>> {
    tensors.iter().map(|(k, t)| (k.clone(), t.flatten_all().unwrap().to_vec1().unwrap())).collect()
}

/// Seeded random weights of `cfg`, flat.
fn flat_random(cfg: &GnnConfig, seed: u64) -> HashMap<String, Vec<f32>> {
    flat_of(&random_tensors(cfg, seed).unwrap())
}

#[test]
fn weighted_gradients_scale_each_graphs_cross_entropy_by_its_weight() {
    use covplan::gnn::grad::{loss_and_grads, weighted_loss_and_grads};
    let snaps =
        [line_snapshot(9, &[3, 7], &[1, 5]), line_snapshot(6, &[0, 4], &[2]), line_snapshot(7, &[1], &[4])];
    let graphs: Vec<ObsGraph> = snaps.iter().map(ObsGraph::from_snapshot).collect();
    let labels: Vec<Vec<u32>> = graphs.iter().map(|g| vec![1; g.n_robots]).collect();
    let batch: Vec<(&ObsGraph, &[u32])> =
        graphs.iter().zip(&labels).map(|(g, l)| (g, l.as_slice())).collect();
    let cfg = GnnConfig { latent: 8, ..GnnConfig::paper(Architecture::NonLinear, 3) };
    let flat = flat_random(&cfg, 5);
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-5 * (1.0 + b.abs());
    let (loss, grads) = loss_and_grads(&cfg, &flat, &batch).unwrap();
    // Every weight 2 (or -1): twice (minus) the plain loss and gradients.
    for w in [2.0f32, -1.0] {
        let (wl, wg) = weighted_loss_and_grads(&cfg, &flat, &batch, &[w; 3]).unwrap();
        assert!(close(wl, w * loss), "{wl} vs {w} x {loss}");
        for (name, g) in &grads {
            assert!(wg[name].iter().zip(g).all(|(a, b)| close(*a, w * b)), "{name}");
        }
    }
    // Weight on the first graph only: its own loss and gradients, over the batch's robot count.
    let (l0, g0) = loss_and_grads(&cfg, &flat, &batch[..1]).unwrap();
    let share = graphs[0].n_robots as f32 / graphs.iter().map(|g| g.n_robots).sum::<usize>() as f32;
    let (wl, wg) = weighted_loss_and_grads(&cfg, &flat, &batch, &[1.0, 0.0, 0.0]).unwrap();
    assert!(close(wl, share * l0), "{wl} vs {share} x {l0}");
    for (name, g) in &g0 {
        assert!(wg[name].iter().zip(g).all(|(a, b)| close(*a, share * b)), "{name}");
    }
    let err = weighted_loss_and_grads(&cfg, &flat, &batch, &[1.0]).unwrap_err().to_string();
    assert!(err.contains("1 weights for 3 graphs"), "{err}");
}

#[test]
fn the_team_loss_gradients_match_finite_differences_of_its_weights() {
    use covplan::gnn::Loss;
    use covplan::gnn::grad::{objective_loss_and_grads, weighted_loss_and_grads};
    // Robots at 2 and 4 both see waypoint 3, so the team loss couples them; both stay (a legal joint move).
    let shared = ObsGraph::from_snapshot(&line_snapshot(9, &[0, 8], &[2, 4]));
    let apart = ObsGraph::from_snapshot(&line_snapshot(9, &[3, 7], &[1, 5]));
    let cfg = GnnConfig { latent: 8, ..GnnConfig::paper(Architecture::NonLinear, 3) };
    let flat = flat_random(&cfg, 7);
    let labels = [0u32, 0];
    let team = |params: &HashMap<String, Vec<f32>>, g: &ObsGraph| {
        objective_loss_and_grads(&cfg, params, &[(g, &labels[..])], &[1.0], Loss::Team).unwrap()
    };
    // Robots that share no waypoint: the two losses are one.
    let (tl, tg) = team(&flat, &apart);
    let (il, ig) = weighted_loss_and_grads(&cfg, &flat, &[(&apart, &labels[..])], &[1.0]).unwrap();
    assert!((tl - il).abs() < 1e-6, "{tl} vs {il}");
    assert!(tg.iter().all(|(name, g)| g == &ig[name]), "the gradients differ");
    // Coupled robots: the losses differ, and the team loss's gradients are its own loss's slopes.
    let (loss, grads) = team(&flat, &shared);
    let (independent, _) = weighted_loss_and_grads(&cfg, &flat, &[(&shared, &labels[..])], &[1.0]).unwrap();
    assert!((loss - independent).abs() > 1e-4, "the team loss ignored the shared waypoint");
    for name in ["output.weight", "decoder.edge.0.weight"] {
        let Some(values) = flat.get(name) else { panic!("no weight {name}") };
        for i in (0..values.len()).step_by(values.len().div_ceil(6)) {
            let shifted = |delta: f32| {
                let mut p = flat.clone();
                p.get_mut(name).unwrap()[i] += delta;
                f64::from(team(&p, &shared).0)
            };
            let numeric = (shifted(1e-2) - shifted(-1e-2)) / 2e-2;
            let analytic = f64::from(grads[name][i]);
            assert!(
                (numeric - analytic).abs() <= 2e-3 + 2e-2 * analytic.abs(),
                "{name}[{i}]: {numeric} vs {analytic}"
            );
        }
    }
}

#[test]
fn shipped_models_load_and_match_their_manifests() {
    use covplan::core::TaskKind;
    use covplan::gnn::{SHIPPED_MODELS, ShippedModel};
    use sha2::{Digest, Sha256};
    assert_eq!(ShippedModel::default_for(TaskKind::Coverage).name, "coverage-nl24-v6");
    assert_eq!(ShippedModel::default_for(TaskKind::Exploration).name, "exploration-nl24-v5");
    for m in SHIPPED_MODELS {
        let kernel = m.kernel().unwrap();
        let manifest: serde_json::Value = serde_json::from_str(m.manifest).unwrap();
        let sha: String = Sha256::digest(m.weights()).iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(manifest["sha256"]["model.safetensors"], sha.as_str(), "{}", m.name);
        assert_eq!(manifest["task"], m.task.name(), "{}", m.name);
        assert_eq!(manifest["k"], kernel.config().k, "{}", m.name);
        assert!(manifest["training"]["seconds"].as_f64().unwrap() > 0.0, "{}", m.name);
        assert!(!manifest["evaluation"].as_array().unwrap().is_empty(), "{}", m.name);
    }
}

/// The observation graph cut to the model's reach gives the same logits, to the bit, as the whole graph:
/// on random lattices with holes, for receptive fields 1 to 4, both architectures and both feature sets,
/// and for the shipped models.
#[test]
fn the_graph_near_the_robots_scores_as_the_whole_graph() {
    let mut next = common::xorshift(99);
    let mut kernels: Vec<Kernel> = covplan::gnn::SHIPPED_MODELS.iter().map(|m| m.kernel().unwrap()).collect();
    for (i, arch) in [Architecture::NonLinear, Architecture::Linear].into_iter().enumerate() {
        for k in 1..=4 {
            for features in FeatureSet::ALL {
                let cfg = tiny(arch, k).with_features(features);
                let seed = 10 * i as u64 + k as u64;
                kernels.push(Kernel::from_tensors(&cfg, &random_tensors(&cfg, seed).unwrap()).unwrap());
            }
        }
    }
    let mut cut_smaller = 0;
    for case in 0..15 {
        let side = 8 + (next() % 20);
        let mut wps = Vec::new();
        let mut edges = Vec::new();
        for id in 0..side * side {
            wps.push(WaypointState {
                id,
                position: [(id % side) as f64 * 5.0, (id / side) as f64 * 5.0],
                interest: next().is_multiple_of(2),
                frontier: next().is_multiple_of(7),
            });
            if id % side + 1 < side && !next().is_multiple_of(6) {
                edges.push((id, id + 1));
            }
            if id + side < side * side && !next().is_multiple_of(6) {
                edges.push((id, id + side));
            }
        }
        let mut robots: Vec<u64> = (0..1 + next() % 6).map(|_| next() % (side * side)).collect();
        robots.sort_unstable();
        robots.dedup();
        let robots: Vec<RobotState> =
            robots.iter().enumerate().map(|(i, &w)| RobotState::at(i as u64, w)).collect();
        let snapshot = Snapshot::new(&wps, &edges, &robots).unwrap();
        for kernel in &kernels {
            let features = kernel.config().features;
            let whole = ObsGraph::with_features(&snapshot, features);
            let near = ObsGraph::near_robots(&snapshot, kernel.config().k, features);
            assert_eq!(near.candidate_waypoints, whole.candidate_waypoints);
            assert_eq!(near.candidate_offsets, whole.candidate_offsets);
            let mut ws = Workspace::default();
            let a = kernel.logits(&whole, &mut ws).to_vec();
            let b = kernel.logits(&near, &mut ws).to_vec();
            assert_eq!(a, b, "case {case}, k {}", kernel.config().k);
            cut_smaller += usize::from(near.n_nodes < whole.n_nodes);
        }
    }
    assert!(cut_smaller > 100, "the cut graphs were rarely smaller: {cut_smaller}");
}

/// The `distances` features on a line: `1 / (1 + hops)` to the nearest interest waypoint, frontier
/// waypoint and robot, 0 beyond the cap, the same in the graph cut to a model's reach (whose search
/// stops short of the far end); robots carry 0 there.
#[test]
fn distance_features_are_capped_hop_distances() {
    let n = 80u64;
    let wps: Vec<WaypointState> = (0..n)
        .map(|id| WaypointState {
            id,
            position: [id as f64 * 3.0, 0.0],
            interest: id == 10 || id == 70,
            frontier: id == 79,
        })
        .collect();
    let edges: Vec<(u64, u64)> = (0..n - 1).map(|i| (i, i + 1)).collect();
    let snapshot = Snapshot::new(&wps, &edges, &[RobotState::at(0, 2)]).unwrap();
    let width = FeatureSet::Distances.node_width();
    let cap = covplan::gnn::features::DISTANCE_CAP as u64;
    let expect = |v: u64| -> [f32; 3] {
        let f = |d: u64| if d <= cap { 1.0 / (1.0 + d as f32) } else { 0.0 };
        [
            f((10i64 - v as i64).unsigned_abs().min((70i64 - v as i64).unsigned_abs())),
            f(79 - v),
            f((v as i64 - 2).unsigned_abs()),
        ]
    };
    let whole = ObsGraph::with_features(&snapshot, FeatureSet::Distances);
    assert_eq!(whole.node_width, width);
    assert_eq!(&whole.node_features[..width], &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    for v in 0..n {
        let row = &whole.node_features[(1 + v as usize) * width..(2 + v as usize) * width];
        assert_eq!(&row[4..], &expect(v), "waypoint {v}");
    }
    let near = ObsGraph::near_robots(&snapshot, 3, FeatureSet::Distances);
    // Waypoints 0..=6 (4 hops of the robot at 2, plus the robot's own cone bound).
    assert_eq!(near.n_nodes, 1 + 7);
    for v in 0..7u64 {
        let row = &near.node_features[(1 + v as usize) * width..(2 + v as usize) * width];
        assert_eq!(&row[4..], &expect(v), "cut graph, waypoint {v}");
    }
    assert_eq!(ObsGraph::from_snapshot(&snapshot).node_width, 4);
}

/// The rollout teacher improves each decision of its policy against the policy's own play-out, so by the
/// policy improvement theorem its episodes never collect less than the policy's; with a poor policy (random
/// weights) they collect more.
#[test]
fn the_rollout_teacher_never_collects_less_than_its_policy() {
    use covplan::core::sim::{EpisodeOptions, generate_scenario};
    use covplan::gnn::RolloutTeacher;
    let cfg = tiny(Architecture::NonLinear, 3);
    let kernel = Kernel::from_tensors(&cfg, &random_tensors(&cfg, 5).unwrap()).unwrap();
    let options = EpisodeOptions { robots: 3, horizon: 12, ..EpisodeOptions::default() };
    let (mut policy_total, mut teacher_total) = (0, 0);
    for seed in 0..4u64 {
        let graph = jittered_grid(7, 5, seed as u32);
        let scenario = generate_scenario(&graph, &options, seed, "r".into(), "rollout".into()).unwrap();
        let mut policy = GnnController::new("policy".into(), kernel.clone());
        let plain = run_episode(&scenario, Task::Coverage, &mut policy, 0).unwrap();
        let mut teacher = RolloutTeacher::new(kernel.clone(), 2, 1);
        if seed == 0 {
            // Its play-outs run to the episode's end: without a horizon it refuses to decide.
            let snapshot = Simulator::new(&scenario, Task::Coverage).unwrap().snapshot();
            let err = covplan::control::Controller::next_waypoints(&mut teacher, &snapshot).unwrap_err();
            assert!(err.to_string().contains("no episode horizon"), "{err}");
        }
        let improved = run_episode(&scenario, Task::Coverage, &mut teacher, 0).unwrap();
        assert_eq!(
            check_episode(&scenario, Task::Coverage, &improved.trajectory).unwrap().reward,
            improved.simulated_reward
        );
        assert_eq!(improved.held_back, 0, "seed {seed}: the teacher asked for a move the rule holds back");
        assert!(
            improved.simulated_reward >= plain.simulated_reward,
            "seed {seed}: teacher {} < policy {}",
            improved.simulated_reward,
            plain.simulated_reward
        );
        policy_total += plain.simulated_reward;
        teacher_total += improved.simulated_reward;
    }
    assert!(teacher_total > policy_total, "teacher {teacher_total}, policy {policy_total}");
}

/// An ensemble scores a candidate by the mean over its members of the candidate's log-probability, each
/// member on its own observation graph; a model ensembled with itself decides as it does alone; the
/// registry reads `A+B` as an ensemble and names a member it cannot load.
#[test]
fn an_ensemble_scores_by_its_members_mean_log_probability() {
    use covplan::gnn::{decide_ensemble_for, decide_for};
    let scenario = common::bench_scenarios("arl-sub-4r", 1).remove(0);
    let make = |arch, k, features, seed| {
        let cfg = tiny(arch, k).with_features(features);
        Kernel::from_tensors(&cfg, &random_tensors(&cfg, seed).unwrap()).unwrap()
    };
    let a = make(Architecture::NonLinear, 3, FeatureSet::Territory, 4);
    let b = make(Architecture::Linear, 2, FeatureSet::Distances, 5);
    let snapshot = Simulator::new(&scenario, Task::Coverage).unwrap().snapshot();
    let all = vec![true; snapshot.num_robots()];
    let mut ws = Workspace::default();
    let log_softmax = |kernel: &Kernel, ws: &mut Workspace| {
        let g = ObsGraph::near_robots(&snapshot, kernel.config().k, kernel.config().features);
        let logits = kernel.logits(&g, ws).to_vec();
        let mut out = Vec::new();
        for r in 0..g.n_robots {
            let group = &logits[g.candidate_offsets[r] as usize..g.candidate_offsets[r + 1] as usize];
            let log_sum = group.iter().map(|v| f64::from(*v).exp()).sum::<f64>().ln();
            out.push(group.iter().map(|v| f64::from(*v) - log_sum).collect::<Vec<f64>>());
        }
        out
    };
    let (la, lb) = (log_softmax(&a, &mut ws), log_softmax(&b, &mut ws));
    let both = decide_ensemble_for(&[a.clone(), b.clone()], &snapshot, &all, &mut ws);
    let mut differs = false;
    for r in 0..snapshot.num_robots() {
        let got: Vec<(u32, f32, f32)> = both.candidates(r).collect();
        assert_eq!(got.len(), la[r].len());
        for (c, &(_, score, p)) in got.iter().enumerate() {
            let want = (la[r][c] + lb[r][c]) / 2.0;
            assert!((f64::from(score) - want).abs() < 1e-4, "robot {r} candidate {c}: {score} vs {want}");
            differs |= (la[r][c] - lb[r][c]).abs() > 1e-3;
            assert!((0.0..=1.0).contains(&p));
        }
        let total: f32 = got.iter().map(|c| c.2).sum();
        assert!((total - 1.0).abs() < 1e-4, "robot {r}: probabilities sum to {total}");
    }
    assert!(differs, "the two members scored alike, so the mean was not tested");
    // With itself: the same decision and probabilities as alone (its scores are log-probabilities).
    let alone = decide_for(&a, &snapshot, &all, &mut ws);
    let twice = decide_ensemble_for(&[a.clone(), a.clone()], &snapshot, &all, &mut ws);
    assert_eq!(alone.targets, twice.targets);
    for r in 0..snapshot.num_robots() {
        for ((w1, _, p1), (w2, _, p2)) in alone.candidates(r).zip(twice.candidates(r)) {
            assert_eq!(w1, w2);
            assert!((p1 - p2).abs() < 1e-5, "robot {r}: {p1} vs {p2}");
        }
    }
    // An ensemble controller runs checked episodes, deterministically.
    let run = || {
        let mut c = GnnController::ensemble("pair".into(), vec![a.clone(), b.clone()]);
        run_episode(&scenario, Task::Coverage, &mut c, 0).unwrap()
    };
    let (x, y) = (run(), run());
    assert_eq!(x.trajectory, y.trajectory);
    assert_eq!(check_episode(&scenario, Task::Coverage, &x.trajectory).unwrap().reward, x.simulated_reward);
    // The registry's spelling.
    assert_eq!(covplan::registry::load_ensemble("coverage-nl19-v5+coverage-nl19-v4").unwrap().len(), 2);
    assert_eq!(covplan::registry::load_ensemble("coverage-nl19-v5").unwrap().len(), 1);
    let e = covplan::registry::load_ensemble("coverage-nl19-v5+no-such-model").unwrap_err();
    assert!(e.contains("--model no-such-model"), "{e}");
}
