//! Named scenes for `portloc simulate`, the fixtures and the calibration
//! study: a locate request plus its ground truth.

use crate::api::dto::*;
use crate::engine::sim::{BoxFace, PaperPosition, Scene};
use serde::{Deserialize, Serialize};

/// What a scene variation changes from the paper rig.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, clap::Args)]
pub struct SceneOptions {
    /// Base position of the paper's rig: front, y-50 or y+50.
    #[arg(long, default_value = "front")]
    pub position: String,
    /// Port radius (mm; default 20).
    #[arg(long)]
    pub radius_mm: Option<f64>,
    /// Distance from the scanner to the wall (mm; default 305, the paper's).
    #[arg(long)]
    pub wall_distance_mm: Option<f64>,
    /// The scanner's true yaw minus the yaw the request declares (degrees; default 2.5).
    #[arg(long)]
    pub yaw_error_deg: Option<f64>,
    /// The scanner's true tilt (degrees; default 0): its scan plane rises by
    /// this much toward the scanner-frame direction --tilt-dir-deg (default
    /// the 0° mark; with the paper rig's yaw 90° that is about world x).
    #[arg(long)]
    pub tilt_deg: Option<f64>,
    /// The direction the tilt rises toward, in the scanner frame
    /// (degrees counter-clockwise from the 0° mark; default 0).
    #[arg(long, allow_hyphen_values = true)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tilt_dir_deg: Option<f64>,
    /// The scanner's true optical centre off its nominal one, in the
    /// scanner frame: dx,dy,dz (mm; default 0,0,0).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mount_offset_mm: Option<Vec<f64>>,
    /// Nothing behind the port: the beam returns nothing there.
    #[arg(long)]
    pub no_behind: bool,
    /// Rotations recorded at each height (default 5).
    #[arg(long)]
    pub rotations: Option<usize>,
    /// Samples per rotation (about; default the A1's, about 360): for the scaling benchmark.
    #[arg(long)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples_per_rotation: Option<usize>,
    /// Slide step between heights (mm; default 2).
    #[arg(long)]
    pub layer_step_mm: Option<f64>,
    /// Lowest layer (mm; default 144, the paper's).
    #[arg(long)]
    pub z_start_mm: Option<f64>,
    /// Highest layer (mm; default 200, the paper's).
    #[arg(long)]
    pub z_end_mm: Option<f64>,
    /// A flat wall: no port at all.
    #[arg(long)]
    pub no_port: bool,
    /// Port centre height (mm; default 170, the paper's).
    #[arg(long)]
    pub port_z_mm: Option<f64>,
    /// Side walls, a corner and a table edge around the port.
    #[arg(long)]
    pub clutter: bool,
    /// Leave the port window out of the request: search all around.
    #[arg(long)]
    pub no_window: bool,
    /// Counter-clockwise scanner (ROS convention).
    #[arg(long)]
    pub ccw: bool,
    /// The tilt sigma the request declares (degrees; default: none, the service's 0.2).
    #[arg(long)]
    pub tilt_sigma_deg: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthDto {
    /// Whether there is a port the service must find.
    pub port: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub center_mm: Option<Point3>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub radius_mm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub normal: Option<Point3>,
    pub true_yaw_deg: f64,
    pub seed: u64,
    pub scene: SceneOptions,
}

pub fn scene(o: &SceneOptions) -> Result<Scene, String> {
    let pos = match o.position.as_str() {
        "front" => PaperPosition::Front,
        "y-50" => PaperPosition::YMinus50,
        "y+50" => PaperPosition::YPlus50,
        other => return Err(format!("unknown position {other:?}: front, y-50 or y+50")),
    };
    let mut s = Scene::paper(pos);
    if let Some(r) = o.radius_mm {
        if let Some(p) = s.port.as_mut() {
            p.radius_mm = r;
        }
    }
    if let Some(d) = o.wall_distance_mm {
        s.sensor.y_mm = s.wall_y_mm + d;
        s.back_wall_y_mm = Some(s.sensor.y_mm + 1100.0);
    }
    if let Some(e) = o.yaw_error_deg {
        s.yaw_error_deg = e;
    }
    if let Some(t) = o.tilt_deg {
        s.mount.tilt_deg = t;
    }
    if let Some(d) = o.tilt_dir_deg {
        s.mount.tilt_dir_deg = d;
    }
    if let Some(v) = &o.mount_offset_mm {
        match v[..] {
            [dx, dy, dz] if v.iter().all(|x| x.is_finite() && x.abs() <= 100.0) => {
                s.mount.offset_mm = [dx, dy, dz];
            }
            _ => {
                return Err("--mount-offset-mm takes dx,dy,dz: three numbers within 100 mm".into())
            }
        }
    }
    for (name, v) in [
        ("--tilt-deg", s.mount.tilt_deg),
        ("--tilt-dir-deg", s.mount.tilt_dir_deg),
    ] {
        if !(v.is_finite() && v.abs() <= 360.0) {
            return Err(format!("{name} must be a finite angle"));
        }
    }
    if o.no_behind {
        s.behind_mm = None;
    }
    if let Some(r) = o.rotations {
        s.rotations_per_layer = r.max(1);
    }
    if let Some(n) = o.samples_per_rotation {
        s.lidar.samples_per_rotation = n.max(8);
    }
    if let Some(dz) = o.layer_step_mm {
        s.z_step_mm = dz;
    }
    if let Some(z) = o.z_start_mm {
        s.z_start_mm = z;
    }
    if let Some(z) = o.z_end_mm {
        s.z_end_mm = z;
    }
    if let Some(z) = o.port_z_mm {
        if let Some(p) = s.port.as_mut() {
            p.z_mm = z;
        }
    }
    if o.no_port {
        s.port = None;
    }
    if o.clutter {
        // a corner to the left, a side wall to the right, a table edge in front
        s.side_walls_x_mm = vec![60.0, 560.0];
        s.side_wall_depth_mm = 600.0;
        s.wall_x_range_mm = (60.0, 560.0);
        s.boxes = vec![BoxFace {
            y_mm: 120.0,
            x_range_mm: (420.0, 520.0),
            top_z_mm: 162.0,
        }];
    }
    if o.ccw {
        // bearing = yaw + angle: with yaw 90 the wall's foot is again near scan angle 180
        s.sensor.direction = crate::engine::AngleDirection::Ccw;
    }
    if let Some(t) = o.tilt_sigma_deg {
        s.sensor.tilt_sigma_deg = t;
    }
    Ok(s)
}

/// The locate request and truth for a scene and seed.
pub fn request(o: &SceneOptions, seed: u64) -> Result<(LocateRequest, TruthDto), String> {
    let s = scene(o)?;
    let scan = s.render(seed);
    let truth = s.truth();
    // The paper rig: the port and the wall's foot near scan angle 180.
    let req = LocateRequest {
        scan: Some(ScanDto::from(&scan)),
        capture_id: None,
        bay: None,
        method: None,
        port: Some(PortDto {
            window_deg: if o.no_window {
                None
            } else {
                Some([152.0, 208.0])
            },
            radius_mm: Some(s.port.as_ref().map_or(20.0, |p| p.radius_mm)),
        }),
        reference: Some(ReferenceDto {
            window_deg: [170.0, 190.0],
            ideal_deg: 180.0,
        }),
        tolerance_mm: None,
        paper: None,
    };
    let t = TruthDto {
        port: truth.is_some(),
        center_mm: truth.as_ref().map(|t| t.center_mm.into()),
        radius_mm: truth.as_ref().map(|t| t.radius_mm),
        normal: truth.as_ref().map(|t| t.normal.into()),
        true_yaw_deg: s.sensor.yaw_deg + s.yaw_error_deg,
        seed,
        scene: o.clone(),
    };
    Ok((req, t))
}
