//! Auth, metrics, configuration: the production side of the service.

mod common;
use common::*;
use serde_json::Value;

fn key_file(dir: &std::path::Path) -> (std::path::PathBuf, String, String) {
    let (w, wl) = portloc::auth::keygen(portloc::auth::Scope::Write, "gateway");
    let (r, rl) = portloc::auth::keygen(portloc::auth::Scope::Read, "console");
    let p = dir.join("api-keys");
    std::fs::write(&p, format!("# test keys\n{wl}\n{rl}\n")).unwrap();
    (p, w, r)
}

#[tokio::test]
async fn no_route_but_the_open_ones_answers_without_a_key() {
    let dir = tempfile::tempdir().unwrap();
    let (keys, write, read) = key_file(dir.path());
    let app = spawn_app_with(|c| c.auth.api_keys_file = Some(keys.clone())).await;
    let spec: Value = serde_json::from_slice(
        &std::fs::read(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let open = ["/healthz", "/readyz", "/problems/{slug}"];
    let (mut closed, mut opened) = (0, 0);
    for (path, ops) in spec["paths"].as_object().unwrap() {
        for (method, op) in ops.as_object().unwrap() {
            let url = app.url(&path.replace("{slug}", "not-found").replace("{id}", "x"));
            let m = reqwest::Method::from_bytes(method.to_uppercase().as_bytes()).unwrap();
            let r = app
                .client
                .request(m.clone(), &url)
                .header("content-type", "application/json")
                .body("{}")
                .send()
                .await
                .unwrap();
            let declared_open = op["security"].as_array().is_some_and(|s| {
                s.is_empty()
                    || s.iter()
                        .all(|x| x.as_object().is_some_and(|o| o.is_empty()))
            });
            if open.contains(&path.as_str()) {
                assert_ne!(r.status(), 401, "{method} {path} must stay open");
                assert!(
                    declared_open,
                    "{method} {path}: the spec must say it is open"
                );
                opened += 1;
            } else {
                assert_eq!(r.status(), 401, "{method} {path} answered without a key");
                assert_eq!(
                    r.headers().get("content-type").unwrap(),
                    "application/problem+json"
                );
                assert!(
                    !declared_open,
                    "{method} {path}: the spec must require the key"
                );
                // a wrong key is refused the same way
                let r = app
                    .client
                    .request(m, &url)
                    .bearer_auth("plk_wrong")
                    .send()
                    .await
                    .unwrap();
                assert_eq!(r.status(), 401);
                closed += 1;
            }
        }
    }
    println!("routes closed without a key: {closed}; open: {opened}");
    assert!(closed >= 12);
    // scopes: read may GET, not POST; write may both
    let r = app
        .client
        .get(app.url("/v1/jobs"))
        .bearer_auth(&read)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let r = app
        .client
        .post(app.url("/v1/locate"))
        .bearer_auth(&read)
        .json(&serde_json::json!({}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    assert_eq!(
        r.json::<Value>().await.unwrap()["type"],
        "/problems/forbidden"
    );
    let r = app
        .client
        .post(app.url("/v1/locate"))
        .bearer_auth(&write)
        .header("content-type", "application/json")
        .body(fixture("paper-front-s0"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn metrics_count_requests_and_locate_outcomes() {
    let app = spawn_app().await;
    let r = app
        .client
        .post(app.url("/v1/locate"))
        .header("content-type", "application/json")
        .body(fixture("paper-front-s0"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let r = app
        .client
        .post(app.url("/v1/locate"))
        .header("content-type", "application/json")
        .body(fixture("no-port"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let text = app
        .client
        .get(app.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    for want in [
        "portloc_http_requests_total",
        "portloc_http_request_duration_seconds_bucket",
        "route=\"/v1/locate\"",
        "portloc_locate_outcomes_total{outcome=\"found\"",
        "portloc_locate_outcomes_total{outcome=\"not_found\"",
        "portloc_locate_confidence",
        "portloc_jobs_queued",
        "portloc_jobs_running",
        "portloc_jobs_rescues_total",
        "portloc_jobs_callback_failures_total",
    ] {
        assert!(text.contains(want), "/metrics lacks {want}:\n{text}");
    }
    let info: Value = app
        .client
        .get(app.url("/v1/info"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(info["storage"], "sqlite");
    assert_eq!(info["limits"]["max_body_bytes"], 16 * 1024 * 1024);
}

#[test]
fn bad_config_exits_2_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "[limits]\nmax_body_bytes = \"lots\"\n").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_portloc"))
        .args(["serve", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("max_body_bytes"), "{err}");
    // a non-loopback address without keys is refused unless explicitly allowed
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_portloc"))
        .args(["serve", "--addr", "0.0.0.0:0", "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not loopback"));
    // keygen prints a key and its line
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_portloc"))
        .args(["keygen", "--scope", "write", "--name", "gateway"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("key:  plk_") && text.contains("line: write "),
        "{text}"
    );
}
