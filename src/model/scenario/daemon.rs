//! `[daemon]`: the streaming daemon's policy (docs/OPERATIONS.md), in the
//! scenario file so one file describes a run. It stays in the model layer
//! because the schema is parsed in one pass and `model` may not import
//! `service`; the service reads it from `Scenario::daemon`.

use super::*;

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

pub(in crate::model::scenario) fn default_cloud_particles() -> usize {
    500
}
pub(in crate::model::scenario) fn default_cloud_every() -> f64 {
    0.5
}

pub(in crate::model::scenario) fn default_queue_samples() -> usize {
    65_536
}
pub(in crate::model::scenario) fn default_max_lag() -> f64 {
    5.0
}

pub(in crate::model::scenario) fn default_tick_timeout() -> f64 {
    2.0
}
pub(in crate::model::scenario) fn default_reorder_window() -> f64 {
    5.0
}
pub(in crate::model::scenario) fn default_stale_after() -> f64 {
    5.0
}
pub(in crate::model::scenario) fn default_checkpoint_every() -> f64 {
    10.0
}
pub(in crate::model::scenario) fn default_max_future() -> f64 {
    3600.0
}
pub(in crate::model::scenario) fn default_max_receivers() -> usize {
    256
}
pub(in crate::model::scenario) fn default_max_abs_value() -> f64 {
    1e12
}
pub(in crate::model::scenario) fn default_max_position() -> f64 {
    1e8
}
pub(in crate::model::scenario) fn default_max_speed() -> f64 {
    1e4
}
pub(in crate::model::scenario) fn default_bad_residual_nats() -> f64 {
    20.0
}
pub(in crate::model::scenario) fn default_bad_residual_samples() -> u32 {
    3
}
pub(in crate::model::scenario) fn default_exclude_for() -> f64 {
    30.0
}
pub(in crate::model::scenario) fn default_divergence_nats() -> f64 {
    10.0
}
pub(in crate::model::scenario) fn default_divergence_ticks() -> u32 {
    3
}
pub(in crate::model::scenario) fn default_divergence_warmup() -> u32 {
    8
}
pub(in crate::model::scenario) fn default_health_every() -> f64 {
    1.0
}
pub(in crate::model::scenario) fn default_health_log_every() -> f64 {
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
