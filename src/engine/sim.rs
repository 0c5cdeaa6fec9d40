//! A simulator of the rig: an RPLIDAR A1-like scanner on a vertical slide in
//! front of a wall with a circular port. Pure and deterministic per seed.
//!
//! The sensor model: about 1° steps with a random phase per rotation, angle
//! jitter, angles quantised to 1/64° and distances to 0.25 mm, range noise of
//! 0.5 mm + 0.4 % of range, and a beam footprint (a cone sampled by sub-rays)
//! that makes mixed pixels and dropouts at edges.

use super::pose::MountCorrection;
use super::scan::{AngleDirection, Rotation, Scan, SensorPose};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

#[derive(Debug, Clone, PartialEq)]
pub struct PortSpec {
    pub x_mm: f64,
    pub z_mm: f64,
    pub radius_mm: f64,
}

/// A box face in front of the wall (a table edge, a frame): the plane
/// `y = y_mm` for x in `x_range_mm` and z up to `top_z_mm`.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxFace {
    pub y_mm: f64,
    pub x_range_mm: (f64, f64),
    pub top_z_mm: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct LidarModel {
    pub samples_per_rotation: usize,
    pub angle_jitter_deg: f64,
    pub angle_quantum_deg: f64,
    pub distance_quantum_mm: f64,
    pub noise_mm: f64,
    pub noise_fraction: f64,
    /// Full cone angle of the beam footprint.
    pub footprint_deg: f64,
    /// Probability that a mixed pixel gives no return.
    pub mixed_dropout_p: f64,
    pub random_dropout_p: f64,
    pub spurious_p: f64,
    pub min_range_mm: f64,
    pub max_range_mm: f64,
}

impl Default for LidarModel {
    fn default() -> Self {
        LidarModel {
            samples_per_rotation: 360,
            angle_jitter_deg: 0.05,
            angle_quantum_deg: 1.0 / 64.0,
            distance_quantum_mm: 0.25,
            noise_mm: 0.5,
            noise_fraction: 0.004,
            footprint_deg: 0.5,
            mixed_dropout_p: 0.5,
            random_dropout_p: 0.005,
            spurious_p: 0.001,
            min_range_mm: 150.0,
            max_range_mm: 6000.0,
        }
    }
}

/// The true rig's mounting error, in the scanner frame S
/// (src/engine/pose.rs): what a calibration measures.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MountError {
    /// The optical centre's offset from its nominal place, in S (mm), as the
    /// pose model's `d`: rotated by the nominal yaw only.
    pub offset_mm: [f64; 3],
    /// The scan plane rises by this angle toward the S-direction
    /// `tilt_dir_deg` (a rotation about the horizontal axis perpendicular to
    /// it): pitch = -tilt cos(dir), roll = tilt sin(dir) to first order.
    pub tilt_deg: f64,
    pub tilt_dir_deg: f64,
}

impl MountError {
    /// The mounting correction that describes this rig (src/engine/pose.rs)
    /// with the yaw error `yaw_error_deg`: its exact pitch and roll, from
    /// the tilt's rotation matrix (R = Ry(pitch) Rx(roll) up to a turn about
    /// z of order tilt², below a micrometre at these ranges).
    pub fn correction(&self, yaw_error_deg: f64) -> MountCorrection {
        let (sp, cp) = self.tilt_dir_deg.to_radians().sin_cos();
        let h = [sp, -cp, 0.0];
        let (st, ct) = self.tilt_deg.to_radians().sin_cos();
        // Rodrigues: R[i][j] = ct d_ij + st [h]x_ij + (1 - ct) h_i h_j
        let r = |i: usize, j: usize| {
            let cross = match (i, j) {
                (0, 1) => -h[2],
                (0, 2) => h[1],
                (1, 0) => h[2],
                (1, 2) => -h[0],
                (2, 0) => -h[1],
                (2, 1) => h[0],
                _ => 0.0,
            };
            ct * f64::from(u8::from(i == j)) + st * cross + (1.0 - ct) * h[i] * h[j]
        };
        let [dx_mm, dy_mm, dz_mm] = self.offset_mm;
        MountCorrection {
            dx_mm,
            dy_mm,
            dz_mm,
            yaw_deg: yaw_error_deg,
            pitch_deg: (-r(2, 0)).asin().to_degrees(),
            roll_deg: r(2, 1).atan2(r(2, 2)).to_degrees(),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// The pose as the gateway reports it (nominal yaw).
    pub sensor: SensorPose,
    /// The true yaw is the nominal one plus this.
    pub yaw_error_deg: f64,
    /// Unknown tilt of the scan plane about world x and world y (degrees).
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    /// The scanner's mounting error (offset and tilt in S; its yaw error is
    /// `yaw_error_deg`).
    pub mount: MountError,
    /// The port wall is the plane y = wall_y_mm, facing +y, over this x range.
    pub wall_y_mm: f64,
    pub wall_x_range_mm: (f64, f64),
    pub port: Option<PortSpec>,
    /// A surface parallel to the wall this far behind it, seen through the port.
    pub behind_mm: Option<f64>,
    /// Side walls: planes x = c from the wall towards the sensor.
    pub side_walls_x_mm: Vec<f64>,
    pub side_wall_depth_mm: f64,
    pub boxes: Vec<BoxFace>,
    /// A wall behind the scanner, y = this.
    pub back_wall_y_mm: Option<f64>,
    pub z_start_mm: f64,
    pub z_end_mm: f64,
    pub z_step_mm: f64,
    pub rotations_per_layer: usize,
    pub lidar: LidarModel,
}

/// What the simulator knows and the engine must find.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    pub center_mm: [f64; 3],
    pub radius_mm: f64,
    pub normal: [f64; 3],
    pub true_yaw_deg: f64,
}

/// The slide positions of the paper: in front of the port, then -50 and +50 mm in y.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PaperPosition {
    Front,
    YMinus50,
    YPlus50,
}

impl Scene {
    /// The paper's rig: port centre (305, 0, 170), r = 20 mm, the scanner at
    /// (302, 305 + dy) with nominal yaw 90° (its 180° mark looks at the wall),
    /// layers z = 144..200 mm every 2 mm, 5 rotations each.
    pub fn paper(position: PaperPosition) -> Scene {
        let dy = match position {
            PaperPosition::Front => 0.0,
            PaperPosition::YMinus50 => -50.0,
            PaperPosition::YPlus50 => 50.0,
        };
        Scene {
            sensor: SensorPose::new(302.0, 305.0 + dy, 90.0, AngleDirection::Cw),
            yaw_error_deg: 2.5,
            tilt_x_deg: 0.0,
            tilt_y_deg: 0.0,
            mount: MountError::default(),
            wall_y_mm: 0.0,
            wall_x_range_mm: (-400.0, 1000.0),
            port: Some(PortSpec {
                x_mm: 305.0,
                z_mm: 170.0,
                radius_mm: 20.0,
            }),
            behind_mm: Some(60.0),
            side_walls_x_mm: vec![],
            side_wall_depth_mm: 0.0,
            boxes: vec![],
            back_wall_y_mm: Some(1400.0),
            z_start_mm: 144.0,
            z_end_mm: 200.0,
            z_step_mm: 2.0,
            rotations_per_layer: 5,
            lidar: LidarModel::default(),
        }
    }

    pub fn truth(&self) -> Option<Truth> {
        let p = self.port.as_ref()?;
        Some(Truth {
            center_mm: [p.x_mm, self.wall_y_mm, p.z_mm],
            radius_mm: p.radius_mm,
            normal: [0.0, 1.0, 0.0],
            true_yaw_deg: self.sensor.yaw_deg + self.yaw_error_deg,
        })
    }

    pub fn layer_heights(&self) -> Vec<f64> {
        let n = ((self.z_end_mm - self.z_start_mm) / self.z_step_mm + 1e-6).floor() as usize + 1;
        (0..n)
            .map(|i| self.z_start_mm + i as f64 * self.z_step_mm)
            .collect()
    }

    /// Casts one ray; the nearest hit's range and whether it is "far" (seen
    /// through the port, on the surface behind).
    fn cast(&self, o: [f64; 3], d: [f64; 3]) -> Option<f64> {
        let mut best = f64::INFINITY;
        let mut consider = |t: f64| {
            if t > 1e-6 && t < best {
                best = t;
            }
        };
        // the port wall
        if d[1] < 0.0 && o[1] > self.wall_y_mm {
            let t = (self.wall_y_mm - o[1]) / d[1];
            let (x, z) = (o[0] + t * d[0], o[2] + t * d[2]);
            let in_wall = x >= self.wall_x_range_mm.0 && x <= self.wall_x_range_mm.1;
            let in_hole = self
                .port
                .as_ref()
                .is_some_and(|p| (x - p.x_mm).hypot(z - p.z_mm) < p.radius_mm);
            if in_wall && !in_hole {
                consider(t);
            } else if in_wall && in_hole {
                if let Some(b) = self.behind_mm {
                    consider((self.wall_y_mm - b - o[1]) / d[1]);
                }
            }
        }
        for &c in &self.side_walls_x_mm {
            if d[0].abs() > 1e-12 {
                let t = (c - o[0]) / d[0];
                let y = o[1] + t * d[1];
                if y >= self.wall_y_mm && y <= self.wall_y_mm + self.side_wall_depth_mm {
                    consider(t);
                }
            }
        }
        for b in &self.boxes {
            if d[1] < 0.0 && o[1] > b.y_mm {
                let t = (b.y_mm - o[1]) / d[1];
                let (x, z) = (o[0] + t * d[0], o[2] + t * d[2]);
                if x >= b.x_range_mm.0 && x <= b.x_range_mm.1 && z <= b.top_z_mm {
                    consider(t);
                }
            }
        }
        if let Some(yb) = self.back_wall_y_mm {
            if d[1] > 0.0 && o[1] < yb {
                consider((yb - o[1]) / d[1]);
            }
        }
        best.is_finite().then_some(best)
    }

    /// The beam's direction in the world for a true world bearing and an
    /// elevation offset, with the scan plane's tilt applied.
    fn direction(&self, bearing_deg: f64, elev_deg: f64) -> [f64; 3] {
        let (sb, cb) = bearing_deg.to_radians().sin_cos();
        let (se, ce) = elev_deg.to_radians().sin_cos();
        let mut v = [cb * ce, sb * ce, se];
        if self.mount.tilt_deg != 0.0 {
            v = self.mount_tilt(v);
        }
        // tilt about x, then about y
        let (sx, cx) = self.tilt_x_deg.to_radians().sin_cos();
        let v = [v[0], cx * v[1] - sx * v[2], sx * v[1] + cx * v[2]];
        let (sy, cy) = self.tilt_y_deg.to_radians().sin_cos();
        [cy * v[0] + sy * v[2], v[1], -sy * v[0] + cy * v[2]]
    }

    /// The mount's tilt applied to a world direction: Rodrigues' rotation by
    /// `tilt_deg` about the world image of S's axis `(sin φ, -cos φ, 0)`,
    /// φ = `tilt_dir_deg` (a beam toward φ rises).
    fn mount_tilt(&self, v: [f64; 3]) -> [f64; 3] {
        let true_yaw = self.sensor.yaw_deg + self.yaw_error_deg;
        let (sp, cp) = (true_yaw + self.mount.tilt_dir_deg).to_radians().sin_cos();
        let h = [sp, -cp, 0.0];
        let (st, ct) = self.mount.tilt_deg.to_radians().sin_cos();
        let hxv = [
            h[1] * v[2] - h[2] * v[1],
            h[2] * v[0] - h[0] * v[2],
            h[0] * v[1] - h[1] * v[0],
        ];
        let hv = h[0] * v[0] + h[1] * v[1] + h[2] * v[2];
        [0, 1, 2].map(|i| v[i] * ct + hxv[i] * st + h[i] * hv * (1.0 - ct))
    }

    /// The true optical centre at slide height z: the nominal one plus the
    /// mount's offset, turned by the nominal yaw.
    fn origin(&self, z: f64) -> [f64; 3] {
        let [dx, dy, dz] = self.mount.offset_mm;
        let (s, c) = self.sensor.yaw_deg.to_radians().sin_cos();
        [
            self.sensor.x_mm + c * dx - s * dy,
            self.sensor.y_mm + s * dx + c * dy,
            z + dz,
        ]
    }

    /// One sample: the beam's footprint is a cone sampled by sub-rays.
    fn sample(&self, rng: &mut ChaCha8Rng, o: [f64; 3], bearing_deg: f64) -> f64 {
        const PATTERN: [(f64, f64); 13] = [
            (0.0, 0.0),
            (0.5, 0.0),
            (-0.5, 0.0),
            (0.0, 0.5),
            (0.0, -0.5),
            (0.35, 0.35),
            (-0.35, 0.35),
            (0.35, -0.35),
            (-0.35, -0.35),
            (0.95, 0.0),
            (-0.95, 0.0),
            (0.0, 0.95),
            (0.0, -0.95),
        ];
        let m = &self.lidar;
        let half = m.footprint_deg / 2.0;
        let mut hits = [0.0f64; 13];
        let mut n_hit = 0usize;
        for &(u, v) in &PATTERN {
            if let Some(r) = self.cast(o, self.direction(bearing_deg + u * half, v * half)) {
                if r <= m.max_range_mm {
                    hits[n_hit] = r;
                    n_hit += 1;
                }
            }
        }
        if n_hit == 0 {
            return 0.0;
        }
        let near = hits[..n_hit].iter().copied().fold(f64::INFINITY, f64::min);
        let near_n = hits[..n_hit].iter().filter(|&&r| r < near + 8.0).count();
        let f_near = near_n as f64 / PATTERN.len() as f64;
        let mean_near = hits[..n_hit]
            .iter()
            .filter(|&&r| r < near + 8.0)
            .sum::<f64>()
            / near_n as f64;
        let far_n = n_hit - near_n;
        let range = if f_near >= 0.75 {
            mean_near
        } else if f_near <= 0.25 {
            if far_n * 2 < PATTERN.len() {
                return 0.0; // mostly nothing: no return
            }
            hits[..n_hit]
                .iter()
                .filter(|&&r| r >= near + 8.0)
                .sum::<f64>()
                / far_n as f64
        } else {
            // A mixed pixel: often no return, else a range between the two.
            if rng.gen_bool(m.mixed_dropout_p) {
                return 0.0;
            }
            if far_n == 0 {
                mean_near
            } else {
                hits[..n_hit].iter().sum::<f64>() / n_hit as f64
            }
        };
        if range < m.min_range_mm || range > m.max_range_mm {
            return 0.0;
        }
        let sd = m.noise_mm + m.noise_fraction * range;
        let noisy = range + Normal::new(0.0, sd).unwrap().sample(rng);
        (noisy / m.distance_quantum_mm).round() * m.distance_quantum_mm
    }

    /// Renders the scene into a scan, deterministically for a seed.
    pub fn render(&self, seed: u64) -> Scan {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let m = &self.lidar;
        let true_yaw = self.sensor.yaw_deg + self.yaw_error_deg;
        let sign = self.sensor.direction.sign();
        let jitter = Normal::new(0.0, m.angle_jitter_deg.max(1e-9)).unwrap();
        let mut rotations = Vec::new();
        for z in self.layer_heights() {
            let o = self.origin(z);
            for _ in 0..self.rotations_per_layer {
                let n = (m.samples_per_rotation as i64 + rng.gen_range(-4..=4)).max(8) as usize;
                let step = 360.0 / n as f64;
                let phase = rng.gen_range(0.0..step);
                let mut angle = Vec::with_capacity(n);
                let mut dist = Vec::with_capacity(n);
                let mut quality = Vec::with_capacity(n);
                for k in 0..n {
                    let a_true = phase + k as f64 * step;
                    let mut d = self.sample(&mut rng, o, true_yaw + sign * a_true);
                    if rng.gen_bool(m.random_dropout_p) {
                        d = 0.0;
                    } else if rng.gen_bool(m.spurious_p) {
                        d = (rng.gen_range(m.min_range_mm..2000.0) / m.distance_quantum_mm).round()
                            * m.distance_quantum_mm;
                    }
                    let a = ((a_true + jitter.sample(&mut rng)).rem_euclid(360.0)
                        / m.angle_quantum_deg)
                        .round()
                        * m.angle_quantum_deg;
                    angle.push(if a >= 360.0 { a - 360.0 } else { a });
                    dist.push(d);
                    quality.push(if d > 0.0 { rng.gen_range(30..=47) } else { 0 });
                }
                rotations.push(Rotation {
                    z_mm: z,
                    angle_deg: angle,
                    distance_mm: dist,
                    quality: Some(quality),
                });
            }
        }
        Scan {
            sensor: self.sensor.clone(),
            rotations,
        }
    }
}

/// One scene of the operating envelope (issue 11) and what its request
/// declares: drawn deterministically from a seed.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvelopeScene {
    pub scene: Scene,
    /// Range from the scanner to the wall (mm).
    pub range_mm: f64,
    /// The radius the request declares (the true one rounded to the mm).
    pub nominal_radius_mm: f64,
}

impl Scene {
    /// A scene of the operating envelope: range 250-900 mm, port radius
    /// 10-35 mm, 1-5 rotations, layers every 2-4 mm, range noise 0.5-2.5
    /// times the A1's, 30-90 % of the mixed pixels dropped, a surface behind
    /// the port or none, yaw error up to ±5° (a reference measures it), the
    /// port centre up to ±30 mm off the window's centre, at least 6 mm of
    /// wall scanned above and below it; the declared pose sigmas are a
    /// calibrated rig's (tilt 0.01-0.05°, position 0.05 mm), and the true
    /// tilt and offset are drawn from them.
    pub fn envelope(seed: u64) -> EnvelopeScene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e0e1_09e5);
        let mut s = Scene::paper(PaperPosition::Front);
        let range = rng.gen_range(250.0..900.0);
        let radius: f64 = rng.gen_range(10.0..35.0);
        s.sensor.y_mm = s.wall_y_mm + range;
        s.back_wall_y_mm = Some(s.sensor.y_mm + 1100.0);
        s.sensor.x_mm = 305.0 + rng.gen_range(-30.0..30.0);
        s.rotations_per_layer = rng.gen_range(1..=5);
        s.z_step_mm = rng.gen_range(2.0..4.0);
        let k = rng.gen_range(0.5..2.5);
        s.lidar.noise_mm *= k;
        s.lidar.noise_fraction *= k;
        s.lidar.mixed_dropout_p = rng.gen_range(0.3..0.9);
        s.behind_mm = rng.gen_bool(0.5).then(|| rng.gen_range(20.0..200.0));
        s.yaw_error_deg = rng.gen_range(-5.0..5.0);
        let cz = 170.0;
        s.port = Some(PortSpec {
            x_mm: 305.0,
            z_mm: cz,
            radius_mm: radius,
        });
        s.z_start_mm = cz - radius - 6.0 - rng.gen_range(0.0..10.0);
        // one step more: the last layer lies at least 6 mm above the port
        s.z_end_mm = cz + radius + 6.0 + rng.gen_range(0.0..10.0) + s.z_step_mm;
        s.sensor.tilt_sigma_deg = [0.01, 0.02, 0.05][rng.gen_range(0..3)];
        s.sensor.position_sigma_mm = 0.05;
        let t = Normal::new(0.0, s.sensor.tilt_sigma_deg).unwrap();
        let (tx, ty): (f64, f64) = (t.sample(&mut rng), t.sample(&mut rng));
        let p = Normal::new(0.0, s.sensor.position_sigma_mm).unwrap();
        s.mount = MountError {
            offset_mm: [p.sample(&mut rng), p.sample(&mut rng), p.sample(&mut rng)],
            tilt_deg: tx.hypot(ty),
            tilt_dir_deg: ty.atan2(tx).to_degrees(),
        };
        EnvelopeScene {
            scene: s,
            range_mm: range,
            nominal_radius_mm: radius.round(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_a1_like() {
        let s = Scene::paper(PaperPosition::Front);
        let a = s.render(1);
        let b = s.render(1);
        assert_eq!(a, b);
        assert_eq!(a.rotations.len(), 29 * 5);
        let n = a.sample_count();
        assert!((50_000..55_000).contains(&n), "{n}");
        // angles on the 1/64 grid, distances on the 0.25 grid
        for r in &a.rotations {
            for (&x, &d) in r.angle_deg.iter().zip(&r.distance_mm) {
                assert!(((x * 64.0) - (x * 64.0).round()).abs() < 1e-9);
                assert!(((d * 4.0) - (d * 4.0).round()).abs() < 1e-9);
                assert!((0.0..360.0).contains(&x));
            }
        }
        // the wall straight ahead is about 305 mm away at scan angle ~182.5
        let r = &a.rotations[0];
        let i = r
            .angle_deg
            .iter()
            .position(|&x| (x - 182.5).abs() < 0.6)
            .unwrap();
        assert!(
            (r.distance_mm[i] - 305.0).abs() < 8.0,
            "{}",
            r.distance_mm[i]
        );
        // at the port's height the port shows: far returns or none near 180
        let mid = a.rotations.iter().find(|r| r.z_mm == 170.0).unwrap();
        let far = mid
            .angle_deg
            .iter()
            .zip(&mid.distance_mm)
            .filter(|(&x, &d)| (x - 182.0).abs() < 2.0 && (d == 0.0 || d > 340.0))
            .count();
        assert!(far >= 2, "{far}");
    }
}
