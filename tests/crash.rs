//! Crash tests with the real binary: submit jobs of three positions, SIGKILL
//! the service mid-run, restart it; every job ends succeeded, exactly once,
//! and no position has two recorded results (a rescued job resumes after
//! its recorded positions). `bench/crash-soak` runs the same at full size
//! (1,000 jobs, two replicas, three SIGKILLs).

mod common;
use common::*;
use serde_json::{json, Value};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn start(port: u16, data: &std::path::Path, db: Option<&str>) -> Child {
    let mut c = Command::new(env!("CARGO_BIN_EXE_portloc"));
    c.args([
        "serve",
        "--addr",
        &format!("127.0.0.1:{port}"),
        "--data-dir",
    ])
    .arg(data)
    .args(["--job-lease-ms", "1500", "--job-concurrency", "2"])
    .env("RUST_LOG", "warn")
    .stdout(Stdio::null())
    .stderr(Stdio::null());
    if let Some(url) = db {
        c.args(["--database-url", url]);
    }
    c.spawn().expect("the binary starts")
}

async fn wait_healthy(client: &reqwest::Client, base: &str) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while client
        .get(format!("{base}/healthz"))
        .send()
        .await
        .map(|r| r.status() != 200)
        .unwrap_or(true)
    {
        assert!(Instant::now() < deadline, "{base} did not come up");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn statuses(client: &reqwest::Client, base: &str, ids: &[String]) -> Vec<Value> {
    let mut out = Vec::new();
    for id in ids {
        out.push(
            client
                .get(format!("{base}/v1/jobs/{id}"))
                .send()
                .await
                .unwrap()
                .json::<Value>()
                .await
                .unwrap(),
        );
    }
    out
}

/// Positions per job.
const POSITIONS: usize = 3;

async fn submit(client: &reqwest::Client, base: &str, n: usize) -> Vec<String> {
    let scan: Value =
        serde_json::from_slice::<Value>(&fixture("paper-front-s2")).unwrap()["scan"].clone();
    let cap: Value = client
        .post(format!("{base}/v1/captures"))
        .json(&scan)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let cap = cap["id"].as_str().unwrap().to_string();
    let mut ids = Vec::new();
    for i in 0..n {
        let positions: Vec<Value> = (0..POSITIONS)
            .map(|k| json!({"label": format!("p{i}-{k}"), "capture_id": cap}))
            .collect();
        let job = json!({"positions": positions,
                         "port": {"window_deg": [152, 208], "radius_mm": 20.0}, "reference": {"window_deg": [170, 190]}});
        let r = client
            .post(format!("{base}/v1/jobs"))
            .json(&job)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202);
        ids.push(
            r.json::<Value>().await.unwrap()["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    ids
}

async fn wait_all_done(client: &reqwest::Client, base: &str, ids: &[String]) -> Vec<Value> {
    let deadline = Instant::now() + Duration::from_secs(240);
    loop {
        let st = statuses(client, base, ids).await;
        if st.iter().all(|j| j["status"] == "succeeded") {
            return st;
        }
        assert!(
            Instant::now() < deadline,
            "not all done: {:?}",
            st.iter()
                .map(|j| j["status"].as_str().unwrap_or("?").to_string())
                .collect::<Vec<_>>()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Every job succeeded with one result per position, and the recorded
/// results (`GET /v1/results`) hold each position of each job once, the
/// one its job reports. Returns the number of positions with two results.
async fn check_exactly_once(client: &reqwest::Client, base: &str, jobs: &[Value]) -> usize {
    let mut recorded: std::collections::HashMap<(String, String), Vec<String>> =
        std::collections::HashMap::new();
    let mut cursor: Option<String> = None;
    loop {
        let mut url = format!("{base}/v1/results?limit=1000");
        if let Some(c) = &cursor {
            url.push_str(&format!("&cursor={c}"));
        }
        let page: Value = client.get(url).send().await.unwrap().json().await.unwrap();
        for r in page["items"].as_array().unwrap() {
            if let (Some(job), Some(label)) = (r["job_id"].as_str(), r["position_label"].as_str()) {
                let id = r["id"].as_str().unwrap().to_string();
                recorded
                    .entry((job.to_string(), label.to_string()))
                    .or_default()
                    .push(id);
            }
        }
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    let doubled = recorded.values().filter(|ids| ids.len() > 1).count();
    for j in jobs {
        assert_eq!(j["status"], "succeeded", "{j}");
        let p = j["positions"].as_array().unwrap();
        assert_eq!(p.len(), POSITIONS, "one result per position: {j}");
        for pos in p {
            assert_eq!(pos["status"], "succeeded");
            let key = (
                j["id"].as_str().unwrap().to_string(),
                pos["label"].as_str().unwrap().to_string(),
            );
            let ids = recorded
                .get(&key)
                .unwrap_or_else(|| panic!("{key:?} has no result"));
            assert_eq!(
                ids.first().map(String::as_str),
                pos["result"]["result_id"].as_str(),
                "the job reports its recorded result: {key:?}"
            );
        }
        assert!(j["finished_at"].is_string());
    }
    assert_eq!(doubled, 0, "positions with two results");
    doubled
}

/// `portloc_jobs_positions_resumed_total` of one process.
async fn resumed(client: &reqwest::Client, base: &str) -> u64 {
    let text = client
        .get(format!("{base}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .find_map(|l| {
            l.strip_prefix("portloc_jobs_positions_resumed_total ")?
                .trim()
                .parse()
                .ok()
        })
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite_sigkill_mid_run_then_restart() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let client = reqwest::Client::new();
    let mut child = start(port, dir.path(), None);
    wait_healthy(&client, &base).await;
    let ids = submit(&client, &base, 50).await;
    // kill once some, not all, have run
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let done = statuses(&client, &base, &ids)
            .await
            .iter()
            .filter(|j| j["status"] == "succeeded")
            .count();
        if done >= 3 {
            break;
        }
        assert!(Instant::now() < deadline);
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let mut child = start(port, dir.path(), None);
    wait_healthy(&client, &base).await;
    let jobs = wait_all_done(&client, &base, &ids).await;
    let doubled = check_exactly_once(&client, &base, &jobs).await;
    let rescued = jobs
        .iter()
        .filter(|j| j["attempts"].as_u64().unwrap_or(0) > 1)
        .count();
    println!(
        "sqlite: 50 jobs of {POSITIONS} positions succeeded after SIGKILL and restart; \
         {rescued} were rescued after their lease expired, {} positions resumed from their \
         records, {doubled} positions with two results",
        resumed(&client, &base).await
    );
    child.kill().unwrap();
    child.wait().unwrap();
}

/// A fresh schema on the test PostgreSQL, as a URL whose connections use it.
async fn pg_schema() -> (String, String) {
    let base = std::env::var("PORTLOC_TEST_DATABASE_URL")
        .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into());
    let schema = format!("t_crash_{:016x}", rand::random::<u64>());
    let pool = sqlx::PgPool::connect(&base)
        .await
        .expect("PostgreSQL at PORTLOC_TEST_DATABASE_URL");
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
        .execute(&pool)
        .await
        .unwrap();
    let sep = if base.contains('?') { '&' } else { '?' };
    (
        format!("{base}{sep}options=-c%20search_path%3D{schema}"),
        schema,
    )
}

async fn drop_schema(schema: &str) {
    let base = std::env::var("PORTLOC_TEST_DATABASE_URL")
        .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into());
    let pool = sqlx::PgPool::connect(&base).await.unwrap();
    sqlx::query(sqlx::AssertSqlSafe(format!("DROP SCHEMA {schema} CASCADE")))
        .execute(&pool)
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_two_processes_one_killed_then_100_jobs_shared() {
    let (url, schema) = pg_schema().await;
    let dirs = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (pa, pb) = (free_port(), free_port());
    let (a, b) = (
        format!("http://127.0.0.1:{pa}"),
        format!("http://127.0.0.1:{pb}"),
    );
    let client = reqwest::Client::new();
    let mut ca = start(pa, dirs.0.path(), Some(&url));
    wait_healthy(&client, &a).await;
    let mut cb = start(pb, dirs.1.path(), Some(&url));
    wait_healthy(&client, &b).await;
    let ids = submit(&client, &a, 50).await;
    let deadline = Instant::now() + Duration::from_secs(120);
    while statuses(&client, &b, &ids)
        .await
        .iter()
        .filter(|j| j["status"] == "succeeded")
        .count()
        < 3
    {
        assert!(Instant::now() < deadline);
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    ca.kill().unwrap(); // SIGKILL one of the two
    ca.wait().unwrap();
    let jobs = wait_all_done(&client, &b, &ids).await;
    let doubled = check_exactly_once(&client, &b, &jobs).await;
    println!(
        "postgres: 50 jobs of {POSITIONS} positions succeeded after one of two processes was \
         SIGKILLed; {} positions resumed from their records, {doubled} positions with two results",
        resumed(&client, &b).await
    );

    // 100 more jobs shared by two live processes
    let mut ca = start(pa, dirs.0.path(), Some(&url));
    wait_healthy(&client, &a).await;
    let ids = submit(&client, &b, 100).await;
    let jobs = wait_all_done(&client, &a, &ids).await;
    check_exactly_once(&client, &a, &jobs).await;
    let mut split = std::collections::BTreeMap::new();
    for j in &jobs {
        let w = j["worker"].as_str().unwrap_or("?");
        let pid = w.split('-').nth(1).unwrap_or("?").to_string();
        *split.entry(pid).or_insert(0) += 1;
        assert_eq!(j["attempts"], 1, "no job ran twice: {j}");
    }
    println!("postgres: 100 jobs split between processes (by pid): {split:?}");
    assert_eq!(split.len(), 2, "both processes took work: {split:?}");
    for c in [&mut ca, &mut cb] {
        c.kill().unwrap();
        c.wait().unwrap();
    }
    drop_schema(&schema).await;
}
