//! Frames and homogeneous transforms (paper eq. 10), with nalgebra.
//!
//! The sensor frame is counter-clockwise with its x axis on the scanner's 0°
//! mark; a scan angle `a` is the sensor-frame angle `sign * a`, where `sign`
//! is -1 for clockwise (RPLIDAR) scanners. The world bearing is
//! `yaw + sign * a`.

use super::scan::AngleDirection;
use nalgebra::{Matrix4, Vector4};

/// Trans(x, y, z) as a homogeneous matrix.
pub fn translation(x: f64, y: f64, z: f64) -> Matrix4<f64> {
    Matrix4::new_translation(&nalgebra::Vector3::new(x, y, z))
}

/// Rot(Z, angle), counter-clockwise, as a homogeneous matrix.
pub fn rot_z(angle_deg: f64) -> Matrix4<f64> {
    let (s, c) = angle_deg.to_radians().sin_cos();
    Matrix4::new(
        c, -s, 0.0, 0.0, s, c, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    )
}

/// The sensor-frame (counter-clockwise) angle of a scan angle, in degrees.
#[inline]
pub fn sensor_angle_deg(direction: AngleDirection, scan_angle_deg: f64) -> f64 {
    direction.sign() * scan_angle_deg
}

/// Sensor-to-world transform of the paper's eq. (10): Trans(Xa, Ya, H) Rot(Z, yaw).
pub fn sensor_to_world(x_mm: f64, y_mm: f64, h_mm: f64, yaw_deg: f64) -> Matrix4<f64> {
    translation(x_mm, y_mm, h_mm) * rot_z(yaw_deg)
}

/// A polar sample in the sensor frame, as the homogeneous point [Ka Kd 0 1].
pub fn polar_point(
    direction: AngleDirection,
    scan_angle_deg: f64,
    distance_mm: f64,
) -> Vector4<f64> {
    let (s, c) = sensor_angle_deg(direction, scan_angle_deg)
        .to_radians()
        .sin_cos();
    Vector4::new(distance_mm * c, distance_mm * s, 0.0, 1.0)
}

/// The world bearing (degrees, ccw from +x) of a scan angle under a yaw.
#[inline]
pub fn world_bearing_deg(direction: AngleDirection, yaw_deg: f64, scan_angle_deg: f64) -> f64 {
    yaw_deg + sensor_angle_deg(direction, scan_angle_deg)
}

/// The corrected yaw from the reference plane (paper eq. 9, generalised):
/// the foot of the perpendicular, expected at `ideal_deg`, is seen at `beta_deg`.
pub fn corrected_yaw(
    direction: AngleDirection,
    yaw_deg: f64,
    beta_deg: f64,
    ideal_deg: f64,
) -> f64 {
    match direction {
        AngleDirection::Cw => yaw_deg + (beta_deg - ideal_deg),
        AngleDirection::Ccw => yaw_deg - (beta_deg - ideal_deg),
    }
}

/// Wraps an angle to (-180, 180]. The same as `a.rem_euclid(360.0)` then
/// the shift, bit for bit, without `fmod` when |a| < 360 (where
/// `a % 360 == a`): it runs per sample in the fit's window queries.
#[inline]
pub fn wrap180(a: f64) -> f64 {
    let r = if a.abs() < 360.0 { a } else { a % 360.0 };
    let mut x = if r < 0.0 { r + 360.0 } else { r };
    if x > 180.0 {
        x -= 360.0;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap180_is_the_rem_euclid_form_bit_for_bit() {
        let reference = |a: f64| {
            let mut x = a.rem_euclid(360.0);
            if x > 180.0 {
                x -= 360.0;
            }
            x
        };
        let mut cases = vec![
            0.0, -0.0, 180.0, -180.0, 359.999, -359.999, 360.0, -360.0, 720.5,
        ];
        cases.extend([-1e-20, 1e-20, 540.0, -540.0, 1e9 + 0.25, -1e9 - 0.25]);
        cases.extend((0..2000).map(|k| (k as f64 - 1000.0) * 0.7173));
        for a in cases {
            assert_eq!(wrap180(a).to_bits(), reference(a).to_bits(), "{a}");
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn hand_computed_rotations() {
        // Rot(Z, 90) takes +x to +y.
        let p = rot_z(90.0) * Vector4::new(1.0, 0.0, 0.0, 1.0);
        assert!(close(p.x, 0.0) && close(p.y, 1.0));
        // Rot(Z, 30) of (2, 0): (2 cos 30, 2 sin 30) = (1.7320508.., 1.0)
        let p = rot_z(30.0) * Vector4::new(2.0, 0.0, 0.0, 1.0);
        assert!(close(p.x, 3f64.sqrt()) && close(p.y, 1.0));
        // Trans after Rot: the paper's order, left-multiplied operators.
        let m = sensor_to_world(302.0, 305.0, 170.0, 90.0);
        // The paper rig: cw scanner, yaw 90; the scan angle 180 looks along -y.
        let q = m * polar_point(AngleDirection::Cw, 180.0, 305.0);
        assert!(
            close(q.x, 302.0) && close(q.y, 0.0) && close(q.z, 170.0),
            "{q:?}"
        );
        // scan angle 90 (cw) from yaw 90 looks along +x
        let q = m * polar_point(AngleDirection::Cw, 90.0, 10.0);
        assert!(close(q.x, 312.0) && close(q.y, 305.0));
        // ccw: scan angle 90 from yaw 90 looks along -x
        let q = m * polar_point(AngleDirection::Ccw, 90.0, 10.0);
        assert!(close(q.x, 292.0) && close(q.y, 305.0));
    }

    #[test]
    fn yaw_correction_sign() {
        // Paper: ideal 180, seen at 182.5: the frame is turned 2.5 degrees.
        assert!(close(
            corrected_yaw(AngleDirection::Cw, 90.0, 182.5, 180.0),
            92.5
        ));
        assert!(close(
            corrected_yaw(AngleDirection::Ccw, 90.0, 182.5, 180.0),
            87.5
        ));
        // The corrected yaw puts the foot where the world says it is.
        let yaw = corrected_yaw(AngleDirection::Cw, 90.0, 182.5, 180.0);
        assert!(close(
            world_bearing_deg(AngleDirection::Cw, yaw, 182.5),
            90.0 - 180.0
        ));
        assert!(close(wrap180(270.0), -90.0) && close(wrap180(-190.0), 170.0));
    }
}
