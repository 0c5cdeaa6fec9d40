//! The pure engine: scan model, spline, edge detection, fitting, transforms,
//! metrics and the simulator. No IO, no HTTP, no database, no async.

pub mod calib;
pub mod fit;
pub mod geom;
pub mod metrics;
pub mod paper;
pub mod pose;
pub mod prob;
pub mod scan;
pub mod sim;
pub mod spline;
pub mod study;
pub mod transform;

use nalgebra::Matrix3;
pub use pose::{MountCorrection, PosePrior, PoseSigmas, UncertaintyBudget, UncertaintySource};
pub use scan::{AngleDirection, Rotation, Scan, ScanError, ScanLimits, SensorPose};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// Fuse every layer and rotation, sub-step edges, circle fit (default).
    #[default]
    Fit,
    /// The seed paper's method, reproduced faithfully.
    Paper,
}

impl Method {
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Fit => "fit",
            Method::Paper => "paper",
        }
    }
}

/// A reference plane for the yaw correction (paper eq. 9, generalised).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// Scan angles where the foot of the perpendicular is searched for.
    pub window_deg: (f64, f64),
    /// Where the foot is seen with the nominal yaw.
    pub ideal_deg: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct LocateConfig {
    pub method: Method,
    /// Scan-angle window that holds the port; `None` searches all around.
    pub window_deg: Option<(f64, f64)>,
    /// Nominal port radius: a prior for the fit and a check on what is found.
    pub radius_mm: Option<f64>,
    pub reference: Option<Reference>,
    /// What the confidence refers to: P(|error| <= tolerance).
    pub tolerance_mm: f64,
    /// The rig's mounting correction (a calibration), applied to every
    /// located centre (src/engine/pose.rs has the transform).
    pub mount: Option<MountCorrection>,
    /// What is known about the pose's error; `None`: the sigmas the scan's
    /// sensor declares.
    pub pose_prior: Option<PosePrior>,
    pub limits: ScanLimits,
    pub paper: paper::PaperParams,
    pub fit: fit::FitParams,
}

impl LocateConfig {
    /// The pose prior in force.
    pub fn prior_for(&self, sensor: &SensorPose) -> PosePrior {
        self.pose_prior
            .clone()
            .unwrap_or(PosePrior::Independent(sensor.sigmas()))
    }
}

impl Default for LocateConfig {
    fn default() -> Self {
        LocateConfig {
            method: Method::Fit,
            window_deg: None,
            radius_mm: None,
            reference: None,
            tolerance_mm: 5.0,
            mount: None,
            pose_prior: None,
            limits: ScanLimits::default(),
            paper: paper::PaperParams::default(),
            fit: fit::FitParams::default(),
        }
    }
}

/// An edge point of the port, in world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct EdgePoint {
    pub x_mm: f64,
    pub y_mm: f64,
    pub z_mm: f64,
    /// The scan angle at which the edge lies, and the wall's range there.
    pub angle_deg: f64,
    pub distance_mm: f64,
    /// 1-sigma of the edge's placement along the wall.
    pub sigma_mm: f64,
    /// False when the circle fit rejected it as an outlier.
    pub used: bool,
}

/// A paper target section: the flat layer next to the first or last layer
/// that sees the port, whose point is the one recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetSection {
    pub layer_index: usize,
    pub hole_layer_index: usize,
    pub z_mm: f64,
    pub angle_deg: f64,
    pub distance_mm: f64,
    pub points_in_hole: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct PaperDiagnostics {
    pub bottom: TargetSection,
    pub top: TargetSection,
    pub reference_layer_z_mm: f64,
    pub beta_deg: f64,
    pub theta_deg: f64,
    pub window_deg: (f64, f64),
    pub layers: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FitDiagnostics {
    pub layers: usize,
    pub rotations: usize,
    pub samples: usize,
    pub candidates: usize,
    pub wall_distance_mm: f64,
    pub wall_sigma_mm: f64,
    pub wall_inliers: usize,
    pub reference_beta_deg: Option<f64>,
    pub reference_sigma_deg: Option<f64>,
    pub circle_rms_mm: f64,
    pub chi2_per_dof: f64,
    pub edge_points: usize,
    pub outliers: usize,
    pub rows_with_edges: usize,
    pub iterations: usize,
    /// The port's scan-angle span found (degrees).
    pub port_angle_deg: (f64, f64),
    pub unconstrained_radius_mm: Option<f64>,
}

/// A located centre in the scanner frame S (src/engine/pose.rs), before
/// any pose term: what a calibration estimator works from.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorFrameCentre {
    /// The planar point q = (qx, qy) in S (mm).
    pub q_mm: [f64; 2],
    /// The slide height of the centre (mm).
    pub z_c_mm: f64,
    /// The fit's own covariance of (qx, qy, z_c) in S (mm²): edges, circle
    /// and wall, without the yaw, tilt or position of the pose.
    pub covariance: Matrix3<f64>,
}

/// The located port.
#[derive(Debug, Clone, PartialEq)]
pub struct Location {
    pub method: Method,
    pub center_mm: [f64; 3],
    pub radius_mm: f64,
    pub radius_sigma_mm: f64,
    /// Unit normal of the port plane, towards the sensor.
    pub normal: [f64; 3],
    /// Covariance of the centre in world coordinates (mm^2).
    pub covariance: Matrix3<f64>,
    /// 1-sigma of the centre along its worst axis in the port plane.
    pub uncertainty_mm: f64,
    /// P(|true centre - centre| <= tolerance_mm) under the error model.
    pub confidence: f64,
    pub tolerance_mm: f64,
    pub edge_points: Vec<EdgePoint>,
    pub sensor_yaw_deg: f64,
    pub yaw_correction_deg: f64,
    /// The centre in S with its fit covariance (the fit method).
    pub sensor_frame: Option<SensorFrameCentre>,
    /// The world covariance split by source (the fit method).
    pub uncertainty: Option<UncertaintyBudget>,
    pub fit: Option<FitDiagnostics>,
    pub paper: Option<PaperDiagnostics>,
}

/// Why no port was found. Each is a definite answer, not a failure.
#[derive(Debug, Clone, PartialEq)]
pub enum NotFound {
    /// Nothing in the scan looks like a hole in a wall.
    NoCandidate,
    /// A hole, but its top or bottom lies outside the scanned heights.
    OutsideScannedHeights,
    /// A hole touching the edge of the port window.
    OutsideWindow,
    /// Something hole-like that is not a round port of the expected size.
    NotAPort(String),
    /// More than one port-like hole, and no way to tell which is meant.
    Ambiguous(usize),
    TooFewLayers,
    /// The paper's screening found no pair of target sections.
    NoEdges,
}

impl std::fmt::Display for NotFound {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NotFound::NoCandidate => write!(f, "no hole in a wall was seen in the scan"),
            NotFound::OutsideScannedHeights => {
                write!(
                    f,
                    "a hole was seen, but its top or bottom lies outside the scanned heights"
                )
            }
            NotFound::OutsideWindow => write!(
                f,
                "a hole was seen, but it is not wholly inside the port window"
            ),
            NotFound::NotAPort(why) => {
                write!(f, "a hole was seen, but it is not a round port: {why}")
            }
            NotFound::Ambiguous(n) => write!(
                f,
                "{n} port-like holes were seen; give a port window to choose"
            ),
            NotFound::TooFewLayers => write!(f, "too few layers to see a port"),
            NotFound::NoEdges => write!(f, "the edge screening found no pair of target sections"),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum LocateError {
    InvalidScan(ScanError),
    /// An option of the request that cannot work (path below the request root).
    InvalidConfig {
        path: String,
        message: String,
    },
    PortNotFound(NotFound),
    ReferenceNotFound(String),
}

impl std::fmt::Display for LocateError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LocateError::InvalidScan(e) => write!(f, "invalid scan at {e}"),
            LocateError::InvalidConfig { path, message } => write!(f, "{path}: {message}"),
            LocateError::PortNotFound(n) => write!(f, "port not found: {n}"),
            LocateError::ReferenceNotFound(m) => write!(f, "reference plane not found: {m}"),
        }
    }
}

impl std::error::Error for LocateError {}

fn check_config(cfg: &LocateConfig) -> Result<(), LocateError> {
    let bad = |path: &str, message: &str| {
        Err(LocateError::InvalidConfig {
            path: path.to_string(),
            message: message.to_string(),
        })
    };
    if !(cfg.tolerance_mm.is_finite() && cfg.tolerance_mm > 0.0 && cfg.tolerance_mm <= 1000.0) {
        return bad("/tolerance_mm", "must be a number in (0, 1000]");
    }
    if let Some(r) = cfg.radius_mm {
        if !(r.is_finite() && r > 0.5 && r <= 2000.0) {
            return bad("/port/radius_mm", "must be a number in (0.5, 2000]");
        }
    }
    let window_ok = |(a, b): (f64, f64)| {
        a.is_finite()
            && b.is_finite()
            && (0.0..=360.0).contains(&a)
            && (0.0..=360.0).contains(&b)
            && b - a >= 2.0
    };
    if let Some(w) = cfg.window_deg {
        if !window_ok(w) {
            return bad(
                "/port/window_deg",
                "must be [lo, hi] with 0 <= lo, hi <= 360 and hi - lo >= 2",
            );
        }
    }
    if let Some(r) = cfg.reference {
        if !window_ok(r.window_deg) {
            return bad(
                "/reference/window_deg",
                "must be [lo, hi] with 0 <= lo, hi <= 360 and hi - lo >= 2",
            );
        }
        if !(r.ideal_deg.is_finite() && (0.0..=360.0).contains(&r.ideal_deg)) {
            return bad("/reference/ideal_deg", "must be an angle in [0, 360]");
        }
    }
    if let Some(m) = &cfg.mount {
        if let Some(f) = m.invalid_field() {
            return bad(
                &format!("/calibration/correction/{f}"),
                "must be a finite number within the range of a mounting error",
            );
        }
    }
    if let Some(PosePrior::Calibrated {
        covariance,
        residual,
    }) = &cfg.pose_prior
    {
        let covariance: &nalgebra::Matrix6<f64> = covariance;
        let symmetric = (covariance - covariance.transpose()).abs().max()
            <= 1e-9 * covariance.abs().max().max(1e-300);
        let finite = covariance.iter().all(|v| v.is_finite());
        let psd = finite
            && covariance
                .symmetric_eigen()
                .eigenvalues
                .iter()
                .all(|&l| l >= -1e-9 * covariance.abs().max());
        if !(symmetric && psd) {
            return bad(
                "/calibration/covariance",
                "must be a finite, symmetric, positive semi-definite 6x6 matrix",
            );
        }
        for (f, v, lim) in [
            ("yaw_sigma_deg", residual.yaw_sigma_deg, 30.0),
            ("tilt_sigma_deg", residual.tilt_sigma_deg, 10.0),
            ("position_sigma_mm", residual.position_sigma_mm, 100.0),
        ] {
            if !(v.is_finite() && (0.0..=lim).contains(&v)) {
                return bad(
                    &format!("/calibration/residual/{f}"),
                    &format!("must be between 0 and {lim}"),
                );
            }
        }
    }
    if cfg.paper.jump_mm <= 0.0 || cfg.paper.flat_mm <= 0.0 {
        return bad("/paper", "thresholds must be positive");
    }
    Ok(())
}

/// Locates the port. Validates the scan and the configuration itself, so it
/// never panics on any input: every outcome is a value.
pub fn locate(scan: &Scan, cfg: &LocateConfig) -> Result<Location, LocateError> {
    scan.validate(&cfg.limits)
        .map_err(LocateError::InvalidScan)?;
    check_config(cfg)?;
    match cfg.method {
        Method::Paper => paper::locate(
            scan,
            cfg.window_deg,
            cfg.reference,
            cfg.tolerance_mm,
            &cfg.paper,
        ),
        Method::Fit => fit::locate(scan, cfg),
    }
}
