//! The README's route table against the OpenAPI document and the live
//! router, so that it cannot drift: every operation of the spec has its
//! row, every row is an operation or one of the few routes outside the
//! spec (the console, Swagger UI), and those answer.

mod common;

use common::*;
use serde_json::Value;
use std::collections::BTreeSet;
use utoipa::OpenApi;

/// Routes the router serves that the OpenAPI document does not describe.
const OUTSIDE_THE_SPEC: [(&str, &str); 5] = [
    ("GET", "/"),
    ("GET", "/console/app.js"),
    ("GET", "/console/style.css"),
    ("GET", "/docs"),
    ("GET", "/docs/openapi.json"),
];

fn readme() -> String {
    std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md"))
        .unwrap()
}

/// The rows of the table under "## Routes": (METHOD, path, text).
fn route_rows(readme: &str) -> Vec<(String, String, String)> {
    let section = readme
        .split("\n## Routes")
        .nth(1)
        .expect("a \"## Routes\" section in the README");
    let section = section.split("\n## ").next().unwrap();
    let mut rows = Vec::new();
    for line in section.lines().filter(|l| l.starts_with('|')) {
        let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
        if cells.len() < 3 || cells[0] == "method" || cells[0].starts_with("---") {
            continue;
        }
        for method in cells[0].split(',').map(str::trim) {
            rows.push((
                method.to_string(),
                cells[1].trim_matches('`').to_string(),
                cells[2].to_string(),
            ));
        }
    }
    rows
}

#[test]
fn the_route_table_lists_every_operation_of_the_spec_and_no_other() {
    let spec: Value = serde_json::to_value(portloc::http::openapi::ApiDoc::openapi()).unwrap();
    let mut in_spec = BTreeSet::new();
    for (path, item) in spec["paths"].as_object().unwrap() {
        for m in ["get", "post", "put", "patch", "delete"] {
            if item.get(m).is_some() {
                in_spec.insert((m.to_ascii_uppercase(), path.clone()));
            }
        }
    }
    let readme = readme();
    let rows = route_rows(&readme);
    let mut listed = BTreeSet::new();
    for (m, p, text) in &rows {
        assert!(
            listed.insert((m.clone(), p.clone())),
            "{m} {p} is listed twice"
        );
        assert!(!text.is_empty(), "{m} {p}: no description");
    }
    let outside: BTreeSet<(String, String)> = OUTSIDE_THE_SPEC
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    let missing: Vec<_> = in_spec.difference(&listed).collect();
    assert!(
        missing.is_empty(),
        "operations missing from the README: {missing:?}"
    );
    let extra: Vec<_> = listed
        .difference(&in_spec)
        .filter(|r| !outside.contains(*r))
        .collect();
    assert!(extra.is_empty(), "README rows that are no route: {extra:?}");
    let unlisted: Vec<_> = outside.difference(&listed).collect();
    assert!(
        unlisted.is_empty(),
        "routes outside the spec missing: {unlisted:?}"
    );
}

/// A client that shows redirects instead of following them, as curl does.
fn no_redirects() -> reqwest::Client {
    reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap()
}

#[tokio::test]
async fn the_routes_outside_the_spec_answer() {
    let app = spawn_app().await;
    let client = no_redirects();
    for (_, path) in OUTSIDE_THE_SPEC {
        let r = client.get(app.url(path)).send().await.unwrap();
        assert!(
            r.status().is_success() || r.status().is_redirection(),
            "GET {path}: {}",
            r.status()
        );
    }
}

#[tokio::test]
async fn get_docs_redirects_with_a_body_that_names_the_new_location() {
    let app = spawn_app().await;
    let client = no_redirects();
    let r = client.get(app.url("/docs")).send().await.unwrap();
    assert!(r.status().is_redirection(), "{}", r.status());
    let location = r.headers()["location"].to_str().unwrap().to_string();
    assert_eq!(location, "/docs/");
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain"));
    let body = r.text().await.unwrap();
    assert!(body.contains("/docs/"), "{body:?}");
    // and the UI is there
    let r = client.get(app.url("/docs/")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        r.text().await.unwrap().contains("swagger"),
        "the Swagger UI page"
    );
}
