//! The paper method against the peer script on the same requests.
//!
//! With the peer's two readings (screening layer by layer, yaw from the
//! lowest layer) the engine must give the peer's centre within 0.5 mm on
//! every fixture: that checks the spline, the screening, eq. (6)-(10). With
//! the paper's own readings (the defaults) the answers differ, and the test
//! reports by how much.

mod common;
use common::*;
use portloc::api::{decode_json, dto::LocateRequest, engine_config};
use portloc::engine::paper::{Screening, YawLayer};
use portloc::engine::{self, Method};

#[test]
fn peer_readings_reproduce_the_peer_within_half_a_millimetre() {
    let peer: serde_json::Value = serde_json::from_slice(
        &std::fs::read(fixtures_dir().join("peer/peer_results.json")).unwrap(),
    )
    .unwrap();
    let (mut same, mut both_refuse, mut differ_default) = (0, 0, 0);
    for f in index() {
        let name = f["name"].as_str().unwrap();
        let req: LocateRequest = decode_json(&fixture(name)).unwrap();
        let scan: engine::Scan = req.scan.clone().unwrap().into_scan(None, "/scan").unwrap();
        let mut cfg = engine_config(&req.options(), Default::default());
        cfg.method = Method::Paper;
        let default_readings = engine::locate(&scan, &cfg);
        cfg.paper.screening = Screening::LayerFirst;
        cfg.paper.yaw_layer = YawLayer::Lowest;
        let ours = engine::locate(&scan, &cfg);
        let p = &peer[name];
        if scan.sensor.direction == engine::AngleDirection::Ccw {
            println!("{name}: skipped, the peer script knows only clockwise scanners");
            continue;
        }
        match (ours, p.get("x")) {
            (Ok(l), Some(_)) => {
                let d = ((l.center_mm[0] - p["x"].as_f64().unwrap()).powi(2)
                    + (l.center_mm[1] - p["y"].as_f64().unwrap()).powi(2)
                    + (l.center_mm[2] - p["z"].as_f64().unwrap()).powi(2))
                .sqrt();
                assert!(
                    d <= 0.5,
                    "{name}: ours {:?} peer {p} ({d:.3} mm apart)",
                    l.center_mm
                );
                assert!(
                    (l.sensor_yaw_deg - p["yaw_deg"].as_f64().unwrap()).abs() < 1e-9,
                    "{name}: yaw"
                );
                same += 1;
                if let Ok(dl) = default_readings {
                    let dd = (0..3)
                        .map(|i| (dl.center_mm[i] - l.center_mm[i]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    if dd > 0.5 {
                        differ_default += 1;
                        println!("{name}: the paper's readings move the centre by {dd:.2} mm");
                    }
                }
            }
            (Err(e), None) => {
                println!("{name}: both refuse ({e}; peer {p})");
                both_refuse += 1;
            }
            (Err(e), Some(_)) => {
                // the peer has no check that the bottom section lies below the top one
                assert!(
                    matches!(
                        e,
                        engine::LocateError::PortNotFound(engine::NotFound::NoEdges)
                    ),
                    "{name}: we refuse ({e}) where the peer gives {p}"
                );
                println!("{name}: we refuse ({e}), the peer gives {p}");
            }
            (Ok(l), None) => panic!("{name}: we give {:?}, the peer fails: {p}", l.center_mm),
        }
    }
    println!("peer readings: {same} centres within 0.5 mm, {both_refuse} refused by both; {differ_default} moved by the paper's readings");
    assert!(same >= 20, "{same}");
}
