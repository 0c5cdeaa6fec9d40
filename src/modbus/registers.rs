//! The register map and its codec: pure, no IO.
//!
//! 0-based addresses (add 40001 for holding registers, 30001 for input
//! registers in the 1-based convention). 32-bit values are two registers,
//! high word first; signed values are two's complement.

/// Holding registers the PLC writes: the command block, HR 0–9.
pub const COMMAND_BASE: u16 = 0;
pub const COMMAND_LEN: u16 = 10;
/// The result block, IR 100–123, mirrored read-only at HR 100–123.
pub const RESULT_BASE: u16 = 100;
pub const RESULT_LEN: u16 = 24;

/// Offsets in the command block.
pub mod hr {
    pub const COMMAND: usize = 0;
    pub const BAY: usize = 1;
    pub const MAX_AGE_S: usize = 2;
    pub const TOLERANCE_CMM: usize = 3;
    pub const RESERVED: std::ops::Range<usize> = 4..9;
    pub const REQUEST_ID: usize = 9;
}

/// Offsets in the result block (address − RESULT_BASE).
pub mod ir {
    pub const RESPONSE_ID: usize = 0;
    pub const STATE: usize = 1;
    pub const STATUS: usize = 2;
    pub const HEARTBEAT: usize = 3;
    pub const SEQUENCE: usize = 4;
    pub const X_UM: usize = 6;
    pub const Y_UM: usize = 8;
    pub const Z_UM: usize = 10;
    pub const RADIUS_UM: usize = 12;
    pub const CONFIDENCE_PERMILLE: usize = 14;
    pub const UNCERTAINTY_UM: usize = 15;
    pub const ELAPSED_MS: usize = 16;
    pub const CAPTURE_AGE_S: usize = 17;
    pub const PROBE_I32: usize = 20;
    pub const PROBE_F32: usize = 22;
}

/// The command the PLC can give.
pub const COMMAND_LOCATE: u16 = 1;
/// The word-order probes.
pub const PROBE_I32: i32 = 0x0102_0304;
pub const PROBE_F32: f32 = 1.0;

/// The result block's state word.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum State {
    #[default]
    Idle = 0,
    Busy = 1,
    Done = 2,
}

/// The signed status word of a result.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Status {
    Found,
    PortNotFound,
    Internal,
    NoCapture,
    UnknownBay,
    Busy,
    Timeout,
    StorageUnavailable,
    InvalidCommand,
}

impl Status {
    pub fn code(self) -> i16 {
        match self {
            Status::Found => 0,
            Status::PortNotFound => 1,
            Status::Internal => -1,
            Status::NoCapture => -2,
            Status::UnknownBay => -3,
            Status::Busy => -4,
            Status::Timeout => -5,
            Status::StorageUnavailable => -6,
            Status::InvalidCommand => -7,
        }
    }

    pub fn from_code(c: i16) -> Option<Status> {
        Some(match c {
            0 => Status::Found,
            1 => Status::PortNotFound,
            -1 => Status::Internal,
            -2 => Status::NoCapture,
            -3 => Status::UnknownBay,
            -4 => Status::Busy,
            -5 => Status::Timeout,
            -6 => Status::StorageUnavailable,
            -7 => Status::InvalidCommand,
            _ => return None,
        })
    }

    /// The metrics label.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Found => "found",
            Status::PortNotFound => "port_not_found",
            Status::Internal => "internal_error",
            Status::NoCapture => "no_capture",
            Status::UnknownBay => "unknown_bay",
            Status::Busy => "busy",
            Status::Timeout => "timeout",
            Status::StorageUnavailable => "storage_unavailable",
            Status::InvalidCommand => "invalid_command",
        }
    }
}

/// A decoded command block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Command {
    pub command: u16,
    pub bay: u16,
    pub max_age_s: u16,
    pub tolerance_cmm: u16,
    pub reserved_clear: bool,
    pub request_id: u16,
}

impl Command {
    pub fn decode(block: &[u16; COMMAND_LEN as usize]) -> Command {
        Command {
            command: block[hr::COMMAND],
            bay: block[hr::BAY],
            max_age_s: block[hr::MAX_AGE_S],
            tolerance_cmm: block[hr::TOLERANCE_CMM],
            reserved_clear: block[hr::RESERVED].iter().all(|w| *w == 0),
            request_id: block[hr::REQUEST_ID],
        }
    }
}

/// A result as the block shows it, in engineering units before scaling.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ResultBlock {
    pub response_id: u16,
    pub state: State,
    pub status: Option<Status>,
    pub heartbeat: u16,
    pub sequence: u32,
    pub centre_mm: [f64; 3],
    pub radius_mm: f64,
    pub confidence: f64,
    pub uncertainty_mm: f64,
    pub elapsed_ms: f64,
    pub capture_age_s: f64,
}

/// Two registers of a 32-bit value, high word first.
pub fn u32_words(v: u32) -> [u16; 2] {
    [(v >> 16) as u16, v as u16]
}

pub fn words_u32(w: [u16; 2]) -> u32 {
    (u32::from(w[0]) << 16) | u32::from(w[1])
}

pub fn i32_words(v: i32) -> [u16; 2] {
    u32_words(v as u32)
}

pub fn words_i32(w: [u16; 2]) -> i32 {
    words_u32(w) as i32
}

pub fn f32_words(v: f32) -> [u16; 2] {
    u32_words(v.to_bits())
}

pub fn words_f32(w: [u16; 2]) -> f32 {
    f32::from_bits(words_u32(w))
}

/// Millimetres to whole micrometres, rounded, saturating at the i32 range;
/// a non-finite value is 0.
pub fn mm_to_um(mm: f64) -> i32 {
    let um = (mm * 1000.0).round();
    if !um.is_finite() {
        0
    } else {
        um.clamp(i32::MIN as f64, i32::MAX as f64) as i32
    }
}

/// A non-negative quantity as a u16, rounded and saturating at 65535; a
/// negative or non-finite one is 0, +∞ saturates.
pub fn sat_u16(v: f64) -> u16 {
    if v.is_nan() || v <= 0.0 {
        0
    } else {
        v.round().min(65535.0) as u16
    }
}

impl ResultBlock {
    /// The 24 registers, written all at once.
    pub fn encode(&self) -> [u16; RESULT_LEN as usize] {
        let mut w = [0u16; RESULT_LEN as usize];
        w[ir::RESPONSE_ID] = self.response_id;
        w[ir::STATE] = self.state as u16;
        w[ir::STATUS] = self.status.map_or(0, |s| s.code()) as u16;
        w[ir::HEARTBEAT] = self.heartbeat;
        let mut put = |at: usize, v: [u16; 2]| w[at..at + 2].copy_from_slice(&v);
        put(ir::SEQUENCE, u32_words(self.sequence));
        if self.status == Some(Status::Found) {
            put(ir::X_UM, i32_words(mm_to_um(self.centre_mm[0])));
            put(ir::Y_UM, i32_words(mm_to_um(self.centre_mm[1])));
            put(ir::Z_UM, i32_words(mm_to_um(self.centre_mm[2])));
            put(ir::RADIUS_UM, i32_words(mm_to_um(self.radius_mm)));
        }
        put(ir::PROBE_I32, i32_words(PROBE_I32));
        put(ir::PROBE_F32, f32_words(PROBE_F32));
        if self.status == Some(Status::Found) {
            w[ir::CONFIDENCE_PERMILLE] = sat_u16(self.confidence.clamp(0.0, 1.0) * 1000.0);
            w[ir::UNCERTAINTY_UM] = sat_u16(self.uncertainty_mm * 1000.0);
        }
        if self.state == State::Done {
            w[ir::ELAPSED_MS] = sat_u16(self.elapsed_ms);
            w[ir::CAPTURE_AGE_S] = sat_u16(self.capture_age_s);
        }
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn word_order_is_high_word_first() {
        assert_eq!(i32_words(PROBE_I32), [0x0102, 0x0304]);
        // 1.0f32 is 0x3F800000
        assert_eq!(f32_words(1.0), [0x3F80, 0x0000]);
        assert_eq!(i32_words(-1), [0xFFFF, 0xFFFF]);
        assert_eq!(i32_words(-305_000), [0xFFFB, 0x5898]);
        assert_eq!(u32_words(0x0001_0000), [1, 0]);
    }

    proptest! {
        #[test]
        fn i32_round_trips(v in any::<i32>()) {
            prop_assert_eq!(words_i32(i32_words(v)), v);
        }

        #[test]
        fn u32_round_trips(v in any::<u32>()) {
            prop_assert_eq!(words_u32(u32_words(v)), v);
        }

        #[test]
        fn f32_round_trips_bit_for_bit(bits in any::<u32>()) {
            let v = f32::from_bits(bits);
            prop_assert_eq!(words_f32(f32_words(v)).to_bits(), bits);
        }

        #[test]
        fn micrometres_round_to_nearest(mm in -2_000_000.0f64..2_000_000.0) {
            let um = mm_to_um(mm);
            prop_assert!((f64::from(um) - mm * 1000.0).abs() <= 0.5 + 1e-6);
        }
    }

    #[test]
    fn saturation() {
        assert_eq!(mm_to_um(1e12), i32::MAX);
        assert_eq!(mm_to_um(-1e12), i32::MIN);
        assert_eq!(mm_to_um(f64::NAN), 0);
        assert_eq!(mm_to_um(f64::INFINITY), 0);
        assert_eq!(sat_u16(70_000.0), 65535);
        assert_eq!(sat_u16(f64::INFINITY), 65535);
        assert_eq!(sat_u16(-3.0), 0);
        assert_eq!(sat_u16(f64::NAN), 0);
        assert_eq!(sat_u16(12.4), 12);
        assert_eq!(sat_u16(12.5), 13);
    }

    #[test]
    fn a_found_block() {
        let b = ResultBlock {
            response_id: 77,
            state: State::Done,
            status: Some(Status::Found),
            heartbeat: 9,
            sequence: 0x0002_0003,
            centre_mm: [305.0004, -0.0126, 170.25],
            radius_mm: 20.0,
            confidence: 0.9996,
            uncertainty_mm: 70.0,
            elapsed_ms: 4.6,
            capture_age_s: 12.0,
        };
        let w = b.encode();
        assert_eq!(w.len(), 24);
        assert_eq!(w[ir::RESPONSE_ID], 77);
        assert_eq!(w[ir::STATE], 2);
        assert_eq!(w[ir::STATUS], 0);
        assert_eq!(w[ir::HEARTBEAT], 9);
        assert_eq!(words_u32([w[4], w[5]]), 0x0002_0003);
        assert_eq!(words_i32([w[6], w[7]]), 305_000);
        assert_eq!(words_i32([w[8], w[9]]), -13);
        assert_eq!(words_i32([w[10], w[11]]), 170_250);
        assert_eq!(words_i32([w[12], w[13]]), 20_000);
        assert_eq!(w[ir::CONFIDENCE_PERMILLE], 1000);
        assert_eq!(w[ir::UNCERTAINTY_UM], 65535, "70 mm saturates");
        assert_eq!(w[ir::ELAPSED_MS], 5);
        assert_eq!(w[ir::CAPTURE_AGE_S], 12);
        assert_eq!([w[18], w[19]], [0, 0]);
        assert_eq!(words_i32([w[20], w[21]]), PROBE_I32);
        assert_eq!(words_f32([w[22], w[23]]), 1.0);
    }

    #[test]
    fn a_refusal_carries_no_figures() {
        let b = ResultBlock {
            response_id: 5,
            state: State::Done,
            status: Some(Status::UnknownBay),
            centre_mm: [1.0, 2.0, 3.0],
            confidence: 0.5,
            ..Default::default()
        };
        let w = b.encode();
        assert_eq!(w[ir::STATUS] as i16, -3);
        assert!(w[6..16].iter().all(|v| *v == 0));
        assert_eq!(
            words_i32([w[20], w[21]]),
            PROBE_I32,
            "the probes are always there"
        );
    }

    #[test]
    fn every_status_code_round_trips() {
        for s in [
            Status::Found,
            Status::PortNotFound,
            Status::Internal,
            Status::NoCapture,
            Status::UnknownBay,
            Status::Busy,
            Status::Timeout,
            Status::StorageUnavailable,
            Status::InvalidCommand,
        ] {
            assert_eq!(Status::from_code(s.code()), Some(s));
            let w = ResultBlock {
                status: Some(s),
                ..Default::default()
            }
            .encode();
            assert_eq!(w[ir::STATUS] as i16, s.code());
        }
        assert_eq!(Status::from_code(2), None);
    }
}
