//! REST calls, mission drives and Server-Sent Events as the multi-process tests make them.

use std::time::{Duration, Instant};

use covplan::service::grpc::pb;
use serde_json::{Value, json};

use super::server::json_snapshot;

/// A proto3 JSON integer (64-bit ones are strings).
pub(crate) fn int(v: &Value) -> u64 {
    v.as_u64()
        .or_else(|| v.as_str().and_then(|s| s.parse().ok()))
        .unwrap_or_else(|| panic!("not an integer: {v}"))
}

pub(crate) async fn get(http: &reqwest::Client, url: String) -> Value {
    let r = http.get(&url).send().await.unwrap();
    assert_eq!(r.status(), 200, "GET {url}");
    r.json().await.unwrap()
}

pub(crate) async fn post(http: &reqwest::Client, url: String, body: &Value) -> Value {
    let r = http.post(&url).json(body).send().await.unwrap();
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!(status, 200, "POST {url}: {body}");
    body
}

/// One NextActions call for the mission; then moves the robots of `snapshot` where it said.
pub(crate) async fn drive(http: &reqwest::Client, base: &str, mission: &str, snapshot: &mut pb::Snapshot) {
    let body = json!({ "snapshot": json_snapshot(snapshot), "missionId": mission });
    let answer = post(http, format!("{base}/v1/next-actions"), &body).await;
    for action in answer["actions"].as_array().unwrap() {
        let robot = int(&action["robot"]);
        let next = int(&action["nextWaypoint"]);
        snapshot.robots.iter_mut().find(|r| r.id == robot).unwrap().waypoint = next;
    }
}

pub(crate) async fn wait_for(what: &str, mut done: impl AsyncFnMut() -> bool) {
    let start = Instant::now();
    while !done().await {
        assert!(start.elapsed() < Duration::from_secs(90), "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Reads the Server-Sent Events of `response` as `(id, data)` into `into` until the stream ends (the
/// server went away) or an event says the mission is no longer active.
pub(crate) async fn read_events(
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
