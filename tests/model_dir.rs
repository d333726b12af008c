//! `serve --model-dir`: packaged models served by name and version beside the shipped ones, read again on
//! SIGHUP and on ReloadModels while clients keep calling, without a failed request; a model that does not
//! load is reported and the others are served (one served before stays served).

mod common;

use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::{Duration, Instant};

use common::process::serve;
use common::server::{json_snapshot, pb_snapshot, sub_map};
use serde_json::{Value, json};

/// A packaged model directory (as `covplan package` writes one) made from a shipped model's files.
fn package(shipped: &str, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    let from = Path::new(env!("CARGO_MANIFEST_DIR")).join("models").join(shipped);
    for file in ["config.json", "model.safetensors", "manifest.json"] {
        std::fs::copy(from.join(file), to.join(file)).unwrap();
    }
}

async fn models(http: &reqwest::Client, base: &str) -> Value {
    http.get(format!("{base}/v1/models")).send().await.unwrap().json().await.unwrap()
}

fn version_of(list: &Value, name: &str) -> Vec<String> {
    list["models"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["name"] == name)
        .map(|m| m["version"].as_str().unwrap().to_string())
        .collect()
}

async fn next_actions(http: &reqwest::Client, base: &str, body: &Value) -> Value {
    let r = http.post(format!("{base}/v1/next-actions")).json(body).send().await.unwrap();
    let status = r.status();
    let answer: Value = r.json().await.unwrap();
    assert_eq!(status, 200, "{answer}");
    answer
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn packaged_models_are_served_after_sighup_without_a_failed_request() {
    let repo = tempfile::tempdir().unwrap();
    let http = reqwest::Client::new();
    let (served, _) =
        serve(&["--store", "memory", "--model-dir", repo.path().to_str().unwrap()], &http).await;
    let base = served.base.clone();
    let shipped = models(&http, &base).await;
    assert!(version_of(&shipped, "fleet-a").is_empty());
    let linear_version = version_of(&shipped, "coverage-linear19").remove(0);

    // Clients calling all along: the default model, then the new ones once they are served.
    let snapshot = json_snapshot(&pb_snapshot(&sub_map(0)));
    let (stop, calls, failures) =
        (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU32::new(0)), Arc::new(AtomicU32::new(0)));
    let mut load = Vec::new();
    for _ in 0..3 {
        let (http, base, snapshot) = (http.clone(), base.clone(), snapshot.clone());
        let (stop, calls, failures) = (stop.clone(), calls.clone(), failures.clone());
        load.push(tokio::spawn(async move {
            while !stop.load(Ordering::SeqCst) {
                let body = json!({ "snapshot": snapshot });
                let r = http.post(format!("{base}/v1/next-actions")).json(&body).send().await;
                calls.fetch_add(1, Ordering::SeqCst);
                if !r.is_ok_and(|r| r.status() == 200) {
                    failures.fetch_add(1, Ordering::SeqCst);
                }
            }
        }));
    }

    // A flat package, two version directories and a broken one; then SIGHUP.
    package("coverage-linear19", &repo.path().join("fleet-a"));
    package("coverage-linear19", &repo.path().join("fleet-b").join("1"));
    package("coverage-nl19", &repo.path().join("fleet-b").join("2"));
    package("coverage-nl19", &repo.path().join("broken"));
    std::fs::write(repo.path().join("broken").join("config.json"), "{").unwrap();
    let hup = Command::new("kill").args(["-HUP", &served.child.id().to_string()]).status().unwrap();
    assert!(hup.success());
    let start = Instant::now();
    let list = loop {
        let list = models(&http, &base).await;
        if !version_of(&list, "fleet-a").is_empty() {
            break list;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "SIGHUP loaded nothing: {}", list["loadErrors"]);
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    // The flat package's version is its weights' hash (the shipped model's, same weights); the version
    // directories' are their names.
    assert_eq!(version_of(&list, "fleet-a"), std::slice::from_ref(&linear_version));
    assert_eq!(version_of(&list, "fleet-b"), ["1", "2"]);
    let errors = list["loadErrors"].as_array().unwrap();
    assert_eq!(errors.len(), 1, "{errors:?}");
    assert_eq!(errors[0]["model"], "broken");
    assert!(errors[0]["error"].as_str().unwrap().contains("broken/config.json"), "{errors:?}");

    // Requests name a model, or a version of it; the latest by default. The package answers exactly as
    // the shipped model with the same weights.
    let ask = |model: &str| json!({ "snapshot": snapshot, "model": model });
    let a = next_actions(&http, &base, &ask("fleet-a")).await;
    assert_eq!(
        (a["model"].as_str(), a["modelVersion"].as_str()),
        (Some("fleet-a"), Some(linear_version.as_str()))
    );
    let reference = next_actions(&http, &base, &ask("coverage-linear19")).await;
    assert_eq!(a["actions"], reference["actions"]);
    assert_eq!(next_actions(&http, &base, &ask("fleet-b")).await["modelVersion"], "2");
    let one = next_actions(&http, &base, &ask("fleet-b@1")).await;
    assert_eq!(one["modelVersion"], "1");
    assert_eq!(one["actions"], reference["actions"]);
    let unknown = http.post(format!("{base}/v1/next-actions")).json(&ask("fleet-b@9")).send().await.unwrap();
    assert_eq!(unknown.status(), 400);

    // ReloadModels with fleet-a's weights gone: reported, and still served from before.
    std::fs::remove_file(repo.path().join("fleet-a").join("model.safetensors")).unwrap();
    let r = http.post(format!("{base}/v1/models/reload")).json(&json!({})).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let reloaded: Value = r.json().await.unwrap();
    assert_eq!(version_of(&reloaded, "fleet-a"), [linear_version]);
    let failed: Vec<&str> =
        reloaded["loadErrors"].as_array().unwrap().iter().map(|e| e["model"].as_str().unwrap()).collect();
    assert_eq!(failed, ["broken", "fleet-a"]);
    assert_eq!(next_actions(&http, &base, &ask("fleet-a")).await["model"], "fleet-a");

    stop.store(true, Ordering::SeqCst);
    for task in load {
        task.await.unwrap();
    }
    assert!(calls.load(Ordering::SeqCst) > 10, "the clients hardly ran");
    assert_eq!(failures.load(Ordering::SeqCst), 0, "requests failed during the reloads");
}

/// A packaged model of fresh weights over `features`, trained for coverage.
fn package_random(features: covplan::gnn::FeatureSet, to: &Path) {
    use covplan::gnn::{Architecture, GnnConfig, random_tensors, save_model_dir};
    let cfg = GnnConfig { latent: 8, ..GnnConfig::paper(Architecture::NonLinear, 3) }.with_features(features);
    save_model_dir(to, &cfg, &random_tensors(&cfg, 5).unwrap()).unwrap();
    std::fs::write(to.join("manifest.json"), r#"{"task": "coverage"}"#).unwrap();
}

/// Probabilities of every robot's candidates in a NextActions answer.
fn probabilities(answer: &Value) -> Vec<f32> {
    let actions = answer["actions"].as_array().unwrap();
    // JSON writes an f32 in its shortest form, which reads back to the same f32.
    let candidates = actions.iter().flat_map(|a| a["candidates"].as_array().unwrap().iter());
    candidates.map(|c| c["probability"].as_f64().unwrap_or(0.0) as f32).collect()
}

/// NextActions' `moves_left` reaches a `clock` model, over both transports, and changes nothing for a
/// model without the clock; ListModels says which features a model reads.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn moves_left_reaches_a_clock_model_and_no_other() {
    use covplan::gnn::FeatureSet;
    use covplan::service::messages::pb;
    let repo = tempfile::tempdir().unwrap();
    package_random(FeatureSet::Clock, &repo.path().join("timed"));
    package_random(FeatureSet::Territory, &repo.path().join("untimed"));
    let http = reqwest::Client::new();
    let (served, _) =
        serve(&["--store", "memory", "--model-dir", repo.path().to_str().unwrap()], &http).await;
    let base = served.base.clone();
    let list = models(&http, &base).await;
    let features = |name: &str| {
        list["models"].as_array().unwrap().iter().find(|m| m["name"] == name).unwrap()["features"].clone()
    };
    assert_eq!((features("timed"), features("untimed")), (json!("clock"), json!("territory")));
    assert_eq!(features("coverage-nl19"), json!("paper"));

    let snapshot = json_snapshot(&pb_snapshot(&sub_map(0)));
    let ask = |model: &str, moves_left: Option<u32>| match moves_left {
        Some(m) => json!({ "snapshot": snapshot, "model": model, "movesLeft": m }),
        None => json!({ "snapshot": snapshot, "model": model }),
    };
    for model in ["timed", "untimed"] {
        let far = probabilities(&next_actions(&http, &base, &ask(model, None)).await);
        let also_far = probabilities(&next_actions(&http, &base, &ask(model, Some(400))).await);
        let near = probabilities(&next_actions(&http, &base, &ask(model, Some(2))).await);
        assert_eq!(far, also_far, "{model}: 400 moves left is as far as not knowing");
        assert_eq!(far == near, model == "untimed", "{model}: 2 moves left against none");
    }

    // gRPC carries the field as REST does.
    let addr = base.trim_start_matches("http://").parse().unwrap();
    let mut grpc = common::server::grpc(addr).await;
    let request = |moves_left| pb::NextActionsRequest {
        snapshot: Some(pb_snapshot(&sub_map(0))),
        model: Some("timed".into()),
        moves_left,
        ..Default::default()
    };
    let grpc_near = grpc.next_actions(request(Some(2))).await.unwrap().into_inner();
    let rest_near = next_actions(&http, &base, &ask("timed", Some(2))).await;
    let grpc_probabilities: Vec<f32> =
        grpc_near.actions.iter().flat_map(|a| a.candidates.iter().map(|c| c.probability)).collect();
    assert_eq!(grpc_probabilities, probabilities(&rest_near));
}
