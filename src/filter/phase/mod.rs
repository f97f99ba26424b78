//! The phase stages: coarse-to-fine use of the carrier phase of complex
//! samples with an unknown constant phase (and optionally frequency) offset
//! per receiver, without the once-per-wavelength ripple of Eq. 8
//! (docs/MODEL.md, "Phase-aided localization").
//!
//! **The model of a stage.** For one receiver's chain of samples k = 1..n,
//! the wrapped residual r_k = wrap(phi_obs,k - phi(G, t_k)) in turns is
//! unwrapped against a polynomial extrapolation of degree p of the residuals
//! before it (p = 0: the previous residual; p = 1: the line through the two
//! previous ones):
//!
//!   e_k = x_k + wrap(r_k - x_k),  x_k the extrapolation of e_{k-1}, e_{k-2}.
//!
//! This is correct while the (p+1)-th difference of the residual stays below
//! half a turn, which is what the stage's lock test asks of the cloud. With
//! phase noise n_k ~ N(0, sigma^2) independent between samples, the
//! residuals are e_k = c_0 + c_1 t_k + n_k (c_1 = 0 for p = 0) with the
//! offsets unknown, and the stage's log-likelihood is that of e with the
//! polynomial marginalised under a flat prior:
//!
//!   l(G) = -RSS_p(e) / (2 sigma^2) - (n - p - 1) ln(sqrt(2 pi) sigma),
//!
//! RSS_p the residual sum of squares after a least-squares fit of the
//! degree-p polynomial in t. This equals the Gaussian log-density of the
//! (p+1)-th differences of the phases with their true (banded, correlated)
//! covariance sigma^2 D D' (D the difference operator): D'(D D')^-1 D is the
//! projector onto the complement of the polynomials, so
//! y'(sigma^2 D D')^-1 y = RSS_p / sigma^2. emloc uses this whitened form:
//! three running sums per particle and chain instead of a banded solve.
//!
//! - [`Stage::SecondDifference`] (p = 1): survives a constant phase and a
//!   constant frequency offset (both are in the marginalised line); it
//!   measures the range's acceleration.
//! - [`Stage::FirstDifference`] (p = 0): survives a constant phase offset
//!   only; it measures range changes, the synthetic aperture of the tracks.
//!
//! A chain breaks (a new segment with its own offsets) at a gap longer than
//! `max_gap_s` and wherever a slip was detected ([`slips_at`]).

mod running;

use serde::{Deserialize, Serialize};

use crate::model::measurement::MeasurementModel;

/// The information a tick's assimilation uses, coarse to fine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// The modulus of the samples only.
    Amplitude,
    /// Modulus plus the phase with an unknown offset and frequency offset
    /// per receiver marginalised (second differences in time).
    #[serde(rename = "phase_second_difference")]
    SecondDifference,
    /// Modulus plus the phase with an unknown offset per receiver
    /// marginalised (first differences in time).
    #[serde(rename = "phase_first_difference")]
    FirstDifference,
}

impl Stage {
    /// Degree of the marginalised polynomial, `None` for the amplitude.
    pub fn degree(self) -> Option<usize> {
        match self {
            Stage::Amplitude => None,
            Stage::SecondDifference => Some(1),
            Stage::FirstDifference => Some(0),
        }
    }

    /// The name in messages and reports.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Amplitude => "amplitude",
            Stage::SecondDifference => "phase_second_difference",
            Stage::FirstDifference => "phase_first_difference",
        }
    }
}

/// How the phase stages are set up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseConfig {
    /// The stages, coarse to fine; the first is [`Stage::Amplitude`].
    pub ladder: Vec<Stage>,
    /// Standard deviation of one sample's phase noise, turns.
    pub sigma_turns: f64,
    /// Pseudo-samples of the prior on each segment's phase noise variance
    /// ([`add_log_likelihood`]); infinite: the noise is known.
    #[serde(default = "default_noise_dof")]
    pub noise_dof: f64,
    /// A larger gap between two samples of a receiver breaks its chain, s.
    pub max_gap_s: f64,
    /// Raw samples kept for the chains beyond the amplitude's window.
    pub window: usize,
    /// The receivers' oscillator wander the stages marginalise besides the
    /// polynomial; none: today's white-noise stages, bit for bit.
    #[serde(default)]
    pub wander: Wander,
    /// The sampling interval the wander's share of a difference's noise is
    /// judged at, s.
    #[serde(default = "default_tick_s")]
    pub tick_s: f64,
}

fn default_tick_s() -> f64 {
    1.0
}

/// A receiver oscillator's wander, as the phase stages model it
/// ([`crate::filter::nuisance`]): a Wiener phase and a random walk of the
/// frequency on top of the stage's unknown polynomial. The two levels are
/// nominal: with `noise_dof` finite the stages learn one scale common to
/// them and to the white noise (the Student-t form).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Wander {
    /// Wiener phase noise, turns per sqrt(s).
    pub phase_walk: f64,
    /// Random walk of the frequency, turns/s per sqrt(s).
    pub frequency_walk: f64,
}

impl Wander {
    /// No wander: the stages' white-noise form.
    pub fn is_none(&self) -> bool {
        self.phase_walk == 0.0 && self.frequency_walk == 0.0
    }

    /// The variance the wander adds to a (p+1)-th difference of phases
    /// `dt` apart, turns^2: p = 0, q_phi dt + q_f dt^3 / 3; p = 1, 2 q_phi dt
    /// + 2/3 q_f dt^3.
    pub fn difference_variance(&self, degree: usize, dt: f64) -> f64 {
        let (qp, qf) = (self.phase_walk.powi(2), self.frequency_walk.powi(2));
        let one = qp * dt + qf * dt.powi(3) / 3.0;
        if degree == 0 {
            one
        } else {
            2.0 * one
        }
    }
}

/// The noise a stage's density assumes for one sample's phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseNoise {
    /// White noise sd, turns.
    pub sigma_turns: f64,
    /// Pseudo-samples of the prior on the noise's scale; infinite: known.
    pub noise_dof: f64,
    pub wander: Wander,
}

impl PhaseNoise {
    /// Known white noise of sd `sigma_turns`, no wander.
    pub fn known(sigma_turns: f64) -> Self {
        Self {
            sigma_turns,
            noise_dof: f64::INFINITY,
            wander: Wander::default(),
        }
    }
}

/// The default prior weight on each segment's phase noise variance.
pub const NOISE_PRIOR_DOF: f64 = 10.0;

fn default_noise_dof() -> f64 {
    NOISE_PRIOR_DOF
}

/// Ticks a stage stays out after the phase showed more noise than it can
/// use; doubled at each repeat.
pub const NOISY_HOLD_TICKS: u64 = 10;

/// Largest spread (4 sd over the cloud) of the predicted (p+1)-th
/// difference that a stage locks with, turns.
pub const LOCK_SPREAD_TURNS: f64 = 0.25;
/// An innovation (the unwrapping's correction) at the cloud's mean above
/// this is a slip: the chain breaks there, turns ([`slip_threshold`]: more
/// where the phase shows more noise).
pub const SLIP_TURNS: f64 = 0.3;
/// Largest noise sd of a (p+1)-th difference a stage is used with, turns
/// (5 of them stay below half a turn, where the unwrapping fails).
pub const MAX_DIFFERENCE_NOISE_TURNS: f64 = 0.1;

/// The slip threshold for a difference noise sd `diff_sd` (turns):
/// [`SLIP_TURNS`], or 4 sd when that is more, at most 0.45 turn.
pub fn slip_threshold(diff_sd: f64) -> f64 {
    (4.0 * diff_sd).clamp(SLIP_TURNS, 0.45)
}

impl PhaseConfig {
    /// Noise sd of a (p+1)-th difference of independent phases, turns:
    /// sigma sqrt(2) (p = 0) or sigma sqrt(6) (p = 1).
    /// With wander, its share over one tick is added in quadrature.
    pub fn difference_noise_turns(&self, degree: usize) -> f64 {
        let white = self.sigma_turns * if degree == 0 { 2f64.sqrt() } else { 6f64.sqrt() };
        if self.wander.is_none() {
            white
        } else {
            (white * white + self.wander.difference_variance(degree, self.tick_s)).sqrt()
        }
    }

    /// Noise sd of the prediction a stage unwraps a sample against, turns:
    /// without wander the (p+1)-th difference's
    /// ([`PhaseConfig::difference_noise_turns`]); with it, the steady
    /// one-step innovation sd of the wander's Kalman filter at one sample a
    /// tick, which smooths the white noise the raw differences carry whole.
    pub fn unwrap_noise_turns(&self, degree: usize) -> f64 {
        if self.wander.is_none() {
            return self.difference_noise_turns(degree);
        }
        let mut chain = crate::filter::nuisance::Chain::new(crate::filter::nuisance::NuisanceModel {
            degree,
            sigma_turns: self.sigma_turns,
            phase_walk: self.wander.phase_walk,
            frequency_walk: self.wander.frequency_walk,
        });
        let mut f = 0.0;
        for k in 0..256 {
            f = chain.step(k as f64 * self.tick_s).innovation_variance();
        }
        f.sqrt()
    }

    /// The noise the stages' densities assume.
    pub fn noise(&self) -> PhaseNoise {
        PhaseNoise {
            sigma_turns: self.sigma_turns,
            noise_dof: self.noise_dof,
            wander: self.wander,
        }
    }

    /// Whether the noise allows the stage at all.
    pub fn usable(&self, stage: Stage) -> bool {
        stage
            .degree()
            .is_none_or(|p| self.unwrap_noise_turns(p) <= MAX_DIFFERENCE_NOISE_TURNS)
    }
}

/// A slip: receiver chain `chain` restarts at its sample of time `t_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Break {
    pub chain: u64,
    pub t_s: f64,
}

/// One sample in a chain, and whether it belongs to the open tick.
#[derive(Debug, Clone, Copy)]
pub struct Link<P> {
    pub sample: P,
    pub t_s: f64,
    pub pending: bool,
}

/// The samples cut into chain segments, each in time order.
#[derive(Debug, Clone)]
pub struct Plan<P> {
    pub segments: Vec<Vec<Link<P>>>,
}

impl<P> Default for Plan<P> {
    fn default() -> Self {
        Self { segments: Vec::new() }
    }
}

impl<P: Copy> Plan<P> {
    /// Sort `samples` (sample, pending) into chains by receiver and time
    /// and cut them at gaps and at `breaks`.
    pub fn new<L: MeasurementModel<Prepared = P>>(
        model: &L,
        samples: impl Iterator<Item = (P, bool)>,
        max_gap_s: f64,
        breaks: &[Break],
    ) -> Self {
        let mut keyed: Vec<(u64, Link<P>)> = samples
            .filter_map(|(s, pending)| {
                model.phase_chain(&s).map(|c| {
                    (
                        c,
                        Link {
                            sample: s,
                            t_s: model.sample_time(&s),
                            pending,
                        },
                    )
                })
            })
            .collect();
        keyed.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.t_s.total_cmp(&b.1.t_s)));
        let mut segments: Vec<Vec<Link<P>>> = Vec::new();
        let mut last: Option<(u64, f64)> = None;
        for (chain, link) in keyed {
            let new_segment = match last {
                Some((c, t)) => {
                    c != chain
                        || link.t_s - t > max_gap_s
                        || link.t_s == t
                        || breaks.iter().any(|b| b.chain == chain && b.t_s == link.t_s)
                }
                None => true,
            };
            if new_segment {
                segments.push(Vec::new());
            }
            segments.last_mut().expect("pushed").push(link);
            last = Some((chain, link.t_s));
        }
        Self { segments }
    }

    pub fn is_empty(&self) -> bool {
        self.segments.is_empty()
    }
}

/// The emitter position of particle i at time `t_s`: its position, moved
/// back along its constant velocity for a moving state.
#[inline]
fn position_at(pos: [&[f64]; 3], track: Option<([&[f64]; 3], f64)>, i: usize, t_s: f64) -> [f64; 3] {
    match track {
        None => [pos[0][i], pos[1][i], pos[2][i]],
        Some((v, t_now)) => {
            let back = t_now - t_s;
            [
                pos[0][i] - v[0][i] * back,
                pos[1][i] - v[1][i] * back,
                pos[2][i] - v[2][i] * back,
            ]
        }
    }
}

pub use crate::model::propagation::wrap_turns as wrap;
pub use running::{RowsChunk, Running};

/// The extrapolation of degree `degree` at `t` from the previous values.
#[inline]
fn extrapolate(degree: usize, j: usize, e1: f64, e2: f64, t: f64, t1: f64, t2: f64) -> f64 {
    if degree == 0 || j < 2 || t1 == t2 {
        e1
    } else {
        e1 + (e1 - e2) * (t - t1) / (t1 - t2)
    }
}

/// Running sums of one segment for the polynomial fit: n, sum t, sum t^2
/// (shared), sum e, sum t e, sum e^2 (per particle).
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    n: f64,
    st: f64,
    stt: f64,
}

#[inline]
fn rss(degree: usize, k: &Sums, se: f64, ste: f64, see: f64) -> f64 {
    let r = if degree == 0 {
        see - se * se / k.n
    } else {
        let det = k.n * k.stt - k.st * k.st;
        if det <= 0.0 {
            see - se * se / k.n
        } else {
            // [se ste] M^-1 [se ste]', M = [[n, st], [st, stt]]
            see - (k.stt * se * se - 2.0 * k.st * se * ste + k.n * ste * ste) / det
        }
    };
    r.max(0.0)
}

/// A segment's stage log-likelihood from its residual sum of squares `r`
/// (turns^2) and its `nu = n - p - 1` degrees of freedom, under the noise
/// form of `noise_dof` ([`add_log_likelihood`]).
fn stage_term(sigma_turns: f64, noise_dof: f64) -> impl Fn(f64, f64) -> f64 {
    let inv2s2 = 1.0 / (2.0 * sigma_turns * sigma_turns);
    let ln_norm = (std::f64::consts::TAU.sqrt() * std::f64::consts::TAU * sigma_turns).ln();
    move |r: f64, nu: f64| {
        if noise_dof.is_finite() {
            -0.5 * (nu + noise_dof) * (r * inv2s2 * 2.0 / noise_dof).ln_1p() - nu * ln_norm
        } else {
            -r * inv2s2 - nu * ln_norm
        }
    }
}

/// Add the stage log-likelihood (module docs) of every segment of `plan` to
/// `past` (completed ticks' samples only) and `all` (with the open tick's)
/// for each point of a block given as columns.
///
/// With `noise_dof` finite, the phase noise variance of each segment is
/// itself unknown, with an inverse-gamma prior of `noise_dof` pseudo-samples
/// at sigma^2, marginalised: l = -((n' + nu0) / 2) ln(1 + RSS / (nu0
/// sigma^2)) + const (a Student-t form, n' = n - p - 1). Where the data fit
/// the nominal noise (RSS ~ n' sigma^2) its curvature is that of the
/// known-sigma form; where they are noisier (an error on the receiver
/// positions, a drifting oscillator) the phase is weighed by the noise it
/// shows. `f64::INFINITY` is the known-sigma form.
#[allow(clippy::too_many_arguments)]
pub fn add_log_likelihood<L: MeasurementModel>(
    model: &L,
    plan: &Plan<L::Prepared>,
    degree: usize,
    noise: PhaseNoise,
    pos: [&[f64]; 3],
    track: Option<([&[f64]; 3], f64)>,
    past: &mut [f64],
    all: &mut [f64],
) {
    if !noise.wander.is_none() {
        return add_log_likelihood_wander(model, plan, degree, noise, pos, track, past, all);
    }
    let PhaseNoise {
        sigma_turns, noise_dof, ..
    } = noise;
    let n = past.len();
    let mut e1 = vec![0.0; n];
    let mut e2 = vec![0.0; n];
    let mut sums = vec![[0.0f64; 6]; n];
    for seg in &plan.segments {
        if seg.len() < degree + 2 {
            continue;
        }
        let t0 = seg[0].t_s;
        let (mut kp, mut ka) = (Sums::default(), Sums::default());
        sums.iter_mut().for_each(|s| *s = [0.0; 6]);
        let (mut t1, mut t2) = (0.0, 0.0);
        for (j, link) in seg.iter().enumerate() {
            let t = link.t_s - t0;
            for i in 0..n {
                let g = position_at(pos, track, i, link.t_s);
                let r = model.phase_residual_turns(&link.sample, g);
                let e = if j == 0 {
                    r
                } else {
                    let x = extrapolate(degree, j, e1[i], e2[i], t, t1, t2);
                    x + wrap(r - x)
                };
                e2[i] = e1[i];
                e1[i] = e;
                let s = &mut sums[i];
                // all: [0..3], past: [3..6]
                s[0] += e;
                s[1] += t * e;
                s[2] += e * e;
                if !link.pending {
                    s[3] += e;
                    s[4] += t * e;
                    s[5] += e * e;
                }
            }
            ka.n += 1.0;
            ka.st += t;
            ka.stt += t * t;
            if !link.pending {
                kp.n += 1.0;
                kp.st += t;
                kp.stt += t * t;
            }
            t2 = t1;
            t1 = t;
        }
        let dof = (degree + 1) as f64;
        let term = stage_term(sigma_turns, noise_dof);
        for i in 0..n {
            let s = &sums[i];
            if ka.n > dof {
                all[i] += term(rss(degree, &ka, s[0], s[1], s[2]), ka.n - dof);
            }
            if kp.n > dof {
                past[i] += term(rss(degree, &kp, s[3], s[4], s[5]), kp.n - dof);
            }
        }
    }
}

/// [`add_log_likelihood`] with the oscillators' wander marginalised too:
/// each segment's residuals, unwrapped against the Kalman filter's
/// one-step prediction (the polynomial extrapolation until the polynomial
/// is determined), go through the Kalman
/// filter of [`crate::filter::nuisance`] (the wander's state per particle,
/// the polynomial's coefficients diffuse), whose generalised residual sum
/// of squares sigma^2 Q takes the place of RSS in the same stage term. The
/// rest of the Kalman marginal (ln det of the innovation variances and of
/// the coefficients' information) depends on the sample times and the
/// levels only, the same for every particle, and is left out as the plain
/// form leaves out ln det(X'X). Without wander Q = RSS / sigma^2 (tested).
/// A sample of the open tick enters `all` only: `past` runs its own filter
/// over the completed ticks' samples.
#[allow(clippy::too_many_arguments)]
fn add_log_likelihood_wander<L: MeasurementModel>(
    model: &L,
    plan: &Plan<L::Prepared>,
    degree: usize,
    noise: PhaseNoise,
    pos: [&[f64]; 3],
    track: Option<([&[f64]; 3], f64)>,
    past: &mut [f64],
    all: &mut [f64],
) {
    use crate::filter::nuisance::{Chain, NuisanceModel, Track};
    let n = past.len();
    let nm = NuisanceModel {
        degree,
        sigma_turns: noise.sigma_turns,
        phase_walk: noise.wander.phase_walk,
        frequency_walk: noise.wander.frequency_walk,
    };
    let term = stage_term(noise.sigma_turns, noise.noise_dof);
    let s2 = noise.sigma_turns * noise.sigma_turns;
    let mut e1 = vec![0.0; n];
    let mut e2 = vec![0.0; n];
    let mut tracks = vec![(Track::default(), Track::default()); n];
    for seg in &plan.segments {
        if seg.len() < degree + 2 {
            continue;
        }
        let t0 = seg[0].t_s;
        let (mut chain_all, mut chain_past) = (Chain::new(nm), Chain::new(nm));
        tracks.iter_mut().for_each(|t| *t = Default::default());
        let (mut t1, mut t2) = (0.0, 0.0);
        for (j, link) in seg.iter().enumerate() {
            let t = link.t_s - t0;
            let g_all = chain_all.step(link.t_s);
            let g_past = (!link.pending).then(|| chain_past.step(link.t_s));
            for i in 0..n {
                let g = position_at(pos, track, i, link.t_s);
                let r = model.phase_residual_turns(&link.sample, g);
                let e = if j == 0 {
                    r
                } else {
                    // against the filter's own prediction once the
                    // polynomial is determined: it smooths the white noise
                    let x = chain_all
                        .predicted(&tracks[i].0, &g_all)
                        .unwrap_or_else(|| extrapolate(degree, j, e1[i], e2[i], t, t1, t2));
                    x + wrap(r - x)
                };
                e2[i] = e1[i];
                e1[i] = e;
                tracks[i].0.update(&g_all, e);
                if let Some(gp) = &g_past {
                    tracks[i].1.update(gp, e);
                }
            }
            t2 = t1;
            t1 = t;
        }
        for (i, (ta, tp)) in tracks.iter().enumerate() {
            if let Some(q) = chain_all.form(ta) {
                all[i] += term(s2 * q, chain_all.dof() as f64);
            }
            if let Some(q) = chain_past.form(tp) {
                past[i] += term(s2 * q, chain_past.dof() as f64);
            }
        }
    }
}

/// The phase noise the chains show at the point `g` (the cloud's mean)
/// under degree `degree`: sqrt(sum RSS / sum (n - p - 1)) over the
/// segments, turns, and that number of degrees of freedom.
pub fn noise_at<L: MeasurementModel>(
    model: &L,
    plan: &Plan<L::Prepared>,
    degree: usize,
    cfg: &PhaseConfig,
    g: [f64; 3],
    track: Option<([f64; 3], f64)>,
) -> (f64, f64) {
    let (mut rss_sum, mut nu) = (0.0, 0.0);
    let (x, y, z) = ([g[0]], [g[1]], [g[2]]);
    let v = track.map(|(v, t)| ([v[0]], [v[1]], [v[2]], t));
    for seg in &plan.segments {
        if seg.len() < degree + 2 {
            continue;
        }
        // one segment at a time: its RSS from the known-sigma form with sigma^2 = 1/2
        let one = Plan {
            segments: vec![seg.clone()],
        };
        let (mut past, mut all) = ([0.0], [0.0]);
        let tr = v.as_ref().map(|(a, b, c, t)| ([&a[..], &b[..], &c[..]], *t));
        // with wander, its generalised RSS at the nominal levels
        // (add_log_likelihood_wander): the white-equivalent noise it shows
        let unit = if cfg.wander.is_none() {
            (0.5f64).sqrt()
        } else {
            cfg.sigma_turns
        };
        let noise = PhaseNoise {
            wander: cfg.wander,
            ..PhaseNoise::known(unit)
        };
        add_log_likelihood(model, &one, degree, noise, [&x, &y, &z], tr, &mut past, &mut all);
        let n = (seg.len() - degree - 1) as f64;
        let ln_norm = (std::f64::consts::TAU.sqrt() * std::f64::consts::TAU * unit).ln();
        rss_sum += -(all[0] + n * ln_norm) * 2.0 * unit * unit;
        nu += n;
    }
    if nu > 0.0 {
        ((rss_sum / nu).max(0.0).sqrt(), nu)
    } else {
        (0.0, 0.0)
    }
}

/// Whether the cloud (points as columns, normalised weights `w`) is
/// concentrated enough for the stage of degree `degree`: at the first and
/// the last transition of every segment, 4 weighted sd of the predicted
/// extrapolation error of the geometric phase stay below
/// [`LOCK_SPREAD_TURNS`]. False while no segment is long enough.
pub fn lockable<L: MeasurementModel>(
    model: &L,
    plan: &Plan<L::Prepared>,
    degree: usize,
    pos: [&[f64]; 3],
    track: Option<([&[f64]; 3], f64)>,
    w: &[f64],
) -> bool {
    let need = degree + 2;
    let mut any = false;
    for seg in &plan.segments {
        if seg.len() < need {
            continue;
        }
        any = true;
        let mut ends = vec![need - 1, seg.len() - 1];
        ends.dedup();
        for end in ends {
            let links = &seg[end + 1 - need..=end];
            let t0 = links[0].t_s;
            let (mut m, mut m2) = (0.0, 0.0);
            for i in 0..w.len() {
                let mut vals = [0.0; 3];
                for (q, l) in links.iter().enumerate() {
                    vals[q] = model.phase_geometry_turns(&l.sample, position_at(pos, track, i, l.t_s));
                }
                let last = need - 1;
                let x = if degree == 0 {
                    vals[0]
                } else {
                    extrapolate(
                        1,
                        2,
                        vals[1],
                        vals[0],
                        links[2].t_s - t0,
                        links[1].t_s - t0,
                        links[0].t_s - t0,
                    )
                };
                let d = vals[last] - x;
                m += w[i] * d;
                m2 += w[i] * d * d;
            }
            let sd = (m2 - m * m).max(0.0).sqrt();
            if sd.is_nan() || 4.0 * sd > LOCK_SPREAD_TURNS {
                return false;
            }
        }
    }
    any
}

/// The transitions of `plan` whose unwrapping innovation at the point `g`
/// (the cloud's mean) exceeds `threshold` turns under degree `degree`: where
/// the chain must break. Samples at `t_s <= after_s` are not reported.
pub fn slips_at<L: MeasurementModel>(
    model: &L,
    plan: &Plan<L::Prepared>,
    degree: usize,
    g: [f64; 3],
    track: Option<([f64; 3], f64)>,
    threshold: f64,
) -> Vec<Break> {
    let mut out = Vec::new();
    for seg in &plan.segments {
        let t0 = match seg.first() {
            Some(l) => l.t_s,
            None => continue,
        };
        let (mut e1, mut e2, mut t1, mut t2) = (0.0, 0.0, 0.0, 0.0);
        let mut j = 0;
        for link in seg {
            let t = link.t_s - t0;
            let at = match track {
                None => g,
                Some((v, t_now)) => {
                    let back = t_now - link.t_s;
                    [g[0] - v[0] * back, g[1] - v[1] * back, g[2] - v[2] * back]
                }
            };
            let r = model.phase_residual_turns(&link.sample, at);
            let e = if j == 0 {
                r
            } else {
                let x = extrapolate(degree, j, e1, e2, t, t1, t2);
                let innovation = wrap(r - x);
                if j > degree && innovation.abs() > threshold {
                    if let Some(chain) = model.phase_chain(&link.sample) {
                        out.push(Break { chain, t_s: link.t_s });
                    }
                    // the chain restarts here
                    j = 0;
                    e1 = r;
                    e2 = 0.0;
                    t1 = t;
                    t2 = 0.0;
                    j += 1;
                    continue;
                }
                x + innovation
            };
            e2 = e1;
            e1 = e;
            t2 = t1;
            t1 = t;
            j += 1;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::measurement::{EmitterModel, Observation};
    use crate::model::scenario::Scenario;

    fn obs(s: &Scenario, i: usize, t: f64) -> Observation {
        let truth = s.truth();
        let (rx, r) = truth.received(i, t);
        Observation {
            receiver: s.receivers[i].id.clone(),
            seq: t as u64,
            t_s: t,
            rx,
            value: r.complex(),
            noise_sigma: None,
        }
    }

    /// Chains are per receiver and in time order whatever the arrival
    /// order; a gap, a repeated time or a slip cuts only that receiver's
    /// chain, only there.
    #[test]
    fn chains_break_only_where_they_must() {
        let s = Scenario::paper();
        let model = EmitterModel::from_scenario(&s);
        // receiver 0 at 1..=6 except 4 (a gap of 2 ticks), receiver 1 at
        // 1..=6 delivered backwards, receiver 2 at 1, 2, 2 (a repeat)
        let mut samples = Vec::new();
        for t in [1.0, 2.0, 3.0, 5.0, 6.0] {
            samples.push(model.prepare(&obs(&s, 0, t)));
        }
        for t in [6.0, 5.0, 4.0, 3.0, 2.0, 1.0] {
            samples.push(model.prepare(&obs(&s, 1, t)));
        }
        for t in [1.0, 2.0, 2.0] {
            samples.push(model.prepare(&obs(&s, 2, t)));
        }
        let lens = |plan: &Plan<_>| -> Vec<usize> { plan.segments.iter().map(|g| g.len()).collect() };
        let plan = Plan::new(&model, samples.iter().map(|p| (*p, false)), 1.5, &[]);
        let mut l = lens(&plan);
        l.sort_unstable();
        assert_eq!(l, vec![1, 2, 2, 3, 6], "{l:?}");
        for seg in &plan.segments {
            assert!(seg.windows(2).all(|w| w[0].t_s < w[1].t_s));
        }
        // a wider gap tolerance joins receiver 0's chain
        let plan = Plan::new(&model, samples.iter().map(|p| (*p, false)), 2.5, &[]);
        let mut l = lens(&plan);
        l.sort_unstable();
        assert_eq!(l, vec![1, 2, 5, 6]);
        // a slip at receiver 1, t = 4 cuts its chain there
        let chain = model.phase_chain(&samples[5]).unwrap();
        let plan = Plan::new(
            &model,
            samples.iter().map(|p| (*p, false)),
            2.5,
            &[Break { chain, t_s: 4.0 }],
        );
        let mut l = lens(&plan);
        l.sort_unstable();
        assert_eq!(l, vec![1, 2, 3, 3, 5]);
    }

    /// A half-turn jump in one receiver is found by `slips_at` exactly
    /// there, under both degrees, and nowhere in clean chains; the stage
    /// log-likelihood on noise-free data peaks at the truth.
    #[test]
    fn slips_are_found_where_the_phase_jumps() {
        let s = Scenario::paper();
        let model = EmitterModel::from_scenario(&s);
        let mut samples = Vec::new();
        for i in 0..s.receivers.len() {
            for k in 1..=20 {
                let mut o = obs(&s, i, f64::from(k));
                if i == 2 && k >= 12 {
                    o.value = -o.value; // half a turn
                }
                samples.push(model.prepare(&o));
            }
        }
        let plan = Plan::new(&model, samples.iter().map(|p| (*p, false)), 1.5, &[]);
        let g = s.emitter.position_m;
        for degree in [0, 1] {
            let slips = slips_at(&model, &plan, degree, g, None, SLIP_TURNS);
            assert_eq!(slips.len(), 1, "degree {degree}: {slips:?}");
            assert_eq!(slips[0].t_s, 12.0);
            assert_eq!(Some(slips[0].chain), model.phase_chain(&samples[2 * 20]));
        }
        let clean: Vec<_> = samples
            .iter()
            .enumerate()
            .filter(|(j, _)| j / 20 != 2)
            .map(|(_, p)| (*p, false))
            .collect();
        let plan = Plan::new(&model, clean.into_iter(), 1.5, &[]);
        assert!(slips_at(&model, &plan, 1, g, None, SLIP_TURNS).is_empty());
        let ll = |x: f64| {
            let (mut p, mut a) = ([0.0], [0.0]);
            add_log_likelihood(
                &model,
                &plan,
                1,
                PhaseNoise {
                    noise_dof: 10.0,
                    ..PhaseNoise::known(0.008)
                },
                [&[x], &[g[1]], &[g[2]]],
                None,
                &mut p,
                &mut a,
            );
            p[0]
        };
        assert!(ll(g[0]) > ll(g[0] + 5.0) && ll(g[0]) > ll(g[0] - 5.0));
    }

    /// Paper receivers' chains over 60 ticks whose phase carries a Wiener
    /// wander of `walk` turns per sqrt(s) and white noise of `white` turns
    /// (seeded), the last tick pending.
    fn wandering(
        walk: f64,
        white: f64,
        seed: u64,
    ) -> (EmitterModel, Vec<(crate::model::measurement::PreparedSample, bool)>) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let s = Scenario::paper();
        let model = EmitterModel::from_scenario(&s);
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut out = Vec::new();
        for i in 0..s.receivers.len() {
            let mut psi = 0.0;
            for k in 1..=60 {
                let mut o = obs(&s, i, f64::from(k));
                let (a, b): (f64, f64) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
                psi += walk * a;
                let turn = psi + white * b;
                o.value *= num_complex::Complex64::from_polar(1.0, std::f64::consts::TAU * turn);
                out.push((model.prepare(&o), k == 60));
            }
        }
        (model, out)
    }

    /// The wander's Kalman form tends to the white-noise form as the walks
    /// vanish (1e-9, both degrees, both noise forms, with an open tick),
    /// and on data with a Wiener phase it reads the white noise the data
    /// hold where the white form reads the walk as noise.
    #[test]
    fn the_wander_form_is_the_white_form_without_wander_and_reads_the_walk() {
        let (model, samples) = wandering(0.0, 0.008, 3);
        let plan = Plan::new(&model, samples.iter().copied(), 1.5, &[]);
        let g0 = Scenario::paper().emitter.position_m;
        let xs: Vec<f64> = (0..5).map(|k| g0[0] + 0.7 * k as f64).collect();
        let ys = vec![g0[1] - 0.3; 5];
        let zs = vec![g0[2]; 5];
        for degree in [0, 1] {
            for dof in [10.0, f64::INFINITY] {
                let run = |w: Wander| {
                    let (mut p, mut a) = (vec![0.0; 5], vec![0.0; 5]);
                    let noise = PhaseNoise {
                        sigma_turns: 0.008,
                        noise_dof: dof,
                        wander: w,
                    };
                    add_log_likelihood(&model, &plan, degree, noise, [&xs, &ys, &zs], None, &mut p, &mut a);
                    (p, a)
                };
                let white = run(Wander::default());
                let tiny = run(Wander {
                    phase_walk: 1e-13,
                    frequency_walk: 1e-14,
                });
                for (w, t) in white.0.iter().chain(&white.1).zip(tiny.0.iter().chain(&tiny.1)) {
                    assert!(
                        (w - t).abs() < 1e-9 * w.abs().max(1.0),
                        "degree {degree} dof {dof}: {w} vs {t}"
                    );
                }
                assert!(white.0 != white.1, "the open tick counts in all only");
            }
        }
        let (model, samples) = wandering(0.02, 0.008, 4);
        let plan = Plan::new(&model, samples.iter().copied(), 1.5, &[]);
        let walk = Wander {
            phase_walk: 0.02,
            frequency_walk: 0.0,
        };
        for degree in [0, 1] {
            let cfg = |wander| PhaseConfig {
                ladder: vec![Stage::Amplitude],
                sigma_turns: 0.008,
                noise_dof: NOISE_PRIOR_DOF,
                max_gap_s: 1.5,
                window: 2048,
                wander,
                tick_s: 1.0,
            };
            let (plain, nu) = noise_at(&model, &plan, degree, &cfg(Wander::default()), g0, None);
            let (kalman, _) = noise_at(&model, &plan, degree, &cfg(walk), g0, None);
            assert!(nu > 200.0);
            assert!(plain > 0.02, "degree {degree}: the white form reads {plain}");
            assert!(
                (kalman / 0.008 - 1.0).abs() < 0.15,
                "degree {degree}: the Kalman form reads {kalman}"
            );
        }
    }
}
