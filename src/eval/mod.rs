//! Judging the filter: the identical-twin experiment (Sect. 5), the
//! Cramér-Rao bounds, the classical baselines, the Eq. 9 metrics and the
//! accuracy report. [`setup`] turns a scenario into a filter: the one path
//! the twin and the daemon share. Imports `filter` and `model` only.

pub mod baselines;
pub mod crlb;
#[cfg(feature = "tools")]
pub mod figures;
pub mod metrics;
#[cfg(feature = "tools")]
pub mod plotting;
#[cfg(feature = "tools")]
pub mod report;
pub mod setup;
pub mod twin;
