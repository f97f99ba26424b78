//! Motion models of the emitter: still, the paper's random walk (Eq. 6)
//! and a nearly-constant-velocity model for a moving emitter: what each
//! one is. Moving particles with them is the filter's
//! ([`crate::filter::motion`]).

use serde::{Deserialize, Serialize};

use crate::model::scenario::{MotionKind, Scenario};

/// The three motion models of `filter.motion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Motion {
    Static,
    /// Eq. 6: s_k = s_{k-1} + nu, nu ~ N(0, diag(sigma^2)), per step
    /// (the paper's sigma is per step of dt; it is not scaled with dt).
    RandomWalk {
        sigma_m: [f64; 3],
    },
    /// Position and velocity; white acceleration with spectral sigma q
    /// (m/s^2) per axis: the discrete NCV model.
    ConstantVelocity {
        q_mps2: [f64; 3],
    },
}

impl Motion {
    pub fn from_scenario(s: &Scenario) -> Self {
        match s.motion() {
            MotionKind::Static => Motion::Static,
            MotionKind::RandomWalk => Motion::RandomWalk {
                sigma_m: s.filter.process_noise_m,
            },
            MotionKind::ConstantVelocity => Motion::ConstantVelocity {
                q_mps2: s.filter.process_noise_mps2,
            },
        }
    }
}
