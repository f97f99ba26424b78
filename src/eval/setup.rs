//! A scenario made into a filter: the filter's own configuration from the
//! file's schema, its motion and measurement models, and its seeded RNG.
//! The twin and the daemon both build their filter here.

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::filter::{Filter, FilterConfig, Method, Resampling};
use crate::model::measurement::EmitterModel;
use crate::model::motion::Motion;
use crate::model::scenario::{MethodKind, ResamplingKind, Scenario};

/// The filter the scenario describes.
pub type EmitterFilter = Filter<Motion, EmitterModel, Xoshiro256PlusPlus>;

/// Seed of the filter's RNG in the run seeded `run_seed`.
pub fn filter_seed(run_seed: u64) -> u64 {
    run_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5EED_F117_E200_0000
}

/// Build the scenario's filter with its own seeded RNG.
pub fn build_filter(s: &Scenario, run_seed: u64) -> EmitterFilter {
    Filter::new(
        filter_config(s),
        Motion::from_scenario(s),
        EmitterModel::from_scenario(s),
        Xoshiro256PlusPlus::seed_from_u64(filter_seed(run_seed)),
    )
}

/// The filter's configuration of scenario `s`.
pub fn filter_config(s: &Scenario) -> FilterConfig {
    {
        let f = &s.filter;
        let has_vel = s.motion() == crate::model::scenario::MotionKind::ConstantVelocity;
        FilterConfig {
            method: method(s.method()),
            particles: f.particles,
            resampling: resampling(f.resampling),
            ess_threshold: f.ess_threshold,
            mcmc_moves: f.mcmc_moves,
            mcmc_mixed_correlation: f.mcmc_mixed_correlation,
            mcmc_delayed_acceptance: f.mcmc_delayed_acceptance,
            history_window: f.history_window,
            prior: crate::filter::Prior {
                min_m: f.prior_min_m,
                max_m: f.prior_max_m,
                velocity_mps: has_vel.then_some((f.prior_velocity_min_mps, f.prior_velocity_max_mps)),
                log_amp: f
                    .estimate_amplitude
                    .then(|| [f.amplitude_prior[0].ln(), f.amplitude_prior[1].ln()]),
            },
            consistency: (f.consistency_window > 0 || f.silence_test).then_some(
                crate::filter::consistency::ConsistencyConfig {
                    window: f.consistency_window,
                    silence: f.silence_test,
                },
            ),
            phase: s.phase_stages().then(|| {
                let mut ladder = vec![crate::filter::Stage::Amplitude, crate::filter::Stage::SecondDifference];
                if !s.phase_marginalises_frequency() {
                    ladder.push(crate::filter::Stage::FirstDifference);
                }
                crate::filter::PhaseConfig {
                    ladder,
                    sigma_turns: crate::model::measurement::phase_noise_sd_rad(s.noise.relative_sigma)
                        / std::f64::consts::TAU,
                    noise_dof: crate::filter::phase::NOISE_PRIOR_DOF,
                    max_gap_s: f.phase_max_gap_ticks * s.dt_s,
                    window: f.phase_window,
                    wander: crate::filter::phase::Wander {
                        phase_walk: f.phase_noise_rad_per_sqrt_s / std::f64::consts::TAU,
                        frequency_walk: f.frequency_random_walk_hz_per_sqrt_s,
                    },
                    tick_s: s.dt_s,
                }
            }),
        }
    }
}

/// The file's method as the filter's.
pub fn method(m: MethodKind) -> Method {
    match m {
        MethodKind::Paper => Method::Paper,
        MethodKind::Sir => Method::Sir,
        MethodKind::LiuWest => Method::LiuWest,
        MethodKind::ResampleMove => Method::ResampleMove,
    }
}

/// The file's resampling scheme as the filter's.
pub fn resampling(r: ResamplingKind) -> Resampling {
    match r {
        ResamplingKind::Multinomial => Resampling::Multinomial,
        ResamplingKind::Systematic => Resampling::Systematic,
        ResamplingKind::Stratified => Resampling::Stratified,
        ResamplingKind::Residual => Resampling::Residual,
    }
}
