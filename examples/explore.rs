use portloc::engine::sim::{PaperPosition, Scene};
use portloc::engine::*;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seeds: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(5);
    for pos in [
        PaperPosition::Front,
        PaperPosition::YMinus50,
        PaperPosition::YPlus50,
    ] {
        let scene = Scene::paper(pos);
        let truth = scene.truth().unwrap();
        for seed in 0..seeds {
            let scan = scene.render(seed);
            for (m, window) in [
                (Method::Fit, Some((152.0, 208.0))),
                (Method::Fit, None),
                (Method::Paper, Some((152.0, 208.0))),
            ] {
                let cfg = LocateConfig {
                    method: m,
                    window_deg: window,
                    radius_mm: Some(20.0),
                    reference: Some(Reference {
                        window_deg: (170.0, 190.0),
                        ideal_deg: 180.0,
                    }),
                    tolerance_mm: 0.3,
                    ..Default::default()
                };
                let t = std::time::Instant::now();
                let r = locate(&scan, &cfg);
                let el = t.elapsed();
                match r {
                    Ok(l) => {
                        let e: Vec<f64> = (0..3)
                            .map(|i| l.center_mm[i] - truth.center_mm[i])
                            .collect();
                        let n = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
                        println!(
                            "{pos:?} s{seed} {:?} w={} err=({:+.3},{:+.3},{:+.3}) |e|={:.3} r={:.2} unc={:.3} conf={:.2} yaw={:.3} {:?} {:?}",
                            m, window.is_some(), e[0], e[1], e[2], n, l.radius_mm, l.uncertainty_mm, l.confidence, l.sensor_yaw_deg, el,
                            l.fit.as_ref().map(|f| (f.edge_points, f.outliers, f.rows_with_edges, (f.chi2_per_dof * 100.0).round() / 100.0))
                        );
                    }
                    Err(e) => println!("{pos:?} s{seed} {:?} ERR {e}", m),
                }
            }
        }
    }
}
