//! Every decoder of outside data (`covplan::decoders`) on its committed fuzz corpus (`fuzz/corpus/`),
//! on seeds made here from the project's own writers, and on seeded random mutations of both: none may
//! panic. The corpus grows with `cargo fuzz run` (see `fuzz/README.md`); this replays it on every test run.

use std::path::PathBuf;

use covplan::core::map::{GridFrame, OccupancyGrid};
use covplan::core::{Simulator, Task};
use covplan::decoders::ALL;
use covplan::service::grpc::pb;
use prost::Message;
use rand::{Rng, SeedableRng};

mod common;

/// Seed inputs per decoder, written by the project's own writers (no shared map is copied).
fn seeds(decoder: &str) -> Vec<Vec<u8>> {
    let grid = |rows: usize, cols: usize| {
        let blocked = (0..rows * cols).map(|i| i % 7 == 0 || i / cols == 0).collect();
        OccupancyGrid::new(rows, cols, blocked, GridFrame::gym_flock(1.0)).unwrap()
    };
    let scenario = common::bench_scenarios("arl-sub-4r", 1).remove(0);
    let snapshot = pb::Snapshot::from(&Simulator::new(&scenario, Task::Coverage).unwrap().snapshot());
    let small = pb::Snapshot {
        waypoints: (1..=3)
            .map(|id| pb::Waypoint { id, x: id as f64, y: 0.0, interest: id == 3, frontier: false })
            .collect(),
        edges: vec![pb::Edge { a: 1, b: 2, length: None }, pb::Edge { a: 2, b: 3, length: None }],
        robots: vec![pb::Robot { id: 7, waypoint: 1, committed_to: None }],
        ..Default::default()
    };
    let model = |name: &str| {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models").join(name);
        let config = std::fs::read(dir.join("config.json")).unwrap();
        let mut out = (config.len() as u16).to_le_bytes().to_vec();
        out.extend(config);
        out.extend(std::fs::read(dir.join("model.safetensors")).unwrap());
        out
    };
    match decoder {
        "npy" => vec![covplan::core::map::npy::write_npy_grid(&grid(12, 9)), covplan::core::map::npy::write_npy_grid(&grid(1, 1))],
        "movingai" => {
            let rows: Vec<String> =
                (0..6).map(|r| (0..5).map(|c| if (r + c) % 4 == 0 { '@' } else { '.' }).collect()).collect();
            vec![format!("type octile\nheight 6\nwidth 5\nmap\n{}\n", rows.join("\n")).into_bytes()]
        }
        "ros_yaml" => vec![
            b"image: depot.pgm\nmode: trinary\nresolution: 0.05\norigin: [0.0, 0.0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n".to_vec(),
        ],
        "ros_image" => {
            let mut pgm = b"P5\n4 3\n255\n".to_vec();
            pgm.extend([0, 254, 254, 254, 254, 128, 254, 0, 254, 254, 254, 254]);
            vec![pgm, b"P2\n2 2\n255\n0 254\n254 254\n".to_vec()]
        }
        "scenarios" => vec![covplan::core::scenario::scenario_to_json_line(&scenario).into_bytes()],
        "snapshot_json" => {
            let body = |s: &pb::Snapshot| {
                serde_json::json!({ "snapshot": {
                    "waypoints": s.waypoints.iter().map(|w| serde_json::json!({"id": w.id, "x": w.x, "y": w.y, "interest": w.interest})).collect::<Vec<_>>(),
                    "edges": s.edges.iter().map(|e| serde_json::json!({"a": e.a.to_string(), "b": e.b})).collect::<Vec<_>>(),
                    "robots": s.robots.iter().map(|r| serde_json::json!({"id": r.id, "waypoint": r.waypoint})).collect::<Vec<_>>(),
                }, "missionId": "m-1" })
                .to_string()
                .into_bytes()
            };
            vec![body(&small), body(&snapshot)]
        }
        "snapshot_protobuf" => {
            let req = |s: &pb::Snapshot| pb::NextActionsRequest { snapshot: Some(s.clone()), model: Some("coverage-nl19".into()), mission_id: None, decide_for: Vec::new(), moves_left: None }.encode_to_vec();
            vec![req(&small), req(&snapshot)]
        }
        "config_yaml" => vec![b"addr: 127.0.0.1:8080\nworkers: 2\nmax_plan_memory: 4GiB\nmax_robots: 50\ndemo: true\nlog_format: json\n".to_vec()],
        "weights" => vec![model("coverage-linear19")],
        other => panic!("no seeds for {other}"),
    }
}

/// The committed corpus of `decoder`.
fn corpus(decoder: &str) -> Vec<Vec<u8>> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus").join(decoder);
    let Ok(entries) = std::fs::read_dir(&dir) else { return Vec::new() };
    let mut files: Vec<PathBuf> = entries.flatten().map(|e| e.path()).filter(|p| p.is_file()).collect();
    files.sort();
    files.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

#[test]
fn every_decoder_has_a_fuzz_target_and_a_committed_corpus() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    for (name, _) in ALL {
        let target = root.join("fuzz_targets").join(format!("{name}.rs"));
        let text = std::fs::read_to_string(&target).unwrap_or_else(|e| panic!("{}: {e}", target.display()));
        assert!(
            text.contains(&format!("covplan::decoders::{name}(")),
            "{} calls another decoder",
            target.display()
        );
        assert!(!corpus(name).is_empty(), "no committed corpus for {name}");
    }
}

#[test]
fn the_corpus_and_the_seeds_decode_without_panicking() {
    for (name, decode) in ALL {
        let inputs: Vec<Vec<u8>> = seeds(name).into_iter().chain(corpus(name)).collect();
        for input in &inputs {
            decode(input);
        }
    }
}

/// A random edit of `input`: flipped bytes, a cut, a duplicated run, or bytes spliced in.
fn mutate(input: &[u8], rng: &mut impl Rng) -> Vec<u8> {
    let mut out = input.to_vec();
    for _ in 0..rng.random_range(1..4) {
        let len = out.len();
        match rng.random_range(0..5) {
            0 if len > 0 => {
                let i = rng.random_range(0..len);
                out[i] ^= 1 << rng.random_range(0..8);
            }
            1 if len > 0 => out.truncate(rng.random_range(0..len)),
            2 if len > 1 => {
                let a = rng.random_range(0..len);
                let b = rng.random_range(a..len.min(a + 64) + 1).min(len);
                let run = out[a..b].to_vec();
                let at = rng.random_range(0..=out.len());
                out.splice(at..at, run);
            }
            3 => {
                let at = rng.random_range(0..=len);
                let interesting: &[&[u8]] =
                    &[b"\xff\xff\xff\xff", b"-1", b"1e308", b"NaN", b"null", b"[]", b"\x00", b"99999999999"];
                let pick = interesting[rng.random_range(0..interesting.len())];
                out.splice(at..at, pick.iter().copied());
            }
            _ if len > 0 => {
                let i = rng.random_range(0..len);
                out[i] = rng.random();
            }
            _ => out.push(rng.random()),
        }
    }
    out
}

#[test]
fn seeded_mutations_of_every_input_decode_without_panicking() {
    // A brief fuzz on every run (the long runs are `cargo fuzz`'s): 2000 mutations per decoder.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    for (name, decode) in ALL {
        let inputs: Vec<Vec<u8>> = seeds(name).into_iter().chain(corpus(name)).collect();
        for _ in 0..2000 {
            let input = &inputs[rng.random_range(0..inputs.len())];
            decode(&mutate(input, &mut rng));
        }
    }
}

/// Writes the seeds into `fuzz/corpus/` (run once by hand: `cargo test --test decoders -- --ignored`).
#[test]
#[ignore = "writes fuzz/corpus; run by hand when the seeds change"]
fn write_seed_corpus() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    for (name, _) in ALL {
        let dir = root.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        for (i, seed) in seeds(name).iter().enumerate() {
            std::fs::write(dir.join(format!("seed-{i}")), seed).unwrap();
        }
    }
}
