//! Durable state: missions (driven and simulated) and plan jobs outlive a server killed with SIGKILL, on
//! real `covplan serve` processes and a real store: a SQLite file, and this machine's PostgreSQL (each
//! test in a schema of its own, dropped afterwards).

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::process::{self, Served};
use common::server::{json_snapshot, pb_snapshot, sub_map};
use covplan::control::Controller;
use covplan::core::{Simulator, Task};
use covplan::service::grpc::pb;
use serde_json::{Value, json};

async fn serve(store: &str, http: &reqwest::Client) -> Served {
    let (served, ready) = process::serve(&["--store", store, "--log-format", "json"], http).await;
    let kind = store.split(':').next().unwrap();
    assert!(ready["store"].as_str().unwrap().starts_with(kind), "{ready}");
    served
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

/// Reads the Server-Sent Events of `response` as `(id, data)` into `into` until the stream ends (the
/// server went away) or an event says the mission is no longer active.
async fn read_events(
    mut response: reqwest::Response,
    into: std::sync::Arc<std::sync::Mutex<Vec<(u64, Value)>>>,
) {
    let mut buffer = String::new();
    while let Ok(Some(chunk)) = response.chunk().await {
        buffer.push_str(std::str::from_utf8(&chunk).unwrap());
        while let Some(end) = buffer.find("\n\n") {
            let block: String = buffer.drain(..end + 2).collect();
            let (mut id, mut data) = (None, String::new());
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("id:") {
                    id = v.trim().parse::<u64>().ok();
                } else if let Some(v) = line.strip_prefix("data:") {
                    data.push_str(v.trim());
                }
            }
            let Some(id) = id else { continue }; // a keep-alive comment
            let value: Value = serde_json::from_str(&data).unwrap();
            assert_eq!(int(&value["eventId"]), id, "the SSE id is the event id");
            let done = value["status"] != "MISSION_STATUS_ACTIVE";
            into.lock().unwrap().push((id, value));
            if done {
                return;
            }
        }
    }
}

fn sqlite_url(dir: &Path) -> String {
    format!("sqlite:{}", dir.join("covplan.db").display())
}

/// A schema of its own on this machine's PostgreSQL (`COVPLAN_TEST_POSTGRES` overrides the server),
/// dropped when the guard goes.
struct PgSchema {
    admin: String,
    name: String,
}

impl PgSchema {
    fn new(tag: &str) -> Self {
        let admin = std::env::var("COVPLAN_TEST_POSTGRES")
            .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into());
        let name = format!("covplan_{tag}_{}", std::process::id());
        let schema = Self { admin, name };
        schema.run(&format!("DROP SCHEMA IF EXISTS {0} CASCADE; CREATE SCHEMA {0}", schema.name));
        schema
    }

    /// The store URL for the service: the schema as the connection's search path.
    fn url(&self) -> String {
        format!("{}?options=-csearch_path%3D{}", self.admin, self.name)
    }

    /// Runs `sql` on a thread of its own (the sync client must not run on the test's runtime).
    fn run(&self, sql: &str) {
        let (admin, sql) = (self.admin.clone(), sql.to_string());
        std::thread::spawn(move || {
            let mut client = postgres::Client::connect(&admin, postgres::NoTls)
                .unwrap_or_else(|e| panic!("PostgreSQL at {admin} (.ci/run starts it): {e}"));
            client.batch_execute(&sql).unwrap();
        })
        .join()
        .unwrap();
    }
}

impl Drop for PgSchema {
    fn drop(&mut self) {
        self.run(&format!("DROP SCHEMA IF EXISTS {} CASCADE", self.name));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missions_and_jobs_outlive_a_killed_server_on_sqlite() {
    let dir = tempfile::tempdir().unwrap();
    outlive_a_kill(&sqlite_url(dir.path())).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missions_and_jobs_outlive_a_killed_server_on_postgres() {
    let schema = PgSchema::new("restart");
    outlive_a_kill(&schema.url()).await;
}

/// Creates missions and jobs, kills the server, starts another on the same store and checks that
/// nothing accepted was lost.
async fn outlive_a_kill(store: &str) {
    let store = store.to_string();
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
    // A watcher on the simulated mission, cut off when the server dies.
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let watch = http.get(format!("{base}/v1/missions/sim/events")).send().await.unwrap();
    let watcher = tokio::spawn(read_events(watch, seen.clone()));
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
    let long = json!({
        "snapshot": json_snapshot(&start), "horizon": 20, "timeLimitMs": 3000, "seed": 2, "requestId": "long-1",
    });
    let long_id =
        post(&http, format!("{base}/v1/plan-jobs"), &long).await["id"].as_str().unwrap().to_string();
    // A retry with the same request id is the same job, not a second solve; a malformed id is refused.
    assert_eq!(post(&http, format!("{base}/v1/plan-jobs"), &long).await["id"], long_id.as_str());
    let mut bad = long.clone();
    bad["requestId"] = json!("not a key!");
    let refused = http.post(format!("{base}/v1/plan-jobs")).json(&bad).send().await.unwrap();
    assert_eq!(refused.status(), 400);
    assert_eq!(refused.json::<Value>().await.unwrap()["error"]["field"], "request_id");
    let mut sim_before = Value::Null;
    wait_for("the simulation to get going", async || {
        sim_before = get(&http, format!("{base}/v1/missions/sim")).await;
        int(&sim_before["state"]["step"]) >= 8
    })
    .await;
    assert_eq!(get(&http, format!("{base}/v1/plan-jobs/{long_id}")).await["status"], "JOB_STATUS_RUNNING");
    drop(first); // SIGKILL: no shutdown, nothing flushed on the way out.
    watcher.await.unwrap();
    let before: Vec<(u64, Value)> = seen.lock().unwrap().clone();
    let last_seen = before.last().unwrap().0;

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
    // The request id outlives the restart too.
    assert_eq!(post(&http, format!("{base}/v1/plan-jobs"), &long).await["id"], long_id.as_str());
    wait_for("the interrupted job to run again", async || {
        get(&http, format!("{base}/v1/plan-jobs/{long_id}")).await["result"].is_object()
    })
    .await;
    // The simulated mission continues from its last stored step (at least the last one seen), and ends
    // where an uninterrupted run ends: the replay to the stored step is exact.
    let resumed = get(&http, format!("{base}/v1/missions/sim")).await;
    assert!(int(&resumed["state"]["step"]) >= int(&sim_before["state"]["step"]), "{resumed} {sim_before}");
    // The watcher reconnects after the last event it saw and misses none: event ids and steps run on
    // without a gap or a repeat, across the restart.
    let after = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let watch = http
        .get(format!("{base}/v1/missions/sim/events"))
        .header("Last-Event-ID", last_seen.to_string())
        .send()
        .await
        .unwrap();
    read_events(watch, after.clone()).await;
    let all: Vec<(u64, Value)> = before.iter().chain(after.lock().unwrap().iter()).cloned().collect();
    let ids: Vec<u64> = all.iter().map(|(id, _)| *id).collect();
    assert!(ids.windows(2).all(|w| w[1] == w[0] + 1), "{ids:?}");
    let steps: Vec<u64> = all.iter().map(|(_, e)| int(&e["step"])).collect();
    assert!(steps.windows(2).all(|w| w[1] == w[0] + 1), "{steps:?}");
    let end = get(&http, format!("{base}/v1/missions/sim")).await;
    assert_eq!(end["state"]["status"], "MISSION_STATUS_COMPLETED");
    assert_eq!(end["state"], all.last().unwrap().1);
    // The whole log replays, a page at a time (more than one page here), in order and complete.
    let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let watch = http.get(format!("{base}/v1/missions/sim/events?afterEventId=0")).send().await.unwrap();
    read_events(watch, log.clone()).await;
    let ids: Vec<u64> = log.lock().unwrap().iter().map(|(id, _)| *id).collect();
    let last = int(&end["state"]["eventId"]);
    assert!(last > 40, "{last} events");
    assert_eq!(ids, (1..=last).collect::<Vec<_>>());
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

/// A TCP proxy to PostgreSQL that the test can cut: the service sees its store go away (connections
/// reset, new ones refused) and come back, while the machine's PostgreSQL keeps serving other tests.
struct Proxy {
    port: u16,
    up: std::sync::Arc<std::sync::atomic::AtomicBool>,
    links: std::sync::Arc<std::sync::Mutex<Vec<tokio::task::AbortHandle>>>,
}

impl Proxy {
    async fn to(target: &'static str) -> Self {
        use std::sync::atomic::Ordering;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let up = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
        let links = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let (up2, links2) = (up.clone(), links.clone());
        tokio::spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                if !up2.load(Ordering::SeqCst) {
                    continue; // dropped: the connection is refused after accept
                }
                let link = tokio::spawn(async move {
                    if let Ok(mut outbound) = tokio::net::TcpStream::connect(target).await {
                        let _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound).await;
                    }
                });
                links2.lock().unwrap().push(link.abort_handle());
            }
        });
        Self { port, up, links }
    }

    fn cut(&self) {
        self.up.store(false, std::sync::atomic::Ordering::SeqCst);
        for link in self.links.lock().unwrap().drain(..) {
            link.abort();
        }
    }

    fn restore(&self) {
        self.up.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

async fn ready_status(http: &reqwest::Client, base: &str) -> u16 {
    http.get(format!("{base}/readyz")).send().await.unwrap().status().as_u16()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn losing_postgres_fails_calls_cleanly_and_the_service_recovers_without_a_restart() {
    let schema = PgSchema::new("outage");
    let proxy = Proxy::to("127.0.0.1:5432").await;
    let url = schema.url().replace("127.0.0.1:5432", &format!("127.0.0.1:{}", proxy.port));
    let http = reqwest::Client::new();
    let mut served = serve(&url, &http).await;
    let base = served.base.clone();
    let start = pb_snapshot(&sub_map(1));
    post(&http, format!("{base}/v1/missions"), &json!({ "id": "m", "snapshot": json_snapshot(&start) }))
        .await;
    let mut fleet = start.clone();
    drive(&http, &base, "m", &mut fleet).await;

    // Load through the outage: clients driving the mission and asking without one.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut load = Vec::new();
    for i in 0..4 {
        let (http, base, stop, snapshot) = (http.clone(), base.clone(), stop.clone(), start.clone());
        load.push(tokio::spawn(async move {
            let mut codes = std::collections::BTreeMap::<(bool, u16), u32>::new();
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                let with_mission = i % 2 == 0;
                let mut body = json!({ "snapshot": json_snapshot(&snapshot) });
                if with_mission {
                    body["missionId"] = json!("m");
                }
                let r = http.post(format!("{base}/v1/next-actions")).json(&body).send().await.unwrap();
                let code = r.status().as_u16();
                let answer: Value = r.json().await.unwrap();
                if code != 200 {
                    assert_eq!(answer["error"]["code"], "UNAVAILABLE", "{answer}");
                }
                *codes.entry((with_mission, code)).or_default() += 1;
            }
            codes
        }));
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    proxy.cut();
    wait_for("readiness to drop", async || ready_status(&http, &base).await == 503).await;
    // gRPC health follows the store too (balancers such as Envoy probe it, not /readyz).
    let health = async |want: tonic_health::pb::health_check_response::ServingStatus| {
        let channel = tonic::transport::Endpoint::from_shared(base.clone()).unwrap().connect().await.unwrap();
        let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
        let check = tonic_health::pb::HealthCheckRequest { service: String::new() };
        client.check(check).await.unwrap().into_inner().status() == want
    };
    use tonic_health::pb::health_check_response::ServingStatus;
    wait_for("gRPC health to say NOT_SERVING", async || health(ServingStatus::NotServing).await).await;
    let body: Value = http.get(format!("{base}/readyz")).send().await.unwrap().json().await.unwrap();
    assert_eq!(body["status"], "store_unavailable", "{body}");
    // A call that must write fails with UNAVAILABLE and changes nothing.
    let before = get(&http, format!("{base}/v1/missions/m")).await;
    let refused = http
        .post(format!("{base}/v1/missions"))
        .json(&json!({ "id": "n", "snapshot": json_snapshot(&start) }))
        .send()
        .await
        .unwrap();
    assert_eq!(refused.status(), 503);
    let body = json!({ "snapshot": json_snapshot(&fleet), "missionId": "m" });
    let refused = http.post(format!("{base}/v1/next-actions")).json(&body).send().await.unwrap();
    assert_eq!(refused.status(), 503);
    assert_eq!(get(&http, format!("{base}/v1/missions/m")).await["state"]["step"], before["state"]["step"]);
    assert_eq!(http.get(format!("{base}/v1/missions/n")).send().await.unwrap().status(), 404);
    // Stateless NextActions keeps working.
    let stateless = json!({ "snapshot": json_snapshot(&start) });
    assert_eq!(
        http.post(format!("{base}/v1/next-actions")).json(&stateless).send().await.unwrap().status(),
        200
    );

    proxy.restore();
    wait_for("readiness to come back", async || ready_status(&http, &base).await == 200).await;
    wait_for("gRPC health to say SERVING", async || health(ServingStatus::Serving).await).await;
    post(&http, format!("{base}/v1/missions"), &json!({ "id": "n", "snapshot": json_snapshot(&start) }))
        .await;
    drive(&http, &base, "m", &mut fleet).await;
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let mut codes = std::collections::BTreeMap::<(bool, u16), u32>::new();
    for task in load {
        for (k, v) in task.await.unwrap() {
            *codes.entry(k).or_default() += v;
        }
    }
    // Stateless calls never failed; mission calls failed only as UNAVAILABLE (checked above), and some did.
    assert!(!codes.contains_key(&(false, 503)), "{codes:?}");
    assert!(codes.contains_key(&(true, 503)) && codes.contains_key(&(true, 200)), "{codes:?}");
    assert!(served.child.try_wait().unwrap().is_none(), "the server died");
}
