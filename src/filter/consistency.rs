//! The filter's check of itself: whether its data still fit its model
//! (issue 21).
//!
//! Two tests, both in the filter so the twin and the daemon share them:
//!
//! - **Silence** ([`silence_test`]): before a sample is assimilated, the
//!   evidence that it holds the receiver's noise alone (complex Gaussian
//!   at the floor the model puts under the signal, sigma = r a per part) is
//!   weighed against the evidence that it holds the signal, under the
//!   cloud's predictive. A silent sample is not assimilated: an emitter
//!   that pauses is not a weak emitter far away. The signal's density has
//!   room for fading (the model's relative sigma widened by
//!   [`FADING_REL_SD`]), so a shadowed sample is not taken for silence.
//! - **Dispersion** ([`Monitor::check`]): after a tick, the residuals of
//!   each receiver's last `window` samples at the posterior mean, the
//!   amplitude's standardised by the model's sigma and, when a phase stage
//!   is in force, the phase's about the stage's own per-receiver polynomial
//!   (the nuisance it marginalises). Their long-run variance (Bartlett
//!   kernel, so slowly varying misfit such as shadowing or a GNSS bias
//!   counts with its correlation) is about 1 when the data fit the model.
//!   The covariance the filter reports is multiplied by the largest
//!   dispersion over the directions the data inform, weighting each
//!   receiver's amplitude and phase by the information they carry there
//!   (a scalar quasi-likelihood sandwich); above [`INCONSISTENT`] the tick
//!   says `inconsistent`.
//!
//! The state ([`Monitor`]) is the window itself, serialisable with the
//! filter's.

use std::collections::VecDeque;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::model::measurement::{AmplitudeParts, MeasurementModel};
use crate::model::propagation::Vec3;

/// Above this dispersion (the covariance's inflation) a tick says
/// `inconsistent`: consistent data give about 1, with a spread of about
/// sqrt(4 lags / (3 window)) (0.4 at the defaults).
pub const INCONSISTENT: f64 = 4.0;

/// The relative amplitude sd the silence test allows a transmitting
/// emitter beyond the model's noise: about 3 dB of fading.
pub const FADING_REL_SD: f64 = 0.35;

/// The silence test's false-alarm level: a sample is silent only when a
/// signal as strong as the predictive's would have been this unlikely to
/// look as weak (and noise alone is the likelier reading).
pub const SILENCE_ALPHA: f64 = 1e-3;

/// At most this many particles (evenly strided) feed the silence test.
pub const SILENCE_PARTICLES: usize = 512;

/// Fewest samples of a receiver before its residuals are judged.
pub const MIN_SAMPLES: usize = 4;

/// Degrees of freedom the windows too short to judge alone (below
/// [`MIN_SAMPLES`]) must leave, pooled, after the fit's, for their
/// amplitude to be judged together (the first ticks of a run): the
/// chance that the model's own data read above [`INCONSISTENT`] is then
/// below 0.4 % (chi2_4 / 4 > 4).
pub const POOLED_DOF: usize = 4;

/// Fewest judged receivers for the receivers' disagreement to count in
/// the inflation ([`Judgement::inflate`]): with two, one score is minus
/// the other and the sandwich is one squared number.
pub const MIN_CLUSTERS: usize = 3;

/// A receiver's held-out samples are a signal after all once this many
/// consecutive ratios of their moduli stay within [`STEADY_LOG_RATIO`]:
/// noise alone is Rayleigh, whose consecutive draws differ by a log-ratio
/// of sd 0.9 (within 0.15 with a chance of 0.15, six in a row about
/// 1e-5), while a signal's
/// modulus moves by its relative noise.
pub const STEADY_RUN: u32 = 6;

/// |ln(m_k / m_(k-1))| of a steady modulus.
pub const STEADY_LOG_RATIO: f64 = 0.15;

/// A sample whose modulus lies this many of its likelihood's sd from the
/// prediction at every plausible particle is an outlier
/// ([`outlier_test`]): 6 sd of the model's noise happen once in 5e8
/// samples of data the model fits.
pub const OUTLIER_Z: f64 = 6.0;

/// The predictive weight within [`OUTLIER_Z`] below which a sample is an
/// outlier.
pub const OUTLIER_MASS: f64 = 1e-3;

/// Outliers are held out only while they are rare: fewer than one in
/// this many of a receiver's last samples (at most 64, at least one
/// allowed). More is the model failing (a fade, a wrong cloud), which the
/// check must see, not a hold-out hide.
pub const OUTLIER_RARITY: usize = 10;

/// Fewest samples in a receiver's window before its outliers are held out
/// (a young cloud's predictive is wide anyway).
pub const OUTLIER_MIN_WINDOW: usize = 8;

/// Particles besides the mean where the amplitude's fit is sought
/// (`Filter::best_fit`).
pub const FIT_CANDIDATES: usize = 64;

/// A receiver's window is dropped after this many ticks without a sample
/// (it left or was excluded; a sample held out as silent counts as one):
/// its old residuals no longer speak for the data the cloud follows.
pub const STALE_TICKS: u64 = 8;

/// How the filter checks itself.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ConsistencyConfig {
    /// Samples per receiver the dispersion looks back over; 0: no
    /// dispersion check (and no inflation).
    pub window: usize,
    /// Whether silent samples are held out.
    pub silence: bool,
}

impl ConsistencyConfig {
    /// Autocovariance lags of the long-run variance.
    pub fn lags(&self) -> usize {
        (self.window / 8).clamp(1, 32)
    }
}

/// One receiver's window of samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainWindow<P> {
    pub chain: u64,
    pub samples: VecDeque<P>,
    /// The [`Monitor::ticks`] count when its last sample came.
    #[serde(default)]
    pub last_tick: u64,
    /// The receiver's last 64 samples, newest in bit 0: 1 where the
    /// sample was held out as an outlier ([`outlier_test`]).
    #[serde(default)]
    pub outliers: u64,
}

/// The check's state: each receiver's last samples, and the open tick's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Monitor<P> {
    pub chains: Vec<ChainWindow<P>>,
    /// Samples of the open tick held out as silent.
    pub open_silent: u32,
    /// Ticks closed so far.
    #[serde(default)]
    pub ticks: u64,
    /// Per receiver, the run of samples held out as silent.
    #[serde(default)]
    pub held: Vec<HeldRun>,
    /// The receivers whose windows took a sample in the open tick, one
    /// entry a sample (so that a tick found silent can take them back).
    #[serde(default)]
    pub open_pushed: Vec<u64>,
    /// What the last judged tick added to the cloud's covariance (the
    /// inflated less the cloud's, positive semi-definite), and its factor:
    /// a tick with nothing to judge (no sample, all silent, degenerate)
    /// leaves the cloud as it stands, and the misfit found stands too.
    #[serde(default)]
    pub carry: Carry,
    /// Samples of the open tick held out as outliers.
    #[serde(default)]
    pub open_outliers: u32,
}

/// The inflation a tick without data carries over from the last check.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Carry {
    pub cov_m2: [[f64; 3]; 3],
    pub inflation: f64,
}

impl Carry {
    /// What `inflated` added to `cov`, and its factor.
    pub fn between(cov: &[[f64; 3]; 3], inflated: &[[f64; 3]; 3], inflation: f64) -> Self {
        let mut c = [[0.0; 3]; 3];
        for (i, row) in c.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = inflated[i][j] - cov[i][j];
            }
        }
        Self { cov_m2: c, inflation }
    }

    /// `cov` with the carried addition.
    pub fn apply(&self, cov: &mut [[f64; 3]; 3]) {
        for (row, add) in cov.iter_mut().zip(&self.cov_m2) {
            for (v, a) in row.iter_mut().zip(add) {
                *v += a;
            }
        }
    }
}

/// A receiver's consecutive samples held out as silent.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeldRun {
    pub chain: u64,
    /// The last one's modulus.
    pub modulus: f64,
    /// How many consecutive ratios were steady.
    pub steady: u32,
}

impl<P> Default for Monitor<P> {
    fn default() -> Self {
        Self {
            chains: Vec::new(),
            open_silent: 0,
            ticks: 0,
            held: Vec::new(),
            open_pushed: Vec::new(),
            carry: Carry::default(),
            open_outliers: 0,
        }
    }
}

/// One receiver's fit to the model at the estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReceiverConsistency {
    /// The receiver's phase chain (a stable hash of its id).
    pub chain: u64,
    /// Samples judged.
    pub samples: u32,
    /// Long-run variance of the standardised amplitude residuals (1: fits).
    pub amplitude: f64,
    /// The same for the phase about the stage's nuisance, when a phase
    /// stage is in force.
    pub phase: Option<f64>,
}

/// What the check found after a tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Consistency {
    /// The factor the reported covariance was multiplied by (at least 1).
    pub inflation: f64,
    /// Samples of this tick held out as silent.
    pub silent_samples: u32,
    pub receivers: Vec<ReceiverConsistency>,
}

impl<P: Copy> Monitor<P> {
    /// Keep an assimilated sample in its receiver's window.
    pub fn push(&mut self, chain: u64, s: P, window: usize) {
        if window == 0 {
            return;
        }
        let i = match self.chains.binary_search_by_key(&chain, |c| c.chain) {
            Ok(i) => i,
            Err(i) => {
                self.chains.insert(
                    i,
                    ChainWindow {
                        chain,
                        samples: VecDeque::with_capacity(window),
                        last_tick: self.ticks,
                        outliers: 0,
                    },
                );
                i
            }
        };
        self.chains[i].last_tick = self.ticks;
        let w = &mut self.chains[i].samples;
        if w.len() == window {
            w.pop_front();
        }
        w.push_back(s);
        self.open_pushed.push(chain);
    }

    /// The open tick was silent after all: take its samples back out of
    /// the windows (a full window does not get back the oldest sample it
    /// let go) and count them as held out.
    pub fn take_back_open(&mut self) {
        for chain in std::mem::take(&mut self.open_pushed) {
            if let Ok(i) = self.chains.binary_search_by_key(&chain, |c| c.chain) {
                self.chains[i].samples.pop_back();
            }
            self.open_silent += 1;
        }
        self.chains.retain(|c| !c.samples.is_empty());
    }

    /// A sample of receiver `chain` with modulus `m` was found silent:
    /// whether its run of silent samples has been steady for
    /// [`STEADY_RUN`] ratios (then it is a signal, to be assimilated).
    pub fn note_held(&mut self, chain: u64, m: f64) -> bool {
        match self.held.iter_mut().find(|h| h.chain == chain) {
            Some(h) => {
                let r = (m / h.modulus).ln().abs();
                h.steady = if r <= STEADY_LOG_RATIO { h.steady + 1 } else { 0 };
                h.modulus = m;
                h.steady >= STEADY_RUN
            }
            None => {
                self.held.push(HeldRun {
                    chain,
                    modulus: m,
                    steady: 0,
                });
                false
            }
        }
    }

    /// Whether receiver `chain` may have its next sample held out as an
    /// outlier: its window is long enough ([`OUTLIER_MIN_WINDOW`]), its
    /// previous sample was not held out, and few of its recent samples
    /// were ([`OUTLIER_RARITY`]). So a change the model does not explain
    /// (an emitter that moved, a receiver gone bad) hides one sample per
    /// receiver at most before it is weighed and judged.
    pub fn may_hold_outlier(&self, chain: u64) -> bool {
        self.chains.binary_search_by_key(&chain, |c| c.chain).is_ok_and(|i| {
            let c = &self.chains[i];
            let recent = c.samples.len().min(64);
            let mask = if recent == 64 { u64::MAX } else { (1u64 << recent) - 1 };
            let allowed = (recent / OUTLIER_RARITY).max(1);
            // never two in a row: a second misfit is the model's
            recent >= OUTLIER_MIN_WINDOW && c.outliers & 1 == 0 && ((c.outliers & mask).count_ones() as usize) < allowed
        })
    }

    /// Receiver `chain`'s last sample in its window.
    pub fn last_sample(&self, chain: u64) -> Option<P> {
        let i = self.chains.binary_search_by_key(&chain, |c| c.chain).ok()?;
        self.chains[i].samples.back().copied()
    }

    /// Receiver `chain`'s newest sample was (`true`) or was not held out as
    /// an outlier.
    pub fn note_outlier(&mut self, chain: u64, held: bool) {
        if let Ok(i) = self.chains.binary_search_by_key(&chain, |c| c.chain) {
            let c = &mut self.chains[i];
            c.outliers = (c.outliers << 1) | u64::from(held);
        }
    }

    /// A sample of receiver `chain` held the signal: its silent run ends.
    pub fn note_signal(&mut self, chain: u64) {
        self.held.retain(|h| h.chain != chain);
    }

    /// A receiver sent a sample the silence test held out: its window is
    /// not stale (a paused emitter keeps the evidence of its misfit).
    pub fn touch(&mut self, chain: u64) {
        if let Ok(i) = self.chains.binary_search_by_key(&chain, |c| c.chain) {
            self.chains[i].last_tick = self.ticks;
        }
    }

    /// A phase slip at `t_s` in receiver `chain`: its window keeps only
    /// the samples `keep` says are at or after it (a new unknown offset
    /// starts there).
    pub fn cut(&mut self, chain: u64, keep: impl Fn(&P) -> bool) {
        if let Ok(i) = self.chains.binary_search_by_key(&chain, |c| c.chain) {
            self.chains[i].samples.retain(|s| keep(s));
        }
    }

    /// Close a tick: drop the windows of receivers silent for more than
    /// [`STALE_TICKS`].
    pub fn close_tick(&mut self) {
        self.open_pushed.clear();
        self.ticks += 1;
        let now = self.ticks;
        self.chains.retain(|c| now - c.last_tick <= STALE_TICKS);
    }

    /// The sum of squared standardised amplitude residuals over every
    /// window at `pos` (infinite where the model has no amplitude there).
    pub fn amplitude_misfit<L: MeasurementModel<Prepared = P>>(
        &self,
        model: &L,
        pos: Vec3,
        log_amp: Option<f64>,
    ) -> f64 {
        let mut sum = 0.0;
        for s in self.chains.iter().flat_map(|c| c.samples.iter()) {
            match model.amplitude_parts(s, pos, log_amp) {
                Some(a) => sum += a.residual().powi(2),
                None => return f64::INFINITY,
            }
        }
        if sum.is_finite() {
            sum
        } else {
            f64::INFINITY
        }
    }

    /// The dispersion of every window at position `pos` (log-amplitude
    /// `log_amp` when it is a state), with the phase judged about a
    /// polynomial of `phase_degree` per receiver (a phase stage in force)
    /// whose sample sigma is `sigma_turns`.
    pub fn check<L: MeasurementModel<Prepared = P>>(
        &self,
        model: &L,
        lags: usize,
        pos: Vec3,
        log_amp: Option<f64>,
        phase: Option<PhaseJudged>,
    ) -> Judgement {
        let mut info = Matrix3::<f64>::zeros();
        let mut weighted = Matrix3::<f64>::zeros();
        let mut out = Vec::with_capacity(self.chains.len());
        let mut scores = Vec::with_capacity(self.chains.len());
        // the windows too short to judge alone, judged together
        let (mut short_sq, mut short_n, mut short_j) = (0.0, 0usize, Matrix3::<f64>::zeros());
        // and, until they can be, with the fading they may carry
        let mut short_allowance = Matrix3::<f64>::zeros();
        for c in &self.chains {
            let n = c.samples.len();
            if n < MIN_SAMPLES {
                for s in &c.samples {
                    if let Some(a) = model.amplitude_parts(s, pos, log_amp) {
                        let g = Vector3::from(a.grad_ln_amplitude) / a.rel_sd;
                        short_sq += a.residual().powi(2);
                        short_n += 1;
                        short_j += g * g.transpose();
                        short_allowance += g * g.transpose() * (1.0 + (FADING_REL_SD / a.rel_sd).powi(2));
                    }
                }
                continue;
            }
            let mut z = Vec::with_capacity(n);
            let mut ja = Matrix3::zeros();
            let mut score = Vector3::zeros();
            for s in &c.samples {
                let Some(a) = model.amplitude_parts(s, pos, log_amp) else {
                    continue;
                };
                z.push(a.residual());
                let g = Vector3::from(a.grad_ln_amplitude) / a.rel_sd;
                ja += g * g.transpose();
                score += g * a.residual();
            }
            if z.len() < MIN_SAMPLES {
                continue;
            }
            let phi_a = long_run_variance(&z, 0, lags);
            info += ja;
            weighted += ja * phi_a;
            let phi_p = phase.and_then(|ph| {
                let (phi, jp, gp) = phase_dispersion(model, c.samples.iter(), pos, ph, lags)?;
                info += jp;
                weighted += jp * phi;
                score += gp;
                Some(phi)
            });
            if score.iter().all(|v| v.is_finite()) {
                scores.push(score);
            }
            out.push(ReceiverConsistency {
                chain: c.chain,
                samples: n as u32,
                amplitude: phi_a,
                phase: phi_p,
            });
        }
        // their plain variance about the fit, less the position's (and the
        // strength's) degrees of freedom, once POOLED_DOF are left: the
        // first ticks, before any window is long enough, are judged too
        let spent = 3 + usize::from(log_amp.is_some());
        let (mut unchecked_info, mut allowance) = (Matrix3::zeros(), Matrix3::zeros());
        if short_n >= spent + POOLED_DOF && short_sq.is_finite() {
            let phi = short_sq / (short_n - spent) as f64;
            info += short_j;
            weighted += short_j * phi;
        } else if short_n > 0 {
            // too few to judge (the first tick of a run): what they say is
            // trusted only as far as the fading the silence test allows
            unchecked_info = short_j;
            allowance = short_allowance;
        }
        Judgement {
            info,
            weighted,
            unchecked_info,
            allowance,
            scores,
            receivers: out,
        }
    }
}

/// How the phase is judged: about a polynomial of `degree` in time per
/// segment of a chain (a gap above `max_gap_s` starts a new one, as it
/// starts a new unknown offset in the phase stages), in units of the
/// sample's phase sigma `sigma_turns`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseJudged {
    pub degree: usize,
    pub sigma_turns: f64,
    pub max_gap_s: f64,
    /// The oscillators' wander the stage models: with it, the residuals,
    /// the polynomial and the gradients are whitened by each segment's
    /// whole noise covariance (white plus wander) before the projection.
    pub wander: crate::filter::phase::Wander,
}

/// The dispersions of a tick's windows, and the information they weigh.
#[derive(Debug, Clone, PartialEq)]
pub struct Judgement {
    /// The windows' information J about the position (1/m^2).
    pub info: Matrix3<f64>,
    /// The same with each receiver's amplitude and phase weighted by their
    /// dispersion: K = sum phi_s J_s.
    pub weighted: Matrix3<f64>,
    /// The information J_u of the samples too few to be judged yet
    /// (below [`MIN_SAMPLES`] per receiver and [`POOLED_DOF`] pooled).
    pub unchecked_info: Matrix3<f64>,
    /// J_u weighted by the fading those samples may carry unseen,
    /// sum (1 + (F / r)^2) J_s with F = [`FADING_REL_SD`]: the covariance
    /// allows for it (added to K and J), the status does not (it is no
    /// evidence of misfit).
    pub allowance: Matrix3<f64>,
    /// Each judged receiver's score g_s: the gradient of its window's
    /// log-likelihood at the judged position (1/m).
    pub scores: Vec<Vector3<f64>>,
    pub receivers: Vec<ReceiverConsistency>,
}

impl Judgement {
    /// The covariance `cov` inflated along each of its principal axes u
    /// by the dispersion the data show there, and the largest factor
    /// applied. The factor is the larger of two readings, never below 1:
    ///
    /// - each receiver's own dispersion, u' K u / u' J u (noise that is
    ///   correlated in time or larger than modelled);
    /// - the receivers' disagreement: the receiver-clustered sandwich
    ///   J^+ G J^+ over J^+ along u, G = sum g_s g_s' (Liang & Zeger
    ///   1986), times S / (S - 1) for S receivers (the scores sum to about
    ///   zero at the fit, which takes one receiver's worth), with at
    ///   least [`MIN_CLUSTERS`] receivers. A bias that bends each
    ///   receiver's data its own way (a ground reflection, shadowing) is
    ///   absorbed by the position and leaves every receiver's residuals
    ///   white; it shows as receivers that pull apart.
    ///
    /// 1 where the windows carry no information (below 1e-9 of J's largest
    /// along any axis). Samples not yet judged count with their
    /// [`Judgement::allowance`].
    pub fn inflate(&self, cov: &[[f64; 3]; 3]) -> ([[f64; 3]; 3], f64) {
        self.inflate_by(cov, true)
    }

    /// The largest factor [`Judgement::inflate`] finds in the judged
    /// samples alone: the data's misfit, which the status reads.
    pub fn misfit(&self, cov: &[[f64; 3]; 3]) -> f64 {
        self.inflate_by(cov, false).1
    }

    /// The largest dispersion of one receiver's own residuals (amplitude
    /// or phase), 0 when none was judged.
    pub fn worst_receiver(&self) -> f64 {
        self.receivers
            .iter()
            .map(|r| r.amplitude.max(r.phase.unwrap_or(0.0)))
            .fold(0.0, f64::max)
    }

    fn inflate_by(&self, cov: &[[f64; 3]; 3], allowance: bool) -> ([[f64; 3]; 3], f64) {
        let (info, weighted) = if allowance {
            (self.info + self.unchecked_info, self.weighted + self.allowance)
        } else {
            (self.info, self.weighted)
        };
        let top_total = info.symmetric_eigen().eigenvalues.max();
        let p = Matrix3::from_fn(|i, j| cov[i][j]);
        let eig = ((p + p.transpose()) * 0.5).symmetric_eigen();
        let info_eig = self.info.symmetric_eigen();
        let top_info = info_eig.eigenvalues.max();
        // J's pseudo-inverse over the directions it informs
        let mut j_plus = Matrix3::zeros();
        for (i, &l) in info_eig.eigenvalues.iter().enumerate() {
            if top_info > 0.0 && l > 1e-9 * top_info {
                let v = info_eig.eigenvectors.column(i).into_owned();
                j_plus += v * v.transpose() / l;
            }
        }
        let clusters = self.scores.len();
        let mut out = Matrix3::zeros();
        let mut largest: f64 = 1.0;
        for (i, &var) in eig.eigenvalues.iter().enumerate() {
            let u = eig.eigenvectors.column(i).into_owned();
            let j = (u.transpose() * info * u)[(0, 0)];
            let k = (u.transpose() * weighted * u)[(0, 0)];
            let informed = top_total > 0.0 && j > 1e-9 * top_total;
            let mut f = if informed && k.is_finite() {
                (k / j).max(1.0)
            } else {
                1.0
            };
            let judged = top_info > 0.0 && (u.transpose() * self.info * u)[(0, 0)] > 1e-9 * top_info;
            if judged && clusters >= MIN_CLUSTERS {
                let c = j_plus * u;
                let model = u.dot(&c);
                let meat: f64 = self.scores.iter().map(|g| g.dot(&c).powi(2)).sum();
                let sandwich = meat * clusters as f64 / (clusters - 1) as f64;
                if model > 0.0 && sandwich.is_finite() {
                    f = f.max(sandwich / model);
                }
            }
            if var > 0.0 {
                largest = largest.max(f);
            }
            out += u * u.transpose() * (var.max(0.0) * f);
        }
        let mut c = [[0.0; 3]; 3];
        for (i, row) in c.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = 0.5 * (out[(i, j)] + out[(j, i)]);
            }
        }
        (c, largest)
    }
}

/// Long-run variance of standardised residuals `z` about zero (their bias
/// counts as misfit), `dof` of them spent on a fit: Bartlett weights over
/// `lags` autocovariances (Newey & West 1987), never below a tenth of the
/// plain variance.
pub fn long_run_variance(z: &[f64], dof: usize, lags: usize) -> f64 {
    let n = z.len();
    if n <= dof {
        return 1.0;
    }
    let lags = lags.min(n / 4);
    let scale = 1.0 / (n - dof) as f64;
    let g0: f64 = z.iter().map(|v| v * v).sum::<f64>() * scale;
    let mut lrv = g0;
    for l in 1..=lags.min(n - 1) {
        let g: f64 = z[l..].iter().zip(z).map(|(a, b)| a * b).sum::<f64>() * scale;
        lrv += 2.0 * (1.0 - l as f64 / (lags + 1) as f64) * g;
    }
    lrv.max(0.1 * g0)
}

/// The phase's dispersion and information over one receiver's window: the
/// residual turns at `pos`, unwrapped in time, less their least-squares
/// polynomial of `degree` in time, over `sigma` turns; the information of
/// the phase's gradient after the same projection. `None` when the window
/// is too short or has no phase.
fn phase_dispersion<'a, P: 'a + Copy, L: MeasurementModel<Prepared = P>>(
    model: &L,
    samples: impl Iterator<Item = &'a P>,
    pos: Vec3,
    ph: PhaseJudged,
    lags: usize,
) -> Option<(f64, Matrix3<f64>, Vector3<f64>)> {
    let (degree, sigma) = (ph.degree, ph.sigma_turns);
    let mut t = Vec::new();
    let mut r = Vec::new();
    let mut g: Vec<[f64; 3]> = Vec::new();
    let mut prev: Option<f64> = None;
    for s in samples {
        let grad = model.phase_gradient_turns(s, pos)?;
        let mut x = model.phase_residual_turns(s, pos);
        if let Some(p) = prev {
            x += (p - x).round();
        }
        prev = Some(x);
        t.push(model.sample_time(s));
        r.push(x);
        g.push(grad);
    }
    let n = t.len();
    let k = degree + 1;
    // segments: a gap starts a new unknown offset; each segment's own
    // polynomial is projected out (a segment of at most k samples whole)
    let mut segments: Vec<(usize, usize)> = Vec::new();
    let mut start = 0;
    for i in 1..=n {
        if i == n || t[i] - t[i - 1] > ph.max_gap_s {
            segments.push((start, i));
            start = i;
        }
    }
    let free: usize = segments.iter().map(|&(a, b)| (b - a).min(k)).sum();
    if n < MIN_SAMPLES.max(free + 2) {
        return None;
    }
    if !ph.wander.is_none() {
        return whitened_phase_dispersion(&t, &r, &g, &segments, free, ph, lags);
    }
    let q = column_basis(segment_polynomials(&t, &segments, k));
    let project = |v: &nalgebra::DVector<f64>| v - &q * (q.transpose() * v);
    let e = project(&nalgebra::DVector::from_vec(r));
    let z: Vec<f64> = e.iter().map(|v| v / sigma).collect();
    let phi = long_run_variance(&z, free, lags);
    let mut j = Matrix3::zeros();
    let cols: Vec<nalgebra::DVector<f64>> = (0..3)
        .map(|a| project(&nalgebra::DVector::from_iterator(n, g.iter().map(|v| v[a] / sigma))))
        .collect();
    for a in 0..3 {
        for b in 0..3 {
            j[(a, b)] = cols[a].dot(&cols[b]);
        }
    }
    let zv = nalgebra::DVector::from_vec(z);
    let score = Vector3::from_fn(|a, _| cols[a].dot(&zv));
    Some((phi, j, score))
}

/// The polynomials of degree `k - 1` in time of each segment (a column
/// each, zero outside it), scaled to the segment's span about its mean
/// time; a segment of fewer than `k` samples takes as many columns.
fn segment_polynomials(t: &[f64], segments: &[(usize, usize)], k: usize) -> nalgebra::DMatrix<f64> {
    let mut x = nalgebra::DMatrix::<f64>::zeros(t.len(), k * segments.len());
    for (g, &(a, b)) in segments.iter().enumerate() {
        let t0 = t[a..b].iter().sum::<f64>() / (b - a) as f64;
        let span = t[a..b].iter().map(|v| (v - t0).abs()).fold(0.0, f64::max).max(1e-12);
        for i in a..b {
            for p in 0..k.min(b - a) {
                x[(i, g * k + p)] = ((t[i] - t0) / span).powi(p as i32);
            }
        }
    }
    x
}

/// An orthonormal basis of the columns of `x` in use (a short segment's
/// unused columns are zero): the thin SVD's left vectors of nonzero weight.
fn column_basis(x: nalgebra::DMatrix<f64>) -> nalgebra::DMatrix<f64> {
    let svd = x.svd(true, false);
    let u = svd.u.expect("asked for u");
    let top = svd.singular_values.max();
    let keep: Vec<usize> = (0..svd.singular_values.len())
        .filter(|&i| svd.singular_values[i] > 1e-9 * top)
        .collect();
    u.select_columns(&keep)
}

/// [`phase_dispersion`] under a stage with wander: each segment's
/// residuals, polynomial and gradients whitened by the Cholesky factor of
/// its noise covariance sigma^2 I + Sigma_w (Sigma_w the wander's, which
/// starts at 0 at the segment's first sample, as in
/// [`crate::filter::nuisance`]), then projected off the whitened
/// polynomial. On the model's own data the result is white of unit
/// variance, as the plain form's is without wander.
fn whitened_phase_dispersion(
    t: &[f64],
    r: &[f64],
    g: &[[f64; 3]],
    segments: &[(usize, usize)],
    free: usize,
    ph: PhaseJudged,
    lags: usize,
) -> Option<(f64, Matrix3<f64>, Vector3<f64>)> {
    use nalgebra::{DMatrix, DVector};
    let n = t.len();
    let k = ph.degree + 1;
    let (qp, qf) = (ph.wander.phase_walk.powi(2), ph.wander.frequency_walk.powi(2));
    let mut cov = DMatrix::<f64>::zeros(n, n);
    for &(a, b) in segments {
        for i in a..b {
            for j in a..b {
                let (u, v) = (t[i] - t[a], t[j] - t[a]);
                let m = u.min(v);
                cov[(i, j)] = qp * m + qf * (m * m * u.max(v) / 2.0 - m.powi(3) / 6.0);
            }
            cov[(i, i)] += ph.sigma_turns.powi(2);
        }
    }
    let chol = cov.cholesky()?;
    let white = |v: DVector<f64>| chol.l().solve_lower_triangular(&v).expect("a nonsingular factor");
    let x = segment_polynomials(t, segments, k);
    let xw = DMatrix::from_columns(
        &(0..x.ncols())
            .map(|c| white(x.column(c).into_owned()))
            .collect::<Vec<_>>(),
    );
    let q = column_basis(xw);
    let project = |v: DVector<f64>| &v - &q * (q.transpose() * &v);
    let zv = project(white(DVector::from_column_slice(r)));
    let z: Vec<f64> = zv.iter().copied().collect();
    let phi = long_run_variance(&z, free, lags);
    let cols: Vec<DVector<f64>> = (0..3)
        .map(|a| project(white(DVector::from_iterator(n, g.iter().map(|v| v[a])))))
        .collect();
    let j = Matrix3::from_fn(|a, b| cols[a].dot(&cols[b]));
    let score = Vector3::from_fn(|a, _| cols[a].dot(&zv));
    Some((phi, j, score))
}

/// A receiver's sample fits when at least half the predictive weight puts
/// its modulus within this many sd: an outlier is held out only after a
/// sample that fits (interference hits single samples; a fade, a ground
/// null or a wrong cloud bend their neighbours too).
pub const NEIGHBOUR_Z: f64 = 3.0;

/// Whether at least half the predictive weight puts the sample's modulus
/// within [`NEIGHBOUR_Z`] sd (`parts`, `logw` as in [`outlier_test`]).
pub fn fits(parts: &[AmplitudeParts], logw: &[f64]) -> bool {
    predictive_share_within(parts, logw, NEIGHBOUR_Z).is_some_and(|share| share >= 0.5)
}

/// The predictive weight's share that puts the modulus within `z` sd.
fn predictive_share_within(parts: &[AmplitudeParts], logw: &[f64], z: f64) -> Option<f64> {
    let max = logw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if parts.is_empty() || !max.is_finite() {
        return None;
    }
    let (mut inside, mut total) = (0.0, 0.0);
    for (a, &lw) in parts.iter().zip(logw) {
        let r = a.residual();
        if !r.is_finite() {
            continue;
        }
        let w = (lw - max).exp();
        total += w;
        if r.abs() <= z {
            inside += w;
        }
    }
    (total > 0.0).then(|| inside / total)
}

/// Whether a sample's modulus is an outlier under the cloud's predictive:
/// `parts` are its [`AmplitudeParts`] at some of the particles, `logw`
/// their log-weights. An outlier when less than [`OUTLIER_MASS`] of the
/// weight predicts it within [`OUTLIER_Z`] of the likelihood's sd
/// (interference, a spike): the limit of a likelihood with a broad
/// outlier component, which would weigh it as nearly uninformative.
pub fn outlier_test(parts: &[AmplitudeParts], logw: &[f64]) -> bool {
    predictive_share_within(parts, logw, OUTLIER_Z).is_some_and(|share| share < OUTLIER_MASS)
}

/// Whether a sample holds the receiver's noise alone, under the cloud's
/// predictive: `parts` are the sample's [`AmplitudeParts`] at some of the
/// particles, `logw` their log-weights. Silent when noise alone is the
/// likelier reading *and* a signal as strong as the predictive's would
/// look this weak with probability above [`SILENCE_ALPHA`] only by noise
/// (its floor's chi-square survival).
pub fn silence_test(parts: &[AmplitudeParts], logw: &[f64]) -> bool {
    let max = logw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if parts.is_empty() || !max.is_finite() {
        return false;
    }
    let (mut noise, mut signal, mut survival, mut total) = (0.0, 0.0, 0.0, 0.0);
    let mut ln = Vec::with_capacity(parts.len() * 2);
    for (a, &lw) in parts.iter().zip(logw) {
        let m = a.modulus_raw;
        let s0 = a.floor_sigma;
        if !(m.is_finite() && s0 > 0.0 && a.predicted > 0.0) {
            continue;
        }
        // noise alone: Rayleigh(|y|; sigma0)
        let t = m * m / (s0 * s0);
        let l0 = (m / (s0 * s0)).ln() - 0.5 * t;
        // the signal, with room for fading
        let sd = (a.rel_sd * a.rel_sd + FADING_REL_SD * FADING_REL_SD).sqrt() * a.predicted;
        let zq = (a.modulus - a.predicted) / sd;
        let l1 = -0.5 * zq * zq - sd.ln() - 0.5 * (std::f64::consts::TAU).ln();
        ln.push((lw - max, l0, l1));
        let w = (lw - max).exp();
        survival += w * (-0.5 * t).exp();
        total += w;
    }
    if ln.is_empty() || total <= 0.0 {
        return false;
    }
    let top0 = ln.iter().map(|x| x.0 + x.1).fold(f64::NEG_INFINITY, f64::max);
    let top1 = ln.iter().map(|x| x.0 + x.2).fold(f64::NEG_INFINITY, f64::max);
    for &(w, l0, l1) in &ln {
        noise += (w + l0 - top0).exp();
        signal += (w + l1 - top1).exp();
    }
    let log_ratio = (top0 + noise.ln()) - (top1 + signal.ln());
    log_ratio > 0.0 && survival / total > SILENCE_ALPHA
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn normals(n: usize, seed: u64) -> Vec<f64> {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
    }

    /// White standard normals have a long-run variance near 1; an AR(1)
    /// with coefficient rho near (1 + rho) / (1 - rho) (less the
    /// Bartlett kernel's bias); a bias of b adds about b^2 (times the lags'
    /// weight, as a constant is fully correlated).
    #[test]
    fn long_run_variance_sees_correlation_and_bias() {
        let lags = 32;
        let mut white = Vec::new();
        for seed in 0..200 {
            white.push(long_run_variance(&normals(256, seed), 0, lags));
        }
        let mean = white.iter().sum::<f64>() / white.len() as f64;
        assert!((mean - 1.0).abs() < 0.15, "white: {mean}");
        let rho: f64 = 0.8;
        let mut ar = Vec::new();
        for seed in 0..200 {
            let e = normals(256, seed);
            let mut x = 0.0;
            let z: Vec<f64> = e
                .iter()
                .map(|v| {
                    x = rho * x + (1.0 - rho * rho).sqrt() * v;
                    x
                })
                .collect();
            ar.push(long_run_variance(&z, 0, lags));
        }
        let mean = ar.iter().sum::<f64>() / ar.len() as f64;
        let want = (1.0 + rho) / (1.0 - rho);
        assert!(mean > 0.6 * want && mean < 1.1 * want, "ar(1): {mean} vs {want}");
        let biased: Vec<f64> = normals(256, 7).iter().map(|v| v + 2.0).collect();
        assert!(long_run_variance(&biased, 0, lags) > 20.0);
    }

    /// One source with dispersion 9 carries all the information along x,
    /// another with 1 along y: x's variance grows 9-fold, y's not, z (no
    /// information) not; along a diagonal axis the shares mix.
    #[test]
    fn inflation_follows_the_information_axis_by_axis() {
        let jx = Matrix3::from_diagonal(&Vector3::new(4.0, 0.0, 0.0));
        let jy = Matrix3::from_diagonal(&Vector3::new(0.0, 1.0, 0.0));
        let j = Judgement {
            info: jx + jy,
            weighted: jx * 9.0 + jy,
            unchecked_info: Matrix3::zeros(),
            allowance: Matrix3::zeros(),
            scores: Vec::new(),
            receivers: Vec::new(),
        };
        let (c, top) = j.inflate(&[[2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 5.0]]);
        assert!((c[0][0] - 18.0).abs() < 1e-9 && (c[1][1] - 3.0).abs() < 1e-9 && (c[2][2] - 5.0).abs() < 1e-9);
        assert!((top - 9.0).abs() < 1e-9, "{top}");
        // principal axes along (1, 1)/sqrt 2 and (1, -1)/sqrt 2 with equal information per axis of J
        let j = Judgement {
            info: Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 0.0)),
            weighted: Matrix3::from_diagonal(&Vector3::new(9.0, 1.0, 0.0)),
            unchecked_info: Matrix3::zeros(),
            allowance: Matrix3::zeros(),
            scores: Vec::new(),
            receivers: Vec::new(),
        };
        let (c, top) = j.inflate(&[[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 0.0]]);
        // each diagonal axis sees (9 + 1) / 2 = 5: the covariance 5-fold
        assert!((top - 5.0).abs() < 1e-9, "{top}");
        assert!((c[0][0] - 10.0).abs() < 1e-9 && (c[0][1] - 5.0).abs() < 1e-9, "{c:?}");
        let none = Judgement {
            info: Matrix3::zeros(),
            weighted: Matrix3::zeros(),
            unchecked_info: Matrix3::zeros(),
            allowance: Matrix3::zeros(),
            scores: Vec::new(),
            receivers: Vec::new(),
        };
        assert_eq!(
            none.inflate(&[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).1,
            1.0
        );
    }

    /// Receivers that pull apart: two of three scores opposite along x, a
    /// sandwich a^2 times the model's there; along y and z nothing. Fewer
    /// than [`MIN_CLUSTERS`] receivers: not read.
    #[test]
    fn receivers_that_disagree_inflate_along_their_disagreement() {
        let a = 3.0;
        let j = Judgement {
            info: Matrix3::identity() * 3.0,
            weighted: Matrix3::identity() * 3.0,
            unchecked_info: Matrix3::zeros(),
            allowance: Matrix3::zeros(),
            scores: vec![Vector3::new(a, 0.0, 0.0), Vector3::new(-a, 0.0, 0.0), Vector3::zeros()],
            receivers: Vec::new(),
        };
        let (c, top) = j.inflate(&[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]]);
        assert!((top - a * a).abs() < 1e-9, "{top}");
        assert!((c[0][0] - a * a).abs() < 1e-9 && (c[1][1] - 2.0).abs() < 1e-9 && (c[2][2] - 3.0).abs() < 1e-9);
        let two = Judgement {
            scores: j.scores[..2].to_vec(),
            ..j.clone()
        };
        assert_eq!(two.inflate(&[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]]).1, 1.0);
    }

    /// Scores as the model makes them (g_s ~ N(0, J_s), then taken at the
    /// joint fit: g_s - J_s J^-1 sum g), four receivers of equal
    /// information: the sandwich reads about 1 on average along any axis
    /// (the S / (S - 1) correction: chi2_3 / 3 exactly for equal
    /// information), and above [`INCONSISTENT`] about 0.7 % of the time.
    #[test]
    fn the_receivers_sandwich_reads_one_on_the_models_scores() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
        let js = Matrix3::from_diagonal(&Vector3::new(4.0, 1.0, 0.25));
        let jall = js * 4.0;
        let jinv = jall.try_inverse().unwrap();
        let (mut sum, mut above, runs) = (0.0, 0, 4000);
        for _ in 0..runs {
            let raw: Vec<Vector3<f64>> = (0..4)
                .map(|_| {
                    let n = Vector3::from_fn(|_, _| StandardNormal.sample(&mut rng));
                    Vector3::new(2.0 * n[0], n[1], 0.5 * n[2])
                })
                .collect();
            let total: Vector3<f64> = raw.iter().sum();
            let scores = raw.iter().map(|g| g - js * (jinv * total)).collect();
            let j = Judgement {
                info: jall,
                weighted: jall,
                unchecked_info: Matrix3::zeros(),
                allowance: Matrix3::zeros(),
                scores,
                receivers: Vec::new(),
            };
            // one axis: x alone
            let (c, _) = j.inflate(&[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]]);
            // max(1, ratio): compare the ratio's mean through the inflated
            // variance, which is at least the model's
            sum += c[0][0];
            above += usize::from(c[0][0] > INCONSISTENT);
        }
        let mean = sum / runs as f64;
        // the ratio is chi2_3 / 3 here: E max(1, chi2_3 / 3) = 1.308
        assert!((mean - 1.308).abs() < 0.06, "mean of max(1, ratio): {mean}");
        assert!(above < runs / 50, "{above} of {runs} above {INCONSISTENT}");
    }

    /// A receiver that stops sending loses its window after
    /// [`STALE_TICKS`] ticks; one that keeps sending keeps its last
    /// `window` samples.
    #[test]
    fn windows_are_bounded_and_stale_ones_dropped() {
        let mut m = Monitor::<u32>::default();
        for t in 0..40u32 {
            m.push(1, t, 16);
            if t < 4 {
                m.push(2, t, 16);
            }
            m.close_tick();
            let has_two = m.chains.iter().any(|c| c.chain == 2);
            assert_eq!(has_two, u64::from(t) < 3 + STALE_TICKS, "tick {t}");
        }
        assert_eq!(m.chains.len(), 1);
        assert_eq!(
            m.chains[0].samples.iter().copied().collect::<Vec<_>>(),
            (24..40).collect::<Vec<_>>()
        );
    }

    fn parts(modulus: f64, predicted: f64, r: f64) -> AmplitudeParts {
        AmplitudeParts {
            modulus_raw: modulus,
            modulus,
            predicted,
            floor_sigma: r * predicted,
            rel_sd: r,
            grad_ln_amplitude: [0.0; 3],
        }
    }

    /// A modulus 20 sd from the prediction at every particle is an
    /// outlier; one 3 sd off is not, nor one that half the cloud predicts;
    /// `fits` takes the sample within 3 sd at half the weight.
    #[test]
    fn outliers_are_far_from_every_plausible_prediction() {
        let r = 0.05;
        let w = vec![0.0; 4];
        let at = |m: f64| vec![parts(m, 1.0, r); 4];
        assert!(outlier_test(&at(2.0), &w));
        assert!(outlier_test(&at(0.5), &w));
        assert!(!outlier_test(&at(1.15), &w));
        let half = vec![
            parts(2.0, 1.0, r),
            parts(2.0, 1.0, r),
            parts(2.0, 2.0, r),
            parts(2.0, 2.0, r),
        ];
        assert!(!outlier_test(&half, &w));
        // the weight counts: a light particle that predicts it does not save it
        let light = vec![parts(2.0, 1.0, r), parts(2.0, 2.0, r)];
        assert!(outlier_test(&light, &[0.0, -20.0]));
        assert!(fits(&at(1.1), &w) && !fits(&at(1.2), &w) && fits(&half, &w));
        assert!(!fits(&at(2.0), &w));
    }

    /// At 5 % noise: the signal, and a 6 dB fade of it, are not silence;
    /// the noise floor's own draws are, at a cloud that predicts the signal.
    #[test]
    fn silence_is_noise_at_the_predicted_floor_and_a_fade_is_not() {
        let r = 0.05;
        let w = [0.0; 1];
        assert!(!silence_test(&[parts(1.0, 1.0, r)], &w));
        assert!(!silence_test(&[parts(0.5, 1.0, r)], &w));
        assert!(!silence_test(&[parts(0.25, 1.0, r)], &w));
        // |noise| / sigma0 is Rayleigh: 1.25 on average
        assert!(silence_test(&[parts(1.25 * r, 1.0, r)], &w));
        assert!(silence_test(&[parts(2.5 * r, 1.0, r)], &w));
        // at 20 % noise a 3 dB fade is still a signal
        assert!(!silence_test(&[parts(0.7, 1.0, 0.2)], &w));
        assert!(silence_test(&[parts(0.25, 1.0, 0.2)], &w));
    }

    /// A receiver's phase with a Wiener wander (0.02 turns per sqrt(s)) and
    /// white noise at the stage's sigma, at the truth: judged about the
    /// offset alone it reads far above 1; whitened by the wander it models
    /// (the same level), it reads 1 within its spread (mean of 40 windows
    /// of 128 samples).
    #[test]
    fn a_modelled_wander_is_not_misfit() {
        use crate::filter::phase::Wander;
        use crate::model::measurement::{EmitterModel, MeasurementModel, Observation};
        use crate::model::scenario::Scenario;
        let s = Scenario::paper();
        let model = EmitterModel::from_scenario(&s);
        let truth = s.truth();
        let g = s.emitter.position_m;
        let judged = |wander: Wander| PhaseJudged {
            degree: 0,
            sigma_turns: 0.008,
            max_gap_s: 1.5,
            wander,
        };
        let walk = Wander {
            phase_walk: 0.02,
            frequency_walk: 0.0,
        };
        let (mut plain, mut whitened) = (Vec::new(), Vec::new());
        for seed in 0..40 {
            let a = normals(128, 1000 + seed);
            let b = normals(128, 2000 + seed);
            let mut psi = 0.0;
            let samples: Vec<_> = (0..128)
                .map(|k| {
                    let t = f64::from(k + 1);
                    let (rx, r) = truth.received(1, t);
                    psi += 0.02 * a[k as usize];
                    let turn = psi + 0.008 * b[k as usize];
                    model.prepare(&Observation {
                        receiver: s.receivers[1].id.clone(),
                        seq: k as u64,
                        t_s: t,
                        rx,
                        value: r.complex() * num_complex::Complex64::from_polar(1.0, std::f64::consts::TAU * turn),
                        noise_sigma: None,
                    })
                })
                .collect();
            let read = |w| {
                phase_dispersion(&model, samples.iter(), g, judged(w), 16)
                    .expect("judged")
                    .0
            };
            plain.push(read(Wander::default()));
            whitened.push(read(walk));
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!(mean(&plain) > 4.0, "plain: {}", mean(&plain));
        assert!((mean(&whitened) - 1.0).abs() < 0.2, "whitened: {}", mean(&whitened));
    }
}
