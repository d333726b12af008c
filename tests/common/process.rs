//! `covplan serve` as a real child process on a free port of 127.0.0.1, for the tests that kill it,
//! signal it or restart it on the same store.

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use serde_json::Value;

/// A running server; killed (SIGKILL) when dropped.
pub(crate) struct Served {
    pub(crate) child: Child,
    pub(crate) base: String,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `covplan serve --addr <free port> ARGS...` and waits until `/readyz` answers 200; returns the
/// server and that answer.
pub(crate) async fn serve(args: &[&str], http: &reqwest::Client) -> (Served, Value) {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let child = Command::new(env!("CARGO_BIN_EXE_covplan"))
        .args(["serve", "--addr", &format!("127.0.0.1:{port}")])
        .args(args)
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
            return (served, body);
        }
        assert!(start.elapsed() < Duration::from_secs(60), "the server never became ready");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
