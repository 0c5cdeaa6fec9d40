//! Genuine RPLIDAR recordings (`../shared/real-scans/`, provenance in its
//! SOURCES.md; never copied into this repository): each imports through the
//! service's own parsers, real rooms stacked as layers never yield a port,
//! and the static part of the A1 recording checks the simulator's noise.

use portloc::engine::{
    self, AngleDirection, LocateConfig, LocateError, Rotation, Scan, SensorPose,
};
use portloc::formats::{parse_rosbridge, parse_ultra_simple};
use std::path::PathBuf;

fn real(name: &str) -> String {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/real-scans")
        .join(name);
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

const A1_CAPSTONE: &str = "ultrasimple_A1-fw1.28_sdk1.11_MinoThauros-capstone_lidarFile.txt";
const A1_README: &str = "ultrasimple_A1-fw1.14_sdk1.5.7_RPLidar4J-README-L182-497.txt";
const PIPE: &str = "laserscan-rosbagcsv_rplidar_ros-360bin_RadPiper-pipe_rplidar_scan.csv";
const PIPE_OFFCENTRE: &str =
    "laserscan-rosbagcsv_rplidar_ros-360bin_RadPiper-pipe-offcenter_bracketed.csv";

/// Rotations stacked as layers `step_mm` apart, `per_layer` rotations each.
fn stacked(rots: &[Rotation], per_layer: usize, step_mm: f64, dir: AngleDirection) -> Scan {
    Scan {
        sensor: SensorPose::new(0.0, 0.0, 90.0, dir),
        rotations: rots
            .iter()
            .enumerate()
            .map(|(k, r)| Rotation {
                z_mm: (k / per_layer) as f64 * step_mm,
                ..r.clone()
            })
            .collect(),
    }
}

/// A real room is no port: whatever is found must be a port-not-found.
fn assert_no_port(scan: &Scan, what: &str) {
    for radius_mm in [None, Some(20.0)] {
        let cfg = LocateConfig {
            radius_mm,
            ..Default::default()
        };
        match engine::locate(scan, &cfg) {
            Err(LocateError::PortNotFound(why)) => println!("{what}: {why}"),
            other => panic!("{what} (radius {radius_mm:?}): {other:?}"),
        }
    }
}

#[test]
fn a1_capstone_splits_where_theta_wraps() {
    let rots = parse_ultra_simple(&real(A1_CAPSTONE), 0.0).unwrap();
    // 165 wraps: a partial first turn and 165 more
    assert_eq!(rots.len(), 166);
    let n: usize = rots.iter().map(|r| r.len()).sum();
    assert_eq!(n, 102_470);
    let mut short = 0;
    for (k, r) in rots.iter().enumerate().skip(1) {
        // each turn is one sorted batch: ascending, 0 to 360, 500-800 samples
        // (a few batches of the recording end early, at 352° in turn 81)
        assert!(r.angle_deg.windows(2).all(|w| w[0] <= w[1]), "turn {k}");
        let last = *r.angle_deg.last().unwrap();
        assert!(r.angle_deg[0] < 2.0 && last > 350.0, "turn {k}");
        short += usize::from(last < 358.0);
        assert!((500..800).contains(&r.len()), "turn {k}: {}", r.len());
        // express mode: Q is 47 or 0, whole millimetres
        let q = r.quality.as_ref().unwrap();
        assert!(q.iter().all(|&q| q == 47 || q == 0));
        assert!(r.distance_mm.iter().all(|d| d.fract() == 0.0));
    }
    assert!(short <= 8, "{short} turns end early");
    // the sync-flagged sample sits at its sorted angle inside a turn, not first
    let text = real(A1_CAPSTONE);
    let s_thetas: Vec<f64> = text
        .lines()
        .filter(|l| l.starts_with("S "))
        .map(|l| l.split_whitespace().nth(2).unwrap().parse().unwrap())
        .collect();
    assert_eq!(s_thetas.len(), 166);
    // (8 batches carry it at 0.00 with no return: the same batch order)
    let sorted_in = s_thetas.iter().filter(|&&t| t > 350.0).count();
    assert!(sorted_in >= 158, "{s_thetas:?}");
}

#[test]
fn a1_capstone_stacked_is_no_port() {
    let rots = parse_ultra_simple(&real(A1_CAPSTONE), 0.0).unwrap();
    let full = &rots[1..];
    // the static room: 16 turns as 16 layers, and as 8 layers of 2 turns
    assert_no_port(
        &stacked(&full[..16], 1, 2.0, AngleDirection::Cw),
        "static, 16 layers",
    );
    assert_no_port(
        &stacked(&full[..16], 2, 3.0, AngleDirection::Cw),
        "static, 8 layers x 2",
    );
    // the robot moving: every turn a layer
    assert_no_port(
        &stacked(full, 1, 2.0, AngleDirection::Cw),
        "moving, 165 layers",
    );
    assert_no_port(
        &stacked(&full[16..76], 3, 2.0, AngleDirection::Cw),
        "moving, 20 layers x 3",
    );
}

/// The static part of the A1 recording against the simulator's noise
/// model (0.5 mm + 0.4 % of range): the per-angle spread over the static
/// turns, for bins at 0.3-1 m.
#[test]
fn a1_static_noise_against_the_simulator() {
    let rots = parse_ultra_simple(&real(A1_CAPSTONE), 0.0).unwrap();
    let static_turns = &rots[1..17];
    // per 0.5° bin: the valid ranges over the static turns
    let mut bins: Vec<Vec<f64>> = vec![Vec::new(); 720];
    for r in static_turns {
        for i in 0..r.len() {
            if let Some(d) = r.range(i) {
                bins[((r.angle_deg[i] * 2.0) as usize).min(719)].push(d);
            }
        }
    }
    let sd = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
    };
    let mut rows = Vec::new();
    for b in &bins {
        if b.len() < 10 {
            continue;
        }
        let mut s = b.clone();
        s.sort_by(|a, b| a.total_cmp(b));
        let med = s[s.len() / 2];
        // bins on a range jump (an edge) are not noise: within 5 % of the median
        if !(300.0..1000.0).contains(&med) || s[0] < 0.95 * med || s[s.len() - 1] > 1.05 * med {
            continue;
        }
        rows.push((med, sd(b)));
    }
    assert!(rows.len() >= 50, "{} clean bins", rows.len());
    let mut spreads: Vec<f64> = rows.iter().map(|r| r.1).collect();
    spreads.sort_by(|a, b| a.total_cmp(b));
    let median_sd = spreads[spreads.len() / 2];
    let p90_sd = spreads[spreads.len() * 9 / 10];
    let mut ranges: Vec<f64> = rows.iter().map(|r| r.0).collect();
    ranges.sort_by(|a, b| a.total_cmp(b));
    let median_range = ranges[ranges.len() / 2];
    let sim = 0.5 + 0.004 * median_range;
    println!(
        "A1 static: {} bins at 0.3-1 m (median range {median_range:.0} mm): per-bin sd median {median_sd:.2} mm, p90 {p90_sd:.2} mm; the simulator's sigma there {sim:.2} mm",
        rows.len()
    );
    // the simulator is not optimistic: its noise is at least the real spread
    assert!(median_sd <= sim, "real {median_sd} vs simulated {sim}");
    assert!(
        median_sd > 0.2,
        "{median_sd}: a static scene with no noise is not a capture"
    );
}

#[test]
fn a1_readme_excerpt_is_one_turn() {
    let rots = parse_ultra_simple(&real(A1_README), 0.0).unwrap();
    // one S line at 358.38 and no wrap: a single turn (an S split would cut
    // its last two samples off)
    assert_eq!(rots.len(), 1);
    let r = &rots[0];
    assert_eq!(r.len(), 316);
    assert_eq!(r.angle_deg[0], 0.66);
    assert_eq!(*r.angle_deg.last().unwrap(), 359.52);
    // quarter-millimetre distances, Q 9-45 and 0 on no return
    assert!(r.distance_mm.iter().all(|d| (d * 4.0).fract() == 0.0));
    assert!(r.distance_mm.iter().any(|d| (d * 4.0) % 4.0 != 0.0));
    let q = r.quality.as_ref().unwrap();
    assert_eq!(q.iter().filter(|&&q| q == 0).count(), 21);
    assert!(q.iter().all(|&q| q == 0 || (9..=45).contains(&q)));
    // stacked with itself it is a flat room, no port
    let layers: Vec<Rotation> = (0..12).map(|_| r.clone()).collect();
    assert_no_port(
        &stacked(&layers, 1, 2.0, AngleDirection::Cw),
        "README turn x 12",
    );
}

/// A rosbag LaserScan CSV row (SOURCES.md: the header is one column off,
/// and the last range is glued to the first intensity, or the lists are
/// bracketed) as the rosbridge message the service imports.
fn row_to_rosbridge(row: &str) -> String {
    let f: Vec<&str> = row.split(',').collect();
    let num = |i: usize| -> f64 { f[i].parse().unwrap() };
    let (angle_min, angle_max, inc) = (num(6), num(7), num(8));
    let (range_min, range_max) = (num(11), num(12));
    let rest: Vec<String> = f[13..]
        .iter()
        .map(|s| s.trim_matches(['[', ']']).to_string())
        .collect();
    let (ranges, intensities): (Vec<String>, Vec<String>) = if rest.len() == 720 {
        (rest[..360].to_vec(), rest[360..].to_vec())
    } else {
        // 719 fields: range 360 and intensity 1 share one ("0.28647", "inf47")
        assert_eq!(rest.len(), 719, "fields");
        let glued = &rest[359];
        let cut = if glued.starts_with("inf") {
            3
        } else {
            glued.find('.').unwrap() + 4
        };
        let mut r = rest[..359].to_vec();
        r.push(glued[..cut].to_string());
        let mut i = vec![glued[cut..].to_string()];
        i.extend(rest[360..].iter().cloned());
        (r, i)
    };
    assert_eq!((ranges.len(), intensities.len()), (360, 360));
    let ranges: Vec<serde_json::Value> = ranges
        .iter()
        .map(|s| match s.as_str() {
            "inf" => serde_json::Value::from("inf"),
            v => serde_json::Value::from(v.parse::<f64>().unwrap()),
        })
        .collect();
    let intensities: Vec<f64> = intensities.iter().map(|s| s.parse().unwrap()).collect();
    serde_json::json!({
        "op": "publish", "topic": "/scan",
        "msg": {
            "header": {"frame_id": f[5]},
            "angle_min": angle_min, "angle_max": angle_max, "angle_increment": inc,
            "range_min": range_min, "range_max": range_max,
            "ranges": ranges, "intensities": intensities
        }
    })
    .to_string()
}

fn import_pipe(name: &str, scans: usize, range_mm: (f64, f64), no_return: (f64, f64)) {
    let text = real(name);
    let msgs: Vec<String> = text.lines().skip(1).map(row_to_rosbridge).collect();
    assert_eq!(msgs.len(), scans);
    let rots = parse_rosbridge(msgs.join("\n").as_bytes(), 0.0, AngleDirection::Ccw).unwrap();
    assert_eq!(rots.len(), scans);
    let (mut valid, mut total) = (0usize, 0usize);
    for r in &rots {
        assert_eq!(r.len(), 360);
        for i in 0..r.len() {
            total += 1;
            if let Some(d) = r.range(i) {
                valid += 1;
                assert!((range_mm.0..=range_mm.1).contains(&d), "{d}");
            }
        }
    }
    let missing = 1.0 - valid as f64 / total as f64;
    assert!((no_return.0..no_return.1).contains(&missing), "{missing}");
    // a pipe's circular section, stacked as layers, is still no port
    assert_no_port(&stacked(&rots[..40], 1, 2.0, AngleDirection::Ccw), name);
    assert_no_port(&stacked(&rots[..90], 3, 3.0, AngleDirection::Ccw), name);
}

#[test]
fn laserscan_pipe_imports() {
    import_pipe(PIPE, 1029, (282.0, 461.0), (0.02, 0.04));
}

#[test]
fn laserscan_pipe_offcentre_imports() {
    import_pipe(PIPE_OFFCENTRE, 335, (306.0, 463.0), (0.01, 0.03));
}
