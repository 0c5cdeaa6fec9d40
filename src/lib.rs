//! portloc: locates a tanker's filling port from layered 2D laser scans.
//!
//! `engine` is pure computation. Everything else is an adapter around it:
//! `api` (wire types and use cases), `http` (axum), `storage`, `jobs`, and
//! the CLI in `main.rs`.
pub mod api;
pub mod auth;
pub mod config;
pub mod config_file;
pub mod engine;
pub mod formats;
pub mod http;
pub mod jobs;
pub mod malloc;
pub mod modbus;
pub mod plot;
pub mod problem;
pub mod simulate;
pub mod storage;
