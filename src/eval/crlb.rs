//! The Cramér-Rao lower bound (CRLB) on the emitter position for a
//! scenario's geometry: how closely any unbiased estimator can locate the
//! emitter from the data of Sect. 5.1, with z known (x, y estimated).
//!
//! **The information of one sample.** Write u = ln a for the log of the
//! predicted amplitude a = k|s| / |P - G| (Eq. 3) and psi for the predicted
//! phase in radians (Eq. 5). With the noise of Sect. 5.1, sigma = r a on the
//! real and imaginary part each (r = `noise.relative_sigma`), the Fisher
//! information of one sample about theta is `w_u du du' + w_psi dpsi dpsi'`
//! with du = d u / d theta, dpsi = d psi / d theta and
//!
//! | likelihood | model of the sample | w_u | w_psi |
//! |---|---|---|---|
//! | `amplitude` | N(\|d\|; a, (r a)^2) | 1/r^2 + 2 | 0 |
//! | `complex` | CN(d; a e^{j psi}, (r a)^2 per part) | 1/r^2 + 4 | 1/r^2 |
//!
//! The 1/r^2 terms are the information in the mean, (da)^2 / sigma^2; the
//! +2 (+4) is the information in the variance's dependence on G, because
//! sigma = r a(G) moves with the hypothesis: for a Gaussian,
//! (1/2) tr(S^-1 dS S^-1 dS) = 2 du^2 per real dimension. That is the
//! likelihood the filter uses ([`crate::model::measurement`]), so it is the
//! default ([`FisherForm::Likelihood`]); [`FisherForm::MeanOnly`] keeps the
//! mean term only. At r = 0.05 the two differ by 0.5 % in information,
//! 0.25 % in the bound. On the paper scenario after 100 steps:
//!
//! | form | x, m | y, m |
//! |---|---|---|
//! | `Likelihood` (1/r^2 + 2, the default) | 218.6 | 1087.9 |
//! | `MeanOnly` (1/r^2) | 219.2 | 1090.6 |
//!
//! Issue 4's reference, 219 m / 1091 m, is the mean-only form; the default
//! is 0.2-0.3 % below it. (The twin's data are complex Gaussian, so |d| is
//! Rician, whose exact information about u at r = 0.05 is 1/r^2 + 3.5, a
//! further 0.2 % lower; the filter does not use that density.)
//!
//! **Nuisance parameters** are marginalised by a Schur complement of the
//! information matrix: ln|s| when `filter.estimate_amplitude` is set (du /
//! dln|s| = 1), and, for the `complex` model, an unknown constant phase per
//! receiver (dpsi / dphi_i = 1). The per-receiver phase leaves, of that
//! receiver's phase information, the scatter of its phase gradients about
//! their mean: the change of direction to the emitter as the receiver flies
//! (a synthetic aperture at wavelength c/f = 3 m), computed from sums
//! shifted by the receiver's first gradient so the large common part
//! cancels before it is squared ([`stage_bound`] does the same with a line
//! in time removed as well). Even so the complex
//! bound is decimetres, three orders below the amplitude bound: the phase
//! carries range-rate information that the amplitude does not. Paper
//! scenario, 100 steps: `complex` 0.24 m / 0.06 m; `amplitude` with ln|s|
//! unknown 221.2 m / 1143.2 m (and ln|s| to 0.0026).
//!
//! **A moving emitter** ([`moving_bound`]): the posterior CRLB of Tichavsky,
//! Muravchik & Nehorai (1998) for the state (x, y, vx, vy) under the
//! nearly-constant-velocity model with white acceleration q per axis
//! (Q = q^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]]), prior information from the
//! uniform prior boxes (variance width^2/12), and the measurement
//! information evaluated along the true trajectory (not averaged over the
//! prior: the bound of that one trajectory). For linear-Gaussian
//! dynamics the recursion J_k = (Q + F J_{k-1}^-1 F')^-1 + J_z(k) is the
//! information form of a Kalman filter; it is run in covariance form (no
//! inverse of a singular Q or of a zero-width velocity prior is needed),
//! one scalar information channel at a time. The static nuisance
//! parameters (ln|s|, the phases) have no prior (as in the static bound)
//! and are handled exactly by Friedland's two-stage (bias) decomposition:
//! P = P_bias_free + V M^-1 V', M the information about them.
//!
//! The bound at a step is `f64::INFINITY` on an axis while the data do not
//! yet identify the parameters (an information matrix that is not positive
//! definite); serde_json writes that as `null`.

use std::ops::AddAssign;

use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Matrix4, Matrix4xX, Vector2, Vector3, Vector4};
use serde::{Deserialize, Serialize};

use crate::model::measurement::{EmitterModel, MeasurementModel, Observation, PreparedSample};
use crate::model::propagation::{dot, sub, Vec3};
use crate::model::scenario::{LikelihoodKind, MotionKind, Scenario};

/// The bound on the estimation error: square roots of the diagonal of the
/// inverse Fisher (or posterior) information, m, m/s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Bound {
    /// Bound on the x error after the last step, m.
    pub x_m: f64,
    /// Bound on the y error after the last step, m.
    pub y_m: f64,
    /// (x, y) bound after each step k = 1..N, m.
    pub per_step: Vec<[f64; 2]>,
    /// Bound on the error of ln|s| (about the relative error of |s|) after
    /// the last step, when the amplitude is estimated.
    pub amplitude_rel: Option<f64>,
    /// Bound on the (vx, vy) error after the last step, m/s, for a moving
    /// emitter.
    pub velocity_mps: Option<[f64; 2]>,
}

/// Which Fisher information to use for a sample (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FisherForm {
    /// The information of the likelihood the filter uses: the mean and the
    /// variance sigma = r a(G) both depend on the position.
    Likelihood,
    /// Only the mean's dependence, (da)^2 / sigma^2 (for comparison).
    MeanOnly,
}

/// Weights of the two information channels of one sample (module docs):
/// the information is `ln_amplitude du du' + phase dpsi dpsi'`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InformationWeights {
    /// Weight of du du', u = ln a.
    pub ln_amplitude: f64,
    /// Weight of dpsi dpsi', psi the phase in radians (0 for `amplitude`).
    pub phase: f64,
}

/// The relative sigma of likelihood `kind` on the scenario: r for
/// `complex`, the matched r' = sd / mean of the modulus for `amplitude`
/// ([`crate::model::measurement::AmplitudeMoments`]; r' = r with
/// `filter.amplitude_model = "gaussian"`), widened in quadrature by the
/// shadowing the filter allows for (`filter.shadowing_db`: its variance;
/// a bound with its correlation too would be wider still).
pub fn likelihood_sigma(s: &Scenario, kind: LikelihoodKind) -> f64 {
    match kind {
        LikelihoodKind::Complex => s.noise.relative_sigma,
        LikelihoodKind::Amplitude => {
            let r = crate::model::measurement::AmplitudeMoments::of(s.noise.relative_sigma, s.filter.amplitude_model)
                .rel_sd;
            // the shadowing the filter allows for, as its likelihood weighs it
            let allowance = crate::model::measurement::shadowing_allowance(s.filter.shadowing_db);
            if allowance > 0.0 {
                r.hypot(allowance)
            } else {
                r
            }
        }
    }
}

/// The information weights of a sample for likelihood `kind` with relative
/// noise `relative_sigma` (r; r' for `amplitude`, [`likelihood_sigma`]).
pub fn information_weights(kind: LikelihoodKind, relative_sigma: f64, form: FisherForm) -> InformationWeights {
    let mean = 1.0 / (relative_sigma * relative_sigma);
    let variance = match form {
        FisherForm::MeanOnly => 0.0,
        // (1/2) tr(S^-1 dS S^-1 dS) with S = sigma^2 I_n, dS / S = 2 du:
        // 2 du^2 per real dimension of the sample.
        FisherForm::Likelihood => match kind {
            LikelihoodKind::Amplitude => 2.0,
            LikelihoodKind::Complex => 4.0,
        },
    };
    InformationWeights {
        ln_amplitude: mean + variance,
        phase: match kind {
            LikelihoodKind::Amplitude => 0.0,
            LikelihoodKind::Complex => mean,
        },
    }
}

/// Gradients of the model's mean functions with respect to the emitter
/// position G (3-D), for one prepared sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gradients {
    /// d ln a / dG = -(G - P) / |G - P|^2, 1/m.
    pub ln_amplitude: Vec3,
    /// d psi / dG, rad/m: the delay term -2 pi (f/c) (G - P)/d and the
    /// Doppler term 2 pi D dvcos/dG, with vcos = -(G - P).v / d and D the
    /// model's Doppler factor.
    pub phase_rad: Vec3,
}

/// The gradients of ln a and of the phase at emitter position `g` for a
/// sample prepared by [`EmitterModel::prepare`].
pub fn gradients(s: &PreparedSample, g: Vec3) -> Gradients {
    let rel = sub(g, s.p);
    let d2 = dot(rel, rel);
    let d = d2.sqrt();
    let rv = dot(rel, s.v);
    let tau = std::f64::consts::TAU;
    let mut ln_amplitude = [0.0; 3];
    let mut phase_rad = [0.0; 3];
    for a in 0..3 {
        ln_amplitude[a] = -rel[a] / d2;
        let dvcos = if s.has_speed {
            -s.v[a] / d + rv * rel[a] / (d2 * d)
        } else {
            0.0
        };
        phase_rad[a] = tau * (-s.f_over_c * rel[a] / d + s.doppler_factor * dvcos);
    }
    Gradients {
        ln_amplitude,
        phase_rad,
    }
}

/// The noise-free samples of the scenario along the true trajectory,
/// prepared as the filter prepares them: `[k-1][i]` = (sample, emitter
/// position at t = k dt).
fn truth_samples(s: &Scenario) -> Vec<Vec<(PreparedSample, Vec3)>> {
    let truth = s.truth();
    let model = EmitterModel::from_scenario(s);
    (1..=s.steps)
        .map(|k| {
            let t = truth.time_of_step(k);
            (0..truth.receivers.len())
                .map(|i| {
                    let (rx, r) = truth.received(i, t);
                    let obs = Observation {
                        receiver: truth.receivers[i].id.clone(),
                        seq: u64::from(k),
                        t_s: t,
                        rx,
                        value: r.complex(),
                        noise_sigma: None,
                    };
                    (model.prepare(&obs), truth.emitter.position_at(t))
                })
                .collect()
        })
        .collect()
}

/// Square roots of the diagonal of the inverse of a symmetric information
/// matrix; `INFINITY` everywhere if it is not positive definite.
fn sqrt_diag_of_inverse<const D: usize>(j: nalgebra::SMatrix<f64, D, D>) -> [f64; D] {
    let sym = (j + j.transpose()) * 0.5;
    match sym.cholesky() {
        Some(c) => {
            let inv = c.inverse();
            std::array::from_fn(|a| {
                if inv[(a, a)] > 0.0 {
                    inv[(a, a)].sqrt()
                } else {
                    f64::INFINITY
                }
            })
        }
        None => [f64::INFINITY; D],
    }
}

/// The CRLB of a still emitter at the scenario's true position, with the
/// information of the likelihood the filter uses ([`FisherForm::Likelihood`]).
///
/// The Fisher information about (x, y) is summed over all receivers and
/// steps t = k dt, k = 1..N, at the true emitter position (z known, no
/// prior). With `estimate_amplitude`, ln|s| is a nuisance parameter; with
/// [`LikelihoodKind::Complex`], so is a constant phase per receiver.
pub fn static_bound(s: &Scenario, kind: LikelihoodKind, estimate_amplitude: bool) -> Bound {
    static_bound_with(s, kind, estimate_amplitude, FisherForm::Likelihood)
}

/// [`static_bound`] with a chosen [`FisherForm`].
pub fn static_bound_with(s: &Scenario, kind: LikelihoodKind, estimate_amplitude: bool, form: FisherForm) -> Bound {
    let w = information_weights(kind, likelihood_sigma(s, kind), form);
    // the complex model's constant phase per receiver is the degree-0 stage
    let phase = (w.phase > 0.0).then_some((w.phase, 0));
    static_stage_bound(s, w.ln_amplitude, phase, Default::default(), estimate_amplitude)
}

fn finish(per_step: Vec<[f64; 2]>, amplitude_rel: Option<f64>, velocity_mps: Option<[f64; 2]>) -> Bound {
    let last = per_step.last().copied().unwrap_or([f64::INFINITY; 2]);
    Bound {
        x_m: last[0],
        y_m: last[1],
        per_step,
        amplitude_rel,
        velocity_mps,
    }
}

/// Prior variance of a uniform distribution on [lo, hi].
fn uniform_variance(lo: f64, hi: f64) -> f64 {
    (hi - lo).powi(2) / 12.0
}

/// The posterior CRLB of a moving emitter under the nearly-constant-velocity
/// model of `filter.process_noise_mps2`, with the scenario's likelihood and
/// `estimate_amplitude` (module docs). The state is (x, y, vx, vy) with z
/// known; the prior is the uniform position and velocity boxes at t = 0;
/// each step first predicts over dt, then takes the step's samples.
pub fn moving_bound(s: &Scenario) -> Bound {
    moving_bound_with(
        s,
        s.likelihood_used(),
        s.filter.estimate_amplitude,
        FisherForm::Likelihood,
    )
}

/// [`moving_bound`] with the likelihood, the amplitude option and the
/// [`FisherForm`] chosen.
pub fn moving_bound_with(s: &Scenario, kind: LikelihoodKind, estimate_amplitude: bool, form: FisherForm) -> Bound {
    let w = information_weights(kind, likelihood_sigma(s, kind), form);
    let phase = (w.phase > 0.0).then_some((w.phase, 0));
    moving_bound_channels(
        s,
        w.ln_amplitude,
        phase,
        estimate_amplitude,
        s.filter.process_noise_mps2,
    )
}

/// One scalar information channel of a sample: its gradient in the state,
/// the nuisance columns it loads (with their coefficients), its weight.
type Channel = (Vector4<f64>, Vec<(usize, f64)>, f64);

/// The moving bound with amplitude weight `w_u` and, optionally, the phase
/// with weight `w_psi` and an unknown polynomial of degree 0 (offset) or 1
/// (offset and frequency) in time per receiver.
fn moving_bound_channels(
    s: &Scenario,
    w_u: f64,
    phase: Option<(f64, usize)>,
    estimate_amplitude: bool,
    q_mps2: [f64; 3],
) -> Bound {
    let dt = s.dt_s;
    let f = &s.filter;
    let n_rx = s.receivers.len();
    // Static nuisance parameters c: [ln|s|], then per receiver its phase
    // offset [and its frequency offset, in rad/s].
    let amp_col = estimate_amplitude.then_some(0);
    let phase0 = usize::from(estimate_amplitude);
    let per_rx = phase.map_or(0, |(_, d)| d + 1);
    let m = phase0 + per_rx * n_rx;

    // Transition of (x, y, vx, vy) and its process noise.
    let mut tr = Matrix4::<f64>::identity();
    tr[(0, 2)] = dt;
    tr[(1, 3)] = dt;
    let mut q = Matrix4::<f64>::zeros();
    for a in 0..2 {
        let q2 = q_mps2[a].powi(2);
        q[(a, a)] = q2 * dt.powi(3) / 3.0;
        q[(a, a + 2)] = q2 * dt.powi(2) / 2.0;
        q[(a + 2, a)] = q2 * dt.powi(2) / 2.0;
        q[(a + 2, a + 2)] = q2 * dt;
    }
    let mut p = Matrix4::<f64>::from_diagonal(&Vector4::new(
        uniform_variance(f.prior_min_m[0], f.prior_max_m[0]),
        uniform_variance(f.prior_min_m[1], f.prior_max_m[1]),
        uniform_variance(f.prior_velocity_min_mps[0], f.prior_velocity_max_mps[0]),
        uniform_variance(f.prior_velocity_min_mps[1], f.prior_velocity_max_mps[1]),
    ));
    let mut v = Matrix4xX::<f64>::zeros(m); // sensitivity of the state to c
    let mut info_c = DMatrix::<f64>::zeros(m, m); // information about c

    let mut per_step = Vec::with_capacity(s.steps as usize);
    let mut amplitude_rel = None;
    let mut velocity = [f64::INFINITY; 2];
    for step in truth_samples(s) {
        p = tr * p * tr.transpose() + q;
        v = tr * &v;
        for (i, (sample, g)) in step.iter().enumerate() {
            let gr = gradients(sample, *g);
            let mut channels: Vec<Channel> = Vec::with_capacity(2);
            channels.push((
                Vector4::new(gr.ln_amplitude[0], gr.ln_amplitude[1], 0.0, 0.0),
                amp_col.map(|c| (c, 1.0)).into_iter().collect(),
                w_u,
            ));
            if let Some((w_psi, degree)) = phase {
                let c0 = phase0 + per_rx * i;
                let mut cols = vec![(c0, 1.0)];
                if degree >= 1 {
                    cols.push((c0 + 1, sample.t_s));
                }
                channels.push((Vector4::new(gr.phase_rad[0], gr.phase_rad[1], 0.0, 0.0), cols, w_psi));
            }
            for (h, cols, weight) in channels {
                // One scalar measurement h'x + c_col + e with var(e) = 1/weight.
                let ph = p * h;
                let innov = h.dot(&ph) + 1.0 / weight;
                let gain = ph / innov;
                let mut u = DVector::<f64>::zeros(m); // innovation sensitivity to c
                for c in 0..m {
                    u[c] = h.dot(&v.column(c));
                }
                for &(c, coef) in &cols {
                    u[c] += coef;
                }
                // Joseph form keeps P symmetric positive semi-definite.
                let ikh = Matrix4::<f64>::identity() - gain * h.transpose();
                p = ikh * p * ikh.transpose() + gain * gain.transpose() / weight;
                v -= gain * u.transpose();
                info_c += &u * u.transpose() / innov;
            }
        }
        // P_total = P + V M^-1 V'; M^-1 is the covariance of c.
        let (total, cov_c) = if m == 0 {
            (Some(p), None)
        } else {
            let sym = (&info_c + info_c.transpose()) * 0.5;
            match sym.cholesky() {
                Some(ch) => {
                    let cov_c = ch.inverse();
                    let extra = &v * &cov_c * v.transpose();
                    (Some(p + extra), Some(cov_c))
                }
                None => (None, None),
            }
        };
        let sd = |a: usize| match total {
            Some(t) if t[(a, a)] >= 0.0 => t[(a, a)].sqrt(),
            _ => f64::INFINITY,
        };
        per_step.push([sd(0), sd(1)]);
        velocity = [sd(2), sd(3)];
        amplitude_rel = amp_col.map(|c| match &cov_c {
            Some(cc) if cc[(c, c)] >= 0.0 => cc[(c, c)].sqrt(),
            _ => f64::INFINITY,
        });
    }
    finish(per_step, amplitude_rel, Some(velocity))
}

/// The bound that fits the scenario: [`moving_bound`] for
/// `filter.motion = "constant_velocity"`, else [`static_bound`] with the
/// likelihood the filter evaluates ([`Scenario::likelihood_used`]: complex
/// samples whose phase the filter ignores count by their modulus) and
/// `estimate_amplitude` (the truth is still, the paper's random walk being a
/// modelling choice of the filter).
pub fn bound(s: &Scenario) -> Bound {
    bound_for(s, s.likelihood_used())
}

/// [`bound`] for the information of the likelihood `kind`: with
/// [`LikelihoodKind::Complex`] on a scenario whose filter ignores the phase,
/// the bound the phase would allow.
pub fn bound_for(s: &Scenario, kind: LikelihoodKind) -> Bound {
    match s.motion() {
        MotionKind::ConstantVelocity => moving_bound_with(s, kind, s.filter.estimate_amplitude, FisherForm::Likelihood),
        MotionKind::Static | MotionKind::RandomWalk => static_bound(s, kind, s.filter.estimate_amplitude),
    }
}

/// The bound of what a stage of the phase ladder uses
/// ([`crate::filter::phase`]): the modulus of every sample (the matched
/// amplitude likelihood) and, for a phase stage, each receiver's phase with
/// noise sd [`crate::model::measurement::phase_noise_sd_rad`] and its unknown
/// polynomial in time (degree 0: the offset; 1: offset and frequency)
/// marginalised. ln|s| is marginalised with `estimate_amplitude`; a moving
/// emitter gets the posterior bound along its track.
pub fn stage_bound(s: &Scenario, stage: crate::filter::Stage) -> Bound {
    let r_amp = likelihood_sigma(s, LikelihoodKind::Amplitude);
    let w_u = information_weights(LikelihoodKind::Amplitude, r_amp, FisherForm::Likelihood).ln_amplitude;
    let sd = crate::model::measurement::phase_noise_sd_rad(s.noise.relative_sigma);
    let phase = stage.degree().map(|d| (1.0 / (sd * sd), d));
    if s.motion() == MotionKind::ConstantVelocity {
        // The twin's emitter keeps its velocity exactly: the bound of that
        // track (q = 0), not of the filter's white-acceleration model, which
        // the phase's information would otherwise be limited by.
        return moving_bound_channels(s, w_u, phase, s.filter.estimate_amplitude, [0.0; 3]);
    }
    let wander = crate::filter::phase::Wander {
        phase_walk: s.filter.phase_noise_rad_per_sqrt_s / std::f64::consts::TAU,
        frequency_walk: s.filter.frequency_random_walk_hz_per_sqrt_s,
    };
    static_stage_bound(s, w_u, phase, wander, s.filter.estimate_amplitude)
}

/// One receiver's phase information about (x, y) with the oscillator's
/// wander and the stage's polynomial marginalised: the Kalman filter of
/// [`crate::filter::nuisance`] run on the phase gradients (turns/m), whose
/// generalised residual sum of squares is the quadratic form g' M g of the
/// information (M the precision left once the nuisances are integrated
/// out); the cross term by polarisation. The gradients are shifted by
/// their first value, which the polynomial absorbs.
#[derive(Debug, Clone)]
struct WanderSums {
    chain: crate::filter::nuisance::Chain,
    first: Option<Vector2<f64>>,
    tracks: [crate::filter::nuisance::Track; 3],
}

impl WanderSums {
    fn new(degree: usize, sigma_turns: f64, w: crate::filter::phase::Wander) -> Self {
        let model = crate::filter::nuisance::NuisanceModel {
            degree,
            sigma_turns,
            phase_walk: w.phase_walk,
            frequency_walk: w.frequency_walk,
        };
        Self {
            chain: crate::filter::nuisance::Chain::new(model),
            first: None,
            tracks: Default::default(),
        }
    }

    /// A sample at `t` of phase gradient `g`, rad/m.
    fn push(&mut self, t: f64, g: Vector2<f64>) {
        let g = g / std::f64::consts::TAU;
        let g0 = *self.first.get_or_insert(g);
        let d = g - g0;
        let gain = self.chain.step(t);
        for (track, v) in self.tracks.iter_mut().zip([d[0], d[1], d[0] + d[1]]) {
            track.update(&gain, v);
        }
    }

    /// The information, 1/m^2.
    fn information(&self) -> Matrix2<f64> {
        let q = |k: usize| self.chain.form(&self.tracks[k]).unwrap_or(0.0);
        let (xx, yy, ss) = (q(0), q(1), q(2));
        let xy = 0.5 * (ss - xx - yy);
        Matrix2::new(xx, xy, xy, yy)
    }
}

/// Running sums of one receiver's phase gradients (x, y) and times,
/// shifted by its first gradient and time (the large common part cancels
/// before it is squared): n, t, t^2, g, t g, g g'.
#[derive(Debug, Clone, Copy, Default)]
struct PhaseSums {
    first: Option<(f64, Vector2<f64>)>,
    n: f64,
    st: f64,
    stt: f64,
    sg: Vector2<f64>,
    stg: Vector2<f64>,
    sgg: Matrix2<f64>,
}

impl PhaseSums {
    fn push(&mut self, t: f64, g: Vector2<f64>) {
        let (t0, g0) = *self.first.get_or_insert((t, g));
        let (t, g) = (t - t0, g - g0);
        self.n += 1.0;
        self.st += t;
        self.stt += t * t;
        self.sg += g;
        self.stg += g * t;
        self.sgg += g * g.transpose();
    }

    /// The information left once the polynomial of `degree` is
    /// marginalised: sum g g' minus its projection on the polynomials.
    fn projected(&self, degree: usize) -> Matrix2<f64> {
        if self.n <= (degree + 1) as f64 {
            return Matrix2::zeros();
        }
        let mut out = self.sgg - self.sg * self.sg.transpose() / self.n;
        if degree >= 1 {
            // remove the centred t component too
            let ctt = self.stt - self.st * self.st / self.n;
            if ctt > 0.0 {
                let ctg = self.stg - self.sg * (self.st / self.n);
                out -= ctg * ctg.transpose() / ctt;
            }
        }
        out
    }
}

fn static_stage_bound(
    s: &Scenario,
    w_u: f64,
    phase: Option<(f64, usize)>,
    wander: crate::filter::phase::Wander,
    estimate_amplitude: bool,
) -> Bound {
    let mut amp = Matrix3::<f64>::zeros(); // over (x, y, ln|s|)
    let mut sums = vec![PhaseSums::default(); s.receivers.len()];
    // with wander: the Kalman form, at the stage's white noise sd
    let mut wandering: Option<Vec<WanderSums>> = match phase {
        Some((w_psi, degree)) if !wander.is_none() => {
            let sigma_turns = 1.0 / (w_psi.sqrt() * std::f64::consts::TAU);
            Some(vec![WanderSums::new(degree, sigma_turns, wander); s.receivers.len()])
        }
        _ => None,
    };
    let mut per_step = Vec::with_capacity(s.steps as usize);
    let mut amplitude_rel = None;
    for step in truth_samples(s) {
        for (i, (p, g)) in step.iter().enumerate() {
            let gr = gradients(p, *g);
            let hu = Vector3::new(gr.ln_amplitude[0], gr.ln_amplitude[1], 1.0);
            amp += w_u * hu * hu.transpose();
            if let Some(w) = wandering.as_mut() {
                w[i].push(p.t_s, Vector2::new(gr.phase_rad[0], gr.phase_rad[1]));
            } else if phase.is_some() {
                sums[i].push(p.t_s, Vector2::new(gr.phase_rad[0], gr.phase_rad[1]));
            }
        }
        let mut j = amp;
        if let Some(w) = &wandering {
            let info: Matrix2<f64> = w.iter().map(WanderSums::information).sum();
            j.fixed_view_mut::<2, 2>(0, 0).add_assign(info);
        } else if let Some((w_psi, degree)) = phase {
            let projected: Matrix2<f64> = sums.iter().map(|p| p.projected(degree)).sum();
            j.fixed_view_mut::<2, 2>(0, 0).add_assign(projected * w_psi);
        }
        if estimate_amplitude {
            let b = sqrt_diag_of_inverse(j);
            per_step.push([b[0], b[1]]);
            amplitude_rel = Some(b[2]);
        } else {
            per_step.push(sqrt_diag_of_inverse(j.fixed_view::<2, 2>(0, 0).into_owned()));
        }
    }
    finish(per_step, amplitude_rel, None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::scenario::MethodKind;
    use approx::assert_relative_eq;

    fn short(steps: u32) -> Scenario {
        let mut s = Scenario::paper();
        s.steps = steps;
        s
    }

    /// Frobenius norm of a - b over that of a.
    fn rel_diff<const D: usize>(a: &[[f64; D]; D], b: &[[f64; D]; D]) -> f64 {
        let (mut num, mut den) = (0.0, 0.0);
        for i in 0..D {
            for j in 0..D {
                num += (a[i][j] - b[i][j]).powi(2);
                den += a[i][j].powi(2);
            }
        }
        (num / den).sqrt()
    }

    /// -Hessian by central differences of f over (x, y[, ln|s|]) with
    /// steps h.
    fn minus_hessian<const D: usize>(f: impl Fn([f64; D]) -> f64, at: [f64; D], h: [f64; D]) -> [[f64; D]; D] {
        let mut out = [[0.0; D]; D];
        for i in 0..D {
            for j in 0..D {
                let e = |si: f64, sj: f64| {
                    let mut x = at;
                    x[i] += si * h[i];
                    x[j] += sj * h[j];
                    f(x)
                };
                out[i][j] = -(e(1.0, 1.0) - e(1.0, -1.0) - e(-1.0, 1.0) + e(-1.0, -1.0)) / (4.0 * h[i] * h[j]);
            }
        }
        out
    }

    fn outer_sum<const D: usize>(terms: &[(f64, [f64; D])]) -> [[f64; D]; D] {
        let mut out = [[0.0; D]; D];
        for (w, g) in terms {
            for i in 0..D {
                for j in 0..D {
                    out[i][j] += w * g[i] * g[j];
                }
            }
        }
        out
    }

    #[test]
    fn gradients_match_finite_differences_of_the_model() {
        use crate::model::scenario::{DopplerReading, PhaseReading};
        for (doppler, phase) in [
            (DopplerReading::Eq5, PhaseReading::Paper),
            (DopplerReading::Eq1, PhaseReading::Paper),
            (DopplerReading::Eq5, PhaseReading::Physical),
        ] {
            let mut s = short(40);
            s.model.doppler = doppler;
            s.model.phase = phase;
            let model = EmitterModel::from_scenario(&s);
            let samples = truth_samples(&s);
            for k in [0, 17, 39] {
                for (p, g) in &samples[k] {
                    let gr = gradients(p, *g);
                    let h = 1e-3;
                    for a in 0..3 {
                        let (mut gp, mut gm) = (*g, *g);
                        gp[a] += h;
                        gm[a] -= h;
                        let (ap, tp) = model.predict(p, gp, None);
                        let (am, tm) = model.predict(p, gm, None);
                        let du = (ap.ln() - am.ln()) / (2.0 * h);
                        // unwrap the phase difference (a few hundredths of a turn)
                        let mut dt = tp - tm;
                        dt -= dt.round();
                        let dpsi = std::f64::consts::TAU * dt / (2.0 * h);
                        assert_relative_eq!(gr.ln_amplitude[a], du, max_relative = 1e-5, epsilon = 1e-14);
                        assert_relative_eq!(gr.phase_rad[a], dpsi, max_relative = 1e-5, epsilon = 1e-9);
                    }
                }
            }
        }
    }

    /// For the amplitude likelihood, log p is quadratic in |d|, so its
    /// expectation over |d| ~ N(a, (r a)^2) is exact with the two-point
    /// Gauss-Hermite rule |d| = a (1 +- r). Minus the finite-difference
    /// Hessian of that expectation is the Fisher information: it has the +2
    /// variance term (the mean-only form is 0.5 % off, far outside the
    /// differencing error).
    #[test]
    fn amplitude_fisher_is_minus_expected_hessian_of_the_likelihood() {
        let s = short(60);
        let model = EmitterModel::from_scenario(&s);
        assert_eq!(model.kind, LikelihoodKind::Amplitude);
        // the likelihood's relative sigma (prepared moduli are |d| / mu)
        let r = likelihood_sigma(&s, LikelihoodKind::Amplitude);
        let full = information_weights(LikelihoodKind::Amplitude, r, FisherForm::Likelihood);
        let mean_only = information_weights(LikelihoodKind::Amplitude, r, FisherForm::MeanOnly);
        let ln_s = s.emitter.amplitude.ln();
        for k in [0, 29, 59] {
            for (p, g) in &truth_samples(&s)[k] {
                let a = model.predict(p, *g, None).0;
                let expected_ll = |x: [f64; 3]| {
                    [1.0 + r, 1.0 - r]
                        .iter()
                        .map(|q| {
                            let mut pq = *p;
                            pq.modulus = a * q;
                            0.5 * model.log_likelihood_one(&pq, [x[0], x[1], g[2]], Some(x[2]))
                        })
                        .sum::<f64>()
                };
                let hess = minus_hessian(expected_ll, [g[0], g[1], ln_s], [50.0, 50.0, 1e-3]);
                let gr = gradients(p, *g);
                let du = [gr.ln_amplitude[0], gr.ln_amplitude[1], 1.0];
                let fisher = outer_sum(&[(full.ln_amplitude, du)]);
                let fisher_mean = outer_sum(&[(mean_only.ln_amplitude, du)]);
                let e = rel_diff(&fisher, &hess);
                assert!(
                    e < 2e-4,
                    "step {k}: Fisher vs -E[Hessian] differ by {e}: {fisher:?} {hess:?}"
                );
                assert!(
                    rel_diff(&fisher_mean, &hess) > 3e-3,
                    "mean-only form should be distinguishable"
                );
            }
        }
    }

    /// The complex likelihood is quadratic in (re, im): a four-point rule
    /// (mean +- sigma on each part) gives its expectation exactly. Minus the
    /// Hessian of that is w_u du du' + w_psi dpsi dpsi' (phase known).
    #[test]
    fn complex_fisher_is_minus_expected_hessian_of_the_likelihood() {
        let mut s = short(60);
        s.filter.likelihood = LikelihoodKind::Complex;
        let model = EmitterModel::from_scenario(&s);
        let r = s.noise.relative_sigma;
        let w = information_weights(LikelihoodKind::Complex, r, FisherForm::Likelihood);
        for k in [0, 59] {
            for (p, g) in &truth_samples(&s)[k] {
                let sigma = r * model.predict(p, *g, None).0;
                let expected_ll = |x: [f64; 2]| {
                    let mut sum = 0.0;
                    for (dr, di) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                        let mut pq = *p;
                        pq.re += dr * sigma;
                        pq.im += di * sigma;
                        sum += 0.25 * model.log_likelihood_one(&pq, [x[0], x[1], g[2]], None);
                    }
                    sum
                };
                let hess = minus_hessian(expected_ll, [g[0], g[1]], [2e-3, 2e-3]);
                let gr = gradients(p, *g);
                let du = [gr.ln_amplitude[0], gr.ln_amplitude[1]];
                let dpsi = [gr.phase_rad[0], gr.phase_rad[1]];
                let fisher = outer_sum(&[(w.ln_amplitude, du), (w.phase, dpsi)]);
                let e = rel_diff(&fisher, &hess);
                assert!(e < 1e-4, "step {k}: {e}: {fisher:?} {hess:?}");
            }
        }
    }

    /// On the twin's own noisy data (complex Gaussian noise, so |d| is
    /// Rician), the observed information of the amplitude likelihood summed
    /// over a run matches the Fisher information to the Monte-Carlo error.
    #[test]
    fn observed_information_on_simulated_data_matches() {
        let s = Scenario::paper();
        let model = EmitterModel::from_scenario(&s);
        let g = s.emitter.position_m;
        let mut fisher = [[0.0; 2]; 2];
        let mut observed = [[0.0; 2]; 2];
        let w = information_weights(
            LikelihoodKind::Amplitude,
            likelihood_sigma(&s, LikelihoodKind::Amplitude),
            FisherForm::Likelihood,
        );
        for seed in 0..8 {
            let data = crate::eval::twin::simulate(&s, 100 + seed);
            let prepared: Vec<PreparedSample> = data.iter().flatten().map(|o| model.prepare(o)).collect();
            let ll = |x: [f64; 2]| {
                prepared
                    .iter()
                    .map(|p| model.log_likelihood_one(p, [x[0], x[1], g[2]], None))
                    .sum::<f64>()
            };
            let h = minus_hessian(ll, [g[0], g[1]], [50.0, 50.0]);
            let terms: Vec<(f64, [f64; 2])> = prepared
                .iter()
                .map(|p| {
                    let gr = gradients(p, g);
                    (w.ln_amplitude, [gr.ln_amplitude[0], gr.ln_amplitude[1]])
                })
                .collect();
            let f = outer_sum(&terms);
            for i in 0..2 {
                for j in 0..2 {
                    fisher[i][j] += f[i][j];
                    observed[i][j] += h[i][j];
                }
            }
        }
        let e = rel_diff(&fisher, &observed);
        assert!(e < 0.03, "observed vs Fisher information: {e}: {fisher:?} {observed:?}");
    }

    /// Issue 4's reference, 219 m (x) and 1091 m (y) after 100 steps, is
    /// reproduced within 0.5 %; the mean-only form matches it within 0.1 %,
    /// the variance term lowers it by 0.25 %.
    #[test]
    fn paper_bound_matches_the_reference() {
        // the reference is for the naive N(a, (r a)^2) likelihood
        let mut s = Scenario::paper();
        s.filter.amplitude_model = crate::model::scenario::AmplitudeModel::Gaussian;
        let b = static_bound(&s, LikelihoodKind::Amplitude, false);
        assert_eq!(b.per_step.len(), 100);
        assert_relative_eq!(b.x_m, 219.0, max_relative = 0.005);
        assert_relative_eq!(b.y_m, 1091.0, max_relative = 0.005);
        let m = static_bound_with(&s, LikelihoodKind::Amplitude, false, FisherForm::MeanOnly);
        assert_relative_eq!(m.x_m, 219.0, max_relative = 0.001);
        assert_relative_eq!(m.y_m, 1091.0, max_relative = 0.001);
        assert_relative_eq!(b.x_m / m.x_m, (400.0f64 / 402.0).sqrt(), max_relative = 1e-9);
        assert!(b.amplitude_rel.is_none() && b.velocity_mps.is_none());
        // bound() picks the static amplitude bound for the paper scenario
        assert_eq!(bound(&s), b);
        // the default Rice-matched likelihood: r' = sd / mean of the Rician
        // modulus, 1/r'^2 = 401.50 instead of 400
        let rice = Scenario::paper();
        let rp = likelihood_sigma(&rice, LikelihoodKind::Amplitude);
        assert_relative_eq!(1.0 / (rp * rp), 401.5, max_relative = 1e-4);
        let br = static_bound(&rice, LikelihoodKind::Amplitude, false);
        let expect = ((400.0 + 2.0) / (1.0 / (rp * rp) + 2.0)).sqrt();
        assert_relative_eq!(br.x_m / b.x_m, expect, max_relative = 1e-9);
        assert_relative_eq!(br.y_m / b.y_m, expect, max_relative = 1e-9);
    }

    #[test]
    fn bound_decreases_with_steps() {
        let s = Scenario::paper();
        for kind in [LikelihoodKind::Amplitude, LikelihoodKind::Complex] {
            for est in [false, true] {
                let b = static_bound(&s, kind, est);
                for w in b.per_step.windows(2) {
                    for a in 0..2 {
                        assert!(
                            w[1][a] <= w[0][a] * (1.0 + 1e-9),
                            "{kind:?} {est}: {:?} -> {:?}",
                            w[0],
                            w[1]
                        );
                    }
                }
                // about 1/sqrt(k): sqrt(5/100) = 0.22
                assert!(b.per_step[99][0] < 0.3 * b.per_step[4][0]);
            }
        }
    }

    #[test]
    fn unknown_amplitude_bound_is_not_below_the_known_one() {
        let s = Scenario::paper();
        for kind in [LikelihoodKind::Amplitude, LikelihoodKind::Complex] {
            let known = static_bound(&s, kind, false);
            let unknown = static_bound(&s, kind, true);
            for (k, u) in known.per_step.iter().zip(&unknown.per_step) {
                assert!(
                    u[0] >= k[0] * (1.0 - 1e-9) && u[1] >= k[1] * (1.0 - 1e-9),
                    "{kind:?}: {u:?} < {k:?}"
                );
            }
            let rel = unknown.amplitude_rel.unwrap();
            assert!(rel > 0.0 && rel < 0.01, "{rel}");
        }
        // the amplitude nuisance costs a few per cent in y on the paper geometry
        let (k, u) = (
            static_bound(&s, LikelihoodKind::Amplitude, false),
            static_bound(&s, LikelihoodKind::Amplitude, true),
        );
        assert!(u.y_m > 1.02 * k.y_m, "{} vs {}", u.y_m, k.y_m);
    }

    /// The per-receiver phase marginalisation (Welford scatter) equals the
    /// Schur complement of the full Fisher matrix over (x, y, ln|s|,
    /// phi_1..phi_n), inverted whole.
    #[test]
    fn phase_marginalisation_equals_the_full_schur_complement() {
        let mut s = short(12);
        s.filter.likelihood = LikelihoodKind::Complex;
        let w = information_weights(LikelihoodKind::Complex, s.noise.relative_sigma, FisherForm::Likelihood);
        let n = s.receivers.len();
        let dim = 3 + n;
        let mut j = DMatrix::<f64>::zeros(dim, dim);
        for step in truth_samples(&s) {
            for (i, (p, g)) in step.iter().enumerate() {
                let gr = gradients(p, *g);
                let mut hu = DVector::<f64>::zeros(dim);
                hu[0] = gr.ln_amplitude[0];
                hu[1] = gr.ln_amplitude[1];
                hu[2] = 1.0;
                let mut hp = DVector::<f64>::zeros(dim);
                hp[0] = gr.phase_rad[0];
                hp[1] = gr.phase_rad[1];
                hp[3 + i] = 1.0;
                j += w.ln_amplitude * &hu * hu.transpose() + w.phase * &hp * hp.transpose();
            }
        }
        let inv = j.try_inverse().unwrap();
        let b = static_bound(&s, LikelihoodKind::Complex, true);
        assert_relative_eq!(b.x_m, inv[(0, 0)].sqrt(), max_relative = 1e-5);
        assert_relative_eq!(b.y_m, inv[(1, 1)].sqrt(), max_relative = 1e-5);
        assert_relative_eq!(b.amplitude_rel.unwrap(), inv[(2, 2)].sqrt(), max_relative = 1e-5);
    }

    /// The complex bound (phase per receiver unknown) is far tighter than the
    /// amplitude bound: the phase carries range-rate information.
    #[test]
    fn complex_bound_is_far_tighter() {
        let s = Scenario::paper();
        let a = static_bound(&s, LikelihoodKind::Amplitude, false);
        let c = static_bound(&s, LikelihoodKind::Complex, false);
        assert!(c.x_m < 0.01 * a.x_m && c.y_m < 0.01 * a.y_m, "{c:?}");
        assert!(c.x_m > 0.0 && c.y_m > 0.0);
    }

    fn constant_velocity(s: &mut Scenario, q: f64, v_prior: f64) {
        s.filter.method = Some(MethodKind::Sir);
        s.filter.motion = Some(MotionKind::ConstantVelocity);
        s.filter.process_noise_mps2 = [q, q, 0.0];
        s.filter.prior_velocity_min_mps = [-v_prior, -v_prior, 0.0];
        s.filter.prior_velocity_max_mps = [v_prior, v_prior, 0.0];
    }

    /// A still emitter with a known zero velocity and no process noise: the
    /// moving bound (a Kalman recursion with Friedland's bias stage) equals
    /// the static bound, but for the prior box's (tiny) information.
    #[test]
    fn moving_bound_reduces_to_the_static_one_when_velocity_is_known() {
        for kind in [LikelihoodKind::Amplitude, LikelihoodKind::Complex] {
            for est in [false, true] {
                let mut s = Scenario::paper();
                s.filter.likelihood = kind;
                s.filter.use_phase = Some(true);
                s.filter.estimate_amplitude = est;
                constant_velocity(&mut s, 0.0, 0.0);
                let m = moving_bound(&s);
                let st = static_bound(&s, kind, est);
                // the prior box (sd 72 km, 43 km) tightens the bound by
                // (bound / prior sd)^2 / 2: 0.2 % in y at step 20
                for (k, tol) in [(19, 5e-3), (49, 2e-3), (99, 1e-3)] {
                    for a in 0..2 {
                        assert!(m.per_step[k][a] <= st.per_step[k][a] * (1.0 + 1e-6));
                        assert_relative_eq!(m.per_step[k][a], st.per_step[k][a], max_relative = tol);
                    }
                }
                assert_eq!(m.amplitude_rel.is_some(), est);
                if est {
                    assert_relative_eq!(m.amplitude_rel.unwrap(), st.amplitude_rel.unwrap(), max_relative = 2e-3);
                }
                let v = m.velocity_mps.unwrap();
                assert!(v[0] < 1e-6 && v[1] < 1e-6, "known velocity: {v:?}");
            }
        }
    }

    #[test]
    fn moving_bound_tracks_a_moving_emitter() {
        let mut s = Scenario::paper();
        s.emitter.velocity_mps = [8.0, -5.0, 0.0];
        constant_velocity(&mut s, 0.05, 30.0);
        let b = bound(&s);
        assert_eq!(b, moving_bound(&s));
        assert!(b
            .per_step
            .iter()
            .all(|p| p[0].is_finite() && p[1].is_finite() && p[0] > 0.0));
        assert!(b.y_m < 0.5 * b.per_step[9][1], "{:?}", b.per_step);
        let v = b.velocity_mps.unwrap();
        // below the prior's sd (60 m/s wide box) plus the process noise
        let prior_sd = (60f64.powi(2) / 12.0 + 0.05f64.powi(2) * 100.0).sqrt();
        assert!(v[0] > 0.0 && v[0] < prior_sd && v[1] < prior_sd, "{v:?}");
        // more process noise, a looser bound; an unknown velocity costs
        // against the static bound
        let mut noisier = s.clone();
        noisier.filter.process_noise_mps2 = [0.5, 0.5, 0.0];
        let bn = moving_bound(&noisier);
        assert!(bn.x_m > b.x_m && bn.y_m > b.y_m);
        let st = static_bound(&Scenario::paper(), LikelihoodKind::Amplitude, false);
        assert!(b.x_m > st.x_m && b.y_m > st.y_m);
    }

    #[test]
    fn unidentifiable_steps_are_infinite_and_serialise_as_null() {
        // One receiver, one step, amplitude only: two unknowns, one sample.
        let mut s = short(1);
        s.receivers.truncate(1);
        let b = static_bound(&s, LikelihoodKind::Amplitude, false);
        assert!(b.x_m.is_infinite() || b.y_m.is_infinite() || b.x_m > 1e6, "{b:?}");
        let json = serde_json::to_string(&static_bound(&s, LikelihoodKind::Amplitude, true)).unwrap();
        assert!(json.contains("null"), "{json}");
    }

    /// Paper geometry, `steps` steps, with the phase stages' nuisances: the
    /// observations of every receiver with a constant phase offset and a
    /// frequency offset, noise-free or with the complex noise of Sect. 5.1
    /// (`noise_seed`).
    fn phase_data(steps: u32, noise_seed: Option<u64>) -> (Scenario, Vec<Observation>) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut s = short(steps);
        s.filter.method = Some(MethodKind::ResampleMove);
        s.filter.motion = None;
        s.filter.likelihood = LikelihoodKind::Complex;
        s.noise.phase_offset = crate::model::scenario::PhaseOffset::Random;
        s.noise.frequency_offset_hz = 20.0;
        let truth = s.truth();
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(noise_seed.unwrap_or(0));
        let mut out = Vec::new();
        for k in 1..=steps {
            let t = truth.time_of_step(k);
            for i in 0..truth.receivers.len() {
                let (rx, mut r) = truth.received(i, t);
                // offsets 0.1 i turns and (3 - i) x 7 Hz
                r.phase_turns = crate::model::propagation::frac(
                    r.phase_turns + 0.1 * i as f64 + crate::model::propagation::frac_product(7.0 * (3.0 - i as f64), t),
                );
                let mut value = r.complex();
                if noise_seed.is_some() {
                    let sd = s.noise.relative_sigma * r.amplitude;
                    let a: f64 = StandardNormal.sample(&mut rng);
                    let b: f64 = StandardNormal.sample(&mut rng);
                    value.re += sd * a;
                    value.im += sd * b;
                }
                out.push(Observation {
                    receiver: truth.receivers[i].id.clone(),
                    seq: u64::from(k),
                    t_s: t,
                    rx,
                    value,
                    noise_sigma: None,
                });
            }
        }
        (s, out)
    }

    /// The phase stage's log-likelihood at one point (x, y, z known).
    fn stage_ll(
        model: &EmitterModel,
        plan: &crate::filter::phase::Plan<PreparedSample>,
        degree: usize,
        sigma: f64,
        g: [f64; 3],
    ) -> f64 {
        let (mut past, mut all) = ([0.0], [0.0]);
        crate::filter::phase::add_log_likelihood(
            model,
            plan,
            degree,
            crate::filter::phase::PhaseNoise::known(sigma),
            [&[g[0]], &[g[1]], &[g[2]]],
            None,
            &mut past,
            &mut all,
        );
        assert_eq!(past, all, "no open tick");
        past[0]
    }

    /// Each phase stage's log-likelihood on noise-free data with unknown
    /// offsets: its gradient vanishes at the truth and its negative Hessian
    /// (finite differences) is the information `stage_bound` uses, the
    /// projected phase gradients over sigma^2 (the data are noise-free, so
    /// the Hessian is the Fisher information exactly).
    #[test]
    fn stage_information_is_the_hessian_of_the_stage_likelihood() {
        let (s, obs) = phase_data(30, None);
        let model = EmitterModel::from_scenario(&s);
        let prepared: Vec<PreparedSample> = obs.iter().map(|o| model.prepare(o)).collect();
        let plan = crate::filter::phase::Plan::new(&model, prepared.iter().map(|p| (*p, false)), 1.5, &[]);
        assert_eq!(plan.segments.len(), 4);
        let sd = crate::model::measurement::phase_noise_sd_rad(s.noise.relative_sigma);
        let sigma_turns = sd / std::f64::consts::TAU;
        let g0 = s.emitter.position_m;
        // degree 1 on data with both offsets; degree 0 (below) on data with
        // a phase offset only, which is all its model has
        {
            let degree = 1;
            let f = |x: [f64; 2]| stage_ll(&model, &plan, degree, sigma_turns, [x[0], x[1], g0[2]]);
            let h = [0.02, 0.02];
            let at = [g0[0], g0[1]];
            let hess = minus_hessian(f, at, h);
            let mut sums = vec![PhaseSums::default(); s.receivers.len()];
            for (o, p) in obs.iter().zip(&prepared) {
                let i = s.receivers.iter().position(|r| r.id == o.receiver).unwrap();
                let gr = gradients(p, g0);
                sums[i].push(p.t_s, Vector2::new(gr.phase_rad[0], gr.phase_rad[1]));
            }
            let info: Matrix2<f64> = sums.iter().map(|p| p.projected(degree)).sum::<Matrix2<f64>>() / (sd * sd);
            let info = [[info[(0, 0)], info[(0, 1)]], [info[(1, 0)], info[(1, 1)]]];
            assert!(rel_diff(&info, &hess) < 1e-3, "degree {degree}: {info:?} vs {hess:?}");
            // the gradient at the truth is zero (to the differencing error)
            for a in 0..2 {
                let (mut p, mut m) = (at, at);
                p[a] += h[a];
                m[a] -= h[a];
                let grad = (f(p) - f(m)) / (2.0 * h[a]);
                // the maximum is off the truth by grad / hess, in units of
                // the bound 1 / sqrt(hess): negligible
                assert!(
                    grad.abs() / hess[a][a].sqrt() < 1e-4,
                    "degree {degree} axis {a}: gradient {grad}"
                );
            }
        }
        // degree 0 on data with a phase offset only
        let (mut s0, _) = phase_data(30, None);
        s0.noise.frequency_offset_hz = 0.0;
        let truth = s0.truth();
        let mut prepared = Vec::new();
        let mut sums = vec![PhaseSums::default(); s0.receivers.len()];
        for k in 1..=30u32 {
            let t = truth.time_of_step(k);
            for i in 0..truth.receivers.len() {
                let (rx, mut r) = truth.received(i, t);
                r.phase_turns = crate::model::propagation::frac(r.phase_turns + 0.1 * i as f64 + 0.3);
                let o = Observation {
                    receiver: truth.receivers[i].id.clone(),
                    seq: u64::from(k),
                    t_s: t,
                    rx,
                    value: r.complex(),
                    noise_sigma: None,
                };
                let p = model.prepare(&o);
                let gr = gradients(&p, g0);
                sums[i].push(p.t_s, Vector2::new(gr.phase_rad[0], gr.phase_rad[1]));
                prepared.push(p);
            }
        }
        let plan = crate::filter::phase::Plan::new(&model, prepared.iter().map(|p| (*p, false)), 1.5, &[]);
        let f = |x: [f64; 2]| stage_ll(&model, &plan, 0, sigma_turns, [x[0], x[1], g0[2]]);
        let hess = minus_hessian(f, [g0[0], g0[1]], [0.002, 0.002]);
        let info: Matrix2<f64> = sums.iter().map(|p| p.projected(0)).sum::<Matrix2<f64>>() / (sd * sd);
        let info = [[info[(0, 0)], info[(0, 1)]], [info[(1, 0)], info[(1, 1)]]];
        assert!(rel_diff(&info, &hess) < 1e-3, "degree 0: {info:?} vs {hess:?}");
    }

    /// The second-difference stage's estimator (its maximum, by Newton steps
    /// from the truth) over 300 noisy data sets has the spread the stage's
    /// bound says: the projected phase information over the exact phase
    /// noise.
    #[test]
    fn the_second_difference_bound_is_its_estimators_spread() {
        let sd = crate::model::measurement::phase_noise_sd_rad(0.05);
        let sigma_turns = sd / std::f64::consts::TAU;
        let (s, _) = phase_data(30, Some(0));
        let model = EmitterModel::from_scenario(&s);
        let g0 = s.emitter.position_m;
        let mut errs = Vec::new();
        let mut bound = None;
        for seed in 0..300 {
            let (_, obs) = phase_data(30, Some(seed + 1));
            let prepared: Vec<PreparedSample> = obs.iter().map(|o| model.prepare(o)).collect();
            let plan = crate::filter::phase::Plan::new(&model, prepared.iter().map(|p| (*p, false)), 1.5, &[]);
            if bound.is_none() {
                let mut sums = vec![PhaseSums::default(); s.receivers.len()];
                for (o, p) in obs.iter().zip(&prepared) {
                    let i = s.receivers.iter().position(|r| r.id == o.receiver).unwrap();
                    let gr = gradients(p, g0);
                    sums[i].push(p.t_s, Vector2::new(gr.phase_rad[0], gr.phase_rad[1]));
                }
                let j: Matrix2<f64> = sums.iter().map(|p| p.projected(1)).sum::<Matrix2<f64>>() / (sd * sd);
                bound = Some(sqrt_diag_of_inverse(j));
            }
            let f = |x: [f64; 2]| stage_ll(&model, &plan, 1, sigma_turns, [x[0], x[1], g0[2]]);
            let mut x = [g0[0], g0[1]];
            let h = [0.05, 0.05];
            for _ in 0..4 {
                let hm = minus_hessian(f, x, h);
                let mut grad = [0.0; 2];
                for a in 0..2 {
                    let (mut p, mut m) = (x, x);
                    p[a] += h[a];
                    m[a] -= h[a];
                    grad[a] = (f(p) - f(m)) / (2.0 * h[a]);
                }
                let hmat = Matrix2::new(hm[0][0], hm[0][1], hm[1][0], hm[1][1]);
                let step = hmat.try_inverse().unwrap() * Vector2::new(grad[0], grad[1]);
                x[0] += step[0];
                x[1] += step[1];
            }
            errs.push([x[0] - g0[0], x[1] - g0[1]]);
        }
        let bound = bound.unwrap();
        for a in 0..2 {
            let rms = (errs.iter().map(|e| e[a] * e[a]).sum::<f64>() / errs.len() as f64).sqrt();
            // 300 draws: the rms is within about 4 % (1 sd) of the truth's
            assert!(
                (rms / bound[a] - 1.0).abs() < 0.2,
                "axis {a}: rms {rms:.3} m vs bound {:.3} m",
                bound[a]
            );
        }
    }

    /// The stage bounds of the paper scenario: the figures of issue 9 and
    /// the order coarse > second difference > first difference.
    #[test]
    fn stage_bounds_of_the_paper_scenario() {
        use crate::filter::Stage;
        let (mut s, _) = phase_data(100, None);
        s.noise.frequency_offset_hz = 0.0;
        let a = stage_bound(&s, Stage::Amplitude);
        let d2 = stage_bound(&s, Stage::SecondDifference);
        let d1 = stage_bound(&s, Stage::FirstDifference);
        assert!((a.x_m - 218.2).abs() < 1.0 && (a.y_m - 1085.8).abs() < 5.0, "{a:?}");
        assert!(
            (d2.x_m - 6.62).abs() < 0.05 && (d2.y_m - 5.82).abs() < 0.05,
            "{:?}",
            (d2.x_m, d2.y_m)
        );
        assert!(
            (d1.x_m - 0.239).abs() < 0.005 && (d1.y_m - 0.0595).abs() < 0.002,
            "{:?}",
            (d1.x_m, d1.y_m)
        );
        // the first-difference stage is the complex bound with a phase per receiver
        let c = static_bound(&s, LikelihoodKind::Complex, false);
        assert!((c.x_m / d1.x_m - 1.0).abs() < 0.01 && (c.y_m / d1.y_m - 1.0).abs() < 0.01);
    }

    /// The stage information with wander is the dense g' M g (M the
    /// precision left once the polynomial and the wander are integrated
    /// out) of each receiver's phase gradients, to 1e-6; with the walks
    /// near zero it is the plain projection's; and the wander costs
    /// information: the bound with it is above the bound without.
    #[test]
    fn the_stage_bound_with_wander_is_the_dense_information() {
        use crate::filter::phase::Wander;
        use crate::filter::Stage;
        use nalgebra::{DMatrix, DVector};
        let (mut s, _) = phase_data(40, None);
        s.noise.frequency_offset_hz = 0.0;
        let sd = crate::model::measurement::phase_noise_sd_rad(s.noise.relative_sigma);
        let sigma_turns = sd / std::f64::consts::TAU;
        let w = Wander {
            phase_walk: 0.01,
            frequency_walk: 0.002,
        };
        let steps = truth_samples(&s);
        for degree in [0, 1] {
            let mut ws = WanderSums::new(degree, sigma_turns, w);
            let mut tiny = WanderSums::new(
                degree,
                sigma_turns,
                Wander {
                    phase_walk: 1e-12,
                    frequency_walk: 0.0,
                },
            );
            let mut plain = PhaseSums::default();
            let (mut t, mut g) = (Vec::new(), Vec::new());
            for step in &steps {
                let (p, pos) = &step[1];
                let gr = gradients(p, *pos);
                let v = Vector2::new(gr.phase_rad[0], gr.phase_rad[1]);
                ws.push(p.t_s, v);
                tiny.push(p.t_s, v);
                plain.push(p.t_s, v);
                t.push(p.t_s);
                g.push(v / std::f64::consts::TAU);
            }
            let n = t.len();
            let (qp, qf) = (w.phase_walk.powi(2), w.frequency_walk.powi(2));
            let cov = DMatrix::from_fn(n, n, |i, j| {
                let (a, b) = (t[i] - t[0], t[j] - t[0]);
                let m = a.min(b);
                qp * m
                    + qf * (m * m * a.max(b) / 2.0 - m.powi(3) / 6.0)
                    + if i == j { sigma_turns.powi(2) } else { 0.0 }
            });
            let si = cov.try_inverse().expect("a covariance");
            let x = DMatrix::from_fn(n, degree + 1, |i, j| (t[i] - t[0]).powi(j as i32));
            let xsx = (x.transpose() * &si * &x).try_inverse().expect("determined");
            let m = &si - &si * &x * xsx * x.transpose() * &si;
            let col = |a: usize| DVector::from_iterator(n, g.iter().map(|v| v[a] - g[0][a]));
            let dense = Matrix2::from_fn(|a, b| (col(a).transpose() * &m * col(b))[(0, 0)]);
            let got = ws.information();
            assert!(
                (got - dense).norm() < 1e-6 * dense.norm(),
                "degree {degree}: {got} vs {dense}"
            );
            let want = plain.projected(degree) / (sd * sd);
            let near = tiny.information();
            assert!(
                (near - want).norm() < 1e-6 * want.norm(),
                "degree {degree}: {near} vs {want}"
            );
            assert!(got[(0, 0)] < want[(0, 0)] && got[(1, 1)] < want[(1, 1)]);
        }
        let plain = stage_bound(&s, Stage::FirstDifference);
        s.filter.phase_noise_rad_per_sqrt_s = 0.05;
        let with = stage_bound(&s, Stage::FirstDifference);
        assert!(with.x_m > plain.x_m && with.y_m > plain.y_m, "{with:?} vs {plain:?}");
    }
}
