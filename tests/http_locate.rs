//! POST /v1/locate against the real server and the committed fixtures,
//! with accuracy asserted against the committed ground truth.

mod common;
use common::*;
use serde_json::{json, Value};

async fn post(app: &TestApp, body: Vec<u8>) -> (u16, Value, reqwest::header::HeaderMap) {
    let r = app.post_json("/v1/locate", body).await;
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    let v: Value = r.json().await.unwrap_or(Value::Null);
    (status, v, headers)
}

fn with_method(body: &[u8], method: &str) -> Vec<u8> {
    let mut v: Value = serde_json::from_slice(body).unwrap();
    v["method"] = json!(method);
    serde_json::to_vec(&v).unwrap()
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

#[tokio::test]
async fn fit_is_accurate_on_every_fixture_and_never_invents_a_port() {
    let app = spawn_app().await;
    let mut paper = Vec::new();
    let mut variation = Vec::new();
    for f in index() {
        let name = f["name"].as_str().unwrap();
        let (status, v, _) = post(&app, fixture(name)).await;
        let t = truth(name);
        if f["port"].as_bool().unwrap() {
            assert_eq!(status, 200, "{name}: {v}");
            let (e, n) = err3(&v, &t);
            println!(
                "{name:32} err=({:+.3},{:+.3},{:+.3}) |e|={n:.3} r={:.2} unc={:.3} conf={:.3}",
                e[0],
                e[1],
                e[2],
                v["radius_mm"].as_f64().unwrap(),
                v["uncertainty_mm"].as_f64().unwrap(),
                v["confidence"].as_f64().unwrap()
            );
            // the normal points from the wall to the sensor (+y here)
            assert!(
                v["normal"]["y"].as_f64().unwrap() > 0.999,
                "{name}: {}",
                v["normal"]
            );
            assert!(
                (v["radius_mm"].as_f64().unwrap() - t["radius_mm"].as_f64().unwrap()).abs() < 1.5,
                "{name}"
            );
            if f["group"] == "paper" {
                paper.push(n)
            } else {
                variation.push(n)
            }
        } else {
            assert_eq!(status, 422, "{name} must be refused: {v}");
            assert!(
                v["type"].as_str().unwrap().ends_with("/port-not-found"),
                "{name}: {v}"
            );
            println!("{name:32} refused: {} ({})", v["detail"], v["reason"]);
        }
    }
    let (pr, pm) = (rms(&paper), paper.iter().cloned().fold(0.0, f64::max));
    let (vr, vm) = (
        rms(&variation),
        variation.iter().cloned().fold(0.0, f64::max),
    );
    println!("paper positions: n={} rmse_3d={pr:.3} max={pm:.3}; variations: n={} rmse_3d={vr:.3} max={vm:.3}", paper.len(), variation.len());
    assert!(
        paper.len() >= 15 && pr <= 0.3 && pm <= 0.6,
        "paper positions: rmse {pr} max {pm}"
    );
    assert!(variation.len() >= 10 && vr <= 1.0, "variations: rmse {vr}");
}

#[tokio::test]
async fn paper_method_reproduces_the_paper() {
    let app = spawn_app().await;
    let mut errs = Vec::new();
    let mut refused = 0;
    for f in index().iter().filter(|f| f["group"] == "paper") {
        let name = f["name"].as_str().unwrap();
        let (status, v, _) = post(&app, with_method(&fixture(name), "paper")).await;
        match status {
            200 => {
                assert_eq!(v["method"], "paper");
                assert_eq!(
                    v["edge_points"].as_array().unwrap().len(),
                    2,
                    "the two target-section points"
                );
                let d = &v["diagnostics"]["paper"];
                assert!(d["bottom"]["z_mm"].as_f64() < d["top"]["z_mm"].as_f64());
                errs.push(err3(&v, &truth(name)).1);
            }
            422 => refused += 1,
            s => panic!("{name}: status {s}: {v}"),
        }
    }
    println!(
        "paper method: {} located, {refused} refused, rmse_3d={:.2} mm",
        errs.len(),
        rms(&errs)
    );
    assert!(errs.len() >= 10);
    // the paper's own method is millimetres off, as in the paper
    assert!(rms(&errs) > 1.0);
}

#[tokio::test]
async fn bad_input_gets_a_problem_naming_the_field() {
    let app = spawn_app_with(|c| c.limits.max_body_bytes = 4 * 1024 * 1024).await;
    let good = || -> Value {
        json!({"scan": {"sensor": {"x_mm": 302.0, "y_mm": 305.0, "yaw_deg": 90.0},
               "layers": [{"z_mm": 144.0, "angle_deg": [1.0, 2.0, 3.0], "distance_mm": [300.0, null, 301.0]}]}})
    };
    let cases: Vec<(&str, Vec<u8>, u16, &str, Option<&str>)> = vec![
        (
            "NaN literal",
            br#"{"scan": {"sensor": {"x_mm": NaN}}}"#.to_vec(),
            400,
            "invalid-json",
            None,
        ),
        (
            "infinite number",
            br#"{"tolerance_mm": 1e999}"#.to_vec(),
            400,
            "invalid-body",
            Some("/tolerance_mm"),
        ),
        (
            "misspelt tolerance_mm",
            {
                let mut v = good();
                v["tolerence_mm"] = json!(5.0);
                serde_json::to_vec(&v).unwrap()
            },
            400,
            "invalid-body",
            Some("/tolerence_mm"),
        ),
        (
            "unknown sensor field",
            {
                let mut v = good();
                v["scan"]["sensor"]["yaw"] = json!(1);
                serde_json::to_vec(&v).unwrap()
            },
            400,
            "invalid-body",
            Some("/scan/sensor/yaw"),
        ),
        (
            "wrong type",
            {
                let mut v = good();
                v["scan"]["layers"][0]["z_mm"] = json!("high");
                serde_json::to_vec(&v).unwrap()
            },
            400,
            "invalid-body",
            Some("/scan/layers/0/z_mm"),
        ),
        (
            "mismatched lengths",
            {
                let mut v = good();
                v["scan"]["layers"][0]["distance_mm"] = json!([1.0]);
                serde_json::to_vec(&v).unwrap()
            },
            422,
            "validation-failed",
            Some("/scan/layers/0/distance_mm"),
        ),
        (
            "no layers",
            {
                let mut v = good();
                v["scan"]["layers"] = json!([]);
                serde_json::to_vec(&v).unwrap()
            },
            422,
            "validation-failed",
            Some("/scan/layers"),
        ),
        (
            "empty layer",
            {
                let mut v = good();
                v["scan"]["layers"][0]["angle_deg"] = json!([]);
                v["scan"]["layers"][0]["distance_mm"] = json!([]);
                serde_json::to_vec(&v).unwrap()
            },
            422,
            "validation-failed",
            Some("/scan/layers/0/angle_deg"),
        ),
        (
            "angle out of range",
            {
                let mut v = good();
                v["scan"]["layers"][0]["angle_deg"][2] = json!(361.0);
                serde_json::to_vec(&v).unwrap()
            },
            422,
            "validation-failed",
            Some("/scan/layers/0/angle_deg/2"),
        ),
        (
            "negative distance",
            {
                let mut v = good();
                v["scan"]["layers"][0]["distance_mm"][0] = json!(-3.0);
                serde_json::to_vec(&v).unwrap()
            },
            422,
            "validation-failed",
            Some("/scan/layers/0/distance_mm/0"),
        ),
        (
            "bad tolerance",
            {
                let mut v = good();
                v["tolerance_mm"] = json!(-1.0);
                serde_json::to_vec(&v).unwrap()
            },
            422,
            "validation-failed",
            Some("/tolerance_mm"),
        ),
        (
            "bad window",
            {
                let mut v = good();
                v["port"] = json!({"window_deg": [200.0, 100.0]});
                serde_json::to_vec(&v).unwrap()
            },
            422,
            "validation-failed",
            Some("/port/window_deg"),
        ),
        (
            "neither scan nor capture",
            br#"{"method": "fit"}"#.to_vec(),
            422,
            "validation-failed",
            Some("/scan"),
        ),
        (
            "unknown method",
            {
                let mut v = good();
                v["method"] = json!("magic");
                serde_json::to_vec(&v).unwrap()
            },
            400,
            "invalid-body",
            Some("/method"),
        ),
        (
            "truncated JSON",
            br#"{"scan": {"sensor": "#.to_vec(),
            400,
            "invalid-json",
            None,
        ),
        (
            "not JSON at all",
            b"hello".to_vec(),
            400,
            "invalid-json",
            None,
        ),
        (
            "too few layers",
            serde_json::to_vec(&good()).unwrap(),
            422,
            "port-not-found",
            None,
        ),
        (
            "unknown capture",
            br#"{"capture_id": "cap_nope"}"#.to_vec(),
            404,
            "not-found",
            Some("/capture_id"),
        ),
    ];
    for (what, body, status, slug, ptr) in cases {
        let (s, v, h) = post(&app, body).await;
        assert_eq!(s, status, "{what}: {v}");
        assert_eq!(
            h.get("content-type").unwrap(),
            "application/problem+json",
            "{what}"
        );
        assert_eq!(v["type"], format!("/problems/{slug}"), "{what}: {v}");
        assert_eq!(v["status"], status, "{what}");
        if let Some(p) = ptr {
            assert_eq!(v["pointer"], p, "{what}: {v}");
        }
    }
    // a body past the configured limit: 413, streamed (no content-length) or not
    let big = vec![b' '; 5 * 1024 * 1024];
    let (s, v, _) = post(&app, big).await;
    assert_eq!(s, 413, "{v}");
    assert_eq!(v["type"], "/problems/payload-too-large");
    // wrong content type
    let r = app
        .client
        .post(app.url("/v1/locate"))
        .header("content-type", "text/plain")
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 415);
}

#[tokio::test]
async fn fifty_megabytes_get_413_under_the_default_limit() {
    let app = spawn_app().await;
    let big = vec![b'['; 50 * 1024 * 1024];
    let (s, v, _) = post(&app, big).await;
    assert_eq!(s, 413, "{v}");
}

#[tokio::test]
async fn gzip_bodies_request_ids_and_routes() {
    let app = spawn_app().await;
    let body = fixture("paper-front-s1");
    let mut gz = Vec::new();
    {
        use std::io::Write;
        let mut e = flate2::write::GzEncoder::new(&mut gz, flate2::Compression::default());
        e.write_all(&body).unwrap();
        e.finish().unwrap();
    }
    assert!(gz.len() * 2 < body.len(), "a scan compresses well");
    let r = app
        .client
        .post(app.url("/v1/locate"))
        .header("content-type", "application/json")
        .header("content-encoding", "gzip")
        .header("accept-encoding", "gzip")
        .header("x-request-id", "bay-7-req-42")
        .body(gz)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers().get("x-request-id").unwrap(), "bay-7-req-42");
    assert_eq!(
        r.headers()
            .get("content-encoding")
            .map(|v| v.to_str().unwrap()),
        Some("gzip")
    );
    // unknown routes and methods are problems too, carrying the request id
    let r = app
        .client
        .get(app.url("/v2/nothing"))
        .header("x-request-id", "abc")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["instance"], "abc");
    let r = app.client.get(app.url("/v1/locate")).send().await.unwrap();
    assert_eq!(r.status(), 405);
    assert!(
        r.headers().get("x-request-id").is_some(),
        "an id is made when none is sent"
    );
    // every problem type is documented at its type URI
    for k in portloc::problem::Kind::ALL {
        let r = app
            .client
            .get(app.url(&format!("/problems/{}", k.slug())))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{}", k.slug());
    }
    assert_eq!(
        app.client
            .get(app.url("/healthz"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
}

#[tokio::test]
async fn committed_openapi_is_what_the_service_serves() {
    let app = spawn_app().await;
    let served: Value = app
        .client
        .get(app.url("/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let committed: Value = serde_json::from_slice(
        &std::fs::read(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json"),
        )
        .unwrap(),
    )
    .unwrap();
    assert!(
        served == committed,
        "openapi/openapi.json is stale: run `cargo run -- openapi > openapi/openapi.json`"
    );
    assert!(served["openapi"].as_str().unwrap().starts_with("3.1"));
    // Swagger UI works offline: its page and assets come from the binary
    let r = app.client.get(app.url("/docs/")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let html = r.text().await.unwrap();
    assert!(
        html.contains("swagger-ui") && !html.contains("cdn"),
        "{html}"
    );
    let r = app
        .client
        .get(app.url("/docs/swagger-ui-bundle.js"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
}
