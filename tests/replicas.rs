//! Replicas sharing one PostgreSQL: three real `covplan serve` processes on 127.0.0.1 serve every
//! mission and plan job, whichever replica a call reaches; a replica killed with SIGKILL loses no
//! accepted work; and missions driven through all three at once end where one replica ends them.

mod common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::pg::PgSchema;
use common::process::{self, Served};
use common::rest::{drive, get, int, post, read_events, wait_for};
use common::server::{json_snapshot, pb_snapshot, sub_map};
use covplan::service::grpc::pb;
use serde_json::{Value, json};

/// A replica on `store`, holding its leases for 2 s (so that a dead one's work moves on quickly).
async fn replica(store: &str, http: &reqwest::Client) -> Served {
    let args = ["--store", store, "--store-lease", "2", "--log-format", "json"];
    let (served, ready) = process::serve(&args, http).await;
    assert!(ready["store"].as_str().unwrap().starts_with("postgres"), "{ready}");
    served
}

async fn three(store: &str, http: &reqwest::Client) -> Vec<Served> {
    let mut replicas = Vec::new();
    for _ in 0..3 {
        replicas.push(replica(store, http).await);
    }
    replicas
}

type Events = Arc<Mutex<Vec<(u64, Value)>>>;

/// Watches mission `id` on `base` (from the start, or after event `after`) in the background.
async fn watch(
    http: &reqwest::Client,
    base: &str,
    id: &str,
    after: Option<u64>,
) -> (Events, tokio::task::JoinHandle<()>) {
    let url = match after {
        Some(a) => format!("{base}/v1/missions/{id}/events?afterEventId={a}"),
        None => format!("{base}/v1/missions/{id}/events"),
    };
    let response = http.get(url).send().await.unwrap();
    assert_eq!(response.status(), 200);
    let seen: Events = Arc::default();
    (seen.clone(), tokio::spawn(read_events(response, seen)))
}

/// Mission `id`'s whole event log as `base` replays it (event 1 to `last`).
async fn log_of(http: &reqwest::Client, base: &str, id: &str, last: u64) -> Vec<Value> {
    let (seen, task) = watch(http, base, id, Some(0)).await;
    wait_for("the log", async || seen.lock().unwrap().len() as u64 >= last).await;
    task.abort();
    let events = seen.lock().unwrap().clone();
    let ids: Vec<u64> = events.iter().map(|(id, _)| *id).collect();
    assert_eq!(ids, (1..=last).collect::<Vec<_>>());
    events.into_iter().map(|(_, e)| e).collect()
}

/// The waypoints the log says were visited.
fn visited_set(log: &[Value]) -> std::collections::BTreeSet<u64> {
    log.iter()
        .flat_map(|e| e["newlyVisited"].as_array().cloned().unwrap_or_default())
        .map(|v| int(&v))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mission_created_on_one_replica_is_driven_on_another_and_watched_on_a_third() {
    let schema = PgSchema::new("replicas_any");
    let http = reqwest::Client::new();
    let replicas = three(&schema.url(), &http).await;
    let (a, b, c) = (&replicas[0].base, &replicas[1].base, &replicas[2].base);
    let start = pb_snapshot(&sub_map(0));
    post(&http, format!("{a}/v1/missions"), &json!({ "id": "m", "snapshot": json_snapshot(&start) })).await;
    let (seen, watcher) = watch(&http, c, "m", None).await;
    let mut fleet = start.clone();
    for base in [b, b, a, c, b, b] {
        drive(&http, base, "m", &mut fleet).await;
    }
    // Every replica answers with the same state, six steps in.
    let state = get(&http, format!("{b}/v1/missions/m")).await["state"].clone();
    assert_eq!(int(&state["step"]), 6);
    for base in [a, c] {
        assert_eq!(get(&http, format!("{base}/v1/missions/m")).await["state"], state);
    }
    let listed = get(&http, format!("{c}/v1/missions")).await;
    assert_eq!(listed["missions"][0]["id"], "m", "{listed}");
    // The watcher on C saw every step made on A and B, in order, ending at that state.
    wait_for("C's watcher to see six steps", async || seen.lock().unwrap().len() == 7).await;
    {
        let seen = seen.lock().unwrap();
        let ids: Vec<u64> = seen.iter().map(|(id, _)| *id).collect();
        assert_eq!(ids, (1..=7).collect::<Vec<_>>());
        assert_eq!(seen.last().unwrap().1, state);
    }
    // A reconnecting watcher on another replica resumes after the last event it saw.
    let (resumed, task) = watch(&http, a, "m", Some(4)).await;
    wait_for("the resumed watcher", async || resumed.lock().unwrap().len() == 3).await;
    task.abort();
    assert_eq!(resumed.lock().unwrap().iter().map(|(id, _)| *id).collect::<Vec<_>>(), [5, 6, 7]);
    // Deleted on A: C's watcher hears it, and B no longer finds the mission.
    assert_eq!(http.delete(format!("{a}/v1/missions/m")).send().await.unwrap().status(), 200);
    tokio::time::timeout(Duration::from_secs(10), watcher).await.expect("C's watcher ended").unwrap();
    assert_eq!(seen.lock().unwrap().last().unwrap().1["status"], "MISSION_STATUS_DELETED");
    let gone = http
        .post(format!("{b}/v1/next-actions"))
        .json(&json!({ "snapshot": json_snapshot(&fleet), "missionId": "m" }))
        .send()
        .await
        .unwrap();
    assert_eq!(gone.status(), 404);
    assert_eq!(http.get(format!("{c}/v1/missions/m")).send().await.unwrap().status(), 404);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_replicas_plan_job_and_simulation_finish_on_another() {
    let schema = PgSchema::new("replicas_kill");
    let http = reqwest::Client::new();
    let mut replicas = three(&schema.url(), &http).await;
    let scenario = sub_map(2);
    let start = pb_snapshot(&scenario);
    let job = json!({ "snapshot": json_snapshot(&start), "horizon": 20, "timeLimitMs": 4000, "seed": 3 });
    let job_id = post(&http, format!("{}/v1/plan-jobs", replicas[0].base), &job).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    // Whichever replica took the job runs it; find it by the process id in its lease.
    let mut owner = None;
    wait_for("a replica to take the job", async || {
        let owners = schema.texts(&format!("SELECT owner FROM {{schema}}.plan_jobs WHERE id = '{job_id}'"));
        owner = owners.into_iter().flatten().next();
        owner.is_some()
    })
    .await;
    let pid: u32 = owner.unwrap().split('/').nth(1).unwrap().parse().unwrap();
    let victim = replicas.iter().position(|r| r.child.id() == pid).expect("the job's replica is one of ours");
    let base = replicas[victim].base.clone();
    // Claimed (the lease is written first), then running once its slot and plan memory are taken.
    wait_for("the job to run", async || {
        get(&http, format!("{base}/v1/plan-jobs/{job_id}")).await["status"] == "JOB_STATUS_RUNNING"
    })
    .await;
    // A simulated mission on the same replica, which holds it by lease too.
    let horizon = 40;
    let sim = json!({
        "id": "sim", "snapshot": json_snapshot(&start), "controller": "CONTROLLER_GREEDY",
        "simulate": { "tickHz": 10.0, "horizon": horizon },
    });
    post(&http, format!("{base}/v1/missions"), &sim).await;
    wait_for("the simulation to get going", async || {
        int(&get(&http, format!("{base}/v1/missions/sim")).await["state"]["step"]) >= 5
    })
    .await;
    let survivor = replicas[(victim + 1) % 3].base.clone();
    let (seen, watcher) = watch(&http, &survivor, "sim", None).await;
    drop(replicas.remove(victim)); // SIGKILL
    // Another replica takes both over when the leases run out: the job runs again and ends with a plan,
    // the simulation replays to its stored step and completes where an uninterrupted run does.
    wait_for("the job to finish elsewhere", async || {
        get(&http, format!("{survivor}/v1/plan-jobs/{job_id}")).await["result"].is_object()
    })
    .await;
    tokio::time::timeout(Duration::from_secs(60), watcher).await.expect("the simulation ended").unwrap();
    let end = get(&http, format!("{survivor}/v1/missions/sim")).await["state"].clone();
    assert_eq!(end["status"], "MISSION_STATUS_COMPLETED");
    assert_eq!(int(&end["step"]), u64::from(horizon));
    assert_eq!(int(&end["visited"]), common::greedy_visits(&scenario, horizon));
    // The watcher saw every step once, across the takeover.
    let steps: Vec<u64> = seen.lock().unwrap().iter().map(|(_, e)| int(&e["step"])).collect();
    assert!(steps.windows(2).all(|w| w[1] == w[0] + 1), "{steps:?}");
    assert_eq!(steps.last(), Some(&u64::from(horizon)));
    let log = log_of(&http, &replicas[0].base, "sim", int(&end["eventId"])).await;
    assert_eq!(log.last().unwrap(), &end);
}

/// Drives mission `id` for `steps` NextActions calls, the call `s` through `bases[(first + s) % n]`;
/// returns the snapshots it sent.
async fn drive_through(
    http: &reqwest::Client,
    bases: &[String],
    first: usize,
    id: &str,
    start: &pb::Snapshot,
    steps: usize,
) -> Vec<pb::Snapshot> {
    let mut fleet = start.clone();
    let mut sent = Vec::new();
    for s in 0..steps {
        sent.push(fleet.clone());
        drive(http, &bases[(first + s) % bases.len()], id, &mut fleet).await;
    }
    sent
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_clients_through_three_replicas_end_where_one_replica_ends() {
    let schema = PgSchema::new("replicas_eight");
    let http = reqwest::Client::new();
    let replicas = three(&schema.url(), &http).await;
    let bases: Vec<String> = replicas.iter().map(|r| r.base.clone()).collect();
    // One replica on an embedded store, which keeps event logs as the shared one does.
    let dir = tempfile::tempdir().unwrap();
    let sqlite = format!("sqlite:{}", dir.path().join("covplan.db").display());
    let (single, _) = process::serve(&["--store", &sqlite], &http).await;
    let one = vec![single.base.clone()];
    let steps = 12;
    let starts: Vec<pb::Snapshot> = (0..8).map(|i| pb_snapshot(&sub_map(i))).collect();
    let create = async |base: &str, id: &str, start: &pb::Snapshot| {
        post(&http, format!("{base}/v1/missions"), &json!({ "id": id, "snapshot": json_snapshot(start) }))
            .await;
    };
    // Eight clients at once, each driving its own mission through all three replicas in turn.
    let mut clients = Vec::new();
    for (i, start) in starts.iter().enumerate() {
        let id = format!("client-{i}");
        create(&bases[i % 3], &id, start).await;
        let (http, bases, start) = (http.clone(), bases.clone(), start.clone());
        clients.push(tokio::spawn(async move { drive_through(&http, &bases, i, &id, &start, steps).await }));
    }
    let mut sent = Vec::new();
    for c in clients {
        sent.push(c.await.unwrap());
    }
    // The same calls, one client after another, on one replica.
    for (i, start) in starts.iter().enumerate() {
        let id = format!("client-{i}");
        create(&one[0], &id, start).await;
        assert_eq!(drive_through(&http, &one, 0, &id, start, steps).await, sent[i], "client {i} diverged");
    }
    for i in 0..8 {
        let id = format!("client-{i}");
        let shared = get(&http, format!("{}/v1/missions/{id}", bases[(i + 1) % 3])).await["state"].clone();
        let alone = get(&http, format!("{}/v1/missions/{id}", one[0])).await["state"].clone();
        assert_eq!(shared, alone, "{id}");
        let last = int(&alone["eventId"]);
        let (shared_log, alone_log) =
            (log_of(&http, &bases[i % 3], &id, last).await, log_of(&http, &one[0], &id, last).await);
        assert_eq!(visited_set(&shared_log), visited_set(&alone_log), "{id}");
    }
    // Two ground stations driving one mission at once through two replicas: every step counts once, and
    // the visited set is the one replica's of the same snapshots.
    let both: Vec<pb::Snapshot> = sent[0].clone();
    create(&bases[0], "both", &starts[0]).await;
    create(&one[0], "both", &starts[0]).await;
    let (half_a, half_b) = both.split_at(both.len() / 2);
    let station = |base: String, snapshots: Vec<pb::Snapshot>| {
        let http = http.clone();
        tokio::spawn(async move {
            for s in snapshots {
                let body = json!({ "snapshot": json_snapshot(&s), "missionId": "both" });
                post(&http, format!("{base}/v1/next-actions"), &body).await;
            }
        })
    };
    let (x, y) = (station(bases[1].clone(), half_a.to_vec()), station(bases[2].clone(), half_b.to_vec()));
    x.await.unwrap();
    y.await.unwrap();
    for s in &both {
        post(
            &http,
            format!("{}/v1/next-actions", one[0]),
            &json!({ "snapshot": json_snapshot(s), "missionId": "both" }),
        )
        .await;
    }
    let shared = get(&http, format!("{}/v1/missions/both", bases[0])).await["state"].clone();
    let alone = get(&http, format!("{}/v1/missions/both", one[0])).await["state"].clone();
    assert_eq!(int(&shared["step"]), both.len() as u64);
    for field in ["step", "visited", "remaining", "coverage", "eventId"] {
        assert_eq!(shared[field], alone[field], "{field}");
    }
    let last = int(&alone["eventId"]);
    let (shared_log, alone_log) =
        (log_of(&http, &bases[0], "both", last).await, log_of(&http, &one[0], "both", last).await);
    assert_eq!(visited_set(&shared_log), visited_set(&alone_log));
}
