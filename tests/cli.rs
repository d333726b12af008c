//! The `covplan` binary end to end: map figures on the real maps, evaluation figures on the benchmark
//! scenarios, and a clear error (never a panic) for every kind of malformed map and scenario file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use covplan::core::map::npy::write_npy_grid;
use covplan::core::map::{GridFrame, OccupancyGrid};
use serde_json::Value;

fn shared() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared");
    assert!(
        dir.join("maps").is_dir(),
        "these tests read ../shared (maps and bench scenarios) beside the checkout"
    );
    dir
}

fn covplan(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_covplan")).args(args).output().expect("run covplan")
}

fn json_of(args: &[&str]) -> Value {
    let out = covplan(args);
    assert!(out.status.success(), "covplan {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("one JSON object on stdout")
}

/// Runs covplan expecting a clean failure, and returns its stderr.
fn failure(args: &[&str]) -> String {
    let out = covplan(args);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(
        out.status.code(),
        Some(1),
        "expected a clean error exit for {args:?}, got {:?}: {stderr}",
        out.status
    );
    assert!(!stderr.contains("panicked"), "covplan panicked: {stderr}");
    stderr
}

fn path_str(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

#[test]
fn arl_map_reproduces_the_papers_graphs() {
    let npy = shared().join("maps/arl/grid_slice10.npy");
    let d2 = json_of(&["map", "--source", path_str(&npy), "--perimeter", "2", "--json"]);
    assert_eq!((d2["waypoints"].as_u64(), d2["diameter"].as_u64()), (Some(1266), Some(140)));
    assert_eq!(d2["edges"].as_u64(), Some(1776));
    assert_eq!(d2["components"].as_u64(), Some(1));
    let d12 = json_of(&["map", "--source", path_str(&npy), "--perimeter", "12", "--json"]);
    assert_eq!((d12["waypoints"].as_u64(), d12["diameter"].as_u64()), (Some(5659), Some(205)));
    assert_eq!(d12["diameter_upper"], d12["diameter"], "exact");
    // Capped at one search past the double sweep, the bounds still hold the exact 205.
    let capped = json_of(&[
        "map",
        "--source",
        path_str(&npy),
        "--perimeter",
        "12",
        "--json",
        "--diameter-searches",
        "5",
    ]);
    let (lower, upper) = (capped["diameter"].as_u64().unwrap(), capped["diameter_upper"].as_u64().unwrap());
    assert!(lower <= 205 && 205 <= upper, "{capped}");
}

#[test]
fn arl_map_positions_match_the_benchmark_scenarios_exactly() {
    use covplan::core::map::GridOptions;
    use covplan::core::map::npy::parse_npy_grid;
    use covplan::core::scenario::parse_scenarios;
    let bytes = std::fs::read(shared().join("maps/arl/grid_slice10.npy")).unwrap();
    let grid = parse_npy_grid(&bytes, "grid_slice10.npy", GridFrame::gym_flock(5.0)).unwrap();
    for (perimeter, set) in [(2.0, "arl-full-10r"), (12.0, "arl-explorefull-100r")] {
        let text = std::fs::read_to_string(shared().join(format!("bench/scenarios/{set}.jsonl"))).unwrap();
        let first = text.lines().next().unwrap();
        let scenario = parse_scenarios(first, set).unwrap().remove(0);
        let built =
            grid.to_graph(&GridOptions { perimeter: Some(perimeter), largest_component: true }).unwrap();
        assert_eq!(built.graph.len(), scenario.graph().len());
        for (a, b) in built.graph.positions().iter().zip(scenario.graph().positions()) {
            assert!((a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6, "{a:?} vs {b:?}");
        }
        assert!(built.graph.edges().eq(scenario.graph().edges()), "edge lists differ for {set}");
    }
}

#[test]
fn other_sources_build_connected_graphs() {
    let paris = shared().join("maps/movingai/Paris_1_256.map");
    let err = failure(&["map", "--source", path_str(&paris), "--json"]);
    assert!(err.contains("Paris_1_256.map: line 5: row 0 has 256 cells, header says width 257"), "{err}");
    let d = json_of(&[
        "map",
        "--source",
        path_str(&paris),
        "--width-from-rows",
        "--downsample",
        "2",
        "--perimeter",
        "2",
        "--json",
    ]);
    assert!(d["waypoints"].as_u64().unwrap() > 1000, "{d}");
    assert_eq!(d["components"].as_u64(), Some(1));
    let city = json_of(&["map", "--json"]);
    assert_eq!(city["source"].as_str(), Some("city(seed=0)"));
    assert!((900..=1800).contains(&city["waypoints"].as_u64().unwrap()), "{city}");
    assert!(city["diameter"].as_u64().unwrap() > 60, "{city}");
    let scenario_map = shared().join("bench/scenarios/arl-sub-4r.jsonl");
    let s = json_of(&["map", "--source", path_str(&scenario_map), "--scenario-index", "3", "--json"]);
    assert!(s["waypoints"].as_u64().unwrap() >= 200, "{s}");
}

/// Writes a 20x10 ROS map_server map, `site.yaml` and its `site.pgm`, into `dir`: a wall of black pixels
/// in the middle, white elsewhere; returns the YAML's path.
fn small_ros_map(dir: &Path) -> PathBuf {
    let (w, h) = (20usize, 10usize);
    let mut pgm = format!("P5\n{w} {h}\n255\n").into_bytes();
    for r in 0..h {
        for c in 0..w {
            pgm.push(if (8..12).contains(&c) && (2..8).contains(&r) { 0 } else { 254 });
        }
    }
    std::fs::write(dir.join("site.pgm"), &pgm).unwrap();
    let yaml = "image: site.pgm\nresolution: 0.5\norigin: [-5.0, -2.5, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";
    std::fs::write(dir.join("site.yaml"), yaml).unwrap();
    dir.join("site.yaml")
}

#[test]
fn ros_map_server_maps_load() {
    let dir = tempfile::tempdir().unwrap();
    let yaml_path = small_ros_map(dir.path());
    let d = json_of(&["map", "--source", path_str(&yaml_path), "--perimeter", "2", "--json"]);
    assert_eq!(d["components"].as_u64(), Some(1));
    assert!(d["waypoints"].as_u64().unwrap() > 20, "{d}");
    assert_eq!(d["median_edge_length"].as_f64(), Some(0.5));
    let bbox = &d["bounding_box"];
    assert!(bbox[0][0].as_f64().unwrap() >= -5.0 && bbox[1][1].as_f64().unwrap() <= 2.5, "{d}");
    // A lattice 1 m apart (every second cell) with 0.5 m of clearance: fewer waypoints, edges 1 m long.
    let all = json_of(&["map", "--source", path_str(&yaml_path), "--json"]);
    let lattice =
        json_of(&["map", "--source", path_str(&yaml_path), "--lattice", "1", "--clearance", "0.5", "--json"]);
    let n = lattice["waypoints"].as_u64().unwrap();
    assert!(n > 10 && n * 3 < all["waypoints"].as_u64().unwrap(), "{lattice} vs {all}");
    assert_eq!(lattice["median_edge_length"].as_f64(), Some(1.0));
    let err = failure(&["map", "--source", path_str(&yaml_path), "--lattice", "1", "--perimeter", "2"]);
    assert!(err.contains("--lattice") && err.contains("--perimeter"), "{err}");
    let err = failure(&["map", "--source", path_str(&yaml_path), "--lattice", "0.1"]);
    assert!(err.contains("at least the cell size"), "{err}");
}

#[test]
fn greedy_figures_on_the_benchmark_set() {
    let set = shared().join("bench/scenarios/arl-sub-4r.jsonl");
    let greedy =
        json_of(&["eval", "--controller", "greedy", "--scenarios", path_str(&set), "--json", "--quiet"]);
    assert_eq!(greedy["episodes"].as_u64(), Some(100));
    assert_eq!(greedy["per_episode"].as_array().map(Vec::len), Some(100));
    let mean = greedy["mean"].as_f64().unwrap();
    // Reference figure 70.72 under gym-flock's collision rule.
    assert!((mean - 70.72).abs() <= 3.0, "greedy mean {mean}");
    let claim = json_of(&[
        "eval",
        "--controller",
        "greedy-claim",
        "--scenarios",
        path_str(&set),
        "--json",
        "--quiet",
    ]);
    let mean = claim["mean"].as_f64().unwrap();
    assert!((mean - 74.6).abs() <= 3.0, "greedy-claim mean {mean}");
    for key in ["controller", "task", "std", "sem"] {
        assert!(claim.get(key).is_some(), "missing {key}");
    }
}

#[test]
fn eval_generates_episodes_writes_csv_and_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("out.csv");
    let args = [
        "eval",
        "--controller",
        "random",
        "--task",
        "exploration",
        "--episodes",
        "5",
        "--seed",
        "3",
        "--json",
        "--quiet",
    ];
    let a = json_of(&args);
    let b = json_of(&args);
    assert_eq!(a, b);
    let mut with_csv = args.to_vec();
    with_csv.extend(["--out", path_str(&csv)]);
    json_of(&with_csv);
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 6, "{text}");
    assert!(text.starts_with("name,reward,steps"), "{text}");
    assert_eq!(a["task"].as_str(), Some("exploration"));
}

#[test]
fn eval_in_continuous_time() {
    // The ARL map's edges are all 5 m: at 5 m/s and one decision a second an edge takes one tick, so 49 s
    // of continuous time are the lock-step 49 moves.
    let npy = shared().join("maps/arl/grid_slice10.npy");
    let common = ["eval", "--source", path_str(&npy), "--perimeter", "2", "--robots", "6", "--episodes", "2"];
    let lock_step = json_of(&[&common[..], &["--controller", "gnn", "--json", "--quiet"]].concat());
    let continuous = [
        &common[..],
        &["--controller", "gnn", "--time", "continuous", "--speed", "5", "--decision-hz", "1"],
        &["--duration", "49", "--json", "--quiet"],
    ]
    .concat();
    assert_eq!(json_of(&continuous)["per_episode"], lock_step["per_episode"]);
    // Slower robots visit fewer waypoints in the same time.
    let slow = [
        &common[..],
        &["--controller", "gnn", "--time", "continuous", "--speed", "1", "--decision-hz", "1"],
        &["--duration", "49", "--json", "--quiet"],
    ]
    .concat();
    let slow = json_of(&slow);
    assert!(slow["mean"].as_f64() < lock_step["mean"].as_f64(), "{slow} {lock_step}");
    let err = failure(&[&common[..], &["--speed", "2"]].concat());
    assert!(err.contains("--speed applies to --time continuous only"), "{err}");
    let err = failure(&[&common[..], &["--time", "continuous", "--decision-hz", "0"]].concat());
    assert!(err.contains("decision_hz") && err.contains("positive"), "{err}");
}

#[test]
fn scenarios_round_trip_through_the_file_format() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("gen.jsonl");
    let out =
        covplan(&["scenarios", "--episodes", "4", "--robots", "6", "--seed", "11", "--out", path_str(&file)]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let from_file = json_of(&["eval", "--scenarios", path_str(&file), "--json", "--quiet"]);
    let generated =
        json_of(&["eval", "--episodes", "4", "--robots", "6", "--seed", "11", "--json", "--quiet"]);
    assert_eq!(from_file["per_episode"], generated["per_episode"]);
}

/// Writes `content` to `name` in `dir` and returns its path as a string.
fn write(dir: &Path, name: &str, content: &[u8]) -> String {
    let p = dir.join(name);
    std::fs::write(&p, content).unwrap();
    p.to_str().unwrap().to_string()
}

#[test]
fn malformed_map_files_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let map = |path: &str| failure(&["map", "--source", path, "--json"]);

    let bad_magic = write(d, "bad.npy", b"not numpy at all");
    assert!(map(&bad_magic).contains("bad.npy: header"));

    let grid = OccupancyGrid::new(3, 4, vec![false; 12], GridFrame::gym_flock(5.0)).unwrap();
    let mut truncated = write_npy_grid(&grid);
    truncated.truncate(truncated.len() - 3);
    let p = write(d, "short.npy", &truncated);
    let e = map(&p);
    assert!(e.contains("short.npy: data") && e.contains("truncated"), "{e}");

    let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), }";
    let mut f8 = b"\x93NUMPY\x01\x00".to_vec();
    f8.extend_from_slice(&(header.len() as u16 + 1).to_le_bytes());
    f8.extend_from_slice(header.as_bytes());
    f8.push(b'\n');
    f8.extend(std::iter::repeat_n(0u8, 32));
    let p = write(d, "float.npy", &f8);
    let e = map(&p);
    assert!(e.contains("float.npy: header.descr") && e.contains("bool or uint8"), "{e}");

    let header = "{'descr': '|b1', 'fortran_order': False, 'shape': (2, 2, 2), }";
    let mut three_d = b"\x93NUMPY\x01\x00".to_vec();
    three_d.extend_from_slice(&(header.len() as u16 + 1).to_le_bytes());
    three_d.extend_from_slice(header.as_bytes());
    three_d.push(b'\n');
    three_d.extend(std::iter::repeat_n(0u8, 8));
    let p = write(d, "cube.npy", &three_d);
    assert!(map(&p).contains("cube.npy: header.shape: expected a 2-D array"));

    let all_free = write(d, "free.npy", &write_npy_grid(&grid));
    let e = failure(&["map", "--source", &all_free, "--perimeter", "2"]);
    assert!(e.contains("empty graph"), "{e}");

    let p = write(d, "m.map", b"type octile\nheight 2\nwidth 2\nmap\n..\n.\n");
    assert!(map(&p).contains("m.map: line 6: row 1 has 1 cells, header says width 2"));
    let p = write(d, "h.map", b"type octile\nwidth 2\nmap\n..\n");
    assert!(map(&p).contains("h.map: header: missing `height`"));

    let p = write(
        d,
        "r.yaml",
        b"image: nothing.pgm\nresolution: 0\norigin: [0, 0, 0]\noccupied_thresh: 0.65\nfree_thresh: 0.2\n",
    );
    assert!(map(&p).contains("r.yaml: resolution: must be positive"));
    let p = write(
        d,
        "r2.yaml",
        b"image: missing.pgm\nresolution: 1\norigin: [0, 0, 0]\noccupied_thresh: 0.65\nfree_thresh: 0.2\n",
    );
    assert!(map(&p).contains("cannot read") && map(&p).contains("missing.pgm"));

    let e = map(&write(d, "x.tiff", b""));
    assert!(e.contains("unknown map format"), "{e}");
    assert!(map(d.join("absent.npy").to_str().unwrap()).contains("cannot read"));
}

#[test]
fn malformed_scenario_files_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = r#"{"name":"a","source":"t","positions":[[0,0],[5,0],[10,0]],"edges":[[0,1],[1,2]],"robots":[0,2],"interest":[1],"horizon":4}"#;
    let eval = |content: &str| {
        let p = write(d, "s.jsonl", format!("{good}\n{content}\n").as_bytes());
        failure(&["eval", "--scenarios", &p, "--quiet"])
    };
    let cases: &[(&str, &str)] = &[
        ("{\"name\": ", "line 2: name: EOF while parsing a value"),
        (&good.replace("[1,2]]", "[1,9]]"), "line 2: edges[1]: waypoint 9 is out of range"),
        (&good.replace("[5,0]", "[5,1e400]"), "line 2: positions[1][1]"),
        (&good.replace("[5,0]", "[5,null]"), "line 2: positions[1][1]: invalid type: null"),
        (
            &good.replace("\"robots\":[0,2]", "\"robots\":[0,7]"),
            "line 2: robots[1]: waypoint 7 does not exist",
        ),
        (
            &good.replace("\"robots\":[0,2]", "\"robots\":[2,2]"),
            "line 2: robots[1]: waypoint 2 already holds robot 0",
        ),
        (
            &good.replace("\"interest\":[1]", "\"interest\":[1,1]"),
            "line 2: interest: waypoint 1 is listed twice",
        ),
        (
            &good.replace("[[0,0],[5,0],[10,0]]", "[]").replace("[[0,1],[1,2]]", "[]"),
            "line 2: positions: the graph has no waypoints",
        ),
        (&good.replace("\"horizon\":4", "\"horizon\":-1"), "line 2: horizon: invalid value"),
        (&good.replace("\"name\":\"a\",", ""), "line 2: missing field `name`"),
        (&good.replace("\"name\"", "\"nmae\""), "line 2: nmae: unknown field `nmae`"),
        (&good.replace("[1,2]]", "[2,2]]"), "line 2: edges[1]: self-loop"),
    ];
    for (content, expected) in cases {
        let e = eval(content);
        assert!(e.contains("s.jsonl: ") && e.contains(expected), "expected `{expected}` in: {e}");
    }
}

/// A plain HTTP/1.1 GET: the status code and the body.
fn http_get(addr: &str, path: &str, token: Option<&str>) -> (u16, String) {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(addr).expect("connect");
    let auth = token.map(|t| format!("Authorization: Bearer {t}\r\n")).unwrap_or_default();
    write!(stream, "GET {path} HTTP/1.1\r\nHost: {addr}\r\n{auth}Connection: close\r\n\r\n").unwrap();
    let mut answer = String::new();
    stream.read_to_string(&mut answer).unwrap();
    let code = answer.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    (code, answer.split("\r\n\r\n").nth(1).unwrap_or("").to_string())
}

#[test]
fn generation_options_beside_a_scenario_file_are_an_error() {
    // Each scenario carries its own team and horizon: --episodes 10 would otherwise run all 100 silently.
    let set = shared().join("bench/scenarios/arl-sub-4r.jsonl");
    for extra in [["--episodes", "10"], ["--robots", "8"], ["--horizon", "20"], ["--seed", "3"]] {
        let mut args = vec!["eval", "--controller", "greedy", "--scenarios", set.to_str().unwrap()];
        args.extend(extra);
        let out = covplan(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("cannot be used with") && stderr.contains(extra[0]), "{stderr}");
    }
}

#[test]
fn serve_refuses_unsafe_or_invalid_configurations() {
    let err = failure(&["serve", "--addr", "0.0.0.0:0"]);
    assert!(err.contains("refusing to listen") && err.contains("--insecure"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("covplan.yaml");
    std::fs::write(&config, "addr: 127.0.0.1:0\nmax_robotz: 5\n").unwrap();
    let err = failure(&["serve", "--config", config.to_str().unwrap()]);
    assert!(err.contains("max_robotz"), "{err}");
    let short = dir.path().join("token");
    std::fs::write(&short, "short\n").unwrap();
    let err = failure(&["serve", "--auth-token-file", short.to_str().unwrap()]);
    assert!(err.contains("at least 16 characters"), "{err}");
    // Nothing listens on this port: the health check fails cleanly.
    let free = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().to_string();
    let err = failure(&["healthcheck", "--addr", &free, "--timeout", "1"]);
    assert!(err.contains("cannot connect"), "{err}");
    // A site directory that is not there, or holds a map that does not load, stops the start.
    let err =
        failure(&["serve", "--addr", "127.0.0.1:0", "--store", "memory", "--site-dir", "/nonexistent/sites"]);
    assert!(err.contains("site_dir") && err.contains("/nonexistent/sites"), "{err}");
    let sites = dir.path().join("sites");
    std::fs::create_dir(&sites).unwrap();
    std::fs::write(sites.join("broken.map"), "type octile\nheight 2\n").unwrap();
    let err = failure(&[
        "serve",
        "--addr",
        "127.0.0.1:0",
        "--store",
        "memory",
        "--site-dir",
        sites.to_str().unwrap(),
    ]);
    assert!(err.contains("site broken"), "{err}");
}

#[test]
fn serve_runs_from_a_config_file_with_a_token_and_the_demo_and_stops_on_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let token = "0123456789abcdef-token";
    std::fs::write(dir.path().join("token"), format!("{token}\n")).unwrap();
    let addr = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().to_string();
    let config = dir.path().join("covplan.yaml");
    std::fs::write(
        &config,
        format!(
            "addr: {addr}\nauth_token_file: {}\ndemo: true\nmax_robots: 50\ndata_dir: {}\nsite_dir: {}\n",
            dir.path().join("token").display(),
            dir.path().join("data").display(),
            dir.path().join("sites").display()
        ),
    )
    .unwrap();
    // The site directory's maps are offered as sites, by file stem; other files are skipped.
    std::fs::create_dir(dir.path().join("sites")).unwrap();
    small_ros_map(&dir.path().join("sites"));
    std::fs::write(dir.path().join("sites/notes.txt"), "not a map").unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_covplan"))
        .args(["serve", "--config", config.to_str().unwrap(), "--log-format", "json"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut ready = false;
    for _ in 0..100 {
        if covplan(&["healthcheck", "--addr", &addr, "--timeout", "1"]).status.success() {
            ready = true;
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    assert!(ready, "never ready");
    // The container's probe finds the port the server was given: from COVPLAN_ADDR (an unspecified IP is
    // probed on loopback) or from the config file, without COVPLAN_HEALTHCHECK_ADDR.
    let port = addr.rsplit(':').next().unwrap();
    let probe = |envs: &[(&str, String)], args: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_covplan"));
        cmd.arg("healthcheck").args(args).env_remove("COVPLAN_HEALTHCHECK_ADDR").env_remove("COVPLAN_CONFIG");
        for (k, v) in envs {
            cmd.env(k, v);
        }
        cmd.output().unwrap().status.success()
    };
    assert!(probe(&[("COVPLAN_ADDR", format!("0.0.0.0:{port}"))], &[]));
    assert!(probe(&[("COVPLAN_CONFIG", config.display().to_string())], &[]));
    assert_eq!(http_get(&addr, "/v1/missions/demo", None).0, 401);
    let (code, body) = http_get(&addr, "/v1/missions/demo", Some(token));
    assert_eq!(code, 200, "{body}");
    assert!(body.contains("\"simulated\":true"), "{body}");
    let (code, body) = http_get(&addr, "/v1/sites", Some(token));
    assert_eq!(code, 200, "{body}");
    let names: Vec<String> = serde_json::from_str::<Value>(&body).unwrap()["sites"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(names, ["city", "site"]);
    let (code, body) = http_get(&addr, "/v1/sites/site", Some(token));
    assert_eq!(code, 200, "{body}");
    assert_eq!(serde_json::from_str::<Value>(&body).unwrap()["robots"].as_array().unwrap().len(), 10);
    let killed = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(killed.success());
    let started = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(started.elapsed() < std::time::Duration::from_secs(10), "still running 10 s after SIGTERM");
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    assert!(status.success(), "{status:?}");
    let mut logs = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut logs).unwrap();
    let lines: Vec<Value> = logs.lines().map(|l| serde_json::from_str(l).expect("JSON log lines")).collect();
    // The site loaded, then the server says it is serving.
    let said =
        |what: &str| lines.iter().position(|l| l["fields"]["message"].as_str().unwrap().contains(what));
    assert!(said("site loaded").unwrap() < said("serving").unwrap(), "{logs}");
    // One line per authenticated request, with its id, operation, status and duration.
    let request = logs
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .find(|l| l["fields"]["operation"] == "GET /v1/missions/{id}")
        .expect("a request log line");
    assert_eq!(request["fields"]["status"], "200", "{request}");
    assert!(request["fields"]["request_id"].as_str().unwrap().starts_with("req-"), "{request}");
    assert!(request["fields"]["duration_ms"].as_f64().is_some(), "{request}");
}

#[test]
fn print_config_shows_every_setting_with_where_it_came_from() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("covplan.yaml");
    std::fs::write(&config, "max_robots: 50\nmax_edges: 70\njob_ttl: 30\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_covplan"))
        .args(["serve", "--config", config.to_str().unwrap(), "--print-config", "--max-edges", "80"])
        .env("COVPLAN_MAX_MISSIONS", "9")
        .env_remove("COVPLAN_ADDR")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let line = |key: &str| text.lines().find(|l| l.starts_with(&format!("{key}:"))).unwrap_or("").to_string();
    assert_eq!(line("max_robots"), format!("max_robots: 50  # file {}", config.display()));
    assert_eq!(line("max_edges"), "max_edges: 80  # flag --max-edges");
    assert_eq!(line("max_missions"), "max_missions: 9  # env COVPLAN_MAX_MISSIONS");
    assert_eq!(line("addr"), "addr: 127.0.0.1:8080  # default");
    assert_eq!(line("job_ttl"), format!("job_ttl: 30  # file {}", config.display()));
    // Every limit is a setting: the job and mission limits too.
    for key in ["max_jobs", "job_ttl", "mission_ttl", "max_sim_steps", "max_page_size", "max_decode_memory"] {
        assert!(!line(key).is_empty(), "{key} missing from\n{text}");
    }
}

#[test]
fn loadgen_is_answered_in_every_snapshot_form() {
    // The service's own snapshot decoder over a real connection: messages, columns, and columns sent as
    // bytes encoded once; every call answered.
    let addr = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().to_string();
    let mut child = Command::new(env!("CARGO_BIN_EXE_covplan"))
        .args(["serve", "--addr", &addr, "--store", "memory"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let ready = (0..100).any(|_| {
        let up = covplan(&["healthcheck", "--addr", &addr, "--timeout", "1"]).status.success();
        if !up {
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        up
    });
    let target = format!("http://{addr}");
    let scenarios = shared().join("bench/scenarios/arl-sub-4r.jsonl");
    let scenarios = scenarios.to_str().unwrap();
    let runs: Vec<_> = [&[][..], &["--columns"], &["--columns", "--pre-encoded"]]
        .iter()
        .map(|form| {
            let mut args = vec!["loadgen", "--target", &target, "--scenarios", scenarios];
            args.extend(["--concurrency", "2", "--seconds", "1"]);
            args.extend(form.iter().copied());
            covplan(&args)
        })
        .collect();
    let _ = child.kill();
    let _ = child.wait();
    assert!(ready, "the server never became ready");
    for out in runs {
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
        let answered: u64 = text.split_whitespace().next().and_then(|n| n.parse().ok()).unwrap_or(0);
        assert!(answered > 0 && text.contains(" 0 errors"), "{text}");
    }
}

#[test]
fn record_resumes_only_its_own_file() {
    let dir = tempfile::tempdir().unwrap();
    let map = small_ros_map(dir.path());
    let out = dir.path().join("demos.jsonl");
    let record = |task: &str, seed: &str| {
        let (map, out) = (path_str(&map), path_str(&out));
        let size = ["--robots", "2", "--horizon", "6", "--episodes", "3", "--expert-iterations", "50"];
        let mut args = vec!["record", "--task", task, "--source", map, "--seed", seed, "--out", out];
        args.extend(size);
        covplan(&args)
    };
    let first = record("coverage", "5");
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let whole = std::fs::read_to_string(&out).unwrap();
    assert_eq!(whole.lines().count(), 3);
    // Interrupted in the middle of the third episode's line: the resumed run drops the unfinished line
    // and writes the same dataset as the uninterrupted one.
    let cut = whole.len() - whole.lines().last().unwrap().len() / 2;
    std::fs::write(&out, &whole[..cut]).unwrap();
    let resumed = record("coverage", "5");
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), whole);
    // Another seed draws other episodes, and the same episodes for another task are other demonstrations:
    // appending either to this file would mix two datasets.
    for (task, seed, reason) in
        [("coverage", "6", "line 1: episode"), ("exploration", "5", "recorded for coverage")]
    {
        let refused = record(task, seed);
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert_eq!(refused.status.code(), Some(1), "{stderr}");
        assert!(stderr.contains(reason) && stderr.contains("another --out"), "{stderr}");
        assert_eq!(std::fs::read_to_string(&out).unwrap(), whole, "the refused run left the file as it was");
    }
}

#[test]
fn fit_records_trains_packages_and_compares_on_a_users_map_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let map = small_ros_map(dir.path());
    let out = dir.path().join("fit");
    let args = [
        "fit",
        "--source",
        path_str(&map),
        "--robots",
        "2",
        "--horizon",
        "6",
        "--episodes",
        "4",
        "--eval-episodes",
        "3",
        "--k",
        "2",
        "--epochs",
        "1",
        "--dagger",
        "1",
        "--dagger-epochs",
        "1",
        "--expert-iterations",
        "50",
        "--out",
        path_str(&out),
    ];
    // Run from the user's directory, no checkout of covplan's: the manifest still names covplan's commit.
    let first =
        Command::new(env!("CARGO_BIN_EXE_covplan")).args(args).current_dir(dir.path()).output().unwrap();
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let report: Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let names: Vec<&str> =
        report["controllers"].as_array().unwrap().iter().map(|c| c["controller"].as_str().unwrap()).collect();
    assert_eq!(names, ["greedy", "greedy-claim", "expert-open-loop", "gnn (fitted)"]);
    for c in report["controllers"].as_array().unwrap() {
        assert_eq!(c["per_episode"].as_array().unwrap().len(), 3, "{c}");
    }
    // The model directory serves as any model does, with its manifest, and the held-out episodes are not
    // among the training ones.
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(out.join("model/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["task"], "coverage");
    let head = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map_or("unknown".to_string(), |o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    assert_eq!(manifest["commit"], head.as_str());
    covplan::gnn::load_model_dir(&out.join("model")).unwrap();
    // Episodes as drawn (robot starts and interest waypoints), without their names.
    let drawn = |v: &Value| format!("{} {}", v["robots"], v["interest"]);
    let lines = |file: &str| -> Vec<Value> {
        let text = std::fs::read_to_string(out.join(file)).unwrap();
        text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
    };
    let held_out: Vec<String> = lines("held-out.jsonl").iter().map(drawn).collect();
    let trained: Vec<String> = lines("demos.jsonl").iter().map(|d| drawn(&d["scenario"])).collect();
    assert_eq!((held_out.len(), trained.len()), (3, 4));
    assert!(held_out.iter().all(|h| !trained.contains(h)), "{held_out:?} {trained:?}");
    // Run again: every stage finds its work done and the comparison comes out the same.
    let again = covplan(&args);
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
    let second: Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    // (Rewards, not timings.)
    let rewards = |r: &Value| -> Vec<String> {
        r["controllers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| format!("{} {}", c["controller"], c["per_episode"]))
            .collect()
    };
    assert_eq!(rewards(&second), rewards(&report));
    // A map that cannot be read stops it before any stage, naming the file.
    let err = failure(&["fit", "--source", "/nonexistent/site.yaml", "--out", path_str(&out)]);
    assert!(err.contains("/nonexistent/site.yaml"), "{err}");
}

#[test]
fn ablation_measures_each_variant_once_and_again_when_its_weights_change() {
    let dir = tempfile::tempdir().unwrap();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    // A shared folder with the first three scenarios of arl-sub-4r, so that a debug build runs it quickly.
    let bench = dir.path().join("shared/bench/scenarios");
    std::fs::create_dir_all(&bench).unwrap();
    let full = std::fs::read_to_string(shared().join("bench/scenarios/arl-sub-4r.jsonl")).unwrap();
    let three: String = full.lines().take(3).map(|l| format!("{l}\n")).collect();
    let scenarios = write(&bench, "arl-sub-4r.jsonl", three.as_bytes());
    let copy = dir.path().join("copy");
    std::fs::create_dir_all(&copy).unwrap();
    for f in ["config.json", "model.safetensors", "manifest.json"] {
        std::fs::copy(root.join("models/coverage-nl19").join(f), copy.join(f)).unwrap();
    }
    let variants = serde_json::json!({"variants": [
        {"name": "nl", "change": "the shipped model", "coverage": root.join("models/coverage-nl19")},
        {"name": "copy", "change": "a copy, changed below", "coverage": &copy},
    ]});
    let variants_file = write(dir.path(), "variants.json", variants.to_string().as_bytes());
    let out = dir.path().join("out");
    let shared_copy = dir.path().join("shared");
    let args = [
        "ablation",
        "--variants",
        &variants_file,
        "--shared",
        path_str(&shared_copy),
        "--out",
        path_str(&out),
        "--sets",
        "arl-sub-4r:coverage",
    ];
    let run = || {
        let o = covplan(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let mut reader = csv::Reader::from_path(out.join("policy-ablation.csv")).unwrap();
        let rows: Vec<Vec<String>> =
            reader.records().map(|r| r.unwrap().iter().map(str::to_string).collect()).collect();
        rows
    };
    let eval_mean = |model: &Path| -> f64 {
        json_of(&[
            "eval",
            "--controller",
            "gnn",
            "--model",
            path_str(model),
            "--scenarios",
            &scenarios,
            "--json",
        ])["mean"]
            .as_f64()
            .unwrap()
    };
    // Columns: variant, set, task, model, version, episodes, mean, sem, ms_per_step, train_seconds.
    let rows = run();
    assert_eq!(rows.len(), 2, "{rows:?}");
    let nl_mean = eval_mean(&root.join("models/coverage-nl19"));
    for row in &rows {
        assert_eq!((&row[1][..], &row[2][..], &row[5][..]), ("arl-sub-4r", "coverage", "3"));
        assert_eq!(row[6].parse::<f64>().unwrap(), nl_mean, "{row:?}");
        // The training time is the manifest's.
        assert_eq!(row[9], "1971.3", "{row:?}");
    }
    let table = std::fs::read_to_string(out.join("policy-ablation.md")).unwrap();
    assert!(table.contains("| copy | a copy, changed below |") && table.contains("33 min"), "{table}");

    // A row whose weights are unchanged is reused, not rerun: a mean written into the file stays.
    let csv_path = out.join("policy-ablation.csv");
    let text = std::fs::read_to_string(&csv_path).unwrap();
    let marked = text.replace(&format!(",{},", rows[1][6]), ",-1.0,");
    std::fs::write(&csv_path, &marked).unwrap();
    assert!(run().iter().all(|r| r[6] == "-1.0"), "{:?}", run());
    // New weights in the copy's directory are measured again; the other row is still reused.
    for f in ["config.json", "model.safetensors", "manifest.json"] {
        std::fs::copy(root.join("models/coverage-linear19").join(f), copy.join(f)).unwrap();
    }
    let rows = run();
    assert_eq!(rows[0][6], "-1.0");
    assert_eq!(rows[1][6].parse::<f64>().unwrap(), eval_mean(&copy));
    assert_ne!(rows[1][4], rows[0][4], "the version follows the weights");

    // A set the suite does not know is an error naming it.
    let err =
        failure(&["ablation", "--variants", &variants_file, "--out", path_str(&out), "--sets", "arl-sub-5r"]);
    assert!(err.contains("arl-sub-5r") && err.contains("arl-full-10r:coverage"), "{err}");
    // A variant naming a directory without a model is an error naming it.
    let bad = serde_json::json!({"variants": [{"name": "gone", "change": "", "coverage": "/nonexistent/m"}]});
    let bad_file = write(dir.path(), "bad.json", bad.to_string().as_bytes());
    let err = failure(&["ablation", "--variants", &bad_file, "--out", path_str(&out)]);
    assert!(err.contains("variant gone") && err.contains("/nonexistent/m"), "{err}");
}
