//! What a PLC's trigger does (the [`PlcBackend`] of the Modbus face): the
//! bay with that `plc_number`, its newest capture, located through the bay
//! like any other locate and stored as a result with `source: "plc"`.

use super::bays::{locate_through, ResolvedBay};
use super::dto::LocateOptions;
use crate::engine::ScanLimits;
use crate::modbus::{PlcAnswer, PlcBackend, PlcRequest, Status};
use crate::problem::Kind;
use crate::storage::{NewResult, Storage};
use std::sync::Arc;

pub struct BayPlc {
    pub storage: Arc<dyn Storage>,
    pub limits: ScanLimits,
}

fn count(status: Status) -> PlcAnswer {
    metrics::counter!("portloc_plc_locates_total", "status" => status.as_str()).increment(1);
    PlcAnswer::status(status)
}

#[async_trait::async_trait]
impl PlcBackend for BayPlc {
    async fn locate(&self, r: PlcRequest) -> PlcAnswer {
        let t0 = std::time::Instant::now();
        let rec = match self.storage.get_bay_by_plc(r.bay).await {
            Ok(Some(b)) => b,
            Ok(None) => return count(Status::UnknownBay),
            Err(e) => {
                tracing::warn!(error = %e, "plc locate: the bay could not be read");
                return count(Status::StorageUnavailable);
            }
        };
        let Ok(bay) = ResolvedBay::from_record(&rec) else {
            return count(Status::Internal);
        };
        let capture = match self.storage.newest_bay_capture(&bay.id).await {
            Ok(Some(c)) => c,
            Ok(None) => return count(Status::NoCapture),
            Err(e) => {
                tracing::warn!(error = %e, "plc locate: the capture could not be read");
                return count(Status::StorageUnavailable);
            }
        };
        let age = (self.storage.clock().now() - capture.meta.created_at)
            .as_seconds_f64()
            .max(0.0);
        if r.max_age.is_some_and(|m| age > m.as_secs_f64()) {
            return count(Status::NoCapture);
        }
        let opts = bay.options_over(&LocateOptions {
            tolerance_mm: r.tolerance_mm,
            ..Default::default()
        });
        let limits = self.limits;
        let capture_id = capture.meta.id.clone();
        let stored = capture.scan;
        let located = tokio::task::spawn_blocking(move || {
            let scan = stored.decode().map_err(|e| e.to_string())?;
            let out = locate_through(&scan, &opts, limits, Some(&bay));
            Ok::<_, String>((out, bay))
        })
        .await;
        let (out, bay) = match located {
            Ok(Ok(x)) => x,
            Ok(Err(e)) => {
                tracing::error!(error = %e, "plc locate: the stored capture cannot be decoded");
                return count(Status::Internal);
            }
            Err(e) => {
                tracing::error!(error = %e, "plc locate: the locate task failed");
                return count(Status::Internal);
            }
        };
        let (outcome, response, confidence, engine_us) = match &out {
            Ok(b) => (
                "found",
                serde_json::to_value(b).unwrap_or_default(),
                Some(b.confidence),
                Some(b.diagnostics.engine_us),
            ),
            Err(p) => (
                if matches!(p.kind(), Some(Kind::PortNotFound | Kind::ReferenceNotFound)) {
                    "not_found"
                } else {
                    "error"
                },
                serde_json::to_value(p).unwrap_or_default(),
                None,
                None,
            ),
        };
        let new = NewResult {
            source: "plc".into(),
            job_id: None,
            position_label: None,
            position_index: None,
            capture_id: Some(capture_id.clone()),
            request: serde_json::json!({
                "bay": bay.id,
                "capture_id": capture_id,
                "tolerance_mm": r.tolerance_mm,
                "plc": {
                    "request_id": r.request_id,
                    "plc_number": r.bay,
                    "max_age_s": r.max_age.map(|m| m.as_secs()),
                },
            }),
            scan: None,
            outcome: outcome.into(),
            response,
            confidence,
            engine_us,
            total_us: Some(t0.elapsed().as_micros() as u64),
        };
        // A PLC's locate is part of the audit trail: without its record the
        // arm must not move on it.
        if let Err(e) = self.storage.put_result(new).await {
            tracing::warn!(error = %e, "plc locate: the result could not be stored");
            return count(Status::StorageUnavailable);
        }
        match out {
            Ok(b) => {
                let mut a = count(Status::Found);
                a.centre_mm = [b.center_mm.x, b.center_mm.y, b.center_mm.z];
                a.radius_mm = b.radius_mm;
                a.confidence = b.confidence;
                a.uncertainty_mm = b.uncertainty_mm;
                a.capture_age_s = age;
                a
            }
            Err(p) if matches!(p.kind(), Some(Kind::PortNotFound | Kind::ReferenceNotFound)) => {
                let mut a = count(Status::PortNotFound);
                a.capture_age_s = age;
                a
            }
            Err(p) => {
                tracing::warn!(detail = %p.detail, "plc locate: the capture cannot be located");
                count(Status::Internal)
            }
        }
    }
}
