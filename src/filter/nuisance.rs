//! The phase nuisances of one receiver's chain marginalised by a Kalman
//! filter, in O(1) per sample. The phase stages use it when the
//! oscillators' wander is modelled ([`super::phase::Wander`]); without it
//! they keep their white-noise form, which this equals.
//!
//! **The model.** One chain's unwrapped phase residuals e_k (turns) at
//! times t_k are
//!
//!   e_k = X_k c + psi_k + n_k,
//!
//! - `X_k c`: a polynomial of degree p in t_k - t_1 with unknown
//!   coefficients c under a flat prior (p = 0: the phase offset; p = 1:
//!   offset and frequency offset), as in the phase stages;
//! - `psi_k`: the oscillator's own wander, a proper Gauss-Markov state
//!   z = (psi, omega) that starts at 0: psi_k = psi_{k-1} + omega_{k-1}
//!   dt + w_psi (Wiener phase noise, `phase_walk` turns per sqrt(s)),
//!   omega_k = omega_{k-1} + w_omega (a frequency random walk,
//!   `frequency_walk` turns/s per sqrt(s));
//! - `n_k`: white noise of sd `sigma_turns`.
//!
//! **The marginal.** The augmented Kalman filter of de Jong (1991) runs
//! the proper state's filter on the data (mean `a`) and on the regressors
//! of c (`B`) side by side: the innovation of e_k is nu_k - W_k c with
//! nu_k = e_k - H a_k and W_k = X_k - H B_k, variance F_k. With S = sum
//! W'W / F, s = sum W' nu / F and q = sum nu^2 / F, c integrates out in
//! closed form:
//!
//!   ln p(e) = -1/2 sum ln(2 pi F_k) - 1/2 (q - s' S^-1 s)
//!             + (p + 1)/2 ln(2 pi) - 1/2 ln det S.
//!
//! F, the gain, B, W and S depend on the times and the noise levels only:
//! they are [`Chain`]'s, shared by every particle. A particle's data enter
//! through `a`, `s` and `q` alone ([`Track`], 5 numbers), so that each new
//! sample costs a constant per particle whatever the chain's length. With
//! no wander (both walks 0) this is today's stage density up to a constant
//! of the sample times: ln p(e) = -RSS_p / (2 sigma^2) - (n - p - 1)
//! ln(sqrt(2 pi) sigma) - 1/2 ln det(X'X), where the stages also count
//! the phase in radians (-ln(2 pi) per sample beyond the polynomial's).
//! The tests show that equality on a chain of the paper scenario, the
//! equality with a dense Gaussian marginal with and without wander, and
//! that the one-step prediction is the conditional mean, all to 1e-9.

use serde::{Deserialize, Serialize};

/// The nuisances of one chain: the flat-prior polynomial's degree and the
/// noise levels (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NuisanceModel {
    /// 0: an unknown phase offset; 1: offset and frequency offset.
    pub degree: usize,
    /// White phase noise per sample, turns.
    pub sigma_turns: f64,
    /// Wiener phase noise of the oscillator, turns per sqrt(s).
    pub phase_walk: f64,
    /// Random walk of the frequency, turns/s per sqrt(s).
    pub frequency_walk: f64,
}

/// Diffuse coefficients at most (degree 1).
const Q_MAX: usize = 2;

/// What every particle shares along one chain: the proper state's
/// covariance, the regressors' filter `B`, and their information `S`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Chain {
    model: NuisanceModel,
    t0: Option<f64>,
    t_last: f64,
    /// Covariance of the proper state (psi, omega) predicted for the next
    /// sample (after [`Chain::step`]'s update and the prediction to the
    /// next time, which [`Chain::step`] does first).
    p: [[f64; 2]; 2],
    /// The regressors' predicted state, 2 x q.
    b: [[f64; Q_MAX]; 2],
    /// sum W'W / F.
    s_info: [[f64; Q_MAX]; Q_MAX],
    /// sum ln(2 pi F).
    sum_ln_f: f64,
    samples: usize,
}

/// One sample's shared quantities, for every particle's [`Track::update`].
#[derive(Debug, Clone, Copy)]
pub struct Gain {
    /// Innovation variance.
    f: f64,
    /// Kalman gain of the proper state (after the prediction to this time).
    k: [f64; 2],
    /// W_k = X_k - H B_k.
    w: [f64; Q_MAX],
    /// The transition from the previous sample's time.
    dt: f64,
}

/// One particle's part of a chain: the proper state's mean and the data's
/// sums (module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Track {
    a: [f64; 2],
    s: [f64; Q_MAX],
    q: f64,
}

impl Gain {
    /// The innovation variance of this sample, turns^2.
    pub fn innovation_variance(&self) -> f64 {
        self.f
    }
}

impl Chain {
    pub fn new(model: NuisanceModel) -> Self {
        Self {
            model,
            t0: None,
            t_last: 0.0,
            p: [[0.0; 2]; 2],
            b: [[0.0; Q_MAX]; 2],
            s_info: [[0.0; Q_MAX]; Q_MAX],
            sum_ln_f: 0.0,
            samples: 0,
        }
    }

    fn q(&self) -> usize {
        self.model.degree.min(1) + 1
    }

    /// The sample at `t_s` (after the previous one): predict to it, and
    /// return the gain every particle's [`Track::update`] takes.
    pub fn step(&mut self, t_s: f64) -> Gain {
        let q = self.q();
        let t0 = *self.t0.get_or_insert(t_s);
        let dt = if self.samples == 0 { 0.0 } else { t_s - self.t_last };
        self.t_last = t_s;
        // predict: z' = F z + w, F = [[1, dt], [0, 1]]
        if dt > 0.0 {
            let p = self.p;
            let fp = [[p[0][0] + dt * p[1][0], p[0][1] + dt * p[1][1]], [p[1][0], p[1][1]]];
            let mut np = [
                [fp[0][0] + dt * fp[0][1], fp[0][1]],
                [fp[1][0] + dt * fp[1][1], fp[1][1]],
            ];
            let (qp, qf) = (self.model.phase_walk.powi(2), self.model.frequency_walk.powi(2));
            np[0][0] += qp * dt + qf * dt.powi(3) / 3.0;
            np[0][1] += qf * dt.powi(2) / 2.0;
            np[1][0] += qf * dt.powi(2) / 2.0;
            np[1][1] += qf * dt;
            self.p = np;
            for j in 0..q {
                self.b[0][j] += dt * self.b[1][j];
            }
        }
        // innovation variance and gain: H = [1, 0]
        let f = self.p[0][0] + self.model.sigma_turns.powi(2);
        let k = [self.p[0][0] / f, self.p[1][0] / f];
        let x = [1.0, t_s - t0];
        let mut w = [0.0; Q_MAX];
        for j in 0..q {
            w[j] = x[j] - self.b[0][j];
        }
        // update the shared parts
        let p = self.p;
        self.p = [
            [p[0][0] - k[0] * p[0][0], p[0][1] - k[0] * p[0][1]],
            [p[1][0] - k[1] * p[0][0], p[1][1] - k[1] * p[0][1]],
        ];
        for j in 0..q {
            self.b[0][j] += k[0] * w[j];
            self.b[1][j] += k[1] * w[j];
            for l in 0..q {
                self.s_info[j][l] += w[j] * w[l] / f;
            }
        }
        self.sum_ln_f += (std::f64::consts::TAU * f).ln();
        self.samples += 1;
        Gain { f, k, w, dt }
    }

    /// Samples taken.
    pub fn len(&self) -> usize {
        self.samples
    }

    pub fn is_empty(&self) -> bool {
        self.samples == 0
    }

    /// ln p(e) of a particle's track (module docs); `None` until the
    /// polynomial is determined (more samples than coefficients).
    pub fn log_marginal(&self, t: &Track) -> Option<f64> {
        self.log_marginal_scaled(t, f64::INFINITY)
    }

    /// [`Chain::log_marginal`] with the whole noise covariance's scale
    /// unknown: an inverse-gamma prior of `noise_dof` pseudo-samples at the
    /// nominal levels, marginalised (the Student-t form of the phase
    /// stages' `noise_dof`): the quadratic form Q enters as
    /// -(nu + nu0)/2 ln(1 + Q / nu0), nu the samples beyond the polynomial's.
    /// `f64::INFINITY`: the levels are known.
    pub fn log_marginal_scaled(&self, t: &Track, noise_dof: f64) -> Option<f64> {
        let q = self.q();
        let (form, ln_det) = self.form_and_ln_det(t)?;
        let weight = if noise_dof.is_finite() {
            let nu = (self.samples - q) as f64;
            -0.5 * (nu + noise_dof) * (form / noise_dof).ln_1p()
        } else {
            -0.5 * form
        };
        Some(-0.5 * self.sum_ln_f + weight + 0.5 * q as f64 * std::f64::consts::TAU.ln() - 0.5 * ln_det)
    }

    /// The track's generalised residual sum of squares Q = q - s' S^-1 s
    /// (the quadratic form of the module docs, in units of the nominal
    /// levels: its expectation is the samples beyond the polynomial's),
    /// `None` until the polynomial is determined. Without wander,
    /// sigma_turns^2 Q is the RSS after the polynomial's least-squares fit.
    pub fn form(&self, t: &Track) -> Option<f64> {
        self.form_and_ln_det(t).map(|(f, _)| f)
    }

    /// The samples beyond the polynomial's coefficients.
    pub fn dof(&self) -> usize {
        self.samples.saturating_sub(self.q())
    }

    fn form_and_ln_det(&self, t: &Track) -> Option<(f64, f64)> {
        let q = self.q();
        if self.samples <= q {
            return None;
        }
        let (quad, ln_det) = match q {
            1 => {
                let s = self.s_info[0][0];
                (t.s[0] * t.s[0] / s, s.ln())
            }
            _ => {
                let m = self.s_info;
                let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
                if det.is_nan() || det <= 0.0 {
                    return None;
                }
                let (a, b) = (t.s[0], t.s[1]);
                (
                    (m[1][1] * a * a - 2.0 * m[0][1] * a * b + m[0][0] * b * b) / det,
                    det.ln(),
                )
            }
        };
        Some(((t.q - quad).max(0.0), ln_det))
    }

    /// The particle's one-step prediction of the next residual at the
    /// polynomial's current least-squares fit (for unwrapping the next
    /// sample against), `None` until the fit is determined. Call between
    /// [`Chain::step`] of the next sample and [`Track::update`].
    pub fn predicted(&self, t: &Track, g: &Gain) -> Option<f64> {
        let q = self.q();
        let fitted = self.samples > q;
        if !fitted {
            return None;
        }
        // the fit from the samples before this one: S and s without it
        let mut m = self.s_info;
        for j in 0..q {
            for l in 0..q {
                m[j][l] -= g.w[j] * g.w[l] / g.f;
            }
        }
        let c = match q {
            1 => [t.s[0] / m[0][0], 0.0],
            _ => {
                let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
                if det.is_nan() || det <= 0.0 {
                    return None;
                }
                [
                    (m[1][1] * t.s[0] - m[0][1] * t.s[1]) / det,
                    (m[0][0] * t.s[1] - m[1][0] * t.s[0]) / det,
                ]
            }
        };
        let a0 = t.a[0] + g.dt * t.a[1];
        Some(a0 + g.w[0] * c[0] + g.w[1] * c[1])
    }
}

impl Track {
    /// Take the particle's residual `e` (turns, unwrapped) of the sample
    /// whose shared quantities are `g`.
    pub fn update(&mut self, g: &Gain, e: f64) {
        // predict the mean to this sample's time
        self.a[0] += g.dt * self.a[1];
        let nu = e - self.a[0];
        self.a[0] += g.k[0] * nu;
        self.a[1] += g.k[1] * nu;
        for j in 0..Q_MAX {
            self.s[j] += g.w[j] * nu / g.f;
        }
        self.q += nu * nu / g.f;
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, DVector};
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    use super::*;

    fn marginal(model: NuisanceModel, t: &[f64], e: &[f64]) -> Option<f64> {
        let mut chain = Chain::new(model);
        let mut track = Track::default();
        for (&t, &e) in t.iter().zip(e) {
            let g = chain.step(t);
            track.update(&g, e);
        }
        chain.log_marginal(&track)
    }

    /// The flat-prior marginal of e ~ N(X c, Sigma), dense.
    fn dense(model: NuisanceModel, t: &[f64], e: &[f64]) -> f64 {
        let n = t.len();
        let q = model.degree + 1;
        let mut sigma = DMatrix::<f64>::zeros(n, n);
        let (qp, qf) = (model.phase_walk.powi(2), model.frequency_walk.powi(2));
        let s0 = t[0];
        for i in 0..n {
            for j in 0..n {
                // psi starts at 0 at t_1: cov(psi_i, psi_j) for a Wiener phase
                // and an integrated Wiener frequency from t_1
                let (a, b) = (t[i] - s0, t[j] - s0);
                let m = a.min(b);
                let wiener = qp * m;
                let integrated = qf * (m * m * (a.max(b)) / 2.0 - m.powi(3) / 6.0);
                sigma[(i, j)] = wiener + integrated;
            }
            sigma[(i, i)] += model.sigma_turns.powi(2);
        }
        let x = DMatrix::<f64>::from_fn(n, q, |i, j| (t[i] - s0).powi(j as i32));
        let ev = DVector::from_column_slice(e);
        let chol = sigma.clone().cholesky().expect("a covariance");
        let si = chol.inverse();
        let xtsx = x.transpose() * &si * &x;
        let xtse = x.transpose() * &si * &ev;
        let quad = (ev.transpose() * &si * &ev)[(0, 0)]
            - (xtse.transpose() * xtsx.clone().try_inverse().unwrap() * &xtse)[(0, 0)];
        -0.5 * ((n - q) as f64 * std::f64::consts::TAU.ln() + sigma.determinant().ln() + xtsx.determinant().ln() + quad)
    }

    fn data(n: usize, seed: u64, gaps: bool) -> (Vec<f64>, Vec<f64>) {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut t = Vec::new();
        let mut now = 3.0;
        for _ in 0..n {
            t.push(now);
            now += if gaps { rng.random_range(0.5..2.5) } else { 1.0 };
        }
        let e = t
            .iter()
            .map(|t| {
                let n: f64 = StandardNormal.sample(&mut rng);
                0.3 + 0.01 * t + 0.02 * n
            })
            .collect();
        (t, e)
    }

    /// Without wander the Kalman marginal is today's stage density (RSS
    /// after the polynomial fit, phase.rs) less 1/2 ln det(X'X), to 1e-9.
    #[test]
    fn without_wander_it_is_the_differenced_density() {
        for degree in [0, 1] {
            for (seed, gaps) in [(1, false), (2, true), (3, true)] {
                let (t, e) = data(40, seed, gaps);
                let sigma = 0.02;
                let model = NuisanceModel {
                    degree,
                    sigma_turns: sigma,
                    phase_walk: 0.0,
                    frequency_walk: 0.0,
                };
                let kf = marginal(model, &t, &e).expect("determined");
                // today's form: -RSS / (2 sigma^2) - (n - p - 1) ln(sqrt(2 pi) sigma)
                let n = t.len();
                let q = degree + 1;
                let x = DMatrix::<f64>::from_fn(n, q, |i, j| (t[i] - t[0]).powi(j as i32));
                let ev = DVector::from_column_slice(&e);
                let xtx = x.transpose() * &x;
                let beta = xtx.clone().try_inverse().unwrap() * x.transpose() * &ev;
                let rss = (&ev - &x * beta).norm_squared();
                let today = -rss / (2.0 * sigma * sigma) - (n - q) as f64 * (std::f64::consts::TAU.sqrt() * sigma).ln();
                let want = today - 0.5 * xtx.determinant().ln();
                assert!(
                    (kf - want).abs() < 1e-9 * want.abs().max(1.0),
                    "degree {degree} seed {seed}: {kf} vs {want}"
                );
                let d = dense(model, &t, &e);
                assert!((kf - d).abs() < 1e-9 * d.abs().max(1.0), "{kf} vs dense {d}");
            }
        }
    }

    /// On a receiver's chain of the paper scenario, at a point 3 m off the
    /// emitter: the residuals unwrapped as the stages unwrap them, the
    /// Kalman marginal plus 1/2 ln det(X'X) (and the stages' radians:
    /// -ln(2 pi) per sample beyond the polynomial's) is what
    /// [`crate::filter::phase::add_log_likelihood`] gives, to 1e-9.
    #[test]
    fn it_is_the_phase_stages_density_on_a_chain() {
        use crate::filter::phase::{self, Plan};
        use crate::model::measurement::{EmitterModel, MeasurementModel, Observation};
        use crate::model::scenario::Scenario;

        let s = Scenario::paper();
        let model = EmitterModel::from_scenario(&s);
        let truth = s.truth();
        let samples: Vec<_> = (1..=60)
            .map(|k| {
                let t = f64::from(k);
                let (rx, r) = truth.received(1, t);
                model.prepare(&Observation {
                    receiver: s.receivers[1].id.clone(),
                    seq: k as u64,
                    t_s: t,
                    rx,
                    value: r.complex(),
                    noise_sigma: None,
                })
            })
            .collect();
        let plan = Plan::new(&model, samples.iter().map(|p| (*p, false)), 1.5, &[]);
        assert_eq!(plan.segments.len(), 1);
        let seg = &plan.segments[0];
        let g0 = s.emitter.position_m;
        let g = [g0[0] + 3.0, g0[1] - 1.0, g0[2]];
        let sigma = 0.01;
        for degree in [0, 1] {
            // the stages' unwrapping: against the previous residual (p = 0) or
            // the line through the two previous ones (p = 1)
            let mut e: Vec<f64> = Vec::new();
            for (j, link) in seg.iter().enumerate() {
                let r = model.phase_residual_turns(&link.sample, g);
                let x = match (degree, j) {
                    (_, 0) => r,
                    (0, _) | (_, 1) => e[j - 1],
                    _ => {
                        let (t1, t2) = (seg[j - 1].t_s, seg[j - 2].t_s);
                        e[j - 1] + (e[j - 1] - e[j - 2]) * (link.t_s - t1) / (t1 - t2)
                    }
                };
                e.push(if j == 0 { r } else { x + phase::wrap(r - x) });
            }
            let t: Vec<f64> = seg.iter().map(|l| l.t_s).collect();
            let model_n = NuisanceModel {
                degree,
                sigma_turns: sigma,
                phase_walk: 0.0,
                frequency_walk: 0.0,
            };
            let x = DMatrix::<f64>::from_fn(t.len(), degree + 1, |i, j| (t[i] - t[0]).powi(j as i32));
            let ln_det = (x.transpose() * &x).determinant().ln();
            let nu = (t.len() - degree - 1) as f64;
            for dof in [f64::INFINITY, 10.0] {
                let (mut past, mut all) = ([0.0], [0.0]);
                phase::add_log_likelihood(
                    &model,
                    &plan,
                    degree,
                    phase::PhaseNoise {
                        noise_dof: dof,
                        ..phase::PhaseNoise::known(sigma)
                    },
                    [&[g[0]], &[g[1]], &[g[2]]],
                    None,
                    &mut past,
                    &mut all,
                );
                let want = all[0];
                let mut chain = Chain::new(model_n);
                let mut track = Track::default();
                for (&t, &e) in t.iter().zip(&e) {
                    let g = chain.step(t);
                    track.update(&g, e);
                }
                let kf = chain.log_marginal_scaled(&track, dof).expect("determined");
                // the stages count the phase in radians: a Jacobian of 2 pi
                // per sample beyond the polynomial's
                let got = kf + 0.5 * ln_det - nu * std::f64::consts::TAU.ln();
                assert!(
                    (got - want).abs() < 1e-9 * want.abs().max(1.0),
                    "degree {degree}, noise_dof {dof}: {got} vs {want}"
                );
            }
        }
    }

    /// With phase and frequency wander the recursion is the dense flat-prior
    /// Gaussian marginal, to 1e-9, on even and uneven sample times.
    #[test]
    fn with_wander_it_is_the_dense_marginal() {
        for degree in [0, 1] {
            for (seed, gaps) in [(4, false), (5, true)] {
                for (pw, fw) in [(0.01, 0.0), (0.0, 0.002), (0.03, 0.001)] {
                    let (t, e) = data(30, seed, gaps);
                    let model = NuisanceModel {
                        degree,
                        sigma_turns: 0.02,
                        phase_walk: pw,
                        frequency_walk: fw,
                    };
                    let kf = marginal(model, &t, &e).expect("determined");
                    let d = dense(model, &t, &e);
                    assert!(
                        (kf - d).abs() < 1e-9 * d.abs().max(1.0),
                        "degree {degree} walks {pw} {fw} seed {seed}: {kf} vs {d}"
                    );
                }
            }
        }
    }

    /// The one-step prediction is the conditional mean of the next residual
    /// given the earlier ones (dense), so unwrapping against it is
    /// unwrapping against the model's best guess.
    #[test]
    fn the_prediction_is_the_conditional_mean() {
        let (t, e) = data(12, 7, true);
        let model = NuisanceModel {
            degree: 1,
            sigma_turns: 0.02,
            phase_walk: 0.01,
            frequency_walk: 0.001,
        };
        let mut chain = Chain::new(model);
        let mut track = Track::default();
        for k in 0..t.len() {
            let g = chain.step(t[k]);
            if let Some(pred) = chain.predicted(&track, &g) {
                // d/de_k of the dense marginal of e_1..e_k is zero at the
                // conditional mean: find it by the marginal's quadratic form
                let f = |v: f64| {
                    let mut ee = e[..k].to_vec();
                    ee.push(v);
                    dense(model, &t[..=k], &ee)
                };
                let h = 1e-3;
                let (lo, mid, hi) = (f(pred - h), f(pred), f(pred + h));
                let slope = (hi - lo) / (2.0 * h);
                let curv = (hi - 2.0 * mid + lo) / (h * h);
                assert!((slope / curv).abs() < 1e-6, "sample {k}: off by {}", slope / curv);
            }
            track.update(&g, e[k]);
        }
        assert!(chain.len() == t.len());
    }
}
