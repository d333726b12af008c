//! The README's ROS 2 / nav2 example client (`examples/ros2/nav2_loop.py`) against `covplan serve --demo`:
//! robots that arrive at different times are decided for alone while the others stay committed, and
//! every goal it would send to nav2 is a well-formed NavigateToPose goal on a waypoint no other robot
//! holds.

use std::collections::HashMap;
use std::process::Command;

use serde_json::Value;

mod common;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_nav2_example_client_drives_an_asynchronous_fleet() {
    let http = reqwest::Client::new();
    let (server, _) = common::process::serve(&["--demo", "--store", "memory"], &http).await;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/ros2/nav2_loop.py");
    let base = server.base.clone();
    let out = tokio::task::spawn_blocking(move || {
        Command::new("python3")
            .args([script, "--url", &base, "--site", "city", "--arrivals", "40", "--speed", "1.5"])
            .output()
            .expect("python3 runs the example client")
    })
    .await
    .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect();
    let (summary, goals) = lines.split_last().unwrap();
    let summary = &summary["summary"];
    assert_eq!(summary["arrivals"], 40, "{summary}");
    assert!(summary["calls"].as_u64().unwrap() > 10, "robots arrive apart, one call per arrival: {summary}");
    assert!(summary["visited"].as_u64().unwrap() > 0, "{summary}");
    // Each robot holds one waypoint, the goal it was last given: never the same as another robot's.
    let mut holds: HashMap<u64, u64> = HashMap::new();
    for g in goals {
        let (robot, waypoint) = (g["robot"].as_u64().unwrap(), g["waypoint"].as_u64().unwrap());
        holds.insert(robot, waypoint);
        let mut held: Vec<u64> = holds.values().copied().collect();
        held.sort_unstable();
        assert!(held.windows(2).all(|w| w[0] != w[1]), "two robots sent to one waypoint: {holds:?}");
        let pose = &g["goal"]["pose"];
        assert_eq!(pose["header"]["frame_id"], "map");
        let q = &pose["pose"]["orientation"];
        let norm = (q["z"].as_f64().unwrap().powi(2) + q["w"].as_f64().unwrap().powi(2)).sqrt();
        assert!((norm - 1.0).abs() < 1e-9, "{q}");
    }
    assert_eq!(holds.len(), 10, "every robot of the city site got goals");
}
