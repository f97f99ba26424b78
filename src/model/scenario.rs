//! Scenario files: the TOML schema that describes an emitter, its receivers,
//! the noise of Sect. 5.1 and the filter of Sect. 4.3, with validation.
//!
//! The schema is a contract read by other tools: field names carry their
//! units (`position_m`, `dt_s`, `frequency_hz`) and never change meaning.
//! Every table is `deny_unknown_fields`; a bad file gets a one-line
//! [`ScenarioError`] naming the offending field.

use std::collections::HashSet;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::model::propagation::SPEED_OF_LIGHT_MPS;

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
    pub position_m: [f64; 3],
    /// Constant velocity, m/s; default still.
    #[serde(default)]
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
    pub position_m: [f64; 3],
    /// Velocity, m/s.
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
}

impl NoiseSpec {
    /// Whether any receiver nuisance (offsets, position error) is simulated.
    pub fn has_nuisances(&self) -> bool {
        self.phase_offset != PhaseOffset::None || self.frequency_offset_hz > 0.0 || self.receiver_position_sigma_m > 0.0
    }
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
    /// `offset_and_frequency` when `noise.frequency_offset_hz > 0`,
    /// `offset` otherwise.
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
    pub process_noise_m: [f64; 3],
    /// Lower corner of the uniform prior box, m.
    pub prior_min_m: [f64; 3],
    /// Upper corner of the uniform prior box, m.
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
    pub process_noise_mps2: [f64; 3],
    /// Uniform prior on the velocity for `constant_velocity`, m/s.
    #[serde(default)]
    pub prior_velocity_min_mps: [f64; 3],
    #[serde(default)]
    pub prior_velocity_max_mps: [f64; 3],
    /// Resample when ESS / N falls below this (not used by `paper`, which
    /// resamples every step).
    #[serde(default = "default_ess_threshold")]
    pub ess_threshold: f64,
    /// MCMC sweeps after each resampling of `resample_move`.
    #[serde(default = "default_mcmc_moves")]
    pub mcmc_moves: u32,
    /// Estimate the emitter strength k|s| jointly (log-amplitude state).
    #[serde(default)]
    pub estimate_amplitude: bool,
    /// Prior range of |s| when `estimate_amplitude` is set (log-uniform).
    #[serde(default = "default_amplitude_prior")]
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
    /// `eq1`: 2 pi f_i t as in Eq. 1.
    #[serde(default)]
    pub doppler: DopplerReading,
}

fn default_c() -> f64 {
    SPEED_OF_LIGHT_MPS
}

impl Default for ModelSpec {
    fn default() -> Self {
        Self {
            speed_of_light_mps: SPEED_OF_LIGHT_MPS,
            doppler: DopplerReading::Eq5,
        }
    }
}

/// Which reading of the Doppler phase term to use.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DopplerReading {
    #[default]
    Eq5,
    Eq1,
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
            let field = e.path().to_string();
            let inner = e.into_inner();
            let line = inner
                .span()
                .map(|s| text[..s.start.min(text.len())].lines().count().max(1))
                .unwrap_or(0);
            ScenarioError::Parse {
                origin: origin.to_string(),
                line,
                field: if field == "." { "(top level)".into() } else { field },
                message: inner.message().replace('\n', " ").trim().to_string(),
            }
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
            PhaseNuisance::Auto => self.noise.frequency_offset_hz > 0.0,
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

    /// Whether the emitter moves in truth.
    pub fn emitter_moves(&self) -> bool {
        self.emitter.velocity_mps.iter().any(|v| *v != 0.0)
    }

    /// Check a scenario built or edited in code with the rules a file
    /// gets (errors name `origin`).
    ///
    /// # Errors
    /// [`ScenarioError::Invalid`] naming the first field that is wrong.
    pub fn validate(&self, origin: &str) -> Result<(), ScenarioError> {
        let bad = |field: &str, message: String| ScenarioError::Invalid {
            origin: origin.to_string(),
            field: field.to_string(),
            message,
        };
        check_key_chunk(&self.name).map_err(|m| bad("name", m))?;
        positive("dt_s", self.dt_s).map_err(|m| bad("dt_s", m))?;
        if self.steps == 0 {
            return Err(bad("steps", "must be at least 1".into()));
        }
        finite3(&self.emitter.position_m).map_err(|m| bad("emitter.position_m", m))?;
        finite3(&self.emitter.velocity_mps).map_err(|m| bad("emitter.velocity_mps", m))?;
        positive("amplitude", self.emitter.amplitude).map_err(|m| bad("emitter.amplitude", m))?;
        positive("frequency_hz", self.emitter.frequency_hz).map_err(|m| bad("emitter.frequency_hz", m))?;
        if self.receivers.is_empty() {
            return Err(bad("receivers", "at least one [[receivers]] table is needed".into()));
        }
        let mut seen = HashSet::new();
        for (i, r) in self.receivers.iter().enumerate() {
            let f = |name: &str| format!("receivers[{i}].{name}");
            check_key_chunk(&r.id).map_err(|m| bad(&f("id"), m))?;
            if !seen.insert(r.id.as_str()) {
                return Err(bad(&f("id"), format!("duplicate receiver id {:?}", r.id)));
            }
            finite3(&r.position_m).map_err(|m| bad(&f("position_m"), m))?;
            finite3(&r.velocity_mps).map_err(|m| bad(&f("velocity_mps"), m))?;
            if !r.lna_gain_db.is_finite() || r.lna_gain_db.abs() > 400.0 {
                return Err(bad(
                    &f("lna_gain_db"),
                    format!("must be finite and within +-400 dB, got {}", r.lna_gain_db),
                ));
            }
            positive("center_frequency_hz", r.center_frequency_hz).map_err(|m| bad(&f("center_frequency_hz"), m))?;
        }
        let rs = self.noise.relative_sigma;
        if !(rs.is_finite() && rs > 0.0 && rs < 1.0) {
            return Err(bad("noise.relative_sigma", format!("must be in (0, 1), got {rs}")));
        }
        let n = &self.noise;
        for (name, v, max) in [
            ("noise.frequency_offset_hz", n.frequency_offset_hz, 1e9),
            ("noise.receiver_position_sigma_m", n.receiver_position_sigma_m, 1e6),
            (
                "noise.receiver_position_correlation_s",
                n.receiver_position_correlation_s,
                1e9,
            ),
        ] {
            if !(v.is_finite() && (0.0..=max).contains(&v)) {
                return Err(bad(name, format!("must be a number from 0 to {max:e}, got {v}")));
            }
        }
        let fl = &self.filter;
        if fl.phase_window > 1_000_000 {
            return Err(bad(
                "filter.phase_window",
                format!("must be at most 1000000, got {}", fl.phase_window),
            ));
        }
        if !(fl.phase_max_gap_ticks.is_finite() && fl.phase_max_gap_ticks >= 1.0 && fl.phase_max_gap_ticks <= 1e6) {
            return Err(bad(
                "filter.phase_max_gap_ticks",
                format!("must be a number from 1 to 1e6, got {}", fl.phase_max_gap_ticks),
            ));
        }
        if fl.particles < 2 || fl.particles > 50_000_000 {
            return Err(bad(
                "filter.particles",
                format!("must be in 2..=50000000, got {}", fl.particles),
            ));
        }
        nonneg3(&fl.process_noise_m).map_err(|m| bad("filter.process_noise_m", m))?;
        nonneg3(&fl.process_noise_mps2).map_err(|m| bad("filter.process_noise_mps2", m))?;
        finite3(&fl.prior_min_m).map_err(|m| bad("filter.prior_min_m", m))?;
        finite3(&fl.prior_max_m).map_err(|m| bad("filter.prior_max_m", m))?;
        for a in 0..3 {
            if fl.prior_min_m[a] > fl.prior_max_m[a] {
                return Err(bad(
                    "filter.prior_max_m",
                    format!("axis {a}: max {} is below min {}", fl.prior_max_m[a], fl.prior_min_m[a]),
                ));
            }
            if fl.prior_velocity_min_mps[a] > fl.prior_velocity_max_mps[a] {
                return Err(bad(
                    "filter.prior_velocity_max_mps",
                    format!("axis {a}: max is below min"),
                ));
            }
        }
        if fl.prior_min_m[0] == fl.prior_max_m[0] && fl.prior_min_m[1] == fl.prior_max_m[1] {
            return Err(bad(
                "filter.prior_max_m",
                "the prior box is a point in x and y: nothing to estimate".into(),
            ));
        }
        finite3(&fl.prior_velocity_min_mps).map_err(|m| bad("filter.prior_velocity_min_mps", m))?;
        finite3(&fl.prior_velocity_max_mps).map_err(|m| bad("filter.prior_velocity_max_mps", m))?;
        if !(fl.ess_threshold > 0.0 && fl.ess_threshold <= 1.0) {
            return Err(bad(
                "filter.ess_threshold",
                format!("must be in (0, 1], got {}", fl.ess_threshold),
            ));
        }
        if fl.mcmc_moves > 1000 {
            return Err(bad(
                "filter.mcmc_moves",
                format!("must be at most 1000, got {}", fl.mcmc_moves),
            ));
        }
        let [lo, hi] = fl.amplitude_prior;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi > lo) {
            return Err(bad(
                "filter.amplitude_prior",
                format!("must be [min, max] with 0 < min < max, got [{lo}, {hi}]"),
            ));
        }
        if fl.history_window < 8 || fl.history_window > 1_000_000 {
            return Err(bad(
                "filter.history_window",
                format!("must be in 8..=1000000, got {}", fl.history_window),
            ));
        }
        let motion = self.motion();
        let method = self.method();
        if method == MethodKind::Paper && motion != MotionKind::RandomWalk {
            return Err(bad(
                "filter.motion",
                "method \"paper\" is Algorithm 1 with the random walk of Eq. 6; use motion = \"random_walk\"".into(),
            ));
        }
        if method == MethodKind::LiuWest && motion != MotionKind::Static {
            return Err(bad(
                "filter.method",
                "liu_west assumes a static emitter; use motion = \"static\" or another method".into(),
            ));
        }
        if method == MethodKind::ResampleMove && motion == MotionKind::RandomWalk {
            return Err(bad(
                "filter.method",
                "resample_move needs motion \"static\" or \"constant_velocity\"; the random walk has no fixed posterior".into(),
            ));
        }
        if fl.estimate_amplitude && method == MethodKind::Paper {
            return Err(bad(
                "filter.estimate_amplitude",
                "not available with method \"paper\"".into(),
            ));
        }
        let c = self.model.speed_of_light_mps;
        if !(c.is_finite() && c > 0.0) {
            return Err(bad("model.speed_of_light_mps", format!("must be positive, got {c}")));
        }
        let d = &self.daemon;
        // wall-clock durations become `Duration`s and `Instant` offsets:
        // bounded so that neither can overflow
        for (name, v, max) in [
            ("daemon.tick_timeout_s", d.tick_timeout_s, MAX_DAEMON_SECONDS),
            ("daemon.reorder_window_s", d.reorder_window_s, f64::MAX),
            ("daemon.stale_after_s", d.stale_after_s, MAX_DAEMON_SECONDS),
            ("daemon.checkpoint_every_s", d.checkpoint_every_s, MAX_DAEMON_SECONDS),
            ("daemon.max_future_s", d.max_future_s, f64::MAX),
            ("daemon.exclude_for_s", d.exclude_for_s, MAX_DAEMON_SECONDS),
            ("daemon.health_every_s", d.health_every_s, MAX_DAEMON_SECONDS),
            ("daemon.health_log_every_s", d.health_log_every_s, MAX_DAEMON_SECONDS),
            ("daemon.max_lag_s", d.max_lag_s, MAX_DAEMON_SECONDS),
            ("daemon.cloud_every_s", d.cloud_every_s, MAX_DAEMON_SECONDS),
        ] {
            if !(v.is_finite() && v >= 0.0 && v <= max) {
                return Err(bad(name, format!("must be finite, >= 0 and <= {max:e}, got {v}")));
            }
        }
        for (name, v) in [
            ("daemon.max_abs_value", d.max_abs_value),
            ("daemon.max_position_m", d.max_position_m),
            ("daemon.max_speed_mps", d.max_speed_mps),
            ("daemon.bad_residual_nats", d.bad_residual_nats),
            ("daemon.divergence_nats", d.divergence_nats),
        ] {
            positive(name, v).map_err(|m| bad(name, m))?;
        }
        if d.max_receivers < self.receivers.len() || d.max_receivers > 1_000_000 {
            return Err(bad(
                "daemon.max_receivers",
                format!(
                    "must be at least the {} receivers of the scenario and at most 1000000, got {}",
                    self.receivers.len(),
                    d.max_receivers
                ),
            ));
        }
        if d.cloud_particles > 100_000 {
            return Err(bad(
                "daemon.cloud_particles",
                format!("must be at most 100000, got {}", d.cloud_particles),
            ));
        }
        if !(1..=10_000_000).contains(&d.queue_samples) {
            return Err(bad(
                "daemon.queue_samples",
                format!("must be between 1 and 10000000, got {}", d.queue_samples),
            ));
        }
        if d.divergence_warmup_ticks > 100_000 {
            return Err(bad(
                "daemon.divergence_warmup_ticks",
                format!("must be at most 100000, got {}", d.divergence_warmup_ticks),
            ));
        }
        Ok(())
    }
}

fn positive(name: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(format!("{name} must be finite and > 0, got {v}"))
    }
}

fn finite3(v: &[f64; 3]) -> Result<(), String> {
    if v.iter().all(|x| x.is_finite() && x.abs() < 1e9) {
        Ok(())
    } else {
        Err(format!(
            "every component must be finite and below 1e9 in magnitude, got {v:?}"
        ))
    }
}

fn nonneg3(v: &[f64; 3]) -> Result<(), String> {
    finite3(v)?;
    if v.iter().all(|x| *x >= 0.0) {
        Ok(())
    } else {
        Err(format!("every component must be >= 0, got {v:?}"))
    }
}

/// A name usable as one chunk of a zenoh key expression.
pub fn check_key_chunk(s: &str) -> Result<(), String> {
    if s.is_empty() || s.len() > 64 {
        return Err(format!("must be 1 to 64 characters, got {} ", s.len()));
    }
    if s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        Ok(())
    } else {
        Err(format!("{s:?} may hold only letters, digits, '_' and '-'"))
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
        assert!(e.contains("duplicate"), "{e}");
        let e = err_of(|t| t.replace("name = \"paper\"", "name = \"a/b\""));
        assert!(e.contains("name"), "{e}");
    }
}
