//! Bays at the API boundary: what a bay is made of (its DTOs), what it gives
//! a locate (sensor, settings, calibration) and how a calibration run's
//! located positions become a correction. No axum and no storage calls here:
//! the adapters fetch the bay and hand it in.
//!
//! # How the frames compose through a bay
//!
//! A locate through a bay uses the request's `scan.sensor` (the nominal pose
//! at this slide position) or else the bay's `sensor`. The bay's applied,
//! non-stale calibration then sits on top of that nominal pose as the
//! mounting correction θ = (dx, dy, dz, dyaw, pitch, roll) of
//! `src/engine/pose.rs`, in the scanner's own frame, and its covariance
//! replaces the uncalibrated pose sigmas ([`RESIDUAL_SIGMAS`] remain).

use super::dto::*;
use crate::engine::calib::{self, CalibConfig, CalibError, Observation, Param};
use crate::engine::pose::{MountCorrection, PosePrior, PoseSigmas};
use crate::engine::{self, LocateConfig, ScanLimits};
use crate::jobs::PositionError;
use crate::problem::{Kind, Problem};
use crate::storage::BayRecord;
use nalgebra::{Matrix3, Matrix6, Vector3};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// What a bay id looks like.
pub const BAY_ID_PATTERN: &str = "^[a-z0-9][a-z0-9-]{0,62}$";
/// Longest `description`, in characters.
pub const MAX_DESCRIPTION: usize = 1000;
/// The fewest positions a calibration is submitted with.
pub const MIN_CALIBRATION_POSITIONS: usize = 3;

/// What remains of the pose's uncertainty once a bay is calibrated: the
/// slide's play between positions and drift since the calibration
/// (0.05° of yaw, 0.03° of tilt, 0.1 mm of position: an A1 on a
/// guided slide repeats to about that).
pub const RESIDUAL_SIGMAS: PoseSigmas = PoseSigmas {
    yaw_sigma_deg: 0.05,
    tilt_sigma_deg: 0.03,
    position_sigma_mm: 0.1,
};

/// Whether `id` is a bay id (`[a-z0-9][a-z0-9-]{0,62}`).
pub fn is_bay_id(id: &str) -> bool {
    let b = id.as_bytes();
    !b.is_empty()
        && b.len() <= 63
        && (b[0].is_ascii_lowercase() || b[0].is_ascii_digit())
        && b.iter()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || *c == b'-')
}

/// A 400 naming the path or query parameter `name` unless `id` is a bay id.
pub fn check_bay_param(name: &str, id: &str) -> Result<(), Problem> {
    if is_bay_id(id) {
        Ok(())
    } else {
        Err(Problem::param(
            Kind::InvalidParameter,
            name,
            format!(
                "{id:?} is not a bay id: 1 to 63 lower-case letters, digits and '-', starting with a letter or digit"
            ),
        ))
    }
}

/// A 422 at `pointer` unless `id` is a bay id (a `bay` field in a body).
pub fn check_bay_field(pointer: &str, id: &str) -> Result<(), Problem> {
    if is_bay_id(id) {
        Ok(())
    } else {
        Err(Problem::at(
            Kind::ValidationFailed,
            pointer,
            format!("{id:?} is not a bay id: 1 to 63 lower-case letters, digits and '-'"),
        ))
    }
}

/// `PUT /v1/bays/{bay_id}`: one loading bay's rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BayIn {
    /// The scanner's nominal pose, as in a scan. Replacing it marks the
    /// bay's calibration stale.
    pub sensor: SensorDto,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub port: Option<PortDto>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<ReferenceDto>,
    /// What `confidence` refers to (default 5 mm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tolerance_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<MethodDto>,
    /// Tunables of method "paper".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paper: Option<PaperOptionsDto>,
    /// How a PLC addresses the bay over Modbus (1–65535), unique among bays.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 65535)]
    pub plc_number: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

impl BayIn {
    /// The locate settings the bay gives.
    pub fn options(&self) -> LocateOptions {
        LocateOptions {
            method: self.method,
            port: self.port.clone(),
            reference: self.reference.clone(),
            tolerance_mm: self.tolerance_mm,
            paper: self.paper.clone(),
        }
    }

    /// Checks the settings as a locate would, with pointers into the body.
    pub fn validate(&self, limits: ScanLimits) -> Result<Option<u16>, Problem> {
        let plc = match self.plc_number {
            None => None,
            Some(n) => match u16::try_from(n) {
                Ok(n) if n >= 1 => Some(n),
                _ => {
                    return Err(Problem::at(
                        Kind::ValidationFailed,
                        "/plc_number",
                        format!("must be 1 to 65535, got {n}"),
                    ))
                }
            },
        };
        if let Some(d) = &self.description {
            if d.chars().count() > MAX_DESCRIPTION {
                return Err(Problem::at(
                    Kind::ValidationFailed,
                    "/description",
                    format!("at most {MAX_DESCRIPTION} characters"),
                ));
            }
        }
        let probe = engine::Scan {
            sensor: engine::SensorPose::from(&self.sensor),
            rotations: vec![engine::Rotation {
                z_mm: 0.0,
                angle_deg: vec![0.0],
                distance_mm: vec![0.0],
                quality: None,
            }],
        };
        probe.validate(&limits).map_err(|e| {
            let segs: Vec<&str> = e.path.iter().map(String::as_str).collect();
            Problem::at(
                Kind::ValidationFailed,
                format!("/{}", segs.join("/")),
                super::wording::scrub(&e.message),
            )
        })?;
        let cfg = super::engine_config(&self.options(), limits);
        if let Err(e @ engine::LocateError::InvalidConfig { .. }) = engine::locate(&probe, &cfg) {
            return Err(super::problem_of(&e));
        }
        Ok(plc)
    }
}

/// A mounting correction in API units, in the scanner's own frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CorrectionDto {
    pub dx_mm: f64,
    pub dy_mm: f64,
    pub dz_mm: f64,
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
}

impl From<MountCorrection> for CorrectionDto {
    fn from(m: MountCorrection) -> Self {
        CorrectionDto {
            dx_mm: m.dx_mm,
            dy_mm: m.dy_mm,
            dz_mm: m.dz_mm,
            yaw_deg: m.yaw_deg,
            pitch_deg: m.pitch_deg,
            roll_deg: m.roll_deg,
        }
    }
}

impl From<CorrectionDto> for MountCorrection {
    fn from(c: CorrectionDto) -> Self {
        MountCorrection {
            dx_mm: c.dx_mm,
            dy_mm: c.dy_mm,
            dz_mm: c.dz_mm,
            yaw_deg: c.yaw_deg,
            pitch_deg: c.pitch_deg,
            roll_deg: c.roll_deg,
        }
    }
}

/// The calibration a bay has applied, as the bay stores it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AppliedCalibration {
    pub id: String,
    /// The bay's sensor revision it was measured at.
    pub sensor_revision: u64,
    pub correction: CorrectionDto,
    pub sigma: CorrectionDto,
    /// Covariance of the correction over (dx, dy, dz [mm], dyaw, pitch,
    /// roll [rad]), row-major 6×6.
    pub covariance: Vec<f64>,
}

impl AppliedCalibration {
    fn covariance(&self) -> Option<Matrix6<f64>> {
        (self.covariance.len() == 36).then(|| Matrix6::from_row_slice(&self.covariance))
    }
}

/// A bay's calibration in its answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BayCalibrationOut {
    pub id: String,
    /// `applied`, or `stale` when the bay's sensor pose was replaced since.
    pub state: CalibrationStateDto,
    pub correction: CorrectionDto,
    /// 1-sigma of each part of the correction.
    pub sigma: CorrectionDto,
}

/// A stored bay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BayOut {
    pub id: String,
    /// 1 when created; each change (a replacement, an applied calibration) adds one.
    pub revision: u64,
    /// RFC 3339.
    pub created_at: String,
    pub updated_at: String,
    /// The settings as last PUT (see `BayIn`).
    pub sensor: SensorDto,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub port: Option<PortDto>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<ReferenceDto>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tolerance_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<MethodDto>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paper: Option<PaperOptionsDto>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plc_number: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// The applied calibration (or the stale one); null when none.
    #[schema(required = true)]
    pub calibration: Option<BayCalibrationOut>,
}

/// `GET /v1/bays`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BayList {
    /// Every bay, by id.
    pub items: Vec<BayOut>,
}

fn rfc3339(t: time::OffsetDateTime) -> String {
    t.format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_default()
}

/// A stored bay, read back: its settings and calibration, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedBay {
    pub id: String,
    pub revision: u64,
    pub sensor_revision: u64,
    pub created_at: time::OffsetDateTime,
    pub updated_at: time::OffsetDateTime,
    pub settings: BayIn,
    pub calibration: Option<AppliedCalibration>,
    pub stale: bool,
}

impl ResolvedBay {
    pub fn from_record(r: &BayRecord) -> Result<ResolvedBay, Problem> {
        let corrupt = |what: &str, e: serde_json::Error| {
            Problem::new(
                Kind::Internal,
                format!("bay {:?}: its stored {what} cannot be read: {e}", r.id),
            )
        };
        let settings: BayIn =
            serde_json::from_value(r.settings.clone()).map_err(|e| corrupt("settings", e))?;
        let calibration = r
            .calibration
            .clone()
            .map(serde_json::from_value::<AppliedCalibration>)
            .transpose()
            .map_err(|e| corrupt("calibration", e))?;
        Ok(ResolvedBay {
            id: r.id.clone(),
            revision: r.revision,
            sensor_revision: r.sensor_revision,
            created_at: r.created_at,
            updated_at: r.updated_at,
            stale: r.calibration_is_stale(),
            settings,
            calibration,
        })
    }

    pub fn out(&self) -> BayOut {
        let s = self.settings.clone();
        BayOut {
            id: self.id.clone(),
            revision: self.revision,
            created_at: rfc3339(self.created_at),
            updated_at: rfc3339(self.updated_at),
            sensor: s.sensor,
            port: s.port,
            reference: s.reference,
            tolerance_mm: s.tolerance_mm,
            method: s.method,
            paper: s.paper,
            plc_number: s.plc_number,
            description: s.description,
            calibration: self.calibration.as_ref().map(|c| BayCalibrationOut {
                id: c.id.clone(),
                state: if self.stale {
                    CalibrationStateDto::Stale
                } else {
                    CalibrationStateDto::Applied
                },
                correction: c.correction,
                sigma: c.sigma,
            }),
        }
    }

    /// The bay's settings with the request's fields over them.
    pub fn options_over(&self, req: &LocateOptions) -> LocateOptions {
        let bay = self.settings.options();
        LocateOptions {
            method: req.method.or(bay.method),
            port: req.port.clone().or(bay.port),
            reference: req.reference.clone().or(bay.reference),
            tolerance_mm: req.tolerance_mm.or(bay.tolerance_mm),
            paper: req.paper.clone().or(bay.paper),
        }
    }

    /// Puts the calibration into `cfg` when it applies (method fit, not
    /// stale), and says what was done.
    pub fn apply(&self, cfg: &mut LocateConfig) -> CalibrationStateDto {
        let Some(c) = &self.calibration else {
            return CalibrationStateDto::None;
        };
        if self.stale {
            return CalibrationStateDto::Stale;
        }
        if cfg.method != engine::Method::Fit {
            // the paper's method is reproduced as published: no calibration
            return CalibrationStateDto::None;
        }
        let Some(cov) = c.covariance() else {
            return CalibrationStateDto::None;
        };
        cfg.mount = Some(c.correction.into());
        cfg.pose_prior = Some(PosePrior::Calibrated {
            covariance: Box::new(cov),
            residual: RESIDUAL_SIGMAS,
        });
        CalibrationStateDto::Applied
    }

    fn bay_ref(&self, state: CalibrationStateDto) -> BayRefDto {
        BayRefDto {
            id: self.id.clone(),
            revision: self.revision,
            calibration_id: self.calibration.as_ref().map(|c| c.id.clone()),
            calibration_state: state,
        }
    }
}

/// Locates `scan` with `opts` (already merged over the bay's), applying the
/// bay's calibration: the one locate path of every face (HTTP, jobs, PLC).
pub fn locate_through(
    scan: &engine::Scan,
    opts: &LocateOptions,
    limits: ScanLimits,
    bay: Option<&ResolvedBay>,
) -> Result<LocateResponse, Problem> {
    let mut cfg = super::engine_config(opts, limits);
    let state = bay.map(|b| b.apply(&mut cfg));
    let t = std::time::Instant::now();
    let loc = engine::locate(scan, &cfg).map_err(|e| super::problem_of(&e))?;
    let engine_us = t.elapsed().as_micros() as u64;
    let mut r = super::response(scan, loc, engine_us);
    r.bay = bay.zip(state).map(|(b, s)| b.bay_ref(s));
    Ok(r)
}

// ---------------------------------------------------------------------------
// Calibration runs.

/// One known-truth position of a calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationPositionIn {
    pub label: String,
    /// An inline scan (its sensor defaults to the bay's)...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan: Option<ScanDto>,
    /// ...or a stored capture.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capture_id: Option<String>,
    /// The port's true centre in the world frame, measured (mm).
    pub truth_mm: Point3,
}

/// `POST /v1/bays/{bay_id}/calibrations`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationIn {
    /// At least 3, at most 32 positions, varying in x and in range.
    pub positions: Vec<CalibrationPositionIn>,
    /// Apply the correction to the bay when the calibration succeeds (default true).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub apply: Option<bool>,
    /// 1-sigma of each truth's measurement per axis (default 0.05 mm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth_sigma_mm: Option<f64>,
}

/// The job a calibration runs as (its request on the durable queue): the
/// bay's settings frozen at submission.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationJob {
    /// Always `"calibration"`.
    pub kind: String,
    pub bay: String,
    pub bay_revision: u64,
    pub sensor_revision: u64,
    pub apply: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth_sigma_mm: Option<f64>,
    pub settings: BayIn,
    pub positions: Vec<CalibrationPositionIn>,
}

impl CalibrationJob {
    pub const KIND: &'static str = "calibration";

    /// The job request of a calibration of `bay`, checked.
    pub fn new(
        bay: &ResolvedBay,
        req: CalibrationIn,
        limits: ScanLimits,
    ) -> Result<CalibrationJob, Problem> {
        let n = req.positions.len();
        if !(MIN_CALIBRATION_POSITIONS..=super::jobs::MAX_POSITIONS).contains(&n) {
            return Err(Problem::at(
                Kind::ValidationFailed,
                "/positions",
                format!(
                    "give {MIN_CALIBRATION_POSITIONS} to {} positions (got {n}): fewer cannot tell the correction from the noise",
                    super::jobs::MAX_POSITIONS
                ),
            ));
        }
        if let Some(s) = req.truth_sigma_mm {
            if !(s.is_finite() && s > 0.0 && s <= 10.0) {
                return Err(Problem::at(
                    Kind::ValidationFailed,
                    "/truth_sigma_mm",
                    "must be more than 0 and at most 10 mm",
                ));
            }
        }
        for (i, p) in req.positions.iter().enumerate() {
            let t = p.truth_mm;
            if ![t.x, t.y, t.z].iter().all(|v| v.is_finite()) {
                return Err(Problem::at(
                    Kind::ValidationFailed,
                    format!("/positions/{i}/truth_mm"),
                    "must be finite",
                ));
            }
            match (&p.scan, &p.capture_id) {
                (Some(_), Some(_)) | (None, None) => {
                    return Err(Problem::at(
                        Kind::ValidationFailed,
                        format!("/positions/{i}"),
                        "give exactly one of scan and capture_id",
                    ))
                }
                (Some(s), None) => {
                    let pointer = format!("/positions/{i}/scan");
                    let scan = s.clone().into_scan(Some(&bay.settings.sensor), &pointer)?;
                    scan.validate(&limits).map_err(|e| {
                        Problem::at(
                            Kind::ValidationFailed,
                            format!("{pointer}/{}", e.path.join("/")),
                            e.message,
                        )
                    })?;
                }
                _ => {}
            }
        }
        Ok(CalibrationJob {
            kind: Self::KIND.into(),
            bay: bay.id.clone(),
            bay_revision: bay.revision,
            sensor_revision: bay.sensor_revision,
            apply: req.apply.unwrap_or(true),
            truth_sigma_mm: req.truth_sigma_mm,
            settings: bay.settings.clone(),
            positions: req.positions,
        })
    }

    /// The bay as it was when the calibration was submitted, without a
    /// calibration: positions are located on the nominal pose.
    pub fn nominal_bay(&self) -> ResolvedBay {
        ResolvedBay {
            id: self.bay.clone(),
            revision: self.bay_revision,
            sensor_revision: self.sensor_revision,
            created_at: time::OffsetDateTime::UNIX_EPOCH,
            updated_at: time::OffsetDateTime::UNIX_EPOCH,
            settings: self.settings.clone(),
            calibration: None,
            stale: false,
        }
    }

    /// Whether a job request is a calibration's.
    pub fn is_calibration(request: &serde_json::Value) -> bool {
        request.get("kind").and_then(|k| k.as_str()) == Some(Self::KIND)
    }

    /// The locate options of its positions: the bay's, with method fit (a
    /// calibration is estimated from the fit's scanner-frame centres).
    pub fn options(&self) -> LocateOptions {
        LocateOptions {
            method: Some(MethodDto::Fit),
            ..self.settings.options()
        }
    }
}

/// The residual figures of a calibration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ResidualDto {
    pub rms: f64,
    pub max: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ResidualsDto {
    /// Each position located on the nominal pose, against its truth (mm).
    pub before: ResidualDto,
    /// With the correction (mm).
    pub after: ResidualDto,
    /// Each position predicted by a correction estimated without it (mm).
    pub leave_one_out: ResidualDto,
}

/// One position of a calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CalibrationPositionOut {
    pub label: String,
    /// `found`, `not_found` or `failed`.
    pub status: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error_before_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error_after_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error_left_out_mm: Option<f64>,
    /// The stored result of locating this position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result_id: Option<String>,
    /// Where the port was found on the nominal pose, and the truth (world, mm):
    /// what the plot draws.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub located_mm: Option<Point3>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub corrected_mm: Option<Point3>,
    pub truth_mm: Point3,
}

/// What a calibration run computed (the `calibration` member of its job's result).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationOutcome {
    pub succeeded: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub correction: Option<CorrectionDto>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<CorrectionDto>,
    /// Row-major 6×6 over (dx, dy, dz [mm], dyaw, pitch, roll [rad]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub covariance: Vec<f64>,
    #[serde(default)]
    pub fixed: Vec<String>,
    #[serde(default)]
    pub measured_per_scan: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residuals_mm: Option<ResidualsDto>,
    pub positions: Vec<CalibrationPositionOut>,
    /// Whether the run applied it to the bay.
    pub applied: bool,
    /// Why it was not applied although it succeeded (the bay changed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub not_applied_because: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<Problem>,
}

impl CalibrationOutcome {
    /// The document a bay stores when this is applied.
    pub fn applied(&self, id: &str, sensor_revision: u64) -> Option<AppliedCalibration> {
        Some(AppliedCalibration {
            id: id.to_string(),
            sensor_revision,
            correction: self.correction?,
            sigma: self.sigma?,
            covariance: self.covariance.clone(),
        })
        .filter(|_| self.succeeded && self.covariance.len() == 36)
    }
}

fn failed(positions: Vec<CalibrationPositionOut>, p: Problem) -> CalibrationOutcome {
    CalibrationOutcome {
        succeeded: false,
        correction: None,
        sigma: None,
        covariance: Vec::new(),
        fixed: Vec::new(),
        measured_per_scan: Vec::new(),
        residuals_mm: None,
        positions,
        applied: false,
        not_applied_because: None,
        error: Some(p),
    }
}

/// The observation a located position gives the estimator.
fn observation(body: &LocateResponse, truth: Point3) -> Option<Observation> {
    let sf = &body.diagnostics.fit.as_ref()?.sensor_frame;
    let c = sf.covariance_mm2;
    Some(Observation {
        x_mm: sf.sensor_x_mm,
        y_mm: sf.sensor_y_mm,
        yaw_deg: body.sensor_yaw_deg,
        yaw_measured: sf.yaw_measured,
        q_mm: sf.q_mm,
        z_c_mm: sf.z_c_mm,
        cov_s: Matrix3::from_fn(|i, j| c[i][j]),
        truth_mm: Vector3::new(truth.x, truth.y, truth.z),
    })
}

/// Estimates the correction from a calibration job's located positions
/// (`outcomes`, in order, as the job runner recorded them). Pure.
pub fn calibrate(
    job: &CalibrationJob,
    outcomes: &[Result<serde_json::Value, PositionError>],
) -> CalibrationOutcome {
    let mut positions = Vec::with_capacity(job.positions.len());
    let mut obs = Vec::with_capacity(job.positions.len());
    let mut first_bad: Option<Problem> = None;
    for (i, p) in job.positions.iter().enumerate() {
        let mut out = CalibrationPositionOut {
            label: p.label.clone(),
            status: "failed".into(),
            error_before_mm: None,
            error_after_mm: None,
            error_left_out_mm: None,
            result_id: None,
            located_mm: None,
            corrected_mm: None,
            truth_mm: p.truth_mm,
        };
        let bad = |why: String| {
            Problem::at(
                Kind::CalibrationFailed,
                format!("/positions/{i}"),
                format!("position {:?} (index {i}): {why}", p.label),
            )
        };
        match outcomes.get(i) {
            Some(Ok(v)) => match serde_json::from_value::<LocateResponse>(v.clone()) {
                Ok(body) => {
                    out.result_id = body.result_id.clone();
                    out.located_mm = Some(body.center_mm);
                    match observation(&body, p.truth_mm) {
                        Some(o) => {
                            out.status = "found".into();
                            obs.push(o);
                        }
                        None => {
                            first_bad.get_or_insert(bad(
                                "its locate gave no scanner-frame centre".into()
                            ));
                        }
                    }
                }
                Err(e) => {
                    first_bad.get_or_insert(bad(format!("its locate answer cannot be read: {e}")));
                }
            },
            Some(Err(PositionError::NotFound(v))) => {
                out.status = "not_found".into();
                out.result_id = v
                    .get("result_id")
                    .and_then(|r| r.as_str())
                    .map(String::from);
                let why = v
                    .get("detail")
                    .and_then(|d| d.as_str())
                    .unwrap_or("no port");
                first_bad.get_or_insert(bad(format!("the port was not found ({why})")));
            }
            Some(Err(PositionError::Invalid(v))) => {
                let why = v
                    .get("detail")
                    .and_then(|d| d.as_str())
                    .unwrap_or("invalid");
                first_bad.get_or_insert(bad(format!("it could not be located: {why}")));
            }
            Some(Err(PositionError::Transient(m))) => {
                first_bad.get_or_insert(bad(format!("it could not be located: {m}")));
            }
            None => {
                first_bad.get_or_insert(bad("it was not located (the run was cut short)".into()));
            }
        }
        positions.push(out);
    }
    if let Some(p) = first_bad {
        return failed(positions, p);
    }
    let cfg = CalibConfig {
        truth_sigma_mm: job
            .truth_sigma_mm
            .unwrap_or(CalibConfig::default().truth_sigma_mm),
        ..CalibConfig::default()
    };
    let cal = match calib::calibrate(&obs, &cfg) {
        Ok(c) => c,
        Err(e) => {
            let pointer = match &e {
                CalibError::InvalidPosition { index, .. }
                | CalibError::PositionUnexplained { index, .. } => format!("/positions/{index}"),
                _ => "/positions".to_string(),
            };
            let detail = match &e {
                CalibError::InvalidPosition { index, .. }
                | CalibError::PositionUnexplained { index, .. } => {
                    let label = job.positions.get(*index).map_or("", |p| p.label.as_str());
                    let text = e.to_string();
                    let why = text
                        .strip_prefix(&format!("position {index}: "))
                        .unwrap_or(&text);
                    format!("position {label:?}: {why}")
                }
                _ => e.to_string(),
            };
            return failed(
                positions,
                Problem::at(Kind::CalibrationFailed, pointer, detail),
            );
        }
    };
    let theta = cal.correction.params();
    for ((out, o), r) in positions.iter_mut().zip(&obs).zip(&cal.positions) {
        out.error_before_mm = Some(r.error_before_mm);
        out.error_after_mm = Some(r.error_after_mm);
        out.error_left_out_mm = Some(r.error_left_out_mm);
        let (p, _, _) = calib::world_point(o, &theta);
        out.corrected_mm = Some(Point3 {
            x: p.x,
            y: p.y,
            z: p.z,
        });
    }
    let names = |v: &[Param]| v.iter().map(|p| p.as_str().to_string()).collect::<Vec<_>>();
    let stats = |s: calib::ResidualStats| ResidualDto {
        rms: s.rms_mm,
        max: s.max_mm,
    };
    CalibrationOutcome {
        succeeded: true,
        correction: Some(cal.correction.into()),
        sigma: Some(cal.sigma().into()),
        covariance: (0..36).map(|k| cal.covariance[(k / 6, k % 6)]).collect(),
        fixed: names(&cal.fixed),
        measured_per_scan: names(&cal.measured_per_scan),
        residuals_mm: Some(ResidualsDto {
            before: stats(cal.before),
            after: stats(cal.after),
            leave_one_out: stats(cal.leave_one_out),
        }),
        positions,
        applied: false,
        not_applied_because: None,
        error: None,
    }
}

/// A calibration's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum CalibrationStatusDto {
    Queued,
    Running,
    Succeeded,
    /// Not computed (a position not found, residuals unexplained, the
    /// run failed or was cancelled): never applied.
    Failed,
}

/// `GET /v1/bays/{bay_id}/calibrations/{id}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CalibrationOut {
    /// The calibration's id (the id of the job it runs as).
    pub id: String,
    pub bay_id: String,
    pub status: CalibrationStatusDto,
    pub created_at: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub finished_at: Option<String>,
    /// The bay's revision and sensor revision it was submitted at.
    pub bay_revision: u64,
    pub sensor_revision: u64,
    /// The estimated correction of the scanner's pose, in its own frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub correction: Option<CorrectionDto>,
    /// 1-sigma of each part.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<CorrectionDto>,
    /// The parameters these positions cannot observe, held at 0 with their prior sigma.
    pub fixed: Vec<String>,
    /// Measured by each scan's reference window instead (the yaw).
    pub measured_per_scan: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residuals_mm: Option<ResidualsDto>,
    pub positions: Vec<CalibrationPositionOut>,
    /// Whether the bay applies this calibration now.
    pub applied: bool,
    /// The bay's sensor pose was replaced after this calibration: it can no
    /// longer be applied.
    pub stale: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub not_applied_because: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<Problem>,
}

/// `GET /v1/bays/{bay_id}/calibrations`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CalibrationList {
    /// Newest first.
    pub items: Vec<CalibrationOut>,
}

/// `202` of `POST /v1/bays/{bay_id}/calibrations`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CalibrationAccepted {
    pub id: String,
    pub status: CalibrationStatusDto,
    /// Where to poll.
    pub location: String,
}

/// The calibration a job record holds, with the bay as it is now.
pub fn calibration_out(
    job: &crate::storage::JobRecord,
    bay: Option<&ResolvedBay>,
) -> Result<CalibrationOut, Problem> {
    use crate::storage::JobStatus;
    let req: CalibrationJob = serde_json::from_value(job.request.clone()).map_err(|e| {
        Problem::new(
            Kind::Internal,
            format!("calibration {}: its request cannot be read: {e}", job.id),
        )
    })?;
    let outcome: Option<CalibrationOutcome> = job
        .result
        .as_ref()
        .and_then(|r| r.get("calibration"))
        .and_then(|c| serde_json::from_value(c.clone()).ok());
    let status = match (job.status, &outcome) {
        (JobStatus::Queued, _) => CalibrationStatusDto::Queued,
        (JobStatus::Running, _) => CalibrationStatusDto::Running,
        (JobStatus::Succeeded, Some(o)) if o.succeeded => CalibrationStatusDto::Succeeded,
        _ => CalibrationStatusDto::Failed,
    };
    let error = match (&outcome, status) {
        (Some(o), _) if o.error.is_some() => o.error.clone(),
        (_, CalibrationStatusDto::Failed) => Some(Problem::new(
            Kind::CalibrationFailed,
            job.last_error
                .as_ref()
                .and_then(|e| e.get("detail"))
                .and_then(|d| d.as_str())
                .map_or_else(
                    || format!("the calibration run ended {}", job.status),
                    |d| format!("the calibration run failed: {d}"),
                ),
        )),
        _ => None,
    };
    let stale = bay.is_some_and(|b| b.sensor_revision != req.sensor_revision);
    let applied =
        bay.is_some_and(|b| !b.stale && b.calibration.as_ref().is_some_and(|c| c.id == job.id));
    let positions = outcome.as_ref().map_or_else(
        || {
            req.positions
                .iter()
                .map(|p| CalibrationPositionOut {
                    label: p.label.clone(),
                    status: "pending".into(),
                    error_before_mm: None,
                    error_after_mm: None,
                    error_left_out_mm: None,
                    result_id: None,
                    located_mm: None,
                    corrected_mm: None,
                    truth_mm: p.truth_mm,
                })
                .collect()
        },
        |o| o.positions.clone(),
    );
    Ok(CalibrationOut {
        id: job.id.clone(),
        bay_id: req.bay.clone(),
        status,
        created_at: rfc3339(job.created_at),
        finished_at: job.finished_at.map(rfc3339),
        bay_revision: req.bay_revision,
        sensor_revision: req.sensor_revision,
        correction: outcome.as_ref().and_then(|o| o.correction),
        sigma: outcome.as_ref().and_then(|o| o.sigma),
        fixed: outcome
            .as_ref()
            .map(|o| o.fixed.clone())
            .unwrap_or_default(),
        measured_per_scan: outcome
            .as_ref()
            .map(|o| o.measured_per_scan.clone())
            .unwrap_or_default(),
        residuals_mm: outcome.as_ref().and_then(|o| o.residuals_mm),
        positions,
        applied,
        stale,
        not_applied_because: outcome.as_ref().and_then(|o| o.not_applied_because.clone()),
        error,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bay_ids_are_slugs() {
        for ok in ["bay-7", "7", "a", &"a".repeat(63), "0-0-"] {
            assert!(is_bay_id(ok), "{ok}");
        }
        for bad in [
            "",
            "-bay",
            "Bay",
            "bay_7",
            "bay 7",
            &"a".repeat(64),
            "bä",
            "bay/7",
        ] {
            assert!(!is_bay_id(bad), "{bad}");
        }
    }

    #[test]
    fn request_fields_override_the_bays() {
        let bay = ResolvedBay {
            id: "b".into(),
            revision: 1,
            sensor_revision: 1,
            created_at: time::OffsetDateTime::UNIX_EPOCH,
            updated_at: time::OffsetDateTime::UNIX_EPOCH,
            settings: BayIn {
                sensor: SensorDto {
                    x_mm: 0.0,
                    y_mm: 0.0,
                    yaw_deg: 90.0,
                    angle_direction: AngleDirectionDto::default(),
                    yaw_sigma_deg: None,
                    tilt_sigma_deg: None,
                    position_sigma_mm: None,
                },
                port: None,
                reference: None,
                tolerance_mm: Some(5.0),
                method: Some(MethodDto::Paper),
                paper: None,
                plc_number: Some(7),
                description: None,
            },
            calibration: None,
            stale: false,
        };
        let merged = bay.options_over(&LocateOptions {
            tolerance_mm: Some(1.0),
            ..Default::default()
        });
        assert_eq!(merged.tolerance_mm, Some(1.0));
        assert_eq!(merged.method, Some(MethodDto::Paper));
        let mut cfg = LocateConfig::default();
        assert_eq!(bay.apply(&mut cfg), CalibrationStateDto::None);
        assert!(cfg.mount.is_none());
    }
}
