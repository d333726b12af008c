//! The dashboard in a real browser: Debian's headless Chromium driven over WebDriver (chromedriver,
//! through fantoccini) against `covplan serve --demo` processes on 127.0.0.1. The tests check what the
//! page shows (its structure and the numbers in it), not pixels.
//!
//! `COVPLAN_SCREENSHOT=docs/dashboard.png cargo test --release --test dashboard` also saves the mission
//! view's screenshot that the README shows.

mod common;

use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::process::{self, Served};
use common::rest::post;
use common::server::{json_snapshot, pb_snapshot};
use fantoccini::{Client, ClientBuilder};
use serde_json::{Value, json};

/// Chromium behind chromedriver, with a fresh profile; both stop when dropped.
struct Browser {
    driver: Child,
    client: Option<Client>,
    _profile: tempfile::TempDir,
}

impl Drop for Browser {
    fn drop(&mut self) {
        // chromedriver and the Chromium it started share a process group of their own: all of it goes,
        // also when a failed test never closed its session.
        let group = format!("-{}", self.driver.id());
        let _ = Command::new("kill").args(["-KILL", "--", &group]).status();
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

impl Browser {
    async fn start() -> Self {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let driver = Command::new("chromedriver")
            .arg(format!("--port={port}"))
            .process_group(0)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver (.ci/run installs Debian's chromium and chromium-driver)");
        let start = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(start.elapsed() < Duration::from_secs(20), "chromedriver did not start");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let profile = tempfile::tempdir().unwrap();
        let args = json!([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--window-size=1280,1100",
            format!("--user-data-dir={}", profile.path().display()),
        ]);
        let mut caps = serde_json::Map::new();
        caps.insert("goog:chromeOptions".into(), json!({ "binary": "/usr/bin/chromium", "args": args }));
        caps.insert("goog:loggingPrefs".into(), json!({ "browser": "ALL" }));
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        let client = ClientBuilder::new(connector)
            .capabilities(caps)
            .connect(&format!("http://127.0.0.1:{port}"))
            .await
            .expect("a Chromium session");
        Self { driver, client: Some(client), _profile: profile }
    }

    fn client(&self) -> &Client {
        self.client.as_ref().unwrap()
    }

    /// Runs `script` (a function body that returns a value) in the page.
    async fn js(&self, script: &str) -> Value {
        self.client().execute(script, Vec::new()).await.unwrap_or_else(|e| panic!("{script}: {e}"))
    }

    /// Waits until `script` returns true in the page.
    async fn until(&self, what: &str, script: &str) {
        let start = Instant::now();
        while self.js(script).await != Value::Bool(true) {
            let errors = self.js("return window.covplanErrors || []").await;
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "timed out waiting for {what}; page errors {errors}"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Waits until mission `id` is in the page's list.
    async fn until_listed(&self, id: &str) {
        let script = format!("return !!document.querySelector('#mission-table tr[data-mission=\"{id}\"]')");
        self.until(&format!("mission {id} in the list"), &script).await;
    }

    /// Waits until the mission view shows mission `id`.
    async fn until_open(&self, id: &str) {
        let script = format!("return document.getElementById('mission-id').textContent === '{id}'");
        self.until(&format!("mission {id}'s view"), &script).await;
    }

    async fn text(&self, id: &str) -> String {
        self.js(&format!("return document.getElementById('{id}').textContent"))
            .await
            .as_str()
            .unwrap()
            .to_string()
    }

    /// Sets form field `id` to `value` as a user would (the value, then a change event).
    async fn set(&self, id: &str, value: &str) {
        let now = self
            .js(&format!(
                "const e = document.getElementById('{id}'); e.value = {value:?}; \
                 e.dispatchEvent(new Event('change')); return e.value"
            ))
            .await;
        // A select without that option takes no value: the test would go on with another.
        assert_eq!(now, value, "#{id} has no choice {value:?}");
    }

    /// The browser console's errors so far (chromedriver's log of the page: script errors, failed loads).
    async fn console_errors(&self) -> Vec<Value> {
        let log = self.client().issue_cmd(BrowserLog).await.expect("the browser log");
        log.as_array().cloned().unwrap_or_default().into_iter().filter(|e| e["level"] == "SEVERE").collect()
    }

    async fn close(mut self) {
        if let Some(client) = self.client.take() {
            let _ = client.close().await;
        }
    }
}

/// chromedriver's `POST /session/{id}/se/log` for the browser's console.
#[derive(Debug)]
struct BrowserLog;

impl fantoccini::wd::WebDriverCompatibleCommand for BrowserLog {
    fn endpoint(&self, base: &url::Url, session: Option<&str>) -> Result<url::Url, url::ParseError> {
        base.join(&format!("session/{}/se/log", session.unwrap_or_default()))
    }

    fn method_and_body(&self, _: &url::Url) -> (http::Method, Option<String>) {
        (http::Method::POST, Some(r#"{"type": "browser"}"#.into()))
    }
}

async fn number(b: &Browser, id: &str) -> f64 {
    let text = b.text(id).await;
    text.trim_end_matches([' ', '%']).trim().parse().unwrap_or_else(|_| panic!("#{id} is `{text}`"))
}

async fn demo(extra: &[&str], http: &reqwest::Client) -> Served {
    let mut args = vec!["--demo", "--store", "memory"];
    args.extend_from_slice(extra);
    process::serve(&args, http).await.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_moves_live_and_missions_and_plan_jobs_are_made_from_the_page() {
    let http = reqwest::Client::new();
    let server = demo(&[], &http).await;
    let browser = Browser::start().await;
    browser.client().goto(&format!("{}/ui/", server.base)).await.unwrap();

    // The demo mission is listed and opens; its step and coverage advance from the event stream.
    browser.until_listed("demo").await;
    browser.until_open("demo").await;
    let (step, coverage) = (number(&browser, "step").await, number(&browser, "coverage").await);
    browser
        .until(
            "the step to advance",
            &format!("return Number(document.getElementById('step').textContent) > {step}"),
        )
        .await;
    browser
        .until(
            "coverage to grow",
            &format!("return parseFloat(document.getElementById('coverage').textContent) > {coverage}"),
        )
        .await;
    // The map is drawn (edges, waypoints and robots on the canvas) and animates.
    let painted = browser
        .js("const c = document.getElementById('map'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; \
             let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n")
        .await;
    assert!(painted.as_u64().unwrap() > 5000, "{painted} painted pixels");
    browser.until("frames to be drawn", "return window.covplanDashboard.fps > 0").await;
    // Hovering a robot shows its candidates with the model's probabilities.
    browser
        .js("const c = document.getElementById('map'), r = c.getBoundingClientRect(); \
             const p = window.covplanDashboard.robotPoints()[0]; \
             c.dispatchEvent(new MouseEvent('mousemove', { clientX: r.left + p[0] * r.width / c.width, \
               clientY: r.top + p[1] * r.height / c.height })); return true")
        .await;
    browser
        .until(
            "a robot's candidates",
            "return document.getElementById('robot-tip').textContent.includes('candidates ')",
        )
        .await;
    let tip = browser.text("robot-tip").await;
    assert!(tip.contains('%') && tip.contains('→'), "{tip}");
    // Every colour has a legend entry, and the chart names its axes.
    let legend = browser.js("return document.querySelectorAll('#mission-view .legend li').length").await;
    assert_eq!(legend, 7);

    // A simulated mission made from the page appears and progresses.
    browser.set("create-site", "mission:demo").await;
    browser.set("create-controller", "CONTROLLER_GREEDY").await;
    browser.set("create-robots", "4").await;
    browser.set("create-steps", "40").await;
    browser.set("create-hz", "10").await;
    browser.js("document.querySelector('#create-form button').click(); return true").await;
    browser
        .until(
            "the new mission",
            "return document.getElementById('create-result').textContent.startsWith('created ')",
        )
        .await;
    let created = browser.text("create-result").await.trim_start_matches("created ").to_string();
    browser.until_listed(&created).await;
    browser.until_open(&created).await;
    browser.until("it to progress", "return Number(document.getElementById('step').textContent) >= 3").await;
    let robots = http.get(format!("{}/v1/missions/{created}", server.base)).send().await.unwrap();
    let robots: Value = robots.json().await.unwrap();
    assert_eq!(robots["controller"], "CONTROLLER_GREEDY");
    assert_eq!(robots["state"]["robots"].as_array().unwrap().len(), 4);

    // An exploration mission made on a shipped site: what its robots have not discovered yet is drawn
    // as undiscovered, and the known part grows as they move.
    browser.set("create-site", "site:city").await;
    browser.set("create-task", "TASK_EXPLORATION").await;
    browser.set("create-steps", "60").await;
    browser.js("document.getElementById('create-result').textContent = ''; return true").await;
    browser.js("document.querySelector('#create-form button').click(); return true").await;
    browser
        .until(
            "the exploration mission",
            "return document.getElementById('create-result').textContent.startsWith('created ')",
        )
        .await;
    let exploring = browser.text("create-result").await.trim_start_matches("created ").to_string();
    browser.until_open(&exploring).await;
    browser.until("discoveries", "return (window.covplanDashboard.discovered || new Set()).size > 0").await;
    let first = browser.js("return window.covplanDashboard.discovered.size").await.as_u64().unwrap();
    browser
        .until("the known part to grow", &format!("return window.covplanDashboard.discovered.size > {first}"))
        .await;
    let (known, total) = (
        browser.js("return window.covplanDashboard.discovered.size").await.as_u64().unwrap(),
        browser.js("return window.covplanDashboard.site.waypoints.length").await.as_u64().unwrap(),
    );
    assert!(known < total, "{known} of {total} waypoints known after a few steps");
    browser.set("create-task", "TASK_COVERAGE").await;

    // A plan job's walks are drawn, one colour per robot, with a legend.
    browser.js("location.hash = '#jobs'; return true").await;
    browser.until("the jobs view", "return !document.getElementById('jobs').hidden").await;
    browser.until("the site choices", "return document.getElementById('job-site').options.length > 0").await;
    browser.set("job-site", "mission:demo").await;
    browser.set("job-horizon", "10").await;
    browser.set("job-time", "0.5").await;
    browser.js("document.querySelector('#job-form button').click(); return true").await;
    browser
        .until("the walks", "return Number(document.getElementById('walks').dataset.walks || 0) > 0")
        .await;
    let walks = browser.js("return Number(document.getElementById('walks').dataset.walks)").await;
    assert_eq!(walks, 10, "the demo's ten robots");
    assert_eq!(browser.js("return document.querySelectorAll('#walk-legend li').length").await, 10);
    let status =
        browser.js("return document.querySelector('#job-table tbody tr td:nth-child(2)').textContent").await;
    assert!(["completed", "time-limit"].contains(&status.as_str().unwrap()), "{status}");

    // Models and the service view.
    browser.js("location.hash = '#models'; return true").await;
    browser.until("the models", "return document.querySelectorAll('#model-table tbody tr').length > 0").await;
    browser.js("location.hash = '#service'; return true").await;
    browser
        .until("the service facts", "return document.querySelectorAll('#service-facts dt').length >= 5")
        .await;
    let facts = browser.text("service-facts").await;
    assert!(facts.contains("readiness") && facts.contains("ready"), "{facts}");

    // Back on the demo: the page's weight, and the screenshot for the README when asked for.
    browser.js("location.hash = '#missions'; return true").await;
    browser
        .js("document.querySelector('#mission-table tr[data-mission=\"demo\"]').click(); return true")
        .await;
    browser.until_open("demo").await;
    let weight = browser
        .js("const n = performance.getEntriesByType('navigation')[0]; \
             return performance.getEntriesByType('resource').filter((r) => r.name.includes('/ui/')) \
               .reduce((sum, r) => sum + r.transferSize, n.transferSize)")
        .await;
    eprintln!("first load: {weight} bytes transferred (page, script, style)");
    assert!(weight.as_f64().unwrap() < 100_000.0, "the page weighs {weight} bytes");
    if let Ok(path) = std::env::var("COVPLAN_SCREENSHOT") {
        tokio::time::sleep(Duration::from_secs(4)).await;
        browser.js("window.scrollTo(0, 0); return true").await;
        let png = browser.client().screenshot().await.unwrap();
        std::fs::write(&path, png).unwrap();
        eprintln!("screenshot written to {path}");
    }
    let errors = browser.js("return window.covplanErrors").await;
    assert_eq!(errors, json!([]), "page errors");
    assert_eq!(browser.console_errors().await, Vec::<Value>::new(), "console errors");
    browser.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_the_page_asks_for_it_and_keeps_it_for_the_session_only() {
    let http = reqwest::Client::new();
    let dir = tempfile::tempdir().unwrap();
    let token = "dashboard-token-0123456789";
    std::fs::write(dir.path().join("token"), token).unwrap();
    let token_file = dir.path().join("token").display().to_string();
    let server = demo(&["--auth-token-file", &token_file], &http).await;
    let browser = Browser::start().await;
    browser.client().goto(&format!("{}/ui/", server.base)).await.unwrap();
    browser.until("the login", "return !document.getElementById('login').hidden").await;
    assert_eq!(browser.js("return document.getElementById('missions').hidden").await, true);
    browser.set("token", "not-the-token").await;
    browser.js("document.querySelector('#login-form button').click(); return true").await;
    browser
        .until("the refusal", "return document.getElementById('login-error').textContent.includes('refused')")
        .await;
    browser.set("token", token).await;
    browser.js("document.querySelector('#login-form button').click(); return true").await;
    browser.until("the login to go", "return document.getElementById('login').hidden").await;
    browser.until_listed("demo").await;
    // The event stream goes through fetch with the header: the demo moves here too.
    browser.until_open("demo").await;
    let step = number(&browser, "step").await;
    browser
        .until(
            "the step to advance",
            &format!("return Number(document.getElementById('step').textContent) > {step}"),
        )
        .await;
    assert_eq!(browser.js("return localStorage.length").await, 0, "nothing outlives the session");
    assert_eq!(browser.js("return sessionStorage.getItem('covplan-token')").await, token);
    browser.close().await;
}

/// The frame rate on the 100-robot, 5659-waypoint exploration map at 10 events per second, exploring (so
/// that every event that discovers waypoints redraws the whole map); printed, not asserted: the machine
/// is shared.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hundred_robots_on_the_large_map_animate() {
    let http = reqwest::Client::new();
    let server = demo(&[], &http).await;
    let scenario = common::bench_scenarios("arl-explorefull-100r", 1).remove(0);
    let snapshot = pb_snapshot(&scenario);
    let body = json!({
        "id": "large", "snapshot": json_snapshot(&snapshot), "task": "TASK_EXPLORATION",
        "controller": "CONTROLLER_GREEDY",
        "simulate": { "tickHz": 10.0, "horizon": 2000 },
    });
    post(&http, format!("{}/v1/missions", server.base), &body).await;
    let browser = Browser::start().await;
    browser.client().goto(&format!("{}/ui/", server.base)).await.unwrap();
    browser.until_listed("large").await;
    browser
        .js("document.querySelector('#mission-table tr[data-mission=\"large\"]').click(); return true")
        .await;
    browser.until_open("large").await;
    browser.until("steps", "return Number(document.getElementById('step').textContent) >= 5").await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    let fps = browser.js("return window.covplanDashboard.fps").await;
    let waypoints = browser.js("return window.covplanDashboard.view.xy.length").await;
    let robots = browser.js("return window.covplanDashboard.to.size").await;
    eprintln!("{robots} robots on {waypoints} waypoints at 10 events/s: {fps} frames per second");
    assert_eq!(robots, 100);
    assert!(fps.as_f64().unwrap() > 0.0);
    assert_eq!(browser.js("return window.covplanErrors").await, json!([]));
    assert_eq!(browser.console_errors().await, Vec::<Value>::new(), "console errors");
    browser.close().await;
}
