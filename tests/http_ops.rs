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
    let r = app.post_json("/v1/locate", fixture("paper-front-s0")).await;
    assert_eq!(r.status(), 200);
    let r = app.post_json("/v1/locate", fixture("no-port")).await;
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
    // where the inline locates' time went, stage by stage: these two locates
    // each (the recorder is the test binary's, shared with the other tests
    // running beside this one, so at least two)
    for stage in ["read", "wait", "decode", "engine", "encode", "record"] {
        let key = format!("portloc_locate_stage_seconds_count{{stage=\"{stage}\"}} ");
        let count: u64 = text
            .lines()
            .find_map(|l| l.strip_prefix(&key))
            .and_then(|n| n.trim().parse().ok())
            .unwrap_or_else(|| panic!("/metrics lacks {key}:\n{text}"));
        assert!(
            count >= 2,
            "{key}{count}: fewer than this test's two locates"
        );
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

#[tokio::test]
async fn query_and_path_rejections_are_problems_naming_the_parameter() {
    let app = spawn_app().await;
    let cases = [
        ("GET", "/v1/captures?limit=abc", 400, "limit"),
        ("GET", "/v1/captures?bogus=1", 400, "bogus"),
        ("GET", "/v1/captures?status=queued", 400, "status"),
        ("GET", "/v1/jobs?limit=1&limit=2", 400, "limit"),
        ("GET", "/v1/jobs?limit=-3", 400, "limit"),
        ("GET", "/v1/results?limit=x", 400, "limit"),
        ("GET", "/v1/results/res_x/plot.svg?layer=-1", 400, "layer"),
        ("GET", "/v1/captures/%FF", 400, "id"),
        ("GET", "/v1/jobs/%C3%28", 400, "id"),
        ("GET", "/problems/%FF", 400, "slug"),
        ("POST", "/v1/captures/cap_x/layers", 400, "z_mm"),
        ("POST", "/v1/captures/cap_x/layers?z_mm=abc", 400, "z_mm"),
        ("POST", "/v1/captures?x_mm=nope", 400, "x_mm"),
        ("GET", "/v1/captures?limit=0", 422, "limit"),
        ("GET", "/v1/jobs?status=bogus", 422, "status"),
        ("GET", "/v1/results?since=yesterday", 422, "since"),
    ];
    for (method, url, status, param) in cases {
        let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let r = app
            .client
            .request(m, app.url(url))
            .header("content-type", "text/plain")
            .body("S  theta: 1.0 Dist: 00412.50 Q: 47\n")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), status, "{method} {url}");
        assert_eq!(
            r.headers().get("content-type").unwrap(),
            "application/problem+json",
            "{method} {url}"
        );
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["parameter"], param, "{method} {url}: {v}");
        assert_eq!(v["pointer"], format!("/{param}"), "{method} {url}: {v}");
        assert_eq!(v["errors"][0]["pointer"], format!("/{param}"), "{v}");
        if status == 400 {
            assert_eq!(v["type"], "/problems/invalid-parameter", "{v}");
        }
    }
}

/// Every problem type is in the spec (the enum of Problem.type) and is
/// described at its path; every error response of every operation is a
/// problem+json Problem (but /readyz's 503, its readiness body).
#[tokio::test]
async fn every_problem_type_and_error_response_is_in_the_spec() {
    let app = spawn_app().await;
    let spec: Value = serde_json::from_slice(
        &std::fs::read(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let listed: Vec<&str> = spec["components"]["schemas"]["Problem"]["properties"]["type"]["enum"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let kinds: Vec<String> = portloc::problem::Kind::ALL
        .iter()
        .map(|k| format!("/problems/{}", k.slug()))
        .collect();
    assert_eq!(listed, kinds);
    for k in portloc::problem::Kind::ALL {
        let v: Value = app
            .client
            .get(app.url(&format!("/problems/{}", k.slug())))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        assert_eq!(v["status"], k.status(), "{v}");
    }
    let mut errors = 0;
    for (path, ops) in spec["paths"].as_object().unwrap() {
        for (method, op) in ops.as_object().unwrap() {
            let responses = op["responses"].as_object().unwrap();
            if path != "/healthz" {
                assert!(responses.contains_key("408"), "{method} {path}: 408");
            }
            for (status, resp) in responses {
                if status.starts_with('2') || (path == "/readyz" && status == "503") {
                    continue;
                }
                let content = resp["content"].as_object().unwrap();
                assert_eq!(
                    content.keys().collect::<Vec<_>>(),
                    ["application/problem+json"],
                    "{method} {path} {status}"
                );
                assert_eq!(
                    content["application/problem+json"]["schema"]["$ref"],
                    "#/components/schemas/Problem"
                );
                if status == "429" || status == "503" {
                    assert!(
                        resp["headers"].get("retry-after").is_some(),
                        "{method} {path} {status}: Retry-After"
                    );
                }
                errors += 1;
            }
            let open = path == "/healthz" || path == "/readyz" || path == "/problems/{slug}";
            assert_eq!(responses.contains_key("401"), !open, "{method} {path}: 401");
            if method != "get" {
                assert!(responses.contains_key("403"), "{method} {path}: 403");
            }
            if op.get("requestBody").is_some() {
                assert!(responses.contains_key("413") && responses.contains_key("415"));
            }
        }
    }
    println!("error responses documented: {errors}");
}

#[tokio::test]
async fn an_unsupported_content_encoding_is_a_415_problem() {
    let app = spawn_app().await;
    for path in ["/v1/locate", "/v1/captures", "/v1/jobs"] {
        let r = app
            .client
            .post(app.url(path))
            .header("content-type", "application/json")
            .header("content-encoding", "br")
            .body("{}")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 415, "{path}");
        assert_eq!(
            r.headers().get("content-type").unwrap(),
            "application/problem+json"
        );
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["type"], "/problems/unsupported-media-type", "{v}");
    }
}
