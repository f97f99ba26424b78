//! The particle filter of Sect. 4.3 (Algorithm 1) and the methods that go
//! beyond it, generic over a motion model, a measurement model and a seeded
//! RNG.
//!
//! A tick is assimilated in three calls that the offline twin and the
//! streaming daemon both make, in this order:
//!
//! 1. [`Filter::advance_to`] applies the motion model when time advances;
//! 2. [`Filter::assimilate`] adds one sample's log-likelihood, in any order;
//! 3. [`Filter::end_tick`] weights, resamples by the method's policy and
//!    returns the [`Estimate`].
//!
//! The filter does no I/O and reads no clock: its whole state (particles,
//! weights, RNG, time, history) is [`FilterState`], which serialises.
//!
//! Methods (`filter.method`):
//! - `paper`: Algorithm 1 exactly: random walk (Eq. 6), weight (Eq. 8),
//!   normalise, resample every step, estimate from the resampled cloud.
//! - `sir`: bootstrap filter, ESS-triggered resampling, weighted estimate.
//! - `liu_west`: static emitter; at each resampling a kernel-shrinkage
//!   jitter (Liu & West 2001) keeps the cloud diverse without inflating it.
//! - `resample_move`: static emitter; each tick's data enter through
//!   adaptive tempering (an exponent raised from 0 to 1 in stages that keep
//!   ESS >= threshold), each stage followed by resampling and random-walk
//!   Metropolis moves whose target is the posterior of all data so far
//!   (IBIS, Chopin 2002; SMC samplers, Del Moral et al. 2006). The cost of a
//!   move is bounded by a window of raw samples plus a second-order Taylor
//!   summary of older ones ([`history`]).

pub mod consistency;
mod error;
pub mod history;
pub mod kernel;
pub mod motion;
pub mod particles;
pub mod phase;
pub mod resample;

use rand::{Rng, RngCore, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::model::measurement::MeasurementModel;
pub use error::FilterError;
use history::History;
use motion::MotionModel;
pub use particles::Particles;
pub use phase::{PhaseConfig, Stage};
pub use resample::Resampling;

/// Particles per chunk of work: the unit of parallelism and of RNG
/// streams, so results do not depend on the number of threads.
pub const CHUNK: usize = 4096;

/// Below this many particles every loop runs on the calling thread: the
/// work is smaller than the cost of waking a pool.
pub const PAR_MIN: usize = 3 * CHUNK;

/// Particle-sample evaluations (particles x samples of the history) from
/// which an MCMC sweep runs its chunks in parallel even below [`PAR_MIN`]
/// particles: about half a millisecond of one core.
const SWEEP_PAR_WORK: usize = 1 << 18;

/// Most tempering stages per tick; the last one takes what is left.
const MAX_TEMPER_STAGES: usize = 64;

/// Particles on which the moves' mixing is judged (a systematic subset).
const MIXING_PROBE: usize = 4096;

/// `resample_move` estimates a tick before its moves when the tick's
/// importance weights keep at least this ESS / N (and the moves run after
/// the estimate is out, [`Filter::settle`]); below it the tick is tempered
/// and moved first, as an estimate from fewer effective particles would be
/// noisy.
pub const DEFER_ESS: f64 = 0.25;

/// Delayed acceptance needs at least this many raw samples (below it an
/// exact evaluation is about as cheap as the screen).
const SCREEN_MIN_RAW: usize = 16;

/// Delayed acceptance screens with the quadratic expansion once the cloud's
/// rms spread is below this fraction of every raw sample's range: the cubic
/// term of ln d is then at most (spread / d)^3 / 3 ~ 3e-4, times a sample's
/// curvature in ln a (400 at 5 % noise) and its residual (~0.1): about 0.01
/// nat per sample, so the screen passes nearly the proposals the exact test
/// would accept. (A worse screen only costs evaluations: the second stage
/// keeps the target exact whatever the screen.)
const SCREEN_SPREAD: f64 = 0.1;

/// The uniform prior of the initial particles (Fig. 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prior {
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
    /// Velocity box for constant-velocity motion.
    pub velocity_mps: Option<([f64; 3], [f64; 3])>,
    /// ln |s| range when the amplitude is estimated.
    pub log_amp: Option<[f64; 2]>,
}

impl Prior {
    /// Bounds of each state column (x, y, z, then vx, vy, vz and ln|s| when present).
    pub fn bounds(&self) -> Vec<(f64, f64)> {
        let mut b: Vec<(f64, f64)> = (0..3).map(|a| (self.min_m[a], self.max_m[a])).collect();
        if let Some((lo, hi)) = self.velocity_mps {
            b.extend((0..3).map(|a| (lo[a], hi[a])));
        }
        if let Some([lo, hi]) = self.log_amp {
            b.push((lo, hi));
        }
        b
    }
}

/// Assimilation method (the file's `filter.method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Algorithm 1 exactly: random walk (Eq. 6), weight, resample every step.
    Paper,
    /// Bootstrap filter with ESS-triggered resampling (for moving emitters).
    Sir,
    /// Liu-West kernel shrinkage for a static emitter.
    LiuWest,
    /// Adaptive tempering, ESS-triggered resampling and MCMC moves that keep
    /// the posterior of all data so far invariant (IBIS / SMC sampler).
    ResampleMove,
}

/// What the filter is set up with: its own types, built from a scenario
/// by [`crate::eval::setup`] (the filter knows nothing of the file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterConfig {
    pub method: Method,
    pub particles: usize,
    pub resampling: Resampling,
    pub ess_threshold: f64,
    /// Most Metropolis sweeps after a resampling of `resample_move`.
    pub mcmc_moves: u32,
    /// The sweeps stop early once, on every coordinate they move, the
    /// particles' correlation with their positions after the resampling is
    /// at most this (1: one sweep; 0: always `mcmc_moves`).
    pub mcmc_mixed_correlation: f64,
    /// Screen each proposal with a quadratic expansion of the raw history
    /// before its exact evaluation (delayed acceptance; same target).
    #[serde(default)]
    pub mcmc_delayed_acceptance: bool,
    pub history_window: usize,
    pub prior: Prior,
    /// The phase stages (`resample_move` on complex data), or `None`.
    #[serde(default)]
    pub phase: Option<PhaseConfig>,
    /// The filter's check of itself (silence, dispersion), or `None`.
    #[serde(default)]
    pub consistency: Option<consistency::ConsistencyConfig>,
}

/// How a tick ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FilterStatus {
    /// A sound update.
    Ok,
    /// ESS before resampling was below 2: the weights sat on one or two
    /// particles (the literal complex likelihood does this).
    Collapsed,
    /// No particle had a finite likelihood: the tick's data were not applied
    /// and the previous cloud stands.
    Degenerate,
    /// No data this tick (motion only).
    NoData,
    /// Every sample of the tick held the receivers' noise alone: the
    /// emitter is silent, nothing was assimilated and the cloud stands.
    EmitterSilent,
    /// The data do not fit the model: the residuals' dispersion, overall
    /// or of one receiver, is above [`consistency::INCONSISTENT`]; the
    /// covariance is inflated by it. (A collapsed tick stays `Collapsed`,
    /// its covariance inflated just the same.)
    Inconsistent,
}

/// The filter's output for one tick (Sect. 4.3: mean and covariance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub step: u64,
    pub t_s: f64,
    /// Weighted mean position, m.
    pub mean_m: [f64; 3],
    /// Full 3x3 covariance, m^2, unbiased (the N-1 form for equal weights).
    pub cov_m2: [[f64; 3]; 3],
    pub velocity_mps: Option<[f64; 3]>,
    pub velocity_cov: Option<[[f64; 3]; 3]>,
    /// Mean and standard deviation of |s| when it is estimated.
    pub amplitude: Option<[f64; 2]>,
    /// ESS of the weights after this tick's data, before any resampling.
    pub ess: f64,
    pub particles: usize,
    /// Samples assimilated this tick.
    pub samples: u32,
    pub status: FilterStatus,
    /// ln p(this tick's data | past data), the filter's own estimate; a
    /// lost filter shows it far below its usual value.
    pub log_evidence: f64,
    pub resampled: bool,
    /// The stage in force this tick (phase stages only).
    #[serde(default)]
    pub stage: Option<Stage>,
    /// Whether this tick fell back to a coarser stage (a phase slip).
    #[serde(default)]
    pub stage_fell_back: bool,
    /// The filter's check of itself this tick (`None`: not configured).
    #[serde(default)]
    pub consistency: Option<consistency::Consistency>,
}

/// Counters kept in the state (they survive a checkpoint).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FilterCounters {
    pub ticks: u64,
    pub samples: u64,
    pub resamples: u64,
    pub temper_stages: u64,
    pub mcmc_proposals: u64,
    pub mcmc_accepts: u64,
    /// Moves that stopped before `mcmc_moves` sweeps because the cloud had
    /// mixed.
    #[serde(default)]
    pub mcmc_early_stops: u64,
    /// Proposals evaluated on the raw history (all of them without delayed
    /// acceptance; with it, those that passed the screen).
    #[serde(default)]
    pub mcmc_exact_evaluations: u64,
    pub degenerate_ticks: u64,
    /// Ticks whose samples were taken back because most of them held the
    /// receivers' noise alone (the emitter was silent).
    #[serde(default)]
    pub silent_ticks: u64,
    pub folded_samples: u64,
    /// Phase stages: ticks in force per stage of the ladder.
    #[serde(default)]
    pub stage_ticks: Vec<u64>,
    /// Phase stages: falls back to a coarser stage, and slips found.
    #[serde(default)]
    pub stage_fallbacks: u64,
    #[serde(default)]
    pub phase_slips: u64,
    /// Phase stages: falls back because the phase was noisier than the
    /// stage can use.
    #[serde(default)]
    pub phase_noisy: u64,
}

/// The filter's whole mutable state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(bound(
    serialize = "P: Serialize, R: Serialize",
    deserialize = "P: serde::de::DeserializeOwned, R: serde::de::DeserializeOwned"
))]
pub struct FilterState<P, R = Xoshiro256PlusPlus> {
    pub particles: Particles,
    pub rng: R,
    /// Time of the last [`Filter::advance_to`], s.
    pub t_s: f64,
    /// Ticks completed.
    pub step: u64,
    /// Log-likelihood of the data of the open tick, per particle.
    pub pending: Vec<f64>,
    pub pending_samples: u32,
    /// Largest entry of `pending` (-inf: no particle explains the data).
    #[serde(default = "neg_inf")]
    pub pending_max: f64,
    /// `resample_move`: log-likelihood of all completed ticks, per particle.
    pub ll_past: Vec<f64>,
    /// `resample_move`: raw samples and the summary of older ones.
    pub history: History<P>,
    /// `resample_move`: random-walk scale, adapted to the acceptance rate.
    pub mcmc_scale: f64,
    pub counters: FilterCounters,
    /// Phase stages: index of the stage in force in the ladder.
    #[serde(default)]
    pub stage: usize,
    /// Phase stages: where receivers' phase chains were broken by a slip.
    #[serde(default)]
    pub phase_breaks: Vec<phase::Break>,
    /// Phase stages: no finer stage locks before this step (after noise).
    #[serde(default)]
    pub phase_hold_until: u64,
    /// `resample_move`: the last tick closed with its estimate from the
    /// tick's importance weights, and its tempering, resampling and moves
    /// still to run ([`Filter::settle`]); its log-likelihoods are still in
    /// `pending` and its samples in the history's pending tick.
    #[serde(default)]
    pub moves_deferred: bool,
    /// The self-check's windows ([`consistency::Monitor`]).
    #[serde(default)]
    pub monitor: consistency::Monitor<P>,
}

impl<P, R> FilterState<P, R> {
    /// This state fits a filter of `config` whose motion model has a
    /// velocity iff `has_velocity`.
    fn check(&self, config: &FilterConfig, has_velocity: bool) -> Result<(), FilterError> {
        let n = config.particles;
        let p = &self.particles;
        let len = |field: &'static str, v: &[f64], want: usize| {
            if v.len() == want {
                Ok(())
            } else {
                Err(FilterError::Length {
                    field,
                    got: v.len(),
                    want,
                })
            }
        };
        let finite = |field: &'static str, v: &[f64]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(FilterError::NonFinite(field))
            }
        };
        for (c, field) in ["particles.x", "particles.y", "particles.z"].into_iter().enumerate() {
            len(field, &p.pos[c], n)?;
            finite(field, &p.pos[c])?;
        }
        match (&p.vel, has_velocity) {
            (Some(v), true) => {
                for c in v {
                    len("particles.velocity", c, n)?;
                    finite("particles.velocity", c)?;
                }
            }
            (None, false) => {}
            (Some(_), false) => {
                return Err(FilterError::Columns(
                    "particles carry a velocity; the scenario's motion does not",
                ));
            }
            (None, true) => {
                return Err(FilterError::Columns(
                    "particles carry no velocity; the scenario's motion does",
                ))
            }
        }
        match (&p.log_amp, config.prior.log_amp.is_some()) {
            (Some(la), true) => {
                len("particles.log_amp", la, n)?;
                finite("particles.log_amp", la)?;
            }
            (None, false) => {}
            _ => {
                return Err(FilterError::Columns(
                    "amplitude state differs from the scenario's filter.estimate_amplitude",
                ));
            }
        }
        len("particles.logw", &p.logw, n)?;
        if p.logw.iter().any(|w| w.is_nan()) || !p.logw.iter().any(|w| w.is_finite()) {
            return Err(FilterError::Weights);
        }
        len("pending", &self.pending, n)?;
        let past = if config.method == Method::ResampleMove { n } else { 0 };
        len("ll_past", &self.ll_past, past)?;
        if !(self.t_s.is_finite() && self.t_s >= 0.0) {
            return Err(FilterError::Time(self.t_s));
        }
        if !(self.mcmc_scale.is_finite() && self.mcmc_scale > 0.0) {
            return Err(FilterError::McmcScale(self.mcmc_scale));
        }
        Ok(())
    }
}

/// A particle filter over motion `M`, measurement `L` and RNG `R`.
///
/// Its fields are private: callers read them through [`Filter::config`],
/// [`Filter::state`] and the like, and change the filter only through its
/// operations (a tick, [`Filter::resize`], [`Filter::reinitialise_with`]).
pub struct Filter<M, L: MeasurementModel, R = Xoshiro256PlusPlus> {
    config: FilterConfig,
    motion: M,
    model: L,
    state: FilterState<L::Prepared, R>,
    /// Normalised linear weights, valid when `weights_valid`.
    weights: Vec<f64>,
    weights_valid: bool,
    ancestors: Vec<u32>,
    scratch: Vec<f64>,
    /// Buffers of the MCMC sweeps, one per thread that runs chunks (slot 0
    /// for a thread outside the pool), kept from sweep to sweep: not state
    /// (every element is written before it is read), a chunk's size each.
    sweep_scratch: Vec<std::sync::Mutex<SweepScratch>>,
    /// This tick fell back to a coarser phase stage (for its estimate).
    fell_back: bool,
}

/// Weighted mean and unbiased covariance of `k` columns (reliability
/// weights: divided by 1 - sum w^2; equal weights give the N-1 form).
/// Sums run per chunk and combine in chunk order, so the result does not
/// depend on the number of threads.
fn weighted_moments<const K: usize>(cols: [&[f64]; K], w: &[f64]) -> ([f64; K], [[f64; K]; K]) {
    let n = w.len();
    if K == 3 && n > 0 {
        return moments_one_pass([cols[0], cols[1], cols[2]], w)
            .map(|(m, c)| {
                let mut mm = [0.0; K];
                let mut cc = [[0.0; K]; K];
                for a in 0..K {
                    mm[a] = m[a];
                    for b in 0..K {
                        cc[a][b] = c[a][b];
                    }
                }
                (mm, cc)
            })
            .expect("n > 0");
    }
    let chunks = n.div_ceil(CHUNK);
    let first = |c: usize| {
        let r = c * CHUNK..((c + 1) * CHUNK).min(n);
        let mut m = [0.0; K];
        for a in 0..K {
            m[a] = crate::filter::kernel::weighted_sum(&cols[a][r.clone()], &w[r.clone()]);
        }
        let s2 = crate::filter::kernel::weighted_sum(&w[r.clone()], &w[r]);
        (m, s2)
    };
    let parts: Vec<([f64; K], f64)> = if n >= PAR_MIN {
        (0..chunks).into_par_iter().map(first).collect()
    } else {
        (0..chunks).map(first).collect()
    };
    let mut mean = [0.0; K];
    let mut s2 = 0.0;
    for (m, q) in &parts {
        for a in 0..K {
            mean[a] += m[a];
        }
        s2 += q;
    }
    let mut cov = [[0.0; K]; K];
    let denom = 1.0 - s2;
    if denom <= 1e-12 {
        return (mean, cov);
    }
    let second = |c: usize| {
        let r = c * CHUNK..((c + 1) * CHUNK).min(n);
        let mut cc = [[0.0; K]; K];
        for a in 0..K {
            for b in a..K {
                cc[a][b] = crate::filter::kernel::weighted_cross(
                    &cols[a][r.clone()],
                    mean[a],
                    &cols[b][r.clone()],
                    mean[b],
                    &w[r.clone()],
                );
            }
        }
        cc
    };
    let parts: Vec<[[f64; K]; K]> = if n >= PAR_MIN {
        (0..chunks).into_par_iter().map(second).collect()
    } else {
        (0..chunks).map(second).collect()
    };
    for cc in &parts {
        for a in 0..K {
            for b in a..K {
                cov[a][b] += cc[a][b];
            }
        }
    }
    for a in 0..K {
        for b in a..K {
            cov[a][b] /= denom;
            cov[b][a] = cov[a][b];
        }
    }
    (mean, cov)
}

/// [`weighted_moments`] for three columns in one pass (shifted sums per
/// chunk, combined in chunk order): a third of the memory traffic.
fn moments_one_pass(cols: [&[f64]; 3], w: &[f64]) -> Option<([f64; 3], [[f64; 3]; 3])> {
    let n = w.len();
    if n == 0 {
        return None;
    }
    // The shift should lie inside the weighted cloud, or the shifted sums
    // cancel. Particle 0 usually does; if the mean lands far from it
    // relative to the spread, a second pass around the mean fixes it.
    let mut shift = [cols[0][0], cols[1][0], cols[2][0]];
    for _ in 0..2 {
        let (mean, cov) = shifted_moments(cols, w, shift);
        let far: f64 = (0..3).map(|a| (mean[a] - shift[a]).powi(2)).sum();
        let spread: f64 = cov[0][0] + cov[1][1] + cov[2][2];
        if far <= 1e4 * spread || far < 1e-6 {
            return Some((mean, cov));
        }
        shift = mean;
    }
    Some(shifted_moments(cols, w, shift))
}

fn shifted_moments(cols: [&[f64]; 3], w: &[f64], shift: [f64; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let n = w.len();
    let chunks = n.div_ceil(CHUNK);
    let part = |c: usize| {
        let r = c * CHUNK..((c + 1) * CHUNK).min(n);
        crate::filter::kernel::moments3(
            &cols[0][r.clone()],
            &cols[1][r.clone()],
            &cols[2][r.clone()],
            &w[r],
            shift,
        )
    };
    let parts: Vec<[f64; 10]> = if n >= PAR_MIN {
        (0..chunks).into_par_iter().map(part).collect()
    } else {
        (0..chunks).map(part).collect()
    };
    let mut t = [0.0; 10];
    for p in &parts {
        for k in 0..10 {
            t[k] += p[k];
        }
    }
    let s1 = [t[1], t[2], t[3]];
    let mean = [shift[0] + s1[0], shift[1] + s1[1], shift[2] + s1[2]];
    let mut cov = [[0.0; 3]; 3];
    let denom = 1.0 - t[0];
    if denom > 1e-12 {
        let idx = [[4, 5, 6], [5, 7, 8], [6, 8, 9]];
        for a in 0..3 {
            for b in a..3 {
                // sum w (x - m)(y - m) = S_ab - S_a S_b for normalised w
                cov[a][b] = (t[idx[a][b]] - s1[a] * s1[b]) / denom;
                cov[b][a] = cov[a][b];
            }
            cov[a][a] = cov[a][a].max(0.0);
        }
    }
    (mean, cov)
}

/// Normalise log-weights in place (log-sum-exp = 0) and write the linear
/// weights; returns (the log-sum-exp before, ESS), or `None` when no weight
/// is finite. Chunked and combined in a fixed order.
pub fn normalise(logw: &mut [f64], w: &mut Vec<f64>) -> Option<(f64, f64)> {
    use crate::filter::kernel::max_of;
    let maxes: Vec<f64> = if logw.len() >= PAR_MIN {
        logw.par_chunks(CHUNK).map(max_of).collect()
    } else {
        logw.chunks(CHUNK).map(max_of).collect()
    };
    normalise_below(logw, w, maxes.iter().copied().fold(f64::NEG_INFINITY, f64::max))
}

/// [`normalise`] of `out = logw + delta pending` (a pending NaN counting as
/// -inf), written into `out`: the tempered step of a tick in the passes of
/// the normalisation alone (no copy of the log-weights to step back to,
/// and the largest taken as the sum is written).
fn normalise_tempered(
    logw: &[f64],
    pending: &[f64],
    delta: f64,
    out: &mut Vec<f64>,
    w: &mut Vec<f64>,
) -> Option<(f64, f64)> {
    out.resize(logw.len(), 0.0);
    let max = tempered_into(logw, pending, delta, out);
    normalise_below(out, w, max)
}

/// `out = logw + delta pending` (a pending NaN counting as -inf) chunk by
/// chunk; returns the largest.
fn tempered_into(logw: &[f64], pending: &[f64], delta: f64, out: &mut [f64]) -> f64 {
    use crate::filter::kernel::tempered;
    let n = logw.len();
    let (pending, out) = (&pending[..n], &mut out[..n]);
    let maxes: Vec<f64> = if n >= PAR_MIN {
        logw.par_chunks(CHUNK)
            .zip(pending.par_chunks(CHUNK))
            .zip(out.par_chunks_mut(CHUNK))
            .map(|((l, p), o)| tempered(l, p, delta, o))
            .collect()
    } else {
        logw.chunks(CHUNK)
            .zip(pending.chunks(CHUNK))
            .zip(out.chunks_mut(CHUNK))
            .map(|((l, p), o)| tempered(l, p, delta, o))
            .collect()
    };
    maxes.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}

/// [`normalise`] given the largest log-weight.
fn normalise_below(logw: &mut [f64], w: &mut Vec<f64>, max: f64) -> Option<(f64, f64)> {
    use crate::filter::kernel::{exp_shifted, rescale};
    let n = logw.len();
    w.resize(n, 0.0);
    let par = n >= PAR_MIN;
    if !max.is_finite() {
        return None;
    }
    let sums: Vec<f64> = if par {
        logw.par_chunks(CHUNK)
            .zip(w.par_chunks_mut(CHUNK))
            .map(|(l, w)| exp_shifted(l, w, max))
            .collect()
    } else {
        logw.chunks(CHUNK)
            .zip(w.chunks_mut(CHUNK))
            .map(|(l, w)| exp_shifted(l, w, max))
            .collect()
    };
    let sum: f64 = sums.iter().sum();
    let lse = max + sum.ln();
    let scale = 1.0 / sum;
    let sq: Vec<f64> = if par {
        logw.par_chunks_mut(CHUNK)
            .zip(w.par_chunks_mut(CHUNK))
            .map(|(l, w)| rescale(l, w, lse, scale))
            .collect()
    } else {
        logw.chunks_mut(CHUNK)
            .zip(w.chunks_mut(CHUNK))
            .map(|(l, w)| rescale(l, w, lse, scale))
            .collect()
    };
    let s2: f64 = sq.iter().sum();
    Some((lse, 1.0 / s2))
}

/// `dst[j] = src[j]` where `take[j]`: a select per element, no branch.
fn select_into(dst: &mut [f64], src: &[f64], take: &[bool]) {
    for ((d, s), &t) in dst.iter_mut().zip(src).zip(take) {
        *d = if t { *s } else { *d };
    }
}

/// The next exponent to try in the search of a tempering stage, inside
/// the bracket [lo, hi] where ln(ESS / target) is `f_lo` >= 0 and `f_hi`
/// < 0: the secant point of ln ESS, which falls near its root in a few
/// tries (ln ESS is close to linear in the exponent), kept at least a tenth
/// of the bracket from either end so that the bracket shrinks by a tenth
/// or more at every try; the midpoint when the secant is not defined (an
/// ESS of 0 at `hi`).
fn next_temper_point(lo: f64, hi: f64, f_lo: f64, f_hi: f64) -> f64 {
    let width = hi - lo;
    let secant = if f_lo.is_finite() && f_hi.is_finite() && f_lo > f_hi {
        lo + width * f_lo / (f_lo - f_hi)
    } else {
        lo + 0.5 * width
    };
    secant.clamp(lo + 0.1 * width, hi - 0.1 * width)
}

/// ESS of the tempered weights exp(logw_i + delta pending_i) (a pending
/// NaN counts as -inf), 0 when none is finite: two passes (the largest,
/// then the exponentials), chunk by chunk and combined in chunk order, so
/// it does not depend on the number of threads. `lw` and `w` are scratch
/// columns of the cloud's length.
fn tempered_ess(logw: &[f64], pending: &[f64], delta: f64, lw: &mut [f64], w: &mut [f64]) -> f64 {
    use crate::filter::kernel::exp_shifted2;
    let n = logw.len();
    let (lw, w) = (&mut lw[..n], &mut w[..n]);
    let max = tempered_into(logw, pending, delta, lw);
    if !max.is_finite() {
        return 0.0;
    }
    let sums: Vec<(f64, f64)> = if n >= PAR_MIN {
        lw.par_chunks(CHUNK)
            .zip(w.par_chunks_mut(CHUNK))
            .map(|(l, w)| exp_shifted2(l, w, max))
            .collect()
    } else {
        lw.chunks(CHUNK)
            .zip(w.chunks_mut(CHUNK))
            .map(|(l, w)| exp_shifted2(l, w, max))
            .collect()
    };
    let (s1, s2) = sums.iter().fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
    if s2 > 0.0 {
        s1 * s1 / s2
    } else {
        0.0
    }
}

/// Pearson correlation of two columns, summed in index order (0 when
/// either is constant).
fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    if n < 2 {
        return 0.0;
    }
    let (ma, mb) = (
        a[..n].iter().sum::<f64>() / n as f64,
        b[..n].iter().sum::<f64>() / n as f64,
    );
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a[..n].iter().zip(&b[..n]) {
        let (dx, dy) = (x - ma, y - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    if saa > 0.0 && sbb > 0.0 {
        sab / (saa * sbb).sqrt()
    } else {
        0.0
    }
}

/// One independent RNG stream per chunk, derived from the master RNG.
fn chunk_rngs<R: RngCore>(master: &mut R, n: usize) -> Vec<Xoshiro256PlusPlus> {
    let base = master.next_u64();
    (0..n.div_ceil(CHUNK).max(1))
        .map(|c| Xoshiro256PlusPlus::seed_from_u64(base ^ (c as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)))
        .collect()
}

impl<M, L, R> Filter<M, L, R>
where
    M: MotionModel + Clone,
    L: MeasurementModel,
    L::Prepared: Serialize,
    R: RngCore + Clone,
{
    /// Draw the initial particles from the prior (Algorithm 1, lines 1-5).
    pub fn new(config: FilterConfig, motion: M, model: L, mut rng: R) -> Self {
        let n = config.particles;
        let uni = |rng: &mut R, lo: f64, hi: f64| -> Vec<f64> {
            (0..n)
                .map(|_| {
                    if hi > lo {
                        lo + (hi - lo) * rng.random::<f64>()
                    } else {
                        lo
                    }
                })
                .collect()
        };
        let pos = [
            uni(&mut rng, config.prior.min_m[0], config.prior.max_m[0]),
            uni(&mut rng, config.prior.min_m[1], config.prior.max_m[1]),
            uni(&mut rng, config.prior.min_m[2], config.prior.max_m[2]),
        ];
        let vel = if motion.has_velocity() {
            let (lo, hi) = config.prior.velocity_mps.unwrap_or(([0.0; 3], [0.0; 3]));
            Some([
                uni(&mut rng, lo[0], hi[0]),
                uni(&mut rng, lo[1], hi[1]),
                uni(&mut rng, lo[2], hi[2]),
            ])
        } else {
            None
        };
        let log_amp = config.prior.log_amp.map(|[lo, hi]| uni(&mut rng, lo, hi));
        let logw = vec![-(n as f64).ln(); n];
        let method = config.method;
        let state = FilterState {
            particles: Particles {
                pos,
                vel,
                log_amp,
                logw,
            },
            rng,
            t_s: 0.0,
            step: 0,
            pending: vec![0.0; n],
            pending_samples: 0,
            pending_max: f64::NEG_INFINITY,
            ll_past: if method == Method::ResampleMove {
                vec![0.0; n]
            } else {
                Vec::new()
            },
            history: History::default(),
            mcmc_scale: 2.38 / (config.prior.bounds().iter().filter(|(l, h)| h > l).count().max(1) as f64).sqrt(),
            counters: FilterCounters::default(),
            stage: 0,
            phase_breaks: Vec::new(),
            phase_hold_until: 0,
            moves_deferred: false,
            monitor: consistency::Monitor::default(),
        };
        Self::assemble(config, motion, model, state)
    }

    /// Rebuild a filter around a saved state (a checkpoint's).
    ///
    /// # Errors
    /// [`FilterError`] when the state does not fit `config` and `motion`:
    /// a column of the wrong length or with a number that is not finite,
    /// a velocity or amplitude column the model has not (or lacks), no
    /// finite weight, a negative time or a random-walk scale that is not
    /// positive.
    pub fn from_state(
        config: FilterConfig,
        motion: M,
        model: L,
        state: FilterState<L::Prepared, R>,
    ) -> Result<Self, FilterError> {
        state.check(&config, motion.has_velocity())?;
        Ok(Self::assemble(config, motion, model, state))
    }

    /// A filter around a state known to fit.
    fn assemble(config: FilterConfig, motion: M, model: L, state: FilterState<L::Prepared, R>) -> Self {
        Self {
            config,
            motion,
            model,
            state,
            weights: Vec::new(),
            weights_valid: false,
            ancestors: Vec::new(),
            scratch: Vec::new(),
            sweep_scratch: Vec::new(),
            fell_back: false,
        }
    }

    /// What the filter was set up with (the particle count follows
    /// [`Filter::resize`]).
    pub fn config(&self) -> &FilterConfig {
        &self.config
    }

    pub fn motion(&self) -> &M {
        &self.motion
    }

    pub fn model(&self) -> &L {
        &self.model
    }

    /// The whole state (what a checkpoint holds).
    pub fn state(&self) -> &FilterState<L::Prepared, R> {
        &self.state
    }

    /// The filter's time, s.
    pub fn time_s(&self) -> f64 {
        self.state.t_s
    }

    pub fn counters(&self) -> &FilterCounters {
        &self.state.counters
    }

    /// Drop the open tick's data (for benchmarks of the likelihood pass:
    /// the pass without its tick).
    pub fn discard_pending(&mut self) {
        self.settle();
        self.state.pending.iter_mut().for_each(|x| *x = 0.0);
        self.state.pending_samples = 0;
        self.state.pending_max = f64::NEG_INFINITY;
        self.state.history.drop_pending();
    }

    pub fn particles(&self) -> &Particles {
        &self.state.particles
    }

    /// The motion of the next prediction. While a phase stage is in force a
    /// moving emitter's tracks follow the exact constant-velocity model that
    /// the MCMC moves target (their diversity comes from the moves): the
    /// white acceleration's kicks, harmless next to the modulus's
    /// information, would blur a posterior of decimetres at every tick. A
    /// manoeuvre then shows as a phase slip, the filter falls back to a
    /// coarser stage and the kicks resume (docs/MODEL.md).
    fn motion_now(&self) -> M {
        let phase_in_force = self
            .config
            .phase
            .as_ref()
            .is_some_and(|c| c.ladder[self.state.stage.min(c.ladder.len() - 1)].degree().is_some());
        if phase_in_force && self.motion.has_velocity() {
            self.motion.quiet()
        } else {
            self.motion.clone()
        }
    }

    /// Apply the motion model from the filter's time to `t_s`. Earlier or
    /// equal times do nothing (a static emitter takes old data as they are).
    pub fn advance_to(&mut self, t_s: f64) {
        self.settle();
        let dt = t_s - self.state.t_s;
        if dt > 0.0 {
            if !self.motion.is_static() {
                let n = self.state.particles.len();
                let rngs = chunk_rngs(&mut self.state.rng, n);
                let motion = &self.motion_now();
                let chunks = self.state.particles.state_chunks(CHUNK);
                if n >= PAR_MIN {
                    chunks
                        .into_par_iter()
                        .zip(rngs)
                        .for_each(|(c, mut rng)| motion.predict(c, dt, &mut rng));
                } else {
                    chunks
                        .into_iter()
                        .zip(rngs)
                        .for_each(|(c, mut rng)| motion.predict(c, dt, &mut rng));
                }
            }
            self.state.t_s = t_s;
        }
    }

    /// Add one sample's log-likelihood to the open tick (Eq. 8). Samples of
    /// a tick may come in any order.
    pub fn assimilate(&mut self, obs: &L::Obs) {
        self.assimilate_batch(std::slice::from_ref(obs));
    }

    /// Run the work a tick closed by [`Filter::end_tick`] left for later:
    /// with `resample_move`, a tick whose weights call for a move but keep
    /// an ESS of at least [`DEFER_ESS`] N has its estimate made from those
    /// weights at once, and its tempering, resampling and MCMC moves run
    /// here. Every other method of the filter settles first, so calling this
    /// is never needed for correctness; the daemon calls it after publishing
    /// the estimate, so that the moves run off the latency path. The result
    /// is the same whenever it runs.
    pub fn settle(&mut self) {
        if !self.state.moves_deferred {
            return;
        }
        self.state.moves_deferred = false;
        self.weights_valid = false;
        self.temper(&Target::amplitude(), false);
        self.state.history.commit_pending();
        self.fold_history();
    }

    /// Whether [`Filter::settle`] has work to do.
    pub fn unsettled(&self) -> bool {
        self.state.moves_deferred
    }

    /// Close the open tick: weight, resample by the method's policy, and
    /// estimate (Algorithm 1, lines 10-17).
    pub fn end_tick(&mut self) -> Estimate {
        let mut e = self.close_tick();
        let silent = std::mem::take(&mut self.state.monitor.open_silent);
        let Some(cc) = self.config.consistency else {
            return e;
        };
        if e.status == FilterStatus::NoData && silent > 0 {
            e.status = FilterStatus::EmitterSilent;
        }
        let mut check = consistency::Consistency {
            inflation: 1.0,
            silent_samples: silent,
            receivers: Vec::new(),
        };
        if cc.window > 0 && e.samples > 0 && e.status != FilterStatus::Degenerate {
            let log_amp = e.amplitude.map(|[m, _]| m.ln());
            let phase = match (e.stage.and_then(Stage::degree), &self.config.phase) {
                (Some(degree), Some(pc)) => Some(consistency::PhaseJudged {
                    degree,
                    sigma_turns: pc.sigma_turns,
                    max_gap_s: pc.max_gap_s,
                }),
                _ => None,
            };
            let (at, log_amp) = if phase.is_some() {
                (e.mean_m, log_amp)
            } else {
                self.best_fit(e.mean_m, log_amp)
            };
            let judgement = self.state.monitor.check(&self.model, cc.lags(), at, log_amp, phase);
            let (cov, inflation) = judgement.inflate(&e.cov_m2);
            // a receiver whose own residuals do not fit says so even where
            // the others' information dilutes its share of the inflation:
            // the model the estimate rests on is wrong for it
            let misfit = judgement.worst_receiver() > consistency::INCONSISTENT;
            // the status reads the misfit the data show, not the allowance
            // made for the samples too few to be judged
            let misfit_inflation = judgement.misfit(&e.cov_m2);
            check.receivers = judgement.receivers;
            self.state.monitor.carry = consistency::Carry::default();
            if inflation > 1.0 {
                check.inflation = inflation;
                self.state.monitor.carry = consistency::Carry::between(&e.cov_m2, &cov, inflation);
                e.cov_m2 = cov;
            }
            if (misfit || misfit_inflation > consistency::INCONSISTENT) && e.status == FilterStatus::Ok {
                e.status = FilterStatus::Inconsistent;
            }
        } else if self.state.monitor.carry.inflation > 1.0 {
            // nothing to judge: the cloud stands, and so does its misfit
            self.state.monitor.carry.apply(&mut e.cov_m2);
            check.inflation = self.state.monitor.carry.inflation;
        }
        self.state.monitor.close_tick();
        e.consistency = Some(check);
        e
    }

    /// [`Filter::end_tick`] before the self-check.
    fn close_tick(&mut self) -> Estimate {
        self.settle();
        let samples = self.state.pending_samples;
        self.state.pending_samples = 0;
        self.state.step += 1;
        self.state.counters.ticks += 1;
        if samples == 0 {
            let ess = resample::ess_of_log_weights(&self.state.particles.logw);
            return self.estimate(ess, samples, FilterStatus::NoData, 0.0, false);
        }
        // The emitter transmits to every receiver or to none: when most of
        // the tick's samples held the receivers' noise alone, so did the
        // others (noise that passed for a far, weak emitter), and the tick
        // is silent: nothing of it is assimilated.
        let held = self.state.monitor.open_silent;
        if held > samples && self.config.consistency.is_some_and(|c| c.silence) {
            self.discard_pending();
            self.state.monitor.take_back_open();
            self.state.counters.silent_ticks += 1;
            let ess = resample::ess_of_log_weights(&self.state.particles.logw);
            return self.estimate(ess, 0, FilterStatus::NoData, 0.0, false);
        }
        // Degenerate data: no particle has a finite likelihood.
        let any_finite = self.state.pending_max > f64::NEG_INFINITY;
        if !any_finite {
            self.discard_pending();
            self.state.counters.degenerate_ticks += 1;
            let ess = resample::ess_of_log_weights(&self.state.particles.logw);
            return self.estimate(ess, samples, FilterStatus::Degenerate, f64::NEG_INFINITY, false);
        }
        let (ess, log_evidence, resampled) = match self.config.method {
            Method::ResampleMove => self.end_tick_resample_move(),
            method => self.end_tick_reweight(method),
        };
        self.state.pending_max = f64::NEG_INFINITY;
        let status = if ess < 2.0 {
            FilterStatus::Collapsed
        } else {
            FilterStatus::Ok
        };
        self.estimate(ess, samples, status, log_evidence, resampled)
    }

    /// `paper`, `sir` and `liu_west`: w_k = w_{k-1} p(d | m).
    fn end_tick_reweight(&mut self, method: Method) -> (f64, f64, bool) {
        use crate::filter::kernel::{add_pending, exp_shifted2, rescale};
        let p = &mut self.state.particles;
        let n = p.len();
        let par = n >= PAR_MIN;
        // logw += pending (pending cleared), then unnormalised weights: two
        // passes; the third (normalising logw) only when no resampling
        // follows, since resampling resets the weights anyway.
        let (logw, pending) = (&mut p.logw, &mut self.state.pending);
        let maxes: Vec<f64> = if par {
            logw.par_chunks_mut(CHUNK)
                .zip(pending.par_chunks_mut(CHUNK))
                .map(|(l, q)| add_pending(l, q))
                .collect()
        } else {
            logw.chunks_mut(CHUNK)
                .zip(pending.chunks_mut(CHUNK))
                .map(|(l, q)| add_pending(l, q))
                .collect()
        };
        let max = maxes.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !max.is_finite() {
            // the data ruled out every particle that still had weight:
            // restart the weights on the same cloud rather than keep -inf
            let uniform = -(n as f64).ln();
            logw.iter_mut().for_each(|l| *l = uniform);
            self.weights_valid = false;
            return (0.0, f64::NEG_INFINITY, false);
        }
        self.weights.resize(n, 0.0);
        let w = &mut self.weights;
        let sums: Vec<(f64, f64)> = if par {
            logw.par_chunks(CHUNK)
                .zip(w.par_chunks_mut(CHUNK))
                .map(|(l, w)| exp_shifted2(l, w, max))
                .collect()
        } else {
            logw.chunks(CHUNK)
                .zip(w.chunks_mut(CHUNK))
                .map(|(l, w)| exp_shifted2(l, w, max))
                .collect()
        };
        let sum: f64 = sums.iter().map(|s| s.0).sum();
        let sum2: f64 = sums.iter().map(|s| s.1).sum();
        let log_evidence = max + sum.ln();
        let ess = sum * sum / sum2;
        let must = match method {
            Method::Paper => true,
            _ => ess < self.config.ess_threshold * n as f64,
        };
        let scale = 1.0 / sum;
        if must {
            // systematic resampling takes unnormalised weights; the others
            // want them normalised
            if self.config.resampling != Resampling::Systematic {
                if par {
                    w.par_chunks_mut(CHUNK)
                        .for_each(|c| c.iter_mut().for_each(|x| *x *= scale));
                } else {
                    w.iter_mut().for_each(|x| *x *= scale);
                }
            }
            self.resample();
            if method == Method::LiuWest {
                self.liu_west_jitter();
            }
        } else {
            if par {
                logw.par_chunks_mut(CHUNK)
                    .zip(w.par_chunks_mut(CHUNK))
                    .for_each(|(l, w)| {
                        rescale(l, w, log_evidence, scale);
                    });
            } else {
                logw.chunks_mut(CHUNK).zip(w.chunks_mut(CHUNK)).for_each(|(l, w)| {
                    rescale(l, w, log_evidence, scale);
                });
            }
            self.weights_valid = true;
        }
        (ess, log_evidence, must)
    }

    /// Resample the cloud to `n` particles between ticks: systematic draws
    /// from the current weights, equal weights after, every per-particle
    /// cache carried by its ancestor. The daemon's overload policy sheds
    /// particles with it and restores them. Returns false (and does
    /// nothing) while a tick is open, for `n == 0`, or when the cloud has
    /// `n` particles already, or no particle has a finite weight.
    pub fn resize(&mut self, n: usize) -> bool {
        let old = self.state.particles.len();
        if n == 0 || n == old || self.state.pending_samples > 0 {
            return false;
        }
        self.settle();
        let logw = &self.state.particles.logw;
        let max = crate::filter::kernel::max_of(logw);
        if !max.is_finite() {
            return false;
        }
        let mut w = vec![0.0; old];
        let sum = crate::filter::kernel::exp_shifted(logw, &mut w, max);
        w.iter_mut().for_each(|x| *x /= sum);
        resample::resample(Resampling::Systematic, &w, n, &mut self.state.rng, &mut self.ancestors);
        self.state.particles.gather(&self.ancestors, &mut self.scratch, &[]);
        if !self.state.ll_past.is_empty() {
            self.scratch.clear();
            self.scratch
                .extend(self.ancestors.iter().map(|&a| self.state.ll_past[a as usize]));
            std::mem::swap(&mut self.state.ll_past, &mut self.scratch);
        }
        self.state.pending.clear();
        self.state.pending.resize(n, 0.0);
        self.state.pending_max = f64::NEG_INFINITY;
        self.config.particles = n;
        self.weights.clear();
        self.weights.resize(n, 1.0 / n as f64);
        self.weights_valid = true;
        true
    }

    /// Resample the cloud from `self.weights` (already normalised).
    fn resample(&mut self) {
        let n = self.config.particles;
        resample::resample(
            self.config.resampling,
            &self.weights,
            n,
            &mut self.state.rng,
            &mut self.ancestors,
        );
        let uniform = self.uniform_columns();
        self.state
            .particles
            .gather(&self.ancestors, &mut self.scratch, &uniform);
        // uniform after resampling
        particles::fill_column(&mut self.weights, n, 1.0 / n as f64);
        self.weights_valid = true;
        if !self.state.ll_past.is_empty() {
            for col in [&mut self.state.ll_past, &mut self.state.pending] {
                self.scratch.resize(n, 0.0);
                for (s, &a) in self.scratch.iter_mut().zip(&self.ancestors) {
                    *s = col[a as usize];
                }
                std::mem::swap(col, &mut self.scratch);
            }
        }
        self.state.counters.resamples += 1;
    }

    /// The state columns whose value every particle shares, now and after
    /// any tick: a zero-width prior that neither the motion's noise nor (for
    /// a position) a spread velocity moves. MCMC moves and Liu-West touch
    /// only the columns with prior width, and a restart draws from the prior.
    fn uniform_columns(&self) -> Vec<bool> {
        let b = self.config.prior.bounds();
        let fixed = |c: usize| b[c].1 <= b[c].0;
        let has_vel = self.state.particles.vel.is_some();
        let motion_cols = if has_vel { 6 } else { 3 };
        (0..b.len())
            .map(|c| {
                if c >= motion_cols {
                    return fixed(c); // ln|s|: no motion
                }
                let axis = c % 3;
                let velocity_fixed = c >= 3 || !has_vel || fixed(3 + axis);
                fixed(c) && velocity_fixed && !self.motion.adds_noise(axis)
            })
            .collect()
    }

    /// Liu-West shrinkage: theta <- a theta + (1 - a) mean + h N(0, cov),
    /// a = (3 delta - 1) / (2 delta), h^2 = 1 - a^2, delta = 0.98. Mean and
    /// covariance of the cloud are kept; only the active columns move.
    fn liu_west_jitter(&mut self) {
        let delta: f64 = 0.98;
        let a = (3.0 * delta - 1.0) / (2.0 * delta);
        let h = (1.0 - a * a).sqrt();
        let (mean, chol, active) = self.cloud_gaussian();
        let n = self.state.particles.len();
        let mut rngs = chunk_rngs(&mut self.state.rng, n);
        let k = active.len();
        let mut z = vec![0.0; k];
        let mut cols = self.state.particles.columns_mut();
        for i in 0..n {
            let rng = &mut rngs[i / CHUNK];
            for v in z.iter_mut() {
                *v = StandardNormal.sample(rng);
            }
            for (r, &c) in active.iter().enumerate() {
                let noise: f64 = (0..=r).map(|s| chol[r][s] * z[s]).sum();
                let x = &mut cols[c][i];
                *x = a * *x + (1.0 - a) * mean[r] + h * noise;
            }
        }
    }

    /// Mean and Cholesky factor of the (uniformly weighted) cloud over its
    /// active columns (those whose prior has width), and those columns.
    fn cloud_gaussian(&self) -> (Vec<f64>, Vec<Vec<f64>>, Vec<usize>) {
        let bounds = self.config.prior.bounds();
        let active: Vec<usize> = bounds
            .iter()
            .enumerate()
            .filter(|(_, (l, h))| h > l)
            .map(|(i, _)| i)
            .collect();
        let cols = self.state.particles.columns();
        let n = self.state.particles.len() as f64;
        let k = active.len();
        let mean: Vec<f64> = active.iter().map(|&c| cols[c].iter().sum::<f64>() / n).collect();
        let mut cov = vec![vec![0.0; k]; k];
        for r in 0..k {
            for s in 0..=r {
                let v = cols[active[r]]
                    .iter()
                    .zip(cols[active[s]].iter())
                    .map(|(x, y)| (x - mean[r]) * (y - mean[s]))
                    .sum::<f64>()
                    / (n - 1.0).max(1.0);
                cov[r][s] = v;
                cov[s][r] = v;
            }
        }
        (mean, cholesky_jittered(&cov, &bounds, &active), active)
    }

    /// `resample_move`: the phase stage for this tick (switching, with its
    /// own tempering, when it changes), then adaptive tempering of the open
    /// tick's likelihood; the history is committed and folded after it.
    fn end_tick_resample_move(&mut self) -> (f64, f64, bool) {
        self.fell_back = false;
        let target = if self.config.phase.is_some() {
            let (target, switched) = self.phase_prelude();
            let n = self.state.particles.len();
            let mut cur = vec![0.0; n];
            if switched {
                // the cloud moved: the open tick's terms again, whole
                let mut past = vec![0.0; n];
                self.target_columns_all(&target, &mut past, &mut cur);
                self.state.pending = cur;
            } else {
                self.phase_increment(&target, &mut cur);
                for (p, c) in self.state.pending.iter_mut().zip(&cur) {
                    *p += c;
                }
            }
            target
        } else {
            Target::amplitude()
        };
        // without phase stages, a tick that needs a move but keeps enough
        // ESS is estimated now and moved later (`settle`)
        let defer = self.config.phase.is_none();
        let out = self.temper(&target, defer);
        if !self.state.moves_deferred {
            self.state.history.commit_pending();
            self.fold_history();
        }
        out
    }

    /// Decide the stage of this tick from the cloud as it stands (module
    /// [`phase`]): fall back on a slip, lock on when the next finer stage's
    /// test passes. When the stage or the chains change, the cloud is
    /// tempered from the old target to the new over the completed ticks (its
    /// evidence is not the tick's). Returns the tick's target and whether a
    /// switch happened.
    fn phase_prelude(&mut self) -> (Target<L::Prepared>, bool) {
        let cfg = self.config.phase.clone().expect("phase stages");
        let ladder = &cfg.ladder;
        self.state.counters.stage_ticks.resize(ladder.len(), 0);
        let old = self.state.stage.min(ladder.len() - 1);
        let plan_old = self.phase_plan();
        let n = self.state.particles.len();
        let w = self.weights_or(&vec![1.0 / n as f64; n]);
        let p = &self.state.particles;
        let (mean, _) = weighted_moments([&p.pos[0][..], &p.pos[1][..], &p.pos[2][..]], &w);
        let t_now = self.state.t_s;
        let track_mean = p.vel.as_ref().map(|v| {
            let (m, _) = weighted_moments([&v[0][..], &v[1][..], &v[2][..]], &w);
            (m, t_now)
        });
        let mut new = old;
        let mut new_breaks = Vec::new();
        if let Some(deg) = ladder[old].degree() {
            // the noise the chains show under the stage in force: more than
            // the stage can unwrap (an error on the receiver positions, a
            // drifting oscillator) sends it back, and keeps it out for a
            // while (doubling at each repeat)
            let (sd, nu) = phase::noise_at(&self.model, &plan_old, deg, mean, track_mean);
            let diff_sd = sd * cfg.difference_noise_turns(deg) / cfg.sigma_turns;
            if nu >= 20.0 && diff_sd > phase::MAX_DIFFERENCE_NOISE_TURNS {
                new = old - 1;
                self.fell_back = true;
                self.state.counters.stage_fallbacks += 1;
                self.state.counters.phase_noisy += 1;
                let doublings = (self.state.counters.phase_noisy - 1).min(10) as u32;
                self.state.phase_hold_until = self.state.step + (phase::NOISY_HOLD_TICKS << doublings);
            } else {
                let threshold = phase::slip_threshold(if nu >= 20.0 { diff_sd } else { 0.0 });
                let slips = phase::slips_at(&self.model, &plan_old, deg, mean, track_mean, threshold);
                if !slips.is_empty() {
                    new_breaks = slips;
                    new = old - 1;
                    self.fell_back = true;
                    self.state.counters.stage_fallbacks += 1;
                }
            }
        }
        if !self.fell_back
            && old + 1 < ladder.len()
            && cfg.usable(ladder[old + 1])
            && self.state.step >= self.state.phase_hold_until
        {
            let deg = ladder[old + 1].degree().expect("a phase stage");
            let cols = [&p.pos[0][..], &p.pos[1][..], &p.pos[2][..]];
            let track = p.vel.as_ref().map(|v| ([&v[0][..], &v[1][..], &v[2][..]], t_now));
            if phase::lockable(&self.model, &plan_old, deg, cols, track, &w) {
                // the first lock from the modulus: the chains must not show
                // more noise than the stage can unwrap (finer locks follow a
                // stage whose noise is already watched; from its cloud the
                // finer stage's noise at the mean would read high)
                let quiet = ladder[old].degree().is_some() || {
                    let (sd, nu) = phase::noise_at(&self.model, &plan_old, deg, mean, track_mean);
                    nu < 20.0
                        || sd * cfg.difference_noise_turns(deg) / cfg.sigma_turns <= phase::MAX_DIFFERENCE_NOISE_TURNS
                };
                let threshold = phase::slip_threshold(cfg.difference_noise_turns(deg));
                let slips = phase::slips_at(&self.model, &plan_old, deg, mean, track_mean, threshold);
                if !quiet {
                    // stays coarser this tick
                } else if slips.is_empty() {
                    new = old + 1;
                } else if ladder[old].degree().is_none() {
                    // slips seen before any phase is in force: cut there
                    new_breaks = slips;
                }
            }
        }
        self.state.counters.phase_slips += new_breaks.len() as u64;
        let chains_changed = !new_breaks.is_empty();
        for b in &new_breaks {
            let model = &self.model;
            self.state.monitor.cut(b.chain, |s| model.sample_time(s) >= b.t_s);
        }
        self.state.phase_breaks.extend(new_breaks);
        self.prune_breaks();
        self.state.stage = new;
        self.state.counters.stage_ticks[new] += 1;
        let plan_new = if chains_changed {
            self.phase_plan()
        } else {
            plan_old.clone()
        };
        let (d_old, d_new) = (ladder[old].degree(), ladder[new].degree());
        let switched = (new != old || chains_changed) && (d_old.is_some() || d_new.is_some());
        if switched {
            let sw = Target {
                from: d_old,
                to: d_new,
                plan_from: plan_old,
                plan_to: plan_new.clone(),
                same: false,
                with_pending: false,
                sigma_turns: cfg.sigma_turns,
                noise_dof: cfg.noise_dof,
            };
            let mut inc = vec![0.0; n];
            self.phase_increment(&sw, &mut inc);
            let tick = std::mem::replace(&mut self.state.pending, inc);
            self.temper(&sw, false);
            self.state.pending = tick;
        }
        let target = Target {
            from: d_new,
            to: d_new,
            plan_from: plan_new.clone(),
            plan_to: plan_new,
            same: true,
            with_pending: true,
            sigma_turns: cfg.sigma_turns,
            noise_dof: cfg.noise_dof,
        };
        (target, switched)
    }

    /// Phase stages: the chain segments over the samples the filter holds
    /// (one per receiver, plus one per gap or slip that broke a chain), for
    /// health; 0 without phase stages.
    pub fn phase_segments(&self) -> usize {
        if self.config.phase.is_none() {
            return 0;
        }
        self.phase_plan().segments.len()
    }

    /// The chains of every sample the phase stages may read: those kept for
    /// the phase beyond the window, the raw window, the open tick's.
    fn phase_plan(&self) -> phase::Plan<L::Prepared> {
        let h = &self.state.history;
        let max_gap = self.config.phase.as_ref().map_or(f64::INFINITY, |c| c.max_gap_s);
        phase::Plan::new(
            &self.model,
            h.phase_only
                .iter()
                .chain(h.raw.iter())
                .map(|s| (*s, false))
                .chain(h.pending.iter().map(|s| (*s, true))),
            max_gap,
            &self.state.phase_breaks,
        )
    }

    /// Forget breaks older than every sample the chains still hold.
    fn prune_breaks(&mut self) {
        let h = &self.state.history;
        let oldest = h
            .phase_only
            .front()
            .or(h.raw.front())
            .or(h.pending.first())
            .map(|s| self.model.sample_time(s));
        if let Some(t0) = oldest {
            self.state.phase_breaks.retain(|b| b.t_s >= t0);
        }
    }

    /// `out[i] = phase_to(G_i) - phase_from(G_i)` for the current particles:
    /// the phase part of the target's step beyond the cached past.
    fn phase_increment(&self, target: &Target<L::Prepared>, out: &mut [f64]) {
        let n = out.len();
        out.iter_mut().for_each(|v| *v = 0.0);
        let p = &self.state.particles;
        let t_now = self.state.t_s;
        let model = &self.model;
        let run = |(c, out): (usize, &mut [f64])| {
            let r = c * CHUNK..c * CHUNK + out.len();
            let pos = [&p.pos[0][r.clone()], &p.pos[1][r.clone()], &p.pos[2][r.clone()]];
            let track = p
                .vel
                .as_ref()
                .map(|v| ([&v[0][r.clone()], &v[1][r.clone()], &v[2][r.clone()]], t_now));
            let mut past = vec![0.0; out.len()];
            target.phase_columns(model, pos, track, &mut past, out);
        };
        if n >= PAR_MIN {
            out.par_chunks_mut(CHUNK).enumerate().for_each(run);
        } else {
            out.chunks_mut(CHUNK).enumerate().for_each(run);
        }
    }

    /// The target's (past, cur) for every current particle.
    fn target_columns_all(&self, target: &Target<L::Prepared>, past: &mut [f64], cur: &mut [f64]) {
        let n = past.len();
        let p = &self.state.particles;
        let t_now = self.state.t_s;
        let history = &self.state.history;
        let model = &self.model;
        let run = |(c, (past, cur)): (usize, (&mut [f64], &mut [f64]))| {
            let r = c * CHUNK..c * CHUNK + past.len();
            let pos = [&p.pos[0][r.clone()], &p.pos[1][r.clone()], &p.pos[2][r.clone()]];
            let la = p.log_amp.as_ref().map(|l| &l[r.clone()]);
            let track = p
                .vel
                .as_ref()
                .map(|v| ([&v[0][r.clone()], &v[1][r.clone()], &v[2][r.clone()]], t_now));
            target.columns(history, model, pos, la, track, past, cur);
        };
        if n >= PAR_MIN {
            past.par_chunks_mut(CHUNK)
                .zip(cur.par_chunks_mut(CHUNK))
                .enumerate()
                .for_each(run);
        } else {
            past.chunks_mut(CHUNK)
                .zip(cur.chunks_mut(CHUNK))
                .enumerate()
                .for_each(run);
        }
    }

    /// Adaptive tempering of `pending` onto the cached `ll_past`, each
    /// stage followed by resampling and MCMC moves towards `target`; at the
    /// end `pending` is added to `ll_past` and cleared.
    /// With `defer`, a tick whose whole step leaves the ESS below the target
    /// but at least [`DEFER_ESS`] N stops after that step: the weights are
    /// its importance weights (for the estimate), the log-weights are put
    /// back, and `moves_deferred` is set for [`Filter::settle`].
    fn temper(&mut self, target: &Target<L::Prepared>, defer: bool) -> (f64, f64, bool) {
        let n = self.config.particles;
        let target_ess = self.config.ess_threshold * n as f64;
        let mut phi = 0.0f64;
        let mut log_evidence = 0.0;
        let mut ess_first = f64::NAN;
        let mut resampled = false;
        for stage in 0..MAX_TEMPER_STAGES {
            let remaining = 1.0 - phi;
            // the whole remaining step first: its normalisation gives its ESS
            // (most ticks stop here, without a separate ESS pass); the
            // stage's start is kept in the resampling's scratch column
            // (the step is tried in the scratch column: the log-weights
            // stay at the stage's start until it is taken)
            let mut saved = std::mem::take(&mut self.scratch);
            let mut norm = normalise_tempered(
                &self.state.particles.logw,
                &self.state.pending,
                remaining,
                &mut saved,
                &mut self.weights,
            );
            let full = norm.map_or(0.0, |(_, e)| e);
            if ess_first.is_nan() {
                ess_first = full;
                if defer && full < target_ess && full >= DEFER_ESS * n as f64 {
                    if let Some((lse, _)) = norm {
                        self.scratch = saved;
                        self.weights_valid = true;
                        self.state.moves_deferred = true;
                        return (full, lse, true);
                    }
                }
            }
            let delta = if full >= target_ess || stage + 1 == MAX_TEMPER_STAGES {
                std::mem::swap(&mut self.state.particles.logw, &mut saved);
                remaining
            } else {
                // too far: a bracketed search from the stage's start for
                // ESS(delta) = target, ESS(lo) >= target kept, to within 2 %
                // of the target's ESS or 1e-4 of the step (the tried step's
                // column serves as the search's scratch)
                let (logw, pending) = (&self.state.particles.logw, &self.state.pending);
                let w_scratch = &mut self.weights;
                let mut ess_at = |delta: f64| tempered_ess(logw, pending, delta, &mut saved, w_scratch);
                // f = ln(ESS / target): f(lo) >= 0 > f(hi). ESS(0) is at most
                // N (the guess at lo until a point is tried there).
                let gap = |e: f64| (e / target_ess).ln();
                let (mut lo, mut hi) = (0.0, remaining);
                let (mut f_lo, mut f_hi) = (gap(n as f64), gap(full));
                for _ in 0..50 {
                    let mid = next_temper_point(lo, hi, f_lo, f_hi);
                    let e = ess_at(mid);
                    if e >= target_ess {
                        lo = mid;
                        f_lo = gap(e);
                        if e <= 1.02 * target_ess {
                            break;
                        }
                    } else {
                        hi = mid;
                        f_hi = gap(e);
                    }
                    if hi - lo <= 1e-4 * remaining {
                        break;
                    }
                }
                let delta = lo.max(remaining * 1e-9);
                norm = normalise_tempered(
                    &self.state.particles.logw,
                    &self.state.pending,
                    delta,
                    &mut saved,
                    &mut self.weights,
                );
                std::mem::swap(&mut self.state.particles.logw, &mut saved);
                delta
            };
            self.scratch = saved;
            self.weights_valid = norm.is_some();
            let (lse, ess) = norm.unwrap_or((f64::NEG_INFINITY, 0.0));
            log_evidence += lse;
            phi += delta;
            self.state.counters.temper_stages += 1;
            if ess < target_ess || phi < 1.0 {
                self.resample();
                resampled = true;
                self.mcmc_moves(phi, target);
            }
            if phi >= 1.0 {
                break;
            }
        }
        for (past, cur) in self.state.ll_past.iter_mut().zip(&self.state.pending) {
            *past += nan_to_neg_inf(*cur);
        }
        self.state.pending.iter_mut().for_each(|l| *l = 0.0);
        (ess_first, log_evidence, resampled)
    }

    /// The target of the completed ticks as they stand: the stage in force
    /// over the current chains.
    fn past_target(&self) -> Target<L::Prepared> {
        match &self.config.phase {
            None => Target::amplitude(),
            Some(cfg) => {
                let d = cfg.ladder[self.state.stage.min(cfg.ladder.len() - 1)].degree();
                let plan = if d.is_some() {
                    self.phase_plan()
                } else {
                    phase::Plan::default()
                };
                Target {
                    from: d,
                    to: d,
                    plan_from: plan.clone(),
                    plan_to: plan,
                    same: true,
                    with_pending: true,
                    sigma_turns: cfg.sigma_turns,
                    noise_dof: cfg.noise_dof,
                }
            }
        }
    }

    /// Random-walk Metropolis sweeps targeting prior x exp(ll_past + phi
    /// ll_open_tick), with a proposal from the cloud's covariance.
    fn mcmc_moves(&mut self, phi: f64, target: &Target<L::Prepared>) {
        let screen = self.delayed_acceptance_screen(target);
        self.mcmc_sweeps(phi, target, screen);
    }

    /// [`Filter::mcmc_moves`] with the delayed-acceptance screen given
    /// (`None`: every proposal evaluated exactly).
    fn mcmc_sweeps(&mut self, phi: f64, target: &Target<L::Prepared>, screen: Option<history::TaylorSummary>) {
        let sweeps = self.config.mcmc_moves;
        if sweeps == 0 {
            return;
        }
        let bounds = self.config.prior.bounds();
        let n = self.state.particles.len();
        let t_now = self.state.t_s;
        if self.state.particles.vel.is_some() {
            // process noise moved the particles off the tracks their cached
            // log-likelihood was computed on
            self.refresh_ll_past(target);
        }
        let moving = self.state.particles.vel.is_some();
        let has_log_amp = self.state.particles.log_amp.is_some();
        let dim = self.state.particles.dim();
        // the cloud as the resampling left it, to see how far the sweeps
        // have carried it away from its copies: on a systematic subset of at
        // most MIXING_PROBE particles (a correlation's estimate, not a copy
        // of the cloud)
        let stride = n.div_ceil(MIXING_PROBE).max(1);
        let probe = |cols: &[&Vec<f64>]| -> Vec<Vec<f64>> {
            cols.iter()
                .map(|c| c.iter().step_by(stride).copied().collect())
                .collect()
        };
        let start = probe(&self.state.particles.columns());
        let stop_at = self.config.mcmc_mixed_correlation;
        for done in 0..sweeps {
            let (_, chol, active) = self.cloud_gaussian();
            let scale = self.state.mcmc_scale;
            let rngs = chunk_rngs(&mut self.state.rng, n);
            // Proposals, their log-likelihoods and the accept step chunk by
            // chunk, each chunk with its own stream (in parallel and
            // deterministic) and its own slices of the columns.
            let st = &mut self.state;
            let (history, model) = (&st.history, &self.model);
            let mut columns = st.particles.columns_mut();
            let mut per_chunk: Vec<Vec<&mut [f64]>> = (0..rngs.len()).map(|_| Vec::with_capacity(dim)).collect();
            for col in columns.iter_mut() {
                for (c, slice) in col.chunks_mut(CHUNK).enumerate() {
                    per_chunk[c].push(slice);
                }
            }
            let screen = screen.as_ref();
            let sweep =
                |(((mut cols, ll_past), pending), mut rng): SweepChunk<'_>, buf: &mut SweepScratch| -> (u64, u64) {
                    let len = ll_past.len();
                    let SweepScratch {
                        theta,
                        step,
                        keep,
                        z,
                        log_u,
                        past,
                        cur,
                        ..
                    } = &mut *buf;
                    theta.resize_with(cols.len(), Vec::new);
                    for (t, c) in theta.iter_mut().zip(cols.iter()) {
                        t.clear();
                        t.extend_from_slice(c);
                    }
                    // the proposals' normals, a column per moving coordinate
                    // (vectorised draws), and the uniforms of the accept step
                    // (both written whole by the fills)
                    z.resize(active.len() * len, 0.0);
                    crate::filter::kernel::fill_normals(&mut rng, z);
                    log_u.resize(len, 0.0);
                    crate::filter::kernel::fill_log_uniforms(&mut rng, log_u);
                    // theta_k += scale * sum_{s <= r} L[r][s] z_s, a column at a
                    // time (the sum in the same order as per particle)
                    step.resize(len, 0.0);
                    for (r, &k) in active.iter().enumerate() {
                        step.fill(0.0);
                        for (s, lrs) in chol[r].iter().take(r + 1).enumerate() {
                            for (acc, zs) in step.iter_mut().zip(&z[s * len..(s + 1) * len]) {
                                *acc += lrs * zs;
                            }
                        }
                        for (t, d) in theta[k].iter_mut().zip(step.iter()) {
                            *t += scale * d;
                        }
                    }
                    // The prior is on the state at t = 0: a moving particle's
                    // position is checked where its track was then (the target
                    // follows samples back along the track, exact for q = 0),
                    // so an emitter that has left the initial box is still
                    // reachable.
                    keep.clear();
                    keep.resize(len, true);
                    for &k in active.iter() {
                        let (b_lo, b_hi) = bounds[k];
                        if moving && k < 3 {
                            let (p, v) = (&theta[k], &theta[3 + k]);
                            for ((kp, x), u) in keep.iter_mut().zip(p).zip(v) {
                                let at0 = x - u * t_now;
                                *kp &= at0 >= b_lo && at0 <= b_hi;
                            }
                        } else {
                            for (kp, x) in keep.iter_mut().zip(&theta[k]) {
                                *kp &= *x >= b_lo && *x <= b_hi;
                            }
                        }
                    }
                    if let Some(screen) = screen {
                        return delayed_acceptance(
                            screen,
                            DelayedChunk {
                                history,
                                model,
                                target,
                                phi,
                                dim,
                                has_log_amp,
                            },
                            (&mut cols, ll_past, pending),
                            buf,
                            &mut rng,
                        );
                    }
                    past.resize(len, 0.0);
                    cur.resize(len, 0.0);
                    {
                        let pos = [&theta[0][..], &theta[1][..], &theta[2][..]];
                        let la = has_log_amp.then(|| &theta[dim - 1][..]);
                        let track = moving.then(|| ([&theta[3][..], &theta[4][..], &theta[5][..]], t_now));
                        target.columns(history, model, pos, la, track, past, cur);
                    }
                    // the accept step as selects, column by column (the
                    // decisions are coin flips: a branch per particle would
                    // mispredict half the time)
                    for j in 0..len {
                        let old = ll_past[j] + phi * nan_to_neg_inf(pending[j]);
                        let new = past[j] + phi * cur[j];
                        keep[j] &= new.is_finite() && log_u[j] < new - old;
                    }
                    let accepted = keep.iter().filter(|&&a| a).count() as u64;
                    for (col, t) in cols.iter_mut().zip(theta.iter()) {
                        select_into(col, t, keep);
                    }
                    select_into(ll_past, past, keep);
                    select_into(pending, cur, keep);
                    (accepted, len as u64)
                };
            let add = |a: (u64, u64), b: (u64, u64)| (a.0 + b.0, a.1 + b.1);
            let slots = rayon::current_num_threads() + 1;
            if self.sweep_scratch.len() < slots {
                self.sweep_scratch.resize_with(slots, Default::default);
            }
            let bufs = &self.sweep_scratch;
            // the running thread's buffers (a fresh set if they are in use,
            // as by a chunk that waits on this thread for a nested job)
            let sweep = |chunk: SweepChunk<'_>| -> (u64, u64) {
                let slot = rayon::current_thread_index().map_or(0, |i| i + 1);
                match bufs.get(slot).and_then(|b| b.try_lock().ok()) {
                    Some(mut buf) => sweep(chunk, &mut buf),
                    None => sweep(chunk, &mut SweepScratch::default()),
                }
            };
            // a sweep costs a pass over every raw sample per particle: worth
            // the threads long before a tick's pass is (the chunks and their
            // streams are the same either way)
            let work = n * (history.raw_len() + history.pending.len() + 1);
            let (accepted, exact): (u64, u64) = if n >= PAR_MIN || (n > CHUNK && work >= SWEEP_PAR_WORK) {
                per_chunk
                    .into_par_iter()
                    .zip(st.ll_past.par_chunks_mut(CHUNK))
                    .zip(st.pending.par_chunks_mut(CHUNK))
                    .zip(rngs)
                    .map(sweep)
                    .reduce(|| (0, 0), add)
            } else {
                per_chunk
                    .into_iter()
                    .zip(st.ll_past.chunks_mut(CHUNK))
                    .zip(st.pending.chunks_mut(CHUNK))
                    .zip(rngs)
                    .map(sweep)
                    .fold((0, 0), add)
            };
            let rate = accepted as f64 / n as f64;
            self.state.counters.mcmc_proposals += n as u64;
            self.state.counters.mcmc_accepts += accepted;
            self.state.counters.mcmc_exact_evaluations += exact;
            // keep the acceptance rate near 0.2-0.45
            if rate < 0.15 {
                self.state.mcmc_scale *= 0.7;
            } else if rate > 0.45 {
                self.state.mcmc_scale = (self.state.mcmc_scale * 1.3).min(3.0);
            }
            // mixed: on every moving coordinate, the particles' correlation
            // with where the resampling put them is down to the threshold
            let now = probe(&self.state.particles.columns());
            let memory = active
                .iter()
                .map(|&k| correlation(&start[k], &now[k]))
                .fold(0.0f64, f64::max);
            if done + 1 < sweeps && memory <= stop_at {
                self.state.counters.mcmc_early_stops += 1;
                break;
            }
        }
    }

    /// The screen of delayed acceptance for this move, when it applies: a
    /// still emitter, the amplitude target (no phase parts), at least
    /// [`SCREEN_MIN_RAW`] raw samples, and a cloud whose rms spread is below
    /// [`SCREEN_SPREAD`] of every raw sample's range, where the completed
    /// ticks' log-likelihood is close to its second-order expansion at the
    /// cloud's mean (which is the screen). Outside those conditions every
    /// proposal is evaluated exactly, as without the option.
    fn delayed_acceptance_screen(&self, target: &Target<L::Prepared>) -> Option<history::TaylorSummary> {
        let h = &self.state.history;
        let p = &self.state.particles;
        if !self.config.mcmc_delayed_acceptance
            || target.from.is_some()
            || target.to.is_some()
            || p.vel.is_some()
            || h.raw_len() < SCREEN_MIN_RAW
        {
            return None;
        }
        let n = p.len() as f64;
        let mut theta0 = [0.0; history::SUMMARY_DIM];
        for (t, c) in theta0.iter_mut().zip(&p.pos) {
            *t = c.iter().sum::<f64>() / n;
        }
        if let Some(la) = &p.log_amp {
            theta0[3] = la.iter().sum::<f64>() / n;
        }
        let var: f64 = (0..3)
            .map(|k| p.pos[k].iter().map(|v| (v - theta0[k]).powi(2)).sum::<f64>() / n)
            .sum();
        let spread = var.max(0.0).sqrt();
        let centre = [theta0[0], theta0[1], theta0[2]];
        let concentrated = h.raw.iter().all(|s| {
            self.model.receiver_position(s).is_some_and(|rp| {
                spread < SCREEN_SPREAD * crate::model::propagation::norm(crate::model::propagation::sub(centre, rp))
            })
        });
        if !concentrated || !spread.is_finite() {
            return None;
        }
        h.expansion(&self.model, &theta0, p.log_amp.is_some())
    }

    /// Fold raw samples beyond the window into the Taylor summary once the
    /// cloud is concentrated (see [`history`]).
    fn fold_history(&mut self) {
        let window = self.config.history_window;
        if self.state.history.raw_len() <= window {
            return;
        }
        let phase_keep = self.config.phase.as_ref().map_or(0, |c| c.window);
        if self.state.particles.vel.is_some() {
            // a moving state has no fixed-point expansion: keep a window (the
            // cached ll_past is refreshed before the next moves: the
            // prediction's kicks move the particles off it anyway)
            let dropped = self.state.history.drop_beyond(window, phase_keep);
            self.state.counters.folded_samples += dropped as u64;
            return;
        }
        // the tick's normalised weights when they are current (no second
        // normalisation), else those of the log-weights or uniform ones
        let fallback;
        let ww: &[f64] = if self.weights_valid {
            &self.weights
        } else {
            let n = self.state.particles.len();
            fallback = self.weights_or(&vec![1.0 / n as f64; n]);
            &fallback
        };
        let pos = &self.state.particles.pos;
        let (mean, cov) = weighted_moments([&pos[0][..], &pos[1][..], &pos[2][..]], ww);
        let spread = (cov[0][0] + cov[1][1] + cov[2][2]).max(0.0).sqrt();
        let mut theta0 = mean.to_vec();
        if let Some(la) = &self.state.particles.log_amp {
            theta0.push(la.iter().zip(ww.iter()).map(|(a, b)| a * b).sum());
        }
        let h = &self.state.history;
        let candidates: Vec<L::Prepared> = h.raw.iter().take(h.raw_len() - window).copied().collect();
        let (before, dropped_before) = (h.summary.clone(), h.dropped);
        let folded = self
            .state
            .history
            .fold(&self.model, window, &theta0, spread, phase_keep);
        if folded == 0 {
            return;
        }
        self.state.counters.folded_samples += folded as u64;
        // the summary replaces raw terms: the cached ll_past follows, so that
        // moves compare like with like
        if self.config.phase.is_none() && self.state.history.dropped == dropped_before {
            // each particle's past changes by the new terms' expansion less
            // their exact terms: one pass per folded sample, not per kept one
            if !self.fold_into_ll_past(&candidates[..folded], before.as_ref()) {
                self.refresh_ll_past(&self.past_target());
            }
        } else {
            // samples dropped, or phase chains that changed with them
            self.refresh_ll_past(&self.past_target());
        }
    }

    /// `ll_past_i += (summary - before)(theta_i) - sum_s ll_s(theta_i)` over
    /// the samples `folded` just left the raw window for the summary; false
    /// (and `ll_past` to be refreshed) when a term was not finite.
    fn fold_into_ll_past(&mut self, folded: &[L::Prepared], before: Option<&history::TaylorSummary>) -> bool {
        let Some(after) = self.state.history.summary.as_ref() else {
            return false;
        };
        let added = after.since(before);
        let p = &self.state.particles;
        let model = &self.model;
        let run = |(c, past): (usize, &mut [f64])| {
            let r = c * CHUNK..c * CHUNK + past.len();
            let (x, y, z) = (&p.pos[0][r.clone()], &p.pos[1][r.clone()], &p.pos[2][r.clone()]);
            let la = p.log_amp.as_ref().map(|l| &l[r.clone()]);
            let mut exact = vec![0.0; past.len()];
            for s in folded {
                crate::filter::kernel::likelihood::add_log_likelihood(model, s, x, y, z, la, &mut exact);
            }
            let mut summary = vec![0.0; past.len()];
            added.add_columns([x, y, z], la, &mut summary);
            let mut finite = true;
            for ((v, e), q) in past.iter_mut().zip(&exact).zip(&summary) {
                *v += q - e;
                finite &= v.is_finite();
            }
            finite
        };
        let n = self.state.ll_past.len();
        let ll_past = &mut self.state.ll_past;
        if n >= PAR_MIN {
            ll_past
                .par_chunks_mut(CHUNK)
                .enumerate()
                .map(run)
                .reduce(|| true, |a, b| a && b)
        } else {
            // every chunk is updated: no short-circuit
            let finite: Vec<bool> = ll_past.chunks_mut(CHUNK).enumerate().map(run).collect();
            finite.into_iter().all(|f| f)
        }
    }

    fn weights_or(&self, fallback: &[f64]) -> Vec<f64> {
        let mut w = Vec::new();
        let mut lw = self.state.particles.logw.clone();
        match normalise(&mut lw, &mut w) {
            Some(_) => w,
            None => fallback.to_vec(),
        }
    }

    /// Recompute the cached `ll_past` of every particle: the amplitude
    /// history and the phase of `target`'s past stage.
    fn refresh_ll_past(&mut self, target: &Target<L::Prepared>) {
        let mut past = std::mem::take(&mut self.state.ll_past);
        let mut cur = vec![0.0; past.len()];
        self.target_columns_all(target, &mut past, &mut cur);
        self.state.ll_past = past;
    }

    fn estimate(
        &mut self,
        ess: f64,
        samples: u32,
        status: FilterStatus,
        log_evidence: f64,
        resampled: bool,
    ) -> Estimate {
        let p = &mut self.state.particles;
        if !self.weights_valid && normalise(&mut p.logw, &mut self.weights).is_none() {
            self.weights = vec![1.0 / p.len() as f64; p.len()];
        }
        self.weights_valid = true;
        let p = &self.state.particles;
        let w = &self.weights;
        let (mean, cov) = weighted_moments([&p.pos[0][..], &p.pos[1][..], &p.pos[2][..]], w);
        let (velocity_mps, velocity_cov) = match &p.vel {
            Some(v) => {
                let (m, c) = weighted_moments([&v[0][..], &v[1][..], &v[2][..]], w);
                (Some(m), Some(c))
            }
            None => (None, None),
        };
        let amplitude = p.log_amp.as_ref().map(|la| {
            let ([m], [[v]]) = weighted_moments([&la.iter().map(|x| x.exp()).collect::<Vec<_>>()[..]], w);
            [m, v.max(0.0).sqrt()]
        });
        let status = if status == FilterStatus::Ok && ess < 2.0 {
            FilterStatus::Collapsed
        } else {
            status
        };
        Estimate {
            step: self.state.step,
            t_s: self.state.t_s,
            mean_m: mean,
            cov_m2: cov,
            velocity_mps,
            velocity_cov,
            amplitude,
            ess: if ess.is_finite() { ess } else { 0.0 },
            particles: p.len(),
            samples,
            status,
            log_evidence,
            resampled,
            stage: self
                .config
                .phase
                .as_ref()
                .map(|c| c.ladder[self.state.stage.min(c.ladder.len() - 1)]),
            stage_fell_back: self.fell_back,
            consistency: None,
        }
    }

    /// [`Self::assimilate`] for several samples at once, chunk by chunk, so
    /// each chunk of particles is read from memory once for all of them.
    /// The result is the same as assimilating them one by one in order.
    pub fn assimilate_batch(&mut self, obs: &[L::Obs]) {
        self.assimilate_chunks(obs, None);
    }

    /// [`Filter::assimilate_batch`], optionally after moving each chunk by
    /// the motion model over `dt` with its stream of `rngs` (the streams
    /// [`Filter::advance_to`] would draw): one pass over memory for both,
    /// with the same arithmetic in the same order, so the same result.
    fn assimilate_chunks(&mut self, obs: &[L::Obs], predict: Option<(f64, Vec<Xoshiro256PlusPlus>)>) {
        self.settle();
        let mut prepared: Vec<L::Prepared> = obs.iter().map(|o| self.model.prepare(o)).collect();
        if let Some(cc) = self.config.consistency {
            if cc.silence {
                let mut kept = Vec::with_capacity(prepared.len());
                for s in prepared {
                    let chain = self.model.phase_chain(&s);
                    let held = match (self.silent(&s), chain) {
                        // a steady modulus is a signal, however weak: an
                        // emitter that moved away, not one that paused
                        (Some(m), Some(c)) => !self.state.monitor.note_held(c, m),
                        (Some(_), None) => true,
                        (None, c) => {
                            if let Some(c) = c {
                                self.state.monitor.note_signal(c);
                            }
                            false
                        }
                    };
                    if held {
                        self.state.monitor.open_silent += 1;
                        if let Some(c) = chain {
                            self.state.monitor.touch(c);
                        }
                    } else {
                        kept.push(s);
                    }
                }
                prepared = kept;
            }
            for s in &prepared {
                if let Some(chain) = self.model.phase_chain(s) {
                    self.state.monitor.push(chain, *s, cc.window);
                }
            }
        }
        let n = self.state.particles.len();
        let motion_now = self.motion_now();
        let particles = &mut self.state.particles;
        let log_amp = particles.log_amp.as_deref();
        let chunks = particles::split_state(&mut particles.pos, &mut particles.vel, CHUNK);
        let (dt, rngs): (f64, Vec<Option<Xoshiro256PlusPlus>>) = match predict {
            Some((dt, r)) => (dt, r.into_iter().map(Some).collect()),
            None => (0.0, vec![None; chunks.len()]),
        };
        let model = &self.model;
        let motion = &motion_now;
        let run = |((c, mut sc), (out, rng)): ChunkWork<'_, '_>| {
            if let Some(mut rng) = rng {
                let [x, y, z] = &mut sc.pos;
                motion.predict(
                    particles::StateChunk {
                        pos: [&mut **x, &mut **y, &mut **z],
                        vel: sc.vel.as_mut().map(|[a, b, c]| [&mut **a, &mut **b, &mut **c]),
                    },
                    dt,
                    &mut rng,
                );
            }
            let r = c * CHUNK..c * CHUNK + out.len();
            let la = log_amp.map(|l| &l[r]);
            for s in &prepared {
                crate::filter::kernel::likelihood::add_log_likelihood(
                    model, s, sc.pos[0], sc.pos[1], sc.pos[2], la, out,
                );
            }
            crate::filter::kernel::max_of(out)
        };
        let maxes: Vec<f64> = if n >= PAR_MIN {
            chunks
                .into_par_iter()
                .enumerate()
                .zip(self.state.pending.par_chunks_mut(CHUNK).zip(rngs))
                .map(run)
                .collect()
        } else {
            chunks
                .into_iter()
                .enumerate()
                .zip(self.state.pending.chunks_mut(CHUNK).zip(rngs))
                .map(run)
                .collect()
        };
        if !prepared.is_empty() {
            self.state.pending_max = maxes.into_iter().fold(f64::NEG_INFINITY, f64::max);
        }
        self.state.pending_samples += prepared.len() as u32;
        self.state.counters.samples += prepared.len() as u64;
        if self.config.method == Method::ResampleMove {
            for s in prepared {
                self.state.history.push_pending(s);
            }
        }
    }

    /// Where the self-check judges the amplitude's residuals: of the mean
    /// and [`consistency::FIT_CANDIDATES`] evenly strided particles, the
    /// point whose amplitude misfit over the windows is least. On the
    /// modulus alone the posterior is wide and bent, and its mean may sit
    /// where no emitter explains the data although the cloud holds points
    /// that do: the question is whether any plausible position fits.
    fn best_fit(
        &self,
        mean: crate::model::propagation::Vec3,
        log_amp: Option<f64>,
    ) -> (crate::model::propagation::Vec3, Option<f64>) {
        let monitor = &self.state.monitor;
        let mut best = (mean, log_amp);
        let mut least = monitor.amplitude_misfit(&self.model, mean, log_amp);
        for (_, pos, la) in self.strided_particles(consistency::FIT_CANDIDATES) {
            let m = monitor.amplitude_misfit(&self.model, pos, la);
            if m < least {
                least = m;
                best = (pos, la);
            }
        }
        best
    }

    /// At most `at_most` evenly strided particles: index, position and
    /// log-amplitude (what the self-check reads of the cloud).
    fn strided_particles(
        &self,
        at_most: usize,
    ) -> impl Iterator<Item = (usize, crate::model::propagation::Vec3, Option<f64>)> + '_ {
        let p = &self.state.particles;
        let stride = p.len().div_ceil(at_most).max(1);
        (0..p.len())
            .step_by(stride)
            .map(move |i| (i, p.position(i), p.log_amp.as_ref().map(|l| l[i])))
    }

    /// Whether sample `s` holds the receiver's noise alone under the cloud's
    /// predictive ([`consistency::silence_test`], on at most
    /// [`consistency::SILENCE_PARTICLES`] evenly strided particles): its
    /// modulus when it does.
    fn silent(&self, s: &L::Prepared) -> Option<f64> {
        let p = &self.state.particles;
        let mut parts = Vec::with_capacity(consistency::SILENCE_PARTICLES);
        let mut logw = Vec::with_capacity(consistency::SILENCE_PARTICLES);
        for (i, pos, la) in self.strided_particles(consistency::SILENCE_PARTICLES) {
            if let Some(a) = self.model.amplitude_parts(s, pos, la) {
                parts.push(a);
                logw.push(p.logw[i] + self.state.pending.get(i).copied().unwrap_or(0.0));
            }
        }
        let m = parts.first()?.modulus_raw;
        consistency::silence_test(&parts, &logw).then_some(m)
    }

    /// One whole tick: advance, assimilate every sample, end the tick.
    pub fn step(&mut self, t_s: f64, samples: &[L::Obs]) -> Estimate {
        let dt = t_s - self.state.t_s;
        if dt > 0.0 && !self.motion.is_static() && !samples.is_empty() {
            // advance_to and assimilate_batch in one pass over the cloud
            let rngs = chunk_rngs(&mut self.state.rng, self.state.particles.len());
            self.state.t_s = t_s;
            self.assimilate_chunks(samples, Some((dt, rngs)));
        } else {
            self.advance_to(t_s);
            self.assimilate_batch(samples);
        }
        self.end_tick()
    }
}

/// What the cached `ll_past` and the `pending` column stand for while a
/// tick (or a stage switch) is tempered: the phase stage of the past
/// (`from`, a polynomial degree, `None` for amplitude only) over its chains,
/// and the stage of the target (`to`) over its chains, with or without the
/// open tick's samples.
#[derive(Debug, Clone)]
struct Target<P> {
    from: Option<usize>,
    to: Option<usize>,
    plan_from: phase::Plan<P>,
    plan_to: phase::Plan<P>,
    /// `from` and `to` are one stage over one plan: one pass serves both.
    same: bool,
    with_pending: bool,
    sigma_turns: f64,
    noise_dof: f64,
}

impl<P: Copy + Sync> Target<P> {
    /// No phase: the amplitude history and the open tick.
    fn amplitude() -> Self {
        Self {
            from: None,
            to: None,
            plan_from: phase::Plan::default(),
            plan_to: phase::Plan::default(),
            same: true,
            with_pending: true,
            sigma_turns: 1.0,
            noise_dof: f64::INFINITY,
        }
    }

    /// The phase parts: `past += from's past`, `cur += to - from's past`.
    fn phase_columns<L: MeasurementModel<Prepared = P>>(
        &self,
        model: &L,
        pos: [&[f64]; 3],
        track: Option<([&[f64]; 3], f64)>,
        past: &mut [f64],
        cur: &mut [f64],
    ) {
        if self.from.is_none() && self.to.is_none() {
            return;
        }
        let n = past.len();
        // (past, all) of a stage over a plan; zero for the amplitude
        let eval = |degree: Option<usize>, plan: &phase::Plan<P>| {
            let (mut p, mut a) = (vec![0.0; n], vec![0.0; n]);
            if let Some(d) = degree {
                phase::add_log_likelihood(
                    model,
                    plan,
                    d,
                    self.sigma_turns,
                    self.noise_dof,
                    pos,
                    track,
                    &mut p,
                    &mut a,
                );
            }
            (p, a)
        };
        let (from_past, from_all) = eval(self.from, &self.plan_from);
        let (to_past, to_all) = if self.same {
            (from_past.clone(), from_all)
        } else {
            eval(self.to, &self.plan_to)
        };
        let to_val = if self.with_pending { to_all } else { to_past };
        for i in 0..n {
            past[i] += from_past[i];
            cur[i] += to_val[i] - from_past[i];
        }
    }

    /// The log-likelihood of the target's past (`past`) and of its step
    /// beyond it (`cur`) at a block of points: the amplitude history
    /// ([`History::log_likelihood_columns`]) plus the phase parts.
    #[allow(clippy::too_many_arguments)]
    fn columns<L: MeasurementModel<Prepared = P>>(
        &self,
        history: &History<P>,
        model: &L,
        pos: [&[f64]; 3],
        log_amp: Option<&[f64]>,
        track: Option<([&[f64]; 3], f64)>,
        past: &mut [f64],
        cur: &mut [f64],
    ) {
        history.log_likelihood_columns(model, pos, log_amp, track, past, cur);
        if !self.with_pending {
            cur.iter_mut().for_each(|v| *v = 0.0);
        }
        self.phase_columns(model, pos, track, past, cur);
    }
}

/// One chunk of an MCMC sweep: its slices of the state columns, of the
/// completed ticks' and of the open tick's log-likelihoods, and its stream.
type SweepChunk<'a> = (((Vec<&'a mut [f64]>, &'a mut [f64]), &'a mut [f64]), Xoshiro256PlusPlus);

/// The buffers of a chunk of an MCMC sweep (see [`Filter::mcmc_sweeps`]
/// and [`delayed_acceptance`]): sized at each use, reused by the chunks a
/// thread runs and across sweeps, so that a move allocates nothing once the
/// first has run and they hold a chunk's worth per thread.
#[derive(Debug, Default)]
struct SweepScratch {
    /// The proposals, a column per state coordinate.
    theta: Vec<Vec<f64>>,
    step: Vec<f64>,
    keep: Vec<bool>,
    z: Vec<f64>,
    log_u: Vec<f64>,
    past: Vec<f64>,
    cur: Vec<f64>,
    cur_new: Vec<f64>,
    q_new: Vec<f64>,
    q_old: Vec<f64>,
    ratio: Vec<f64>,
    passed: Vec<usize>,
    gathered: Vec<Vec<f64>>,
    log_u2: Vec<f64>,
}

/// What a chunk of a delayed-acceptance sweep reads.
struct DelayedChunk<'a, L: MeasurementModel> {
    history: &'a History<L::Prepared>,
    model: &'a L,
    target: &'a Target<L::Prepared>,
    phi: f64,
    dim: usize,
    has_log_amp: bool,
}

/// One chunk of a Metropolis sweep with delayed acceptance (Christen & Fox
/// 2005). With the exact log-target t = ll_past + phi ll_open and the screen
/// s = q + phi ll_open (q: the quadratic expansion of the completed ticks,
/// `screen`; the open tick exact), a proposal passes the first stage with
/// probability min(1, exp(s' - s)) and is then accepted with probability
/// min(1, exp((t' - t) - (s' - s))): the product is a Metropolis-Hastings
/// kernel with the same invariant target, as the screen is a fixed function
/// during the sweep. Only the proposals that pass are evaluated on the raw
/// history (gathered into dense columns). `theta` holds the proposals,
/// `keep` whether they are inside the prior, `log_u` the first stage's
/// uniforms; the second stage's are drawn here. Returns (accepted, proposals
/// evaluated exactly).
fn delayed_acceptance<L: MeasurementModel>(
    screen: &history::TaylorSummary,
    c: DelayedChunk<'_, L>,
    (cols, ll_past, pending): (&mut [&mut [f64]], &mut [f64], &mut [f64]),
    buf: &mut SweepScratch,
    rng: &mut Xoshiro256PlusPlus,
) -> (u64, u64)
where
    L::Prepared: Copy + Sync,
{
    let len = ll_past.len();
    let SweepScratch {
        theta,
        keep,
        log_u,
        past,
        cur,
        cur_new,
        q_new,
        q_old,
        ratio,
        passed,
        gathered,
        log_u2,
        ..
    } = buf;
    let la_new = c.has_log_amp.then(|| &theta[c.dim - 1][..]);
    let pos_new = [&theta[0][..], &theta[1][..], &theta[2][..]];
    // every element written below (the columns' passes add into zeros)
    let zeroed = |v: &mut Vec<f64>, n: usize| {
        v.clear();
        v.resize(n, 0.0);
    };
    zeroed(cur_new, len);
    if c.target.with_pending {
        c.history.pending_columns(c.model, pos_new, la_new, cur_new);
    }
    zeroed(q_new, len);
    screen.add_columns(pos_new, la_new, q_new);
    zeroed(q_old, len);
    {
        let la_old = c.has_log_amp.then(|| &cols[c.dim - 1][..]);
        screen.add_columns([&cols[0][..], &cols[1][..], &cols[2][..]], la_old, q_old);
    }
    // first stage: the screen's ratio
    passed.clear();
    ratio.resize(len, 0.0);
    for j in 0..len {
        let d = (q_new[j] + c.phi * cur_new[j]) - (q_old[j] + c.phi * nan_to_neg_inf(pending[j]));
        ratio[j] = d;
        if keep[j] && cur_new[j].is_finite() && log_u[j] < d {
            passed.push(j);
        }
    }
    if passed.is_empty() {
        return (0, 0);
    }
    // second stage: the exact target at the proposals that passed
    let m = passed.len();
    gathered.resize_with(theta.len(), Vec::new);
    for (g, t) in gathered.iter_mut().zip(theta.iter()) {
        g.clear();
        g.extend(passed.iter().map(|&j| t[j]));
    }
    // (the open tick's terms at the survivors are the screen's: the
    // amplitude target has no phase parts, so `Target::columns` would add
    // only the completed ticks to them)
    debug_assert!(c.target.from.is_none() && c.target.to.is_none());
    past.resize(m, 0.0);
    {
        let pos = [&gathered[0][..], &gathered[1][..], &gathered[2][..]];
        let la = c.has_log_amp.then(|| &gathered[c.dim - 1][..]);
        c.history.past_columns(c.model, pos, la, &mut past[..m]);
    }
    cur.clear();
    cur.extend(passed.iter().map(|&j| cur_new[j]));
    log_u2.resize(m, 0.0);
    crate::filter::kernel::fill_log_uniforms(rng, &mut log_u2[..m]);
    let mut accepted = 0;
    for (i, &j) in passed.iter().enumerate() {
        let old = ll_past[j] + c.phi * nan_to_neg_inf(pending[j]);
        let new = past[i] + c.phi * cur[i];
        // an old point outside the target (old = -inf) passes the screen
        // with an infinite ratio: any finite proposal is then accepted
        let correction = if old == f64::NEG_INFINITY {
            0.0
        } else {
            (new - old) - ratio[j]
        };
        if new.is_finite() && log_u2[i] < correction {
            for (col, t) in cols.iter_mut().zip(theta.iter()) {
                col[j] = t[j];
            }
            ll_past[j] = past[i];
            pending[j] = cur[i];
            accepted += 1;
        }
    }
    (accepted, m as u64)
}

/// One chunk of [`Filter::assimilate_chunks`]: its index and state, its
/// slice of pending log-likelihoods and its motion stream (when moving).
type ChunkWork<'a, 'b> = (
    (usize, particles::StateChunk<'a>),
    (&'b mut [f64], Option<Xoshiro256PlusPlus>),
);

fn neg_inf() -> f64 {
    f64::NEG_INFINITY
}

#[inline]
fn nan_to_neg_inf(x: f64) -> f64 {
    if x.is_nan() {
        f64::NEG_INFINITY
    } else {
        x
    }
}

/// Cholesky factor of `cov` (lower, row-major), with a floor on the
/// diagonal (1e-6 of the prior width, squared) so a collapsed cloud still
/// gets a proposal, and a growing ridge if round-off leaves it indefinite.
fn cholesky_jittered(cov: &[Vec<f64>], bounds: &[(f64, f64)], active: &[usize]) -> Vec<Vec<f64>> {
    let k = cov.len();
    let mut c = nalgebra::DMatrix::from_fn(k, k, |r, s| cov[r][s]);
    for r in 0..k {
        let (lo, hi) = bounds[active[r]];
        let floor = (1e-6 * (hi - lo)).powi(2);
        if c[(r, r)].is_nan() || c[(r, r)] < floor {
            c[(r, r)] = floor;
        }
    }
    for attempt in 0..8 {
        if let Some(ch) = c.clone().cholesky() {
            let l = ch.l();
            return (0..k).map(|r| (0..k).map(|s| l[(r, s)]).collect()).collect();
        }
        for r in 0..k {
            c[(r, r)] *= 1.0 + 1e-9 * 10f64.powi(attempt);
        }
    }
    // last resort: the diagonal alone
    (0..k)
        .map(|r| {
            (0..k)
                .map(|s| if r == s { c[(r, r)].max(0.0).sqrt() } else { 0.0 })
                .collect()
        })
        .collect()
}

impl<M, L, R> Filter<M, L, R>
where
    M: MotionModel + Clone,
    L: MeasurementModel + Clone,
    L::Prepared: Serialize,
    R: RngCore + SeedableRng + Clone,
{
    /// Re-initialise from the prior for the tick that just ended (a lost
    /// filter): a fresh cloud drawn with a stream seeded from this filter's
    /// own RNG, `samples` assimilated into it as that tick's data, and the
    /// tick ended again. Time, step and counters carry on; the re-run tick
    /// is not counted twice.
    pub fn reinitialise_with(&mut self, samples: &[L::Obs]) -> Estimate {
        let seed = self.state.rng.next_u64();
        let mut fresh = Filter::new(
            self.config.clone(),
            self.motion.clone(),
            self.model.clone(),
            R::seed_from_u64(seed),
        );
        fresh.state.t_s = self.state.t_s;
        fresh.state.step = self.state.step.saturating_sub(1);
        let counters = self.state.counters.clone();
        *self = fresh;
        for obs in samples {
            self.assimilate(obs);
        }
        let estimate = self.end_tick();
        self.state.counters = counters;
        estimate
    }
}

#[cfg(test)]
mod tests {
    use crate::model::scenario::{MethodKind, MotionKind, Scenario};

    fn uniform(edit: impl Fn(&mut Scenario)) -> Vec<bool> {
        let mut s = Scenario::paper();
        s.filter.particles = 64;
        edit(&mut s);
        crate::eval::setup::build_filter(&s, 1).uniform_columns()
    }

    /// A state handed in from outside is refused with its reason when it
    /// does not fit the filter, and taken back whole when it does.
    #[test]
    fn from_state_refuses_a_state_that_does_not_fit() {
        use super::{Filter, FilterError};
        for method in [MethodKind::Paper, MethodKind::ResampleMove] {
            let mut s = Scenario::paper();
            s.filter.method = Some(method);
            s.filter.particles = 50;
            let data = crate::eval::twin::simulate(&s, 4);
            let mut f = crate::eval::setup::build_filter(&s, 4);
            for (k, obs) in data[..3].iter().enumerate() {
                f.step(s.dt_s * (k + 1) as f64, obs);
            }
            type State = super::FilterState<crate::model::measurement::PreparedSample>;
            let rebuild = |edit: &dyn Fn(&mut State)| {
                let mut st = f.state().clone();
                edit(&mut st);
                Filter::from_state(f.config().clone(), *f.motion(), *f.model(), st).map(|g| g.state().clone())
            };
            assert_eq!(rebuild(&|_| {}).as_ref(), Ok(f.state()));
            type Edit<'a> = &'a dyn Fn(&mut State);
            let cases: Vec<(Edit, FilterError)> = vec![
                (
                    &|st| {
                        st.particles.pos[1].pop();
                    },
                    FilterError::Length {
                        field: "particles.y",
                        got: 49,
                        want: 50,
                    },
                ),
                (
                    &|st| st.particles.pos[2][7] = f64::NAN,
                    FilterError::NonFinite("particles.z"),
                ),
                (&|st| st.particles.logw.fill(f64::NEG_INFINITY), FilterError::Weights),
                (&|st| st.particles.logw[3] = f64::NAN, FilterError::Weights),
                (
                    &|st| st.pending.push(0.0),
                    FilterError::Length {
                        field: "pending",
                        got: 51,
                        want: 50,
                    },
                ),
                (&|st| st.t_s = -1.0, FilterError::Time(-1.0)),
                (&|st| st.mcmc_scale = 0.0, FilterError::McmcScale(0.0)),
                (
                    &|st| st.particles.vel = Some([vec![0.0; 50], vec![0.0; 50], vec![0.0; 50]]),
                    FilterError::Columns("particles carry a velocity; the scenario's motion does not"),
                ),
            ];
            for (edit, want) in cases {
                assert_eq!(rebuild(edit), Err(want.clone()), "{method:?}: {want}");
            }
        }
    }

    #[test]
    fn resize_carries_every_per_particle_column_and_keeps_the_cloud() {
        for method in [MethodKind::Paper, MethodKind::ResampleMove] {
            let mut s = Scenario::paper();
            s.filter.method = Some(method);
            s.filter.particles = 4000;
            let data = crate::eval::twin::simulate(&s, 2);
            let mut f = crate::eval::setup::build_filter(&s, 2);
            for (k, obs) in data[..10].iter().enumerate() {
                f.step(s.dt_s * (k + 1) as f64, obs);
            }
            let before = f.step(11.0 * s.dt_s, &data[10]);
            f.advance_to(12.0 * s.dt_s);
            f.assimilate(&data[11][0]);
            assert!(!f.resize(1000), "not while a tick is open");
            f.end_tick();
            assert!(f.resize(1000));
            assert!(!f.resize(1000), "already that size");
            let st = &f.state;
            assert_eq!(st.particles.len(), 1000);
            assert!(st.particles.columns().iter().all(|c| c.len() == 1000));
            assert_eq!(st.pending.len(), 1000);
            if method == MethodKind::ResampleMove {
                assert_eq!(st.ll_past.len(), 1000);
            }
            assert_eq!(f.config.particles, 1000);
            let e = f.step(13.0 * s.dt_s, &data[12]);
            assert_eq!(e.particles, 1000);
            // the smaller cloud is drawn from the larger one's weights
            for a in 0..2 {
                let sd = before.cov_m2[a][a].sqrt();
                assert!((e.mean_m[a] - before.mean_m[a]).abs() < 2.0 * sd, "{method:?} axis {a}");
            }
            assert!(f.resize(4000));
            let e = f.step(14.0 * s.dt_s, &data[13]);
            assert_eq!(e.particles, 4000);
            assert!(e.cov_m2[0][0].is_finite());
        }
    }

    /// The paper scenario with the default method on a still emitter.
    fn still_resample_move(particles: usize) -> Scenario {
        let mut s = Scenario::paper();
        s.filter.method = Some(MethodKind::ResampleMove);
        s.filter.motion = None;
        s.filter.particles = particles;
        s
    }

    /// A tick estimated before its moves: settling at once (the daemon,
    /// after publishing) and settling at the next call (the twin) give the
    /// same filter, and the deferred estimate is the tick's importance
    /// weighting of the cloud before the moves.
    #[test]
    fn deferred_moves_give_the_same_filter_whenever_they_run() {
        let s = still_resample_move(2000);
        let data = crate::eval::twin::simulate(&s, 5);
        let mut lazy = crate::eval::setup::build_filter(&s, 5);
        let mut eager = crate::eval::setup::build_filter(&s, 5);
        let mut deferred = 0;
        for (k, obs) in data.iter().enumerate() {
            let t = s.dt_s * (k + 1) as f64;
            let before = lazy.particles().clone();
            let (a, b) = (lazy.step(t, obs), eager.step(t, obs));
            assert_eq!(a, b, "tick {k}");
            if eager.unsettled() {
                deferred += 1;
                // the estimate weighs the cloud as it was by the tick's data
                let mut lw = before.logw.clone();
                for (l, p) in lw.iter_mut().zip(&eager.state().pending) {
                    *l += p;
                }
                let mut w = Vec::new();
                super::normalise(&mut lw, &mut w).expect("finite weights");
                let (m, _) = super::weighted_moments([&before.pos[0][..], &before.pos[1][..], &before.pos[2][..]], &w);
                for ax in 0..2 {
                    assert!(
                        (m[ax] - a.mean_m[ax]).abs() < 1e-6 * m[ax].abs().max(1.0),
                        "tick {k} axis {ax}"
                    );
                }
                eager.settle();
                assert!(!eager.unsettled());
            }
        }
        lazy.settle();
        assert_eq!(lazy.state(), eager.state());
        assert!(deferred >= 3, "{deferred} ticks deferred their moves");
    }

    /// Delayed acceptance keeps the moves' target exactly: with a screen
    /// that is plainly wrong (the history's expansion moved 3 posterior
    /// standard deviations in y), sweeps from the same resampled cloud end
    /// where exact sweeps do; accepting on the screen alone would carry the
    /// cloud towards the screen's mode.
    #[test]
    fn delayed_acceptance_keeps_the_target_even_with_a_wrong_screen() {
        let s = still_resample_move(4000);
        let data = crate::eval::twin::simulate(&s, 3);
        let mut f = crate::eval::setup::build_filter(&s, 3);
        for (k, obs) in data[..40].iter().enumerate() {
            f.step(s.dt_s * (k + 1) as f64, obs);
        }
        f.resample();
        f.config.mcmc_moves = 10;
        f.config.mcmc_mixed_correlation = 0.0;
        let moments = |f: &super::Filter<crate::model::motion::Motion, crate::model::measurement::EmitterModel>| {
            let p = &f.state().particles;
            let n = p.len() as f64;
            let m: Vec<f64> = (0..2).map(|a| p.pos[a].iter().sum::<f64>() / n).collect();
            let sd: Vec<f64> = (0..2)
                .map(|a| (p.pos[a].iter().map(|v| (v - m[a]).powi(2)).sum::<f64>() / n).sqrt())
                .collect();
            (m, sd)
        };
        let (m0, sd0) = moments(&f);
        let mut theta0 = [0.0; super::history::SUMMARY_DIM];
        theta0[..2].copy_from_slice(&m0);
        let mut wrong = f
            .state()
            .history
            .expansion(f.model(), &theta0, false)
            .expect("expansion");
        wrong.theta0[1] += 3.0 * sd0[1];
        let target = super::Target::amplitude();
        type Twin = super::Filter<crate::model::motion::Motion, crate::model::measurement::EmitterModel>;
        let copy = |f: &Twin| -> Twin {
            super::Filter::from_state(f.config().clone(), *f.motion(), *f.model(), f.state().clone()).unwrap()
        };
        let mut exact = copy(&f);
        exact.mcmc_sweeps(1.0, &target, None);
        let mut delayed = copy(&f);
        delayed.mcmc_sweeps(1.0, &target, Some(wrong));
        let (me, _) = moments(&exact);
        let (md, sdd) = moments(&delayed);
        for a in 0..2 {
            assert!(
                (me[a] - md[a]).abs() < 0.15 * sd0[a],
                "axis {a}: exact sweeps end at {}, delayed ones at {} (sd {})",
                me[a],
                md[a],
                sd0[a]
            );
            assert!(
                (sdd[a] / sd0[a] - 1.0).abs() < 0.25,
                "axis {a}: sd {} from {}",
                sdd[a],
                sd0[a]
            );
        }
        // the sweeps' own counts (the run before them has its own)
        let sweeps = |g: &Twin| {
            let (a, b) = (&g.state().counters, &f.state().counters);
            (
                a.mcmc_proposals - b.mcmc_proposals,
                a.mcmc_exact_evaluations - b.mcmc_exact_evaluations,
            )
        };
        let (proposed, evaluated) = sweeps(&delayed);
        assert!(
            evaluated < proposed,
            "the screen rejected some: {evaluated} of {proposed}"
        );
        let (proposed, evaluated) = sweeps(&exact);
        assert_eq!(evaluated, proposed);
    }

    /// Only columns that no prior, noise or velocity spreads skip the
    /// gather; after a run such a column still holds one value.
    #[test]
    fn uniform_columns_are_the_unspread_ones() {
        // the paper: z fixed by the prior and no z noise
        assert_eq!(uniform(|_| {}), [false, false, true]);
        assert_eq!(uniform(|s| s.filter.prior_max_m[2] = 500.0), [false, false, false]);
        assert_eq!(uniform(|s| s.filter.process_noise_m[2] = 1.0), [false, false, false]);
        let cv = |s: &mut Scenario| {
            s.filter.method = Some(MethodKind::ResampleMove);
            s.filter.motion = Some(MotionKind::ConstantVelocity);
            s.filter.prior_velocity_min_mps = [-10.0, -10.0, 0.0];
            s.filter.prior_velocity_max_mps = [10.0, 10.0, 0.0];
        };
        assert_eq!(uniform(cv), [false, false, true, false, false, true]);
        assert_eq!(
            uniform(|s| {
                cv(s);
                s.filter.prior_velocity_max_mps[2] = 1.0;
            }),
            [false, false, false, false, false, false]
        );
        assert_eq!(
            uniform(|s| {
                cv(s);
                s.filter.process_noise_mps2 = [0.1, 0.1, 0.1];
            }),
            [false, false, false, false, false, false]
        );
        // a known-zero-width log-amplitude prior is uniform too
        assert_eq!(
            uniform(|s| {
                s.filter.method = Some(MethodKind::ResampleMove);
                s.filter.motion = None;
                s.filter.estimate_amplitude = true;
            }),
            [false, false, true, false]
        );
        let s = Scenario::paper();
        let mut f = crate::eval::setup::build_filter(&s, 3);
        let data = crate::eval::twin::simulate(&s, 3);
        for (k, obs) in data.iter().enumerate().take(20) {
            f.step((k + 1) as f64, obs);
        }
        let z = &f.particles().pos[2];
        assert!(z.iter().all(|v| *v == z[0]));
    }
}

#[cfg(test)]
mod self_check {
    use super::FilterStatus;
    use crate::model::scenario::Scenario;

    fn scenario(file: &str) -> Scenario {
        let path = format!("{}/config/scenarios/{file}", env!("CARGO_MANIFEST_DIR"));
        Scenario::from_file(std::path::Path::new(&path)).expect(file)
    }

    /// The first tick's estimate over (x, y): status, inflation and the
    /// truth's squared Mahalanobis distance under the reported covariance.
    fn first(s: &Scenario, seed: u64) -> (FilterStatus, f64, f64) {
        let data = crate::eval::twin::simulate(s, seed);
        let mut f = crate::eval::setup::build_filter(s, seed);
        let e = f.step(s.dt_s, &data[0]);
        let (ex, ey) = (
            e.mean_m[0] - s.emitter.position_m[0],
            e.mean_m[1] - s.emitter.position_m[1],
        );
        let [[a, b, _], [_, c, _], _] = e.cov_m2;
        let q = (c * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / (a * c - b * b);
        (e.status, e.consistency.map_or(1.0, |c| c.inflation), q)
    }

    /// The first tick has too few samples to be judged (4, and the fit
    /// spends 3): its covariance allows for the fading the silence test
    /// allows (3 dB), so that 3 dB of shadowing, which no residual can see
    /// yet, puts the truth within 5 reported sigma instead of 10-30; the
    /// allowance is not misfit (clean data say `ok`).
    #[test]
    fn the_first_tick_allows_for_the_fading_it_cannot_check() {
        let shadowed = scenario("realistic/paper_phase_shadowing.toml");
        let clean = scenario("paper_phase.toml");
        for seed in 1..=6 {
            let (status, inflation, q) = first(&shadowed, seed);
            assert!(q < 25.0, "seed {seed}: truth {:.1} reported sigma away", q.sqrt());
            assert!(inflation > 10.0, "seed {seed}: inflation {inflation}");
            assert_ne!(status, FilterStatus::Inconsistent, "seed {seed}: nothing judged yet");
            let (status, inflation, _) = first(&clean, seed);
            assert_eq!(status, FilterStatus::Ok, "seed {seed}: clean");
            assert!(inflation > 10.0, "seed {seed}: clean inflation {inflation}");
        }
    }

    /// A tick with nothing to judge (the emitter paused) leaves the cloud
    /// as it stands, and the misfit the last check found stands with it:
    /// its covariance keeps the inflation instead of shrinking back to the
    /// cloud's.
    #[test]
    fn a_silent_tick_keeps_the_last_checks_inflation() {
        let s = scenario("realistic/paper_phase_shadowing.toml");
        let data = crate::eval::twin::simulate(&s, 4);
        let mut f = crate::eval::setup::build_filter(&s, 4);
        let mut last = None;
        for (k, tick) in data.iter().enumerate().take(40) {
            let t = s.dt_s * (k + 1) as f64;
            // shadowed (3 dB), then from tick 30 the receivers' noise alone
            let obs: Vec<_> = tick
                .iter()
                .map(|o| {
                    let mut o = o.clone();
                    if k >= 30 {
                        o.value *= 1e-3;
                    }
                    o
                })
                .collect();
            let e = f.step(t, &obs);
            let inflation = e.consistency.as_ref().map_or(1.0, |c| c.inflation);
            if k < 30 {
                last = Some((e.cov_m2, inflation));
                continue;
            }
            let (cov, was) = last.expect("judged ticks");
            assert_eq!(e.status, FilterStatus::EmitterSilent, "tick {k}");
            assert!(was > 2.0, "the fading was seen: inflation {was}");
            assert_eq!(inflation, was, "tick {k}");
            for a in 0..2 {
                let ratio = e.cov_m2[a][a] / cov[a][a];
                assert!((0.5..2.0).contains(&ratio), "tick {k} axis {a}: {ratio}");
            }
        }
    }
}
