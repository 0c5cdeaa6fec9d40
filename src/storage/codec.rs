//! The stored form of a scan: binary, columnar, compressed, lossless.
//!
//! A stored scan is a header and a zstd frame:
//!
//! ```text
//! offset  size  field
//!      0     4  magic "PLSC"
//!      4     1  version (2; version 1 is read too)
//!      5     3  reserved (0)
//!      8     4  CRC-32 (IEEE), little-endian, of every other byte (the
//!               header without this field, then the frame; version 1: of
//!               the zstd frame alone)
//!     12     4  length of the payload before compression, little-endian
//!     16     …  zstd frame (with its own content checksum) of the payload
//! ```
//!
//! The payload (all little-endian):
//! - the sensor: `x_mm`, `y_mm`, `yaw_deg` (f64), direction (u8: 0 cw, 1 ccw),
//!   `tilt_sigma_deg`, `position_sigma_mm`, `yaw_sigma_deg` (f64);
//! - the rotation count (u32), then per rotation its `z_mm` (f64), the
//!   lengths of its angles, distances and qualities (u32 each; `u32::MAX`
//!   for no qualities) and the grid of its angles and of its distances (u8
//!   each: `s` when every value is an integer multiple of 2^-s, `s <= 24`,
//!   that round-trips exactly; `0xFF` for none);
//! - five columns, each byte-shuffled (byte plane by byte plane): the
//!   angles on a grid, as zigzag deltas of their integer multiples (u32,
//!   within a rotation); the other angles, as wrapping deltas of their f64
//!   bit patterns (u64); the distances on a grid as 0 for a zero (no
//!   return) and otherwise 1 + the zigzag delta from the rotation's previous
//!   non-zero distance (u32), the other distances as bit deltas (u64); the
//!   qualities (u16), first those of the samples with a return (a non-zero
//!   distance), then those of the others, each in sample order.
//!
//! Version 1 differed in two columns only: its gridded distances were plain
//! zigzag deltas (a no-return between two returns cost two large deltas),
//! and its qualities were in sample order (the no-returns' zeros mixed into
//! the returns' qualities). It is still read.
//!
//! A value goes on a grid only if it comes back from it bit for bit, else
//! its rotation's column travels as f64 bit patterns, so a decoded scan is
//! the scan encoded bit for bit (signed zeros, NaN payloads, values off the
//! sensor's 1/64° and 0.25 mm grids alike). The A1's quantised values make
//! small deltas, which the shuffle lines up for zstd.
//!
//! A stored scan that is not of this form is the version 0 form written
//! before it: the JSON (or CBOR) text of the scan, or of a request holding
//! it under `scan`. [`StoredScan::decode`] reads both.

use super::StorageError;
use crate::engine::{AngleDirection, Rotation, Scan, SensorPose};

/// The first bytes of every stored scan of this form.
pub const MAGIC: &[u8; 4] = b"PLSC";
/// The version this build writes.
pub const VERSION: u8 = 2;
/// The version before: plain distance deltas, qualities in sample order.
const VERSION_1: u8 = 1;
const HEADER_LEN: usize = 16;
/// zstd's level: the fast end, as a scan is encoded in the request path. On
/// the paper capture's payload (522 000 bytes) level 1 compresses at about
/// 1 070 MB/s to 97 932 bytes, level 3 at 480 MB/s to 97 850, level 9 to
/// 97 261 (`zstd -b` on this host): the shuffled columns leave the higher
/// levels almost nothing to find (in this codec level 1 came out 443 bytes
/// smaller than level 3 on the paper capture).
const LEVEL: i32 = 1;
/// No quality column in a rotation.
const NO_QUALITY: u32 = u32::MAX;
/// A rotation's column off any grid: f64 bit patterns.
const NO_GRID: u8 = 0xFF;
/// The finest grid tried: 2^-24.
const MAX_GRID: u8 = 24;
/// The largest multiple a gridded value may be: small enough that a delta of
/// two never wraps, so `1 + zigzag(delta)` never reaches zero.
const MAX_MULTIPLE: f64 = (1u32 << 30) as f64;

/// A scan in its stored form, made by [`EncodedScan::encode`].
#[derive(Clone, PartialEq, Eq)]
pub struct EncodedScan {
    bytes: Vec<u8>,
    layers: u64,
    samples: u64,
}

impl std::fmt::Debug for EncodedScan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EncodedScan")
            .field("bytes", &self.bytes.len())
            .field("layers", &self.layers)
            .field("samples", &self.samples)
            .finish()
    }
}

impl EncodedScan {
    /// Encodes `scan` (any scan: the encoding does not validate).
    pub fn encode(scan: &Scan) -> EncodedScan {
        EncodedScan::encode_as(scan, VERSION)
    }

    /// Encodes `scan` in the form of `version` (1 or 2: what this build reads).
    fn encode_as(scan: &Scan, version: u8) -> EncodedScan {
        // the payload is built in this thread's buffer, kept between calls
        // (a fresh megabyte each time cost its page faults)
        let (payload_len, frame) = PAYLOAD.with_borrow_mut(|payload| {
            payload.clear();
            fill_payload(payload, scan, version >= 2);
            let frame = compress(payload);
            if payload.capacity() > KEPT_PAYLOAD {
                *payload = Vec::new();
            }
            (payload.len(), frame)
        });
        let mut bytes = Vec::with_capacity(HEADER_LEN + frame.len());
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&[version, 0, 0, 0, 0, 0, 0, 0]);
        bytes.extend_from_slice(&(payload_len as u32).to_le_bytes());
        bytes.extend_from_slice(&frame);
        let crc = checksum(&bytes);
        bytes[8..12].copy_from_slice(&crc.to_le_bytes());
        EncodedScan {
            bytes,
            layers: scan.rotations.len() as u64,
            samples: scan.sample_count() as u64,
        }
    }

    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes
    }

    pub fn into_bytes(self) -> Vec<u8> {
        self.bytes
    }

    /// Rotations of the scan.
    pub fn layers(&self) -> u64 {
        self.layers
    }

    /// Samples of the scan.
    pub fn samples(&self) -> u64 {
        self.samples
    }
}

/// A scan as read back from storage, in whichever form it was written.
#[derive(Clone, PartialEq, Eq)]
pub struct StoredScan(Vec<u8>);

impl std::fmt::Debug for StoredScan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "StoredScan({} bytes, v{})", self.0.len(), self.version())
    }
}

impl StoredScan {
    pub fn from_bytes(bytes: Vec<u8>) -> StoredScan {
        StoredScan(bytes)
    }

    pub fn as_bytes(&self) -> &[u8] {
        &self.0
    }

    /// The form's version: 0 for the JSON or CBOR text written before the codec.
    pub fn version(&self) -> u8 {
        if self.0.starts_with(MAGIC) && self.0.len() > 4 {
            self.0[4]
        } else {
            0
        }
    }

    /// The scan, from either form. CPU-bound (milliseconds for a large
    /// scan): call it on a blocking thread.
    pub fn decode(&self) -> Result<Scan, StorageError> {
        if self.0.starts_with(MAGIC) {
            decode_v1(&self.0)
        } else {
            legacy::decode(&self.0)
        }
    }
}

impl From<EncodedScan> for StoredScan {
    fn from(e: EncodedScan) -> StoredScan {
        StoredScan(e.bytes)
    }
}

fn corrupt(what: impl Into<String>) -> StorageError {
    StorageError::Corrupt(format!("stored scan: {}", what.into()))
}

/// The CRC-32 of a stored scan's bytes but its CRC field (version 1: of its frame).
fn checksum(bytes: &[u8]) -> u32 {
    if bytes[4] == VERSION_1 {
        return crc32fast::hash(&bytes[HEADER_LEN..]);
    }
    let mut h = crc32fast::Hasher::new();
    h.update(&bytes[..8]);
    h.update(&bytes[12..]);
    h.finalize()
}

thread_local! {
    /// This thread's payload buffer ([`EncodedScan::encode`]).
    static PAYLOAD: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
    /// This thread's zstd context: made once, not for every frame (a new
    /// context allocated and cleared its tables each time).
    static COMPRESSOR: std::cell::RefCell<Option<zstd::bulk::Compressor<'static>>> =
        const { std::cell::RefCell::new(None) };
}

/// The largest payload buffer a thread keeps between scans (a larger one,
/// from an unusually large scan, is given back).
const KEPT_PAYLOAD: usize = 8 << 20;

/// A zstd frame of `payload` at [`LEVEL`], with its content checksum.
fn compress(payload: &[u8]) -> Vec<u8> {
    COMPRESSOR.with_borrow_mut(|c| {
        let c = c.get_or_insert_with(|| {
            let mut c = zstd::bulk::Compressor::new(LEVEL).expect("zstd accepts its own level");
            c.include_checksum(true)
                .expect("zstd takes the checksum flag");
            c
        });
        c.compress(payload)
            .expect("zstd compresses into a buffer of its bound")
    })
}

/// Appends the payload to `out`; `zeros_apart` (version 2) for the
/// distances and qualities of version 2, else those of version 1.
fn fill_payload(out: &mut Vec<u8>, scan: &Scan, zeros_apart: bool) {
    let samples = scan.sample_count();
    out.reserve(64 + scan.rotations.len() * 22 + samples * 18);
    let s = &scan.sensor;
    for v in [s.x_mm, s.y_mm, s.yaw_deg] {
        out.extend_from_slice(&v.to_bits().to_le_bytes());
    }
    out.push(match s.direction {
        AngleDirection::Cw => 0,
        AngleDirection::Ccw => 1,
    });
    for v in [s.tilt_sigma_deg, s.position_sigma_mm, s.yaw_sigma_deg] {
        out.extend_from_slice(&v.to_bits().to_le_bytes());
    }
    out.extend_from_slice(&(scan.rotations.len() as u32).to_le_bytes());
    let grids: Vec<(u8, u8)> = scan
        .rotations
        .iter()
        .map(|r| (grid(&r.angle_deg), grid(&r.distance_mm)))
        .collect();
    for (r, &(ga, gd)) in scan.rotations.iter().zip(&grids) {
        out.extend_from_slice(&r.z_mm.to_bits().to_le_bytes());
        out.extend_from_slice(&(r.angle_deg.len() as u32).to_le_bytes());
        out.extend_from_slice(&(r.distance_mm.len() as u32).to_le_bytes());
        let q = r.quality.as_ref().map_or(NO_QUALITY, |q| q.len() as u32);
        out.extend_from_slice(&q.to_le_bytes());
        out.extend_from_slice(&[ga, gd]);
    }
    // each rotation's angles and distances, with their grids
    let (angles, distances): (Vec<(&[f64], u8)>, Vec<(&[f64], u8)>) = scan
        .rotations
        .iter()
        .zip(&grids)
        .map(|(r, &(ga, gd))| ((&r.angle_deg[..], ga), (&r.distance_mm[..], gd)))
        .unzip();
    for (column, zeros_apart) in [(angles, false), (distances, zeros_apart)] {
        let count = |gridded: bool| -> usize {
            column
                .iter()
                .filter(|c| (c.1 != NO_GRID) == gridded)
                .map(|c| c.0.len())
                .sum()
        };
        let mut on = Planes::<4>::new(out, count(true));
        for &(values, g) in column.iter().filter(|c| c.1 != NO_GRID) {
            on.extend(on_grid(values, g, zeros_apart));
        }
        let mut off = Planes::<8>::new(out, count(false));
        for &(values, _) in column.iter().filter(|c| c.1 == NO_GRID) {
            off.extend(bit_deltas(values));
        }
    }
    let with_quality: Vec<(&[u16], &[f64])> = scan
        .rotations
        .iter()
        .filter_map(|r| Some((r.quality.as_deref()?, &r.distance_mm[..])))
        .collect();
    let n = with_quality.iter().map(|(q, _)| q.len()).sum();
    let mut qualities = Planes::<2>::new(out, n);
    for &pass in quality_passes(zeros_apart) {
        for &(q, d) in &with_quality {
            let taken = q.iter().enumerate();
            let taken =
                taken.filter(|&(i, _)| pass.is_none_or(|returns| has_return(d, i) == returns));
            qualities.extend(taken.map(|(_, q)| q.to_le_bytes()));
        }
    }
}

/// The order of the qualities: version 1 in sample order (`None`), version
/// 2 those of the samples with a return, then the others.
fn quality_passes(zeros_apart: bool) -> &'static [Option<bool>] {
    if zeros_apart {
        &[Some(true), Some(false)]
    } else {
        &[None]
    }
}

/// Whether sample `i` of a rotation with these distances has a return.
fn has_return(distances: &[f64], i: usize) -> bool {
    distances.get(i).is_some_and(|d| d.to_bits() != 0)
}

/// The coarsest grid 2^-s every value of `values` lies on, exactly and as
/// an i32 multiple (a negative zero, a subnormal, a NaN or an infinity lies
/// on none). One pass without an early exit, so that it runs branch-free.
fn grid(values: &[f64]) -> u8 {
    let mut need_max = 0i32;
    let mut off = false;
    // the largest magnitude, as bits: for finite values their order is the
    // order of the magnitudes (the rest are off the grid anyway)
    let mut abs_max = 0u64;
    for &v in values {
        let bits = v.to_bits();
        let field = ((bits >> 52) & 0x7ff) as i32;
        let zero = bits == 0;
        off |= !zero && (field == 0 || field == 0x7ff);
        // v = m * 2^(field - 1075), m the 53-bit significand; its lowest
        // set bit is at 2^(field - 1075 + tz(m))
        let m = (bits & ((1 << 52) - 1)) | (1 << 52);
        let need = 1075 - field - m.trailing_zeros() as i32;
        need_max = need_max.max(if zero { 0 } else { need });
        abs_max = abs_max.max(bits & !(1 << 63));
    }
    if off || need_max > i32::from(MAX_GRID) {
        return NO_GRID;
    }
    // scaling by a power of two is exact: the largest multiple decides
    if f64::from_bits(abs_max) * f64::from(1u32 << need_max) < MAX_MULTIPLE {
        need_max as u8
    } else {
        NO_GRID
    }
}

/// Zigzag deltas of the integer multiples of 2^-s; with `zeros_apart`, a
/// zero is 0 and any other multiple 1 + the zigzag delta from the previous
/// non-zero one.
fn on_grid(values: &[f64], s: u8, zeros_apart: bool) -> impl Iterator<Item = [u8; 4]> + '_ {
    let scale = f64::from(1u32 << s);
    values.iter().scan(0i32, move |prev, v| {
        let k = (v * scale) as i32;
        if zeros_apart && k == 0 {
            return Some([0; 4]);
        }
        let d = k.wrapping_sub(*prev);
        *prev = k;
        let z = ((d << 1) ^ (d >> 31)) as u32;
        Some(z.wrapping_add(u32::from(zeros_apart)).to_le_bytes())
    })
}

/// Wrapping deltas of the f64 bit patterns.
fn bit_deltas(values: &[f64]) -> impl Iterator<Item = [u8; 8]> + '_ {
    values.iter().scan(0u64, |prev, v| {
        let bits = v.to_bits();
        let d = bits.wrapping_sub(*prev);
        *prev = bits;
        Some(d.to_le_bytes())
    })
}

/// `n` values of `W` bytes each, appended to a buffer byte plane by byte plane.
struct Planes<'a, const W: usize> {
    planes: [&'a mut [u8]; W],
    next: usize,
}

impl<'a, const W: usize> Planes<'a, W> {
    /// Room for `n` values at the end of `out`.
    fn new(out: &'a mut Vec<u8>, n: usize) -> Self {
        let start = out.len();
        out.resize(start + n * W, 0);
        let mut rest = &mut out[start..];
        let planes = std::array::from_fn(|_| {
            let (plane, tail) = std::mem::take(&mut rest).split_at_mut(n);
            rest = tail;
            plane
        });
        Planes { planes, next: 0 }
    }

    /// The next values, each split across the planes.
    fn extend(&mut self, values: impl Iterator<Item = [u8; W]>) {
        for bytes in values {
            for (plane, byte) in self.planes.iter_mut().zip(bytes) {
                plane[self.next] = byte;
            }
            self.next += 1;
        }
    }
}

/// Reads the payload front to back; every length is checked against what is left.
struct Reader<'a> {
    buf: &'a [u8],
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], StorageError> {
        if self.buf.len() < n {
            return Err(corrupt("the payload ends early"));
        }
        let (head, rest) = self.buf.split_at(n);
        self.buf = rest;
        Ok(head)
    }

    fn array<const W: usize>(&mut self) -> Result<[u8; W], StorageError> {
        let mut a = [0u8; W];
        a.copy_from_slice(self.take(W)?);
        Ok(a)
    }

    fn f64(&mut self) -> Result<f64, StorageError> {
        Ok(f64::from_bits(u64::from_le_bytes(self.array()?)))
    }

    fn u32(&mut self) -> Result<u32, StorageError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    /// `n` values of `W` bytes, un-shuffled.
    fn unshuffle<const W: usize>(&mut self, n: usize) -> Result<Vec<[u8; W]>, StorageError> {
        let len = n
            .checked_mul(W)
            .ok_or_else(|| corrupt("a column is too long"))?;
        let planes = self.take(len)?;
        Ok((0..n)
            .map(|i| std::array::from_fn(|b| planes[b * n + i]))
            .collect())
    }
}

fn decode_v1(bytes: &[u8]) -> Result<Scan, StorageError> {
    if bytes.len() < HEADER_LEN {
        return Err(corrupt("the header is cut short"));
    }
    let version = bytes[4];
    if version != VERSION && version != VERSION_1 {
        return Err(corrupt(format!(
            "version {version} is not known to this build (it reads 0 to {VERSION})"
        )));
    }
    let zeros_apart = version >= 2;
    let word = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
    let (crc, raw_len) = (word(8), word(12) as usize);
    let frame = &bytes[HEADER_LEN..];
    if checksum(bytes) != crc {
        return Err(corrupt("the checksum does not match"));
    }
    let payload =
        zstd::bulk::decompress(frame, raw_len).map_err(|e| corrupt(format!("zstd: {e}")))?;
    if payload.len() != raw_len {
        return Err(corrupt("the payload's length does not match its header"));
    }
    let mut r = Reader { buf: &payload };
    let (x_mm, y_mm, yaw_deg) = (r.f64()?, r.f64()?, r.f64()?);
    let direction = match r.take(1)?[0] {
        0 => AngleDirection::Cw,
        1 => AngleDirection::Ccw,
        d => return Err(corrupt(format!("angle direction {d}"))),
    };
    let sensor = SensorPose {
        x_mm,
        y_mm,
        yaw_deg,
        direction,
        tilt_sigma_deg: r.f64()?,
        position_sigma_mm: r.f64()?,
        yaw_sigma_deg: r.f64()?,
    };
    let count = r.u32()? as usize;
    // each rotation's header is 22 bytes: a count past the payload is corrupt
    if count > r.buf.len() / 22 {
        return Err(corrupt("more rotations than the payload holds"));
    }
    let mut heads = Vec::with_capacity(count);
    for _ in 0..count {
        let (z_mm, na, nd, nq) = (r.f64()?, r.u32()? as usize, r.u32()? as usize, r.u32()?);
        let g = r.array::<2>()?;
        if g.iter().any(|&g| g > MAX_GRID && g != NO_GRID) {
            return Err(corrupt(format!("grid {g:?}")));
        }
        heads.push(Head {
            z_mm,
            angles: (na, g[0]),
            distances: (nd, g[1]),
            qualities: nq,
        });
    }
    let total = |f: &dyn Fn(&Head) -> usize| heads.iter().map(f).sum::<usize>();
    let on = |(n, g): (usize, u8)| if g == NO_GRID { 0 } else { n };
    let off = |(n, g): (usize, u8)| if g == NO_GRID { n } else { 0 };
    let angles_on = r.unshuffle::<4>(total(&|h| on(h.angles)))?;
    let angles_off = r.unshuffle::<8>(total(&|h| off(h.angles)))?;
    let distances_on = r.unshuffle::<4>(total(&|h| on(h.distances)))?;
    let distances_off = r.unshuffle::<8>(total(&|h| off(h.distances)))?;
    let n_quality = total(&|h| {
        if h.qualities == NO_QUALITY {
            0
        } else {
            h.qualities as usize
        }
    });
    let qualities = r.unshuffle::<2>(n_quality)?;
    if !r.buf.is_empty() {
        return Err(corrupt("bytes left after the columns"));
    }
    let mut angles = Column::new(&angles_on, &angles_off, false);
    let mut distances = Column::new(&distances_on, &distances_off, zeros_apart);
    let mut q = qualities.iter().map(|b| u16::from_le_bytes(*b));
    let mut rotations: Vec<Rotation> = heads
        .iter()
        .map(|h| Rotation {
            z_mm: h.z_mm,
            angle_deg: angles.take(h.angles),
            distance_mm: distances.take(h.distances),
            quality: (h.qualities != NO_QUALITY).then(|| vec![0; h.qualities as usize]),
        })
        .collect();
    for &pass in quality_passes(zeros_apart) {
        for r in &mut rotations {
            let Some(quality) = r.quality.as_mut() else {
                continue;
            };
            for (i, slot) in quality.iter_mut().enumerate() {
                if pass.is_none_or(|returns| has_return(&r.distance_mm, i) == returns) {
                    *slot = q.next().ok_or_else(|| corrupt("the qualities end early"))?;
                }
            }
        }
    }
    Ok(Scan { sensor, rotations })
}

/// A rotation's header as read.
struct Head {
    z_mm: f64,
    /// (count, grid)
    angles: (usize, u8),
    distances: (usize, u8),
    qualities: u32,
}

/// A decoded column: the values on grids and the others, taken rotation by
/// rotation (`zeros_apart` as in [`on_grid`]).
struct Column<'a> {
    on: std::slice::Iter<'a, [u8; 4]>,
    off: std::slice::Iter<'a, [u8; 8]>,
    zeros_apart: bool,
}

impl<'a> Column<'a> {
    fn new(on: &'a [[u8; 4]], off: &'a [[u8; 8]], zeros_apart: bool) -> Self {
        Column {
            on: on.iter(),
            off: off.iter(),
            zeros_apart,
        }
    }

    /// The next rotation's `n` values on grid `g`.
    fn take(&mut self, (n, g): (usize, u8)) -> Vec<f64> {
        if g == NO_GRID {
            let mut prev = 0u64;
            return self
                .off
                .by_ref()
                .take(n)
                .map(|b| {
                    prev = prev.wrapping_add(u64::from_le_bytes(*b));
                    f64::from_bits(prev)
                })
                .collect();
        }
        let step = 1.0 / f64::from(1u32 << g);
        let zeros_apart = self.zeros_apart;
        let mut k = 0i32;
        self.on
            .by_ref()
            .take(n)
            .map(|b| {
                let mut z = u32::from_le_bytes(*b);
                if zeros_apart {
                    if z == 0 {
                        return 0.0;
                    }
                    z -= 1;
                }
                k = k.wrapping_add(((z >> 1) as i32) ^ -((z & 1) as i32));
                f64::from(k) * step
            })
            .collect()
    }
}

/// A JSON document as stored compressed (a result's response): a zstd frame
/// of its text, with the frame's checksum.
pub(crate) fn pack_json(doc: &serde_json::Value) -> Vec<u8> {
    compress(doc.to_string().as_bytes())
}

/// The document [`pack_json`] stored.
pub(crate) fn unpack_json(what: &str, packed: &[u8]) -> Result<serde_json::Value, StorageError> {
    let text = zstd::stream::decode_all(packed)
        .map_err(|e| StorageError::Corrupt(format!("{what}: zstd: {e}")))?;
    serde_json::from_slice(&text).map_err(|e| StorageError::Corrupt(format!("{what}: {e}")))
}

/// The version 0 form: the JSON or CBOR text a scan was stored as before
/// the codec (a capture's scan, or a request with the scan under `scan`),
/// read through an untyped document so that numbers of any width or kind
/// read as they did.
mod legacy {
    use super::{corrupt, StorageError};
    use crate::engine::{AngleDirection, Rotation, Scan, SensorPose};
    use serde_json::Value;

    pub(super) fn decode(bytes: &[u8]) -> Result<Scan, StorageError> {
        let doc: Value = match bytes.iter().find(|b| !b.is_ascii_whitespace()) {
            // a CBOR map (major type 5); JSON starts with `{`
            Some(b) if b >> 5 == 5 => {
                let mut de = minicbor_serde::Deserializer::new(bytes);
                serde::Deserialize::deserialize(&mut de)
                    .map_err(|e| corrupt(format!("version 0 CBOR: {e}")))?
            }
            _ => serde_json::from_slice(bytes)
                .map_err(|e| corrupt(format!("version 0 JSON: {e}")))?,
        };
        let scan = doc.get("scan").unwrap_or(&doc);
        scan_of(scan).ok_or_else(|| corrupt("version 0: not a scan"))
    }

    fn num(v: &Value) -> Option<f64> {
        v.as_f64()
    }

    fn nums(v: &Value, null_is_zero: bool) -> Option<Vec<f64>> {
        v.as_array()?
            .iter()
            .map(|x| match x {
                Value::Null if null_is_zero => Some(0.0),
                x => num(x),
            })
            .collect()
    }

    fn scan_of(v: &Value) -> Option<Scan> {
        let s = v.get("sensor")?;
        let direction = match s.get("angle_direction").and_then(Value::as_str) {
            None | Some("cw") => AngleDirection::Cw,
            Some("ccw") => AngleDirection::Ccw,
            Some(_) => return None,
        };
        let mut sensor = SensorPose::new(
            num(s.get("x_mm")?)?,
            num(s.get("y_mm")?)?,
            num(s.get("yaw_deg")?)?,
            direction,
        );
        if let Some(t) = s.get("tilt_sigma_deg").filter(|t| !t.is_null()) {
            sensor.tilt_sigma_deg = num(t)?;
        }
        if let Some(p) = s.get("position_sigma_mm").filter(|p| !p.is_null()) {
            sensor.position_sigma_mm = num(p)?;
        }
        if let Some(y) = s.get("yaw_sigma_deg").filter(|y| !y.is_null()) {
            sensor.yaw_sigma_deg = num(y)?;
        }
        let rotations = v
            .get("layers")?
            .as_array()?
            .iter()
            .map(|l| {
                Some(Rotation {
                    z_mm: num(l.get("z_mm")?)?,
                    angle_deg: nums(l.get("angle_deg")?, false)?,
                    distance_mm: nums(l.get("distance_mm")?, true)?,
                    quality: match l.get("quality") {
                        None | Some(Value::Null) => None,
                        Some(q) => Some(
                            q.as_array()?
                                .iter()
                                .map(|x| x.as_u64().and_then(|x| u16::try_from(x).ok()))
                                .collect::<Option<Vec<u16>>>()?,
                        ),
                    },
                })
            })
            .collect::<Option<Vec<_>>>()?;
        Some(Scan { sensor, rotations })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn bits(s: &Scan) -> Vec<u64> {
        let p = &s.sensor;
        let mut v = vec![
            p.x_mm.to_bits(),
            p.y_mm.to_bits(),
            p.yaw_deg.to_bits(),
            p.tilt_sigma_deg.to_bits(),
            p.position_sigma_mm.to_bits(),
            p.yaw_sigma_deg.to_bits(),
            p.direction as u64,
        ];
        for r in &s.rotations {
            v.push(r.z_mm.to_bits());
            v.push(r.angle_deg.len() as u64);
            v.extend(r.angle_deg.iter().map(|a| a.to_bits()));
            v.push(r.distance_mm.len() as u64);
            v.extend(r.distance_mm.iter().map(|a| a.to_bits()));
            match &r.quality {
                None => v.push(u64::MAX),
                Some(q) => {
                    v.push(q.len() as u64);
                    v.extend(q.iter().map(|&x| u64::from(x)));
                }
            }
        }
        v
    }

    /// Any f64, with the A1's grids and the awkward values over-represented.
    fn value() -> impl Strategy<Value = f64> {
        prop_oneof![
            (0u32..23040).prop_map(|k| f64::from(k) / 64.0),
            (0u32..48000).prop_map(|k| f64::from(k) * 0.25),
            any::<f64>(),
            Just(0.0),
            Just(-0.0),
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::MIN_POSITIVE / 2.0),
        ]
    }

    /// Values on one of the A1's grids (1/64°, 0.25 mm), negative ones too.
    fn on_grid() -> impl Strategy<Value = f64> {
        prop_oneof![
            (-23040i32..23040).prop_map(|k| f64::from(k) / 64.0),
            (0i32..48000).prop_map(|k| f64::from(k) * 0.25),
        ]
    }

    /// A column: any values, or all on a grid (the compact path).
    fn column(n: usize) -> impl Strategy<Value = Vec<f64>> {
        prop_oneof![
            prop::collection::vec(value(), n),
            prop::collection::vec(on_grid(), n),
        ]
    }

    fn rotation() -> impl Strategy<Value = Rotation> {
        (0usize..40).prop_flat_map(|n| {
            (
                value(),
                column(n),
                (n..n + 2).prop_flat_map(column),
                prop::option::of(prop::collection::vec(any::<u16>(), n)),
            )
                .prop_map(|(z_mm, angle_deg, distance_mm, quality)| Rotation {
                    z_mm,
                    angle_deg,
                    distance_mm,
                    quality,
                })
        })
    }

    fn scan() -> impl Strategy<Value = Scan> {
        (
            value(),
            value(),
            value(),
            any::<bool>(),
            (value(), value(), value()),
            prop::collection::vec(rotation(), 0..6),
        )
            .prop_map(|(x, y, yaw, ccw, (tilt, pos, yaw_sigma), rotations)| Scan {
                sensor: SensorPose {
                    x_mm: x,
                    y_mm: y,
                    yaw_deg: yaw,
                    direction: if ccw {
                        AngleDirection::Ccw
                    } else {
                        AngleDirection::Cw
                    },
                    tilt_sigma_deg: tilt,
                    position_sigma_mm: pos,
                    yaw_sigma_deg: yaw_sigma,
                },
                rotations,
            })
    }

    proptest! {
        #[test]
        fn round_trips_bit_for_bit(s in scan()) {
            let e = EncodedScan::encode(&s);
            prop_assert_eq!(e.layers(), s.rotations.len() as u64);
            let back = StoredScan::from(e).decode().unwrap();
            prop_assert_eq!(bits(&back), bits(&s));
        }

        #[test]
        fn version_1_still_round_trips_bit_for_bit(s in scan()) {
            let e = EncodedScan::encode_as(&s, VERSION_1);
            prop_assert_eq!(StoredScan::from(e.clone()).version(), 1);
            let back = StoredScan::from(e).decode().unwrap();
            prop_assert_eq!(bits(&back), bits(&s));
        }

        #[test]
        fn damage_is_an_error_never_a_panic(s in scan(), at in any::<prop::sample::Index>(), flip in 1u8..=255) {
            let mut bytes = EncodedScan::encode(&s).into_bytes();
            let i = at.index(bytes.len());
            bytes[i] ^= flip;
            // the magic, the version and every checksum are checked
            match StoredScan::from_bytes(bytes).decode() {
                Ok(back) => prop_assert!(i < 4 || bits(&back) == bits(&s), "damage at {} went unnoticed", i),
                Err(StorageError::Corrupt(_)) => {}
                Err(e) => prop_assert!(false, "{}", e),
            }
        }

        #[test]
        fn truncation_is_an_error(s in scan(), keep in any::<prop::sample::Index>()) {
            let bytes = EncodedScan::encode(&s).into_bytes();
            let cut = keep.index(bytes.len());
            prop_assert!(StoredScan::from_bytes(bytes[..cut].to_vec()).decode().is_err());
        }
    }

    #[test]
    fn header_names_magic_and_version() {
        let s = Scan {
            sensor: SensorPose::new(1.0, 2.0, 90.0, AngleDirection::Cw),
            rotations: vec![],
        };
        let e = EncodedScan::encode(&s);
        assert_eq!(&e.as_bytes()[..5], b"PLSC\x02");
        let mut future = e.into_bytes();
        future[4] = 3;
        let err = StoredScan::from_bytes(future).decode().unwrap_err();
        assert!(err.to_string().contains("version 3"), "{err}");
    }

    #[test]
    fn version_0_json_and_cbor_read_as_before() {
        let json = br#"{"sensor":{"x_mm":1,"y_mm":-2.5,"yaw_deg":90,"angle_direction":"ccw","tilt_sigma_deg":0.1},
            "layers":[{"z_mm":300,"angle_deg":[0.015625,1],"distance_mm":[null,512.25],"quality":[0,47]}]}"#;
        let s = StoredScan::from_bytes(json.to_vec()).decode().unwrap();
        assert_eq!(s.sensor.direction, AngleDirection::Ccw);
        assert_eq!(
            (s.sensor.x_mm, s.sensor.y_mm, s.sensor.tilt_sigma_deg),
            (1.0, -2.5, 0.1)
        );
        assert_eq!(
            s.sensor.position_sigma_mm,
            SensorPose::DEFAULT_POSITION_SIGMA_MM
        );
        assert_eq!(s.rotations[0].distance_mm, vec![0.0, 512.25]);
        assert_eq!(s.rotations[0].quality, Some(vec![0, 47]));
        // a locate request's body holds the scan under "scan"
        let v: serde_json::Value = serde_json::from_slice(json).unwrap();
        let req = serde_json::json!({"scan": v, "method": "fit"});
        let from_req = StoredScan::from_bytes(req.to_string().into_bytes())
            .decode()
            .unwrap();
        assert_eq!(bits(&from_req), bits(&s));
        let mut cbor = Vec::new();
        ciborium::into_writer(&req, &mut cbor).unwrap();
        assert_eq!(StoredScan::from_bytes(cbor.clone()).version(), 0);
        assert_eq!(
            bits(&StoredScan::from_bytes(cbor).decode().unwrap()),
            bits(&s)
        );
        assert!(StoredScan::from_bytes(b"{\"scan\":1}".to_vec())
            .decode()
            .is_err());
    }
}
