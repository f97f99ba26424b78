//! Keys that the filter in force does not read, so `emloc twin` and the
//! daemon can warn about a file that says more than it does.

use super::*;

impl Scenario {
    /// Keys whose values the filter in force does not use (listed in the
    /// docs as "used only by ..."): a file that sets one says something the
    /// filter will not do. All are errors of [`Self::validate`] but
    /// `filter.process_noise_m`, a note: the shipped files keep the paper's
    /// random walk there for `method = "paper"` (`config/paper.toml`: "drop
    /// this line for the best static method").
    pub fn unused_keys(&self) -> Vec<UnusedKey> {
        let mut out = self.unused_filter_keys();
        self.unused_noise_and_daemon_keys(&mut out);
        out
    }

    /// `[filter]` keys the method, motion or likelihood in force does not read.
    pub(in crate::model::scenario) fn unused_filter_keys(&self) -> Vec<UnusedKey> {
        let f = &self.filter;
        let motion = self.motion();
        let method = self.method();
        let mut out = Vec::new();
        let mut add = |field: &'static str, error: bool, message: String| out.push(UnusedKey { field, error, message });
        let zero = [0.0; 3];
        if motion == MotionKind::ConstantVelocity
            && f.prior_velocity_min_mps[0] == f.prior_velocity_max_mps[0]
            && f.prior_velocity_min_mps[1] == f.prior_velocity_max_mps[1]
        {
            add(
                "filter.motion",
                true,
                "\"constant_velocity\" needs a velocity prior box, prior_velocity_min_mps < prior_velocity_max_mps \
                 in x or y (m/s): without one every particle starts with the same velocity and the velocity is \
                 not estimated"
                    .into(),
            );
        }
        let motion_is = format!("the motion in force is \"{}\"", motion.as_str());
        if f.process_noise_m != zero && motion != MotionKind::RandomWalk {
            add(
                "filter.process_noise_m",
                false,
                format!("not used: it is the random walk's step, and {motion_is}"),
            );
        }
        if motion != MotionKind::ConstantVelocity {
            for (field, v) in [
                ("filter.process_noise_mps2", f.process_noise_mps2),
                ("filter.prior_velocity_min_mps", f.prior_velocity_min_mps),
                ("filter.prior_velocity_max_mps", f.prior_velocity_max_mps),
            ] {
                if v != zero {
                    add(
                        field,
                        true,
                        format!("not used: only motion \"constant_velocity\" reads it, and {motion_is}"),
                    );
                }
            }
        }
        let method_is = format!("the method in force is \"{}\"", method.as_str());
        if method != MethodKind::ResampleMove {
            if f.mcmc_moves != default_mcmc_moves() {
                add(
                    "filter.mcmc_moves",
                    true,
                    format!("not used: only method \"resample_move\" makes MCMC moves, and {method_is}"),
                );
            }
            if f.mcmc_mixed_correlation != default_mcmc_mixed_correlation() {
                add(
                    "filter.mcmc_mixed_correlation",
                    true,
                    format!("not used: only method \"resample_move\" makes MCMC moves, and {method_is}"),
                );
            }
            if !f.mcmc_delayed_acceptance {
                add(
                    "filter.mcmc_delayed_acceptance",
                    true,
                    format!("not used: only method \"resample_move\" makes MCMC moves, and {method_is}"),
                );
            }
            if f.history_window != default_history_window() {
                add(
                    "filter.history_window",
                    true,
                    format!("not used: only method \"resample_move\" reads a history, and {method_is}"),
                );
            }
        }
        if method == MethodKind::Paper && f.ess_threshold != default_ess_threshold() {
            add(
                "filter.ess_threshold",
                true,
                "not used: method \"paper\" resamples every step".into(),
            );
        }
        if !f.estimate_amplitude && f.amplitude_prior != default_amplitude_prior() {
            add(
                "filter.amplitude_prior",
                true,
                "not used: it is the prior of |s| when estimate_amplitude = true, which is not set".into(),
            );
        }
        if f.likelihood == LikelihoodKind::Amplitude && f.use_phase == Some(true) {
            add(
                "filter.use_phase",
                true,
                "not used with likelihood = \"amplitude\" (the modulus only): set likelihood = \"complex\" to use the phase"
                    .into(),
            );
        }
        if !self.phase_stages() {
            let why = if f.likelihood == LikelihoodKind::Amplitude {
                "likelihood is \"amplitude\"".to_string()
            } else if method != MethodKind::ResampleMove {
                method_is.clone()
            } else {
                "use_phase is false".to_string()
            };
            let message = || {
                format!(
                    "not used: only the phase stages read it (complex data, method \"resample_move\", the phase used), and {why}"
                )
            };
            if f.phase_nuisance != PhaseNuisance::Auto {
                add("filter.phase_nuisance", true, message());
            }
            if f.phase_window != default_phase_window() {
                add("filter.phase_window", true, message());
            }
            if f.phase_max_gap_ticks != default_phase_max_gap_ticks() {
                add("filter.phase_max_gap_ticks", true, message());
            }
            if f.phase_noise_rad_per_sqrt_s != 0.0 {
                add("filter.phase_noise_rad_per_sqrt_s", true, message());
            }
            if f.frequency_random_walk_hz_per_sqrt_s != 0.0 {
                add("filter.frequency_random_walk_hz_per_sqrt_s", true, message());
            }
        }
        if f.shadowing_db > 0.0 && self.likelihood_used() == LikelihoodKind::Complex {
            add(
                "filter.shadowing_db",
                true,
                format!(
                    "not used: {method_is} with the phase, which weighs the complex residual (Eq. 8), not the modulus"
                ),
            );
        }
        if f.amplitude_model != AmplitudeModel::Rice && self.likelihood_used() == LikelihoodKind::Complex {
            add(
                "filter.amplitude_model",
                true,
                format!(
                    "not used: {method_is} with the phase, which weighs the complex residual (Eq. 8), not the modulus"
                ),
            );
        }
        out
    }

    /// `[noise]` keys whose partner key is 0, and `[daemon]` keys the motion
    /// in force makes moot, appended to `out`.
    pub(in crate::model::scenario) fn unused_noise_and_daemon_keys(&self, out: &mut Vec<UnusedKey>) {
        let motion = self.motion();
        let mut add = |field: &'static str, error: bool, message: String| out.push(UnusedKey { field, error, message });
        let n = &self.noise;
        if n.receiver_position_correlation_s != 0.0 && n.receiver_position_sigma_m == 0.0 {
            add(
                "noise.receiver_position_correlation_s",
                true,
                "not used: it is the time constant of the receiver position error, and receiver_position_sigma_m is 0"
                    .into(),
            );
        }
        if n.shadowing_correlation_s != 0.0 && n.shadowing_db == 0.0 {
            add(
                "noise.shadowing_correlation_s",
                true,
                "not used: it is the time constant of the shadowing, and shadowing_db is 0".into(),
            );
        }
        if n.interference_strength != 0.0 && n.interference_rate == 0.0 {
            add(
                "noise.interference_strength",
                true,
                "not used: it is the strength of interference hits, and interference_rate is 0".into(),
            );
        }
        if n.interference_rate != 0.0 && n.interference_strength == 0.0 {
            add(
                "noise.interference_rate",
                true,
                "not used: a hit adds interference_strength x the amplitude, and interference_strength is 0".into(),
            );
        }
        if motion == MotionKind::Static && self.daemon.reorder_window_s != default_reorder_window() {
            add(
                "daemon.reorder_window_s",
                true,
                "not used: with motion \"static\" the daemon assimilates late samples whatever their age".into(),
            );
        }
    }
}

/// A key the filter in force does not read ([`Scenario::unused_keys`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnusedKey {
    /// The key, e.g. `filter.mcmc_moves`.
    pub field: &'static str,
    /// An error of [`Scenario::validate`] (else a note to print).
    pub error: bool,
    /// Why it is not used, one line.
    pub message: String,
}

impl std::fmt::Display for UnusedKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}
