//! Request limits, each with its problem answer.

mod common;
use common::*;
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::time::Duration;

fn small_scan(layers: usize, samples: usize) -> Value {
    let l: Vec<Value> = (0..layers)
        .map(|i| json!({"z_mm": 144.0 + 2.0 * i as f64, "angle_deg": (0..samples).map(|k| k as f64 * 360.0 / samples as f64).collect::<Vec<_>>(),
                         "distance_mm": vec![305.0; samples]}))
        .collect();
    json!({"sensor": {"x_mm": 0.0, "y_mm": 0.0, "yaw_deg": 90.0}, "layers": l})
}

/// Opens a locate whose body never finishes arriving: it holds a slot.
fn slow_upload(addr: std::net::SocketAddr) -> std::net::TcpStream {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(s, "POST /v1/locate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n{{\"scan\":").unwrap();
    s.flush().unwrap();
    s
}

#[tokio::test]
async fn layers_and_samples_per_rotation_are_capped() {
    let app = spawn_app_with(|c| {
        c.limits.max_layers = 10;
        c.limits.max_samples_per_rotation = 100;
    })
    .await;
    let r = app
        .client
        .post(app.url("/v1/locate"))
        .json(&json!({"scan": small_scan(11, 10)}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    assert_eq!(r.json::<Value>().await.unwrap()["pointer"], "/scan/layers");
    let r = app
        .client
        .post(app.url("/v1/locate"))
        .json(&json!({"scan": small_scan(5, 101)}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    assert_eq!(
        r.json::<Value>().await.unwrap()["pointer"],
        "/scan/layers/0/angle_deg"
    );
    let r = app
        .client
        .post(app.url("/v1/captures"))
        .json(&small_scan(11, 10))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
}

#[tokio::test]
async fn a_saturated_service_sheds_load_with_retry_after() {
    let app = spawn_app_with(|c| c.limits.max_concurrent_locates = 1).await;
    let _held = slow_upload(app.addr);
    // poll until the slow upload holds the only slot
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let r = app.post_json("/v1/locate", fixture("paper-front-s0")).await;
        if r.status() == 503 {
            assert_eq!(r.headers().get("retry-after").unwrap(), "1");
            assert_eq!(
                r.json::<Value>().await.unwrap()["type"],
                "/problems/overloaded"
            );
            break;
        }
        assert!(std::time::Instant::now() < deadline, "never saturated");
        tokio::task::yield_now().await;
    }
}

/// A shed locate reads its body away (it is not kept) and answers 503 on a
/// connection that stays open: the client's retry needs no reconnect, and the
/// 503 is never lost to a reset of a connection closed under its body.
#[tokio::test]
async fn a_shed_locate_keeps_its_connection() {
    let app = spawn_app_with(|c| c.limits.max_concurrent_locates = 1).await;
    let _held = slow_upload(app.addr);
    let addr = app.addr;
    let body = fixture("paper-front-s0");
    let (first, second) = tokio::task::spawn_blocking(move || {
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        loop {
            let mut s = std::net::TcpStream::connect(addr).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
            let read_answer = |s: &mut std::net::TcpStream| {
                let mut buf = Vec::new();
                let mut chunk = [0u8; 4096];
                // headers and the (small) problem body
                while !buf.windows(4).any(|w| w == b"\r\n\r\n") || !buf.ends_with(b"}") {
                    let n = s.read(&mut chunk).unwrap();
                    assert!(n > 0, "closed: {}", String::from_utf8_lossy(&buf));
                    buf.extend_from_slice(&chunk[..n]);
                }
                String::from_utf8_lossy(&buf).to_string()
            };
            write!(s, "POST /v1/locate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n", body.len()).unwrap();
            s.write_all(&body).unwrap();
            let first = read_answer(&mut s);
            if !first.starts_with("HTTP/1.1 503") {
                assert!(std::time::Instant::now() < deadline, "never saturated");
                continue;
            }
            write!(s, "GET /v1/info HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
            return (first, read_answer(&mut s));
        }
    })
    .await
    .unwrap();
    assert!(first.contains("retry-after: 1"), "{first}");
    assert!(
        !first.to_ascii_lowercase().contains("connection: close"),
        "{first}"
    );
    assert!(second.starts_with("HTTP/1.1 200"), "{second}");
}

#[tokio::test]
async fn a_request_that_takes_too_long_gets_408() {
    let app = spawn_app_with(|c| c.limits.request_timeout = Duration::from_millis(200)).await;
    let addr = app.addr;
    let text = tokio::task::spawn_blocking(move || {
        let mut s = slow_upload(addr);
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        let mut buf = vec![0u8; 4096];
        let n = s.read(&mut buf).unwrap();
        String::from_utf8_lossy(&buf[..n]).to_string()
    })
    .await
    .unwrap();
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("application/problem+json"), "{text}");
}

#[tokio::test]
async fn a_full_job_queue_answers_429() {
    let app = spawn_app_with(|c| {
        c.jobs.max_queue = 1;
        c.jobs.concurrency = 1;
    })
    .await;
    let scan: Value =
        serde_json::from_slice::<Value>(&fixture("paper-front-s0")).unwrap()["scan"].clone();
    let cap: Value = app
        .client
        .post(app.url("/v1/captures"))
        .json(&scan)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let positions: Vec<Value> = (0..32)
        .map(|i| json!({"label": format!("p{i}"), "capture_id": cap["id"]}))
        .collect();
    let job = json!({"positions": positions, "port": {"window_deg": [152, 208]}});
    let first = app.post_job(&job, None).await;
    assert_eq!(first.status(), 202);
    let second = app.post_job(&job, None).await;
    assert_eq!(second.status(), 429);
    assert!(second.headers().get("retry-after").is_some());
    assert_eq!(
        second.json::<Value>().await.unwrap()["type"],
        "/problems/too-many-requests"
    );
}

#[tokio::test]
async fn cors_is_off_by_default_and_configurable() {
    let app = spawn_app().await;
    let r = app
        .client
        .request(reqwest::Method::OPTIONS, app.url("/v1/locate"))
        .header("origin", "http://scada.local")
        .header("access-control-request-method", "POST")
        .send()
        .await
        .unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
    let app = spawn_app_with(|c| c.cors_origins = vec!["http://scada.local".into()]).await;
    let r = app
        .client
        .request(reqwest::Method::OPTIONS, app.url("/v1/locate"))
        .header("origin", "http://scada.local")
        .header("access-control-request-method", "POST")
        .send()
        .await
        .unwrap();
    assert_eq!(
        r.headers().get("access-control-allow-origin").unwrap(),
        "http://scada.local"
    );
}

#[tokio::test]
async fn locate_answers_when_the_database_file_is_gone() {
    let app = spawn_app().await;
    // take the database away under the running service
    let db = app._dir.path().join("portloc.sqlite3");
    assert!(db.exists());
    let r = app.client.get(app.url("/readyz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    std::fs::remove_file(&db).unwrap();
    let _ = std::fs::remove_file(app._dir.path().join("portloc.sqlite3-wal"));
    let _ = std::fs::remove_file(app._dir.path().join("portloc.sqlite3-shm"));
    std::fs::create_dir(&db).unwrap(); // a directory where the file was: every reopen fails
    let r = app.post_json("/v1/locate", fixture("paper-front-s0")).await;
    assert_eq!(r.status(), 200, "locate still answers");
    let _ = r.json::<Value>().await.unwrap();
}
