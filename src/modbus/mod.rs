//! The PLC's own language: a Modbus TCP face beside REST.
//!
//! - `registers`: the register map and its codec (pure).
//! - `face`: the handshake (request_id, busy/done, heartbeat) over a
//!   `PlcBackend`, which runs the locate.
//! - `server`: tokio-modbus serving with an allow-list, a connection limit,
//!   an idle timeout and keepalive.

pub mod face;
pub mod registers;
pub mod server;

pub use face::{FaceConfig, PlcAnswer, PlcBackend, PlcFace, PlcRequest};
pub use registers::Status;
pub use server::{serve, ModbusConfig};
