//! Every locate is kept as a result, browsable and plotted.

mod common;
use common::*;
use serde_json::{json, Value};
use std::time::{Duration, Instant};

#[tokio::test]
async fn locates_are_recorded_listed_and_plotted() {
    let app = spawn_app().await;
    let r = app.post_json("/v1/locate", fixture("paper-front-s0")).await;
    assert_eq!(r.status(), 200);
    let located: Value = r.json().await.unwrap();
    let id = located["result_id"]
        .as_str()
        .expect("a result id")
        .to_string();
    let v: Value = app
        .client
        .get(app.url(&format!("/v1/results/{id}")))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(v["outcome"], "found");
    assert_eq!(v["source"], "locate");
    assert_eq!(v["response"]["center_mm"], located["center_mm"]);
    assert!(
        v["request"].get("scan").is_none(),
        "the request parameters are kept without the scan"
    );
    assert_eq!(v["request"]["port"]["radius_mm"], 20.0);
    assert_eq!(v["scan_stored"], true);
    // the plot is valid SVG with the fitted circle and every edge point of the answer
    let r = app
        .client
        .get(app.url(&format!("/v1/results/{id}/plot.svg?layer=12")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers().get("content-type").unwrap(), "image/svg+xml");
    let svg = r.text().await.unwrap();
    let doc = roxmltree::Document::parse(&svg).expect("valid SVG");
    assert!(doc
        .descendants()
        .any(|n| n.attribute("id") == Some("fit-circle")));
    let edges = doc
        .descendants()
        .filter(|n| {
            n.attribute("class")
                .is_some_and(|c| c.split_whitespace().any(|w| w == "edge-point"))
        })
        .count();
    assert_eq!(edges, located["edge_points"].as_array().unwrap().len());
    // a not-found locate is kept too
    let r = app.post_json("/v1/locate", fixture("no-port")).await;
    assert_eq!(r.status(), 422);
    let list: Value = app
        .client
        .get(app.url("/v1/results?limit=10"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let items = list["items"].as_array().unwrap();
    assert_eq!(items.len(), 2);
    assert_eq!(items[0]["outcome"], "not_found", "newest first");
    assert_eq!(items[1]["id"], id);
    let r = app
        .client
        .get(app.url(&format!(
            "/v1/results/{}/plot.svg",
            items[0]["id"].as_str().unwrap()
        )))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    let r = app
        .client
        .get(app.url("/v1/results?since=yesterday"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let r = app
        .client
        .get(app.url("/v1/results/res_nope"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
}

#[tokio::test]
async fn job_positions_are_results_and_the_job_is_plotted() {
    let app = spawn_app().await;
    let scan = |n: &str| serde_json::from_slice::<Value>(&fixture(n)).unwrap()["scan"].clone();
    let job = json!({"positions": [{"label": "front", "scan": scan("paper-front-s3")}, {"label": "y-50", "scan": scan("paper-y-50-s3")}],
        "port": {"window_deg": [152, 208], "radius_mm": 20.0}, "reference": {"window_deg": [170, 190]}, "truth_mm": {"x": 305.0, "y": 0.0, "z": 170.0}});
    let r = app.post_job(&job, None).await;
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let deadline = Instant::now() + Duration::from_secs(60);
    let v = loop {
        let v: Value = app
            .client
            .get(app.url(&format!("/v1/jobs/{id}")))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if v["status"] == "succeeded" {
            break v;
        }
        assert!(Instant::now() < deadline, "{v}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let rid = v["positions"][0]["result"]["result_id"]
        .as_str()
        .expect("a result per position")
        .to_string();
    let r: Value = app
        .client
        .get(app.url(&format!("/v1/results/{rid}")))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(r["source"], "job");
    assert_eq!(r["job_id"], id);
    assert_eq!(r["position_label"], "front");
    let svg = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/plot.svg")))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let doc = roxmltree::Document::parse(&svg).expect("valid SVG");
    assert!(doc
        .descendants()
        .any(|n| n.attribute("class").is_some_and(|c| c.contains("fused"))));
    assert!(doc
        .descendants()
        .any(|n| n.attribute("class").is_some_and(|c| c.contains("truth"))));
    let r = app
        .client
        .get(app.url(&format!("/v1/results/{rid}/plot.svg")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
}
