//! The final result of a job: its positions, their fusion and, given a true
//! centre, the error figures.

use super::{problem, PositionError};
use crate::engine::metrics::{error_metrics, fuse};
use nalgebra::{Matrix3, Vector3};
use serde_json::{json, Value};

/// Default of the request's `tolerance_mm`.
const DEFAULT_TOLERANCE_MM: f64 = 5.0;

/// A succeeded position with what fusion needs.
struct Located {
    label: String,
    center: [f64; 3],
    cov: Matrix3<f64>,
    normal: [f64; 3],
}

/// The label of position `index` of a request (its index if it has none).
pub(crate) fn position_label(request: &Value, index: usize) -> String {
    match request.pointer(&format!("/positions/{index}/label")) {
        Some(Value::String(s)) => s.clone(),
        Some(v) if !v.is_null() => v.to_string(),
        _ => index.to_string(),
    }
}

/// The result JSON of a job whose positions ended as `outcomes` (in order;
/// fewer than requested when the job was cancelled).
pub fn build_result(request: &Value, outcomes: &[Result<Value, PositionError>]) -> Value {
    let positions: Vec<Value> = outcomes
        .iter()
        .enumerate()
        .map(|(i, o)| {
            let label = position_label(request, i);
            match o {
                Ok(body) => json!({"label": label, "status": "succeeded", "result": body}),
                Err(PositionError::NotFound(p)) => json!({"label": label, "status": "not_found", "error": p}),
                Err(PositionError::Invalid(p)) => json!({"label": label, "status": "failed", "error": p}),
                Err(PositionError::Transient(m)) => {
                    json!({"label": label, "status": "failed", "error": problem("transient", "position failed", m.clone())})
                }
            }
        })
        .collect();

    // The succeeded positions whose body gives a centre, covariance and normal.
    let located: Vec<Located> = outcomes
        .iter()
        .enumerate()
        .filter_map(|(i, o)| match o {
            Ok(body) => Some((i, body)),
            Err(_) => None,
        })
        .filter_map(|(i, body)| {
            let center = xyz(body.get("center_mm")?)?;
            let cov = matrix3(body.get("covariance_mm2")?)?;
            let normal = xyz(body.get("normal")?)?;
            Some(Located {
                label: position_label(request, i),
                center,
                cov,
                normal,
            })
        })
        .collect();

    let normal = mean_normal(located.iter().map(|l| l.normal));
    let tolerance = request
        .get("tolerance_mm")
        .and_then(Value::as_f64)
        .unwrap_or(DEFAULT_TOLERANCE_MM);
    let items: Vec<([f64; 3], Matrix3<f64>)> = located.iter().map(|l| (l.center, l.cov)).collect();
    let fused = normal.and_then(|n| fuse(&items, n, tolerance)).map(|f| {
        json!({
            "center_mm": xyz_json(f.center_mm),
            "uncertainty_mm": f.uncertainty_mm,
            "confidence": f.confidence,
            "positions_used": items.len(),
        })
    });

    let truth = request.get("truth_mm").and_then(xyz);
    let centres: Vec<[f64; 3]> = located.iter().map(|l| l.center).collect();
    let metrics = match (truth, normal) {
        (Some(truth), Some(n)) => error_metrics(&centres, n, truth).map(|m| {
            let per: Vec<Value> = located
                .iter()
                .zip(&m.per_position)
                .map(|(l, (v, d))| json!({"label": l.label, "error_mm": v, "error_3d_mm": d}))
                .collect();
            json!({
                "mae_mm": m.mae_mm,
                "mse_mm2": m.mse_mm2,
                "rmse_mm": m.rmse_mm,
                "rmse_3d_mm": m.rmse_3d_mm,
                "per_position": per,
            })
        }),
        _ => None,
    };

    json!({"positions": positions, "fused": fused, "metrics": metrics})
}

fn xyz(v: &Value) -> Option<[f64; 3]> {
    let c = [
        v.get("x")?.as_f64()?,
        v.get("y")?.as_f64()?,
        v.get("z")?.as_f64()?,
    ];
    c.iter().all(|x| x.is_finite()).then_some(c)
}

fn xyz_json(c: [f64; 3]) -> Value {
    json!({"x": c[0], "y": c[1], "z": c[2]})
}

/// A 3x3 matrix from a row-major array of arrays.
fn matrix3(v: &Value) -> Option<Matrix3<f64>> {
    let rows = v.as_array().filter(|r| r.len() == 3)?;
    let mut m = Matrix3::zeros();
    for (i, row) in rows.iter().enumerate() {
        let row = row.as_array().filter(|r| r.len() == 3)?;
        for (j, x) in row.iter().enumerate() {
            m[(i, j)] = x.as_f64().filter(|x| x.is_finite())?;
        }
    }
    Some(m)
}

/// The mean of unit normals, each turned into the first one's hemisphere.
fn mean_normal(normals: impl Iterator<Item = [f64; 3]>) -> Option<[f64; 3]> {
    let mut first: Option<Vector3<f64>> = None;
    let mut sum = Vector3::zeros();
    for n in normals {
        let n = Vector3::from(n);
        if n.norm() == 0.0 {
            continue;
        }
        let n = n.normalize();
        let reference = *first.get_or_insert(n);
        sum += if n.dot(&reference) < 0.0 { -n } else { n };
    }
    first?;
    let sum = if sum.norm() > 0.0 {
        sum.normalize()
    } else {
        first?
    };
    Some([sum.x, sum.y, sum.z])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(c: [f64; 3], var: f64) -> Value {
        json!({
            "center_mm": {"x": c[0], "y": c[1], "z": c[2]},
            "covariance_mm2": [[var, 0.0, 0.0], [0.0, var, 0.0], [0.0, 0.0, var]],
            "normal": {"x": 0.0, "y": 1.0, "z": 0.0},
        })
    }

    #[test]
    fn fuses_succeeded_positions_and_scores_them_against_the_truth() {
        let request = json!({
            "positions": [{"label": "p1"}, {"label": "p2"}, {"label": "p3"}],
            "truth_mm": {"x": 305.0, "y": 0.0, "z": 170.0},
        });
        let outcomes = vec![
            Ok(body([307.0, 9.0, 171.0], 1.0)),
            Err(PositionError::NotFound(json!({"title": "port not found"}))),
            Ok(body([303.0, 9.0, 169.0], 1.0)),
        ];
        let r = build_result(&request, &outcomes);
        assert_eq!(r["positions"][1]["status"], "not_found");
        assert_eq!(r["positions"][2]["label"], "p3");
        assert_eq!(r["fused"]["positions_used"], 2);
        assert!((r["fused"]["center_mm"]["x"].as_f64().unwrap() - 305.0).abs() < 1e-9);
        let m = &r["metrics"];
        let e = 5f64.sqrt(); // in the x-z plane: (2, 1) and (-2, -1)
        assert!((m["mae_mm"].as_f64().unwrap() - e).abs() < 1e-9);
        assert_eq!(m["per_position"][1]["label"], "p3");
        assert!(m["per_position"][0]["error_3d_mm"].as_f64().unwrap() > e);
    }

    #[test]
    fn no_located_position_means_no_fusion_nor_metrics() {
        let request = json!({"positions": [{"label": "a"}], "truth_mm": {"x": 0, "y": 0, "z": 0}});
        let r = build_result(
            &request,
            &[Err(PositionError::Invalid(
                json!({"title": "unknown capture"}),
            ))],
        );
        assert_eq!(r["positions"][0]["status"], "failed");
        assert!(r["fused"].is_null() && r["metrics"].is_null());
    }

    #[test]
    fn labels_default_to_the_index() {
        let request = json!({"positions": [{}, {"label": 7}]});
        assert_eq!(position_label(&request, 0), "0");
        assert_eq!(position_label(&request, 1), "7");
    }
}
