//! The capture parsers: CSV, RPLIDAR `ultra_simple` console output and
//! rosbridge LaserScan JSON. Whatever they return must keep the capture
//! conventions (equal lengths, angles in [0, 360], distances finite >= 0),
//! and the scan built from it must validate or be refused, never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use portloc::engine::{AngleDirection, Rotation, Scan, ScanLimits, SensorPose};
use portloc::formats::{parse_csv, parse_rosbridge, parse_ultra_simple};

fn check(rotations: Vec<Rotation>, direction: AngleDirection) {
    for r in &rotations {
        assert_eq!(r.angle_deg.len(), r.distance_mm.len());
        if let Some(q) = &r.quality {
            assert_eq!(q.len(), r.angle_deg.len());
        }
        assert!(r.z_mm.is_finite(), "z {}", r.z_mm);
        for &a in &r.angle_deg {
            assert!(a.is_finite() && (0.0..=360.0).contains(&a), "angle {a}");
        }
        for &d in &r.distance_mm {
            assert!(d.is_finite() && d >= 0.0, "distance {d}");
        }
    }
    let scan = Scan {
        sensor: SensorPose::new(302.0, 305.0, 90.0, direction),
        rotations,
    };
    let _ = scan.validate(&ScanLimits::default());
}

fuzz_target!(|data: &[u8]| {
    // rosbridge takes bytes (a BOM, bare NaN/Infinity and all)
    for direction in [AngleDirection::Cw, AngleDirection::Ccw] {
        if let Ok(r) = parse_rosbridge(data, 150.0, direction) {
            check(r, direction);
        }
    }
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    for direction in [AngleDirection::Cw, AngleDirection::Ccw] {
        if let Ok(r) = parse_csv(text, direction) {
            check(r, direction);
        }
    }
    if let Ok(r) = parse_ultra_simple(text, 150.0) {
        check(r, AngleDirection::Cw);
    }
});
