//! Storage faults under the running service: the database unreachable, the
//! disk full, an answer lost after the commit, a write failing half-way.
//! Locate keeps answering, readiness says the service is degraded, job and
//! capture submissions answer 503 with Retry-After, and nothing is
//! half-written.

mod common;
#[path = "common/faulty.rs"]
mod faulty;
use common::*;
use faulty::{Fault, FaultyStorage};
use portloc::storage::{SqliteStorage, Storage};
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The fixture's locate request without its scan, and the scan.
fn request_parts(name: &str) -> (Value, Value) {
    let mut v: Value = serde_json::from_slice(&fixture(name)).unwrap();
    let scan = v.as_object_mut().unwrap().remove("scan").unwrap();
    (v, scan)
}

fn job_body(positions: Vec<Value>) -> Value {
    let (mut opts, _) = request_parts("paper-front-s0");
    opts["positions"] = json!(positions);
    opts
}

async fn faulty_app() -> (TestApp, Arc<FaultyStorage>) {
    let dir = tempfile::tempdir().unwrap();
    let real: Arc<dyn Storage> = Arc::new(SqliteStorage::open(dir.path()).await.unwrap());
    let storage = FaultyStorage::new(real);
    let app = spawn_app_on(storage.clone(), dir, |c| {
        c.jobs.poll = Duration::from_millis(50);
    })
    .await;
    (app, storage)
}

async fn is_problem(r: reqwest::Response, status: u16, slug: &str) -> Value {
    assert_eq!(r.status(), status, "{}", r.url());
    let ct = r.headers().get("content-type").unwrap().to_str().unwrap();
    assert!(ct.starts_with("application/problem+json"), "{ct}");
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["type"], format!("/problems/{slug}"), "{v}");
    assert_eq!(v["status"], status);
    v
}

fn retry_after(r: &reqwest::Response) -> u64 {
    r.headers()
        .get("retry-after")
        .unwrap_or_else(|| panic!("{} {} has no Retry-After", r.status(), r.url()))
        .to_str()
        .unwrap()
        .parse()
        .unwrap()
}

async fn list(app: &TestApp, path: &str) -> Vec<Value> {
    let r = app.client.get(app.url(path)).send().await.unwrap();
    assert_eq!(r.status(), 200, "{path}");
    let v: Value = r.json().await.unwrap();
    v["items"].as_array().unwrap().clone()
}

/// Every call fails (`fault`), then storage comes back.
async fn down_then_back(fault: Fault) {
    let (app, storage) = faulty_app().await;
    let (_, scan) = request_parts("paper-front-s0");
    let r = app
        .client
        .post(app.url("/v1/captures"))
        .json(&scan)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let cap = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    storage.set(fault);

    // readiness says so, as a problem
    let r = app.client.get(app.url("/readyz")).send().await.unwrap();
    assert!(retry_after(&r) >= 1);
    let v = is_problem(r, 503, "storage-unavailable").await;
    assert_eq!(v["storage"]["ok"], false, "{v}");
    assert_eq!(v["locate"], "ok", "{v}");
    // liveness does not depend on storage
    let r = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200);

    // an inline locate still answers, promptly, with no result_id: nothing was recorded
    let t = Instant::now();
    let r = app.post_json("/v1/locate", fixture("paper-front-s0")).await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert!(v["center_mm"]["x"].is_f64(), "{v}");
    assert!(v.get("result_id").is_none_or(Value::is_null), "{v}");
    assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());

    // a locate of a stored capture cannot run
    let r = app
        .client
        .post(app.url("/v1/locate"))
        .json(&json!({"capture_id": cap}))
        .send()
        .await
        .unwrap();
    assert!(retry_after(&r) >= 1);
    is_problem(r, 503, "storage-unavailable").await;

    // job submissions: 503 with Retry-After, inline or from a capture, with a key
    let inline_job = job_body(vec![json!({"label": "front", "scan": scan})]);
    let r = app.post_job(&inline_job, Some("k-down")).await;
    assert!(retry_after(&r) >= 1);
    is_problem(r, 503, "storage-unavailable").await;
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .json(&job_body(vec![
            json!({"label": "front", "capture_id": cap}),
        ]))
        .send()
        .await
        .unwrap();
    assert!(retry_after(&r) >= 1);
    is_problem(r, 503, "storage-unavailable").await;

    // captures: 503 with Retry-After (JSON and CSV)
    let r = app
        .client
        .post(app.url("/v1/captures"))
        .json(&scan)
        .send()
        .await
        .unwrap();
    assert!(retry_after(&r) >= 1);
    is_problem(r, 503, "storage-unavailable").await;
    let r = app
        .client
        .post(app.url("/v1/captures?x_mm=0&y_mm=0&yaw_deg=90"))
        .header("content-type", "text/csv")
        .body("z_mm,angle_deg,distance_mm\n150,0,305\n150,1,305\n")
        .send()
        .await
        .unwrap();
    is_problem(r, 503, "storage-unavailable").await;

    // reads too, never a 500
    for path in ["/v1/jobs", "/v1/captures", "/v1/results"] {
        let r = app.client.get(app.url(path)).send().await.unwrap();
        is_problem(r, 503, "storage-unavailable").await;
    }
    let r = app
        .client
        .get(app.url(&format!("/v1/captures/{cap}")))
        .send()
        .await
        .unwrap();
    is_problem(r, 503, "storage-unavailable").await;
    let r = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(storage.failed.load(std::sync::atomic::Ordering::Relaxed) > 0);

    // back
    storage.set(Fault::None);
    let r = app.client.get(app.url("/readyz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["storage"]["ok"], true);

    // nothing of the failed attempts is there: one capture, no job, no result
    let caps = list(&app, "/v1/captures").await;
    assert_eq!(caps.len(), 1, "{caps:?}");
    assert_eq!(caps[0]["id"], cap.as_str());
    assert!(list(&app, "/v1/jobs").await.is_empty());
    assert!(list(&app, "/v1/results").await.is_empty());
    // the key tried while down was never taken: it makes a new job now
    let r = app.post_job(&inline_job, Some("k-down")).await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = app.poll_job(&id).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 1, "{job}");
    assert_eq!(list(&app, "/v1/jobs").await.len(), 1);
    // and locates are recorded again
    let r = app.post_json("/v1/locate", fixture("paper-front-s0")).await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert!(v["result_id"].is_string(), "{v}");
}

#[tokio::test]
async fn database_unreachable_then_back() {
    down_then_back(Fault::Unreachable).await;
}

#[tokio::test]
async fn disk_full_then_back() {
    down_then_back(Fault::DiskFull).await;
}

/// A faulty app whose job leases run out 1.5 s after the last heartbeat.
async fn short_lease_app() -> (TestApp, Arc<FaultyStorage>) {
    let dir = tempfile::tempdir().unwrap();
    let real: Arc<dyn Storage> = Arc::new(SqliteStorage::open(dir.path()).await.unwrap());
    let storage = FaultyStorage::new(real);
    let app = spawn_app_on(storage.clone(), dir, |c| {
        c.jobs.poll = Duration::from_millis(50);
        c.jobs.lease = Duration::from_millis(1500);
        c.jobs.heartbeat = Duration::from_millis(500);
    })
    .await;
    (app, storage)
}

/// A running job whose storage goes away: it is neither lost nor recorded
/// twice; it finishes once storage is back.
#[tokio::test]
async fn a_job_survives_storage_going_away_under_it() {
    let (app, storage) = short_lease_app().await;
    let (_, scan) = request_parts("paper-front-s0");
    // the result writes fail: complete never gets through while down
    storage.set_only(Fault::Unreachable, &["complete", "record_position"]);
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .json(&job_body(vec![
            json!({"label": "a", "scan": scan}),
            json!({"label": "b", "scan": scan}),
        ]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // wait until completion was tried and failed
    let deadline = Instant::now() + Duration::from_secs(60);
    while storage.failed.load(std::sync::atomic::Ordering::Relaxed) < 3 {
        assert!(Instant::now() < deadline, "the job never tried to complete");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    storage.set(Fault::None);
    let job = app.poll_job(&id).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["positions"].as_array().unwrap().len(), 2, "{job}");
    assert_eq!(list(&app, "/v1/jobs").await.len(), 1);
}

/// A counter of `/metrics` (0 before it was first counted).
async fn counter(app: &TestApp, name: &str) -> u64 {
    let text = app
        .client
        .get(app.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or(0)
}

/// The results recorded for a job, as `(label, id)`.
async fn job_results(app: &TestApp, job_id: &str) -> Vec<(String, String)> {
    let mut out: Vec<(String, String)> = list(app, "/v1/results?limit=1000")
        .await
        .into_iter()
        .filter(|r| r["job_id"] == job_id)
        .map(|r| {
            let label = r["position_label"].as_str().unwrap_or("?").to_string();
            (label, r["id"].as_str().unwrap().to_string())
        })
        .collect();
    out.sort();
    out
}

/// A worker cut off between recording its positions and completing the job
/// (completion never gets through, so it gives up and its lease runs out,
/// as after a SIGKILL): the rescuer takes every position from its record,
/// runs none again, and the job's figures are those of the records.
#[tokio::test]
async fn a_job_cut_off_between_its_records_and_its_completion_resumes_from_them() {
    let (app, storage) = short_lease_app().await;
    let (_, scan) = request_parts("paper-front-s0");
    let resumed_before = counter(&app, "portloc_jobs_positions_resumed_total").await;
    storage.set_only(Fault::Unreachable, &["complete"]);
    let r = app
        .post_job(
            &job_body(vec![
                json!({"label": "a", "scan": scan}),
                json!({"label": "b", "scan": scan}),
            ]),
            None,
        )
        .await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // both positions recorded, then every try to complete failed: the worker gave up
    let deadline = Instant::now() + Duration::from_secs(60);
    while storage.failed.load(std::sync::atomic::Ordering::Relaxed) < 4 {
        assert!(Instant::now() < deadline, "the job never tried to complete");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let recorded = job_results(&app, &id).await;
    assert_eq!(recorded.len(), 2, "{recorded:?}");
    storage.set(Fault::None);
    let job = app.poll_job(&id).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "rescued once: {job}");
    assert_eq!(
        job_results(&app, &id).await,
        recorded,
        "no position recorded twice"
    );
    for (i, (label, result_id)) in recorded.iter().enumerate() {
        assert_eq!(job["positions"][i]["label"], label.as_str());
        assert_eq!(
            job["positions"][i]["result"]["result_id"],
            result_id.as_str()
        );
    }
    assert_eq!(job["fused"]["positions_used"], 2, "{job}");
    assert_eq!(
        counter(&app, "portloc_jobs_positions_resumed_total").await - resumed_before,
        2,
        "neither position ran again"
    );
}

/// The enqueue commits but its answer is lost: the client sees 503 and
/// retries with its Idempotency-Key; it gets the original job, not a second.
#[tokio::test]
async fn an_answer_lost_after_the_commit_is_replayed_by_its_key() {
    let (app, storage) = faulty_app().await;
    let (_, scan) = request_parts("paper-front-s0");
    let body = job_body(vec![json!({"label": "front", "scan": scan})]);
    storage.set_only(Fault::AnswerLost, &["enqueue"]);
    let r = app.post_job(&body, Some("k-lost")).await;
    assert!(retry_after(&r) >= 1);
    is_problem(r, 503, "storage-unavailable").await;
    storage.set(Fault::None);
    let r = app.post_job(&body, Some("k-lost")).await;
    assert_eq!(r.status(), 200, "a replay of the committed job");
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let jobs = list(&app, "/v1/jobs").await;
    assert_eq!(jobs.len(), 1, "{jobs:?}");
    assert_eq!(jobs[0]["id"], id.as_str());
    assert_eq!(app.poll_job(&id).await["status"], "succeeded");
}

/// A multi-statement write failing half-way (the job row is in, the insert
/// of its capture reference fails, as on a full disk): all or nothing.
#[tokio::test]
async fn a_write_failing_half_way_leaves_nothing() {
    let app = spawn_app_with(|c| c.jobs.poll = Duration::from_millis(50)).await;
    let (_, scan) = request_parts("paper-front-s0");
    let r = app
        .client
        .post(app.url("/v1/captures"))
        .json(&scan)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let cap = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // a second connection to the service's database file makes the second
    // statement of an enqueue fail
    let db = sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(
            sqlx::sqlite::SqliteConnectOptions::new()
                .filename(app._dir.path().join(SqliteStorage::FILE_NAME))
                .busy_timeout(Duration::from_secs(5)),
        )
        .await
        .unwrap();
    sqlx::query(
        "CREATE TRIGGER injected_full BEFORE INSERT ON job_captures \
         BEGIN SELECT RAISE(ABORT, 'database or disk is full (injected)'); END",
    )
    .execute(&db)
    .await
    .unwrap();
    let body = job_body(vec![
        json!({"label": "a", "capture_id": cap}),
        json!({"label": "b", "scan": scan}),
    ]);
    let r = app.post_job(&body, Some("k-half")).await;
    assert!(retry_after(&r) >= 1);
    is_problem(r, 503, "storage-unavailable").await;
    let count = |sql: &'static str| {
        let db = db.clone();
        async move {
            sqlx::query_scalar::<_, i64>(sql)
                .fetch_one(&db)
                .await
                .unwrap()
        }
    };
    assert_eq!(count("SELECT COUNT(*) FROM jobs").await, 0, "no job row");
    assert_eq!(count("SELECT COUNT(*) FROM job_captures").await, 0);
    assert_eq!(
        count("SELECT COUNT(*) FROM idempotency_keys").await,
        0,
        "the key reservation was given back"
    );
    assert!(list(&app, "/v1/jobs").await.is_empty());
    // the capture is not held by a job that does not exist
    sqlx::query("DROP TRIGGER injected_full")
        .execute(&db)
        .await
        .unwrap();
    // the retry with the same key makes exactly one job, which runs
    let r = app.post_job(&body, Some("k-half")).await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = app.poll_job(&id).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(count("SELECT COUNT(*) FROM jobs").await, 1);
    assert_eq!(count("SELECT COUNT(*) FROM job_captures").await, 1);
    let r = app
        .client
        .delete(app.url(&format!("/v1/captures/{cap}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204, "a finished job does not hold its capture");
    db.close().await;
}

/// A TCP proxy to PostgreSQL that can be cut (every connection dropped,
/// the port closed: connections refused) and restored on the same port.
struct Proxy {
    port: u16,
    target: std::net::SocketAddr,
    task: std::sync::Mutex<Option<tokio::task::JoinHandle<()>>>,
}

impl Proxy {
    async fn start(target: std::net::SocketAddr) -> Proxy {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let p = Proxy {
            port,
            target,
            task: std::sync::Mutex::new(None),
        };
        p.serve(listener);
        p
    }

    fn serve(&self, listener: tokio::net::TcpListener) {
        let target = self.target;
        let task = tokio::spawn(async move {
            let mut conns = tokio::task::JoinSet::new();
            while let Ok((mut inbound, _)) = listener.accept().await {
                conns.spawn(async move {
                    if let Ok(mut out) = tokio::net::TcpStream::connect(target).await {
                        let _ = tokio::io::copy_bidirectional(&mut inbound, &mut out).await;
                    }
                });
            }
        });
        *self.task.lock().unwrap() = Some(task);
    }

    async fn cut(&self) {
        let task = self.task.lock().unwrap().take();
        if let Some(t) = task {
            t.abort();
            let _ = t.await;
        }
    }

    async fn restore(&self) {
        let listener = tokio::net::TcpListener::bind(("127.0.0.1", self.port))
            .await
            .unwrap();
        self.serve(listener);
    }
}

/// PostgreSQL going away at runtime (the service started fine): the same
/// answers as above, and promptly: no call waits out sqlx's reconnect loop.
#[tokio::test]
async fn postgres_unreachable_at_runtime_then_back() {
    let base = std::env::var("PORTLOC_TEST_DATABASE_URL")
        .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into());
    let admin = sqlx::PgPool::connect(&base)
        .await
        .expect("PostgreSQL at PORTLOC_TEST_DATABASE_URL");
    let schema = format!("t_faults_{:016x}", rand::random::<u64>());
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
        .execute(&admin)
        .await
        .unwrap();
    let mut url = reqwest::Url::parse(&base).unwrap();
    let target = std::net::ToSocketAddrs::to_socket_addrs(&(
        url.host_str().unwrap().to_string(),
        url.port().unwrap_or(5432),
    ))
    .unwrap()
    .next()
    .unwrap();
    let proxy = Proxy::start(target).await;
    url.set_host(Some("127.0.0.1")).unwrap();
    url.set_port(Some(proxy.port)).unwrap();
    let sep = if url.query().is_some() { '&' } else { '?' };
    let db_url = format!("{url}{sep}options=-c%20search_path%3D{schema}");
    let app = spawn_app_with(|c| {
        c.database_url = Some(db_url.clone());
        c.jobs.poll = Duration::from_millis(50);
    })
    .await;
    let (_, scan) = request_parts("paper-front-s0");
    let r = app
        .client
        .post(app.url("/v1/captures"))
        .json(&scan)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);

    proxy.cut().await;
    let t = Instant::now();
    let r = app.client.get(app.url("/readyz")).send().await.unwrap();
    let v = is_problem(r, 503, "storage-unavailable").await;
    assert_eq!(v["storage"]["backend"], "postgres");
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    let t = Instant::now();
    let r = app.post_json("/v1/locate", fixture("paper-front-s0")).await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert!(v["center_mm"]["x"].is_f64());
    assert!(v.get("result_id").is_none_or(Value::is_null), "{v}");
    assert!(t.elapsed() < Duration::from_secs(8), "{:?}", t.elapsed());
    let t = Instant::now();
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .header("idempotency-key", "k-pg")
        .json(&job_body(vec![json!({"label": "a", "scan": scan})]))
        .send()
        .await
        .unwrap();
    assert!(retry_after(&r) >= 1);
    is_problem(r, 503, "storage-unavailable").await;
    assert!(t.elapsed() < Duration::from_secs(8), "{:?}", t.elapsed());
    let r = app
        .client
        .post(app.url("/v1/captures"))
        .json(&scan)
        .send()
        .await
        .unwrap();
    is_problem(r, 503, "storage-unavailable").await;

    proxy.restore().await;
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let r = app.client.get(app.url("/readyz")).send().await.unwrap();
        if r.status() == 200 {
            break;
        }
        assert!(Instant::now() < deadline, "not ready again");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert_eq!(list(&app, "/v1/captures").await.len(), 1);
    assert!(list(&app, "/v1/jobs").await.is_empty());
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .header("idempotency-key", "k-pg")
        .json(&job_body(vec![json!({"label": "a", "scan": scan})]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(app.poll_job(&id).await["status"], "succeeded");
    drop(app);
    proxy.cut().await;
    sqlx::query(sqlx::AssertSqlSafe(format!("DROP SCHEMA {schema} CASCADE")))
        .execute(&admin)
        .await
        .unwrap();
}

/// A slow result write: the locate holds its slot until its result is
/// recorded (a second locate is shed meanwhile, nothing queues behind the
/// database), and waits for the record at most 2 s before answering
/// without `result_id`.
#[tokio::test]
async fn a_slow_result_write_holds_the_slot_and_is_given_up_after_2_s() {
    let dir = tempfile::tempdir().unwrap();
    let real: Arc<dyn Storage> = Arc::new(SqliteStorage::open(dir.path()).await.unwrap());
    let storage = FaultyStorage::new(real);
    let app = spawn_app_on(storage.clone(), dir, |c| {
        c.limits.max_concurrent_locates = 1
    })
    .await;
    let post = || {
        app.client
            .post(app.url("/v1/locate"))
            .header("content-type", "application/json")
            .body(fixture("paper-front-s0"))
            .send()
    };
    storage.set_delay(Duration::from_millis(1800));
    storage.set_only(Fault::Slow, &["put_result"]);
    let t = Instant::now();
    let first = tokio::spawn(post());
    // the engine is done well within a second; the record takes 1.8 s:
    // meanwhile the only slot is still taken
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let r = post().await.unwrap();
    assert!(t.elapsed() < Duration::from_millis(1800));
    assert_eq!(retry_after(&r), 1);
    is_problem(r, 503, "overloaded").await;
    let r = first.await.unwrap().unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert!(
        v["result_id"].is_string(),
        "recorded within the budget: {v}"
    );
    assert!(t.elapsed() >= Duration::from_millis(1800));

    // slower than the budget: the answer comes at ~2 s, without result_id
    storage.set_delay(Duration::from_secs(6));
    let t = Instant::now();
    let r = post().await.unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert!(v["center_mm"]["x"].is_f64());
    assert!(v.get("result_id").is_none_or(Value::is_null), "{v}");
    let took = t.elapsed();
    assert!(
        took >= Duration::from_secs(2) && took < Duration::from_secs(5),
        "{took:?}"
    );
    storage.set(Fault::None);
}
