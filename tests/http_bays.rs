//! Bays and rig calibration through the real server: a simulated rig with a
//! known mounting error is calibrated from known-truth positions, then new
//! positions are located through the bay; figures against the simulator's
//! ground truth. Also the bay's revisions, stale calibrations, roll-back and
//! the problems of bad input.

mod common;

use common::{spawn_app, TestApp};
use portloc::api::dto::ScanDto;
use portloc::engine::sim::{MountError, PaperPosition, Scene};
use serde_json::{json, Value};

const OFFSET: [f64; 3] = [1.5, -1.2, 1.8];
const TILT_DEG: f64 = 0.25;
const TILT_DIR_DEG: f64 = 30.0;
const YAW_ERROR_DEG: f64 = 1.5;
const TRUTH: [f64; 3] = [305.0, 0.0, 170.0];

/// The rig at slide position (x, y): the paper's wall and port, the
/// scanner's true mounting error.
fn rig(x_mm: f64, y_mm: f64) -> Scene {
    let mut s = Scene::paper(PaperPosition::Front);
    s.yaw_error_deg = YAW_ERROR_DEG;
    s.mount = MountError {
        offset_mm: OFFSET,
        tilt_deg: TILT_DEG,
        tilt_dir_deg: TILT_DIR_DEG,
    };
    s.sensor.x_mm = x_mm;
    s.sensor.y_mm = y_mm;
    s.back_wall_y_mm = Some(y_mm + 1100.0);
    s
}

fn scan_json(s: &Scene, seed: u64) -> Value {
    serde_json::to_value(ScanDto::from(&s.render(seed))).unwrap()
}

fn bay_body(reference: bool) -> Value {
    let mut b = json!({
        "sensor": {"x_mm": 302.0, "y_mm": 305.0, "yaw_deg": 90.0},
        "port": {"window_deg": [152.0, 208.0], "radius_mm": 20.0},
        "tolerance_mm": 1.0,
        "plc_number": 7,
        "description": "simulated rig"
    });
    if reference {
        b["reference"] = json!({"window_deg": [170.0, 190.0], "ideal_deg": 180.0});
    }
    b
}

async fn put(app: &TestApp, path: &str, body: &Value) -> reqwest::Response {
    app.client
        .put(app.url(path))
        .json(body)
        .send()
        .await
        .unwrap()
}

async fn get(app: &TestApp, path: &str) -> (u16, Value) {
    let r = app.client.get(app.url(path)).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

async fn post(app: &TestApp, path: &str, body: &Value) -> (u16, Value) {
    let r = app.post_json(path, body.to_string()).await;
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// Polls a calibration until it is no longer queued or running.
async fn poll_calibration(app: &TestApp, location: &str) -> Value {
    poll_calibration_at(&app.client, &app.base, location).await
}

/// [`poll_calibration`] against any server (`base`: `http://host:port`).
async fn poll_calibration_at(client: &reqwest::Client, base: &str, location: &str) -> Value {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    loop {
        let r = client
            .get(format!("{base}{location}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let v: Value = r.json().await.unwrap();
        if !["queued", "running"].contains(&v["status"].as_str().unwrap_or("")) {
            return v;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "calibration did not finish: {v}"
        );
        // the poll interval, not a wait for a result
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}

async fn calibrate(app: &TestApp, bay: &str, positions: &[(f64, f64)], seed0: u64) -> Value {
    let positions: Vec<Value> = positions
        .iter()
        .enumerate()
        .map(|(i, &(x, y))| {
            json!({
                "label": format!("p{i} x{x} y{y}"),
                "scan": scan_json(&rig(x, y), seed0 + i as u64),
                "truth_mm": {"x": TRUTH[0], "y": TRUTH[1], "z": TRUTH[2]},
            })
        })
        .collect();
    let (code, v) = post(
        app,
        &format!("/v1/bays/{bay}/calibrations"),
        &json!({"positions": positions}),
    )
    .await;
    assert_eq!(code, 202, "{v}");
    poll_calibration(app, v["location"].as_str().unwrap()).await
}

fn error_3d(v: &Value) -> f64 {
    let c = &v["center_mm"];
    let d = [
        c["x"].as_f64().unwrap() - TRUTH[0],
        c["y"].as_f64().unwrap() - TRUTH[1],
        c["z"].as_f64().unwrap() - TRUTH[2],
    ];
    d.iter().map(|e| e * e).sum::<f64>().sqrt()
}

/// Locates the rig at each position through the bay: (error, confidence) each.
async fn locate_through(
    app: &TestApp,
    bay: &str,
    positions: &[(f64, f64)],
    seed0: u64,
) -> Vec<(f64, f64, Value)> {
    let mut out = Vec::new();
    for (i, &(x, y)) in positions.iter().enumerate() {
        let (code, v) = post(
            app,
            "/v1/locate",
            &json!({"bay": bay, "scan": scan_json(&rig(x, y), seed0 + i as u64)}),
        )
        .await;
        assert_eq!(code, 200, "{v}");
        out.push((error_3d(&v), v["confidence"].as_f64().unwrap(), v));
    }
    out
}

fn rms(e: &[f64]) -> f64 {
    (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()
}

/// Six calibration positions that vary in x and in range, and six others.
const CALIBRATION: [(f64, f64); 6] = [
    (245.0, 280.0),
    (365.0, 280.0),
    (305.0, 400.0),
    (245.0, 520.0),
    (365.0, 520.0),
    (305.0, 560.0),
];
const FRESH: [(f64, f64); 6] = [
    (285.0, 300.0),
    (365.0, 300.0),
    (245.0, 380.0),
    (325.0, 380.0),
    (285.0, 460.0),
    (365.0, 460.0),
];

#[tokio::test]
async fn a_calibrated_bay_corrects_its_mounting_error() {
    let app = spawn_app().await;
    let r = put(&app, "/v1/bays/bay-7", &bay_body(true)).await;
    assert_eq!(r.status(), 201);
    assert_eq!(r.headers()["location"], "/v1/bays/bay-7");

    // Before: the nominal pose is 1.3-1.8 mm off and the answer says it may be.
    let before = locate_through(&app, "bay-7", &FRESH, 500).await;
    let e_before: Vec<f64> = before.iter().map(|x| x.0).collect();
    println!(
        "uncalibrated: errors {e_before:.2?} mm, confidences {:.3?}",
        before.iter().map(|x| x.1).collect::<Vec<_>>()
    );
    for (e, c, v) in &before {
        assert!(*e > 1.0, "{e}");
        assert_eq!(v["bay"]["calibration_state"], "none");
        assert!(!(*c >= 0.9 && *e > 1.0), "a confident miss: {e} mm at {c}");
    }

    let cal = calibrate(&app, "bay-7", &CALIBRATION, 100).await;
    assert_eq!(cal["status"], "succeeded", "{cal:#}");
    assert_eq!(cal["applied"], true);
    let truth = MountError {
        offset_mm: OFFSET,
        tilt_deg: TILT_DEG,
        tilt_dir_deg: TILT_DIR_DEG,
    }
    .correction(YAW_ERROR_DEG);
    let c = &cal["correction"];
    let s = &cal["sigma"];
    for (k, t) in [
        ("dx_mm", truth.dx_mm),
        ("dy_mm", truth.dy_mm),
        ("dz_mm", truth.dz_mm),
        ("pitch_deg", truth.pitch_deg),
        ("roll_deg", truth.roll_deg),
    ] {
        let (est, sig) = (c[k].as_f64().unwrap(), s[k].as_f64().unwrap());
        println!("{k}: estimated {est:+.3} ± {sig:.3}, truth {t:+.3}");
        if !cal["fixed"].as_array().unwrap().iter().any(|f| f == k) {
            assert!(
                (est - t).abs() <= 4.0 * sig + 0.05,
                "{k}: {est} vs {t} ± {sig}"
            );
        }
    }
    // with a reference window each scan measures its own yaw
    assert!(
        cal["measured_per_scan"]
            .as_array()
            .unwrap()
            .iter()
            .any(|p| p == "yaw_deg"),
        "{cal}"
    );
    let res = &cal["residuals_mm"];
    println!("residuals: {res}");
    assert!(res["after"]["rms"].as_f64().unwrap() < 0.5 * res["before"]["rms"].as_f64().unwrap());

    let (code, bay) = get(&app, "/v1/bays/bay-7").await;
    assert_eq!(code, 200);
    assert_eq!(bay["revision"], 2, "applying a calibration is a change");
    assert_eq!(bay["calibration"]["id"], cal["id"]);
    assert_eq!(bay["calibration"]["state"], "applied");

    // After: new positions, not used in the calibration.
    let after = locate_through(&app, "bay-7", &FRESH, 500).await;
    let e_after: Vec<f64> = after.iter().map(|x| x.0).collect();
    let worst = e_after.iter().cloned().fold(0.0, f64::max);
    println!(
        "calibrated: errors {e_after:.3?} mm (RMSE {:.3}, max {worst:.3}), confidences at 1 mm {:.3?}; uncalibrated RMSE {:.3}",
        rms(&e_after),
        after.iter().map(|x| x.1).collect::<Vec<_>>(),
        rms(&e_before)
    );
    assert!(rms(&e_after) <= 0.3, "RMSE {}", rms(&e_after));
    assert!(worst <= 0.6, "max {worst}");
    for (e, c, v) in &after {
        assert!(!(*c >= 0.9 && *e > 1.0), "a confident miss: {e} mm at {c}");
        assert_eq!(v["bay"]["calibration_state"], "applied");
        assert_eq!(v["bay"]["calibration_id"], cal["id"]);
        assert_eq!(v["bay"]["revision"], 2);
    }
    // honest at 1 mm: most answers are confident, and earned
    let confident = after.iter().filter(|x| x.1 >= 0.9).count();
    assert!(confident >= 4, "{confident} of 6 confident");

    // the stored result names the bay, its revision and the calibration
    let id = after[0].2["result_id"].as_str().unwrap();
    let (_, stored) = get(&app, &format!("/v1/results/{id}")).await;
    assert_eq!(stored["response"]["bay"]["calibration_id"], cal["id"]);
    assert_eq!(stored["request"]["bay"], "bay-7");

    // the plot shows each position's residuals before and after
    let svg = app
        .client
        .get(app.url(&format!(
            "/v1/bays/bay-7/calibrations/{}/plot.svg",
            cal["id"].as_str().unwrap()
        )))
        .send()
        .await
        .unwrap();
    assert_eq!(svg.headers()["content-type"], "image/svg+xml");
    let svg = svg.text().await.unwrap();
    assert_eq!(svg.matches("class=\"position\"").count(), 6);
    assert_eq!(svg.matches("class=\"residual-after\"").count(), 12);

    // a job through the bay applies it too
    let job = json!({"bay": "bay-7", "positions": FRESH.iter().take(2).enumerate().map(|(i, &(x, y))| {
        json!({"label": format!("f{i}"), "scan": scan_json(&rig(x, y), 500 + i as u64)})
    }).collect::<Vec<_>>()});
    let r = app.post_job(&job, None).await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let done = app.poll_job(&id).await;
    for p in done["positions"].as_array().unwrap() {
        assert_eq!(p["result"]["bay"]["calibration_state"], "applied", "{p}");
        assert!(error_3d(&p["result"]) <= 0.6);
    }
}

/// Without a reference window the calibration measures the yaw error too.
#[tokio::test]
async fn a_calibration_without_reference_measures_the_yaw() {
    let app = spawn_app().await;
    assert_eq!(
        put(&app, "/v1/bays/bay-2", &bay_body(false)).await.status(),
        201
    );
    let cal = calibrate(&app, "bay-2", &CALIBRATION, 200).await;
    assert_eq!(cal["status"], "succeeded", "{cal:#}");
    let yaw = cal["correction"]["yaw_deg"].as_f64().unwrap();
    let sig = cal["sigma"]["yaw_deg"].as_f64().unwrap();
    println!("yaw: estimated {yaw:.3} ± {sig:.3}, truth {YAW_ERROR_DEG}");
    assert!(
        (yaw - YAW_ERROR_DEG).abs() <= 4.0 * sig + 0.02,
        "{yaw} ± {sig}"
    );
    let after = locate_through(&app, "bay-2", &FRESH, 600).await;
    let e: Vec<f64> = after.iter().map(|x| x.0).collect();
    println!(
        "calibrated, no reference: errors {e:.3?} mm, RMSE {:.3}",
        rms(&e)
    );
    assert!(rms(&e) <= 0.3, "{}", rms(&e));
    for (e, c, _) in &after {
        assert!(!(*c >= 0.9 && *e > 1.0), "a confident miss: {e} mm at {c}");
    }
}

/// All positions at one range: pitch and dz cannot be told apart; the
/// calibration says so in `fixed` and still corrects what it can.
#[tokio::test]
async fn one_range_is_degenerate_and_says_what_it_cannot_see() {
    let app = spawn_app().await;
    assert_eq!(
        put(&app, "/v1/bays/one-range", &bay_body(true))
            .await
            .status(),
        201
    );
    let positions = [
        (245.0, 380.0),
        (285.0, 380.0),
        (325.0, 380.0),
        (365.0, 380.0),
    ];
    let cal = calibrate(&app, "one-range", &positions, 300).await;
    assert_eq!(cal["status"], "succeeded", "{cal:#}");
    let fixed: Vec<&str> = cal["fixed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap())
        .collect();
    println!("fixed: {fixed:?}, residuals {}", cal["residuals_mm"]);
    assert!(
        fixed.contains(&"dz_mm") || fixed.contains(&"pitch_deg"),
        "{fixed:?}"
    );
    let res = &cal["residuals_mm"];
    assert!(res["after"]["rms"].as_f64().unwrap() < 0.5 * res["before"]["rms"].as_f64().unwrap());
    // at that range it corrects the locate
    let after = locate_through(&app, "one-range", &[(305.0, 380.0)], 700).await;
    println!(
        "one-range calibration, a new position at the same range: {:.3} mm",
        after[0].0
    );
    assert!(after[0].0 <= 0.6, "{}", after[0].0);
}

#[tokio::test]
async fn bad_input_and_failed_calibrations_are_named() {
    let app = spawn_app().await;
    // a bay id that is not a slug: 400 naming the parameter
    let r = put(&app, "/v1/bays/Bay_7", &bay_body(true)).await;
    assert_eq!(r.status(), 400);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["parameter"], "bay_id", "{p}");
    // unknown bays: 404 everywhere
    for path in [
        "/v1/bays/nope",
        "/v1/bays/nope/calibrations",
        "/v1/bays/nope/calibrations/job_00",
    ] {
        assert_eq!(get(&app, path).await.0, 404, "{path}");
    }
    let (code, p) = post(
        &app,
        "/v1/locate",
        &json!({"bay": "nope", "scan": scan_json(&rig(305.0, 305.0), 1)}),
    )
    .await;
    assert_eq!((code, p["pointer"].as_str()), (404, Some("/bay")), "{p}");
    let (code, p) = post(
        &app,
        "/v1/bays/nope/calibrations",
        &json!({"positions": []}),
    )
    .await;
    assert_eq!(code, 404, "{p}");
    // plc_number: in range, and unique
    let mut b = bay_body(true);
    b["plc_number"] = json!(0);
    let r = put(&app, "/v1/bays/bay-1", &b).await;
    assert_eq!(r.status(), 422);
    assert_eq!(r.json::<Value>().await.unwrap()["pointer"], "/plc_number");
    assert_eq!(
        put(&app, "/v1/bays/bay-1", &bay_body(true)).await.status(),
        201
    );
    let r = put(&app, "/v1/bays/bay-2", &bay_body(true)).await;
    assert_eq!(r.status(), 409);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["type"], "/problems/plc-number-taken");
    assert_eq!(p["pointer"], "/plc_number");
    assert!(p["detail"].as_str().unwrap().contains("bay-1"), "{p}");
    // a bad sensor value is named
    let mut b = bay_body(true);
    b["sensor"]["x_mm"] = json!("far");
    let r = put(&app, "/v1/bays/bay-3", &b).await;
    assert_eq!(r.status(), 400);
    assert_eq!(r.json::<Value>().await.unwrap()["pointer"], "/sensor/x_mm");

    let pos = |i: u64, truth: [f64; 3]| {
        let (x, y) = CALIBRATION[i as usize];
        json!({"label": format!("p{i}"), "scan": scan_json(&rig(x, y), 900 + i), "truth_mm": {"x": truth[0], "y": truth[1], "z": truth[2]}})
    };
    // two positions: 422 at /positions
    let (code, p) = post(
        &app,
        "/v1/bays/bay-1/calibrations",
        &json!({"positions": [pos(0, TRUTH), pos(1, TRUTH)]}),
    )
    .await;
    assert_eq!(
        (code, p["pointer"].as_str()),
        (422, Some("/positions")),
        "{p}"
    );
    // a position without truth_mm: the field is named
    let mut no_truth = pos(0, TRUTH);
    no_truth.as_object_mut().unwrap().remove("truth_mm");
    let (code, p) = post(
        &app,
        "/v1/bays/bay-1/calibrations",
        &json!({"positions": [no_truth, pos(1, TRUTH), pos(2, TRUTH)]}),
    )
    .await;
    assert_eq!(
        (code, p["pointer"].as_str()),
        (400, Some("/positions/0/truth_mm")),
        "{p}"
    );
    // a truth 10 mm from where the port is: failed, named, not applied
    let far = [TRUTH[0] + 10.0, TRUTH[1], TRUTH[2]];
    let positions: Vec<Value> = (0..6)
        .map(|i| pos(i, if i == 3 { far } else { TRUTH }))
        .collect();
    let (code, v) = post(
        &app,
        "/v1/bays/bay-1/calibrations",
        &json!({"positions": positions}),
    )
    .await;
    assert_eq!(code, 202, "{v}");
    let cal = poll_calibration(&app, v["location"].as_str().unwrap()).await;
    println!("far truth: {}", cal["error"]);
    assert_eq!(cal["status"], "failed", "{cal:#}");
    assert_eq!(cal["applied"], false);
    assert_eq!(cal["error"]["type"], "/problems/calibration-failed");
    assert_eq!(cal["error"]["pointer"], "/positions/3", "{}", cal["error"]);
    let (_, bay) = get(&app, "/v1/bays/bay-1").await;
    assert_eq!(bay["calibration"], Value::Null);
    assert_eq!(bay["revision"], 1);
    // it cannot be applied later either
    let (code, p) = post(
        &app,
        &format!(
            "/v1/bays/bay-1/calibrations/{}/apply",
            cal["id"].as_str().unwrap()
        ),
        &json!({}),
    )
    .await;
    assert_eq!(
        (code, p["type"].as_str()),
        (422, Some("/problems/calibration-failed")),
        "{p}"
    );
    // a position whose port is not found fails the calibration and names it
    let mut blank = rig(305.0, 380.0);
    blank.port = None;
    let mut positions: Vec<Value> = (0..4).map(|i| pos(i, TRUTH)).collect();
    positions[1]["scan"] = scan_json(&blank, 5);
    let (_, v) = post(
        &app,
        "/v1/bays/bay-1/calibrations",
        &json!({"positions": positions}),
    )
    .await;
    let cal = poll_calibration(&app, v["location"].as_str().unwrap()).await;
    assert_eq!(cal["status"], "failed");
    assert_eq!(cal["error"]["pointer"], "/positions/1", "{}", cal["error"]);
    assert!(
        cal["error"]["detail"]
            .as_str()
            .unwrap()
            .contains("not found"),
        "{}",
        cal["error"]
    );
}

#[tokio::test]
async fn revisions_stale_calibrations_and_roll_back() {
    let app = spawn_app().await;
    assert_eq!(
        put(&app, "/v1/bays/bay-5", &bay_body(true)).await.status(),
        201
    );
    let first = calibrate(&app, "bay-5", &CALIBRATION[..4], 10).await;
    assert_eq!(first["status"], "succeeded", "{first:#}");
    let second = calibrate(&app, "bay-5", &CALIBRATION[2..], 20).await;
    assert_eq!(second["status"], "succeeded");
    let (_, bay) = get(&app, "/v1/bays/bay-5").await;
    assert_eq!(
        (bay["revision"].as_u64(), &bay["calibration"]["id"]),
        (Some(3), &second["id"])
    );
    // the list, newest first, says which is applied
    let (_, list) = get(&app, "/v1/bays/bay-5/calibrations").await;
    let items = list["items"].as_array().unwrap();
    assert_eq!(items.len(), 2);
    assert_eq!(
        (&items[0]["id"], &items[0]["applied"]),
        (&second["id"], &json!(true))
    );
    assert_eq!(
        (&items[1]["id"], &items[1]["applied"]),
        (&first["id"], &json!(false))
    );
    // roll back to the first
    let first_id = first["id"].as_str().unwrap();
    let (code, bay) = post(
        &app,
        &format!("/v1/bays/bay-5/calibrations/{first_id}/apply"),
        &json!({}),
    )
    .await;
    assert_eq!(code, 200, "{bay}");
    assert_eq!(
        (bay["revision"].as_u64(), &bay["calibration"]["id"]),
        (Some(4), &first["id"])
    );
    let (_, v) = post(
        &app,
        "/v1/locate",
        &json!({"bay": "bay-5", "scan": scan_json(&rig(285.0, 300.0), 1)}),
    )
    .await;
    assert_eq!(
        v["bay"],
        json!({"id": "bay-5", "revision": 4, "calibration_id": first_id, "calibration_state": "applied"})
    );
    // settings without a new pose: revision + 1, the calibration holds
    let mut b = bay_body(true);
    b["tolerance_mm"] = json!(2.0);
    let r = put(&app, "/v1/bays/bay-5", &b).await;
    assert_eq!(r.status(), 200);
    let bay: Value = r.json().await.unwrap();
    assert_eq!(
        (bay["revision"].as_u64(), &bay["calibration"]["state"]),
        (Some(5), &json!("applied"))
    );
    // a new nominal pose: stale, not applied, and answers say so
    b["sensor"]["x_mm"] = json!(303.0);
    let bay: Value = put(&app, "/v1/bays/bay-5", &b).await.json().await.unwrap();
    assert_eq!(bay["calibration"]["state"], "stale");
    let (_, v) = post(
        &app,
        "/v1/locate",
        &json!({"bay": "bay-5", "scan": scan_json(&rig(285.0, 300.0), 1)}),
    )
    .await;
    assert_eq!(v["bay"]["calibration_state"], "stale");
    assert_eq!(v["tolerance_mm"], 2.0, "the bay's settings apply");
    let id = v["result_id"].as_str().unwrap();
    let (_, stored) = get(&app, &format!("/v1/results/{id}")).await;
    assert_eq!(stored["response"]["bay"]["calibration_state"], "stale");
    assert_eq!(stored["response"]["bay"]["revision"], 6);
    // a stale calibration cannot be applied again
    let (code, p) = post(
        &app,
        &format!("/v1/bays/bay-5/calibrations/{first_id}/apply"),
        &json!({}),
    )
    .await;
    assert_eq!(
        (code, p["type"].as_str()),
        (409, Some("/problems/calibration-stale")),
        "{p}"
    );
    // request fields override the bay's settings
    let (_, v) = post(
        &app,
        "/v1/locate",
        &json!({"bay": "bay-5", "tolerance_mm": 3.0, "scan": scan_json(&rig(285.0, 300.0), 1)}),
    )
    .await;
    assert_eq!(v["tolerance_mm"], 3.0);
    // captures of the bay: the sensor comes from the bay when the scan has none
    let mut scan = scan_json(&rig(302.0, 305.0), 2);
    scan.as_object_mut().unwrap().remove("sensor");
    let (code, c) = post(&app, "/v1/captures?bay=bay-5", &scan).await;
    assert_eq!(code, 201, "{c}");
    assert_eq!(c["bay_id"], "bay-5");
    let (_, list) = get(&app, "/v1/captures?bay=bay-5").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 1);
    let (code, v) = post(
        &app,
        "/v1/locate",
        &json!({"bay": "bay-5", "capture_id": c["id"]}),
    )
    .await;
    assert_eq!(code, 200, "{v}");
    assert_eq!(v["bay"]["id"], "bay-5");
    // without a bay, a scan without sensor is refused, naming the field
    let (code, p) = post(&app, "/v1/locate", &json!({"scan": scan})).await;
    assert_eq!(
        (code, p["pointer"].as_str()),
        (400, Some("/scan/sensor")),
        "{p}"
    );
    // deleted: gone, and a restart is covered by the storage suite
    assert_eq!(
        app.client
            .delete(app.url("/v1/bays/bay-5"))
            .send()
            .await
            .unwrap()
            .status(),
        204
    );
    assert_eq!(get(&app, "/v1/bays/bay-5").await.0, 404);
}

/// A restart keeps the bay, its revision and its applied calibration.
#[tokio::test]
async fn a_restart_keeps_bays_and_calibrations() {
    use portloc::config::Config;
    use portloc::http::Application;
    let dir = tempfile::tempdir().unwrap();
    let start = |dir: std::path::PathBuf| async move {
        let cfg = Config {
            addr: "127.0.0.1:0".parse().unwrap(),
            data_dir: dir,
            ..Config::default()
        };
        let app = Application::build(cfg).await.expect("the service starts");
        let base = format!("http://{}", app.local_addr());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let running = tokio::spawn(app.run_until(async move {
            let _ = rx.await;
        }));
        (base, tx, running)
    };
    let client = reqwest::Client::new();
    let (base, stop, running) = start(dir.path().to_path_buf()).await;
    let r = client
        .put(format!("{base}/v1/bays/kept"))
        .json(&bay_body(true))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let positions: Vec<Value> = CALIBRATION[..4]
        .iter()
        .enumerate()
        .map(|(i, &(x, y))| {
            json!({"label": format!("p{i}"), "scan": scan_json(&rig(x, y), 40 + i as u64),
                                   "truth_mm": {"x": TRUTH[0], "y": TRUTH[1], "z": TRUTH[2]}})
        })
        .collect();
    let r = client
        .post(format!("{base}/v1/bays/kept/calibrations"))
        .json(&json!({"positions": positions}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let location = r.json::<Value>().await.unwrap()["location"]
        .as_str()
        .unwrap()
        .to_string();
    let cal = poll_calibration_at(&client, &base, &location).await;
    assert_eq!(cal["status"], "succeeded", "{cal}");
    let before: Value = client
        .get(format!("{base}/v1/bays/kept"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let _ = stop.send(());
    running.await.unwrap().unwrap();

    let (base, _stop, _running) = start(dir.path().to_path_buf()).await;
    let after: Value = client
        .get(format!("{base}/v1/bays/kept"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(after, before);
    assert_eq!(after["calibration"]["state"], "applied");
    let again: Value = client
        .get(format!("{base}{location}"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(again["correction"], cal["correction"]);
    assert_eq!(again["applied"], true);
}
