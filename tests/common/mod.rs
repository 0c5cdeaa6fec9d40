//! Shared helpers of the integration tests: a real server on port 0.
#![allow(dead_code)]

use portloc::config::Config;
use portloc::http::Application;
use std::path::{Path, PathBuf};

pub struct TestApp {
    pub addr: std::net::SocketAddr,
    pub base: String,
    pub client: reqwest::Client,
    pub _dir: tempfile::TempDir,
    /// Where the Modbus face listens, when the config turned it on.
    pub modbus_addr: Option<std::net::SocketAddr>,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
}

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    /// POSTs `body` as `application/json` to `path`.
    pub async fn post_json(&self, path: &str, body: impl Into<reqwest::Body>) -> reqwest::Response {
        self.client
            .post(self.url(path))
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap()
    }

    /// POSTs a job to `/v1/jobs`, with an `Idempotency-Key` when given.
    pub async fn post_job(&self, job: &serde_json::Value, key: Option<&str>) -> reqwest::Response {
        let mut req = self.client.post(self.url("/v1/jobs")).json(job);
        if let Some(k) = key {
            req = req.header("idempotency-key", k);
        }
        req.send().await.unwrap()
    }

    /// Polls `GET /v1/jobs/{id}` until the job has finished (succeeded,
    /// failed or cancelled), with a deadline of 120 s; returns the job.
    pub async fn poll_job(&self, id: &str) -> serde_json::Value {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
        loop {
            let v: serde_json::Value = self
                .client
                .get(self.url(&format!("/v1/jobs/{id}")))
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            let s = v["status"].as_str().unwrap_or("");
            if ["succeeded", "failed", "cancelled"].contains(&s) {
                return v;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "job {id} did not finish: {v}"
            );
            // the poll interval, not a wait for a result
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
    }
}

impl Drop for TestApp {
    fn drop(&mut self) {
        if let Some(s) = self.shutdown.take() {
            let _ = s.send(());
        }
    }
}

/// Starts the real service on a free port with a fresh data dir.
pub async fn spawn_app_with(mut f: impl FnMut(&mut Config)) -> TestApp {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut cfg = Config {
        addr: "127.0.0.1:0".parse().unwrap(),
        data_dir: dir.path().to_path_buf(),
        ..Config::default()
    };
    f(&mut cfg);
    let app = Application::build(cfg).await.expect("the service starts");
    let addr = app.local_addr();
    let modbus_addr = app.modbus_addr();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(app.run_until(async move {
        let _ = rx.await;
    }));
    TestApp {
        addr,
        base: format!("http://{addr}"),
        client: reqwest::Client::builder().build().unwrap(),
        _dir: dir,
        modbus_addr,
        shutdown: Some(tx),
    }
}

/// Starts the real service around a storage the test made (e.g. a fault
/// injecting wrapper), with a fresh data dir for anything else.
pub async fn spawn_app_on(
    storage: std::sync::Arc<dyn portloc::storage::Storage>,
    dir: tempfile::TempDir,
    mut f: impl FnMut(&mut Config),
) -> TestApp {
    let mut cfg = Config {
        addr: "127.0.0.1:0".parse().unwrap(),
        data_dir: dir.path().to_path_buf(),
        ..Config::default()
    };
    f(&mut cfg);
    let listener = tokio::net::TcpListener::bind(cfg.addr).await.expect("bind");
    let app = Application::with_parts(cfg, listener, storage).expect("the service starts");
    let addr = app.local_addr();
    let modbus_addr = app.modbus_addr();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(app.run_until(async move {
        let _ = rx.await;
    }));
    TestApp {
        addr,
        base: format!("http://{addr}"),
        client: reqwest::Client::builder().build().unwrap(),
        _dir: dir,
        modbus_addr,
        shutdown: Some(tx),
    }
}

pub async fn spawn_app() -> TestApp {
    spawn_app_with(|_| {}).await
}

pub fn fixtures_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// A fixture body: `name.json` or gzip-compressed `name.json.gz`.
pub fn fixture(name: &str) -> Vec<u8> {
    let dir = fixtures_dir();
    let plain = dir.join(format!("{name}.json"));
    if plain.exists() {
        return std::fs::read(plain).unwrap();
    }
    let gz = std::fs::read(dir.join(format!("{name}.json.gz")))
        .unwrap_or_else(|e| panic!("fixture {name}: {e}"));
    let mut out = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&gz[..]), &mut out).unwrap();
    out
}

pub fn truth(name: &str) -> serde_json::Value {
    let p = fixtures_dir().join(format!("{name}.truth.json"));
    serde_json::from_slice(&std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

/// The fixture index: name, group and whether a port must be found.
pub fn index() -> Vec<serde_json::Value> {
    let p = fixtures_dir().join("index.json");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
    v.as_array().unwrap().clone()
}

pub fn err3(resp: &serde_json::Value, truth: &serde_json::Value) -> ([f64; 3], f64) {
    let c = &resp["center_mm"];
    let t = &truth["center_mm"];
    let e = [
        c["x"].as_f64().unwrap() - t["x"].as_f64().unwrap(),
        c["y"].as_f64().unwrap() - t["y"].as_f64().unwrap(),
        c["z"].as_f64().unwrap() - t["z"].as_f64().unwrap(),
    ];
    (e, (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt())
}
