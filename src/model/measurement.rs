//! The measurement model (Eq. 7) and its log-likelihoods (Eq. 8).
//!
//! A sample d is one receiver's complex value at time t. Given an emitter
//! hypothesis G (a particle), Eq. 7 predicts m = g(G) (see
//! [`crate::model::propagation`]); the noise has sigma_m = `relative_sigma` times the
//! predicted amplitude on the real and the imaginary part each (Sect. 5.1).
//!
//! - `complex`: Eq. 8 as written, per complex sample
//!   log p = -|m - d|^2 / (2 sigma^2) - ln(2 pi sigma^2).
//! - `amplitude`: the modulus only. |d| is Rician with nu = a = |m| and
//!   sigma = r a, so |d| / a has a law that depends on r alone, with mean
//!   mu(r) = 1 + r^2/2 + r^4/8 + ... and variance s(r)^2 = 1 + 2 r^2 - mu^2
//!   ([`AmplitudeMoments`]). The likelihood is the Gaussian with those
//!   moments (`filter.amplitude_model = "rice"`, the default), written for
//!   q = |d| / mu: log p = -(q - a)^2 / (2 (r' a)^2) - ln(r' a) - ln(2 pi)/2
//!   with r' = s / mu (a density of q, so ln mu per sample below that of
//!   |d|: a constant). `"gaussian"` is the naive N(a, (r a)^2): its mean is
//!   low by a r^2 / 2, which reads every range long by r^2 / 2 (125 m at
//!   100 km and r = 0.05, 2 km at r = 0.2: more than the bound).
//!
//! Everything is a log density; nothing here exponentiates.

use num_complex::Complex64;
use serde::{Deserialize, Serialize};

use crate::model::propagation::{frac, frac_product, gain_linear, norm, Propagation, ReceiverState, Vec3};
use crate::model::scenario::{AmplitudeModel, LikelihoodKind, Scenario};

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
    /// The standard deviation of `value`'s noise per part as the receiver
    /// measured it (an IQ tone fit's residual), if it did; `None`: the
    /// scenario's `relative_sigma` of the amplitude. Sets the sample's own
    /// relative sigma ([`sample_relative_sigma`]).
    #[serde(default)]
    pub noise_sigma: Option<f64>,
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
    /// The observed phase, turns in (-0.5, 0.5].
    pub phase_turns: f64,
    /// The receiver's phase chain: a stable hash of its id.
    pub chain: u64,
    /// This sample's relative noise sigma per part (r of Eq. 8): the
    /// scenario's `relative_sigma`, or the one its measured noise gives.
    pub sigma: f64,
    /// The relative sd of its modulus for the `amplitude` likelihood (r'
    /// of [`AmplitudeMoments`] for `sigma`).
    pub rel_sd: f64,
}

/// The relative sigma of a sample whose noise was measured: sigma / A per
/// part, with the amplitude A estimated from the sample's power less the
/// noise's (|value|^2 - 2 sigma^2, at least sigma^2: a sample near the
/// noise floor gets r = 1), within [1e-6, 1].
pub fn sample_relative_sigma(value: Complex64, noise_sigma: f64) -> f64 {
    let n2 = noise_sigma * noise_sigma;
    let a = (value.norm_sqr() - 2.0 * n2).max(n2).sqrt();
    (noise_sigma / a).clamp(1e-6, 1.0)
}

/// Moments of the Rician modulus |d| / a of a sample whose complex
/// Gaussian noise has sigma = r a per part (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AmplitudeMoments {
    /// mu = E|d| / a.
    pub mean: f64,
    /// r' = sd(|d|) / E|d|: the relative sigma of the likelihood.
    pub rel_sd: f64,
}

impl AmplitudeMoments {
    /// The moments the `amplitude` likelihood uses for relative noise `r`:
    /// the Rician's for [`AmplitudeModel::Rice`], (1, r) for
    /// [`AmplitudeModel::Gaussian`].
    pub fn of(r: f64, model: AmplitudeModel) -> Self {
        match model {
            AmplitudeModel::Gaussian => Self { mean: 1.0, rel_sd: r },
            AmplitudeModel::Rice => {
                let delta = rice_mean_minus_one(r);
                let mean = 1.0 + delta;
                // E|d|^2 / a^2 = 1 + 2 r^2 exactly; var = 2 r^2 - delta (2 + delta)
                let var = (2.0 * r * r - delta * (2.0 + delta)).max(0.0);
                Self {
                    mean,
                    rel_sd: var.sqrt() / mean,
                }
            }
        }
    }
}

/// E|d| / a - 1 for the Rician with nu = 1 and sigma = r:
/// r sqrt(pi/2) L_{1/2}(-1 / (2 r^2)) - 1, where, with z = 1 / (4 r^2),
/// r sqrt(pi/2) L_{1/2} = r sqrt(pi/2) ((1 + 2z) I0e(z) + 2z I1e(z)) and
/// I0e, I1e the exponentially scaled modified Bessel functions. For large z
/// the asymptotic series of I0e and I1e are summed so the leading 1 cancels
/// exactly (no round-off at small r).
fn rice_mean_minus_one(r: f64) -> f64 {
    let z = 0.25 / (r * r);
    if z < 30.0 {
        let (i0e, i1e) = bessel_i01e_series(z);
        r * (std::f64::consts::PI / 2.0).sqrt() * ((1.0 + 2.0 * z) * i0e + 2.0 * z * i1e) - 1.0
    } else {
        // sqrt(2 pi z) I_nu e(z) = sum t_k, t_0 = 1; with A, B the sums for
        // nu = 0, 1 and r sqrt(pi/2) / sqrt(2 pi z) = r^2:
        // mu - 1 = r^2 (A + 2 z (A + B - 2)).
        let (a, b) = bessel_i01e_asymptotic_sums(z);
        r * r * (1.0 + a + 2.0 * z * (a + b))
    }
}

/// I0(z) e^-z and I1(z) e^-z by their power series (z < 30).
fn bessel_i01e_series(z: f64) -> (f64, f64) {
    let y = 0.25 * z * z;
    let (mut t0, mut s0) = (1.0, 1.0);
    let (mut t1, mut s1) = (1.0, 1.0);
    for k in 1..200 {
        let k = f64::from(k);
        t0 *= y / (k * k);
        t1 *= y / (k * (k + 1.0));
        s0 += t0;
        s1 += t1;
        if t0 < 1e-17 * s0 && t1 < 1e-17 * s1 {
            break;
        }
    }
    let e = (-z).exp();
    (s0 * e, 0.5 * z * s1 * e)
}

/// The asymptotic series of sqrt(2 pi z) I0(z) e^-z and of
/// sqrt(2 pi z) I1(z) e^-z less their leading 1 (z >= 30: the terms fall
/// below 1e-17 long before the series turns).
fn bessel_i01e_asymptotic_sums(z: f64) -> (f64, f64) {
    let (mut t0, mut s0) = (1.0, 0.0);
    let (mut t1, mut s1) = (1.0, 0.0);
    for k in 1..40 {
        let odd = f64::from(2 * k - 1);
        let k8z = 8.0 * f64::from(k) * z;
        t0 *= odd * odd / k8z;
        t1 *= -(4.0 - odd * odd) / k8z;
        s0 += t0;
        s1 += t1;
        if t0.abs() < 1e-18 && t1.abs() < 1e-18 {
            break;
        }
    }
    (s0, s1)
}

/// The emitter measurement model: which likelihood, the noise level, and
/// the emitter's known signal parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EmitterModel {
    pub kind: LikelihoodKind,
    /// r: the noise sigma over the true amplitude, per part (Sect. 5.1).
    pub relative_sigma: f64,
    /// The moments of the `amplitude` likelihood ([`AmplitudeMoments`]).
    pub amplitude_moments: AmplitudeMoments,
    /// Which moments: for samples that carry their own noise.
    pub amplitude_model: AmplitudeModel,
    /// |s|, used when the amplitude is not a state.
    pub amplitude: f64,
    pub frequency_hz: f64,
    pub propagation: Propagation,
    /// The relative sd the amplitude likelihood adds in quadrature for
    /// the shadowing it allows for ([`shadowing_allowance`]); 0: none.
    #[serde(default)]
    pub amplitude_allowance: f64,
}

/// The relative sd that log-normal shadowing of `db` dB adds to each
/// sample's modulus: its sd in nepers (ln 10 / 20 per dB), added in
/// quadrature to the noise's. Only the variance: weighing the samples as
/// independent, the likelihood does not see the shadowing's correlation in
/// time, which the self-check's long-run variance reads in the residuals
/// and adds to the published covariance ([`crate::filter::consistency`]).
/// Widening each sample by the long-run factor instead ((1 + rho) / (1 -
/// rho), 20 for 10 s at 1 s) spreads a 1000-particle cloud too thin for
/// the phase to lock (3 of 6 paper_phase_shadowing seeds lost it, tried).
pub fn shadowing_allowance(db: f64) -> f64 {
    if db <= 0.0 {
        return 0.0;
    }
    db * std::f64::consts::LN_10 / 20.0
}

/// A sample's modulus next to what the model predicts at one particle:
/// what the filter's self-check ([`crate::filter::consistency`]) reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AmplitudeParts {
    /// |d| as received.
    pub modulus_raw: f64,
    /// The modulus the amplitude likelihood compares (|d| over the noise's
    /// mean bias).
    pub modulus: f64,
    /// The predicted amplitude a = k |s| / d.
    pub predicted: f64,
    /// The noise floor under it, sigma per part (r a): what the receiver
    /// records when the emitter is silent.
    pub floor_sigma: f64,
    /// The amplitude likelihood's relative sigma.
    pub rel_sd: f64,
    /// d ln a / d position, 1/m.
    pub grad_ln_amplitude: Vec3,
}

impl AmplitudeParts {
    /// The standardised amplitude residual.
    pub fn residual(&self) -> f64 {
        (self.modulus - self.predicted) / (self.rel_sd * self.predicted)
    }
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
    /// The phase chain (receiver) of a sample, for the phase stages; `None`
    /// when the model has no phase ([`crate::filter::phase`]).
    fn phase_chain(&self, _s: &Self::Prepared) -> Option<u64> {
        None
    }
    /// wrap(observed phase - predicted phase at `pos`), turns in [-0.5, 0.5].
    fn phase_residual_turns(&self, _s: &Self::Prepared, _pos: Vec3) -> f64 {
        0.0
    }
    /// The part of the predicted phase that depends on the emitter
    /// position, unwrapped, turns (for the phase stages' lock test).
    fn phase_geometry_turns(&self, _s: &Self::Prepared, _pos: Vec3) -> f64 {
        0.0
    }
    /// The sample's modulus and the model's prediction at one particle
    /// (`None`: the model has no amplitude).
    fn amplitude_parts(&self, _s: &Self::Prepared, _pos: Vec3, _log_amp: Option<f64>) -> Option<AmplitudeParts> {
        None
    }
    /// d (phase geometry turns) / d position at `pos`, turns per metre
    /// (`None`: no phase).
    fn phase_gradient_turns(&self, _s: &Self::Prepared, _pos: Vec3) -> Option<Vec3> {
        None
    }
    /// The closed form of this sample's log-likelihood for a known emitter
    /// strength, when the model has one: the filter evaluates it with its
    /// vectorised kernels (`filter::kernel::likelihood`).
    fn kernel_form<'a>(&self, _s: &'a Self::Prepared) -> Option<KernelForm<'a>> {
        None
    }
    /// `out[i] += log p(obs | x_i)` over a slice of particles, one particle
    /// at a time: the reference the vectorised kernels are tested against.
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

/// A sample's log-likelihood in a closed form the filter's vectorised
/// kernels evaluate: the amplitude likelihood with relative sd `rel_sd`
/// of the modulus, or Eq. 8 with relative sigma `sigma` per part, both with
/// the amplitude scale k |s| known.
#[derive(Debug, Clone, Copy)]
pub enum KernelForm<'a> {
    Amplitude {
        s: &'a PreparedSample,
        scale: f64,
        rel_sd: f64,
    },
    Complex {
        s: &'a PreparedSample,
        scale: f64,
        sigma: f64,
    },
}

/// (value, gradient, Hessian) of a log-likelihood term in (x, y, z, ln|s|).
pub type Taylor = (f64, [f64; 4], [[f64; 4]; 4]);

impl EmitterModel {
    pub fn from_scenario(s: &Scenario) -> Self {
        Self {
            kind: s.likelihood_used(),
            relative_sigma: s.noise.relative_sigma,
            amplitude_moments: AmplitudeMoments::of(s.noise.relative_sigma, s.filter.amplitude_model),
            amplitude_model: s.filter.amplitude_model,
            amplitude: s.emitter.amplitude,
            frequency_hz: s.emitter.frequency_hz,
            propagation: s.propagation(),
            amplitude_allowance: shadowing_allowance(s.filter.shadowing_db),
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
        // the scenario's constants unless the receiver measured its noise
        let (sigma, moments) = match obs.noise_sigma.filter(|n| *n > 0.0 && n.is_finite()) {
            None => (self.relative_sigma, self.amplitude_moments),
            Some(n) => {
                let r = sample_relative_sigma(obs.value, n);
                (r, AmplitudeMoments::of(r, self.amplitude_model))
            }
        };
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
            phase_turns: obs.value.im.atan2(obs.value.re) / std::f64::consts::TAU,
            chain: crate::model::propagation::stable_hash(&obs.receiver),
            // the likelihood's q = |d| / mu (module docs)
            modulus: obs.value.norm() / moments.mean,
            sigma,
            rel_sd: if self.amplitude_allowance > 0.0 {
                moments.rel_sd.hypot(self.amplitude_allowance)
            } else {
                moments.rel_sd
            },
        }
    }

    fn taylor(&self, s: &PreparedSample, theta: &[f64; 4], amplitude_is_state: bool) -> Option<Taylor> {
        if self.kind != LikelihoodKind::Amplitude {
            return None;
        }
        let rel = [theta[0] - s.p[0], theta[1] - s.p[1], theta[2] - s.p[2]];
        let d2 = crate::model::propagation::dot(rel, rel);
        let ln_amp = if amplitude_is_state {
            theta[3]
        } else {
            self.amplitude.ln()
        };
        let u = s.gain.ln() + ln_amp - 0.5 * d2.ln();
        let (l, l1, l2) = amplitude_ll_in_u(s.modulus, u, s.rel_sd);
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

    fn kernel_form<'a>(&self, s: &'a PreparedSample) -> Option<KernelForm<'a>> {
        let scale = s.gain * self.amplitude;
        Some(match self.kind {
            LikelihoodKind::Amplitude => KernelForm::Amplitude {
                s,
                scale,
                rel_sd: s.rel_sd,
            },
            LikelihoodKind::Complex => KernelForm::Complex {
                s,
                scale,
                sigma: s.sigma,
            },
        })
    }

    fn sample_time(&self, s: &PreparedSample) -> f64 {
        s.t_s
    }

    fn phase_chain(&self, s: &PreparedSample) -> Option<u64> {
        Some(s.chain)
    }

    #[inline]
    fn phase_residual_turns(&self, s: &PreparedSample, pos: Vec3) -> f64 {
        let (_, turns) = self.predict(s, pos, None);
        crate::model::propagation::wrap_turns(s.phase_turns - turns)
    }

    #[inline]
    fn phase_geometry_turns(&self, s: &PreparedSample, pos: Vec3) -> f64 {
        let dx = pos[0] - s.p[0];
        let dy = pos[1] - s.p[1];
        let dz = pos[2] - s.p[2];
        let d = (dx * dx + dy * dy + dz * dz).sqrt();
        let vcos = if s.has_speed {
            -(dx * s.v[0] + dy * s.v[1] + dz * s.v[2]) / d
        } else {
            0.0
        };
        -s.f_over_c * d + vcos * s.doppler_factor
    }

    fn receiver_position(&self, s: &PreparedSample) -> Option<Vec3> {
        Some(s.p)
    }

    fn amplitude_parts(&self, s: &PreparedSample, pos: Vec3, log_amp: Option<f64>) -> Option<AmplitudeParts> {
        let rel = [pos[0] - s.p[0], pos[1] - s.p[1], pos[2] - s.p[2]];
        let d2 = crate::model::propagation::dot(rel, rel);
        let (a, _) = self.predict(s, pos, log_amp);
        (d2 > 0.0 && a.is_finite()).then(|| AmplitudeParts {
            modulus_raw: s.re.hypot(s.im),
            modulus: s.modulus,
            predicted: a,
            floor_sigma: s.sigma * a,
            rel_sd: s.rel_sd,
            grad_ln_amplitude: [-rel[0] / d2, -rel[1] / d2, -rel[2] / d2],
        })
    }

    fn phase_gradient_turns(&self, s: &PreparedSample, pos: Vec3) -> Option<Vec3> {
        let rel = [pos[0] - s.p[0], pos[1] - s.p[1], pos[2] - s.p[2]];
        let d = crate::model::propagation::dot(rel, rel).sqrt();
        (d > 0.0).then(|| {
            let k = -s.f_over_c / d;
            [k * rel[0], k * rel[1], k * rel[2]]
        })
    }

    #[inline]
    fn log_likelihood_one(&self, s: &PreparedSample, pos: Vec3, log_amp: Option<f64>) -> f64 {
        let (a, turns) = self.predict(s, pos, log_amp);
        match self.kind {
            LikelihoodKind::Amplitude => {
                let sigma = s.rel_sd * a;
                let z = (s.modulus - a) / sigma;
                -0.5 * z * z - sigma.ln() - 0.5 * LN_2PI
            }
            LikelihoodKind::Complex => {
                let sigma = s.sigma * a;
                let (sin, cos) = (std::f64::consts::TAU * turns).sin_cos();
                let er = s.re - a * cos;
                let ei = s.im - a * sin;
                -(er * er + ei * ei) / (2.0 * sigma * sigma) - (LN_2PI + 2.0 * sigma.ln())
            }
        }
    }
}

/// Standard deviation of the phase error of one sample, rad: the phase of
/// 1 + r (n1 + j n2) with n1, n2 independent N(0, 1), the complex Gaussian
/// noise of Sect. 5.1 relative to the amplitude. About r for small r (first
/// order), a little more above (r = 0.05: 0.05004; r = 0.2: 0.2027). Computed
/// by the trapezoidal rule on a Gaussian-weighted grid (spectrally accurate
/// for this smooth integrand).
pub fn phase_noise_sd_rad(r: f64) -> f64 {
    let h = 0.05;
    let half = 170; // +-8.5 sd
    let mut acc = 0.0;
    let mut wsum = 0.0;
    let weights: Vec<f64> = (-half..=half)
        .map(|k| {
            let x = f64::from(k) * h;
            (-0.5 * x * x).exp()
        })
        .collect();
    for (a, wa) in (-half..=half).zip(&weights) {
        let n1 = f64::from(a) * h;
        for (b, wb) in (-half..=half).zip(&weights) {
            let n2 = f64::from(b) * h;
            let theta = (r * n2).atan2(1.0 + r * n1);
            let w = wa * wb;
            acc += w * theta * theta;
            wsum += w;
        }
    }
    (acc / wsum).sqrt()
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
    use crate::model::propagation::Truth;

    fn paper_obs(model: &EmitterModel, i: usize, t: f64) -> (Observation, Truth) {
        let s = Scenario::paper();
        let truth = s.truth();
        let (rx, r) = truth.received(i, t);
        let _ = model;
        (
            Observation {
                receiver: s.receivers[i].id.clone(),
                seq: 1,
                t_s: t,
                rx,
                value: r.complex(),
                noise_sigma: None,
            },
            truth,
        )
    }

    #[test]
    fn prediction_matches_propagation() {
        for (kind, phase) in [
            (LikelihoodKind::Amplitude, crate::model::scenario::PhaseReading::Paper),
            (LikelihoodKind::Complex, crate::model::scenario::PhaseReading::Paper),
            (LikelihoodKind::Complex, crate::model::scenario::PhaseReading::Physical),
        ] {
            let mut s = Scenario::paper();
            s.model.phase = phase;
            let mut m = EmitterModel::from_scenario(&s);
            m.kind = kind;
            let truth = s.truth();
            let (rx, r) = truth.received(2, 7.0);
            let obs = Observation {
                receiver: s.receivers[2].id.clone(),
                seq: 7,
                t_s: 7.0,
                rx,
                value: r.complex(),
                noise_sigma: None,
            };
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
        let rel = crate::model::propagation::sub(g, obs.rx.position_m);
        let d = norm(rel);
        let shifted = [
            g[0] + rel[0] / d * 0.75,
            g[1] + rel[1] / d * 0.75,
            g[2] + rel[2] / d * 0.75,
        ];
        let drop = m.log_likelihood_one(&p, g, None) - m.log_likelihood_one(&p, shifted, None);
        assert!((drop - 400.0).abs() < 10.0, "drop {drop}");
    }

    /// A sample without `noise_sigma` is prepared with the scenario's
    /// constants bit for bit; one with it is weighed exactly as a scenario
    /// whose `relative_sigma` is the sample's own r would weigh it, for both
    /// likelihoods and both amplitude models, and more sharply the less
    /// noise it measured.
    #[test]
    fn a_measured_noise_is_the_samples_own_sigma() {
        let s = Scenario::paper();
        let base = EmitterModel::from_scenario(&s);
        let (obs, truth) = paper_obs(&base, 1, 3.0);
        let g = truth.emitter.position_m;
        let p = base.prepare(&obs);
        assert_eq!(p.sigma.to_bits(), s.noise.relative_sigma.to_bits());
        assert_eq!(p.rel_sd.to_bits(), base.amplitude_moments.rel_sd.to_bits());
        assert_eq!(
            p.modulus.to_bits(),
            (obs.value.norm() / base.amplitude_moments.mean).to_bits()
        );
        let a = obs.value.norm();
        // r = sigma / sqrt(|d|^2 - 2 sigma^2), within [1e-6, 1]
        approx::assert_relative_eq!(
            sample_relative_sigma(obs.value, 0.2 * a),
            0.2 / (1.0f64 - 0.08).sqrt(),
            max_relative = 1e-12
        );
        assert_eq!(sample_relative_sigma(obs.value, a), 1.0);
        assert_eq!(sample_relative_sigma(obs.value, 10.0 * a), 1.0);
        assert_eq!(sample_relative_sigma(obs.value, 1e-9 * a), 1e-6);
        let points = [
            g,
            [g[0] + 300.0, g[1] - 200.0, g[2]],
            [g[0] - 4000.0, g[1], g[2] + 50.0],
        ];
        for amplitude_model in [AmplitudeModel::Rice, AmplitudeModel::Gaussian] {
            for kind in [LikelihoodKind::Amplitude, LikelihoodKind::Complex] {
                let mut sharpness = Vec::new();
                for noise in [0.01, 0.05, 0.2] {
                    let mut m = base;
                    m.kind = kind;
                    m.amplitude_model = amplitude_model;
                    m.amplitude_moments = AmplitudeMoments::of(s.noise.relative_sigma, amplitude_model);
                    let mut o = obs.clone();
                    o.noise_sigma = Some(noise * a);
                    let measured = m.prepare(&o);
                    let r = sample_relative_sigma(o.value, noise * a);
                    assert_eq!(measured.sigma, r);
                    let mut same = m;
                    same.relative_sigma = r;
                    same.amplitude_moments = AmplitudeMoments::of(r, amplitude_model);
                    let told = same.prepare(&obs);
                    for x in points {
                        let (l1, l2) = (
                            m.log_likelihood_one(&measured, x, None),
                            same.log_likelihood_one(&told, x, None),
                        );
                        assert!(
                            (l1 - l2).abs() <= 1e-12 * l2.abs().max(1.0),
                            "{kind:?} {noise}: {l1} vs {l2}"
                        );
                    }
                    let off = [g[0] + 2000.0, g[1], g[2]];
                    sharpness
                        .push(m.log_likelihood_one(&measured, g, None) - m.log_likelihood_one(&measured, off, None));
                }
                assert!(
                    sharpness[0] > sharpness[1] && sharpness[1] > sharpness[2],
                    "{kind:?}: {sharpness:?}"
                );
            }
        }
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

    /// The Rician moments: the power series and the asymptotic branch agree
    /// where they meet; small r follows mu = 1 + r^2/2 + r^4/8 + 3 r^6/16;
    /// and a Monte-Carlo draw of |1 + r (n1 + j n2)| has that mean and
    /// variance.
    #[test]
    fn rice_moments_are_the_moduluss() {
        // both branches at z = 30
        let z = 30.0f64;
        let r = (0.25 / z).sqrt();
        let (i0e, i1e) = bessel_i01e_series(z);
        let series = r * (std::f64::consts::PI / 2.0).sqrt() * ((1.0 + 2.0 * z) * i0e + 2.0 * z * i1e) - 1.0;
        let (a, b) = bessel_i01e_asymptotic_sums(z);
        let asym = r * r * (1.0 + a + 2.0 * z * (a + b));
        approx::assert_relative_eq!(series, asym, max_relative = 1e-9);
        for r in [1e-6f64, 1e-3, 0.02] {
            let expansion = r * r / 2.0 + r.powi(4) / 8.0 + 3.0 * r.powi(6) / 16.0;
            approx::assert_relative_eq!(rice_mean_minus_one(r), expansion, max_relative = 1e-6);
        }
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
        for r in [0.05, 0.2, 0.5, 0.9] {
            let m = AmplitudeMoments::of(r, AmplitudeModel::Rice);
            let n = 400_000;
            let (mut s1, mut s2) = (0.0, 0.0);
            for _ in 0..n {
                let a: f64 = StandardNormal.sample(&mut rng);
                let b: f64 = StandardNormal.sample(&mut rng);
                let q = Complex64::new(1.0 + r * a, r * b).norm();
                s1 += q;
                s2 += q * q;
            }
            let mean = s1 / n as f64;
            let sd = (s2 / n as f64 - mean * mean).sqrt();
            // 5 standard errors of the mean
            assert!(
                (mean - m.mean).abs() < 5.0 * sd / (n as f64).sqrt(),
                "r {r}: mean {mean} vs {}",
                m.mean
            );
            approx::assert_relative_eq!(sd / mean, m.rel_sd, max_relative = 0.01);
        }
        let g = AmplitudeMoments::of(0.2, AmplitudeModel::Gaussian);
        assert_eq!((g.mean, g.rel_sd), (1.0, 0.2));
    }

    /// On Rician data the Rice-matched likelihood's score in u = ln a has
    /// mean zero at the truth (an unbiased estimating equation); the naive
    /// Gaussian's is off by about r^2/2 / r^2 = 1/2 per sample, whatever r.
    #[test]
    fn rice_matched_score_is_unbiased_on_rician_data() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(11);
        for r in [0.05, 0.2] {
            let n = 200_000;
            let mut score = [0.0; 2];
            for _ in 0..n {
                let a: f64 = StandardNormal.sample(&mut rng);
                let b: f64 = StandardNormal.sample(&mut rng);
                let q = Complex64::new(1.0 + r * a, r * b).norm();
                for (k, model) in [AmplitudeModel::Rice, AmplitudeModel::Gaussian].into_iter().enumerate() {
                    let m = AmplitudeMoments::of(r, model);
                    score[k] += amplitude_ll_in_u(q / m.mean, 0.0, m.rel_sd).1;
                }
            }
            let (rice, gauss) = (score[0] / n as f64, score[1] / n as f64);
            // per-sample score sd is about sqrt(1/r^2 + 2): 5 standard errors
            let se = ((1.0 / (r * r) + 2.0) / n as f64).sqrt();
            assert!(rice.abs() < 5.0 * se, "r {r}: Rice score mean {rice} (se {se})");
            assert!(
                gauss > 0.4,
                "r {r}: naive Gaussian score mean {gauss} should be about 0.5"
            );
        }
    }

    /// Samples for the Taylor tests: the paper's receivers at several times
    /// (100 km and more from the emitter, 12 km up, moving) with their
    /// simulated noiseless values, and receivers placed at random 300 m to
    /// 200 km from the emitter with moduli from 0.6 to 1.4 times the
    /// prediction (so that the score dl/du takes both signs and the
    /// curvature in u, q (2q - 1) / r^2, spans about 0.1 to 2.5 / r^2).
    fn taylor_samples(m: &EmitterModel, rng: &mut rand_xoshiro::Xoshiro256PlusPlus) -> Vec<PreparedSample> {
        use rand::Rng;
        let s = Scenario::paper();
        let g = s.emitter.position_m;
        let mut out = Vec::new();
        for i in 0..4 {
            for t in [1.0, 50.0, 100.0] {
                out.push(m.prepare(&paper_obs(m, i, t).0));
            }
        }
        for _ in 0..24 {
            let range = 10f64.powf(rng.random_range(2.5..5.3));
            let dir: [f64; 3] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let n = norm(dir).max(1e-3);
            let p = [
                g[0] + range * dir[0] / n,
                g[1] + range * dir[1] / n,
                g[2] + range * dir[2] / n,
            ];
            let rx = ReceiverState {
                position_m: p,
                velocity_mps: [rng.random_range(-80.0..80.0), rng.random_range(-80.0..80.0), 0.0],
                lna_gain_db: rng.random_range(100.0..170.0),
                center_frequency_hz: 315.425e6,
            };
            let a = gain_linear(rx.lna_gain_db) * m.amplitude / norm(crate::model::propagation::sub(g, p));
            let modulus = a * rng.random_range(0.6..1.4) * m.amplitude_moments.mean;
            let phase: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            out.push(m.prepare(&Observation {
                receiver: "rx".into(),
                seq: 1,
                t_s: 1.0,
                rx,
                value: Complex64::from_polar(modulus, phase),
                noise_sigma: None,
            }));
        }
        out
    }

    /// `EmitterModel::taylor` against central differences of
    /// `log_likelihood_one`: the value, the gradient and the Hessian in
    /// (x, y, z, ln|s|), at random points (up to 30 % of the range off the
    /// emitter, ln|s| within +-0.3 of the truth) for every sample of
    /// [`taylor_samples`], with and without the amplitude as a state, for
    /// both amplitude models; and `None` for the complex likelihood.
    ///
    /// The differences are taken in scaled coordinates xi = (theta -
    /// theta0) / S, S = (d, d, d, 1) with d the range to the receiver, in
    /// which l changes by O(1 / r^2) per unit of xi: with r = 0.05 its k-th
    /// derivatives are at most about 2^k q^2 / r^2 < 2e4 (q < 1.4 / 0.7 at
    /// the points drawn), and |l| < 1e3. The gradient's step h = 1e-5 leaves
    /// a truncation error of h^2 |l(3)| / 6 < 1e-6 and a rounding error of
    /// eps |l| / h < 1e-8; the Hessian's h = 3e-4 leaves h^2 |l(4)| / 12 <
    /// 2e-4 and 4 eps |l| / h^2 < 1e-5. So gradients must agree to 1e-5 and
    /// Hessians to 1e-3, each relative to 1 + the largest scaled entry
    /// (which is 1 to 1e4); an error in any derivative term (a factor 2, a
    /// sign, a missing d2u) is of the order of the term itself.
    #[test]
    fn taylor_matches_central_differences_of_the_log_likelihood() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(0x7A7);
        let s = Scenario::paper();
        let g = s.emitter.position_m;
        let mut checked = 0;
        for model in [AmplitudeModel::Rice, AmplitudeModel::Gaussian] {
            let mut m = EmitterModel::from_scenario(&s);
            m.kind = LikelihoodKind::Amplitude;
            m.amplitude_moments = AmplitudeMoments::of(s.noise.relative_sigma, model);
            for p in taylor_samples(&m, &mut rng) {
                for state in [false, true] {
                    for _ in 0..3 {
                        let d0 = norm(crate::model::propagation::sub(g, p.p));
                        let off: [f64; 3] = std::array::from_fn(|_| rng.random_range(-0.3..0.3) * d0 / 3f64.sqrt());
                        let theta = [
                            g[0] + off[0],
                            g[1] + off[1],
                            g[2] + off[2],
                            m.amplitude.ln() + rng.random_range(-0.3..0.3),
                        ];
                        let d = norm(crate::model::propagation::sub([theta[0], theta[1], theta[2]], p.p));
                        let scale = [d, d, d, 1.0];
                        let dims = if state { 4 } else { 3 };
                        // l at theta + S xi
                        let l = |xi: [f64; 4]| {
                            let t: [f64; 4] = std::array::from_fn(|a| theta[a] + scale[a] * xi[a]);
                            m.log_likelihood_one(&p, [t[0], t[1], t[2]], state.then_some(t[3]))
                        };
                        let unit = |a: usize, h: f64| {
                            let mut e = [0.0; 4];
                            e[a] = h;
                            e
                        };
                        let plus = |x: [f64; 4], y: [f64; 4]| -> [f64; 4] { std::array::from_fn(|a| x[a] + y[a]) };
                        let (v, grad, hess) = m.taylor(&p, &theta, state).expect("the amplitude likelihood expands");
                        let l0 = l([0.0; 4]);
                        assert!((v - l0).abs() <= 1e-12 * (1.0 + l0.abs()), "value {v} vs {l0}");
                        // the analytic derivatives, scaled
                        let gs: [f64; 4] = std::array::from_fn(|a| grad[a] * scale[a]);
                        let hs: [[f64; 4]; 4] =
                            std::array::from_fn(|a| std::array::from_fn(|b| hess[a][b] * scale[a] * scale[b]));
                        let gmax = gs.iter().fold(0.0f64, |x, y| x.max(y.abs()));
                        let hmax = hs.as_flattened().iter().fold(0.0f64, |x, y| x.max(y.abs()));
                        let hg = 1e-5;
                        let hh = 3e-4;
                        for a in 0..dims {
                            let fd = (l(unit(a, hg)) - l(unit(a, -hg))) / (2.0 * hg);
                            assert!(
                                (fd - gs[a]).abs() <= 1e-5 * (1.0 + gmax),
                                "{model:?} state {state} d {d:.0}: dl/dtheta{a} {} vs central difference {fd} (scaled)",
                                gs[a]
                            );
                            for b in 0..dims {
                                let fd = if a == b {
                                    (l(unit(a, hh)) - 2.0 * l0 + l(unit(a, -hh))) / (hh * hh)
                                } else {
                                    (l(plus(unit(a, hh), unit(b, hh)))
                                        - l(plus(unit(a, hh), unit(b, -hh)))
                                        - l(plus(unit(a, -hh), unit(b, hh)))
                                        + l(plus(unit(a, -hh), unit(b, -hh))))
                                        / (4.0 * hh * hh)
                                };
                                assert!(
                                    (fd - hs[a][b]).abs() <= 1e-3 * (1.0 + hmax),
                                    "{model:?} state {state} d {d:.0}: H[{a}][{b}] {} vs central difference {fd} \
                                     (scaled, largest {hmax})",
                                    hs[a][b]
                                );
                            }
                        }
                        // the Hessian is symmetric (to rounding: h[a][b] and
                        // h[b][a] multiply the same factors in another order),
                        // and without the amplitude state the ln|s| entries
                        // are zero
                        for a in 0..4 {
                            for b in 0..4 {
                                assert!(
                                    (hs[a][b] - hs[b][a]).abs() <= 1e-13 * (1.0 + hmax),
                                    "H[{a}][{b}] {} vs H[{b}][{a}] {}",
                                    hess[a][b],
                                    hess[b][a]
                                );
                            }
                        }
                        if !state {
                            assert_eq!(grad[3], 0.0);
                            assert!((0..4).all(|b| hess[3][b] == 0.0));
                        }
                        checked += 1;
                    }
                }
            }
        }
        assert_eq!(checked, 2 * 36 * 2 * 3);
        // the complex likelihood has no smooth expansion (the phase wraps)
        let mut m = EmitterModel::from_scenario(&s);
        m.kind = LikelihoodKind::Complex;
        let p = m.prepare(&paper_obs(&m, 0, 1.0).0);
        assert!(m.taylor(&p, &[g[0], g[1], g[2], 0.0], false).is_none());
        assert!(m.taylor(&p, &[g[0], g[1], g[2], 0.0], true).is_none());
    }

    /// With 3 dB of (white) log-normal shadowing on the modulus, the
    /// amplitude residuals standardised by the likelihood's relative sd
    /// have a variance near 1 once the filter allows for those 3 dB, and
    /// about 50 without: the allowance is the shadowing's sd in nepers.
    #[test]
    fn the_shadowing_allowance_matches_the_shadowing_it_allows_for() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        assert_eq!(shadowing_allowance(0.0), 0.0);
        assert!((shadowing_allowance(3.0) - 3.0 * std::f64::consts::LN_10 / 20.0).abs() < 1e-15);
        let mut s = Scenario::paper();
        let plain = EmitterModel::from_scenario(&s);
        s.filter.shadowing_db = 3.0;
        let widened = EmitterModel::from_scenario(&s);
        let sigma = shadowing_allowance(3.0);
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
        let truth = s.truth();
        let g = s.emitter.position_m;
        let (mut sum_p, mut sum_w, mut n) = (0.0, 0.0, 0.0);
        for k in 1..=400 {
            let i = (k % 4) as usize;
            let (mut o, _) = paper_obs(&plain, i, f64::from(k));
            let (a, b, c): (f64, f64, f64) = (
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
            );
            let amp = truth.received(i, f64::from(k)).1.amplitude;
            let r = s.noise.relative_sigma * amp;
            o.value = o.value * (sigma * a).exp() + num_complex::Complex64::new(r * b, r * c);
            for (model, sum) in [(&plain, &mut sum_p), (&widened, &mut sum_w)] {
                let p = model.prepare(&o);
                let (pred, _) = model.predict(&p, g, None);
                let z = (p.modulus - pred) / (p.rel_sd * pred);
                *sum += z * z;
            }
            n += 1.0;
        }
        let (vp, vw) = (sum_p / n, sum_w / n);
        assert!(vp > 20.0, "without the allowance: {vp}");
        assert!((0.75..1.35).contains(&vw), "with it: {vw}");
    }
}
