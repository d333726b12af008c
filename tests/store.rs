//! Durable state on the embedded store: missions (driven and simulated) and plan jobs outlive a server
//! killed with SIGKILL, on real `covplan serve` processes sharing one SQLite file.

mod common;

use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use common::server::{json_snapshot, pb_snapshot, sub_map};
use covplan::control::Controller;
use covplan::core::{Simulator, Task};
use covplan::service::grpc::pb;
use serde_json::{Value, json};

/// A `covplan serve` process on a free port of 127.0.0.1.
struct Served {
    child: Child,
    base: String,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

async fn serve(store: &str, http: &reqwest::Client) -> Served {
    let port = free_port();
    let child = Command::new(env!("CARGO_BIN_EXE_covplan"))
        .args(["serve", "--addr", &format!("127.0.0.1:{port}"), "--store", store, "--log-format", "json"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let served = Served { child, base: format!("http://127.0.0.1:{port}") };
    let start = Instant::now();
    loop {
        if let Ok(r) = http.get(format!("{}/readyz", served.base)).send().await
            && r.status() == 200
        {
            let body: Value = r.json().await.unwrap();
            assert_eq!(body["store"], store, "{body}");
            return served;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "the server never became ready");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A proto3 JSON integer (64-bit ones are strings).
fn int(v: &Value) -> u64 {
    v.as_u64()
        .or_else(|| v.as_str().and_then(|s| s.parse().ok()))
        .unwrap_or_else(|| panic!("not an integer: {v}"))
}

async fn get(http: &reqwest::Client, url: String) -> Value {
    let r = http.get(&url).send().await.unwrap();
    assert_eq!(r.status(), 200, "GET {url}");
    r.json().await.unwrap()
}

async fn post(http: &reqwest::Client, url: String, body: &Value) -> Value {
    let r = http.post(&url).json(body).send().await.unwrap();
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!(status, 200, "POST {url}: {body}");
    body
}

/// One NextActions call for the mission; then moves the robots of `snapshot` where it said.
async fn drive(http: &reqwest::Client, base: &str, mission: &str, snapshot: &mut pb::Snapshot) {
    let body = json!({ "snapshot": json_snapshot(snapshot), "missionId": mission });
    let answer = post(http, format!("{base}/v1/next-actions"), &body).await;
    for action in answer["actions"].as_array().unwrap() {
        let robot = int(&action["robot"]);
        let next = int(&action["nextWaypoint"]);
        snapshot.robots.iter_mut().find(|r| r.id == robot).unwrap().waypoint = next;
    }
}

async fn wait_for(what: &str, mut done: impl AsyncFnMut() -> bool) {
    let start = Instant::now();
    while !done().await {
        assert!(start.elapsed() < Duration::from_secs(90), "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn sqlite_url(dir: &Path) -> String {
    format!("sqlite:{}", dir.join("covplan.db").display())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missions_and_jobs_outlive_a_killed_server_on_sqlite() {
    let dir = tempfile::tempdir().unwrap();
    let store = sqlite_url(dir.path());
    let http = reqwest::Client::new();
    let scenario = sub_map(0);
    let start = pb_snapshot(&scenario);
    let horizon = 40;

    let first = serve(&store, &http).await;
    let base = first.base.clone();
    // A driven mission, three steps in.
    post(&http, format!("{base}/v1/missions"), &json!({ "id": "driven", "snapshot": json_snapshot(&start) }))
        .await;
    let mut fleet = start.clone();
    for _ in 0..3 {
        drive(&http, &base, "driven", &mut fleet).await;
    }
    let driven_before = get(&http, format!("{base}/v1/missions/driven")).await;
    assert_eq!(driven_before["state"]["step"], 3);
    // A simulated mission, killed part-way.
    let sim = json!({
        "id": "sim", "snapshot": json_snapshot(&start), "controller": "CONTROLLER_GREEDY",
        "simulate": { "tickHz": 20.0, "horizon": horizon },
    });
    post(&http, format!("{base}/v1/missions"), &sim).await;
    // A finished job and one still running when the server dies.
    let short = json!({ "snapshot": json_snapshot(&start), "horizon": 10, "timeLimitMs": 300, "seed": 1 });
    let short_id =
        post(&http, format!("{base}/v1/plan-jobs"), &short).await["id"].as_str().unwrap().to_string();
    let mut finished = Value::Null;
    wait_for("the short job", async || {
        finished = get(&http, format!("{base}/v1/plan-jobs/{short_id}")).await;
        finished["result"].is_object()
    })
    .await;
    let long = json!({ "snapshot": json_snapshot(&start), "horizon": 20, "timeLimitMs": 3000, "seed": 2 });
    let long_id =
        post(&http, format!("{base}/v1/plan-jobs"), &long).await["id"].as_str().unwrap().to_string();
    let mut sim_before = Value::Null;
    wait_for("the simulation to get going", async || {
        sim_before = get(&http, format!("{base}/v1/missions/sim")).await;
        int(&sim_before["state"]["step"]) >= 8
    })
    .await;
    assert_eq!(get(&http, format!("{base}/v1/plan-jobs/{long_id}")).await["status"], "JOB_STATUS_RUNNING");
    drop(first); // SIGKILL: no shutdown, nothing flushed on the way out.

    let second = serve(&store, &http).await;
    let base = second.base.clone();
    // The driven mission is where it was, and goes on from there.
    let driven_after = get(&http, format!("{base}/v1/missions/driven")).await;
    assert_eq!(driven_after["state"], driven_before["state"]);
    drive(&http, &base, "driven", &mut fleet).await;
    assert_eq!(get(&http, format!("{base}/v1/missions/driven")).await["state"]["step"], 4);
    // The finished job keeps its result; the running one runs again and finishes.
    let kept = get(&http, format!("{base}/v1/plan-jobs/{short_id}")).await;
    assert_eq!((&kept["status"], &kept["result"]), (&finished["status"], &finished["result"]));
    wait_for("the interrupted job to run again", async || {
        get(&http, format!("{base}/v1/plan-jobs/{long_id}")).await["result"].is_object()
    })
    .await;
    // The simulated mission continues from its last stored step (at least the last one seen), and ends
    // where an uninterrupted run ends: the replay to the stored step is exact.
    let resumed = get(&http, format!("{base}/v1/missions/sim")).await;
    assert!(int(&resumed["state"]["step"]) >= int(&sim_before["state"]["step"]), "{resumed} {sim_before}");
    let mut end = Value::Null;
    wait_for("the simulation to complete", async || {
        end = get(&http, format!("{base}/v1/missions/sim")).await;
        end["state"]["status"] == "MISSION_STATUS_COMPLETED"
    })
    .await;
    assert_eq!(int(&end["state"]["step"]), u64::from(horizon));
    let mut own = Simulator::new(&scenario, Task::Coverage).unwrap();
    let mut greedy = covplan::control::Greedy::new(None);
    greedy.reset(0, horizon);
    for _ in 0..horizon {
        let targets = greedy.next_waypoints(&own.snapshot()).unwrap();
        own.step(&targets).unwrap();
    }
    assert_eq!(int(&end["state"]["visited"]), u64::from(own.total_reward()));
    // Deleted is gone for good.
    assert_eq!(http.delete(format!("{base}/v1/missions/driven")).send().await.unwrap().status(), 200);
    drop(second);
    let third = serve(&store, &http).await;
    let gone = http.get(format!("{}/v1/missions/driven", third.base)).send().await.unwrap();
    assert_eq!(gone.status(), 404);
    assert_eq!(get(&http, format!("{}/v1/missions/sim", third.base)).await["state"], end["state"]);
}
