//! Reading stored rows into records, for both backends.
//!
//! A backend's row type implements [`Columns`] (in `storage_body!`): a
//! column's value by name, as one of the five SQL types portloc stores. Each
//! Rust type a record holds reads itself from one column ([`FromColumn`]:
//! range-checked integers, times in microseconds, JSON text, enum names), and
//! [`record!`] builds a record field by field from the columns of the same
//! names, so no row struct mirrors a record.

use super::*;

/// The SQL types portloc stores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SqlType {
    Int,
    Real,
    Text,
    Blob,
    Bool,
}

/// A column's value, as one of the [`SqlType`]s.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Stored {
    Int(i64),
    Real(f64),
    Text(String),
    Blob(Vec<u8>),
    Bool(bool),
}

/// A fetched row of either backend.
pub(crate) trait Columns {
    /// The value of `column` read as `ty`; `None` for NULL.
    fn column(&self, column: &str, ty: SqlType) -> Result<Option<Stored>>;
}

/// A Rust type read from one column.
pub(crate) trait FromColumn: Sized {
    /// The value of `column`; `None` for NULL.
    fn nullable(row: &dyn Columns, column: &str) -> Result<Option<Self>>;
}

/// The value of a column that must not be NULL (or an `Option` of any).
pub(crate) fn get<T: FromColumn>(row: &dyn Columns, column: &str) -> Result<T> {
    T::nullable(row, column)?.ok_or_else(|| StorageError::Corrupt(format!("{column} is NULL")))
}

impl<T: FromColumn> FromColumn for Option<T> {
    fn nullable(row: &dyn Columns, column: &str) -> Result<Option<Self>> {
        T::nullable(row, column).map(Some)
    }
}

/// The stored types themselves.
macro_rules! stored_type {
    ($($T:ty = $V:ident),*) => {$(
        impl FromColumn for $T {
            fn nullable(row: &dyn Columns, column: &str) -> Result<Option<Self>> {
                match row.column(column, SqlType::$V)? {
                    Some(Stored::$V(v)) => Ok(Some(v)),
                    None => Ok(None),
                    Some(other) => Err(StorageError::Corrupt(format!("{column}: {other:?}"))),
                }
            }
        }
    )*};
}
stored_type!(i64 = Int, f64 = Real, String = Text, Vec<u8> = Blob, bool = Bool);

/// Types stored as one of those, converted on the way out by `$conv(column, value)`.
macro_rules! converted_type {
    ($($T:ty: $S:ty => $conv:expr;)*) => {$(
        impl FromColumn for $T {
            fn nullable(row: &dyn Columns, column: &str) -> Result<Option<Self>> {
                let convert: fn(&str, $S) -> Result<$T> = $conv;
                <$S>::nullable(row, column)?.map(|v| convert(column, v)).transpose()
            }
        }
    )*};
}
converted_type! {
    u64: i64 => |c, v| u64::try_from(v).map_err(|_| out_of_range(c, v));
    u32: i64 => |c, v| u32::try_from(v).map_err(|_| out_of_range(c, v));
    u16: i64 => |c, v| u16::try_from(v).map_err(|_| out_of_range(c, v));
    OffsetDateTime: i64 => |_, us| from_us(us);
    Value: String => |c, text| parse_json(c, &text);
    StoredScan: Vec<u8> => |_, bytes| Ok(StoredScan::from_bytes(bytes));
    JobStatus: String => |_, name| name.parse().map_err(corrupt_name);
    JobKind: String => |_, name| name.parse().map_err(corrupt_name);
    CallbackStatus: String => |_, name| name.parse().map_err(corrupt_name);
}

fn out_of_range(column: &str, v: i64) -> StorageError {
    StorageError::Corrupt(format!("{column} = {v}"))
}

fn corrupt_name(e: StorageError) -> StorageError {
    StorageError::Corrupt(e.to_string())
}

/// A record from a row: `record!(row, T { a, b = "column_of_b"; c: expr })`
/// reads each field before the `;` from the column of its name (or the one
/// named), and takes the fields after it as given.
macro_rules! record {
    ($row:expr, $T:ident { $($f:ident $(= $col:literal)?),* $(; $($g:ident: $e:expr),*)? }) => {
        $T {
            $($f: $crate::storage::rows::get($row, $crate::storage::rows::column_name!($f $($col)?))?,)*
            $($($g: $e,)*)?
        }
    };
}

macro_rules! column_name {
    ($f:ident $col:literal) => {
        $col
    };
    ($f:ident) => {
        stringify!($f)
    };
}
pub(crate) use column_name;

pub(crate) fn capture_meta(row: &dyn Columns) -> Result<CaptureMeta> {
    Ok(record!(row, CaptureMeta {
        id, created_at = "created_at_us", layers, samples, sha256, size_bytes, bay_id
    }))
}

/// A capture with its body, checked against its recorded hash and size.
pub(crate) fn capture(row: &dyn Columns) -> Result<Capture> {
    let meta = capture_meta(row)?;
    let body: Vec<u8> = get(row, "body")?;
    if body.len() as u64 != meta.size_bytes || sha256_hex(&body) != meta.sha256 {
        return Err(StorageError::Corrupt(format!(
            "capture {}: body does not match its sha256",
            meta.id
        )));
    }
    Ok(Capture {
        meta,
        scan: StoredScan::from_bytes(body),
    })
}

pub(crate) fn bay(row: &dyn Columns) -> Result<BayRecord> {
    Ok(record!(row, BayRecord {
        id, revision, created_at = "created_at_us", updated_at = "updated_at_us",
        plc_number, settings, sensor_revision, calibration
    }))
}

pub(crate) fn job(row: &dyn Columns) -> Result<JobRecord> {
    let callback = record!(row, CallbackState {
        url = "callback_url", status = "callback_status", attempts = "callback_attempts",
        last_error = "callback_last_error", next_at = "callback_next_at_us"
    });
    let lease = record!(row, LeaseState {
        owner = "lease_owner", token = "lease_token", expires_at = "lease_expires_at_us"
    });
    Ok(record!(row, JobRecord {
        id, status, kind, calibration_bay, attempts, max_attempts, rescues,
        created_at = "created_at_us", started_at = "started_at_us",
        finished_at = "finished_at_us", run_at = "run_at_us", request, result, last_error,
        cancel_requested, idempotency_key;
        lease: lease, callback: callback
    }))
}

pub(crate) fn key(row: &dyn Columns) -> Result<KeyRow> {
    Ok(record!(
        row,
        KeyRow {
            request_sha256,
            state,
            job_id,
            updated_at_us
        }
    ))
}

pub(crate) fn result_meta(row: &dyn Columns) -> Result<ResultMeta> {
    Ok(record!(row, ResultMeta {
        id, created_at = "created_at_us", source, job_id, position_label, position_index,
        capture_id, outcome, confidence, engine_us, total_us
    }))
}

pub(crate) fn result(row: &dyn Columns) -> Result<StoredResult> {
    Ok(
        record!(row, StoredResult { request, scan; meta: result_meta(row)?, response: response(row)? }),
    )
}

/// A row of `GET_POSITION` or `RECORDED_POSITIONS`.
pub(crate) fn position(row: &dyn Columns) -> Result<RecordedPosition> {
    let meta = result_meta(row)?;
    let index = meta
        .position_index
        .ok_or_else(|| StorageError::Corrupt(format!("result {}: no position index", meta.id)))?;
    Ok(RecordedPosition {
        index,
        response: response(row)?,
        meta,
    })
}

/// A row of `QUEUE_DEPTH`.
pub(crate) fn status_count(row: &dyn Columns) -> Result<(JobStatus, i64)> {
    Ok((get(row, "status")?, get(row, "n")?))
}

/// A claim, from the job as leased and the row that says how it was before
/// (`prev_status`, `prev_attempts`, `prev_max`).
pub(crate) fn claimed(before: &dyn Columns, job: JobRecord, token: &str) -> Result<Claimed> {
    let prev_attempts: i64 = get(before, "prev_attempts")?;
    let prev_max: i64 = get(before, "prev_max")?;
    Ok(Claimed {
        rescued: get::<JobStatus>(before, "prev_status")? == JobStatus::Running,
        exhausted: prev_attempts >= prev_max,
        lease_token: token.to_string(),
        job,
    })
}

/// A result's response: compressed in `response_zstd`, or (rows written
/// before migration 0006) the JSON text of `response`.
fn response(row: &dyn Columns) -> Result<Value> {
    match get::<Option<Vec<u8>>>(row, "response_zstd")? {
        Some(packed) => super::codec::unpack_json("response_zstd", &packed),
        None => get(row, "response"),
    }
}
