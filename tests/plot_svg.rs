//! The operator's SVG plots on simulated scenes: well-formed, self-contained,
//! and showing what the response says.

use portloc::api::dto::{LocateResponse, MethodDto};
use portloc::engine::Scan;
use portloc::jobs::{build_result, PositionError};
use portloc::plot::{job_svg, result_svg, PlotOptions};
use portloc::simulate::{request, SceneOptions, TruthDto};
use serde_json::{json, Value};
use std::path::PathBuf;
use std::sync::OnceLock;

struct Fixture {
    scan: Scan,
    truth: TruthDto,
    fit: LocateResponse,
    paper: LocateResponse,
}

fn scene(position: &str, seed: u64) -> (Scan, TruthDto, portloc::api::dto::LocateRequest) {
    let (req, truth) = request(
        &SceneOptions {
            position: position.into(),
            ..Default::default()
        },
        seed,
    )
    .unwrap();
    let scan: Scan = req.scan.clone().unwrap().into_scan(None, "/scan").unwrap();
    (scan, truth, req)
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let (scan, truth, req) = scene("front", 0);
        let fit = portloc::api::locate(&scan, &req.options(), Default::default()).unwrap();
        let mut opts = req.options();
        opts.method = Some(MethodDto::Paper);
        let paper = portloc::api::locate(&scan, &opts, Default::default()).unwrap();
        Fixture {
            scan,
            truth,
            fit,
            paper,
        }
    })
}

fn plots_dir() -> PathBuf {
    // CARGO_TARGET_TMPDIR is <target>/tmp: the plots go to <target>/plots
    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let dir = tmp.parent().map_or(tmp.clone(), |p| p.join("plots"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn parse(svg: &str) -> roxmltree::Document<'_> {
    let doc = roxmltree::Document::parse(svg).unwrap_or_else(|e| panic!("not XML: {e}"));
    let root = doc.root_element();
    assert_eq!(root.tag_name().name(), "svg");
    assert_eq!(root.attribute("width"), Some("800"));
    let vb: Vec<f64> = root
        .attribute("viewBox")
        .expect("viewBox")
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(vb.len(), 4);
    assert_eq!(&vb[..3], &[0.0, 0.0, 800.0]);
    assert!(vb[3] > 200.0);
    assert_eq!(
        root.attribute("height").map(|h| h.parse::<f64>().unwrap()),
        Some(vb[3])
    );
    assert_eq!(root.attribute("font-family"), Some("sans-serif"));
    doc
}

/// Self-contained, finite, readable.
fn check_style(svg: &str, doc: &roxmltree::Document) {
    assert!(!svg.contains("NaN"), "NaN in the SVG");
    for token in svg.split(|c: char| !c.is_ascii_alphanumeric()) {
        let t = token.to_ascii_lowercase();
        assert!(
            t != "inf" && t != "infinity" && t != "nan",
            "{token} in the SVG"
        );
    }
    let urls: Vec<_> = svg.match_indices("http").collect();
    assert_eq!(urls.len(), 1, "only the SVG namespace may be a URL");
    assert!(svg.contains("xmlns=\"http://www.w3.org/2000/svg\""));
    for bad in [
        "<script",
        "<image",
        "<foreignObject",
        "@import",
        "@font-face",
        "href",
    ] {
        assert!(!svg.contains(bad), "{bad} in the SVG");
    }
    for n in doc.descendants().filter(|n| n.is_element()) {
        if let Some(fs) = n.attribute("font-size") {
            let v: f64 = fs.trim_end_matches("px").parse().unwrap();
            assert!(v >= 12.0, "font-size {v} < 12");
        }
        if let Some(ff) = n.attribute("font-family") {
            assert_eq!(ff, "sans-serif");
        }
    }
}

fn by_class<'a, 'i>(doc: &'a roxmltree::Document<'i>, class: &str) -> Vec<roxmltree::Node<'a, 'i>> {
    doc.descendants()
        .filter(|n| {
            n.attribute("class")
                .is_some_and(|c| c.split_whitespace().any(|x| x == class))
        })
        .collect()
}

fn attr_f64(n: &roxmltree::Node, name: &str) -> f64 {
    n.attribute(name)
        .unwrap_or_else(|| panic!("no {name}"))
        .parse()
        .unwrap()
}

/// `{:.N}` without a "-0.00".
fn fmt(x: f64, d: usize) -> String {
    let s = format!("{x:.d$}");
    if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') {
        s[1..].to_string()
    } else {
        s
    }
}

fn all_text(doc: &roxmltree::Document) -> String {
    doc.descendants()
        .filter_map(|n| n.text())
        .collect::<Vec<_>>()
        .join("\n")
}

fn check_result(svg: &str, resp: &LocateResponse, created_at: &str) {
    let doc = parse(svg);
    check_style(svg, &doc);

    // the fitted circle, at the wall panel's scale
    let panel = doc
        .descendants()
        .find(|n| n.attribute("id") == Some("wall-panel"))
        .expect("wall panel");
    let k = attr_f64(&panel, "data-px-per-mm");
    assert!(k > 1.0, "scale {k} px/mm");
    let circle = doc
        .descendants()
        .find(|n| n.attribute("id") == Some("fit-circle"))
        .expect("fit-circle");
    assert_eq!(circle.tag_name().name(), "circle");
    assert!(circle.attribute("class").unwrap().contains("fit-circle"));
    let r = attr_f64(&circle, "r");
    assert!(
        (r - resp.radius_mm * k).abs() < 0.01,
        "r {r} px vs {} mm × {k}",
        resp.radius_mm
    );

    // one edge point per edge point of the response, in order
    let edges = by_class(&doc, "edge-point");
    assert_eq!(edges.len(), resp.edge_points.len());
    assert!(!edges.is_empty());
    for (n, e) in edges.iter().zip(&resp.edge_points) {
        for (name, v) in [
            ("data-x-mm", e.x_mm),
            ("data-y-mm", e.y_mm),
            ("data-z-mm", e.z_mm),
        ] {
            let a = n.attribute(name).unwrap();
            assert_eq!(
                a.split('.').nth(1).map(str::len),
                Some(3),
                "{name}={a}: 3 decimals"
            );
            assert!(
                (a.parse::<f64>().unwrap() - v).abs() <= 0.0005 + 1e-9,
                "{name}={a} vs {v}"
            );
        }
        assert_eq!(
            n.attribute("data-used"),
            Some(if e.used { "true" } else { "false" })
        );
    }

    // the uncertainty ellipse
    assert_eq!(by_class(&doc, "uncertainty").len(), 1);

    // the caption
    let text = all_text(&doc);
    let c = resp.center_mm;
    for needle in [
        format!(
            "x = {} mm, y = {} mm, z = {} mm",
            fmt(c.x, 2),
            fmt(c.y, 2),
            fmt(c.z, 2)
        ),
        format!("Radius: {} mm", fmt(resp.radius_mm, 2)),
        format!(
            "Uncertainty (1σ, worst in-plane axis): {} mm",
            fmt(resp.uncertainty_mm, 2)
        ),
        format!("Confidence: {} %", fmt(resp.confidence * 100.0, 2)),
        format!("tolerance of {} mm", fmt(resp.tolerance_mm, 2)),
        format!(
            "Method: {}",
            match resp.method {
                MethodDto::Fit => "fit",
                MethodDto::Paper => "paper",
            }
        ),
        format!("Time: {created_at}"),
        "Layer shown in the top view".to_string(),
        "wall fit".to_string(),
        "yaw correction".to_string(),
    ] {
        assert!(text.contains(&needle), "caption lacks {needle:?}");
    }
}

#[test]
fn fit_result_plot() {
    let f = fixture();
    let created = "2025-01-02T03:04:05Z";
    let svg = result_svg(
        &f.scan,
        &f.fit,
        &PlotOptions {
            created_at: Some(created.into()),
            ..Default::default()
        },
    );
    std::fs::write(plots_dir().join("result.svg"), &svg).unwrap();
    check_result(&svg, &f.fit, created);
    let doc = parse(&svg);
    // the fit method has no target sections
    assert!(by_class(&doc, "target-section").is_empty());
    // the samples are classified: wall and behind the port are both seen
    let count = |c: &str| -> usize {
        by_class(&doc, c)[0]
            .attribute("data-count")
            .unwrap()
            .parse()
            .unwrap()
    };
    assert!(count("samples-wall") > 500, "{}", count("samples-wall"));
    assert!(count("samples-behind") > 50, "{}", count("samples-behind"));
    assert!(count("samples-wall") > 5 * count("samples-outlier"));
    // the default layer is the one nearest the centre's z
    let top = doc
        .descendants()
        .find(|n| n.attribute("id") == Some("top-panel"))
        .unwrap();
    let heights = portloc::engine::scan::group_by_height(&f.scan.rotations);
    let li: usize = top.attribute("data-layer-index").unwrap().parse().unwrap();
    let best = heights
        .iter()
        .map(|h| (h.0 - f.fit.center_mm.z).abs())
        .fold(f64::INFINITY, f64::min);
    assert!(((heights[li].0 - f.fit.center_mm.z).abs() - best).abs() < 1e-9);
    assert!(f.truth.port);
}

#[test]
fn paper_result_plot_shows_the_target_sections() {
    let f = fixture();
    let svg = result_svg(
        &f.scan,
        &f.paper,
        &PlotOptions {
            created_at: Some("yesterday".into()),
            title: Some("Paper method & <friends>".into()),
            layer: Some(0),
        },
    );
    std::fs::write(plots_dir().join("result-paper.svg"), &svg).unwrap();
    check_result(&svg, &f.paper, "yesterday");
    let doc = parse(&svg);
    let secs = by_class(&doc, "target-section");
    assert_eq!(secs.len(), 2);
    let p = f.paper.diagnostics.paper.as_ref().unwrap();
    let zs: Vec<f64> = secs.iter().map(|n| attr_f64(n, "data-z-mm")).collect();
    assert!((zs[0] - p.bottom.z_mm).abs() < 5e-4 && (zs[1] - p.top.z_mm).abs() < 5e-4);
    let text = all_text(&doc);
    assert!(text.contains("bottom target section") && text.contains("top target section"));
    assert!(text.contains("Paper method & <friends>"));
    assert!(text.contains("index 0 of"));
}

fn job_fixture(with_truth: bool) -> Value {
    let f = fixture();
    let (scan2, _, req2) = scene("y-50", 0);
    let second = portloc::api::locate(&scan2, &req2.options(), Default::default()).unwrap();
    let truth = f.truth.center_mm.unwrap();
    let mut request = json!({
        "positions": [{"label": "front"}, {"label": "y-50"}, {"label": "behind <the> tank"}],
    });
    if with_truth {
        request["truth_mm"] = json!({"x": truth.x, "y": truth.y, "z": truth.z});
    }
    let outcomes = vec![
        Ok(serde_json::to_value(&f.fit).unwrap()),
        Ok(serde_json::to_value(&second).unwrap()),
        Err(PositionError::NotFound(
            json!({"title": "port not found", "status": 422}),
        )),
    ];
    let mut job = build_result(&request, &outcomes);
    if with_truth {
        job["truth_mm"] = request["truth_mm"].clone();
    }
    job
}

#[test]
fn job_plot_with_truth() {
    let job = job_fixture(true);
    let svg = job_svg(&job);
    std::fs::write(plots_dir().join("job.svg"), &svg).unwrap();
    let doc = parse(&svg);
    check_style(&svg, &doc);
    assert_eq!(by_class(&doc, "fused").len(), 1);
    assert_eq!(by_class(&doc, "truth").len(), 1);
    assert_eq!(by_class(&doc, "position").len(), 2);
    let text = all_text(&doc);
    assert!(text.contains("not found"));
    assert!(text.contains("behind <the> tank"));
    for p in job["metrics"]["per_position"].as_array().unwrap() {
        for key in ["error_mm", "error_3d_mm"] {
            let v = fmt(p[key].as_f64().unwrap(), 2);
            assert!(text.contains(&v), "table lacks {key} {v}");
        }
    }
    assert!(text.contains(&format!(
        "MAE {} mm",
        fmt(job["metrics"]["mae_mm"].as_f64().unwrap(), 2)
    )));
}

#[test]
fn job_plot_without_truth_and_with_one_position() {
    let job = job_fixture(false);
    let svg = job_svg(&job);
    let doc = parse(&svg);
    check_style(&svg, &doc);
    assert_eq!(by_class(&doc, "fused").len(), 1);
    assert!(by_class(&doc, "truth").is_empty());

    let f = fixture();
    let one = build_result(
        &json!({"positions": [{"label": "only"}]}),
        &[Ok(serde_json::to_value(&f.fit).unwrap())],
    );
    let svg = job_svg(&one);
    let doc = parse(&svg);
    check_style(&svg, &doc);
    assert_eq!(by_class(&doc, "position").len(), 1);
    assert_eq!(by_class(&doc, "fused").len(), 1);

    let none = build_result(
        &json!({"positions": [{"label": "x"}]}),
        &[Err(PositionError::Invalid(
            json!({"title": "unknown capture"}),
        ))],
    );
    let svg = job_svg(&none);
    let doc = parse(&svg);
    check_style(&svg, &doc);
    assert!(all_text(&doc).contains("failed"));
    assert!(by_class(&doc, "fused").is_empty());
}
