//! portloc: locates a tanker's filling port from layered 2D laser scans.
//!
//! `engine` is pure computation. Everything else is an adapter around it.
pub mod engine;
