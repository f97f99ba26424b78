//! Command tooling, not the engine: the flags the binaries share, the
//! loopback demo, the load test and the benchmark. Nothing below imports
//! from here.

pub mod bench;
pub mod cli;
pub mod demo;
pub mod loadtest;
pub mod web;
