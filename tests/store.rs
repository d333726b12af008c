//! Durable state: missions (driven and simulated) and plan jobs outlive a server killed with SIGKILL, on
//! real `covplan serve` processes and a real store: a SQLite file, and this machine's PostgreSQL (each
//! test in a schema of its own, dropped afterwards).

mod common;

use std::path::Path;
use std::time::Duration;

use common::pg::PgSchema;
use common::process::{self, Served};
use common::rest::{drive, get, int, post, read_events, wait_for};
use common::server::{json_snapshot, pb_snapshot, sub_map};
use serde_json::{Value, json};

async fn serve(store: &str, http: &reqwest::Client) -> Served {
    let (served, ready) = process::serve(&["--store", store, "--log-format", "json"], http).await;
    let kind = store.split(':').next().unwrap();
    assert!(ready["store"].as_str().unwrap().starts_with(kind), "{ready}");
    served
}

fn sqlite_url(dir: &Path) -> String {
    format!("sqlite:{}", dir.join("covplan.db").display())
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
    // Queued until a job slot takes it (on PostgreSQL, the claim loop's), then running for 3 s.
    wait_for("the long job to run", async || {
        get(&http, format!("{base}/v1/plan-jobs/{long_id}")).await["status"] == "JOB_STATUS_RUNNING"
    })
    .await;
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
    assert_eq!(int(&end["state"]["visited"]), common::greedy_visits(&scenario, horizon));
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
    // A mission only this test drives, to see that a refused step changes nothing.
    post(&http, format!("{base}/v1/missions"), &json!({ "id": "q", "snapshot": json_snapshot(&start) }))
        .await;
    let mut quiet = start.clone();
    drive(&http, &base, "q", &mut quiet).await;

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
    // Calls that need the store fail with UNAVAILABLE (a shared store holds every read too) and change
    // nothing.
    let refused = http
        .post(format!("{base}/v1/missions"))
        .json(&json!({ "id": "n", "snapshot": json_snapshot(&start) }))
        .send()
        .await
        .unwrap();
    assert_eq!(refused.status(), 503);
    let body = json!({ "snapshot": json_snapshot(&quiet), "missionId": "q" });
    let refused = http.post(format!("{base}/v1/next-actions")).json(&body).send().await.unwrap();
    assert_eq!(refused.status(), 503);
    let read = http.get(format!("{base}/v1/missions/q")).send().await.unwrap();
    assert_eq!(read.status(), 503);
    assert_eq!(read.json::<Value>().await.unwrap()["error"]["code"], "UNAVAILABLE");
    // Stateless NextActions keeps working.
    let stateless = json!({ "snapshot": json_snapshot(&start) });
    assert_eq!(
        http.post(format!("{base}/v1/next-actions")).json(&stateless).send().await.unwrap().status(),
        200
    );

    proxy.restore();
    wait_for("readiness to come back", async || ready_status(&http, &base).await == 200).await;
    wait_for("gRPC health to say SERVING", async || health(ServingStatus::Serving).await).await;
    assert_eq!(get(&http, format!("{base}/v1/missions/q")).await["state"]["step"], 1);
    assert_eq!(http.get(format!("{base}/v1/missions/n")).send().await.unwrap().status(), 404);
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
