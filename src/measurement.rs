//! The measurement model (Eq. 7) and its log-likelihoods (Eq. 8).
//!
//! A sample d is one receiver's complex value at time t. Given an emitter
//! hypothesis G (a particle), Eq. 7 predicts m = g(G) (see
//! [`crate::propagation`]); the noise has sigma_m = `relative_sigma` times the
//! predicted amplitude on the real and the imaginary part each (Sect. 5.1).
//!
//! - `complex`: Eq. 8 as written, per complex sample
//!   log p = -|m - d|^2 / (2 sigma^2) - ln(2 pi sigma^2).
//! - `amplitude`: the modulus only. |d| is Rician with nu = |m|, sigma; at
//!   the paper's SNR (nu / sigma = 20) it is Gaussian to within 1e-3:
//!   log p = -(|d| - |m|)^2 / (2 sigma^2) - ln(sigma) - ln(2 pi) / 2.
//!
//! Everything is a log density; nothing here exponentiates.

use num_complex::Complex64;
use serde::{Deserialize, Serialize};

use crate::propagation::{frac, frac_product, gain_linear, norm, Propagation, ReceiverState, Vec3};
use crate::scenario::{LikelihoodKind, Scenario};

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// One receiver's sample at one time, as the filter sees it: the
/// receiver's own reported state and the complex value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub receiver: String,
    pub seq: u64,
    pub t_s: f64,
    pub rx: ReceiverState,
    pub value: Complex64,
}

/// Per-sample constants of Eq. 7, computed once and shared by every
/// particle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PreparedSample {
    pub t_s: f64,
    pub p: Vec3,
    pub v: Vec3,
    pub has_speed: bool,
    /// k (linear LNA gain); multiplied by |s| (or exp of the log-amplitude
    /// state) for the amplitude scale.
    pub gain: f64,
    /// f / c, turns per metre of path.
    pub f_over_c: f64,
    /// Multiplier of v cos(theta) giving the Doppler turns.
    pub doppler_factor: f64,
    /// frac(f - f_r) + frac(f t), turns.
    pub const_turns: f64,
    pub re: f64,
    pub im: f64,
    pub modulus: f64,
}

/// The emitter measurement model: which likelihood, the noise level, and
/// the emitter's known signal parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EmitterModel {
    pub kind: LikelihoodKind,
    pub relative_sigma: f64,
    /// |s|, used when the amplitude is not a state.
    pub amplitude: f64,
    pub frequency_hz: f64,
    pub propagation: Propagation,
}

/// A measurement model evaluates log p(d | particle) for every particle.
///
/// The filter is generic over it; the per-particle loop is inside, so
/// there is one call per sample, not per particle.
pub trait MeasurementModel: Sync {
    type Obs: Sync;
    type Prepared: Sync + Copy;
    /// The per-sample constants.
    fn prepare(&self, obs: &Self::Obs) -> Self::Prepared;
    /// log p(obs | x_i) for one particle at `pos` with log-amplitude `log_amp`
    /// (ln |s|; ignored when the amplitude is known).
    fn log_likelihood_one(&self, s: &Self::Prepared, pos: Vec3, log_amp: Option<f64>) -> f64;
    /// Value, gradient and Hessian of log p(sample | theta) at theta =
    /// (x, y, z, ln|s|), for the history summary of `resample_move`; `None`
    /// when the model has no smooth expansion. The ln|s| entries are zero
    /// unless `amplitude_is_state`.
    fn taylor(&self, _s: &Self::Prepared, _theta: &[f64; 4], _amplitude_is_state: bool) -> Option<Taylor> {
        None
    }
    /// The time of a prepared sample, s.
    fn sample_time(&self, _s: &Self::Prepared) -> f64 {
        0.0
    }
    /// The receiver position of a prepared sample, if the model has one.
    fn receiver_position(&self, _s: &Self::Prepared) -> Option<Vec3> {
        None
    }
    /// `out[i] += log p(obs | x_i)` over a slice of particles.
    fn add_log_likelihood(
        &self,
        s: &Self::Prepared,
        x: &[f64],
        y: &[f64],
        z: &[f64],
        log_amp: Option<&[f64]>,
        out: &mut [f64],
    ) {
        match log_amp {
            None => {
                for i in 0..out.len() {
                    out[i] += self.log_likelihood_one(s, [x[i], y[i], z[i]], None);
                }
            }
            Some(la) => {
                for i in 0..out.len() {
                    out[i] += self.log_likelihood_one(s, [x[i], y[i], z[i]], Some(la[i]));
                }
            }
        }
    }
}

/// (value, gradient, Hessian) of a log-likelihood term in (x, y, z, ln|s|).
pub type Taylor = (f64, [f64; 4], [[f64; 4]; 4]);

impl EmitterModel {
    pub fn from_scenario(s: &Scenario) -> Self {
        Self {
            kind: s.filter.likelihood,
            relative_sigma: s.noise.relative_sigma,
            amplitude: s.emitter.amplitude,
            frequency_hz: s.emitter.frequency_hz,
            propagation: Propagation::from_scenario(s),
        }
    }

    /// Predicted amplitude and phase (turns) for one particle.
    #[inline]
    pub fn predict(&self, s: &PreparedSample, pos: Vec3, log_amp: Option<f64>) -> (f64, f64) {
        let dx = pos[0] - s.p[0];
        let dy = pos[1] - s.p[1];
        let dz = pos[2] - s.p[2];
        let d = (dx * dx + dy * dy + dz * dz).sqrt();
        let scale = match log_amp {
            Some(la) => s.gain * la.exp(),
            None => s.gain * self.amplitude,
        };
        let a = scale / d;
        let vcos = if s.has_speed {
            -(dx * s.v[0] + dy * s.v[1] + dz * s.v[2]) / d
        } else {
            0.0
        };
        let turns = s.const_turns - frac_product(s.f_over_c, d) + vcos * s.doppler_factor;
        (a, frac(turns))
    }
}

impl MeasurementModel for EmitterModel {
    type Obs = Observation;
    type Prepared = PreparedSample;

    fn prepare(&self, obs: &Observation) -> PreparedSample {
        let f = self.frequency_hz;
        PreparedSample {
            t_s: obs.t_s,
            p: obs.rx.position_m,
            v: obs.rx.velocity_mps,
            has_speed: norm(obs.rx.velocity_mps) > 0.0,
            gain: gain_linear(obs.rx.lna_gain_db),
            f_over_c: f / self.propagation.speed_of_light_mps,
            doppler_factor: self.propagation.doppler_factor(f, obs.t_s),
            const_turns: self.propagation.constant_turns(f, &obs.rx, obs.t_s),
            re: obs.value.re,
            im: obs.value.im,
            modulus: obs.value.norm(),
        }
    }

    fn taylor(&self, s: &PreparedSample, theta: &[f64; 4], amplitude_is_state: bool) -> Option<Taylor> {
        if self.kind != LikelihoodKind::Amplitude {
            return None;
        }
        let rel = [theta[0] - s.p[0], theta[1] - s.p[1], theta[2] - s.p[2]];
        let d2 = crate::propagation::dot(rel, rel);
        let ln_amp = if amplitude_is_state {
            theta[3]
        } else {
            self.amplitude.ln()
        };
        let u = s.gain.ln() + ln_amp - 0.5 * d2.ln();
        let (l, l1, l2) = amplitude_ll_in_u(s.modulus, u, self.relative_sigma);
        // du/dx = -(G - P) / d^2; du/dln|s| = 1
        let mut du = [
            -rel[0] / d2,
            -rel[1] / d2,
            -rel[2] / d2,
            if amplitude_is_state { 1.0 } else { 0.0 },
        ];
        if !amplitude_is_state {
            du[3] = 0.0;
        }
        let mut g = [0.0; 4];
        let mut h = [[0.0; 4]; 4];
        for a in 0..4 {
            g[a] = l1 * du[a];
            for b in 0..4 {
                // d2u/dx dx' = -I / d^2 + 2 (G-P)(G-P)' / d^4 (position block only)
                let d2u = if a < 3 && b < 3 {
                    (if a == b { -1.0 / d2 } else { 0.0 }) + 2.0 * rel[a] * rel[b] / (d2 * d2)
                } else {
                    0.0
                };
                h[a][b] = l2 * du[a] * du[b] + l1 * d2u;
            }
        }
        Some((l, g, h))
    }

    /// The vectorised kernels of [`crate::kernel`] for a known emitter
    /// strength; the per-particle reference otherwise.
    fn add_log_likelihood(
        &self,
        s: &PreparedSample,
        x: &[f64],
        y: &[f64],
        z: &[f64],
        log_amp: Option<&[f64]>,
        out: &mut [f64],
    ) {
        match (log_amp, self.kind) {
            (None, LikelihoodKind::Amplitude) => {
                crate::kernel::add_amplitude(s, s.gain * self.amplitude, self.relative_sigma, x, y, z, out)
            }
            (None, LikelihoodKind::Complex) => {
                crate::kernel::add_complex(s, s.gain * self.amplitude, self.relative_sigma, x, y, z, out)
            }
            (Some(la), _) => {
                for i in 0..out.len() {
                    out[i] += self.log_likelihood_one(s, [x[i], y[i], z[i]], Some(la[i]));
                }
            }
        }
    }

    fn sample_time(&self, s: &PreparedSample) -> f64 {
        s.t_s
    }

    fn receiver_position(&self, s: &PreparedSample) -> Option<Vec3> {
        Some(s.p)
    }

    #[inline]
    fn log_likelihood_one(&self, s: &PreparedSample, pos: Vec3, log_amp: Option<f64>) -> f64 {
        let (a, turns) = self.predict(s, pos, log_amp);
        let sigma = self.relative_sigma * a;
        match self.kind {
            LikelihoodKind::Amplitude => {
                let z = (s.modulus - a) / sigma;
                -0.5 * z * z - sigma.ln() - 0.5 * LN_2PI
            }
            LikelihoodKind::Complex => {
                let (sin, cos) = (std::f64::consts::TAU * turns).sin_cos();
                let er = s.re - a * cos;
                let ei = s.im - a * sin;
                -(er * er + ei * ei) / (2.0 * sigma * sigma) - (LN_2PI + 2.0 * sigma.ln())
            }
        }
    }
}

/// Derivatives of the amplitude log-likelihood with respect to
/// u = ln(predicted amplitude): (l, dl/du, d2l/du2). Used by the CRLB and by
/// the second-order history summary of `resample_move`.
///
/// With q = |d| e^-u: l = -(q - 1)^2 / (2 r^2) - u - ln r - ln(2 pi)/2.
#[inline]
pub fn amplitude_ll_in_u(modulus: f64, u: f64, r: f64) -> (f64, f64, f64) {
    let q = modulus * (-u).exp();
    let l = -(q - 1.0) * (q - 1.0) / (2.0 * r * r) - u - r.ln() - 0.5 * LN_2PI;
    let d1 = (q - 1.0) * q / (r * r) - 1.0;
    let d2 = -q * (2.0 * q - 1.0) / (r * r);
    (l, d1, d2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::propagation::Truth;

    fn paper_obs(model: &EmitterModel, i: usize, t: f64) -> (Observation, Truth) {
        let s = Scenario::paper();
        let truth = Truth::from_scenario(&s);
        let (rx, r) = truth.received(i, t);
        let _ = model;
        (
            Observation {
                receiver: s.receivers[i].id.clone(),
                seq: 1,
                t_s: t,
                rx,
                value: r.complex(),
            },
            truth,
        )
    }

    #[test]
    fn prediction_matches_propagation() {
        let s = Scenario::paper();
        for kind in [LikelihoodKind::Amplitude, LikelihoodKind::Complex] {
            let mut m = EmitterModel::from_scenario(&s);
            m.kind = kind;
            let (obs, truth) = paper_obs(&m, 2, 7.0);
            let p = m.prepare(&obs);
            let (a, turns) = m.predict(&p, truth.emitter.position_m, None);
            let (_, r) = truth.received(2, 7.0);
            approx::assert_relative_eq!(a, r.amplitude, max_relative = 1e-14);
            let d = (turns - r.phase_turns).abs();
            assert!(d.min(1.0 - d) < 1e-9);
        }
    }

    #[test]
    fn likelihood_peaks_at_truth_and_complex_is_sharp() {
        let s = Scenario::paper();
        let mut m = EmitterModel::from_scenario(&s);
        let (obs, truth) = paper_obs(&m, 0, 1.0);
        let g = truth.emitter.position_m;
        for kind in [LikelihoodKind::Amplitude, LikelihoodKind::Complex] {
            m.kind = kind;
            let p = m.prepare(&obs);
            let at = m.log_likelihood_one(&p, g, None);
            let off = m.log_likelihood_one(&p, [g[0] + 2000.0, g[1], g[2]], None);
            assert!(at > off, "{kind:?}: {at} <= {off}");
        }
        // Eq. 8 taken literally: 0.75 m of range (a quarter wavelength at
        // 100 MHz) turns the phase by pi/2 and costs a^2 / sigma^2 = 1 / r^2
        // = 400 per receiver (1600 for the four of a tick).
        m.kind = LikelihoodKind::Complex;
        let p = m.prepare(&obs);
        let rel = crate::propagation::sub(g, obs.rx.position_m);
        let d = norm(rel);
        let shifted = [
            g[0] + rel[0] / d * 0.75,
            g[1] + rel[1] / d * 0.75,
            g[2] + rel[2] / d * 0.75,
        ];
        let drop = m.log_likelihood_one(&p, g, None) - m.log_likelihood_one(&p, shifted, None);
        assert!((drop - 400.0).abs() < 10.0, "drop {drop}");
    }

    #[test]
    fn u_derivatives_match_finite_differences() {
        let (m, r) = (1.3, 0.05);
        for &u in &[0.0, 0.2, 0.3] {
            let (_, d1, d2) = amplitude_ll_in_u(m, u, r);
            let h = 1e-5;
            let lp = amplitude_ll_in_u(m, u + h, r).0;
            let lm = amplitude_ll_in_u(m, u - h, r).0;
            let l0 = amplitude_ll_in_u(m, u, r).0;
            approx::assert_relative_eq!(d1, (lp - lm) / (2.0 * h), max_relative = 1e-5, epsilon = 1e-4);
            approx::assert_relative_eq!(d2, (lp - 2.0 * l0 + lm) / (h * h), max_relative = 1e-3);
        }
        // and the u-form equals the direct Gaussian form
        let (l, _, _) = amplitude_ll_in_u(1.1, 0.0, 0.05);
        let z: f64 = (1.1 - 1.0) / 0.05;
        approx::assert_relative_eq!(l, -0.5 * z * z - 0.05f64.ln() - 0.5 * LN_2PI, max_relative = 1e-12);
    }
}
