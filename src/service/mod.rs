//! The streaming service: wire messages, key expressions, the zenoh
//! transport (the only module that imports zenoh), the filter daemon and
//! its parts, the simulated receiver task, the estimate watcher, and
//! recordings (MCAP files) with their recorder and replayer.
//! Imports `eval`, `filter` and `model`.

pub mod daemon;
pub mod foxglove;
pub mod geo;
pub mod iq;
pub mod keys;
pub mod position;
pub mod receiver;
#[cfg(feature = "tools")]
pub mod record;
#[cfg(feature = "tools")]
pub mod recording;
pub mod rtl_tcp;
pub mod sigmf;
pub mod sigmf_twin;
pub mod track;
pub mod transport;
pub mod watch;
pub mod wire;
