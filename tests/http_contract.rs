//! The request contract as the spec states it, and errors in the client's
//! words: every object schema of the OpenAPI document refuses an array in
//! its place (JSON and CBOR), a table of mistakes gets the right problem
//! type, title, pointer and wording, and no problem detail names a Rust
//! type, across this table and the fuzz seed corpora.

mod common;

use common::*;
use portloc::api::wording::names_a_rust_type;
use portloc::problem::Kind;
use serde_json::{json, Value};
use std::collections::{BTreeMap, BTreeSet};
use utoipa::OpenApi;

fn spec() -> Value {
    serde_json::to_value(portloc::http::openapi::ApiDoc::openapi()).unwrap()
}

fn small_scan() -> Value {
    json!({"sensor": {"x_mm": 302.0, "y_mm": 305.0, "yaw_deg": 90.0, "angle_direction": "cw",
                      "tilt_sigma_deg": 0.02, "position_sigma_mm": 0.05},
           "layers": [{"z_mm": 144.0, "angle_deg": [1.0, 2.0, 3.0],
                       "distance_mm": [300.0, null, 301.0], "quality": [47, 47, 47]}]})
}

/// A request for every JSON body of the spec, holding every optional object.
fn full_locate() -> Value {
    json!({"scan": small_scan(), "method": "fit",
           "port": {"window_deg": [152.0, 208.0], "radius_mm": 20.0},
           "reference": {"window_deg": [170.0, 190.0], "ideal_deg": 180.0},
           "tolerance_mm": 5.0,
           "paper": {"jump_mm": 15.0, "flat_mm": 10.0, "rotation": 0,
                     "screening": "rounds", "yaw_layer": "lowest"}})
}

fn full_job() -> Value {
    let mut j = full_locate();
    let o = j.as_object_mut().unwrap();
    let scan = o.remove("scan").unwrap();
    o.insert("positions".into(), json!([{"label": "a", "scan": scan}]));
    o.insert("truth_mm".into(), json!({"x": 305.0, "y": 0.0, "z": 170.0}));
    j
}

fn full_calibration() -> Value {
    let p = |l: &str| json!({"label": l, "scan": small_scan(), "truth_mm": {"x": 305.0, "y": 0.0, "z": 170.0}});
    json!({"positions": [p("a"), p("b"), p("c")], "apply": true, "truth_sigma_mm": 0.05})
}

fn laserscan() -> Value {
    json!({"angle_min": 0.0, "angle_increment": 0.01, "range_min": 0.1, "range_max": 12.0,
           "ranges": [0.3, 0.31], "intensities": [47.0, 47.0]})
}

/// `#/components/schemas/X` → ("X", the schema).
fn resolve<'a>(spec: &'a Value, s: &'a Value) -> (Option<String>, &'a Value) {
    match s.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let name = r.rsplit('/').next().unwrap().to_string();
            (
                Some(name.clone()),
                &spec["components"]["schemas"][name.as_str()],
            )
        }
        None => (None, s),
    }
}

fn is_object(s: &Value) -> bool {
    s.get("properties").is_some() || s.get("type") == Some(&json!("object"))
}

/// The branches of a oneOf/anyOf that are not `null`.
fn branches(s: &Value) -> Vec<&Value> {
    ["oneOf", "anyOf", "allOf"]
        .iter()
        .filter_map(|k| s.get(*k).and_then(Value::as_array))
        .flatten()
        .filter(|b| b.get("type") != Some(&json!("null")))
        .collect()
}

/// Every object schema reachable from `s`, by name.
fn reachable(spec: &Value, s: &Value, out: &mut BTreeSet<String>) {
    let (name, s) = resolve(spec, s);
    if let Some(n) = &name {
        if is_object(s) && !out.insert(n.clone()) {
            return;
        }
    }
    for b in branches(s) {
        reachable(spec, b, out);
    }
    if let Some(props) = s.get("properties").and_then(Value::as_object) {
        for p in props.values() {
            reachable(spec, p, out);
        }
    }
    if let Some(items) = s.get("items") {
        reachable(spec, items, out);
    }
}

/// Whether `doc` is an object whose every key is a property of `s` (which
/// branch of a oneOf a document is).
fn fits(s: &Value, doc: &Value) -> bool {
    let props = s.get("properties").and_then(Value::as_object);
    doc.as_object()
        .is_some_and(|o| o.keys().all(|k| props.is_some_and(|p| p.contains_key(k))))
}

/// The places in `doc` where schema `s` says object: (pointer, schema name).
fn object_sites(
    spec: &Value,
    s: &Value,
    doc: &Value,
    ptr: &str,
    out: &mut BTreeMap<String, String>,
) {
    let (name, s) = resolve(spec, s);
    for b in branches(s) {
        object_sites(spec, b, doc, ptr, out);
    }
    if is_object(s) && fits(s, doc) {
        out.entry(ptr.to_string())
            .or_insert_with(|| name.clone().unwrap_or_else(|| "(inline)".into()));
        let props = s.get("properties").and_then(Value::as_object);
        for (k, v) in doc.as_object().unwrap() {
            if let Some(ps) = props.and_then(|p| p.get(k)) {
                object_sites(spec, ps, v, &format!("{ptr}/{k}"), out);
            }
        }
    }
    if let (Some(items), Some(arr)) = (s.get("items"), doc.as_array()) {
        if let Some(first) = arr.first() {
            object_sites(spec, items, first, &format!("{ptr}/0"), out);
        }
    }
}

/// `doc` with the object at `ptr` replaced by the array of its values
/// (what serde's derive used to take as the fields in order).
fn array_in_place(doc: &Value, ptr: &str) -> Value {
    let mut d = doc.clone();
    let target = if ptr.is_empty() {
        &mut d
    } else {
        d.pointer_mut(ptr).unwrap()
    };
    let values: Vec<Value> = target.as_object().unwrap().values().cloned().collect();
    *target = Value::Array(values);
    d
}

fn to_cbor(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    ciborium::into_writer(v, &mut out).unwrap();
    out
}

async fn post(app: &TestApp, path: &str, ct: &str, body: Vec<u8>) -> (u16, Value) {
    let r = app
        .client
        .post(app.url(path))
        .header("content-type", ct)
        .body(body)
        .send()
        .await
        .unwrap();
    let s = r.status().as_u16();
    let v = r.json().await.unwrap_or(Value::Null);
    (s, v)
}

/// Stores `small_scan()` as a capture; its id.
async fn create_capture(app: &TestApp) -> String {
    let (s, v) = post(
        app,
        "/v1/captures",
        "application/json",
        serde_json::to_vec(&small_scan()).unwrap(),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    v["id"].as_str().unwrap().to_string()
}

/// The request-body schema of an operation for a content type.
fn body_schema<'a>(spec: &'a Value, path: &str, ct: &str) -> &'a Value {
    let s = &spec["paths"][path]["post"]["requestBody"]["content"][ct]["schema"];
    assert!(!s.is_null(), "no {ct} body for POST {path}");
    s
}

#[tokio::test]
async fn every_object_schema_refuses_an_array_in_its_place() {
    let app = spawn_app().await;
    let spec = spec();
    let cap = create_capture(&app).await;
    let layers = format!("/v1/captures/{cap}/layers?z_mm=146");

    // every POST with a JSON body, with a base document holding every object
    let envelope = json!({"op": "publish", "topic": "/scan", "msg": laserscan()});
    let cases: Vec<(&str, &str, Value)> = vec![
        ("/v1/locate", "application/json", full_locate()),
        ("/v1/locate", "application/cbor", full_locate()),
        ("/v1/captures", "application/json", small_scan()),
        ("/v1/jobs", "application/json", full_job()),
        ("/v1/captures/{id}/layers", "application/json", envelope),
        ("/v1/captures/{id}/layers", "application/json", laserscan()),
        (
            "/v1/bays/{bay_id}/calibrations",
            "application/json",
            full_calibration(),
        ),
    ];
    let bay = json!({"sensor": small_scan()["sensor"], "plc_number": 3});
    let r = app
        .client
        .put(app.url("/v1/bays/b"))
        .json(&bay)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let mut posted_paths = BTreeSet::new();
    let mut covered = BTreeSet::new();
    let mut wanted = BTreeSet::new();
    let mut tried = 0;
    for (path, ct, base) in &cases {
        posted_paths.insert(*path);
        let schema = body_schema(&spec, path, ct);
        reachable(&spec, schema, &mut wanted);
        // the base document is accepted as it is (the layers' one appends)
        let url = if *path == "/v1/captures/{id}/layers" {
            layers.clone()
        } else {
            path.replace("{bay_id}", "b")
        };
        let mut sites = BTreeMap::new();
        object_sites(&spec, schema, base, "", &mut sites);
        assert!(
            sites.len() >= 2 || path.ends_with("layers"),
            "{path}: {sites:?}"
        );
        for (ptr, name) in &sites {
            covered.insert(name.clone());
            let bad = array_in_place(base, ptr);
            let body = if *ct == "application/cbor" {
                to_cbor(&bad)
            } else {
                serde_json::to_vec(&bad).unwrap()
            };
            let (s, v) = post(&app, &url, ct, body).await;
            tried += 1;
            assert_eq!(s, 400, "{path} {ct}: an array at {ptr:?} ({name}): {v}");
            if path.ends_with("/layers") {
                // capture text: line and column name the place
                assert_eq!(v["type"], "/problems/invalid-capture", "{ptr}: {v}");
                let column = ptr.trim_start_matches('/').replace('/', ".");
                assert_eq!(v["column"].as_str().unwrap_or(""), column, "{ptr}: {v}");
                assert!(v["detail"].as_str().unwrap().contains("an array"), "{v}");
            } else {
                assert_eq!(v["type"], "/problems/invalid-body", "{path} {ptr}: {v}");
                assert_eq!(v["pointer"], json!(ptr), "{path} {ct} {ptr}: {v}");
                let d = v["detail"].as_str().unwrap();
                assert!(
                    d.contains("expected an object") && d.contains("found an array"),
                    "{path} {ptr}: {d}"
                );
                assert!(!names_a_rust_type(d), "{d}");
            }
        }
    }
    // every operation with a JSON body is in the cases, and every object
    // schema reachable from a request body was put in an array's place
    for (path, item) in spec["paths"].as_object().unwrap() {
        if item["post"]["requestBody"]["content"]["application/json"].is_object() {
            assert!(
                posted_paths.contains(path.as_str()),
                "POST {path} not walked"
            );
        }
    }
    let missed: Vec<_> = wanted.difference(&covered).collect();
    assert!(missed.is_empty(), "object schemas never tried: {missed:?}");
    println!(
        "{tried} arrays in place of objects, {} object schemas: {covered:?}",
        covered.len()
    );
}

/// One mistake: what is sent, and what the problem must say.
struct Case {
    what: &'static str,
    path: &'static str,
    ct: &'static str,
    body: Vec<u8>,
    status: u16,
    kind: Kind,
    pointer: Option<&'static str>,
    detail: &'static str,
    field_detail: Option<&'static str>,
}

fn edit(base: Value, f: impl FnOnce(&mut Value)) -> Vec<u8> {
    let mut v = base;
    f(&mut v);
    serde_json::to_vec(&v).unwrap()
}

fn locate_with(f: impl FnOnce(&mut Value)) -> Vec<u8> {
    edit(json!({"scan": small_scan()}), f)
}

fn cbor_with(f: impl FnOnce(&mut Value)) -> Vec<u8> {
    let mut v = json!({"scan": small_scan()});
    f(&mut v);
    to_cbor(&v)
}

fn mistakes() -> Vec<Case> {
    let j = "application/json";
    let c = "application/cbor";
    let case = |what, path, ct, body, status, kind, pointer, detail, field_detail| Case {
        what,
        path,
        ct,
        body,
        status,
        kind,
        pointer,
        detail,
        field_detail,
    };
    vec![
        case(
            "unknown reference: a capture at a bay that does not exist",
            "/v1/captures?bay=no-such-bay",
            j,
            serde_json::to_vec(&small_scan()).unwrap(),
            404,
            Kind::NotFound,
            Some("/bay"),
            "no bay \"no-such-bay\"",
            None,
        ),
        case(
            "malformed: cut short",
            "/v1/locate",
            j,
            br#"{"scan": {"sensor": "#.to_vec(),
            400,
            Kind::InvalidJson,
            None,
            "malformed JSON: EOF while parsing a value",
            None,
        ),
        case(
            "malformed: not JSON",
            "/v1/locate",
            j,
            b"hello".to_vec(),
            400,
            Kind::InvalidJson,
            None,
            "malformed JSON: expected value at line 1 column 1",
            None,
        ),
        case(
            "malformed: NaN literal",
            "/v1/locate",
            j,
            br#"{"tolerance_mm": NaN}"#.to_vec(),
            400,
            Kind::InvalidJson,
            None,
            "malformed JSON: expected value",
            None,
        ),
        case(
            "malformed: trailing characters",
            "/v1/locate",
            j,
            br#"{"capture_id": "c"} x"#.to_vec(),
            400,
            Kind::InvalidJson,
            None,
            "malformed JSON: trailing characters",
            None,
        ),
        case(
            "wrong type: a string for a number",
            "/v1/locate",
            j,
            locate_with(|v| v["scan"]["layers"][0]["z_mm"] = json!("high")),
            400,
            Kind::InvalidBody,
            Some("/scan/layers/0/z_mm"),
            "expected a number (mm), found the string \"high\"",
            None,
        ),
        case(
            "wrong type: null for a number",
            "/v1/locate",
            j,
            locate_with(|v| v["scan"]["sensor"]["yaw_deg"] = Value::Null),
            400,
            Kind::InvalidBody,
            Some("/scan/sensor/yaw_deg"),
            "expected a number (degrees), found null",
            None,
        ),
        case(
            "wrong type: an array for an object",
            "/v1/locate",
            j,
            locate_with(|v| v["scan"]["sensor"] = json!([302, 355, 90])),
            400,
            Kind::InvalidBody,
            Some("/scan/sensor"),
            "expected an object with x_mm, y_mm, yaw_deg",
            None,
        ),
        case(
            "wrong type: an array for x, y, z",
            "/v1/jobs",
            j,
            edit(full_job(), |v| v["truth_mm"] = json!([305, 0, 170])),
            400,
            Kind::InvalidBody,
            Some("/truth_mm"),
            "expected an object with x, y, z, found an array",
            None,
        ),
        case(
            "wrong type: an object for an array",
            "/v1/locate",
            j,
            locate_with(|v| v["scan"]["layers"] = json!({})),
            400,
            Kind::InvalidBody,
            Some("/scan/layers"),
            "expected an array, found an object",
            None,
        ),
        case(
            "wrong type: a boolean for a string",
            "/v1/locate",
            j,
            br#"{"capture_id": true}"#.to_vec(),
            400,
            Kind::InvalidBody,
            Some("/capture_id"),
            "expected a string, found true",
            None,
        ),
        case(
            "missing field",
            "/v1/locate",
            j,
            locate_with(|v| {
                v["scan"]["sensor"]
                    .as_object_mut()
                    .unwrap()
                    .remove("yaw_deg");
            }),
            400,
            Kind::InvalidBody,
            Some("/scan/sensor/yaw_deg"),
            "`yaw_deg` is required",
            Some("required field missing"),
        ),
        case(
            "missing field in an array element",
            "/v1/jobs",
            j,
            edit(full_job(), |v| {
                v["positions"][0].as_object_mut().unwrap().remove("label");
            }),
            400,
            Kind::InvalidBody,
            Some("/positions/0/label"),
            "`label` is required",
            Some("required field missing"),
        ),
        case(
            "unknown field",
            "/v1/locate",
            j,
            locate_with(|v| v["tolerence_mm"] = json!(5.0)),
            400,
            Kind::InvalidBody,
            Some("/tolerence_mm"),
            "`tolerence_mm` is not a field here; the fields are scan, capture_id, method",
            Some("unknown field"),
        ),
        case(
            "unknown field, nested",
            "/v1/locate",
            j,
            locate_with(|v| v["scan"]["sensor"]["yaw"] = json!(1)),
            400,
            Kind::InvalidBody,
            Some("/scan/sensor/yaw"),
            "`yaw` is not a field here",
            Some("unknown field"),
        ),
        case(
            "duplicate field",
            "/v1/locate",
            j,
            br#"{"capture_id": "a", "capture_id": "b"}"#.to_vec(),
            400,
            Kind::InvalidBody,
            Some("/capture_id"),
            "`capture_id` is given more than once",
            None,
        ),
        case(
            "unknown enum value",
            "/v1/locate",
            j,
            locate_with(|v| v["method"] = json!("magic")),
            400,
            Kind::InvalidBody,
            Some("/method"),
            "expected one of \"fit\", \"paper\", found \"magic\"",
            None,
        ),
        case(
            "out of range: an integer too large",
            "/v1/locate",
            j,
            locate_with(|v| v["scan"]["layers"][0]["quality"][1] = json!(70000)),
            400,
            Kind::InvalidBody,
            Some("/scan/layers/0/quality/1"),
            "out of range: expected an integer from 0 to 65535, found the number 70000",
            None,
        ),
        case(
            "out of range: a negative count",
            "/v1/locate",
            j,
            locate_with(|v| v["paper"] = json!({"rotation": -1})),
            400,
            Kind::InvalidBody,
            Some("/paper/rotation"),
            "found the number -1",
            None,
        ),
        case(
            "out of range: a number too large to represent",
            "/v1/locate",
            j,
            br#"{"tolerance_mm": 1e999}"#.to_vec(),
            400,
            Kind::InvalidBody,
            Some("/tolerance_mm"),
            "out of range: the number is too large to be represented",
            None,
        ),
        case(
            "wrong length",
            "/v1/locate",
            j,
            locate_with(|v| v["port"] = json!({"window_deg": [1.0, 2.0, 3.0]})),
            400,
            Kind::InvalidBody,
            Some("/port/window_deg"),
            "expected an array of 2 values, found 3 values",
            None,
        ),
        case(
            "out of range value (validation)",
            "/v1/locate",
            j,
            locate_with(|v| v["scan"]["layers"][0]["angle_deg"][2] = json!(361.0)),
            422,
            Kind::ValidationFailed,
            Some("/scan/layers/0/angle_deg/2"),
            "must be a finite angle in [0, 360] degrees",
            None,
        ),
        case(
            "inconsistent values (validation)",
            "/v1/locate",
            j,
            locate_with(|v| v["scan"]["layers"][0]["distance_mm"] = json!([1.0])),
            422,
            Kind::ValidationFailed,
            Some("/scan/layers/0/distance_mm"),
            "holds 1 values but angle_deg holds 3",
            None,
        ),
        case(
            "CBOR: malformed",
            "/v1/locate",
            c,
            vec![0xa1, 0x64, b's'],
            400,
            Kind::InvalidCbor,
            None,
            "malformed CBOR: end of input",
            None,
        ),
        case(
            "CBOR: an array for an object",
            "/v1/locate",
            c,
            cbor_with(|v| v["scan"]["sensor"] = json!([302, 355, 90])),
            400,
            Kind::InvalidBody,
            Some("/scan/sensor"),
            "expected an object with x_mm, y_mm, yaw_deg",
            None,
        ),
        case(
            "CBOR: missing field",
            "/v1/locate",
            c,
            cbor_with(|v| {
                v["scan"]["sensor"]
                    .as_object_mut()
                    .unwrap()
                    .remove("yaw_deg");
            }),
            400,
            Kind::InvalidBody,
            Some("/scan/sensor/yaw_deg"),
            "`yaw_deg` is required",
            Some("required field missing"),
        ),
        case(
            "CBOR: a string for a number",
            "/v1/locate",
            c,
            cbor_with(|v| v["scan"]["layers"][0]["angle_deg"][1] = json!("north")),
            400,
            Kind::InvalidBody,
            Some("/scan/layers/0/angle_deg/1"),
            "expected a number (degrees), found the string \"north\"",
            None,
        ),
        case(
            "CBOR: a string for an integer",
            "/v1/locate",
            c,
            cbor_with(|v| v["scan"]["layers"][0]["quality"][0] = json!("high")),
            400,
            Kind::InvalidBody,
            Some("/scan/layers/0/quality/0"),
            "expected an integer from 0 to 65535, found a string",
            None,
        ),
    ]
}

#[tokio::test]
async fn a_table_of_mistakes_gets_problems_in_the_clients_words() {
    let app = spawn_app().await;
    let table = mistakes();
    let kinds: BTreeSet<&str> = table
        .iter()
        .map(|c| c.what.split(':').next().unwrap())
        .collect();
    assert!(table.len() >= 12 && kinds.len() >= 8, "{kinds:?}");
    let spec = spec();
    for c in table {
        let (s, v) = post(&app, c.path, c.ct, c.body).await;
        let what = c.what;
        assert_eq!(s, c.status, "{what}: {v}");
        // and the spec documents that status for the operation
        let op = c.path.split('?').next().unwrap();
        let responses = &spec["paths"][op]["post"]["responses"];
        assert!(
            responses.get(c.status.to_string()).is_some(),
            "{what}: POST {op} does not document {}",
            c.status
        );
        assert_eq!(
            v["type"],
            format!("/problems/{}", c.kind.slug()),
            "{what}: {v}"
        );
        assert_eq!(v["title"], c.kind.title(), "{what}: {v}");
        if let Some(p) = c.pointer {
            assert_eq!(v["pointer"], p, "{what}: {v}");
            assert_eq!(v["errors"][0]["pointer"], p, "{what}: {v}");
        }
        let detail = v["detail"].as_str().unwrap();
        assert!(
            detail.contains(c.detail),
            "{what}: {detail:?} lacks {:?}",
            c.detail
        );
        if let Some(fd) = c.field_detail {
            assert_eq!(v["errors"][0]["detail"], fd, "{what}: {v}");
        }
        // the words a client reads (not the random `instance` id, which can
        // hold "f32" or "u16" by chance)
        let mut words = details(&v);
        words.push(v["title"].as_str().unwrap_or("").to_string());
        for w in words {
            assert!(!names_a_rust_type(&w), "{what}: {w:?} in {v}");
        }
    }
    // malformed JSON and a wrong field have different titles
    assert_ne!(Kind::InvalidJson.title(), Kind::InvalidBody.title());
}

/// Every problem detail of a response, with its field errors'.
fn details(v: &Value) -> Vec<String> {
    let mut out = vec![v["detail"].as_str().unwrap_or("").to_string()];
    for e in v["errors"].as_array().into_iter().flatten() {
        out.push(e["detail"].as_str().unwrap_or("").to_string());
    }
    out
}

fn corpus(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/corpus")
        .join(target);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect()
}

#[tokio::test]
async fn no_problem_detail_names_a_rust_type_across_the_fuzz_seeds() {
    let app = spawn_app().await;
    let cap = create_capture(&app).await;
    let mut problems = 0;
    let mut check = |name: &str, s: u16, v: &Value| {
        assert!(s < 500, "{name}: {s} {v}");
        if s >= 400 {
            problems += 1;
            for d in details(v) {
                assert!(!names_a_rust_type(&d), "{name}: {d:?}");
            }
        }
    };
    let seeds = corpus("decode_locate");
    assert!(seeds.len() >= 10);
    for (name, body) in &seeds {
        let (s, v) = post(&app, "/v1/locate", "application/json", body.clone()).await;
        check(name, s, &v);
        // the same document as CBOR, where it is JSON at all
        if let Ok(doc) = serde_json::from_slice::<Value>(body) {
            let (s, v) = post(&app, "/v1/locate", "application/cbor", to_cbor(&doc)).await;
            check(name, s, &v);
            // and every object of it as an array
            let mut sites = BTreeMap::new();
            let spec = spec();
            object_sites(
                &spec,
                body_schema(&spec, "/v1/locate", "application/json"),
                &doc,
                "",
                &mut sites,
            );
            for ptr in sites.keys() {
                let bad = serde_json::to_vec(&array_in_place(&doc, ptr)).unwrap();
                let (s, v) = post(&app, "/v1/locate", "application/json", bad).await;
                assert_eq!(s, 400, "{name} {ptr}: {v}");
                check(name, s, &v);
            }
        }
    }
    for (name, body) in corpus("parse_csv") {
        let (path, ct) = if name.ends_with(".csv") {
            (
                "/v1/captures?x_mm=302&y_mm=305&yaw_deg=90".to_string(),
                "text/csv",
            )
        } else if name.ends_with(".json") {
            (
                format!("/v1/captures/{cap}/layers?z_mm=150"),
                "application/json",
            )
        } else {
            (format!("/v1/captures/{cap}/layers?z_mm=150"), "text/plain")
        };
        let (s, v) = post(&app, &path, ct, body).await;
        check(&name, s, &v);
    }
    for c in mistakes() {
        let (s, v) = post(&app, c.path, c.ct, c.body).await;
        check(c.what, s, &v);
    }
    assert!(problems >= 30, "{problems} problems seen");
}

#[tokio::test]
async fn a_bare_laserscan_appends_like_its_rosbridge_message() {
    let app = spawn_app().await;
    let ids = [create_capture(&app).await, create_capture(&app).await];
    let fixture =
        std::fs::read_to_string(fixtures_dir().join("formats/rosbridge_laserscan.json")).unwrap();
    // Python's bare non-finite tokens as the strings bridges also send
    let quoted =
        portloc::formats::rosbridge::quote_bare_non_finite(fixture.as_bytes()).into_owned();
    let bare: Vec<String> = serde_json::Deserializer::from_slice(&quoted)
        .into_iter::<Value>()
        .map(|m| m.unwrap()["msg"].to_string())
        .collect();
    assert_eq!(bare.len(), 2);
    let (s1, v1) = post(
        &app,
        &format!("/v1/captures/{}/layers?z_mm=146", ids[0]),
        "application/json",
        fixture.into_bytes(),
    )
    .await;
    let (s2, v2) = post(
        &app,
        &format!("/v1/captures/{}/layers?z_mm=146", ids[1]),
        "application/json",
        bare.join("\n").into_bytes(),
    )
    .await;
    assert_eq!((s1, s2), (200, 200), "{v1} {v2}");
    assert_eq!(v1["layers"], 3);
    assert_eq!(v1["layers"], v2["layers"]);
    assert_eq!(v1["samples"], v2["samples"]);
    // the stored scans are the same
    let get = |id: String| {
        let c = app
            .client
            .get(app.url(&format!("/v1/captures/{id}")))
            .send();
        async move { c.await.unwrap().json::<Value>().await.unwrap() }
    };
    let (a, b) = (get(ids[0].clone()).await, get(ids[1].clone()).await);
    assert_eq!(a["scan"], b["scan"]);
    assert!(a["scan"].is_object(), "{a}");
    // a bad bare message names its field without the envelope's prefix
    let (s, v) = post(
        &app,
        &format!("/v1/captures/{}/layers?z_mm=146", ids[1]),
        "application/json",
        serde_json::to_vec(&json!({"angle_min": 0.0, "angle_increment": 0.01,
            "range_min": 0.1, "range_max": 12.0, "ranges": [0.3, "far"]}))
        .unwrap(),
    )
    .await;
    assert_eq!(s, 400, "{v}");
    assert_eq!(v["type"], "/problems/invalid-capture");
    assert_eq!(v["column"], "ranges[1]", "{v}");
    // the spec says so
    let spec = spec();
    let schema = body_schema(&spec, "/v1/captures/{id}/layers", "application/json");
    let refs: Vec<&str> = schema["oneOf"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|b| b["$ref"].as_str())
        .collect();
    assert!(
        refs.iter().any(|r| r.ends_with("/LaserScanDto")),
        "{schema}"
    );
    assert!(
        refs.iter().any(|r| r.ends_with("/RosbridgeMessageDto")),
        "{schema}"
    );
}
