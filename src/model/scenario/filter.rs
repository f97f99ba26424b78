//! `[filter]`: the likelihood, method, motion and resampling of the
//! filter (Sect. 4.3) and their defaults.

use super::*;

/// The measurement model used by the filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LikelihoodKind {
    /// Eq. 8 as written: the complex residual, amplitude and phase.
    Complex,
    /// The modulus only: a Gaussian matched to the Rician density of the
    /// modulus (`filter.amplitude_model`).
    Amplitude,
}

/// The density of the modulus in the `amplitude` likelihood.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AmplitudeModel {
    /// A Gaussian with the mean and variance of the Rician modulus of the
    /// complex Gaussian noise (E|d| = a (1 + r^2/2 + ...)): unbiased.
    #[default]
    Rice,
    /// N(a, (r a)^2): the naive approximation, biased low in amplitude by
    /// about r^2 / 2 (so high in range by the same fraction).
    Gaussian,
}

/// Resampling scheme (Algorithm 1, line 14).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResamplingKind {
    /// The paper's "standard" scheme: N independent draws.
    Multinomial,
    Systematic,
    Stratified,
    Residual,
}

/// Assimilation method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MethodKind {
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

impl MethodKind {
    /// The name in a file: `"resample_move"`.
    pub fn as_str(self) -> &'static str {
        match self {
            MethodKind::Paper => "paper",
            MethodKind::Sir => "sir",
            MethodKind::LiuWest => "liu_west",
            MethodKind::ResampleMove => "resample_move",
        }
    }
}

/// Motion model of the emitter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionKind {
    /// The emitter does not move.
    Static,
    /// Eq. 6: Gaussian random walk with per-axis sigma `process_noise_m`.
    RandomWalk,
    /// Nearly constant velocity, white acceleration `process_noise_mps2`.
    ConstantVelocity,
}

impl MotionKind {
    /// The name in a file: `"constant_velocity"`.
    pub fn as_str(self) -> &'static str {
        match self {
            MotionKind::Static => "static",
            MotionKind::RandomWalk => "random_walk",
            MotionKind::ConstantVelocity => "constant_velocity",
        }
    }
}

/// Sect. 4.3: the particle filter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilterSpec {
    /// Number of particles N_p.
    pub particles: usize,
    pub likelihood: LikelihoodKind,
    pub resampling: ResamplingKind,
    /// Eq. 6 random-walk sigma per axis, m (paper: 5 % of the target's
    /// coordinates). Used by the `random_walk` motion only.
    #[serde(default)]
    #[serde(deserialize_with = "vec3")]
    pub process_noise_m: [f64; 3],
    /// Lower corner of the uniform prior box, m.
    #[serde(deserialize_with = "vec3")]
    pub prior_min_m: [f64; 3],
    /// Upper corner of the uniform prior box, m.
    #[serde(deserialize_with = "vec3")]
    pub prior_max_m: [f64; 3],
    /// Assimilation method; default: `resample_move` (static or
    /// constant-velocity motion), `sir` for a random walk.
    #[serde(default)]
    pub method: Option<MethodKind>,
    /// Motion model; default: `random_walk` for `paper`, `static` otherwise.
    #[serde(default)]
    pub motion: Option<MotionKind>,
    /// White-acceleration sigma per axis for `constant_velocity`, m/s^2.
    #[serde(default)]
    #[serde(deserialize_with = "vec3")]
    pub process_noise_mps2: [f64; 3],
    /// Uniform prior on the velocity for `constant_velocity`, m/s.
    #[serde(default)]
    #[serde(deserialize_with = "vec3")]
    pub prior_velocity_min_mps: [f64; 3],
    #[serde(default)]
    #[serde(deserialize_with = "vec3")]
    pub prior_velocity_max_mps: [f64; 3],
    /// Resample when ESS / N falls below this (not used by `paper`, which
    /// resamples every step).
    #[serde(default = "default_ess_threshold")]
    pub ess_threshold: f64,
    /// Most MCMC sweeps after each resampling of `resample_move`.
    #[serde(default = "default_mcmc_moves")]
    pub mcmc_moves: u32,
    /// The sweeps stop once the particles' correlation with their positions
    /// after the resampling is at most this on every coordinate they move
    /// (1: one sweep; 0: always `mcmc_moves`).
    #[serde(default = "default_mcmc_mixed_correlation")]
    pub mcmc_mixed_correlation: f64,
    /// Delayed acceptance in the MCMC moves of `resample_move`: a proposal
    /// is first screened with a second-order expansion of the raw history
    /// at the cloud's mean, and only those that pass are evaluated on the
    /// raw samples; the second stage corrects for the screen, so the moves
    /// keep the same target exactly (Christen & Fox 2005). Used once the
    /// cloud is concentrated; `false` evaluates every proposal exactly.
    #[serde(default = "default_true")]
    pub mcmc_delayed_acceptance: bool,
    /// Estimate the emitter strength k|s| jointly (log-amplitude state).
    #[serde(default)]
    pub estimate_amplitude: bool,
    /// Prior range of |s| when `estimate_amplitude` is set (log-uniform).
    #[serde(default = "default_amplitude_prior")]
    #[serde(deserialize_with = "vec2")]
    pub amplitude_prior: [f64; 2],
    /// Most raw samples `resample_move` keeps for its MCMC moves; older ones
    /// are folded into a second-order summary (docs/ACCURACY.md).
    #[serde(default = "default_history_window")]
    pub history_window: usize,
    /// With `likelihood = "complex"`: whether the filter weighs the phase of
    /// the samples (Eq. 8 as written) or only their modulus. Default: `true`
    /// for `paper` (Algorithm 1 exactly), `false` for the other methods. The
    /// phase pins the range to a fraction of a wavelength, so from a prior of
    /// kilometres its likelihood has thousands of modes per axis and a
    /// 1000-particle cloud collapses onto a wrong one (docs/MODEL.md); the
    /// modulus carries the information the filter can use from such a prior.
    #[serde(default)]
    pub use_phase: Option<bool>,
    /// The density of the modulus in the `amplitude` likelihood: `"rice"`
    /// (default: the Rician's own mean and variance) or `"gaussian"`
    /// (N(a, (r a)^2), biased by r^2 / 2 in amplitude).
    #[serde(default)]
    pub amplitude_model: AmplitudeModel,
    /// Phase-aided stages (complex data, `resample_move`): which nuisances
    /// they marginalise (`"auto"`, `"offset"`, `"offset_and_frequency"`).
    #[serde(default)]
    pub phase_nuisance: PhaseNuisance,
    /// Raw samples the phase stages keep per run beyond `history_window`
    /// (their chains cannot be summarised); the oldest are dropped past it.
    #[serde(default = "default_phase_window")]
    pub phase_window: usize,
    /// The receivers' oscillator phase noise (Wiener) that the phase stages
    /// marginalise, rad per sqrt(s): a Kalman filter per particle and
    /// receiver takes it with the stage's unknown offsets (docs/MODEL.md,
    /// "Oscillator wander"). 0 (default): the stages' white-noise form.
    #[serde(default)]
    pub phase_noise_rad_per_sqrt_s: f64,
    /// The same for a random walk of the receivers' frequency, Hz per
    /// sqrt(s) (a drift or a slowly varying receiver position error can be
    /// taken as one: docs/SCENARIO.md).
    #[serde(default)]
    pub frequency_random_walk_hz_per_sqrt_s: f64,
    /// The log-normal shadowing the amplitude likelihood allows for, dB
    /// (as `noise.shadowing_db`): each sample's modulus is weighed with its
    /// relative sd widened by the shadowing's, in quadrature (docs/MODEL.md,
    /// "Shadowing allowance"). Its correlation in time is not weighed: the
    /// self-check reads it in the residuals and widens the published
    /// covariance. 0 (default): the model's noise only.
    #[serde(default)]
    pub shadowing_db: f64,
    /// A receiver's phase chain breaks (a new unknown offset starts) when
    /// two of its samples are further apart than this many `dt_s`.
    #[serde(default = "default_phase_max_gap_ticks")]
    pub phase_max_gap_ticks: f64,
    /// The filter's check of itself: samples per receiver whose residuals
    /// it judges after each tick (the covariance is inflated by their
    /// dispersion, and the tick says `inconsistent` above 4); 0: off.
    #[serde(default = "default_consistency_window")]
    pub consistency_window: usize,
    /// Hold out samples that hold the receivers' noise alone (an emitter
    /// that pauses): the tick says `emitter_silent`.
    #[serde(default = "default_true")]
    pub silence_test: bool,
}

pub(in crate::model::scenario) fn default_consistency_window() -> usize {
    128
}

pub(in crate::model::scenario) fn default_phase_window() -> usize {
    2048
}
pub(in crate::model::scenario) fn default_phase_max_gap_ticks() -> f64 {
    1.5
}

pub(in crate::model::scenario) fn default_ess_threshold() -> f64 {
    0.5
}
pub(in crate::model::scenario) fn default_mcmc_moves() -> u32 {
    5
}
pub(in crate::model::scenario) fn default_mcmc_mixed_correlation() -> f64 {
    0.8
}
pub(in crate::model::scenario) fn default_true() -> bool {
    true
}
pub(in crate::model::scenario) fn default_amplitude_prior() -> [f64; 2] {
    [1.0, 10_000.0]
}
pub(in crate::model::scenario) fn default_history_window() -> usize {
    256
}
