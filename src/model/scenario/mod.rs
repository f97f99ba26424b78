//! Scenario files: the TOML schema that describes an emitter, its receivers,
//! the noise of Sect. 5.1 and the filter of Sect. 4.3, with validation.
//!
//! The schema is a contract read by other tools: field names carry their
//! units (`position_m`, `dt_s`, `frequency_hz`) and never change meaning.
//! Every table is `deny_unknown_fields`; a bad file gets a one-line
//! [`ScenarioError`] naming the offending field.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::model::geodetic::{Geodetic, LocalFrame};
use crate::model::propagation::{gain_linear, norm, Emitter, Propagation, ReceiverTrack, Truth, SPEED_OF_LIGHT_MPS};
pub use crate::model::propagation::{DopplerReading, PhaseReading};

/// The built-in paper scenario (Tables 1-2, Sect. 5.1), as shipped in
/// `config/paper.toml`.
pub const PAPER_TOML: &str = include_str!("../../config/paper.toml");

/// A whole scenario: truth for the twin experiment plus the filter set-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Scenario name; one key-expression chunk (`[A-Za-z0-9_-]+`).
    pub name: String,
    /// Sampling period of the receivers, s.
    pub dt_s: f64,
    /// Number of measurement steps; measurement k is taken at t = k dt.
    pub steps: u32,
    /// Base seed; twin run r uses `seed + r`.
    pub seed: u64,
    /// Latitude of the frame's origin, degrees (WGS 84). With
    /// `origin_lon_deg`, positions read as east-north-up metres about this
    /// point ([`crate::model::geodetic`]); the map and the exports then
    /// show latitude and longitude. Without it the frame is only local.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin_lat_deg: Option<f64>,
    /// Longitude of the frame's origin, degrees (WGS 84, east positive).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin_lon_deg: Option<f64>,
    /// Height of the frame's origin above the WGS 84 ellipsoid, m
    /// (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin_alt_m: Option<f64>,
    pub emitter: EmitterSpec,
    pub receivers: Vec<ReceiverSpec>,
    pub noise: NoiseSpec,
    pub filter: FilterSpec,
    /// Readings of the paper's ambiguous equations (docs/MODEL.md).
    #[serde(default)]
    pub model: ModelSpec,
    /// Streaming-daemon policy (time, order, health, checkpoints).
    #[serde(default)]
    pub daemon: DaemonSpec,
}

/// Table 1: the emitter (truth for the twin experiment).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmitterSpec {
    /// Position at t = 0, m.
    #[serde(deserialize_with = "vec3")]
    pub position_m: [f64; 3],
    /// Constant velocity, m/s; default still.
    #[serde(default)]
    #[serde(deserialize_with = "vec3")]
    pub velocity_mps: [f64; 3],
    /// Signal amplitude |s| (the paper's "200 W").
    pub amplitude: f64,
    /// Carrier frequency f, Hz.
    pub frequency_hz: f64,
}

/// Table 2: one receiver on a straight, constant-speed track.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReceiverSpec {
    /// Receiver id; one key-expression chunk.
    pub id: String,
    /// Position at t = 0, m.
    #[serde(deserialize_with = "vec3")]
    pub position_m: [f64; 3],
    /// Velocity, m/s.
    #[serde(deserialize_with = "vec3")]
    pub velocity_mps: [f64; 3],
    /// LNA magnification, dB (amplitude gain 10^(dB/20)).
    pub lna_gain_db: f64,
    /// Receiver centre frequency f_r, Hz.
    pub center_frequency_hz: f64,
}

/// Sect. 5.1 data noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSpec {
    /// sigma_m divided by the true received amplitude k|s|/d.
    pub relative_sigma: f64,
    /// A constant phase per receiver that the filter is not told:
    /// `"none"` (default, the paper's data bit for bit) or `"random"`
    /// (uniform on [0, 2 pi), drawn per run and receiver).
    #[serde(default)]
    pub phase_offset: PhaseOffset,
    /// Standard deviation S of a constant frequency offset per receiver,
    /// N(0, S^2) drawn per run, Hz (0: none). The phase gains 2 pi df t.
    #[serde(default)]
    pub frequency_offset_hz: f64,
    /// Standard deviation of the error on the receiver positions that the
    /// samples report, per axis, m (0: exact positions). The signal is
    /// computed at the true position.
    #[serde(default)]
    pub receiver_position_sigma_m: f64,
    /// Time constant of that error, s: a stationary AR(1) process per axis
    /// with correlation exp(-dt / T) between samples; 0 is white noise.
    #[serde(default)]
    pub receiver_position_correlation_s: f64,
    /// Standard deviation of white noise on the reported position, per
    /// axis and sample, on top of the correlated error above, m (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub receiver_position_white_m: f64,
    /// Standard deviation of a constant LNA gain error per receiver,
    /// N(0, S^2) dB drawn per run: the amplitude is x 10^(e / 20) (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub gain_error_db: f64,
    /// Standard deviation of log-normal shadowing per receiver, dB: a
    /// stationary AR(1) (Ornstein-Uhlenbeck) process s in dB, the amplitude
    /// x 10^(s / 20) (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub shadowing_db: f64,
    /// Time constant of the shadowing, s: correlation exp(-dt / T) between
    /// samples; 0 is white.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub shadowing_correlation_s: f64,
    /// Oscillator phase noise per receiver: a Wiener phase whose
    /// increments between samples are N(0, q^2 dt) rad (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub phase_noise_rad_per_sqrt_s: f64,
    /// The receiver's frequency error performs Brownian motion of this
    /// intensity, Hz/sqrt(s), on top of `frequency_offset_hz`; the phase is
    /// its integral (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub frequency_random_walk_hz_per_sqrt_s: f64,
    /// Standard deviation of a constant frequency drift rate per receiver
    /// (oscillator ageing and temperature), N(0, S^2) Hz/s drawn per run:
    /// the phase gains a t^2 / 2 turns (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub frequency_drift_hz_per_s: f64,
    /// Probability per sample that interference hits it (Bernoulli).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub interference_rate: f64,
    /// A hit sample gets an added complex value of this amplitude, relative
    /// to the true received amplitude, with a uniform random phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub interference_strength: f64,
    /// Flat-ground two-ray reflection; none when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground: Option<GroundSpec>,
    /// An emitter that transmits in bursts; always on when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bursts: Option<BurstSpec>,
}

/// `skip_serializing_if` for the error keys: a scenario that does not set
/// them writes the TOML of earlier versions (its checkpoint hash too).
fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl NoiseSpec {
    /// Whether any error beyond the thermal noise is simulated: a receiver
    /// nuisance (phase and frequency offsets, frequency random walk and
    /// drift, phase noise, gain error, position error), the channel's
    /// (shadowing, ground reflection, interference) or the emitter's
    /// (bursts). Without one the data are Eq. 5 plus `relative_sigma`.
    pub fn has_nuisances(&self) -> bool {
        self.phase_offset != PhaseOffset::None
            || self.receiver_position_sigma_m > 0.0
            || self.receiver_position_white_m > 0.0
            || self.gain_error_db > 0.0
            || self.shadowing_db > 0.0
            || self.phase_noise_rad_per_sqrt_s > 0.0
            || self.has_frequency_error()
            || self.interference_rate > 0.0
            || self.ground.is_some()
            || self.bursts.is_some()
    }

    /// Whether the receivers' frequency is off: a constant offset, a
    /// random walk or a drift.
    pub fn has_frequency_error(&self) -> bool {
        self.frequency_offset_hz > 0.0
            || self.frequency_random_walk_hz_per_sqrt_s > 0.0
            || self.frequency_drift_hz_per_s > 0.0
    }

    /// A bound of the factor by which the errors can raise a sample's
    /// modulus above the true amplitude (thermal noise aside): 6 sigma of
    /// gain error and shadowing, a ground reflection adding at most |Gamma|
    /// <= 1 (the fixed one, or 1 for a Fresnel coefficient), interference
    /// its strength. 1 when none is on.
    pub fn largest_signal_factor(&self) -> f64 {
        let db = 6.0 * (self.gain_error_db + self.shadowing_db);
        let mut factor = if db > 0.0 { gain_linear(db) } else { 1.0 };
        if let Some(g) = &self.ground {
            factor *= 1.0 + g.reflection_coefficient.map_or(1.0, f64::abs);
        }
        if self.interference_rate > 0.0 {
            factor += self.interference_strength;
        }
        factor
    }
}

/// `[noise.ground]`: a flat ground plane under the emitter that reflects
/// its signal (two-ray model, docs/SCENARIO.md). The reflection is a real
/// `reflection_coefficient`, or the Fresnel coefficient of a ground of
/// `permittivity` and `conductivity_s_per_m` for `polarisation`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundSpec {
    /// Height of the emitter's antenna above the ground plane, m: the
    /// plane is at z = emitter z - height.
    pub emitter_height_m: f64,
    /// A fixed real reflection coefficient Gamma, in [-1, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reflection_coefficient: Option<f64>,
    /// Relative permittivity eps_r of the ground (ITU-R P.527).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub permittivity: Option<f64>,
    /// Conductivity of the ground, S/m (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub conductivity_s_per_m: Option<f64>,
    /// Polarisation of the wave, for the Fresnel coefficient.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub polarisation: Option<Polarisation>,
}

/// The polarisation of the emitter's wave relative to the ground plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Polarisation {
    /// Electric field parallel to the ground (perpendicular to the plane
    /// of incidence).
    Horizontal,
    /// Electric field in the plane of incidence.
    Vertical,
}

/// `[noise.bursts]`: the emitter transmits in bursts and is silent between
/// them; the receivers then record noise only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BurstSpec {
    /// Long-run fraction of ticks the emitter transmits, in (0, 1].
    pub duty_cycle: f64,
    /// [min, max]: each burst lasts a whole number of ticks drawn uniformly
    /// in this range.
    #[serde(deserialize_with = "counts2")]
    pub burst_ticks: [u32; 2],
}

/// The constant phase offset of each receiver in simulated data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseOffset {
    /// No offset: the phase of Eq. 5 as written.
    #[default]
    None,
    /// Uniform on [0, 2 pi), per receiver and run.
    Random,
}

/// Which phase nuisances the filter's phase stages marginalise
/// (docs/MODEL.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseNuisance {
    /// `offset_and_frequency` when the receivers' frequency is off in the
    /// simulation (`noise.frequency_offset_hz`,
    /// `frequency_random_walk_hz_per_sqrt_s` or `frequency_drift_hz_per_s`
    /// above 0), `offset` otherwise.
    #[default]
    Auto,
    /// An unknown constant phase per receiver: the stages go on to the
    /// first-difference stage.
    Offset,
    /// An unknown constant phase and frequency offset per receiver: the
    /// second-difference stage is the finest.
    OffsetAndFrequency,
}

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

fn default_consistency_window() -> usize {
    128
}

fn default_phase_window() -> usize {
    2048
}
fn default_phase_max_gap_ticks() -> f64 {
    1.5
}

fn default_ess_threshold() -> f64 {
    0.5
}
fn default_mcmc_moves() -> u32 {
    5
}
fn default_mcmc_mixed_correlation() -> f64 {
    0.8
}
fn default_true() -> bool {
    true
}
fn default_amplitude_prior() -> [f64; 2] {
    [1.0, 10_000.0]
}
fn default_history_window() -> usize {
    256
}

/// Readings of the paper's ambiguities that are options (docs/MODEL.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// Speed of light, m/s (the paper gives none).
    #[serde(default = "default_c")]
    pub speed_of_light_mps: f64,
    /// `eq5`: Doppler phase 2 pi f_i as written in Eq. 5 (no factor t);
    /// `eq1`: 2 pi f_i t as in Eq. 1. Only the `paper` phase reads it.
    #[serde(default)]
    pub doppler: DopplerReading,
    /// `paper`: Eq. 5's phase as written (docs/MODEL.md); `physical`: the
    /// complex envelope an SDR tuned to f_r records, 2 pi (f - f_r) t -
    /// 2 pi f d(t) / c, whose Doppler is the rate of the range term.
    /// Written to TOML only when not `paper`, so the scenario hash (and the
    /// checkpoints) of existing scenarios are unchanged.
    #[serde(default, skip_serializing_if = "PhaseReading::is_paper")]
    pub phase: PhaseReading,
}

fn default_c() -> f64 {
    SPEED_OF_LIGHT_MPS
}

impl Default for ModelSpec {
    fn default() -> Self {
        Self {
            speed_of_light_mps: SPEED_OF_LIGHT_MPS,
            doppler: DopplerReading::Eq5,
            phase: PhaseReading::Paper,
        }
    }
}

/// Policy of the streaming daemon (docs/OPERATIONS.md). Times are wall
/// clock unless they compare sample times (`reorder_window_s`,
/// `max_future_s`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonSpec {
    /// Close a tick this long (wall clock, s) after its first sample even if
    /// some receivers have not reported.
    #[serde(default = "default_tick_timeout")]
    pub tick_timeout_s: f64,
    /// Samples older than the filter's time by at most this much (s) are
    /// still used when the motion model is not static; older ones are dropped.
    #[serde(default = "default_reorder_window")]
    pub reorder_window_s: f64,
    /// A receiver silent for this long (wall clock, s) is marked stale.
    #[serde(default = "default_stale_after")]
    pub stale_after_s: f64,
    /// Checkpoint period (wall clock, s); 0 disables periodic checkpoints.
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every_s: f64,
    /// Admit receivers that are not in the scenario (they report their own
    /// tracks).
    #[serde(default)]
    pub admit_unknown_receivers: bool,
    /// Reject samples whose time is this far (s) ahead of the filter's time.
    #[serde(default = "default_max_future")]
    pub max_future_s: f64,
    /// Most receivers tracked at once (the scenario's and admitted unknown
    /// ones); a sample of one more is rejected. Bounds the daemon's memory.
    #[serde(default = "default_max_receivers")]
    pub max_receivers: usize,
    /// Largest modulus of a sample's complex value accepted.
    #[serde(default = "default_max_abs_value")]
    pub max_abs_value: f64,
    /// Largest magnitude of a receiver position component accepted, m.
    #[serde(default = "default_max_position")]
    pub max_position_m: f64,
    /// Largest receiver speed accepted, m/s.
    #[serde(default = "default_max_speed")]
    pub max_speed_mps: f64,
    /// A receiver's sample is *bad* when its log predictive density under
    /// the current cloud is this many nats below the median of its tick's
    /// samples.
    #[serde(default = "default_bad_residual_nats")]
    pub bad_residual_nats: f64,
    /// This many bad samples in a row leave a receiver out; 0 never does.
    #[serde(default = "default_bad_residual_samples")]
    pub bad_residual_samples: u32,
    /// How long (wall clock, s) a receiver with bad residuals is left out.
    #[serde(default = "default_exclude_for")]
    pub exclude_for_s: f64,
    /// A tick is *suspicious* when its log-evidence per sample is this many
    /// nats below the running median of sound ticks.
    #[serde(default = "default_divergence_nats")]
    pub divergence_nats: f64,
    /// This many suspicious ticks in a row mean the filter is lost: it is
    /// re-initialised from the prior; 0 disables divergence detection.
    #[serde(default = "default_divergence_ticks")]
    pub divergence_ticks: u32,
    /// Sound ticks needed before ticks are judged, and after a recovery
    /// before estimates stop saying `lost`.
    #[serde(default = "default_divergence_warmup")]
    pub divergence_warmup_ticks: u32,
    /// Health publication period on `emloc/v1/<scenario>/health` (wall
    /// clock, s); 0 publishes only on query.
    #[serde(default = "default_health_every")]
    pub health_every_s: f64,
    /// Period of the health summary in the log (wall clock, s); 0 disables.
    #[serde(default = "default_health_log_every")]
    pub health_log_every_s: f64,
    /// Samples the daemon holds between its zenoh side and its filter
    /// thread; one more is refused as `overflow` (counted, logged, in
    /// health), never held without bound.
    #[serde(default = "default_queue_samples")]
    pub queue_samples: usize,
    /// The overload threshold (wall clock, s): when the oldest sample not
    /// yet assimilated is older than this, health says `overloaded` and the
    /// filter merges ticks (one weighting and rejuvenation for several
    /// ticks' samples) until it has caught up (docs/OPERATIONS.md).
    #[serde(default = "default_max_lag")]
    pub max_lag_s: f64,
    /// Particles in the subsample published on `emloc/v1/<scenario>/cloud`;
    /// 0 publishes no cloud.
    #[serde(default = "default_cloud_particles")]
    pub cloud_particles: usize,
    /// Least time between two cloud messages (wall clock, s); 0: one with
    /// every estimate.
    #[serde(default = "default_cloud_every")]
    pub cloud_every_s: f64,
}

fn default_cloud_particles() -> usize {
    500
}
fn default_cloud_every() -> f64 {
    0.5
}

fn default_queue_samples() -> usize {
    65_536
}
fn default_max_lag() -> f64 {
    5.0
}

fn default_tick_timeout() -> f64 {
    2.0
}
fn default_reorder_window() -> f64 {
    5.0
}
fn default_stale_after() -> f64 {
    5.0
}
fn default_checkpoint_every() -> f64 {
    10.0
}
fn default_max_future() -> f64 {
    3600.0
}
fn default_max_receivers() -> usize {
    256
}
fn default_max_abs_value() -> f64 {
    1e12
}
fn default_max_position() -> f64 {
    1e8
}
fn default_max_speed() -> f64 {
    1e4
}
fn default_bad_residual_nats() -> f64 {
    20.0
}
fn default_bad_residual_samples() -> u32 {
    3
}
fn default_exclude_for() -> f64 {
    30.0
}
fn default_divergence_nats() -> f64 {
    10.0
}
fn default_divergence_ticks() -> u32 {
    3
}
fn default_divergence_warmup() -> u32 {
    8
}
fn default_health_every() -> f64 {
    1.0
}
fn default_health_log_every() -> f64 {
    30.0
}

impl Default for DaemonSpec {
    fn default() -> Self {
        Self {
            tick_timeout_s: default_tick_timeout(),
            reorder_window_s: default_reorder_window(),
            stale_after_s: default_stale_after(),
            checkpoint_every_s: default_checkpoint_every(),
            admit_unknown_receivers: false,
            max_future_s: default_max_future(),
            max_receivers: default_max_receivers(),
            max_abs_value: default_max_abs_value(),
            max_position_m: default_max_position(),
            max_speed_mps: default_max_speed(),
            bad_residual_nats: default_bad_residual_nats(),
            bad_residual_samples: default_bad_residual_samples(),
            exclude_for_s: default_exclude_for(),
            divergence_nats: default_divergence_nats(),
            divergence_ticks: default_divergence_ticks(),
            divergence_warmup_ticks: default_divergence_warmup(),
            health_every_s: default_health_every(),
            health_log_every_s: default_health_log_every(),
            queue_samples: default_queue_samples(),
            max_lag_s: default_max_lag(),
            cloud_particles: default_cloud_particles(),
            cloud_every_s: default_cloud_every(),
        }
    }
}

/// Upper bound of the daemon's wall-clock periods, s (about 11.6 days).
pub const MAX_DAEMON_SECONDS: f64 = 1e6;

/// Highest receiver centre frequency, Hz: the scenario's limit and the
/// daemon's for every sample (`service::daemon` mirrors it).
pub const MAX_CENTER_FREQUENCY_HZ: f64 = 1e12;

/// Most steps of a scenario (the twin keeps an estimate per step).
pub const MAX_STEPS: u32 = 10_000_000;

/// Largest LNA gain magnitude, dB: the scenario's limit and the daemon's
/// for every sample (`service::daemon` mirrors it).
pub const MAX_LNA_GAIN_DB: f64 = 400.0;

/// Largest magnitude of a vector component (positions, velocities, priors,
/// process noise) in a scenario.
pub const MAX_COMPONENT: f64 = 1e9;

/// Largest standard deviation of the gain error and the shadowing, dB.
pub const MAX_ERROR_DB: f64 = 20.0;

/// Longest burst of `[noise.bursts]`, ticks.
pub const MAX_BURST_TICKS: u32 = 1_000_000;

/// A scenario file that cannot be used. `Display` is one line.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read {path}: {reason}")]
    Io { path: String, reason: String },
    #[error("{origin}:{line}: {field}: {message}")]
    Parse {
        origin: String,
        line: usize,
        field: String,
        message: String,
    },
    #[error("{origin}: {field}: {message}")]
    Invalid {
        origin: String,
        field: String,
        message: String,
    },
}

impl Scenario {
    /// The built-in paper scenario.
    pub fn paper() -> Self {
        Self::from_toml_str(PAPER_TOML, "config/paper.toml").expect("built-in paper scenario is valid")
    }

    /// Read and validate a scenario file.
    ///
    /// # Errors
    /// [`ScenarioError`] naming the file, the field and the problem.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ScenarioError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parse and validate a scenario from TOML text; `origin` names it in
    /// errors.
    ///
    /// # Errors
    /// [`ScenarioError`] naming the field and the problem.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let de = toml::Deserializer::new(text);
        let scenario: Scenario = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let line = inner.span().map(|s| line_of(text, s.start)).unwrap_or(0);
            parse_error(origin, line, path, inner.message())
        })?;
        scenario.validate(origin)?;
        Ok(scenario)
    }

    /// The scenario as TOML text (round-trips through [`Self::from_toml_str`]).
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a scenario always serialises")
    }

    /// The assimilation method in force (explicit or default).
    pub fn method(&self) -> MethodKind {
        self.filter.method.unwrap_or_else(|| match self.motion() {
            MotionKind::RandomWalk => MethodKind::Sir,
            _ => MethodKind::ResampleMove,
        })
    }

    /// Whether the filter weighs the phase of complex samples (explicit or
    /// default: `paper` (Eq. 8) and `resample_move` (the phase stages) do,
    /// `sir` and `liu_west` weigh the modulus only).
    pub fn uses_phase(&self) -> bool {
        self.filter.likelihood == LikelihoodKind::Complex
            && self
                .filter
                .use_phase
                .unwrap_or(matches!(self.method(), MethodKind::Paper | MethodKind::ResampleMove))
    }

    /// Whether the filter runs the coarse-to-fine phase stages
    /// (docs/MODEL.md): complex data, the phase used, `resample_move`.
    pub fn phase_stages(&self) -> bool {
        self.uses_phase() && self.method() == MethodKind::ResampleMove
    }

    /// Whether the phase stages also marginalise a frequency offset per
    /// receiver (`filter.phase_nuisance`).
    pub fn phase_marginalises_frequency(&self) -> bool {
        match self.filter.phase_nuisance {
            PhaseNuisance::Auto => self.noise.has_frequency_error(),
            PhaseNuisance::Offset => false,
            PhaseNuisance::OffsetAndFrequency => true,
        }
    }

    /// The per-sample likelihood the filter evaluates: `filter.likelihood`,
    /// except that `complex` is the modulus-only `amplitude` likelihood of
    /// the same complex Gaussian noise unless Eq. 8 itself is used (`paper`,
    /// or `use_phase = true` with `sir` / `liu_west`). The phase stages of
    /// `resample_move` weigh the modulus per sample and the phase through
    /// their chains ([`Scenario::phase_stages`]).
    pub fn likelihood_used(&self) -> LikelihoodKind {
        match self.filter.likelihood {
            LikelihoodKind::Complex if !self.uses_phase() || self.phase_stages() => LikelihoodKind::Amplitude,
            k => k,
        }
    }

    /// The motion model in force (explicit or default).
    pub fn motion(&self) -> MotionKind {
        self.filter.motion.unwrap_or(match self.filter.method {
            Some(MethodKind::Paper) => MotionKind::RandomWalk,
            _ => MotionKind::Static,
        })
    }

    /// The east-north-up frame about the scenario's geodetic origin, when
    /// it has one (`origin_lat_deg` and `origin_lon_deg`).
    pub fn geodetic_frame(&self) -> Option<LocalFrame> {
        Some(LocalFrame::new(Geodetic {
            lat_deg: self.origin_lat_deg?,
            lon_deg: self.origin_lon_deg?,
            alt_m: self.origin_alt_m.unwrap_or(0.0),
        }))
    }

    /// Whether the emitter moves in truth.
    pub fn emitter_moves(&self) -> bool {
        self.emitter.velocity_mps.iter().any(|v| *v != 0.0)
    }

    /// Check a scenario built or edited in code with the rules a file
    /// gets (errors name `origin`): [`Self::validate_values`], then the
    /// keys that the filter in force would ignore ([`Self::unused_keys`])
    /// and that are errors.
    ///
    /// # Errors
    /// [`ScenarioError::Invalid`] naming the first field that is wrong.
    pub fn validate(&self, origin: &str) -> Result<(), ScenarioError> {
        self.validate_values(origin)?;
        match self.unused_keys().into_iter().find(|u| u.error) {
            Some(u) => Err(ScenarioError::Invalid {
                origin: origin.to_string(),
                field: u.field.to_string(),
                message: u.message,
            }),
            None => Ok(()),
        }
    }

    /// Every value within its limits, method and motion compatible, and
    /// the scenario's receivers within the daemon's limits (`[daemon]`,
    /// [`MAX_CENTER_FREQUENCY_HZ`], [`MAX_LNA_GAIN_DB`]) over steps
    /// 1..=`steps`, so that a scenario the twin accepts is never rejected
    /// sample by sample by the daemon. Keys the filter ignores are not
    /// checked here ([`Self::unused_keys`]).
    ///
    /// # Errors
    /// [`ScenarioError::Invalid`] naming the first field that is wrong.
    pub fn validate_values(&self, origin: &str) -> Result<(), ScenarioError> {
        let bad = |field: &str, message: String| ScenarioError::Invalid {
            origin: origin.to_string(),
            field: field.to_string(),
            message,
        };
        key_chunk(&self.name).map_err(|m| bad("name", m))?;
        positive(self.dt_s).map_err(|m| bad("dt_s", m))?;
        match (self.origin_lat_deg, self.origin_lon_deg) {
            (Some(lat), Some(lon)) => {
                if !(-90.0..=90.0).contains(&lat) {
                    return Err(bad(
                        "origin_lat_deg",
                        format!("must be a number from -90 to 90 (degrees), got {}", num(lat)),
                    ));
                }
                if !(-180.0..=180.0).contains(&lon) {
                    return Err(bad(
                        "origin_lon_deg",
                        format!("must be a number from -180 to 180 (degrees), got {}", num(lon)),
                    ));
                }
            }
            (Some(_), None) => return Err(bad("origin_lon_deg", "is needed with origin_lat_deg".into())),
            (None, Some(_)) => return Err(bad("origin_lat_deg", "is needed with origin_lon_deg".into())),
            (None, None) if self.origin_alt_m.is_some() => {
                return Err(bad(
                    "origin_alt_m",
                    "needs origin_lat_deg and origin_lon_deg (the origin it is the height of)".into(),
                ))
            }
            (None, None) => {}
        }
        if let Some(h) = self.origin_alt_m {
            if !h.is_finite() || h.abs() > 1e5 {
                return Err(bad(
                    "origin_alt_m",
                    format!("must be a finite number from -100000 to 100000 (m), got {}", num(h)),
                ));
            }
        }
        if self.steps == 0 {
            return Err(bad("steps", "must be at least 1, got 0".into()));
        }
        // the twin and the bounds keep a value per step
        if self.steps > MAX_STEPS {
            return Err(bad("steps", format!("must be at most 10000000, got {}", self.steps)));
        }
        vector(&self.emitter.position_m).map_err(|m| bad("emitter.position_m", m))?;
        vector(&self.emitter.velocity_mps).map_err(|m| bad("emitter.velocity_mps", m))?;
        positive(self.emitter.amplitude).map_err(|m| bad("emitter.amplitude", m))?;
        positive(self.emitter.frequency_hz).map_err(|m| bad("emitter.frequency_hz", m))?;
        if self.receivers.is_empty() {
            return Err(bad("receivers", "at least one [[receivers]] table is needed".into()));
        }
        let mut seen = HashMap::new();
        for (i, r) in self.receivers.iter().enumerate() {
            let f = |name: &str| format!("receivers[{i}].{name}");
            key_chunk(&r.id).map_err(|m| bad(&f("id"), m))?;
            if let Some(j) = seen.insert(r.id.as_str(), i) {
                return Err(bad(
                    &f("id"),
                    format!("{:?} is already the id of receivers[{j}]; ids must be unique", r.id),
                ));
            }
            vector(&r.position_m).map_err(|m| bad(&f("position_m"), m))?;
            vector(&r.velocity_mps).map_err(|m| bad(&f("velocity_mps"), m))?;
            range(r.lna_gain_db, -MAX_LNA_GAIN_DB, MAX_LNA_GAIN_DB).map_err(|m| bad(&f("lna_gain_db"), m))?;
            let fr = r.center_frequency_hz;
            if !(fr > 0.0 && fr <= MAX_CENTER_FREQUENCY_HZ) {
                return Err(bad(
                    &f("center_frequency_hz"),
                    format!(
                        "must be a number above 0 and at most {}, got {}",
                        num(MAX_CENTER_FREQUENCY_HZ),
                        num(fr)
                    ),
                ));
            }
        }
        let n = &self.noise;
        let rs = n.relative_sigma;
        if !(rs > 0.0 && rs < 1.0) {
            return Err(bad(
                "noise.relative_sigma",
                format!("must be a number between 0 and 1 (both excluded), got {}", num(rs)),
            ));
        }
        for (name, v, max) in [
            ("noise.frequency_offset_hz", n.frequency_offset_hz, 1e9),
            ("noise.receiver_position_sigma_m", n.receiver_position_sigma_m, 1e6),
            (
                "noise.receiver_position_correlation_s",
                n.receiver_position_correlation_s,
                1e9,
            ),
            ("noise.receiver_position_white_m", n.receiver_position_white_m, 1e6),
            ("noise.gain_error_db", n.gain_error_db, MAX_ERROR_DB),
            ("noise.shadowing_db", n.shadowing_db, MAX_ERROR_DB),
            ("noise.shadowing_correlation_s", n.shadowing_correlation_s, 1e9),
            ("noise.phase_noise_rad_per_sqrt_s", n.phase_noise_rad_per_sqrt_s, 1e3),
            (
                "noise.frequency_random_walk_hz_per_sqrt_s",
                n.frequency_random_walk_hz_per_sqrt_s,
                1e6,
            ),
            ("noise.frequency_drift_hz_per_s", n.frequency_drift_hz_per_s, 1e6),
            ("noise.interference_rate", n.interference_rate, 1.0),
            ("noise.interference_strength", n.interference_strength, 1e6),
        ] {
            range(v, 0.0, max).map_err(|m| bad(name, m))?;
        }
        if let Some(g) = &n.ground {
            self.validate_ground(g).map_err(|(field, m)| bad(&field, m))?;
        }
        if let Some(b) = &n.bursts {
            if !(b.duty_cycle > 0.0 && b.duty_cycle <= 1.0) {
                return Err(bad(
                    "noise.bursts.duty_cycle",
                    format!("must be a number above 0 and at most 1, got {}", num(b.duty_cycle)),
                ));
            }
            let [lo, hi] = b.burst_ticks;
            if !(1 <= lo && lo <= hi && hi <= MAX_BURST_TICKS) {
                return Err(bad(
                    "noise.bursts.burst_ticks",
                    format!("must be [min, max] with 1 <= min <= max <= {MAX_BURST_TICKS}, got [{lo}, {hi}]"),
                ));
            }
        }
        let fl = &self.filter;
        if !(2..=50_000_000).contains(&fl.particles) {
            return Err(bad(
                "filter.particles",
                format!("must be a whole number from 2 to 50000000, got {}", fl.particles),
            ));
        }
        non_negative(&fl.process_noise_m).map_err(|m| bad("filter.process_noise_m", m))?;
        vector(&fl.prior_min_m).map_err(|m| bad("filter.prior_min_m", m))?;
        vector(&fl.prior_max_m).map_err(|m| bad("filter.prior_max_m", m))?;
        for a in 0..3 {
            if fl.prior_min_m[a] > fl.prior_max_m[a] {
                return Err(bad(
                    "filter.prior_max_m",
                    format!(
                        "is below filter.prior_min_m in {}: {} < {}",
                        AXES[a],
                        num(fl.prior_max_m[a]),
                        num(fl.prior_min_m[a])
                    ),
                ));
            }
        }
        if fl.prior_min_m[0] == fl.prior_max_m[0] && fl.prior_min_m[1] == fl.prior_max_m[1] {
            return Err(bad(
                "filter.prior_max_m",
                "the prior box is a point in x and y: nothing to estimate".into(),
            ));
        }
        non_negative(&fl.process_noise_mps2).map_err(|m| bad("filter.process_noise_mps2", m))?;
        vector(&fl.prior_velocity_min_mps).map_err(|m| bad("filter.prior_velocity_min_mps", m))?;
        vector(&fl.prior_velocity_max_mps).map_err(|m| bad("filter.prior_velocity_max_mps", m))?;
        for a in 0..3 {
            if fl.prior_velocity_min_mps[a] > fl.prior_velocity_max_mps[a] {
                return Err(bad(
                    "filter.prior_velocity_max_mps",
                    format!(
                        "is below filter.prior_velocity_min_mps in {}: {} < {}",
                        AXES[a],
                        num(fl.prior_velocity_max_mps[a]),
                        num(fl.prior_velocity_min_mps[a])
                    ),
                ));
            }
        }
        if !(fl.ess_threshold > 0.0 && fl.ess_threshold <= 1.0) {
            return Err(bad(
                "filter.ess_threshold",
                format!("must be a number above 0 and at most 1, got {}", num(fl.ess_threshold)),
            ));
        }
        if !(0.0..=1.0).contains(&fl.mcmc_mixed_correlation) {
            return Err(bad(
                "filter.mcmc_mixed_correlation",
                format!("must be a number from 0 to 1, got {}", num(fl.mcmc_mixed_correlation)),
            ));
        }
        if fl.mcmc_moves > 1000 {
            return Err(bad(
                "filter.mcmc_moves",
                format!("must be a whole number from 0 to 1000, got {}", fl.mcmc_moves),
            ));
        }
        let [lo, hi] = fl.amplitude_prior;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi > lo) {
            return Err(bad(
                "filter.amplitude_prior",
                format!(
                    "must be [min, max], finite, with 0 < min < max, got {}",
                    nums(&fl.amplitude_prior)
                ),
            ));
        }
        if !(8..=1_000_000).contains(&fl.history_window) {
            return Err(bad(
                "filter.history_window",
                format!("must be a whole number from 8 to 1000000, got {}", fl.history_window),
            ));
        }
        if fl.consistency_window != 0 && !(16..=100_000).contains(&fl.consistency_window) {
            return Err(bad(
                "filter.consistency_window",
                format!(
                    "must be 0 (off) or a whole number from 16 to 100000, got {}",
                    fl.consistency_window
                ),
            ));
        }
        if fl.phase_window > 1_000_000 {
            return Err(bad(
                "filter.phase_window",
                format!("must be a whole number from 0 to 1000000, got {}", fl.phase_window),
            ));
        }
        range(fl.phase_max_gap_ticks, 1.0, 1e6).map_err(|m| bad("filter.phase_max_gap_ticks", m))?;
        let motion = self.motion();
        let method = self.method();
        if method == MethodKind::Paper && motion != MotionKind::RandomWalk {
            return Err(bad(
                "filter.motion",
                format!(
                    "method \"paper\" is Algorithm 1 with the random walk of Eq. 6: it needs motion \"random_walk\", got \"{}\"",
                    motion.as_str()
                ),
            ));
        }
        if method == MethodKind::LiuWest && motion != MotionKind::Static {
            return Err(bad(
                "filter.method",
                format!(
                    "\"liu_west\" assumes a static emitter, and the motion is \"{}\": use motion \"static\" or another method",
                    motion.as_str()
                ),
            ));
        }
        if method == MethodKind::ResampleMove && motion == MotionKind::RandomWalk {
            return Err(bad(
                "filter.method",
                "\"resample_move\" needs motion \"static\" or \"constant_velocity\"; the random walk has no fixed posterior"
                    .into(),
            ));
        }
        if fl.estimate_amplitude && method == MethodKind::Paper {
            return Err(bad(
                "filter.estimate_amplitude",
                "not available with method \"paper\"".into(),
            ));
        }
        positive(self.model.speed_of_light_mps).map_err(|m| bad("model.speed_of_light_mps", m))?;
        if self.model.phase == PhaseReading::Physical && self.model.doppler != DopplerReading::Eq5 {
            return Err(bad(
                "model.doppler",
                "is a reading of the paper's Doppler term; the \"physical\" phase has none (its Doppler is the \
                 rate of the range term): drop the key"
                    .into(),
            ));
        }
        let d = &self.daemon;
        // wall-clock durations become `Duration`s and `Instant` offsets:
        // bounded so that neither can overflow
        for (name, v, max) in [
            ("daemon.tick_timeout_s", d.tick_timeout_s, MAX_DAEMON_SECONDS),
            ("daemon.reorder_window_s", d.reorder_window_s, f64::INFINITY),
            ("daemon.stale_after_s", d.stale_after_s, MAX_DAEMON_SECONDS),
            ("daemon.checkpoint_every_s", d.checkpoint_every_s, MAX_DAEMON_SECONDS),
            ("daemon.max_future_s", d.max_future_s, f64::INFINITY),
            ("daemon.exclude_for_s", d.exclude_for_s, MAX_DAEMON_SECONDS),
            ("daemon.health_every_s", d.health_every_s, MAX_DAEMON_SECONDS),
            ("daemon.health_log_every_s", d.health_log_every_s, MAX_DAEMON_SECONDS),
            ("daemon.max_lag_s", d.max_lag_s, MAX_DAEMON_SECONDS),
            ("daemon.cloud_every_s", d.cloud_every_s, MAX_DAEMON_SECONDS),
        ] {
            range(v, 0.0, max).map_err(|m| bad(name, m))?;
        }
        for (name, v) in [
            ("daemon.max_abs_value", d.max_abs_value),
            ("daemon.max_position_m", d.max_position_m),
            ("daemon.max_speed_mps", d.max_speed_mps),
            ("daemon.bad_residual_nats", d.bad_residual_nats),
            ("daemon.divergence_nats", d.divergence_nats),
        ] {
            positive(v).map_err(|m| bad(name, m))?;
        }
        if d.max_receivers < self.receivers.len() || d.max_receivers > 1_000_000 {
            return Err(bad(
                "daemon.max_receivers",
                format!(
                    "must be a whole number from {} (the scenario's receivers) to 1000000, got {}",
                    self.receivers.len(),
                    d.max_receivers
                ),
            ));
        }
        if d.cloud_particles > 100_000 {
            return Err(bad(
                "daemon.cloud_particles",
                format!("must be a whole number from 0 to 100000, got {}", d.cloud_particles),
            ));
        }
        if !(1..=10_000_000).contains(&d.queue_samples) {
            return Err(bad(
                "daemon.queue_samples",
                format!("must be a whole number from 1 to 10000000, got {}", d.queue_samples),
            ));
        }
        if d.divergence_warmup_ticks > 100_000 {
            return Err(bad(
                "daemon.divergence_warmup_ticks",
                format!(
                    "must be a whole number from 0 to 100000, got {}",
                    d.divergence_warmup_ticks
                ),
            ));
        }
        self.check_daemon_limits().map_err(|(field, m)| bad(&field, m))
    }

    /// `[noise.ground]`: the height, one reflection given one way, and every
    /// receiver above the ground plane over steps 1..=`steps` (the tracks
    /// are straight, so their ends bound them). Returns (field, message).
    fn validate_ground(&self, g: &GroundSpec) -> Result<(), (String, String)> {
        let h = g.emitter_height_m;
        if !(h.is_finite() && h > 0.0 && h <= 1e6) {
            return Err((
                "noise.ground.emitter_height_m".to_string(),
                format!("must be a finite number above 0 and at most 1e6 (m), got {}", num(h)),
            ));
        }
        match (g.reflection_coefficient, g.permittivity) {
            (Some(_), Some(_)) => {
                return Err((
"noise.ground.permittivity".to_string(),
                    "give either reflection_coefficient (a fixed Gamma) or permittivity (the Fresnel coefficient), not both"
                        .into(),
                ))
            }
            (None, None) => {
                return Err((
"noise.ground".to_string(),
                    "needs reflection_coefficient (a fixed Gamma) or permittivity with polarisation (the Fresnel coefficient)"
                        .into(),
                ))
            }
            (Some(gamma), None) => {
                range(gamma, -1.0, 1.0).map_err(|m| (
"noise.ground.reflection_coefficient".to_string(), m))?;
                let unused = "not used: it is for the Fresnel coefficient of a permittivity, and reflection_coefficient is given";
                if g.conductivity_s_per_m.is_some() {
                    return Err((
"noise.ground.conductivity_s_per_m".to_string(), unused.into()));
                }
                if g.polarisation.is_some() {
                    return Err((
"noise.ground.polarisation".to_string(), unused.into()));
                }
            }
            (None, Some(eps)) => {
                range(eps, 1.0, 1e6).map_err(|m| (
"noise.ground.permittivity".to_string(), m))?;
                range(g.conductivity_s_per_m.unwrap_or(0.0), 0.0, 1e9)
                    .map_err(|m| (
"noise.ground.conductivity_s_per_m".to_string(), m))?;
                if g.polarisation.is_none() {
                    return Err((
"noise.ground.polarisation".to_string(),
                        "is needed with permittivity: \"horizontal\" or \"vertical\"".into(),
                    ));
                }
            }
        }
        for (i, r) in self.receivers.iter().enumerate() {
            for k in [1, self.steps] {
                let t = f64::from(k) * self.dt_s;
                let ground_z = self.emitter.position_m[2] + self.emitter.velocity_mps[2] * t - h;
                let z = r.position_m[2] + r.velocity_mps[2] * t;
                if z <= ground_z {
                    return Err((
                        format!("receivers[{i}].position_m"),
                        format!(
                            "its track is at z = {} m at step {k}, not above the ground plane of [noise.ground] \
                             (z = {} m, emitter_height_m below the emitter)",
                            num(z),
                            num(ground_z)
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The daemon's per-sample checks (`check_values` in the daemon) applied
    /// to the scenario's own receivers over steps 1..=`steps`: positions
    /// (with 6 sigma of simulated position error), speeds, and the largest
    /// noise-free modulus (gain x amplitude / distance at the sample nearest
    /// the closest approach, plus 6 sigma of noise); and `dt_s` against the
    /// future horizon. Returns (field, message).
    fn check_daemon_limits(&self) -> Result<(), (String, String)> {
        let d = &self.daemon;
        let reject = |what: &str| format!("the daemon would reject {what} as out_of_range");
        if self.dt_s > d.max_future_s {
            return Err((
                "daemon.max_future_s".into(),
                format!(
                    "is below dt_s ({} s): the daemon would reject every sample as future (each is dt_s ahead of the filter)",
                    num(self.dt_s)
                ),
            ));
        }
        let margin = 6.0 * (self.noise.receiver_position_sigma_m + self.noise.receiver_position_white_m);
        let emitter = &self.emitter;
        for (i, r) in self.receivers.iter().enumerate() {
            for k in [1, self.steps] {
                let t = f64::from(k) * self.dt_s;
                let p: Vec<f64> = (0..3).map(|a| r.position_m[a] + r.velocity_mps[a] * t).collect();
                if let Some(a) = (0..3).find(|&a| !at_most(p[a].abs() + margin, d.max_position_m)) {
                    let error = if self.noise.receiver_position_white_m > 0.0 {
                        " (with 6 (noise.receiver_position_sigma_m + receiver_position_white_m) of position error)"
                    } else if margin > 0.0 {
                        " (with 6 noise.receiver_position_sigma_m of position error)"
                    } else {
                        ""
                    };
                    return Err((
                        format!("receivers[{i}].position_m"),
                        format!(
                            "its track reaches {} = {} m at step {k}{error}, beyond daemon.max_position_m ({} m): {}",
                            AXES[a],
                            num(p[a]),
                            num(d.max_position_m),
                            reject("those samples")
                        ),
                    ));
                }
            }
            let speed = norm(r.velocity_mps);
            if !at_most(speed, d.max_speed_mps) {
                return Err((
                    format!("receivers[{i}].velocity_mps"),
                    format!(
                        "a speed of {speed:.1} m/s is above daemon.max_speed_mps ({} m/s): {}",
                        num(d.max_speed_mps),
                        reject("its samples")
                    ),
                ));
            }
            let (k, distance) = closest_step(self, r);
            if distance == 0.0 {
                return Err((
                    format!("receivers[{i}].position_m"),
                    format!("its track meets the emitter's at step {k}: the sample there is infinite"),
                ));
            }
            let modulus = gain_linear(r.lna_gain_db) * emitter.amplitude / distance
                * (self.noise.largest_signal_factor() + 6.0 * self.noise.relative_sigma);
            if !at_most(modulus, d.max_abs_value) {
                return Err((
                    "daemon.max_abs_value".into(),
                    format!(
                        "({}) is below the modulus of receivers[{i}]'s samples: about {modulus:.2e} at step {k}, \
                         {distance:.0} m from the emitter (gain x emitter.amplitude / distance{}, plus 6 sigma of noise); {}",
                        num(d.max_abs_value),
                        if self.noise.largest_signal_factor() > 1.0 {
                            " x the largest factor of the [noise] errors"
                        } else {
                            ""
                        },
                        reject("them")
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Keys whose values the filter in force does not use (listed in the
    /// docs as "used only by ..."): a file that sets one says something the
    /// filter will not do. All are errors of [`Self::validate`] but
    /// `filter.process_noise_m`, a note: the shipped files keep the paper's
    /// random walk there for `method = "paper"` (`config/paper.toml`: "drop
    /// this line for the best static method").
    pub fn unused_keys(&self) -> Vec<UnusedKey> {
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
        out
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

/// `v <= max` with `v` finite (NaN and infinities are over any limit).
fn at_most(v: f64, max: f64) -> bool {
    v.is_finite() && v <= max
}

/// The axes' names in messages.
const AXES: [&str; 3] = ["x", "y", "z"];

/// The step nearest receiver `r`'s closest approach to the emitter, within
/// 1..=steps, and the distance there, m.
fn closest_step(s: &Scenario, r: &ReceiverSpec) -> (u32, f64) {
    let e = &s.emitter;
    let a: [f64; 3] = std::array::from_fn(|i| r.position_m[i] - e.position_m[i]);
    let b: [f64; 3] = std::array::from_fn(|i| r.velocity_mps[i] - e.velocity_mps[i]);
    let at = |k: u32| {
        let t = f64::from(k) * s.dt_s;
        norm(std::array::from_fn(|i| a[i] + b[i] * t))
    };
    let bb = norm(b).powi(2);
    let k_star = if bb > 0.0 {
        -(a[0] * b[0] + a[1] * b[1] + a[2] * b[2]) / bb / s.dt_s
    } else {
        1.0
    };
    let clamp = |x: f64| x.clamp(1.0, f64::from(s.steps)) as u32;
    [clamp(k_star.floor()), clamp(k_star.ceil())]
        .into_iter()
        .map(|k| (k, at(k)))
        .min_by(|x, y| x.1.total_cmp(&y.1))
        .expect("two candidates")
}

/// A number as a reader writes it: `nan`, `inf`, `0.05`, `123686`, `1e12`.
pub fn num(v: f64) -> String {
    if v.is_nan() {
        "nan".into()
    } else if v.is_infinite() {
        if v > 0.0 { "inf" } else { "-inf" }.into()
    } else if v != 0.0 && (v.abs() >= 1e6 || v.abs() < 1e-4) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

fn nums(v: &[f64]) -> String {
    format!("[{}]", v.iter().map(|x| num(*x)).collect::<Vec<_>>().join(", "))
}

fn positive(v: f64) -> Result<(), String> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(format!("must be a finite number above 0, got {}", num(v)))
    }
}

/// `lo <= v <= hi`, finite; an infinite `hi` is written "or more".
fn range(v: f64, lo: f64, hi: f64) -> Result<(), String> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else if hi.is_infinite() {
        Err(format!("must be a finite number, {} or more, got {}", num(lo), num(v)))
    } else {
        Err(format!(
            "must be a finite number from {} to {}, got {}",
            num(lo),
            num(hi),
            num(v)
        ))
    }
}

fn vector(v: &[f64; 3]) -> Result<(), String> {
    if v.iter().all(|x| x.is_finite() && x.abs() < MAX_COMPONENT) {
        Ok(())
    } else {
        Err(format!(
            "each of the 3 numbers must be finite and below {} in magnitude, got {}",
            num(MAX_COMPONENT),
            nums(v)
        ))
    }
}

fn non_negative(v: &[f64; 3]) -> Result<(), String> {
    vector(v)?;
    if v.iter().all(|x| *x >= 0.0) {
        Ok(())
    } else {
        Err(format!("each of the 3 numbers must be 0 or more, got {}", nums(v)))
    }
}

/// [`check_key_chunk`] with the value in the message.
fn key_chunk(s: &str) -> Result<(), String> {
    if s.is_empty() || s.len() > 64 {
        return Err(format!("must be 1 to 64 characters long, got {}", s.len()));
    }
    check_key_chunk(s).map_err(|m| format!("{m}, got {s:?}"))
}

/// A name usable as one chunk of a zenoh key expression; the error says
/// why not, without the name.
pub fn check_key_chunk(s: &str) -> Result<(), String> {
    if s.is_empty() || s.len() > 64 {
        return Err(format!("must be 1 to 64 characters long, not {}", s.len()));
    }
    if s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        Ok(())
    } else {
        Err("may hold only letters, digits, '_' and '-'".into())
    }
}

/// The 1-based line of byte `offset` of `text`: one more than the line
/// breaks before it (a span that starts a line, as an unknown key's does,
/// is on that line, not the one before).
fn line_of(text: &str, offset: usize) -> usize {
    let before = &text.as_bytes()[..offset.min(text.len())];
    before.iter().filter(|&&b| b == b'\n').count() + 1
}

/// A parse error in the reader's words: the field named once, no Rust
/// type names, one line.
fn parse_error(origin: &str, line: usize, path: String, message: &str) -> ScenarioError {
    let message = message
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(": ");
    let top = path == ".";
    let (field, message) = if let Some(key) = message.strip_prefix("missing field `") {
        let key = key.trim_end_matches('`');
        let field = if top { key.to_string() } else { format!("{path}.{key}") };
        (field, "missing: this key is required".to_string())
    } else if let Some(rest) = message.strip_prefix("unknown field `") {
        let keys = rest
            .split_once(", expected ")
            .map(|(_, e)| quoted(e))
            .unwrap_or_default();
        let table = match path.rsplit_once('.') {
            None => "the top level".to_string(),
            Some((parent, _)) if parent.ends_with(']') => {
                format!("[[{}]]", parent.split('[').next().unwrap_or(parent))
            }
            Some((parent, _)) => format!("[{parent}]"),
        };
        (path, format!("unknown key; {table} takes {}", keys.join(", ")))
    } else if let Some(rest) = message.strip_prefix("unknown variant `") {
        let (got, want) = rest.split_once("`, expected ").unwrap_or((rest, ""));
        let options: Vec<String> = quoted(want).iter().map(|o| format!("\"{o}\"")).collect();
        let options = match options.len() {
            0 | 1 => options.join(""),
            2 => options.join(" or "),
            _ => format!("one of {}", options.join(", ")),
        };
        (path, format!("must be {options}, got \"{got}\""))
    } else if top {
        ("TOML syntax".to_string(), message)
    } else if message == "wanted string or table" {
        (path, "must be a name in quotes".to_string())
    } else {
        (path, plain_type_message(&message))
    };
    ScenarioError::Parse {
        origin: origin.to_string(),
        line,
        field,
        message,
    }
}

/// The names between backquotes: "one of `a`, `b`" -> [a, b].
fn quoted(s: &str) -> Vec<&str> {
    s.split('`').skip(1).step_by(2).collect()
}

/// serde's "invalid type: X, expected T" in words.
fn plain_type_message(m: &str) -> String {
    let want = |w: &str| -> String {
        match w {
            "usize" | "u64" => "a whole number, 0 or more".into(),
            "u32" => "a whole number from 0 to 4294967295".into(),
            "u16" => "a whole number from 0 to 65535".into(),
            "f64" | "f32" => "a number".into(),
            "a boolean" => "true or false".into(),
            "a string" => "a string in quotes".into(),
            "a sequence" => "an array".into(),
            _ if w.starts_with("struct ") => "a table".into(),
            _ => match w.strip_prefix("an array of length ") {
                Some(n) => format!("an array of {n} numbers"),
                None => w.into(),
            },
        }
    };
    let got = |g: &str| -> String {
        for prefix in ["floating point `", "integer `", "boolean `"] {
            if let Some(v) = g.strip_prefix(prefix) {
                return v.trim_end_matches('`').into();
            }
        }
        match g {
            "sequence" => "an array".into(),
            "map" => "a table".into(),
            _ => g.strip_prefix("string ").unwrap_or(g).into(),
        }
    };
    for prefix in ["invalid type: ", "invalid value: "] {
        if let Some((g, w)) = m.strip_prefix(prefix).and_then(|r| r.split_once(", expected ")) {
            return format!("must be {}, got {}", want(w), got(g));
        }
    }
    if let Some((n, w)) = m
        .strip_prefix("invalid length ")
        .and_then(|r| r.split_once(", expected "))
    {
        return format!("must be {}, got {n}", want(w));
    }
    m.to_string()
}

/// An array of exactly N numbers: serde's fixed arrays would take the
/// first N of a longer TOML array and drop the rest without a word.
struct Numbers<T, const N: usize>(std::marker::PhantomData<T>);

/// What the elements of a [`Numbers`] array are called in messages.
trait Element: Copy + for<'de> Deserialize<'de> {
    const NOUN: &'static str;
}

impl Element for f64 {
    const NOUN: &'static str = "numbers";
}

impl Element for u32 {
    const NOUN: &'static str = "whole numbers";
}

impl<'de, T: Element, const N: usize> serde::de::Visitor<'de> for Numbers<T, N> {
    type Value = [T; N];

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "an array of {N} {}", T::NOUN)
    }

    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<[T; N], A::Error> {
        let mut v = Vec::with_capacity(N);
        while let Some(x) = seq.next_element::<T>()? {
            v.push(x);
        }
        <[T; N]>::try_from(v.as_slice()).map_err(|_| serde::de::Error::invalid_length(v.len(), &self))
    }
}

fn vec3<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
    d.deserialize_seq(Numbers::<f64, 3>(std::marker::PhantomData))
}

fn vec2<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
    d.deserialize_seq(Numbers::<f64, 2>(std::marker::PhantomData))
}

fn counts2<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[u32; 2], D::Error> {
    d.deserialize_seq(Numbers::<u32, 2>(std::marker::PhantomData))
}

/// The physics of a scenario, as typed parameters: built here, on the
/// schema's side, so that `propagation` never names the file schema.
impl Scenario {
    /// The propagation model of `[model]`.
    pub fn propagation(&self) -> Propagation {
        Propagation {
            speed_of_light_mps: self.model.speed_of_light_mps,
            doppler: self.model.doppler,
            phase: self.model.phase,
        }
    }

    /// The whole truth of the scenario: emitter, receiver tracks,
    /// propagation.
    pub fn truth(&self) -> Truth {
        Truth {
            emitter: Emitter {
                position_m: self.emitter.position_m,
                velocity_mps: self.emitter.velocity_mps,
                amplitude: self.emitter.amplitude,
                frequency_hz: self.emitter.frequency_hz,
            },
            receivers: self.receivers.iter().map(ReceiverTrack::from).collect(),
            propagation: self.propagation(),
            dt_s: self.dt_s,
        }
    }
}

impl From<&ReceiverSpec> for ReceiverTrack {
    fn from(r: &ReceiverSpec) -> Self {
        Self {
            id: r.id.clone(),
            position_m: r.position_m,
            velocity_mps: r.velocity_mps,
            lna_gain_db: r.lna_gain_db,
            center_frequency_hz: r.center_frequency_hz,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_scenario_parses_and_holds_tables_1_2() {
        let s = Scenario::paper();
        assert_eq!(s.name, "paper");
        assert_eq!(s.receivers.len(), 4);
        assert_eq!(s.emitter.position_m, [-9960.3, 123686.0, 0.0]);
        assert_eq!(s.receivers[3].velocity_mps, [50.0, 35.0, 0.0]);
        assert_eq!(s.filter.particles, 1000);
        assert_eq!(s.method(), MethodKind::Paper);
        assert_eq!(s.motion(), MotionKind::RandomWalk);
    }

    #[test]
    fn round_trips_through_toml() {
        let s = Scenario::paper();
        let again = Scenario::from_toml_str(&s.to_toml_string(), "x").unwrap();
        assert_eq!(s, again);
    }

    fn err_of(edit: impl Fn(&str) -> String) -> String {
        let text = edit(PAPER_TOML);
        let e = Scenario::from_toml_str(&text, "t.toml").unwrap_err().to_string();
        assert!(!e.contains('\n'), "error is one line: {e}");
        e
    }

    #[test]
    fn unknown_key_is_named() {
        let e = err_of(|t| t.replace("[noise]", "[noise]\nbogus_key = 1"));
        assert!(e.contains("bogus_key"), "{e}");
    }

    #[test]
    fn missing_field_is_named() {
        let e = err_of(|t| t.replace("amplitude = 200.0", ""));
        assert!(e.contains("amplitude"), "{e}");
    }

    #[test]
    fn negative_particles_is_named() {
        let e = err_of(|t| t.replace("particles = 1000", "particles = -5"));
        assert!(e.contains("filter.particles"), "{e}");
    }

    #[test]
    fn zero_receivers_rejected() {
        let cut = PAPER_TOML.find("[[receivers]]").unwrap();
        let noise = PAPER_TOML.find("[noise]").unwrap();
        let text = format!("{}{}", &PAPER_TOML[..cut], &PAPER_TOML[noise..]);
        let e = Scenario::from_toml_str(&text, "t").unwrap_err().to_string();
        assert!(e.contains("receivers"), "{e}");
    }

    #[test]
    fn nan_rejected() {
        let e = err_of(|t| t.replace("relative_sigma = 0.05", "relative_sigma = nan"));
        assert!(e.contains("noise.relative_sigma"), "{e}");
        let e = err_of(|t| t.replacen("lna_gain_db = 160.0", "lna_gain_db = inf", 1));
        assert!(e.contains("receivers[0].lna_gain_db"), "{e}");
    }

    #[test]
    fn duplicate_receiver_and_bad_name_rejected() {
        let e = err_of(|t| t.replace("id = \"drone2\"", "id = \"drone1\""));
        assert!(e.contains("already the id of receivers[0]"), "{e}");
        let e = err_of(|t| t.replace("name = \"paper\"", "name = \"a/b\""));
        assert!(e.contains("name"), "{e}");
    }
}
