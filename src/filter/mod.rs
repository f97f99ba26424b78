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

mod assimilate;
pub mod consistency;
mod error;
pub mod history;
pub mod kernel;
pub mod motion;
pub mod nuisance;
mod numeric;
pub mod particles;
pub mod phase;
pub mod resample;
mod resample_move;
mod reweight;

use rand::{Rng, RngCore, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::model::measurement::MeasurementModel;
pub use error::FilterError;
use history::History;
use motion::MotionModel;
pub use numeric::normalise;
use numeric::*;
pub use particles::Particles;
pub use phase::{PhaseConfig, Stage};
pub use resample::Resampling;
use resample_move::*;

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

/// Particles a phase target's screen is fitted to, at most (a systematic
/// subset of the cloud): a 10- or 15-coefficient quadratic.
const SCREEN_FIT_POINTS: usize = 2048;

/// A phase target's fitted screen is used when its rms error over the
/// cloud is at most this (nat): the second stage's correction then
/// accepts most of what passed the first.
const SCREEN_FIT_RMS: f64 = 0.5;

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
    /// Samples held out as outliers (the self-check's outlier test).
    #[serde(default)]
    pub outlier_samples: u64,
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
    /// Each particle's running sums of the phase stage in force
    /// ([`phase::Running`]): a cache of what the next tick's increment
    /// would recompute from every chain's first sample, not state.
    phase_running: Option<phase::Running>,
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
            phase_running: None,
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

    /// The phase stage in force (`None` without phase stages): the
    /// ladder's rung that the state's index names.
    pub fn stage(&self) -> Option<Stage> {
        self.config
            .phase
            .as_ref()
            .map(|c| c.ladder[self.state.stage.min(c.ladder.len() - 1)])
    }

    /// The motion of the next prediction. While a phase stage is in force a
    /// moving emitter's tracks follow the exact constant-velocity model that
    /// the MCMC moves target (their diversity comes from the moves): the
    /// white acceleration's kicks, harmless next to the modulus's
    /// information, would blur a posterior of decimetres at every tick. A
    /// manoeuvre then shows as a phase slip, the filter falls back to a
    /// coarser stage and the kicks resume (docs/MODEL.md).
    fn motion_now(&self) -> M {
        let phase_in_force = self.stage().is_some_and(|s| s != Stage::Amplitude);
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
        let outliers = std::mem::take(&mut self.state.monitor.open_outliers);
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
                    wander: pc.wander,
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
        // a sample held out as an outlier did not fit: the tick says so
        if outliers > 0 && e.status == FilterStatus::Ok {
            e.status = FilterStatus::Inconsistent;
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
            stage: self.stage(),
            stage_fell_back: self.fell_back,
            consistency: None,
        }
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
        delayed.mcmc_sweeps(
            1.0,
            &target,
            Some(super::Screen {
                quad: wrong,
                whole: false,
            }),
        );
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

    /// The particles the moves carried elsewhere keep their phase rows:
    /// the exact evaluation that accepted them wrote their rows at the new
    /// place, so the next tick continues every particle's sums (without
    /// that, a moved particle's chains start over: about the acceptance
    /// rate's share of them after a sweep).
    #[test]
    fn moved_particles_keep_their_phase_rows() {
        let path = format!("{}/config/scenarios/paper_phase.toml", env!("CARGO_MANIFEST_DIR"));
        let mut s = Scenario::from_file(std::path::Path::new(&path)).expect("paper_phase.toml");
        s.filter.particles = 1000;
        let data = crate::eval::twin::simulate(&s, 4);
        let mut f = crate::eval::setup::build_filter(&s, 4);
        let mut after_moves = Vec::new();
        // (a tick that switched stages evaluates its chains whole: the
        // tick after it has no rows of its stage to continue)
        let (mut moved, mut stage, mut before) = (false, None, None);
        for (k, obs) in data[..60].iter().enumerate() {
            let accepts = f.state().counters.mcmc_accepts;
            f.step(s.dt_s * (k + 1) as f64, obs);
            f.settle();
            let same_stage = f.stage() == stage && stage == before && !f.fell_back;
            if moved && same_stage && f.stage().and_then(|st| st.degree()).is_some() {
                let rows = f.phase_running.as_ref().expect("running rows under a phase stage");
                let n = f.state().particles.len();
                after_moves.push(rows.continued() as f64 / (n * f.phase_segments()) as f64);
            }
            moved = f.state().counters.mcmc_accepts > accepts;
            before = stage;
            stage = f.stage();
        }
        assert!(after_moves.len() >= 5, "{after_moves:?}");
        assert!(
            after_moves.iter().all(|&c| c == 1.0),
            "share of rows continued after a tick with moves: {after_moves:?}"
        );
    }

    /// With phase stages, a fold that leaves the chains as they were
    /// updates each particle's cached history by the folded amplitude terms
    /// alone, and one that shortens them recomputes it: either way the
    /// result is the whole recompute's, to rounding.
    #[test]
    fn a_phase_fold_keeps_the_cached_history() {
        let path = format!("{}/config/scenarios/paper_phase.toml", env!("CARGO_MANIFEST_DIR"));
        let mut s = Scenario::from_file(std::path::Path::new(&path)).expect("paper_phase.toml");
        s.filter.particles = 500;
        s.filter.history_window = 16;
        // from tick 20 on each fold also drops the oldest phase samples:
        // those chains changed, and the cache must be recomputed
        s.filter.phase_window = 64;
        let data = crate::eval::twin::simulate(&s, 3);
        let mut f = crate::eval::setup::build_filter(&s, 3);
        let mut checked = 0;
        for (k, obs) in data[..60].iter().enumerate() {
            let folded = f.state().counters.folded_samples;
            f.step(s.dt_s * (k + 1) as f64, obs);
            f.settle();
            if f.state().counters.folded_samples == folded || f.stage().and_then(|st| st.degree()).is_none() {
                continue;
            }
            let cached = f.state.ll_past.clone();
            f.refresh_ll_past(&f.past_target());
            for (i, (a, b)) in cached.iter().zip(&f.state.ll_past).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-9 * b.abs().max(1.0),
                    "tick {k}, particle {i}: cached {a}, recomputed {b}"
                );
            }
            checked += 1;
        }
        assert!(checked >= 10, "{checked} folds under a phase stage");
    }

    /// A locked phase stage's moves screened by the quadratic fitted to the
    /// cloud keep the exact target: from one resampled cloud, sweeps with
    /// the fitted screen, with a wrong one (moved 3 sd in y) and with none
    /// all end at the grid posterior's mean and spread (the target over a
    /// 161 x 161 grid of +-6 sd around the cloud), and the fitted screen
    /// spares most exact evaluations.
    #[test]
    fn the_phase_screen_keeps_the_target() {
        let path = format!("{}/config/scenarios/paper_phase.toml", env!("CARGO_MANIFEST_DIR"));
        let mut s = Scenario::from_file(std::path::Path::new(&path)).expect("paper_phase.toml");
        s.filter.particles = 3000;
        let data = crate::eval::twin::simulate(&s, 2);
        let mut f = crate::eval::setup::build_filter(&s, 2);
        for (k, obs) in data[..40].iter().enumerate() {
            f.step(s.dt_s * (k + 1) as f64, obs);
        }
        assert!(f.stage().is_some_and(|st| st.degree().is_some()), "{:?}", f.stage());
        f.resample();
        f.config.mcmc_moves = 12;
        f.config.mcmc_mixed_correlation = 0.0;
        type Twin = super::Filter<crate::model::motion::Motion, crate::model::measurement::EmitterModel>;
        let moments = |f: &Twin| {
            let p = &f.state().particles;
            let n = p.len() as f64;
            let m: Vec<f64> = (0..2).map(|a| p.pos[a].iter().sum::<f64>() / n).collect();
            let sd: Vec<f64> = (0..2)
                .map(|a| (p.pos[a].iter().map(|v| (v - m[a]).powi(2)).sum::<f64>() / n).sqrt())
                .collect();
            (m, sd)
        };
        let (m0, sd0) = moments(&f);
        let target = f.past_target();
        assert!(target.has_phase());
        // the grid posterior of the same target
        let z = f.state().particles.pos[2][0];
        let k = 161;
        let axis = |a: usize| -> Vec<f64> {
            (0..k)
                .map(|i| m0[a] + sd0[a] * 6.0 * (2.0 * i as f64 / (k - 1) as f64 - 1.0))
                .collect()
        };
        let (gx, gy) = (axis(0), axis(1));
        let xs: Vec<f64> = gx.iter().flat_map(|&x| std::iter::repeat_n(x, k)).collect();
        let ys: Vec<f64> = (0..k).flat_map(|_| gy.iter().copied()).collect();
        let zs = vec![z; k * k];
        let (mut past, mut cur) = (vec![0.0; k * k], vec![0.0; k * k]);
        target.columns(
            &f.state().history,
            f.model(),
            [&xs, &ys, &zs],
            None,
            None,
            &mut past,
            &mut cur,
        );
        let ll: Vec<f64> = past.iter().zip(&cur).map(|(p, c)| p + c).collect();
        let top = ll.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let w: Vec<f64> = ll.iter().map(|l| (l - top).exp()).collect();
        let total: f64 = w.iter().sum();
        let gm = [
            xs.iter().zip(&w).map(|(x, w)| x * w).sum::<f64>() / total,
            ys.iter().zip(&w).map(|(y, w)| y * w).sum::<f64>() / total,
        ];
        let gsd = [
            (xs.iter().zip(&w).map(|(x, w)| (x - gm[0]).powi(2) * w).sum::<f64>() / total).sqrt(),
            (ys.iter().zip(&w).map(|(y, w)| (y - gm[1]).powi(2) * w).sum::<f64>() / total).sqrt(),
        ];
        // the grid holds the posterior: its edges carry nothing
        let edge: f64 = (0..k * k)
            .filter(|i| i / k == 0 || i / k == k - 1 || i % k == 0 || i % k == k - 1)
            .map(|i| w[i])
            .sum();
        assert!(edge < 1e-6 * total, "edge {edge} of {total}");
        let copy = |f: &Twin| -> Twin {
            super::Filter::from_state(f.config().clone(), *f.motion(), *f.model(), f.state().clone()).unwrap()
        };
        let mut exact = copy(&f);
        exact.config.mcmc_delayed_acceptance = false;
        exact.mcmc_sweeps(1.0, &target, None);
        let mut fitted = copy(&f);
        fitted.mcmc_sweeps(1.0, &target, None);
        let quad = fitted
            .fitted_screen(1.0, &[0, 1])
            .expect("a locked stage's cloud is fitted");
        let mut wrong = quad.clone();
        wrong.theta0[1] += 3.0 * sd0[1];
        let mut misled = copy(&f);
        misled.mcmc_sweeps(
            1.0,
            &target,
            Some(super::Screen {
                quad: wrong,
                whole: true,
            }),
        );
        for (name, g) in [("exact", &exact), ("fitted", &fitted), ("wrong", &misled)] {
            let (m, sd) = moments(g);
            for a in 0..2 {
                assert!(
                    (m[a] - gm[a]).abs() < 0.15 * gsd[a],
                    "{name}, axis {a}: sweeps end at {}, the grid posterior's mean is {} (sd {})",
                    m[a],
                    gm[a],
                    gsd[a]
                );
                assert!(
                    (sd[a] / gsd[a] - 1.0).abs() < 0.2,
                    "{name}, axis {a}: sd {} against the grid's {}",
                    sd[a],
                    gsd[a]
                );
            }
        }
        let sweeps = |g: &Twin| {
            let (a, b) = (&g.state().counters, &f.state().counters);
            (
                a.mcmc_proposals - b.mcmc_proposals,
                a.mcmc_exact_evaluations - b.mcmc_exact_evaluations,
                a.mcmc_accepts - b.mcmc_accepts,
            )
        };
        let (proposed, evaluated, accepted) = sweeps(&fitted);
        assert!(
            evaluated * 2 < proposed && accepted * 2 > evaluated,
            "the fitted screen: {evaluated} of {proposed} evaluated, {accepted} accepted"
        );
        let (proposed, evaluated, _) = sweeps(&exact);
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
