//! Command tooling, not the engine: the flags the binaries share, the
//! loopback demo, the load test, the benchmark, the exports (GeoJSON, KML,
//! CSV, GPX), the record and replay commands, the TAK bridge, the live
//! page with its offline tiles, and the zenoh router. Nothing below imports from here.

pub mod bench;
pub mod cli;
pub mod declare;
pub mod demo;
pub mod export;
pub mod filterd;
pub mod loadtest;
pub mod mesh;
pub mod record;
pub mod router;
pub mod tak;
pub mod web;
