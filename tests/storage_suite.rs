//! One suite over `Arc<dyn Storage>`, run against SQLite (a fresh temporary
//! data directory per test) and PostgreSQL (a fresh schema per test, in the
//! database of `PORTLOC_TEST_DATABASE_URL`, by default
//! `postgres://postgres@127.0.0.1:5432/test`; a PostgreSQL that cannot be
//! reached fails the PostgreSQL tests, it does not skip them).
//!
//! Time is a `ManualClock`: leases expire, jobs are rescued and backoff runs
//! out because a test moves the clock, never because it sleeps. The worker
//! pool tests also run under `tokio::time::pause()`; waiting for something
//! to happen is polling with a deadline.

use portloc::engine::{AngleDirection, Rotation, Scan, SensorPose};
use portloc::jobs::{
    job_json, Backoff, CallbackConfig, JobRunner, JobRunnerConfig, PositionError, PositionLocator,
    PositionRun,
};
use portloc::storage::{
    sha256_hex, BayPut, CallbackOutcome, CallbackStatus, CaptureDeletion, Clock, EncodedScan,
    Idempotency, JobFilter, JobKind, JobStatus, Lease, LeaseState, ManualClock, NewBay, NewCapture,
    NewJob, NewResult, PageRequest, PgStorage, PositionRecord, RetentionPolicy, SqliteStorage,
    Storage, StorageError, StorageOptions,
};
use serde_json::{json, Value};
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::sqlite::{SqliteConnectOptions, SqlitePool, SqlitePoolOptions};
use sqlx::AssertSqlSafe;
use std::collections::{HashMap, HashSet};
use std::future::Future;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;

const DEFAULT_PG_URL: &str = "postgres://postgres@127.0.0.1:5432/test";
const SECOND: Duration = Duration::from_secs(1);
const LEASE: Duration = Duration::from_secs(30);

// ---------------------------------------------------------------------------
// Harness

/// Direct access to the test database, for what the API cannot set up.
enum Raw {
    Sqlite(SqlitePool),
    Pg(PgPool),
}

struct Harness {
    storage: Arc<dyn Storage>,
    clock: Arc<ManualClock>,
    raw: Raw,
    _dir: Option<tempfile::TempDir>,
    /// (server URL, schema) to drop when the test ends, even on a panic.
    pg_schema: Option<(String, String)>,
}

fn options(clock: &Arc<ManualClock>) -> StorageOptions {
    StorageOptions {
        clock: clock.clone(),
        max_connections: 8,
        // Generous, because paused tokio time runs ahead while a query is in flight.
        acquire_timeout: Duration::from_secs(3600),
        // the default: results skip the fsync (the other path is below)
        results_fsync: false,
    }
}

/// Results with `results_fsync` on (the suite runs with it off): stored and
/// read back alike on both backends, and the writer stays usable after.
#[tokio::test]
async fn results_with_fsync_on_are_stored_alike() {
    let dir = tempfile::tempdir().unwrap();
    let clock = Arc::new(ManualClock::default());
    let sqlite = SqliteStorage::open_with(
        dir.path().join("data"),
        StorageOptions {
            results_fsync: true,
            ..options(&clock)
        },
    )
    .await
    .unwrap();
    let url =
        std::env::var("PORTLOC_TEST_DATABASE_URL").unwrap_or_else(|_| DEFAULT_PG_URL.to_string());
    let pg = Harness::postgres().await;
    let pg_fsync = PgStorage::connect_with(
        url.parse::<PgConnectOptions>()
            .unwrap()
            .options([("search_path", pg.pg_schema.as_ref().unwrap().1.as_str())]),
        StorageOptions {
            results_fsync: true,
            ..options(&clock)
        },
    )
    .await
    .unwrap();
    for storage in [&sqlite as &dyn Storage, &pg_fsync] {
        let meta = storage
            .put_result(located(None, Some(b"{\"scan\":1}")))
            .await
            .unwrap();
        let got = storage.get_result(&meta.id).await.unwrap().expect("stored");
        assert_eq!(got.meta.id, meta.id);
        assert_eq!(decoded(&got.scan), Some(scan_from(b"{\"scan\":1}")));
        // and the writer takes the next write
        storage.put_result(located(None, None)).await.unwrap();
    }
}

impl Harness {
    async fn sqlite() -> Harness {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let clock = Arc::new(ManualClock::default());
        let storage = SqliteStorage::open_with(dir.path().join("data"), options(&clock))
            .await
            .expect("open SQLite storage");
        let raw = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(SqliteConnectOptions::new().filename(storage.path()))
            .await
            .expect("a raw SQLite connection");
        Harness {
            storage: Arc::new(storage),
            clock,
            raw: Raw::Sqlite(raw),
            _dir: Some(dir),
            pg_schema: None,
        }
    }

    async fn postgres() -> Harness {
        let url = std::env::var("PORTLOC_TEST_DATABASE_URL")
            .unwrap_or_else(|_| DEFAULT_PG_URL.to_string());
        let base: PgConnectOptions = url
            .parse()
            .unwrap_or_else(|e| panic!("PORTLOC_TEST_DATABASE_URL {url:?}: {e}"));
        let admin = PgPoolOptions::new()
            .max_connections(1)
            .connect_with(base.clone())
            .await
            .unwrap_or_else(|e| {
                panic!(
                    "cannot connect to PostgreSQL at {url} ({e}); start it or set \
                     PORTLOC_TEST_DATABASE_URL"
                )
            });
        let schema = format!("t_{}", hex::encode(rand::random::<[u8; 8]>()));
        sqlx::query(AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
            .execute(&admin)
            .await
            .expect("create the test schema");
        admin.close().await;
        let connect = base
            .options([("search_path", schema.as_str())])
            .application_name(&schema);
        let clock = Arc::new(ManualClock::default());
        let storage = PgStorage::connect_with(connect.clone(), options(&clock))
            .await
            .expect("connect PostgreSQL storage");
        let raw = PgPoolOptions::new()
            .max_connections(1)
            .connect_with(connect)
            .await
            .expect("a raw PostgreSQL connection");
        Harness {
            storage: Arc::new(storage),
            clock,
            raw: Raw::Pg(raw),
            _dir: None,
            pg_schema: Some((url, schema)),
        }
    }

    fn now(&self) -> time::OffsetDateTime {
        self.clock.now()
    }

    /// An idempotency key left in `processing`, as by a request that
    /// reserved it and has not inserted its job yet.
    async fn insert_processing_key(&self, key: &str, sha: &str) {
        const SQL: &str = "INSERT INTO idempotency_keys (key, request_sha256, state, job_id, \
             reservation, created_at_us, updated_at_us) VALUES ($1, $2, 'processing', NULL, \
             'res_test', $3, $3)";
        let now = (self.now().unix_timestamp_nanos() / 1000) as i64;
        match &self.raw {
            Raw::Sqlite(pool) => sqlx::query(SQL)
                .bind(key)
                .bind(sha)
                .bind(now)
                .execute(pool)
                .await
                .map(|_| ()),
            Raw::Pg(pool) => sqlx::query(SQL)
                .bind(key)
                .bind(sha)
                .bind(now)
                .execute(pool)
                .await
                .map(|_| ()),
        }
        .expect("insert a processing key");
    }
}

impl Drop for Harness {
    fn drop(&mut self) {
        let Some((url, schema)) = self.pg_schema.take() else {
            return;
        };
        // Runs on its own thread and runtime: the test's runtime may be
        // paused, panicking or shutting down.
        let dropped = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            rt.block_on(async move {
                let admin = PgPoolOptions::new()
                    .max_connections(1)
                    .connect(&url)
                    .await?;
                sqlx::query(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity \
                     WHERE application_name = $1 AND pid <> pg_backend_pid()",
                )
                .bind(&schema)
                .execute(&admin)
                .await?;
                sqlx::query(AssertSqlSafe(format!(
                    "DROP SCHEMA IF EXISTS {schema} CASCADE"
                )))
                .execute(&admin)
                .await?;
                admin.close().await;
                Ok::<_, Box<dyn std::error::Error + Send + Sync>>(())
            })
        })
        .join();
        if !matches!(dropped, Ok(Ok(()))) {
            eprintln!("could not drop a test schema: {dropped:?}");
        }
    }
}

/// Runs each named suite function against both backends.
macro_rules! suite {
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[tokio::test]
                async fn $name() {
                    let h = super::Harness::sqlite().await;
                    super::$name(&h).await;
                }
            )*
        }
        mod postgres {
            $(
                #[tokio::test]
                async fn $name() {
                    let h = super::Harness::postgres().await;
                    super::$name(&h).await;
                }
            )*
        }
    };
}

suite!(
    ping_and_backend,
    capture_round_trip,
    capture_pagination,
    capture_delete,
    capture_writes_are_atomic,
    claim_and_complete_exactly_once,
    expired_lease_is_rescued,
    retries_with_backoff_then_fails,
    exhausted_rescue_is_flagged,
    idempotency_replay_mismatch_in_flight,
    idempotency_keys_are_kept_a_day,
    queue_depth_is_bounded,
    cancel_queued_running_finished,
    release_gives_the_attempt_back,
    list_jobs_pages_and_filters,
    callback_bookkeeping,
    retention_keeps_referenced_captures,
    result_round_trip,
    result_rejects_bad_input,
    result_pagination_and_since,
    results_are_pruned_by_age,
    result_outlives_its_capture_and_job,
    positions_are_recorded_exactly_once,
    concurrent_claimers_get_disjoint_jobs,
    runner_runs_fuses_and_scores,
    runner_retries_then_fails,
    runner_cancels_between_positions,
    runner_heartbeats_the_lease,
    runner_loses_a_rescued_job,
    runner_resumes_a_killed_job_after_its_recorded_positions,
    runner_releases_at_shutdown,
    runner_finishes_within_grace,
    runner_delivers_callbacks,
    bays_revisions_stale_and_plc_numbers,
    bay_captures_and_calibrations,
    jobs_have_a_kind_and_list_by_it,
    responses_are_stored_compressed_and_old_rows_read,
);

// ---------------------------------------------------------------------------
// Helpers

/// Polls `check` until it holds; fails after 30 s of real time.
async fn eventually<F, Fut>(what: &str, mut check: F)
where
    F: FnMut() -> Fut,
    Fut: Future<Output = bool>,
{
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while !check().await {
        assert!(
            std::time::Instant::now() < deadline,
            "timed out waiting until {what}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

fn new_job(request: Value) -> NewJob {
    NewJob {
        request,
        max_attempts: 3,
        max_queue: 1000,
        idempotency: None,
    }
}

fn request(captures: &[&str]) -> Value {
    let positions: Vec<Value> = captures
        .iter()
        .enumerate()
        .map(|(i, c)| json!({"label": format!("p{i}"), "capture_id": c}))
        .collect();
    json!({"positions": positions, "method": "fit", "tolerance_mm": 5.0})
}

async fn enqueue(h: &Harness, request: Value) -> String {
    h.storage
        .enqueue(new_job(request))
        .await
        .expect("enqueue")
        .job
        .id
}

async fn job(h: &Harness, id: &str) -> portloc::storage::JobRecord {
    h.storage
        .get_job(id)
        .await
        .expect("get_job")
        .expect("the job exists")
}

/// A small scan made from `bytes` (its angles), distinct for distinct bytes.
fn scan_from(bytes: &[u8]) -> Scan {
    Scan {
        sensor: SensorPose::new(0.0, 0.0, 90.0, AngleDirection::Cw),
        rotations: vec![Rotation {
            z_mm: bytes.len() as f64,
            angle_deg: bytes.iter().map(|&b| f64::from(b) / 64.0).collect(),
            distance_mm: vec![512.25; bytes.len()],
            quality: None,
        }],
    }
}

/// A stored scan, decoded.
fn decoded(scan: &Option<portloc::storage::StoredScan>) -> Option<Scan> {
    scan.as_ref()
        .map(|s| s.decode().expect("a readable stored scan"))
}

async fn put(h: &Harness, body: &[u8]) -> String {
    let capture = NewCapture {
        scan: EncodedScan::encode(&scan_from(body)),
        bay_id: None,
    };
    h.storage
        .put_capture(capture)
        .await
        .expect("put_capture")
        .id
}

fn idem(key: &str, body: &str) -> Option<Idempotency> {
    Some(Idempotency {
        key: key.into(),
        request_sha256: sha256_hex(body.as_bytes()),
    })
}

// ---------------------------------------------------------------------------
// Storage

async fn ping_and_backend(h: &Harness) {
    h.storage.ping().await.expect("ping");
    assert!(["sqlite", "postgres"].contains(&h.storage.backend()));
    assert_eq!(h.storage.clock().now(), h.now());
}

async fn capture_round_trip(h: &Harness) {
    let scan = Scan {
        rotations: vec![scan_from(b"abc").rotations[0].clone(); 3],
        ..scan_from(b"")
    };
    let encoded = EncodedScan::encode(&scan);
    let meta = h
        .storage
        .put_capture(NewCapture {
            scan: encoded.clone(),
            bay_id: None,
        })
        .await
        .unwrap();
    assert!(
        meta.id.starts_with("cap_") && meta.id.len() == 36,
        "{}",
        meta.id
    );
    assert_eq!(meta.sha256, sha256_hex(encoded.as_bytes()));
    assert_eq!(
        (meta.layers, meta.samples, meta.size_bytes),
        (3, 9, encoded.as_bytes().len() as u64)
    );
    assert_eq!(meta.created_at, h.now());

    let got = h
        .storage
        .get_capture(&meta.id)
        .await
        .unwrap()
        .expect("stored");
    assert_eq!(got.scan.as_bytes(), encoded.as_bytes());
    assert_eq!(got.scan.decode().unwrap(), scan);
    assert_eq!(got.meta, meta);
    assert_eq!(
        h.storage.get_capture_meta(&meta.id).await.unwrap(),
        Some(meta.clone())
    );

    // A row written before the codec (the scan's JSON text) reads back as it was.
    let legacy = br#"{"sensor":{"x_mm":0.0,"y_mm":0.0,"yaw_deg":90.0,"angle_direction":"cw"},"layers":[{"z_mm":3.0,"angle_deg":[1.515625,1.53125,1.546875],"distance_mm":[512.25,null,512.25]}]}"#;
    let insert = format!(
        "INSERT INTO captures (id, created_at_us, layers, samples, sha256, size_bytes, body) \
         VALUES ('cap_0123456789abcdef0123456789abcdef', 0, 1, 3, '{}', {}, $1)",
        sha256_hex(legacy),
        legacy.len()
    );
    match &h.raw {
        Raw::Sqlite(pool) => sqlx::query(AssertSqlSafe(insert.clone()))
            .bind(&legacy[..])
            .execute(pool)
            .await
            .map(drop),
        Raw::Pg(pool) => sqlx::query(AssertSqlSafe(insert))
            .bind(&legacy[..])
            .execute(pool)
            .await
            .map(drop),
    }
    .unwrap();
    let old = h
        .storage
        .get_capture("cap_0123456789abcdef0123456789abcdef")
        .await
        .unwrap()
        .expect("stored");
    assert_eq!(old.scan.version(), 0);
    let mut expected = scan_from(b"abc");
    expected.rotations[0].distance_mm[1] = 0.0;
    assert_eq!(old.scan.decode().unwrap(), expected);

    let other = put(h, b"{}").await;
    assert_ne!(other, meta.id);
    assert!(h
        .storage
        .get_capture("cap_00000000000000000000000000000000")
        .await
        .unwrap()
        .is_none());
    assert!(h
        .storage
        .get_capture("../../etc/passwd")
        .await
        .unwrap()
        .is_none());
}

async fn capture_pagination(h: &Harness) {
    let mut ids = Vec::new();
    for i in 0..7 {
        // The first three share one creation time: the id breaks the tie.
        if i >= 3 {
            h.clock.advance(SECOND);
        }
        ids.push(put(h, format!("{{\"n\":{i}}}").as_bytes()).await);
    }
    let mut expected: Vec<(i128, String)> = Vec::new();
    for id in &ids {
        let m = h.storage.get_capture_meta(id).await.unwrap().unwrap();
        expected.push((m.created_at.unix_timestamp_nanos(), m.id));
    }
    expected.sort_by(|a, b| b.cmp(a));
    let expected: Vec<String> = expected.into_iter().map(|e| e.1).collect();

    let mut seen = Vec::new();
    let mut cursor: Option<String> = None;
    let mut pages = 0;
    loop {
        let page = h
            .storage
            .list_captures(PageRequest::new(cursor.as_deref(), 3), None)
            .await
            .unwrap();
        pages += 1;
        assert!(page.items.len() <= 3);
        seen.extend(page.items.iter().map(|m| m.id.clone()));
        match page.next_cursor {
            Some(c) => cursor = Some(c),
            None => break,
        }
    }
    assert_eq!(pages, 3);
    assert_eq!(seen, expected, "newest first, every capture once");

    let all = h
        .storage
        .list_captures(PageRequest::new(None, 1000), None)
        .await
        .unwrap();
    assert_eq!(all.items.len(), 7);
    assert!(all.next_cursor.is_none());
    for bad in ["nonsense", "00", ""] {
        assert!(
            matches!(
                h.storage
                    .list_captures(PageRequest::new(Some(bad), 3), None)
                    .await,
                Err(StorageError::InvalidCursor)
            ),
            "{bad:?}"
        );
    }
    for limit in [0, 1001] {
        assert!(matches!(
            h.storage
                .list_captures(PageRequest::new(None, limit), None)
                .await,
            Err(StorageError::InvalidArgument(_))
        ));
    }
}

async fn capture_delete(h: &Harness) {
    let free = put(h, b"free").await;
    let used = put(h, b"used").await;
    assert_eq!(
        h.storage.delete_capture(&free).await.unwrap(),
        CaptureDeletion::Deleted
    );
    assert_eq!(
        h.storage.delete_capture(&free).await.unwrap(),
        CaptureDeletion::NotFound
    );
    assert!(h.storage.get_capture(&free).await.unwrap().is_none());

    let job_id = enqueue(h, request(&[&used])).await;
    assert_eq!(
        h.storage.delete_capture(&used).await.unwrap(),
        CaptureDeletion::Referenced
    );
    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(
        h.storage.delete_capture(&used).await.unwrap(),
        CaptureDeletion::Referenced
    );
    assert!(h
        .storage
        .complete(
            Lease::new(&job_id, &c.lease_token),
            &json!({}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    assert_eq!(
        h.storage.delete_capture(&used).await.unwrap(),
        CaptureDeletion::Deleted
    );
}

/// Writes cut short at any point leave either a whole capture or none.
async fn capture_writes_are_atomic(h: &Harness) {
    let mut handles = Vec::new();
    for i in 0..24usize {
        let storage = h.storage.clone();
        let body = vec![b'x'; i * 4096 + 1];
        let task = tokio::spawn(async move {
            storage
                .put_capture(NewCapture {
                    scan: EncodedScan::encode(&scan_from(&body)),
                    bay_id: None,
                })
                .await
        });
        for _ in 0..(i % 6) {
            tokio::task::yield_now().await;
        }
        if i % 2 == 0 {
            task.abort();
        }
        handles.push(task);
    }
    let mut finished = HashSet::new();
    for task in handles {
        if let Ok(Ok(meta)) = task.await {
            finished.insert(meta.id);
        }
    }
    let listed = h
        .storage
        .list_captures(PageRequest::new(None, 1000), None)
        .await
        .unwrap();
    let listed_ids: HashSet<String> = listed.items.iter().map(|m| m.id.clone()).collect();
    assert!(
        finished.is_subset(&listed_ids),
        "every acknowledged write is stored"
    );
    assert!(
        listed_ids.len() >= 12,
        "the writes that were not cut short are stored"
    );
    for meta in listed.items {
        // get_capture checks the body against the stored sha256 and size.
        let capture = h
            .storage
            .get_capture(&meta.id)
            .await
            .unwrap()
            .expect("whole");
        assert_eq!(capture.scan.as_bytes().len() as u64, meta.size_bytes);
        let scan = capture.scan.decode().expect("a whole scan");
        assert_eq!(scan.rotations[0].z_mm as u64 % 4096, 1);
    }
}

async fn claim_and_complete_exactly_once(h: &Harness) {
    let id = enqueue(h, request(&[])).await;
    let queued = job(h, &id).await;
    assert_eq!(
        (queued.status, queued.attempts, queued.max_attempts),
        (JobStatus::Queued, 0, 3)
    );
    assert!(queued.id.starts_with("job_"));
    assert_eq!(queued.callback.status, CallbackStatus::None);

    let c = h
        .storage
        .claim("worker-a", LEASE)
        .await
        .unwrap()
        .expect("a job");
    assert_eq!(c.job.id, id);
    assert!(!c.rescued && !c.exhausted);
    assert_eq!((c.job.status, c.job.attempts), (JobStatus::Running, 1));
    assert_eq!(c.job.lease.owner.as_deref(), Some("worker-a"));
    assert_eq!(c.job.lease.token.as_deref(), Some(c.lease_token.as_str()));
    assert_eq!(c.job.started_at, Some(h.now()));
    assert_eq!(c.job.lease.expires_at, Some(h.now() + LEASE));
    assert!(
        h.storage.claim("worker-b", LEASE).await.unwrap().is_none(),
        "held by a lease"
    );

    let result = json!({"positions": [], "fused": null, "metrics": null});
    assert!(!h
        .storage
        .complete(
            Lease::new(&id, "lease_forged"),
            &result,
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    assert!(matches!(
        h.storage
            .complete(Lease::new(&id, &c.lease_token), &result, JobStatus::Failed)
            .await,
        Err(StorageError::InvalidArgument(_))
    ));
    h.clock.advance(SECOND);
    assert!(h
        .storage
        .complete(
            Lease::new(&id, &c.lease_token),
            &result,
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    assert!(
        !h.storage
            .complete(
                Lease::new(&id, &c.lease_token),
                &json!({"second": true}),
                JobStatus::Succeeded
            )
            .await
            .unwrap(),
        "a result is recorded once"
    );
    assert!(!h
        .storage
        .heartbeat(Lease::new(&id, &c.lease_token), LEASE)
        .await
        .unwrap());
    assert_eq!(
        h.storage
            .fail_attempt(Lease::new(&id, &c.lease_token), &json!({}), None)
            .await
            .unwrap(),
        None
    );
    assert!(!h
        .storage
        .release(Lease::new(&id, &c.lease_token))
        .await
        .unwrap());

    let done = job(h, &id).await;
    assert_eq!(done.status, JobStatus::Succeeded);
    assert_eq!(done.result, Some(result));
    assert_eq!(done.finished_at, Some(h.now()));
    assert!(done.lease.token.is_none() && done.lease.expires_at.is_none());
    assert!(h.storage.claim("worker-b", LEASE).await.unwrap().is_none());
}

async fn expired_lease_is_rescued(h: &Harness) {
    let id = enqueue(h, request(&[])).await;
    let a = h.storage.claim("a", LEASE).await.unwrap().unwrap();
    h.clock.advance(Duration::from_secs(20));
    assert!(h
        .storage
        .heartbeat(Lease::new(&id, &a.lease_token), LEASE)
        .await
        .unwrap());
    assert_eq!(job(h, &id).await.lease.expires_at, Some(h.now() + LEASE));
    h.clock.advance(Duration::from_secs(29));
    assert!(
        h.storage.claim("b", LEASE).await.unwrap().is_none(),
        "the heartbeat kept the lease"
    );
    h.clock.advance(Duration::from_secs(2));

    let b = h.storage.claim("b", LEASE).await.unwrap().expect("rescued");
    assert!(b.rescued && !b.exhausted);
    assert_ne!(b.lease_token, a.lease_token);
    assert_eq!((b.job.attempts, b.job.rescues), (2, 1));
    assert_eq!(b.job.lease.owner.as_deref(), Some("b"));

    assert!(
        !h.storage
            .heartbeat(Lease::new(&id, &a.lease_token), LEASE)
            .await
            .unwrap(),
        "a lost its lease"
    );
    assert!(!h
        .storage
        .complete(
            Lease::new(&id, &a.lease_token),
            &json!({"by": "a"}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    assert_eq!(
        h.storage
            .fail_attempt(Lease::new(&id, &a.lease_token), &json!({}), Some(h.now()))
            .await
            .unwrap(),
        None
    );
    assert!(h
        .storage
        .complete(
            Lease::new(&id, &b.lease_token),
            &json!({"by": "b"}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    assert_eq!(job(h, &id).await.result, Some(json!({"by": "b"})));
}

async fn retries_with_backoff_then_fails(h: &Harness) {
    let id = enqueue(h, request(&[])).await;
    for attempt in 1..=3u32 {
        let c = h
            .storage
            .claim("w", LEASE)
            .await
            .unwrap()
            .expect("eligible");
        assert_eq!(c.job.attempts, attempt);
        let error = json!({"title": "flaky", "attempt": attempt});
        let retry_at = h.now() + Duration::from_secs(10 * u64::from(attempt));
        let status = h
            .storage
            .fail_attempt(Lease::new(&id, &c.lease_token), &error, Some(retry_at))
            .await
            .unwrap();
        if attempt < 3 {
            assert_eq!(status, Some(JobStatus::Queued));
            let j = job(h, &id).await;
            assert_eq!((j.run_at, j.last_error), (retry_at, Some(error)));
            assert!(j.finished_at.is_none() && j.lease.token.is_none());
            h.clock
                .advance(Duration::from_secs(10 * u64::from(attempt)) - SECOND);
            assert!(
                h.storage.claim("w", LEASE).await.unwrap().is_none(),
                "backing off"
            );
            h.clock.advance(SECOND);
        } else {
            assert_eq!(status, Some(JobStatus::Failed));
        }
    }
    let failed = job(h, &id).await;
    assert_eq!((failed.status, failed.attempts), (JobStatus::Failed, 3));
    assert_eq!(
        failed.last_error,
        Some(json!({"title": "flaky", "attempt": 3}))
    );
    assert_eq!(failed.finished_at, Some(h.now()));
    h.clock.advance(Duration::from_secs(3600));
    assert!(h.storage.claim("w", LEASE).await.unwrap().is_none());

    // No retry time: failed at once, attempts left or not.
    let id = enqueue(h, request(&[])).await;
    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    let status = h
        .storage
        .fail_attempt(
            Lease::new(&id, &c.lease_token),
            &json!({"title": "bad"}),
            None,
        )
        .await;
    assert_eq!(status.unwrap(), Some(JobStatus::Failed));
}

async fn exhausted_rescue_is_flagged(h: &Harness) {
    let id = h
        .storage
        .enqueue(NewJob {
            max_attempts: 1,
            ..new_job(request(&[]))
        })
        .await
        .unwrap()
        .job
        .id;
    let _dead = h.storage.claim("dead", LEASE).await.unwrap().unwrap();
    h.clock.advance(LEASE + SECOND);
    let c = h.storage.claim("w", LEASE).await.unwrap().expect("rescued");
    assert!(c.rescued && c.exhausted);
    assert_eq!(c.job.attempts, 1, "never more attempts than allowed");
    let error = json!({"title": "lease expired"});
    let status = h
        .storage
        .fail_attempt(Lease::new(&id, &c.lease_token), &error, Some(h.now()))
        .await;
    assert_eq!(status.unwrap(), Some(JobStatus::Failed));
}

async fn idempotency_replay_mismatch_in_flight(h: &Harness) {
    let body = r#"{"positions":[{"label":"a","capture_id":"cap_x"}]}"#;
    let first = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("key-1", body),
            ..new_job(request(&["cap_x"]))
        })
        .await
        .unwrap();
    assert!(!first.replayed);
    assert_eq!(first.job.idempotency_key.as_deref(), Some("key-1"));

    let again = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("key-1", body),
            ..new_job(request(&["cap_x"]))
        })
        .await
        .unwrap();
    assert!(again.replayed);
    assert_eq!(again.job.id, first.job.id);
    assert_eq!(
        h.storage
            .list_jobs(JobFilter::default(), PageRequest::new(None, 1000))
            .await
            .unwrap()
            .items
            .len(),
        1
    );

    let other = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("key-1", "{}"),
            ..new_job(json!({}))
        })
        .await;
    assert!(
        matches!(other, Err(StorageError::IdempotencyMismatch)),
        "{other:?}"
    );

    // A key whose first request has reserved it but not inserted its job yet.
    h.insert_processing_key("key-2", &sha256_hex(b"{}")).await;
    let busy = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("key-2", "{}"),
            ..new_job(json!({}))
        })
        .await;
    assert!(
        matches!(busy, Err(StorageError::IdempotencyInFlight)),
        "{busy:?}"
    );
    let busy_other = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("key-2", "[]"),
            ..new_job(json!([]))
        })
        .await;
    assert!(
        matches!(busy_other, Err(StorageError::IdempotencyMismatch)),
        "{busy_other:?}"
    );
    // An abandoned reservation is taken over once it is old.
    h.clock.advance(Duration::from_secs(61));
    let taken = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("key-2", "{}"),
            ..new_job(json!({}))
        })
        .await
        .unwrap();
    assert!(!taken.replayed);

    // A refused enqueue frees its key.
    let full = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("key-3", "{}"),
            max_queue: 0,
            ..new_job(json!({}))
        })
        .await;
    assert!(
        matches!(full, Err(StorageError::QueueFull { .. })),
        "{full:?}"
    );
    let retried = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("key-3", "{}"),
            ..new_job(json!({}))
        })
        .await
        .unwrap();
    assert!(!retried.replayed);

    for bad in ["", "has space", &"k".repeat(256)] {
        let r = h
            .storage
            .enqueue(NewJob {
                idempotency: idem(bad, "{}"),
                ..new_job(json!({}))
            })
            .await;
        assert!(
            matches!(r, Err(StorageError::InvalidArgument(_))),
            "{bad:?}"
        );
    }
}

async fn idempotency_keys_are_kept_a_day(h: &Harness) {
    let first = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("day", "{}"),
            ..new_job(json!({}))
        })
        .await
        .unwrap();
    let policy = RetentionPolicy {
        finished_jobs: Duration::from_secs(365 * 86400),
        captures: Duration::from_secs(365 * 86400),
        idempotency_keys: Duration::from_secs(3600),
        results: Duration::from_secs(365 * 86400),
    };
    h.clock.advance(Duration::from_secs(23 * 3600));
    assert_eq!(
        h.storage.prune(policy).await.unwrap().idempotency_keys,
        0,
        "kept for 24 h at least"
    );
    let replay = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("day", "{}"),
            ..new_job(json!({}))
        })
        .await
        .unwrap();
    assert!(replay.replayed && replay.job.id == first.job.id);
    h.clock.advance(Duration::from_secs(2 * 3600));
    assert_eq!(h.storage.prune(policy).await.unwrap().idempotency_keys, 1);
    let fresh = h
        .storage
        .enqueue(NewJob {
            idempotency: idem("day", "{}"),
            ..new_job(json!({}))
        })
        .await
        .unwrap();
    assert!(!fresh.replayed && fresh.job.id != first.job.id);
}

async fn queue_depth_is_bounded(h: &Harness) {
    let limited = |n| NewJob {
        max_queue: 3,
        ..new_job(json!({"n": n}))
    };
    for n in 0..3 {
        h.storage.enqueue(limited(n)).await.unwrap();
    }
    let depth = h.storage.queue_depth().await.unwrap();
    assert_eq!((depth.queued, depth.running), (3, 0));
    let full = h.storage.enqueue(limited(3)).await;
    assert!(
        matches!(full, Err(StorageError::QueueFull { depth: 3, max: 3 })),
        "{full:?}"
    );

    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    let depth = h.storage.queue_depth().await.unwrap();
    assert_eq!((depth.queued, depth.running), (2, 1));
    assert!(matches!(
        h.storage.enqueue(limited(3)).await,
        Err(StorageError::QueueFull { .. })
    ));
    assert!(h
        .storage
        .complete(
            Lease::new(&c.job.id, &c.lease_token),
            &json!({}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    h.storage.enqueue(limited(3)).await.expect("room again");
    assert!(matches!(
        h.storage
            .enqueue(NewJob {
                max_attempts: 0,
                ..new_job(json!({}))
            })
            .await,
        Err(StorageError::InvalidArgument(_))
    ));
}

async fn cancel_queued_running_finished(h: &Harness) {
    let queued = enqueue(h, request(&[])).await;
    let c = h.storage.request_cancel(&queued).await.unwrap().unwrap();
    assert_eq!(c.status, JobStatus::Cancelled);
    assert!(c.cancel_requested);
    assert_eq!(c.finished_at, Some(h.now()));
    assert!(
        h.storage.claim("w", LEASE).await.unwrap().is_none(),
        "a cancelled job never runs"
    );

    let running = enqueue(h, request(&[])).await;
    let claimed = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    let r = h.storage.request_cancel(&running).await.unwrap().unwrap();
    assert_eq!(r.status, JobStatus::Running);
    assert!(r.cancel_requested);
    assert!(job(h, &running).await.cancel_requested);
    // The worker notices and records what it did so far, as cancelled.
    let partial = json!({"positions": [], "fused": null, "metrics": null});
    assert!(h
        .storage
        .complete(
            Lease::new(&running, &claimed.lease_token),
            &partial,
            JobStatus::Cancelled
        )
        .await
        .unwrap());
    assert_eq!(job(h, &running).await.status, JobStatus::Cancelled);

    let finished = enqueue(h, request(&[])).await;
    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    assert!(h
        .storage
        .complete(
            Lease::new(&finished, &c.lease_token),
            &json!({}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    let f = h.storage.request_cancel(&finished).await.unwrap().unwrap();
    assert_eq!(f.status, JobStatus::Succeeded);
    assert!(!f.cancel_requested);

    assert!(h
        .storage
        .request_cancel("job_00000000000000000000000000000000")
        .await
        .unwrap()
        .is_none());
}

async fn release_gives_the_attempt_back(h: &Harness) {
    let id = enqueue(h, request(&[])).await;
    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    assert!(!h
        .storage
        .release(Lease::new(&id, "lease_stale"))
        .await
        .unwrap());
    assert!(h
        .storage
        .release(Lease::new(&id, &c.lease_token))
        .await
        .unwrap());
    let j = job(h, &id).await;
    assert_eq!((j.status, j.attempts), (JobStatus::Queued, 0));
    assert_eq!(j.lease, LeaseState::default());
    assert!(!h
        .storage
        .heartbeat(Lease::new(&id, &c.lease_token), LEASE)
        .await
        .unwrap());

    let again = h
        .storage
        .claim("w2", LEASE)
        .await
        .unwrap()
        .expect("claimable at once");
    assert!(!again.rescued);
    assert_eq!(again.job.attempts, 1);
}

async fn list_jobs_pages_and_filters(h: &Harness) {
    let mut ids = Vec::new();
    for n in 0..5 {
        h.clock.advance(SECOND);
        ids.push(enqueue(h, json!({"n": n})).await);
    }
    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(c.job.id, ids[0], "the oldest job is claimed first");

    let first = h
        .storage
        .list_jobs(JobFilter::default(), PageRequest::new(None, 2))
        .await
        .unwrap();
    assert_eq!(
        first.items.iter().map(|j| j.id.clone()).collect::<Vec<_>>(),
        vec![ids[4].clone(), ids[3].clone()]
    );
    let second = h
        .storage
        .list_jobs(
            JobFilter::default(),
            PageRequest::new(first.next_cursor.as_deref(), 2),
        )
        .await
        .unwrap();
    assert_eq!(second.items[0].id, ids[2]);
    let third = h
        .storage
        .list_jobs(
            JobFilter::default(),
            PageRequest::new(second.next_cursor.as_deref(), 2),
        )
        .await
        .unwrap();
    assert_eq!(
        third.items.iter().map(|j| j.id.clone()).collect::<Vec<_>>(),
        vec![ids[0].clone()]
    );
    assert!(third.next_cursor.is_none());

    let running = h
        .storage
        .list_jobs(
            JobFilter::status(JobStatus::Running),
            PageRequest::new(None, 10),
        )
        .await
        .unwrap();
    assert_eq!(running.items.len(), 1);
    assert_eq!(running.items[0].id, ids[0]);
    let queued = h
        .storage
        .list_jobs(
            JobFilter::status(JobStatus::Queued),
            PageRequest::new(None, 3),
        )
        .await
        .unwrap();
    assert_eq!(queued.items.len(), 3);
    let rest = h
        .storage
        .list_jobs(
            JobFilter::status(JobStatus::Queued),
            PageRequest::new(queued.next_cursor.as_deref(), 3),
        )
        .await
        .unwrap();
    assert_eq!(
        rest.items.iter().map(|j| j.id.clone()).collect::<Vec<_>>(),
        vec![ids[1].clone()]
    );
    assert!(h
        .storage
        .list_jobs(
            JobFilter::status(JobStatus::Failed),
            PageRequest::new(None, 10)
        )
        .await
        .unwrap()
        .items
        .is_empty());
    assert!(matches!(
        h.storage
            .list_jobs(JobFilter::default(), PageRequest::new(Some("zz"), 2))
            .await,
        Err(StorageError::InvalidCursor)
    ));
}

async fn callback_bookkeeping(h: &Harness) {
    let with_url = |r: Value| {
        let mut r = r;
        r["callback_url"] = json!("https://hooks.example.test/portloc");
        r
    };
    let id = enqueue(h, with_url(request(&[]))).await;
    let j = job(h, &id).await;
    assert_eq!(
        j.callback.url.as_deref(),
        Some("https://hooks.example.test/portloc")
    );
    assert_eq!(
        (j.callback.status, j.callback.next_at),
        (CallbackStatus::Pending, None)
    );
    assert!(
        h.storage
            .claim_callbacks(10, LEASE)
            .await
            .unwrap()
            .is_empty(),
        "not finished yet"
    );

    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    assert!(h
        .storage
        .complete(
            Lease::new(&id, &c.lease_token),
            &json!({}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    let due = h.storage.claim_callbacks(10, LEASE).await.unwrap();
    assert_eq!(due.len(), 1);
    assert_eq!(due[0].id, id);
    assert!(
        h.storage
            .claim_callbacks(10, LEASE)
            .await
            .unwrap()
            .is_empty(),
        "held while delivering"
    );

    let next_at = h.now() + Duration::from_secs(5);
    let retry = CallbackOutcome::Retry {
        error: "HTTP 503".into(),
        next_at,
    };
    assert!(h.storage.record_callback(&id, retry).await.unwrap());
    let j = job(h, &id).await;
    assert_eq!(
        (j.callback.status, j.callback.attempts),
        (CallbackStatus::Pending, 1)
    );
    assert_eq!(j.callback.last_error.as_deref(), Some("HTTP 503"));
    h.clock.advance(Duration::from_secs(4));
    assert!(
        h.storage
            .claim_callbacks(10, LEASE)
            .await
            .unwrap()
            .is_empty(),
        "backing off"
    );
    h.clock.advance(SECOND);
    assert_eq!(h.storage.claim_callbacks(10, LEASE).await.unwrap().len(), 1);
    assert!(h
        .storage
        .record_callback(&id, CallbackOutcome::Delivered)
        .await
        .unwrap());
    let j = job(h, &id).await;
    assert_eq!(
        (j.callback.status, j.callback.attempts),
        (CallbackStatus::Delivered, 2)
    );
    assert!(!h
        .storage
        .record_callback(&id, CallbackOutcome::Delivered)
        .await
        .unwrap());

    // A hold that expires (the deliverer died) makes the callback due again.
    let cancelled = enqueue(h, with_url(json!({}))).await;
    h.storage.request_cancel(&cancelled).await.unwrap();
    assert_eq!(h.storage.claim_callbacks(10, LEASE).await.unwrap().len(), 1);
    h.clock.advance(LEASE + SECOND);
    let again = h.storage.claim_callbacks(10, LEASE).await.unwrap();
    assert_eq!(again.len(), 1);
    assert_eq!(again[0].status, JobStatus::Cancelled);
    let failed = CallbackOutcome::Failed {
        error: "gave up".into(),
    };
    assert!(h.storage.record_callback(&cancelled, failed).await.unwrap());
    assert_eq!(
        job(h, &cancelled).await.callback.status,
        CallbackStatus::Failed
    );
}

async fn retention_keeps_referenced_captures(h: &Harness) {
    let day = Duration::from_secs(86400);
    let policy = RetentionPolicy {
        finished_jobs: day,
        captures: 7 * day,
        idempotency_keys: day,
        results: 365 * day,
    };
    let queued_ref = put(h, b"queued").await;
    let running_ref = put(h, b"running").await;
    let finished_ref = put(h, b"finished").await;
    let unreferenced = put(h, b"alone").await;

    let finished = enqueue(h, request(&[&finished_ref])).await;
    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(c.job.id, finished);
    assert!(h
        .storage
        .complete(
            Lease::new(&finished, &c.lease_token),
            &json!({}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    let running = enqueue(h, request(&[&running_ref, &running_ref])).await;
    let r = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(r.job.id, running);
    let queued = enqueue(h, request(&[&queued_ref])).await;
    let mut pending = request(&[]);
    pending["callback_url"] = json!("https://hooks.example.test/x");
    let with_callback = enqueue(h, pending).await;
    h.storage.request_cancel(&with_callback).await.unwrap();

    h.clock.advance(10 * day);
    let young = put(h, b"young").await;
    let stats = h.storage.prune(policy).await.unwrap();
    assert_eq!((stats.jobs, stats.captures), (1, 2), "{stats:?}");
    let exists =
        |id: String| async move { h.storage.get_capture_meta(&id).await.unwrap().is_some() };
    assert!(
        exists(queued_ref.clone()).await,
        "a queued job's capture is kept"
    );
    assert!(
        exists(running_ref.clone()).await,
        "a running job's capture is kept"
    );
    assert!(!exists(finished_ref).await && !exists(unreferenced).await);
    assert!(exists(young.clone()).await);
    assert!(h.storage.get_job(&finished).await.unwrap().is_none());
    assert!(h.storage.get_job(&queued).await.unwrap().is_some());
    assert!(
        h.storage.get_job(&with_callback).await.unwrap().is_some(),
        "a job whose callback is pending is kept"
    );

    assert!(h
        .storage
        .record_callback(&with_callback, CallbackOutcome::Delivered)
        .await
        .unwrap());
    assert!(h
        .storage
        .complete(
            Lease::new(&running, &r.lease_token),
            &json!({}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    h.clock.advance(2 * day);
    let stats = h.storage.prune(policy).await.unwrap();
    assert_eq!((stats.jobs, stats.captures), (2, 1), "{stats:?}");
    assert!(!exists(running_ref).await);
    assert!(exists(queued_ref).await && exists(young).await);
}

async fn concurrent_claimers_get_disjoint_jobs(h: &Harness) {
    let mut all = HashSet::new();
    for n in 0..100 {
        all.insert(enqueue(h, json!({"n": n})).await);
    }
    let mut tasks = Vec::new();
    for w in 0..8 {
        let storage = h.storage.clone();
        tasks.push(tokio::spawn(async move {
            let mut mine = Vec::new();
            while let Some(c) = storage.claim(&format!("w{w}"), LEASE).await.expect("claim") {
                mine.push(c.job.id);
                tokio::task::yield_now().await;
            }
            mine
        }));
    }
    let mut claimed = Vec::new();
    for t in tasks {
        claimed.extend(t.await.unwrap());
    }
    let unique: HashSet<String> = claimed.iter().cloned().collect();
    assert_eq!(claimed.len(), 100, "no job was claimed twice");
    assert_eq!(unique, all);
    let depth = h.storage.queue_depth().await.unwrap();
    assert_eq!((depth.queued, depth.running), (0, 100));
}

// ---------------------------------------------------------------------------
// Results

fn located(capture_id: Option<&str>, scan: Option<&[u8]>) -> NewResult {
    NewResult {
        source: "locate".into(),
        job_id: None,
        position_label: None,
        position_index: None,
        capture_id: capture_id.map(Into::into),
        request: json!({"method": "fit", "tolerance_mm": 5.0}),
        scan: scan.map(|b| EncodedScan::encode(&scan_from(b))),
        outcome: "found".into(),
        response: json!({"centre_mm": {"x": 1.5, "y": -2.25, "z": 300.0}, "confidence": 0.93}),
        confidence: Some(0.93),
        engine_us: Some(12_345),
        total_us: Some(20_001),
    }
}

async fn put_result(h: &Harness, r: NewResult) -> String {
    h.storage.put_result(r).await.expect("put_result").id
}

/// Position `index` of `job_id`, as a worker records it.
fn position(job_id: &str, index: u32, capture_id: Option<&str>) -> NewResult {
    NewResult {
        source: "job".into(),
        job_id: Some(job_id.into()),
        position_label: Some(format!("p{index}")),
        position_index: Some(index),
        ..located(capture_id, None)
    }
}

/// Records a position that must be new.
async fn record(h: &Harness, token: &str, r: NewResult) -> portloc::storage::ResultMeta {
    match h.storage.record_position(token, r).await.unwrap() {
        PositionRecord::Recorded(meta) => meta,
        other => panic!("not recorded: {other:?}"),
    }
}

async fn result_round_trip(h: &Harness) {
    // A direct locate with an inline scan kept.
    let scan = br#"{"sensor":{"x_mm":0,"y_mm":0,"yaw_deg":90},"layers":[]}"#;
    let with_scan = located(None, Some(scan));
    let meta = h.storage.put_result(with_scan.clone()).await.unwrap();
    assert!(
        meta.id.starts_with("res_")
            && meta.id.len() == 36
            && meta.id[4..].bytes().all(|b| b.is_ascii_hexdigit()),
        "{}",
        meta.id
    );
    assert_eq!(meta.created_at, h.now());
    assert_eq!(
        (
            meta.source.as_str(),
            meta.outcome.as_str(),
            meta.confidence,
            meta.engine_us,
            meta.total_us
        ),
        ("locate", "found", Some(0.93), Some(12_345), Some(20_001))
    );
    assert!(meta.job_id.is_none() && meta.position_label.is_none() && meta.capture_id.is_none());
    let got = h
        .storage
        .get_result(&meta.id)
        .await
        .unwrap()
        .expect("stored");
    assert_eq!(got.meta, meta);
    assert_eq!(got.request, with_scan.request);
    assert_eq!(got.response, with_scan.response);
    assert_eq!(decoded(&got.scan), Some(scan_from(scan)));

    // A job position's not-found, from a stored capture, no scan copy, no
    // timings, recorded by the worker holding the job.
    let capture = put(h, b"{}").await;
    let job_id = enqueue(h, request(&[&capture])).await;
    let lease = h
        .storage
        .claim("w", LEASE)
        .await
        .unwrap()
        .unwrap()
        .lease_token;
    h.clock.advance(SECOND);
    let job_result = NewResult {
        position_label: Some("y+50".into()),
        outcome: "not_found".into(),
        response: json!({"type": "/problems/port-not-found", "status": 422}),
        confidence: None,
        engine_us: None,
        total_us: None,
        ..position(&job_id, 0, Some(&capture))
    };
    let meta2 = record(h, &lease, job_result.clone()).await;
    assert_ne!(meta2.id, meta.id);
    let got = h
        .storage
        .get_result(&meta2.id)
        .await
        .unwrap()
        .expect("stored");
    assert_eq!(got.meta, meta2);
    assert_eq!(got.meta.created_at, h.now());
    assert_eq!(got.meta.job_id, job_result.job_id);
    assert_eq!(got.meta.position_label.as_deref(), Some("y+50"));
    assert_eq!(got.meta.position_index, Some(0));
    assert_eq!(got.meta.capture_id.as_deref(), Some(capture.as_str()));
    assert_eq!(
        (got.meta.confidence, got.meta.engine_us, got.meta.total_us),
        (None, None, None)
    );
    assert!(got.scan.is_none());
    assert_eq!(got.response, job_result.response);

    // An empty scan copy is still a copy; an error outcome reads back too.
    let empty = h
        .storage
        .put_result(located(None, Some(b"")))
        .await
        .unwrap();
    assert_eq!(
        decoded(&h.storage.get_result(&empty.id).await.unwrap().unwrap().scan),
        Some(scan_from(b""))
    );
    let error = h
        .storage
        .put_result(NewResult {
            outcome: "error".into(),
            confidence: None,
            ..located(None, None)
        })
        .await
        .unwrap();
    assert_eq!(
        h.storage
            .get_result(&error.id)
            .await
            .unwrap()
            .unwrap()
            .meta
            .outcome,
        "error"
    );

    for unknown in [
        "res_00000000000000000000000000000000",
        "../../etc/passwd",
        "",
        &capture,
    ] {
        assert!(
            h.storage.get_result(unknown).await.unwrap().is_none(),
            "{unknown}"
        );
    }
}

async fn result_rejects_bad_input(h: &Harness) {
    let bad = [
        NewResult {
            source: "cli".into(),
            ..located(None, None)
        },
        NewResult {
            outcome: "maybe".into(),
            ..located(None, None)
        },
        NewResult {
            source: "job".into(),
            ..located(None, None)
        },
        NewResult {
            job_id: Some("job_x".into()),
            ..located(None, None)
        },
        NewResult {
            position_index: Some(0),
            ..located(None, None)
        },
        // a job's position goes through record_position
        position("job_x", 0, None),
        NewResult {
            confidence: Some(f64::NAN),
            ..located(None, None)
        },
        NewResult {
            confidence: Some(f64::INFINITY),
            ..located(None, None)
        },
        NewResult {
            engine_us: Some(u64::MAX),
            ..located(None, None)
        },
        NewResult {
            total_us: Some(1 << 63),
            ..located(None, None)
        },
    ];
    for r in bad {
        assert!(
            matches!(
                h.storage.put_result(r.clone()).await,
                Err(StorageError::InvalidArgument(_))
            ),
            "{r:?}"
        );
    }
    let page = h
        .storage
        .list_results(PageRequest::new(None, 10), None)
        .await
        .unwrap();
    assert!(
        page.items.is_empty() && page.next_cursor.is_none(),
        "nothing was written"
    );
}

async fn result_pagination_and_since(h: &Harness) {
    let t0 = h.now();
    let mut ids = Vec::new();
    for i in 0..7u64 {
        // The first three share one creation time: the id breaks the tie.
        if i >= 3 {
            h.clock.advance(SECOND);
        }
        ids.push(
            put_result(
                h,
                NewResult {
                    total_us: Some(i),
                    ..located(None, None)
                },
            )
            .await,
        );
    }
    let mut expected: Vec<(i128, String)> = Vec::new();
    for id in &ids {
        let m = h.storage.get_result(id).await.unwrap().unwrap().meta;
        expected.push((m.created_at.unix_timestamp_nanos(), m.id));
    }
    expected.sort_by(|a, b| b.cmp(a));
    let expected: Vec<String> = expected.into_iter().map(|e| e.1).collect();
    assert_eq!(
        expected[..4],
        [&ids[6], &ids[5], &ids[4], &ids[3]].map(String::clone)
    );

    let walk = |since: Option<time::OffsetDateTime>, limit: u32| async move {
        let mut seen = Vec::new();
        let mut cursor: Option<String> = None;
        let mut pages = 0;
        loop {
            let page = h
                .storage
                .list_results(PageRequest::new(cursor.as_deref(), limit), since)
                .await
                .unwrap();
            pages += 1;
            assert!(page.items.len() <= limit as usize);
            seen.extend(page.items.into_iter().map(|m| m.id));
            match page.next_cursor {
                Some(c) => cursor = Some(c),
                None => break,
            }
        }
        (seen, pages)
    };
    let (seen, pages) = walk(None, 3).await;
    assert_eq!(pages, 3);
    assert_eq!(seen, expected, "newest first, every result once");
    assert_eq!(walk(None, 1).await, (expected.clone(), 7));

    // since is inclusive: t0 + 2 s keeps the results made at +2, +3 and +4 s.
    let since = t0 + 2 * SECOND;
    let (seen, pages) = walk(Some(since), 2).await;
    assert_eq!(seen, expected[..3].to_vec());
    assert_eq!(pages, 2);
    assert_eq!(walk(Some(t0), 1000).await, (expected.clone(), 1));
    assert_eq!(walk(Some(t0 - SECOND), 1000).await.0, expected);
    assert!(walk(Some(h.now() + time::Duration::microseconds(1)), 5)
        .await
        .0
        .is_empty());
    assert_eq!(walk(Some(h.now()), 5).await.0, expected[..1].to_vec());

    // A list gives the metadata as stored.
    let all = h
        .storage
        .list_results(PageRequest::new(None, 1000), None)
        .await
        .unwrap();
    assert_eq!(all.items.len(), 7);
    assert!(all.next_cursor.is_none());
    for m in &all.items {
        assert_eq!(h.storage.get_result(&m.id).await.unwrap().unwrap().meta, *m);
    }

    for bad in ["nonsense", "00", ""] {
        assert!(
            matches!(
                h.storage
                    .list_results(PageRequest::new(Some(bad), 3), None)
                    .await,
                Err(StorageError::InvalidCursor)
            ),
            "{bad:?}"
        );
    }
    // Another list's cursor is not a results cursor.
    put(h, b"a").await;
    put(h, b"b").await;
    let captures_cursor = h
        .storage
        .list_captures(PageRequest::new(None, 1), None)
        .await
        .unwrap()
        .next_cursor
        .unwrap();
    assert!(matches!(
        h.storage
            .list_results(PageRequest::new(Some(&captures_cursor), 3), None)
            .await,
        Err(StorageError::InvalidCursor)
    ));
    for limit in [0, 1001] {
        assert!(matches!(
            h.storage
                .list_results(PageRequest::new(None, limit), None)
                .await,
            Err(StorageError::InvalidArgument(_))
        ));
    }
}

async fn results_are_pruned_by_age(h: &Harness) {
    let day = Duration::from_secs(86400);
    let policy = RetentionPolicy {
        finished_jobs: 365 * day,
        captures: 365 * day,
        idempotency_keys: day,
        results: 7 * day,
    };
    let old = put_result(h, located(None, Some(b"{}"))).await;
    let job_id = enqueue(h, request(&[])).await;
    let lease = h
        .storage
        .claim("w", LEASE)
        .await
        .unwrap()
        .unwrap()
        .lease_token;
    let old_job = record(h, &lease, position(&job_id, 0, None)).await.id;
    h.clock.advance(5 * day);
    let middle = put_result(h, located(None, None)).await;
    h.clock.advance(2 * day);
    // The first two are now exactly 7 days old: not older than the retention.
    assert_eq!(h.storage.prune(policy).await.unwrap().results, 0);
    h.clock.advance(SECOND);
    let young = put_result(h, located(None, None)).await;
    let stats = h.storage.prune(policy).await.unwrap();
    assert_eq!(stats.results, 2, "{stats:?}");
    assert_eq!((stats.jobs, stats.captures), (0, 0), "{stats:?}");
    for gone in [&old, &old_job] {
        assert!(h.storage.get_result(gone).await.unwrap().is_none());
    }
    let listed: Vec<String> = h
        .storage
        .list_results(PageRequest::new(None, 10), None)
        .await
        .unwrap()
        .items
        .into_iter()
        .map(|m| m.id)
        .collect();
    assert_eq!(listed, vec![young.clone(), middle.clone()]);
    assert_eq!(h.storage.prune(policy).await.unwrap().results, 0);
    h.clock.advance(6 * day);
    assert_eq!(h.storage.prune(policy).await.unwrap().results, 1);
    assert!(h.storage.get_result(&middle).await.unwrap().is_none());
    assert!(h.storage.get_result(&young).await.unwrap().is_some());
}

async fn result_outlives_its_capture_and_job(h: &Harness) {
    let day = Duration::from_secs(86400);
    // Deleting a capture a result refers to is not blocked by the result.
    let capture = put(h, b"{\"scan\":1}").await;
    let direct = put_result(h, located(Some(&capture), None)).await;
    assert_eq!(
        h.storage.delete_capture(&capture).await.unwrap(),
        CaptureDeletion::Deleted
    );
    let got = h.storage.get_result(&direct).await.unwrap().expect("kept");
    assert_eq!(got.meta.capture_id.as_deref(), Some(capture.as_str()));

    // Neither does a result keep its job's capture, nor the job, from pruning.
    let pruned_capture = put(h, b"{\"scan\":2}").await;
    let job_id = enqueue(h, request(&[&pruned_capture])).await;
    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    let in_job = record(
        h,
        &c.lease_token,
        position(&job_id, 0, Some(&pruned_capture)),
    )
    .await
    .id;
    assert!(h
        .storage
        .complete(
            Lease::new(&job_id, &c.lease_token),
            &json!({}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    h.clock.advance(10 * day);
    let stats = h
        .storage
        .prune(RetentionPolicy {
            finished_jobs: day,
            captures: day,
            idempotency_keys: day,
            results: 30 * day,
        })
        .await
        .unwrap();
    assert_eq!(
        (stats.jobs, stats.captures, stats.results),
        (1, 1, 0),
        "{stats:?}"
    );
    assert!(h.storage.get_job(&job_id).await.unwrap().is_none());
    assert!(h
        .storage
        .get_capture_meta(&pruned_capture)
        .await
        .unwrap()
        .is_none());
    let got = h.storage.get_result(&in_job).await.unwrap().expect("kept");
    assert_eq!(got.meta.job_id.as_deref(), Some(job_id.as_str()));
    assert_eq!(
        got.meta.capture_id.as_deref(),
        Some(pruned_capture.as_str())
    );
    assert!(h.storage.get_result(&direct).await.unwrap().is_some());
}

/// A job's position has one result, by the unique constraint on (job,
/// position index): a second record is refused and the first one stands;
/// only the lease holder records; two racing records leave one.
async fn positions_are_recorded_exactly_once(h: &Harness) {
    let job_id = enqueue(h, request(&[])).await;
    let first = h.storage.claim("a", LEASE).await.unwrap().unwrap();
    let m0 = record(h, &first.lease_token, position(&job_id, 0, None)).await;
    assert_eq!(m0.position_index, Some(0));
    let again = NewResult {
        response: json!({"another": "answer"}),
        ..position(&job_id, 0, None)
    };
    match h
        .storage
        .record_position(&first.lease_token, again)
        .await
        .unwrap()
    {
        PositionRecord::AlreadyRecorded(p) => {
            assert_eq!((p.index, p.meta.id.as_str()), (0, m0.id.as_str()));
            assert_eq!(
                p.response,
                located(None, None).response,
                "the first record stands"
            );
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        h.storage
            .record_position("lease_not-the-holder", position(&job_id, 1, None))
            .await
            .unwrap(),
        PositionRecord::LeaseLost
    );
    // The lease expires and another worker rescues the job: the first holder
    // records nothing more, the rescuer resumes after position 0.
    h.clock.advance(LEASE + SECOND);
    let rescuer = h.storage.claim("b", LEASE).await.unwrap().unwrap();
    assert!(rescuer.rescued);
    assert_eq!(
        h.storage
            .record_position(&first.lease_token, position(&job_id, 1, None))
            .await
            .unwrap(),
        PositionRecord::LeaseLost
    );
    let recorded = h.storage.recorded_positions(&job_id).await.unwrap();
    assert_eq!(
        recorded
            .iter()
            .map(|p| (p.index, p.meta.id.clone()))
            .collect::<Vec<_>>(),
        vec![(0, m0.id.clone())]
    );
    let m1 = record(h, &rescuer.lease_token, position(&job_id, 1, None)).await;
    // Two records of one position at once: one is written.
    let (a, b) = tokio::join!(
        h.storage
            .record_position(&rescuer.lease_token, position(&job_id, 2, None)),
        h.storage
            .record_position(&rescuer.lease_token, position(&job_id, 2, None)),
    );
    let written = [a.unwrap(), b.unwrap()]
        .into_iter()
        .filter(|r| matches!(r, PositionRecord::Recorded(_)))
        .count();
    assert_eq!(written, 1);
    let recorded = h.storage.recorded_positions(&job_id).await.unwrap();
    assert_eq!(
        recorded.iter().map(|p| p.index).collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
    assert_eq!(recorded[1].meta.id, m1.id);
    // By a constraint, not by luck: the database itself refuses a second row.
    let dup = format!(
        "INSERT INTO results (id, created_at_us, source, job_id, position_index, outcome, request, response) \
         VALUES ('res_dup', 0, 'job', '{job_id}', 1, 'found', '{{}}', '{{}}')"
    );
    let refused = match &h.raw {
        Raw::Sqlite(pool) => sqlx::query(AssertSqlSafe(dup)).execute(pool).await.is_err(),
        Raw::Pg(pool) => sqlx::query(AssertSqlSafe(dup)).execute(pool).await.is_err(),
    };
    assert!(refused, "a second row for (job, position 1) was accepted");
    assert!(h
        .storage
        .recorded_positions("job_none")
        .await
        .unwrap()
        .is_empty());
}

// ---------------------------------------------------------------------------
// Worker pool

/// A locator driven by each position's `fake` instruction:
/// `{"ok": [x, y, z]}`, `"not_found"`, `"invalid"`, `{"transient": n}`
/// (fails the first n calls), `"block"` (waits for the gate).
struct FakeLocator {
    calls: Mutex<HashMap<(String, usize), u32>>,
    started: AtomicUsize,
    gate: Semaphore,
}

impl FakeLocator {
    fn new() -> Self {
        FakeLocator {
            calls: Mutex::default(),
            started: AtomicUsize::new(0),
            gate: Semaphore::new(0),
        }
    }
}

fn locate_body(c: &Value) -> Value {
    json!({
        "center_mm": {"x": c[0], "y": c[1], "z": c[2]},
        "covariance_mm2": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "normal": {"x": 0.0, "y": 1.0, "z": 0.0},
    })
}

#[async_trait::async_trait]
impl PositionLocator for FakeLocator {
    async fn locate_position(
        &self,
        job_id: &str,
        job_request: &Value,
        index: usize,
    ) -> PositionRun {
        let outcome = self.run(job_request, index).await;
        let (kind, response) = match &outcome {
            Ok(body) => ("found", body.clone()),
            Err(PositionError::NotFound(p)) => ("not_found", p.clone()),
            Err(PositionError::Invalid(p)) => ("error", p.clone()),
            Err(PositionError::Transient(_)) => {
                return PositionRun {
                    outcome,
                    record: None,
                }
            }
        };
        let record = NewResult {
            source: "job".into(),
            job_id: Some(job_id.into()),
            position_label: Some(format!("pos-{index}")),
            position_index: Some(index as u32),
            capture_id: None,
            request: json!({"tag": job_request["tag"]}),
            scan: None,
            outcome: kind.into(),
            response,
            confidence: None,
            engine_us: None,
            total_us: None,
        };
        PositionRun {
            outcome,
            record: Some(record),
        }
    }
}

impl FakeLocator {
    async fn run(&self, job_request: &Value, index: usize) -> Result<Value, PositionError> {
        let tag = job_request["tag"].as_str().unwrap_or_default().to_string();
        let calls = {
            let mut calls = self.calls.lock().unwrap();
            let n = calls.entry((tag, index)).or_insert(0);
            *n += 1;
            *n
        };
        let fake = &job_request["positions"][index]["fake"];
        if let Some(c) = fake.get("ok") {
            return Ok(locate_body(c));
        }
        if let Some(n) = fake.get("transient").and_then(Value::as_u64) {
            return if u64::from(calls) <= n {
                Err(PositionError::Transient(format!("flaky, call {calls}")))
            } else {
                Ok(locate_body(&json!([0.0, 0.0, 0.0])))
            };
        }
        match fake.as_str() {
            Some("not_found") => Err(PositionError::NotFound(json!({"title": "port not found"}))),
            Some("invalid") => Err(PositionError::Invalid(json!({"title": "unknown capture"}))),
            Some("block") => {
                self.started.fetch_add(1, Ordering::SeqCst);
                let _permit = self.gate.acquire().await.expect("the gate stays open");
                Ok(locate_body(&json!([1.0, 2.0, 3.0])))
            }
            _ => panic!("unknown fake instruction {fake}"),
        }
    }
}

fn runner_config() -> JobRunnerConfig {
    JobRunnerConfig {
        concurrency: 2,
        lease: LEASE,
        heartbeat_interval: Duration::from_secs(10),
        poll_interval: Duration::from_millis(100),
        max_attempts: 3,
        backoff: Backoff {
            base: SECOND,
            cap: Duration::from_secs(4),
        },
        rng_seed: Some(42),
        grace_period: Duration::from_secs(60),
        worker_name: "test".into(),
        callback: CallbackConfig {
            poll_interval: Duration::from_millis(100),
            ..CallbackConfig::default()
        },
    }
}

struct Pool {
    runner: JobRunner,
    shutdown: CancellationToken,
    locator: Arc<FakeLocator>,
}

/// Starts a runner. Time is paused first, unless `real_time`.
///
/// Paused tokio time jumps to the next timer whenever the runtime is idle,
/// which it is while a query is in flight; a 1 ms ticker keeps those jumps
/// small, so virtual time runs ahead of real time only by a bounded factor
/// and the grace period cannot elapse during the few queries of a test step.
fn start(h: &Harness, config: JobRunnerConfig, real_time: bool) -> Pool {
    if !real_time {
        tokio::time::pause();
        tokio::spawn(async {
            loop {
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
        });
    }
    let locator = Arc::new(FakeLocator::new());
    let shutdown = CancellationToken::new();
    let runner = JobRunner::spawn(h.storage.clone(), locator.clone(), config, shutdown.clone())
        .expect("a valid runner configuration");
    Pool {
        runner,
        shutdown,
        locator,
    }
}

fn job_request(tag: &str, fakes: &[Value]) -> Value {
    let positions: Vec<Value> = fakes
        .iter()
        .enumerate()
        .map(|(i, f)| json!({"label": format!("pos-{i}"), "scan": {}, "fake": f}))
        .collect();
    json!({"tag": tag, "positions": positions, "method": "fit", "tolerance_mm": 5.0})
}

async fn wait_status(h: &Harness, id: &str, status: JobStatus) -> portloc::storage::JobRecord {
    eventually(&format!("{id} is {status}"), || async {
        h.storage.get_job(id).await.unwrap().unwrap().status == status
    })
    .await;
    job(h, id).await
}

fn stats(p: &Pool) -> portloc::jobs::JobStatsSnapshot {
    p.runner.stats().snapshot()
}

/// The counters once no job is running: a job's row changes before its
/// worker has counted it.
async fn settled_stats(p: &Pool) -> portloc::jobs::JobStatsSnapshot {
    eventually("no job is running", || async { stats(p).running == 0 }).await;
    stats(p)
}

async fn stop(p: Pool) {
    p.shutdown.cancel();
    p.runner.join().await;
}

async fn runner_runs_fuses_and_scores(h: &Harness) {
    let p = start(h, runner_config(), false);
    let mut req = job_request(
        "fuse",
        &[
            json!({"ok": [307.0, 9.0, 171.0]}),
            json!("not_found"),
            json!({"ok": [303.0, 9.0, 169.0]}),
            json!("invalid"),
        ],
    );
    req["truth_mm"] = json!({"x": 305.0, "y": 0.0, "z": 170.0});
    let id = enqueue(h, req).await;
    p.runner.waker().wake();
    let done = wait_status(h, &id, JobStatus::Succeeded).await;
    assert_eq!((done.attempts, done.rescues), (1, 0));

    let doc = job_json(&done);
    assert_eq!(doc["id"], json!(id));
    assert_eq!(doc["status"], "succeeded");
    assert!(doc["created_at"].as_str().unwrap().ends_with('Z'));
    assert!(doc["finished_at"].is_string() && doc["started_at"].is_string());
    assert!(doc["callback"].is_null());
    let statuses: Vec<&str> = doc["positions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["status"].as_str().unwrap())
        .collect();
    assert_eq!(statuses, ["succeeded", "not_found", "succeeded", "failed"]);
    assert_eq!(doc["positions"][0]["label"], "pos-0");
    assert_eq!(doc["positions"][0]["result"]["center_mm"]["x"], 307.0);
    assert_eq!(doc["positions"][3]["error"]["title"], "unknown capture");
    assert_eq!(doc["fused"]["positions_used"], 2);
    assert!((doc["fused"]["center_mm"]["x"].as_f64().unwrap() - 305.0).abs() < 1e-9);
    assert!(doc["fused"]["confidence"].as_f64().unwrap() > 0.0);
    let mae = doc["metrics"]["mae_mm"].as_f64().unwrap();
    assert!((mae - 5f64.sqrt()).abs() < 1e-9, "{mae}");
    assert_eq!(doc["metrics"]["per_position"][1]["label"], "pos-2");

    let no_positions = enqueue(h, json!({"tag": "empty", "positions": []})).await;
    let failed = wait_status(h, &no_positions, JobStatus::Failed).await;
    assert!(failed.last_error.unwrap()["title"]
        .as_str()
        .unwrap()
        .contains("no positions"));
    let s = settled_stats(&p).await;
    assert_eq!((s.succeeded, s.failed, s.running), (1, 1, 0));
    stop(p).await;
}

async fn runner_retries_then_fails(h: &Harness) {
    let p = start(h, runner_config(), false);
    let flaky = enqueue(
        h,
        job_request(
            "flaky",
            &[json!({"ok": [0, 0, 0]}), json!({"transient": 1})],
        ),
    )
    .await;
    let broken = h
        .storage
        .enqueue(NewJob {
            max_attempts: 2,
            ..new_job(job_request("broken", &[json!({"transient": 99})]))
        })
        .await
        .unwrap()
        .job
        .id;

    // Each failed attempt waits for its backoff on the storage clock.
    eventually("both jobs failed once", || async {
        let (a, b) = (job(h, &flaky).await, job(h, &broken).await);
        a.status == JobStatus::Queued
            && a.attempts == 1
            && b.status == JobStatus::Queued
            && b.attempts == 1
    })
    .await;
    let f = job(h, &flaky).await;
    assert!(f.run_at > h.now() - SECOND && f.run_at <= h.now() + Duration::from_secs(1));
    assert_eq!(f.last_error.as_ref().unwrap()["detail"], "flaky, call 1");
    assert_eq!(f.last_error.as_ref().unwrap()["position"], 1);
    let b = job(h, &broken).await;
    assert!(
        b.run_at <= h.now() + Duration::from_secs(1),
        "first retry within base"
    );

    h.clock.advance(Duration::from_secs(5));
    let f = wait_status(h, &flaky, JobStatus::Succeeded).await;
    assert_eq!(f.attempts, 2);
    eventually("the broken job failed twice", || async {
        let b = job(h, &broken).await;
        b.status == JobStatus::Failed || (b.status == JobStatus::Queued && b.attempts == 2)
    })
    .await;
    h.clock.advance(Duration::from_secs(5));
    let b = wait_status(h, &broken, JobStatus::Failed).await;
    assert_eq!(b.attempts, 2);
    assert_eq!(b.last_error.as_ref().unwrap()["detail"], "flaky, call 2");
    let s = settled_stats(&p).await;
    assert_eq!((s.retries, s.succeeded, s.failed), (2, 1, 1), "{s:?}");
    stop(p).await;
}

async fn runner_cancels_between_positions(h: &Harness) {
    let p = start(h, runner_config(), false);
    let id = enqueue(
        h,
        job_request(
            "cancel",
            &[
                json!("block"),
                json!({"ok": [0, 0, 0]}),
                json!({"ok": [0, 0, 0]}),
            ],
        ),
    )
    .await;
    eventually("the first position runs", || async {
        p.locator.started.load(Ordering::SeqCst) == 1
    })
    .await;
    let r = h.storage.request_cancel(&id).await.unwrap().unwrap();
    assert!(r.status == JobStatus::Running && r.cancel_requested);
    p.locator.gate.add_permits(1);
    let done = wait_status(h, &id, JobStatus::Cancelled).await;
    let positions = done.result.as_ref().unwrap()["positions"]
        .as_array()
        .unwrap()
        .clone();
    assert_eq!(positions.len(), 1, "stopped at the next position");
    assert_eq!(positions[0]["status"], "succeeded");
    assert_eq!(done.result.as_ref().unwrap()["fused"]["positions_used"], 1);
    assert_eq!(settled_stats(&p).await.cancelled, 1);
    let calls = p.locator.calls.lock().unwrap().len();
    assert_eq!(calls, 1);
    stop(p).await;
}

async fn runner_heartbeats_the_lease(h: &Harness) {
    let p = start(h, runner_config(), false);
    let id = enqueue(h, job_request("beat", &[json!("block")])).await;
    eventually("the position runs", || async {
        p.locator.started.load(Ordering::SeqCst) == 1
    })
    .await;
    let first = job(h, &id).await.lease.expires_at.unwrap();
    h.clock.advance(Duration::from_secs(25));
    eventually("a heartbeat extends the lease", || async {
        job(h, &id).await.lease.expires_at.unwrap() > first
    })
    .await;
    h.clock.advance(Duration::from_secs(25));
    assert!(
        h.storage.claim("rival", LEASE).await.unwrap().is_none(),
        "the lease is held"
    );
    p.locator.gate.add_permits(1);
    let done = wait_status(h, &id, JobStatus::Succeeded).await;
    assert_eq!((done.attempts, done.rescues), (1, 0));
    stop(p).await;
}

async fn runner_loses_a_rescued_job(h: &Harness) {
    let p = start(
        h,
        JobRunnerConfig {
            concurrency: 1,
            ..runner_config()
        },
        false,
    );
    let id = enqueue(h, job_request("rescued", &[json!("block")])).await;
    eventually("the position runs", || async {
        p.locator.started.load(Ordering::SeqCst) == 1
    })
    .await;
    // The runner's lease expires and a rival worker takes the job over.
    let rival = Arc::new(Mutex::new(None));
    eventually("a rival rescues the job", || async {
        h.clock.advance(LEASE + SECOND);
        let c = h.storage.claim("rival", LEASE).await.unwrap();
        let got = c.is_some();
        *rival.lock().unwrap() = c;
        got
    })
    .await;
    let rival = rival.lock().unwrap().take().unwrap();
    assert!(rival.rescued && rival.job.id == id);
    p.locator.gate.add_permits(1);
    eventually("the runner gives the job up", || async {
        stats(&p).running == 0
    })
    .await;
    assert!(h
        .storage
        .complete(
            Lease::new(&id, &rival.lease_token),
            &json!({"by": "rival"}),
            JobStatus::Succeeded
        )
        .await
        .unwrap());
    let done = job(h, &id).await;
    assert_eq!(
        done.result,
        Some(json!({"by": "rival"})),
        "only the lease holder records"
    );
    assert_eq!(stats(&p).succeeded, 0);
    stop(p).await;
}

/// A worker killed after recording some positions (its tasks dropped, as
/// by SIGKILL): the rescuer takes those from their records, runs only the
/// rest, and the fused figures are those of the recorded results.
async fn runner_resumes_a_killed_job_after_its_recorded_positions(h: &Harness) {
    let one = JobRunnerConfig {
        concurrency: 1,
        ..runner_config()
    };
    let p = start(h, one.clone(), false);
    let mut req = job_request(
        "resumed",
        &[
            json!({"ok": [307.0, 9.0, 171.0]}),
            json!({"ok": [303.0, 9.0, 169.0]}),
            json!("block"),
        ],
    );
    req["truth_mm"] = json!({"x": 305.0, "y": 0.0, "z": 170.0});
    let id = enqueue(h, req).await;
    eventually("the third position runs", || async {
        p.locator.started.load(Ordering::SeqCst) == 1
    })
    .await;
    let before = h.storage.recorded_positions(&id).await.unwrap();
    assert_eq!(
        before.iter().map(|r| r.index).collect::<Vec<_>>(),
        vec![0, 1]
    );
    drop(p); // killed: nothing more is written, the lease is left to expire
    let rescuer = start(h, one, true); // time is paused already
    rescuer.locator.gate.add_permits(1);
    h.clock.advance(LEASE + SECOND);
    let done = wait_status(h, &id, JobStatus::Succeeded).await;
    let calls = rescuer.locator.calls.lock().unwrap().clone();
    assert_eq!(
        calls,
        HashMap::from([(("resumed".to_string(), 2), 1)]),
        "only the unrecorded position ran again"
    );
    let st = settled_stats(&rescuer).await;
    assert_eq!((st.rescues, st.positions_resumed), (1, 2));
    let recorded = h.storage.recorded_positions(&id).await.unwrap();
    assert_eq!(recorded.len(), 3);
    assert_eq!(recorded[0].meta.id, before[0].meta.id);
    let result = done.result.unwrap();
    for (i, r) in recorded.iter().enumerate() {
        assert_eq!(
            result["positions"][i]["result"]["result_id"],
            r.meta.id.as_str()
        );
    }
    assert_eq!(result["fused"]["positions_used"], 3);
    assert!(result["metrics"]["mae_mm"].as_f64().is_some(), "{result}");
    stop(rescuer).await;
}

async fn runner_releases_at_shutdown(h: &Harness) {
    let p = start(
        h,
        JobRunnerConfig {
            concurrency: 1,
            ..runner_config()
        },
        false,
    );
    let stuck = enqueue(h, job_request("stuck", &[json!("block")])).await;
    eventually("the job runs", || async {
        p.locator.started.load(Ordering::SeqCst) == 1
    })
    .await;
    let waiting = enqueue(h, job_request("waiting", &[json!({"ok": [0, 0, 0]})])).await;
    let s = p.runner.stats();
    let Pool {
        runner,
        shutdown,
        locator: _locator,
    } = p;
    shutdown.cancel();
    let started = tokio::time::Instant::now();
    runner.join().await;
    assert!(
        started.elapsed() >= Duration::from_secs(60),
        "waited for the grace period"
    );
    let j = job(h, &stuck).await;
    assert_eq!(
        (j.status, j.attempts),
        (JobStatus::Queued, 0),
        "released without spending an attempt"
    );
    assert!(j.lease.token.is_none());
    let w = job(h, &waiting).await;
    assert_eq!(
        (w.status, w.attempts),
        (JobStatus::Queued, 0),
        "nothing is claimed after shutdown"
    );
    assert_eq!(s.snapshot().released, 1);
    assert_eq!(s.snapshot().running, 0);
}

async fn runner_finishes_within_grace(h: &Harness) {
    let p = start(
        h,
        JobRunnerConfig {
            concurrency: 1,
            ..runner_config()
        },
        false,
    );
    let id = enqueue(
        h,
        job_request("graceful", &[json!("block"), json!({"ok": [0, 0, 0]})]),
    )
    .await;
    eventually("the job runs", || async {
        p.locator.started.load(Ordering::SeqCst) == 1
    })
    .await;
    p.shutdown.cancel();
    p.locator.gate.add_permits(1);
    let s = p.runner.stats();
    p.runner.join().await;
    let done = job(h, &id).await;
    assert_eq!(
        done.status,
        JobStatus::Succeeded,
        "a running job may finish within the grace period"
    );
    assert_eq!((s.snapshot().released, s.snapshot().succeeded), (0, 1));
}

/// Callbacks in real time against a local receiver: one answers 500 twice
/// and then 200, the other always 500.
async fn runner_delivers_callbacks(h: &Harness) {
    use axum::http::StatusCode;
    use axum::routing::post;
    let received: Arc<Mutex<Vec<(String, Value)>>> = Arc::default();
    let app = {
        let (ok_later, always_500) = (received.clone(), received.clone());
        axum::Router::new()
            .route(
                "/ok-later",
                post(move |axum::Json(body): axum::Json<Value>| {
                    let received = ok_later.clone();
                    async move {
                        let mut r = received.lock().unwrap();
                        r.push(("ok-later".into(), body));
                        let n = r.iter().filter(|(k, _)| k == "ok-later").count();
                        if n <= 2 {
                            StatusCode::INTERNAL_SERVER_ERROR
                        } else {
                            StatusCode::NO_CONTENT
                        }
                    }
                }),
            )
            .route(
                "/always-500",
                post(move |axum::Json(body): axum::Json<Value>| {
                    let received = always_500.clone();
                    async move {
                        received.lock().unwrap().push(("always-500".into(), body));
                        StatusCode::INTERNAL_SERVER_ERROR
                    }
                }),
            )
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let server = tokio::spawn(async move { axum::serve(listener, app).await });

    let config = JobRunnerConfig {
        callback: CallbackConfig {
            timeout: Duration::from_secs(5),
            max_attempts: 3,
            backoff: Backoff {
                base: Duration::from_millis(10),
                cap: Duration::from_millis(20),
            },
            poll_interval: Duration::from_millis(20),
            max_in_flight: 4,
        },
        poll_interval: Duration::from_millis(20),
        ..runner_config()
    };
    let p = start(h, config, true);
    let mut ok = job_request("cb-ok", &[json!({"ok": [1, 2, 3]})]);
    ok["callback_url"] = json!(format!("http://{addr}/ok-later"));
    let mut bad = job_request("cb-bad", &[json!({"ok": [1, 2, 3]})]);
    bad["callback_url"] = json!(format!("http://{addr}/always-500"));
    let ok = enqueue(h, ok).await;
    let bad = enqueue(h, bad).await;

    eventually("both callbacks are settled", || async {
        // Retries are due on the storage clock: move it along while waiting.
        h.clock.advance(Duration::from_millis(50));
        let (a, b) = (job(h, &ok).await, job(h, &bad).await);
        a.callback.status == CallbackStatus::Delivered
            && b.callback.status == CallbackStatus::Failed
    })
    .await;
    let a = job(h, &ok).await;
    assert_eq!(a.callback.attempts, 3);
    assert!(a.callback.last_error.is_none());
    let b = job(h, &bad).await;
    assert_eq!(b.callback.attempts, 3);
    assert_eq!(
        b.callback.last_error.as_deref(),
        Some("the callback answered HTTP 500")
    );

    let received = received.lock().unwrap().clone();
    let to_ok: Vec<&Value> = received
        .iter()
        .filter(|(k, _)| k == "ok-later")
        .map(|(_, v)| v)
        .collect();
    assert_eq!(to_ok.len(), 3);
    assert_eq!(to_ok[2]["id"], json!(ok));
    assert_eq!(to_ok[2]["status"], "succeeded");
    assert_eq!(to_ok[2]["positions"][0]["status"], "succeeded");
    assert_eq!(
        to_ok[2]["callback"]["attempts"], 2,
        "the body tells the attempts before it"
    );
    assert_eq!(
        received.iter().filter(|(k, _)| k == "always-500").count(),
        3
    );
    let s = stats(&p);
    assert_eq!(
        (s.callbacks_delivered, s.callback_failures),
        (1, 5),
        "{s:?}"
    );
    stop(p).await;
    server.abort();
}

// ---------------------------------------------------------------------------
// SQLite only

#[tokio::test]
async fn sqlite_file_lives_in_the_data_dir_in_wal_mode_and_persists() {
    let dir = tempfile::tempdir().unwrap();
    let clock = Arc::new(ManualClock::default());
    let storage = SqliteStorage::open_with(dir.path(), options(&clock))
        .await
        .unwrap();
    assert_eq!(storage.path(), dir.path().join(SqliteStorage::FILE_NAME));
    let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
        .fetch_one(
            &SqlitePoolOptions::new()
                .max_connections(1)
                .connect_with(SqliteConnectOptions::new().filename(storage.path()))
                .await
                .unwrap(),
        )
        .await
        .unwrap();
    assert_eq!(mode, "wal");
    let meta = storage
        .put_capture(NewCapture {
            scan: EncodedScan::encode(&scan_from(b"{\"a\":1}")),
            bay_id: None,
        })
        .await
        .unwrap();
    let id = storage
        .enqueue(new_job(json!({"positions": []})))
        .await
        .unwrap()
        .job
        .id;
    storage.close().await;

    // Reopening applies no migration twice and finds everything.
    let storage = SqliteStorage::open_with(dir.path(), options(&clock))
        .await
        .unwrap();
    assert_eq!(
        decoded(&Some(
            storage.get_capture(&meta.id).await.unwrap().unwrap().scan
        )),
        Some(scan_from(b"{\"a\":1}"))
    );
    assert_eq!(
        storage.get_job(&id).await.unwrap().unwrap().status,
        JobStatus::Queued
    );
}

// ---------------------------------------------------------------------------
// Bays

fn bay(id: &str, plc: Option<u16>, x_mm: f64) -> NewBay {
    NewBay {
        id: id.into(),
        plc_number: plc,
        settings: json!({"sensor": {"x_mm": x_mm, "y_mm": 305.0, "yaw_deg": 90.0}, "tolerance_mm": 1.0}),
    }
}

async fn bays_revisions_stale_and_plc_numbers(h: &Harness) {
    let BayPut::Created(a) = h
        .storage
        .put_bay(bay("bay-7", Some(7), 302.0))
        .await
        .unwrap()
    else {
        panic!("a new bay is created")
    };
    assert_eq!(
        (a.revision, a.sensor_revision, a.plc_number),
        (1, 1, Some(7))
    );
    assert!(a.calibration.is_none() && !a.calibration_is_stale());
    // another bay cannot take plc_number 7, and nothing of it is stored
    match h.storage.put_bay(bay("bay-8", Some(7), 0.0)).await {
        Err(StorageError::PlcNumberTaken {
            plc_number: 7,
            bay_id,
        }) => assert_eq!(bay_id, "bay-7"),
        other => panic!("expected PlcNumberTaken, got {other:?}"),
    }
    assert!(h.storage.get_bay("bay-8").await.unwrap().is_none());
    // a calibration, applied at sensor revision 1
    let doc = json!({"id": "job_1", "sensor_revision": 1});
    let b = h
        .storage
        .set_bay_calibration("bay-7", 1, &doc)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(b.revision, 2);
    assert!(!b.calibration_is_stale());
    // a wrong sensor revision applies nothing
    assert!(h
        .storage
        .set_bay_calibration("bay-7", 5, &doc)
        .await
        .unwrap()
        .is_none());
    // the same sensor with other settings: revision + 1, the calibration holds
    let mut same = bay("bay-7", Some(7), 302.0);
    same.settings["tolerance_mm"] = json!(2.0);
    let BayPut::Replaced(c) = h.storage.put_bay(same).await.unwrap() else {
        panic!("an existing bay is replaced")
    };
    assert_eq!((c.revision, c.sensor_revision), (3, 1));
    assert!(!c.calibration_is_stale());
    // a new sensor pose: the calibration goes stale
    let BayPut::Replaced(d) = h.storage.put_bay(bay("bay-7", None, 310.0)).await.unwrap() else {
        panic!("replaced")
    };
    assert_eq!((d.revision, d.sensor_revision, d.plc_number), (4, 4, None));
    assert!(d.calibration_is_stale());
    // plc_number 7 is free again, and bay-8 can take it; it is found by it
    h.storage.put_bay(bay("bay-8", Some(7), 0.0)).await.unwrap();
    assert_eq!(
        h.storage.get_bay_by_plc(7).await.unwrap().unwrap().id,
        "bay-8"
    );
    assert!(h.storage.get_bay_by_plc(9).await.unwrap().is_none());
    let ids: Vec<String> = h
        .storage
        .list_bays()
        .await
        .unwrap()
        .into_iter()
        .map(|b| b.id)
        .collect();
    assert_eq!(ids, ["bay-7", "bay-8"]);
    assert!(h.storage.delete_bay("bay-8").await.unwrap());
    assert!(!h.storage.delete_bay("bay-8").await.unwrap());
    assert!(h.storage.get_bay_by_plc(7).await.unwrap().is_none());
}

async fn bay_captures_and_calibrations(h: &Harness) {
    h.storage
        .put_bay(bay("bay-1", Some(1), 302.0))
        .await
        .unwrap();
    let body = br#"{"sensor":{"x_mm":0,"y_mm":0,"yaw_deg":0},"layers":[{"z_mm":1,"angle_deg":[1],"distance_mm":[100]}]}"#;
    let mut ids = Vec::new();
    for (i, bay_id) in [Some("bay-1"), None, Some("bay-1"), Some("bay-2")]
        .into_iter()
        .enumerate()
    {
        let meta = h
            .storage
            .put_capture(NewCapture {
                scan: EncodedScan::encode(&scan_from(body)),
                bay_id: bay_id.map(String::from),
            })
            .await
            .unwrap();
        assert_eq!(meta.bay_id.as_deref(), bay_id);
        ids.push(meta.id);
        h.clock.advance(Duration::from_secs(1 + i as u64));
    }
    let newest = h
        .storage
        .newest_bay_capture("bay-1")
        .await
        .unwrap()
        .unwrap();
    assert_eq!(newest.meta.id, ids[2]);
    assert!(h
        .storage
        .newest_bay_capture("bay-9")
        .await
        .unwrap()
        .is_none());
    let listed: Vec<String> = h
        .storage
        .list_captures(PageRequest::new(None, 10), Some("bay-1"))
        .await
        .unwrap()
        .items
        .into_iter()
        .map(|m| m.id)
        .collect();
    assert_eq!(listed, [ids[2].clone(), ids[0].clone()]);
    assert_eq!(
        h.storage
            .list_captures(PageRequest::new(None, 10), None)
            .await
            .unwrap()
            .items
            .len(),
        4
    );
    // a calibration is a job whose request names its bay
    let cal = enqueue(
        h,
        json!({"kind": "calibration", "bay": "bay-1", "positions": []}),
    )
    .await;
    h.clock.advance(SECOND);
    let other = enqueue(
        h,
        json!({"kind": "calibration", "bay": "bay-2", "positions": []}),
    )
    .await;
    let plain = enqueue(h, json!({"positions": [], "bay": "bay-1"})).await;
    let listed: Vec<String> = h
        .storage
        .list_bay_calibrations("bay-1", 10)
        .await
        .unwrap()
        .into_iter()
        .map(|j| j.id)
        .collect();
    assert_eq!(listed, [cal.clone()]);
    assert!(h
        .storage
        .get_bay_calibration("bay-1", &cal)
        .await
        .unwrap()
        .is_some());
    assert!(h
        .storage
        .get_bay_calibration("bay-1", &other)
        .await
        .unwrap()
        .is_none());
    assert!(h
        .storage
        .get_bay_calibration("bay-1", &plain)
        .await
        .unwrap()
        .is_none());
    // deleting the bay forgets its calibration runs, not its captures
    assert!(h.storage.delete_bay("bay-1").await.unwrap());
    assert!(h
        .storage
        .list_bay_calibrations("bay-1", 10)
        .await
        .unwrap()
        .is_empty());
    assert!(h.storage.get_capture(&ids[0]).await.unwrap().is_some());
}

/// The ids of the first page of jobs a filter lists.
async fn listed_jobs(h: &Harness, filter: JobFilter) -> Vec<String> {
    let page = h.storage.list_jobs(filter, PageRequest::first(100));
    page.await
        .unwrap()
        .items
        .into_iter()
        .map(|j| j.id)
        .collect()
}

/// Every job has a kind; a calibration run names the bay that lists it in
/// every record the storage returns (enqueue, get, list, claim, cancel),
/// until that bay is deleted; lists filter by kind, alone or with a status.
async fn jobs_have_a_kind_and_list_by_it(h: &Harness) {
    let kind = |k: JobKind| JobFilter {
        kind: Some(k),
        ..JobFilter::default()
    };
    let (calibrations, positions) = (kind(JobKind::Calibration), kind(JobKind::Positions));
    let enqueued =
        |request: Value| async move { h.storage.enqueue(new_job(request)).await.unwrap().job };
    let plain = enqueued(json!({"positions": [], "bay": "bay-1"})).await;
    assert_eq!(
        (plain.kind, plain.calibration_bay.as_deref()),
        (JobKind::Positions, None)
    );
    h.clock.advance(SECOND);
    let cal = enqueued(json!({"kind": "calibration", "bay": "bay-1", "positions": []})).await;
    assert_eq!(
        (cal.kind, cal.calibration_bay.as_deref()),
        (JobKind::Calibration, Some("bay-1"))
    );
    h.clock.advance(SECOND);
    let other = enqueued(json!({"kind": "calibration", "bay": "bay-2", "positions": []}))
        .await
        .id;
    assert_eq!(job(h, &cal.id).await, cal);
    let listed = h
        .storage
        .list_jobs(calibrations, PageRequest::first(10))
        .await
        .unwrap();
    assert_eq!(listed.items[1], cal);
    assert_eq!(
        listed_jobs(h, calibrations).await,
        [other.clone(), cal.id.clone()]
    );
    assert_eq!(listed_jobs(h, positions).await, [plain.id.clone()]);
    // paged within a kind
    let first = h
        .storage
        .list_jobs(calibrations, PageRequest::first(1))
        .await
        .unwrap();
    let next = PageRequest::new(first.next_cursor.as_deref(), 1);
    let rest = h.storage.list_jobs(calibrations, next).await.unwrap();
    assert_eq!(
        (first.items[0].id.as_str(), rest.items[0].id.as_str()),
        (other.as_str(), cal.id.as_str())
    );
    assert_eq!(
        (first.items.len(), rest.items.len(), rest.next_cursor),
        (1, 1, None)
    );
    // the oldest is claimed first: the plain job, then the calibration
    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(c.job.id, plain.id);
    let c = h.storage.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(
        (c.job.kind, c.job.calibration_bay.as_deref()),
        (JobKind::Calibration, Some("bay-1"))
    );
    assert_eq!(c.job.id, cal.id);
    let running_calibrations = JobFilter {
        status: Some(JobStatus::Running),
        kind: Some(JobKind::Calibration),
    };
    assert_eq!(listed_jobs(h, running_calibrations).await, [cal.id.clone()]);
    let cancelled = h.storage.request_cancel(&other).await.unwrap().unwrap();
    assert_eq!(cancelled.calibration_bay.as_deref(), Some("bay-2"));
    // its bay deleted, a calibration run stays one, listed by nobody's bay
    let bay = NewBay {
        id: "bay-1".into(),
        plc_number: None,
        settings: json!({}),
    };
    h.storage.put_bay(bay).await.unwrap();
    assert!(h.storage.delete_bay("bay-1").await.unwrap());
    let orphan = job(h, &cal.id).await;
    assert_eq!(
        (orphan.kind, orphan.calibration_bay),
        (JobKind::Calibration, None)
    );
    assert_eq!(listed_jobs(h, calibrations).await, [other, cal.id]);
}

/// Runs one statement on the test database directly.
async fn raw_execute(h: &Harness, statement: String) {
    match &h.raw {
        Raw::Sqlite(pool) => sqlx::query(AssertSqlSafe(statement))
            .execute(pool)
            .await
            .map(|_| ()),
        Raw::Pg(pool) => sqlx::query(AssertSqlSafe(statement))
            .execute(pool)
            .await
            .map(|_| ()),
    }
    .expect("the statement runs");
}

/// A result's response is stored compressed (its text column left empty);
/// rows written before migration 0006, with the text and no compressed
/// form, still read the same, as results and as a job's recorded positions.
async fn responses_are_stored_compressed_and_old_rows_read(h: &Harness) {
    let new = located(None, None);
    let meta = h.storage.put_result(new.clone()).await.unwrap();
    let empty_text = format!(
        "SELECT COUNT(*) FROM results WHERE id = '{}' AND response = '' AND response_zstd IS NOT NULL",
        meta.id
    );
    let stored_compressed: i64 = match &h.raw {
        Raw::Sqlite(pool) => {
            sqlx::query_scalar(AssertSqlSafe(empty_text))
                .fetch_one(pool)
                .await
        }
        Raw::Pg(pool) => {
            sqlx::query_scalar(AssertSqlSafe(empty_text))
                .fetch_one(pool)
                .await
        }
    }
    .unwrap();
    assert_eq!(stored_compressed, 1);
    let got = h.storage.get_result(&meta.id).await.unwrap().unwrap();
    assert_eq!(got.response, new.response);

    let old = format!("res_{}", "0".repeat(32));
    let job_id = enqueue(h, request(&[])).await;
    let answer = r#"{"radius_mm":20.5,"edge_points":[{"x_mm":295.8543607991132}]}"#;
    raw_execute(
        h,
        format!(
            "INSERT INTO results (id, created_at_us, source, job_id, position_index, outcome, request, response) \
             VALUES ('{old}', 1, 'job', '{job_id}', 0, 'found', '{{\"method\":\"fit\"}}', '{answer}')"
        ),
    )
    .await;
    let doc: Value = serde_json::from_str(answer).unwrap();
    let got = h.storage.get_result(&old).await.unwrap().unwrap();
    assert_eq!(
        (got.request, got.response),
        (json!({"method": "fit"}), doc.clone())
    );
    let recorded = h.storage.recorded_positions(&job_id).await.unwrap();
    assert_eq!((recorded[0].index, &recorded[0].response), (0, &doc));
}
