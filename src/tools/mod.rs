//! Command tooling, not the engine: the flags the binaries share, the
//! loopback demo, the load test, the benchmark, the exports (GeoJSON, KML,
//! CSV, GPX), the record and replay commands, the TAK bridge, the live
//! page with its offline tiles, the zenoh router, and what they read of
//! the host (`/proc`: [`procfs`]). Nothing below imports from here.
//!
//! All but the flags ([`cli`]), the exit status ([`exit`]), the daemon's
//! command ([`filterd`]), the router and `declare` are behind the `tools` cargo feature (on by
//! default), so that a build without it carries none of their crates.

#[cfg(feature = "tools")]
pub mod bench;
pub mod cli;
pub mod declare;
#[cfg(feature = "tools")]
pub mod demo;
pub mod exit;
#[cfg(feature = "tools")]
pub mod export;
pub mod filterd;
#[cfg(feature = "tools")]
pub mod loadtest;
#[cfg(feature = "tools")]
pub mod mesh;
#[cfg(feature = "tools")]
pub mod procfs;
#[cfg(feature = "tools")]
pub mod record;
#[cfg(feature = "tools")]
pub mod report;
pub mod router;
pub mod rx;
#[cfg(feature = "tools")]
pub mod tak;
#[cfg(feature = "tools")]
pub mod twin;
#[cfg(feature = "tools")]
pub mod watch;
#[cfg(feature = "tools")]
pub mod web;
