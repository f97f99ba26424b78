//! The streaming service: wire messages, key expressions, the zenoh
//! transport (the only module that imports zenoh), the filter daemon and
//! its parts, the simulated receiver task and the estimate watcher.
//! Imports `eval`, `filter` and `model`.

pub mod daemon;
pub mod keys;
pub mod receiver;
pub mod transport;
pub mod watch;
pub mod wire;
