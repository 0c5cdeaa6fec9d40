//! POST /v1/locate with `application/cbor` bodies: the same request as the
//! JSON fixtures, the same answer; CBOR's own failures as problems.

mod common;
use common::*;
use portloc::api::dto::LocateRequest;
use serde_json::Value;

fn to_cbor<T: serde::Serialize>(v: &T) -> Vec<u8> {
    let mut out = Vec::new();
    ciborium::into_writer(v, &mut out).unwrap();
    out
}

fn paper_request() -> (Vec<u8>, LocateRequest) {
    let json = fixture("paper-front-s0");
    let req: LocateRequest = serde_json::from_slice(&json).unwrap();
    (json, req)
}

async fn post(app: &TestApp, ct: &str, gzip: bool, body: Vec<u8>) -> (u16, String, Value) {
    let mut rb = app
        .client
        .post(app.url("/v1/locate"))
        .header("content-type", ct);
    if gzip {
        rb = rb.header("content-encoding", "gzip");
    }
    let r = rb.body(body).send().await.unwrap();
    let status = r.status().as_u16();
    let ct = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (status, ct, r.json().await.unwrap_or(Value::Null))
}

fn center(v: &Value) -> [f64; 3] {
    let c = &v["center_mm"];
    ["x", "y", "z"].map(|k| {
        c[k].as_f64()
            .or_else(|| c[format!("{k}_mm")].as_f64())
            .unwrap_or_else(|| panic!("no centre in {v}"))
    })
}

/// A JSON value as CBOR with integral numbers as integers and the rest as
/// single floats: what a gateway that shrinks numbers may send.
fn shrunk(v: &Value) -> ciborium::Value {
    match v {
        Value::Null => ciborium::Value::Null,
        Value::Bool(b) => ciborium::Value::Bool(*b),
        Value::Number(n) => {
            let x = n.as_f64().unwrap();
            if x.fract() == 0.0 && x.abs() < 1e15 {
                ciborium::Value::Integer((x as i64).into())
            } else {
                ciborium::Value::Float(x as f32 as f64)
            }
        }
        Value::String(s) => ciborium::Value::Text(s.clone()),
        Value::Array(a) => ciborium::Value::Array(a.iter().map(shrunk).collect()),
        Value::Object(o) => ciborium::Value::Map(
            o.iter()
                .map(|(k, v)| (ciborium::Value::Text(k.clone()), shrunk(v)))
                .collect(),
        ),
    }
}

#[tokio::test]
async fn cbor_gives_the_json_answer_and_its_failures_are_problems() {
    let app = spawn_app().await;
    let (json, req) = paper_request();
    let (s, _, from_json) = post(&app, "application/json", false, json.clone()).await;
    assert_eq!(s, 200, "{from_json}");
    let cbor = to_cbor(&req);
    assert!(cbor.len() < json.len(), "CBOR is the smaller body");
    let (s, ct, from_cbor) = post(&app, "application/cbor", false, cbor.clone()).await;
    assert_eq!(s, 200, "{from_cbor}");
    assert!(ct.starts_with("application/json"), "{ct}");
    let (a, b) = (center(&from_json), center(&from_cbor));
    for k in 0..3 {
        assert!((a[k] - b[k]).abs() <= 1e-9, "centre {a:?} vs {b:?}");
    }

    // the stored CBOR body is read back for the result's plot
    let id = from_cbor["result_id"]
        .as_str()
        .expect("a result id")
        .to_string();
    let r = app
        .client
        .get(app.url(&format!("/v1/results/{id}/plot.svg")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.text().await.unwrap().contains("<svg"));

    // gzip'd CBOR, as gzip'd JSON
    let mut gz = Vec::new();
    {
        use std::io::Write;
        let mut e = flate2::write::GzEncoder::new(&mut gz, flate2::Compression::default());
        e.write_all(&cbor).unwrap();
        e.finish().unwrap();
    }
    let (s, _, v) = post(&app, "application/cbor", true, gz).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(center(&v), b);

    // integers and single floats where numbers are expected
    let jv: Value = serde_json::from_slice(&json).unwrap();
    let small = to_cbor(&shrunk(&jv));
    let (s, _, v) = post(&app, "application/cbor", false, small).await;
    assert_eq!(s, 200, "{v}");
    let c = center(&v);
    for k in 0..3 {
        assert!((a[k] - c[k]).abs() < 0.5, "centre {a:?} vs {c:?} from f32");
    }

    // malformed: cut short, and trailing bytes
    for body in [
        cbor[..cbor.len() / 2].to_vec(),
        [&cbor[..], &[0u8][..]].concat(),
    ] {
        let (s, ct, v) = post(&app, "application/cbor", false, body).await;
        assert_eq!(s, 400, "{v}");
        assert_eq!(ct, "application/problem+json");
        assert_eq!(v["type"], "/problems/invalid-cbor", "{v}");
    }
    let (s, _, v) = post(&app, "application/cbor", false, vec![0xff, 0x00]).await;
    assert_eq!(s, 400, "{v}");
    assert_eq!(v["type"], "/problems/invalid-cbor", "{v}");

    // wrong types and unknown fields: a pointer
    let mut wrong = jv.clone();
    wrong["scan"]["layers"][2]["angle_deg"][7] = Value::String("north".into());
    let (s, _, v) = post(&app, "application/cbor", false, to_cbor(&wrong)).await;
    assert_eq!(s, 400, "{v}");
    // well-formed CBOR with a wrong field: the same problem as for JSON
    assert_eq!(v["type"], "/problems/invalid-body", "{v}");
    assert_eq!(v["pointer"], "/scan/layers/2/angle_deg/7", "{v}");
    let mut unknown = jv.clone();
    unknown["tolerence_mm"] = 3.into();
    let (s, _, v) = post(&app, "application/cbor", false, to_cbor(&unknown)).await;
    assert_eq!(s, 400, "{v}");
    assert_eq!(v["type"], "/problems/invalid-body", "{v}");
    assert_eq!(v["pointer"], "/tolerence_mm", "{v}");

    // NaN, which CBOR carries and JSON cannot: refused by validation
    for (layer, field) in [(3, "distance_mm"), (1, "angle_deg")] {
        let mut nan = req.clone();
        let l = &mut nan.scan.as_mut().unwrap().layers[layer];
        match field {
            "distance_mm" => l.distance_mm[10] = f64::NAN,
            _ => l.angle_deg[10] = f64::NAN,
        }
        let (s, ct, v) = post(&app, "application/cbor", false, to_cbor(&nan)).await;
        assert_eq!(s, 422, "{v}");
        assert_eq!(ct, "application/problem+json");
        assert_eq!(v["type"], "/problems/validation-failed", "{v}");
        let p = v["pointer"].as_str().unwrap_or_default();
        assert!(p.starts_with(&format!("/scan/layers/{layer}")), "{v}");
    }
    let mut nan = req.clone();
    nan.scan.as_mut().unwrap().sensor.as_mut().unwrap().x_mm = f64::NAN;
    let (s, _, v) = post(&app, "application/cbor", false, to_cbor(&nan)).await;
    assert_eq!(s, 422, "{v}");

    // other content types are still refused
    let (s, _, v) = post(&app, "application/msgpack", false, cbor.clone()).await;
    assert_eq!(s, 415, "{v}");
    assert_eq!(v["type"], "/problems/unsupported-media-type");
    // captures take JSON only
    let r = app
        .client
        .post(app.url("/v1/captures"))
        .header("content-type", "application/cbor")
        .body(cbor)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 415);
}
