//! Server-side SVG plots for the operator: a located port (`result_svg`)
//! and a multi-position job (`job_svg`).
//!
//! Pure: no IO, no async, no axum. Hand-written SVG, 800 px wide and
//! viewBox-based so it scales, generic `sans-serif` text of at least 12 px,
//! nothing external (no fonts, images, scripts or links). Every number
//! written is finite and every text is XML-escaped; degenerate inputs (no
//! edge points, a zero or non-finite covariance, a non-finite centre, a
//! single position) give a plot that says what is missing, never a panic.
//!
//! Elements a client (or a test) can find by class: `fit-circle` (also
//! `id="fit-circle"`, with `data-radius-mm`), `edge-point` (with
//! `data-x-mm`, `data-y-mm`, `data-z-mm`, 3 decimals, and `data-used`),
//! `uncertainty`, `target-section`, `wall-trace`, `sensor`, `fused`,
//! `truth`. Each panel group carries `data-px-per-mm`, its scale.

mod calibration;
mod job;
mod result;
mod svg;

pub use calibration::calibration_svg;
pub use job::job_svg;
pub use result::result_svg;

/// What `result_svg` shows besides the result itself.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PlotOptions {
    /// The layer of the top view: an index into the distinct scan heights,
    /// lowest first (clamped to the last). Default: the layer nearest the
    /// centre's z.
    pub layer: Option<usize>,
    /// When the result was made, shown as given (e.g. RFC 3339).
    pub created_at: Option<String>,
    /// The plot's title. Default: "Filling port located".
    pub title: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::dto::*;
    use crate::engine::{AngleDirection, Rotation, Scan, SensorPose};
    use serde_json::json;

    /// A flat wall at y = 0 seen from (0, 300) with a port of radius 20 at
    /// x = 0, z = 170 and a surface 60 mm behind it.
    fn scan() -> Scan {
        let mut rotations = Vec::new();
        for layer in 0..15 {
            let z = 150.0 + 3.0 * layer as f64;
            let mut a = Vec::new();
            let mut d = Vec::new();
            for k in 0..360 {
                let ang = k as f64 + 0.3;
                // cw, yaw 90: bearing 90 - ang; the wall's foot at ang = 180
                let phi = (90.0 - ang).to_radians();
                let (ux, uy) = (phi.cos(), phi.sin());
                a.push(ang);
                if uy >= -1e-6 {
                    d.push(0.0);
                    continue;
                }
                let lam = 300.0 / -uy;
                let x = lam * ux;
                let in_port = x * x + (z - 170.0).powi(2) < 400.0;
                d.push(if in_port { 360.0 / -uy } else { lam });
            }
            rotations.push(Rotation {
                z_mm: z,
                angle_deg: a,
                distance_mm: d,
                quality: None,
            });
        }
        Scan {
            sensor: SensorPose::new(0.0, 300.0, 90.0, AngleDirection::Cw),
            rotations,
        }
    }

    fn response() -> LocateResponse {
        let edge = |x: f64, z: f64, used: bool| EdgePointDto {
            x_mm: x,
            y_mm: 0.0,
            z_mm: z,
            angle_deg: 180.0,
            distance_mm: 300.0,
            sigma_mm: 0.5,
            used,
        };
        LocateResponse {
            center_mm: Point3 {
                x: 0.0,
                y: 0.0,
                z: 170.0,
            },
            radius_mm: 20.0,
            radius_sigma_mm: 0.1,
            normal: Point3 {
                x: 0.0,
                y: 1.0,
                z: 0.0,
            },
            uncertainty_mm: 0.3,
            confidence: 0.999,
            tolerance_mm: 5.0,
            covariance_mm2: [[0.09, 0.0, 0.01], [0.0, 0.04, 0.0], [0.01, 0.0, 0.04]],
            edge_points: vec![
                edge(-20.0, 170.0, true),
                edge(20.0, 170.0, true),
                edge(12.0, 186.0, false),
            ],
            sensor_yaw_deg: 90.0,
            yaw_correction_deg: 0.0,
            method: MethodDto::Fit,
            result_id: None,
            bay: None,
            diagnostics: DiagnosticsDto {
                engine_us: 1,
                decode_us: None,
                layers: 15,
                rotations: 15,
                samples: 15 * 360,
                capture_id: None,
                fit: None,
                paper: None,
            },
        }
    }

    fn parse(svg: &str) -> roxmltree::Document<'_> {
        let doc = roxmltree::Document::parse(svg).unwrap_or_else(|e| panic!("not XML: {e}\n{svg}"));
        let root = doc.root_element();
        assert_eq!(root.tag_name().name(), "svg");
        assert_eq!(root.attribute("width"), Some("800"));
        assert!(root
            .attribute("viewBox")
            .is_some_and(|v| v.starts_with("0 0 800 ")));
        doc
    }

    fn clean(svg: &str) {
        assert!(
            !svg.contains("NaN") && !svg.contains("inf"),
            "non-finite number in the SVG"
        );
        assert_eq!(
            svg.matches("http").count(),
            1,
            "only the SVG namespace may be a URL"
        );
        assert!(!svg.contains("<script") && !svg.contains("<image") && !svg.contains("@import"));
    }

    fn count_class(doc: &roxmltree::Document, class: &str) -> usize {
        doc.descendants()
            .filter(|n| {
                n.attribute("class")
                    .is_some_and(|c| c.split_whitespace().any(|x| x == class))
            })
            .count()
    }

    fn data_count(doc: &roxmltree::Document, class: &str) -> usize {
        doc.descendants()
            .find(|n| n.attribute("class") == Some(class))
            .and_then(|n| n.attribute("data-count"))
            .and_then(|c| c.parse().ok())
            .unwrap()
    }

    #[test]
    fn a_synthetic_port_is_plotted_and_its_samples_classified() {
        let svg = result_svg(&scan(), &response(), &PlotOptions::default());
        clean(&svg);
        let doc = parse(&svg);
        assert!(data_count(&doc, "samples-wall") > 100);
        assert!(data_count(&doc, "samples-behind") > 10);
        assert_eq!(data_count(&doc, "samples-outlier"), 0);
        assert_eq!(count_class(&doc, "edge-point"), 3);
        assert_eq!(count_class(&doc, "rejected"), 1);
        // the default layer is the one nearest z = 170
        assert!(svg.contains("index 7 of 15"), "{svg}");
        assert!(count_class(&doc, "uncertainty") == 1 && count_class(&doc, "wall-trace") == 1);
    }

    #[test]
    fn degenerate_results_do_not_panic() {
        let s = scan();
        let mut r = response();
        r.edge_points.clear();
        r.covariance_mm2 = [[0.0; 3]; 3];
        let svg = result_svg(
            &s,
            &r,
            &PlotOptions {
                layer: Some(99),
                ..Default::default()
            },
        );
        clean(&svg);
        let doc = parse(&svg);
        assert_eq!(count_class(&doc, "edge-point"), 0);
        assert_eq!(count_class(&doc, "uncertainty"), 0);
        assert!(svg.contains("index 14 of 15"));

        let mut r = response();
        r.center_mm = Point3 {
            x: f64::NAN,
            y: 0.0,
            z: f64::INFINITY,
        };
        r.radius_mm = f64::NAN;
        r.normal = Point3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        };
        r.confidence = f64::NAN;
        r.sensor_yaw_deg = f64::NAN;
        r.covariance_mm2 = [[f64::NAN; 3]; 3];
        r.edge_points[0].x_mm = f64::NAN;
        let svg = result_svg(&s, &r, &PlotOptions::default());
        clean(&svg);
        parse(&svg);
        assert!(svg.contains("n/a"));

        // a vertical normal, no rotations at all
        let mut r = response();
        r.normal = Point3 {
            x: 0.0,
            y: 0.0,
            z: 1.0,
        };
        let empty = Scan {
            rotations: vec![],
            ..s.clone()
        };
        let svg = result_svg(&empty, &r, &PlotOptions::default());
        clean(&svg);
        parse(&svg);
    }

    #[test]
    fn text_is_escaped() {
        let opts = PlotOptions {
            title: Some("<b>&\"port\"</b>".into()),
            created_at: Some("2024-01-01T00:00:00Z <now>".into()),
            layer: None,
        };
        let svg = result_svg(&scan(), &response(), &opts);
        let doc = parse(&svg);
        assert!(doc
            .descendants()
            .any(|n| n.text() == Some("<b>&\"port\"</b>")));
        assert!(svg.contains("2024-01-01T00:00:00Z &lt;now&gt;"));
    }

    #[test]
    fn the_paper_method_shows_its_target_sections() {
        let mut r = response();
        r.method = MethodDto::Paper;
        let sec = |z: f64| TargetSectionDto {
            layer_index: 0,
            hole_layer_index: 1,
            z_mm: z,
            angle_deg: 180.0,
            distance_mm: 300.0,
            points_in_hole: 1,
        };
        r.diagnostics.paper = Some(PaperDiagnosticsDto {
            bottom: sec(150.0),
            top: sec(190.0),
            reference_layer_z_mm: 150.0,
            beta_deg: 0.0,
            theta_deg: 0.0,
            window_deg: [152.0, 208.0],
            layers: 15,
        });
        let svg = result_svg(&scan(), &r, &PlotOptions::default());
        let doc = parse(&svg);
        assert_eq!(count_class(&doc, "target-section"), 2);
        assert!(svg.contains("bottom target section") && svg.contains("top target section"));
    }

    #[test]
    fn jobs_degenerate_and_single() {
        for job in [
            json!({}),
            json!({"positions": [], "fused": null, "metrics": null}),
            json!({"positions": [{"label": "a", "status": "failed", "error": {"title": "unknown <capture>"}}], "fused": null, "metrics": null, "truth_mm": {"x": 1, "y": 2, "z": 3}}),
            json!({"positions": [{"label": "only", "status": "succeeded", "result": {"center_mm": {"x": 1, "y": 0, "z": 170}, "normal": {"x": 0, "y": 1, "z": 0}, "uncertainty_mm": 0.0, "confidence": 1.0}}],
                   "fused": {"center_mm": {"x": 1, "y": 0, "z": 170}, "uncertainty_mm": 0.0, "confidence": 1.0}, "metrics": null}),
            json!({"positions": [{"label": 3, "result": {"center_mm": {"x": "bad"}}}, {"status": "not_found"}], "fused": {"center_mm": null}, "metrics": {"per_position": "x"}}),
        ] {
            let svg = job_svg(&job);
            clean(&svg);
            parse(&svg);
        }
        let svg = job_svg(
            &json!({"positions": [{"label": "a", "status": "not_found", "error": {"title": "port not found"}}], "fused": null, "metrics": null}),
        );
        assert!(svg.contains("not found") && svg.contains("port not found"));
    }
}
