//! Throughput of 3-position jobs (the paper's positions, stored captures)
//! on SQLite and on PostgreSQL, through the real HTTP service in-process.
//! Run: cargo bench --bench jobs   (PostgreSQL from PORTLOC_TEST_DATABASE_URL)

use portloc::config::Config;
use portloc::http::Application;
use serde_json::{json, Value};
use std::time::{Duration, Instant};

fn fixture(name: &str) -> Value {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/");
    let plain = format!("{dir}{name}.json");
    let bytes = if std::path::Path::new(&plain).exists() {
        std::fs::read(plain).unwrap()
    } else {
        let gz = std::fs::read(format!("{dir}{name}.json.gz")).unwrap();
        let mut out = Vec::new();
        std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&gz[..]), &mut out).unwrap();
        out
    };
    serde_json::from_slice::<Value>(&bytes).unwrap()["scan"].clone()
}

async fn run(label: &str, database_url: Option<String>, jobs: usize) {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config {
        addr: "127.0.0.1:0".parse().unwrap(),
        data_dir: dir.path().to_path_buf(),
        database_url,
        ..Config::default()
    };
    cfg.jobs.concurrency = 2;
    cfg.jobs.poll = Duration::from_millis(20);
    let app = Application::build(cfg).await.unwrap();
    let base = format!("http://{}", app.local_addr());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until(async move {
        let _ = rx.await;
    }));
    let c = reqwest::Client::new();
    let mut caps = Vec::new();
    for name in ["paper-front-s0", "paper-y-50-s0", "paper-y+50-s0"] {
        let v: Value = c
            .post(format!("{base}/v1/captures"))
            .json(&fixture(name))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        caps.push(v["id"].as_str().unwrap().to_string());
    }
    let t = Instant::now();
    let mut ids = Vec::new();
    for i in 0..jobs {
        let job = json!({"positions": [{"label": "front", "capture_id": caps[0]}, {"label": "y-50", "capture_id": caps[1]}, {"label": "y+50", "capture_id": caps[2]}],
            "port": {"window_deg": [152, 208], "radius_mm": 20.0}, "reference": {"window_deg": [170, 190]},
            "truth_mm": {"x": 305.0, "y": 0.0, "z": 170.0}, "tolerance_mm": (1 + i % 3) as f64});
        let v: Value = c
            .post(format!("{base}/v1/jobs"))
            .json(&job)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        ids.push(v["id"].as_str().unwrap().to_string());
    }
    loop {
        let mut done = 0;
        for id in &ids {
            let v: Value = c
                .get(format!("{base}/v1/jobs/{id}"))
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            done += usize::from(v["status"] == "succeeded");
        }
        if done == ids.len() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let s = t.elapsed().as_secs_f64();
    println!("{label:10} {jobs} three-position jobs in {s:.2} s: {:.1} jobs/s ({:.1} locates/s), 2 workers", jobs as f64 / s, 3.0 * jobs as f64 / s);
    let _ = tx.send(());
    let _ = server.await;
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let jobs = 60;
        run("sqlite", None, jobs).await;
        let base = std::env::var("PORTLOC_TEST_DATABASE_URL")
            .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into());
        let schema = format!("bench_{:08x}", rand::random::<u32>());
        let pool = sqlx::PgPool::connect(&base).await.unwrap();
        sqlx::query(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
            .execute(&pool)
            .await
            .unwrap();
        let sep = if base.contains('?') { '&' } else { '?' };
        run(
            "postgres",
            Some(format!("{base}{sep}options=-c%20search_path%3D{schema}")),
            jobs,
        )
        .await;
        sqlx::query(sqlx::AssertSqlSafe(format!("DROP SCHEMA {schema} CASCADE")))
            .execute(&pool)
            .await
            .unwrap();
    });
}
