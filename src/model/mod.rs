//! What the world is: the scenario schema, the signal a receiver records
//! (Eq. 1-5), the measurement models (Eq. 7-8, amplitude and phase), the
//! emitter's motion (Eq. 6) and the simulated receivers with their
//! nuisances and the errors of real radios. Imports nothing else from the
//! crate.

pub mod geodetic;
pub mod impairments;
pub mod measurement;
pub mod motion;
pub mod propagation;
pub mod scenario;
pub mod simulate;
pub mod tone;
