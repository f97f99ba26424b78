//! The filter daemon: subscribes to every receiver of a scenario,
//! assimilates the samples as they arrive (in receiver order, see below),
//! publishes estimates (Sect. 4.3) on `emloc/v1/<scenario>/estimate` and
//! its health on `emloc/v1/<scenario>/health`, and checkpoints its state.
//!
//! The logic is [`Assimilator`], a pure state machine (no zenoh, no clock:
//! the caller passes the time) that takes raw or decoded samples and returns
//! the estimates to publish; [`run()`] is the zenoh loop around it. The
//! policies are summed up for operators in `docs/OPERATIONS.md`.
//!
//! # Ticks
//!
//! A tick is one step number k (`seq` of the samples; their time is
//! t = k dt). The filter sees a tick as `advance_to(k dt)` (the motion
//! model, when time advances), one `assimilate` per sample (Eq. 8), and
//! `end_tick` (weights, resampling by the method's policy, estimate).
//! Which tick is open, in which order its samples are assimilated (the
//! scenario's receiver order, so that an estimate does not depend on
//! arrival order and is exactly the offline twin's) and when it closes is
//! [`ticks::Ticks`]'s to say; the assimilator does the filter work.
//!
//! So there is exactly one estimate per tick that received data, published
//! when the tick closes; a tick without any sample gets none. Its `status`
//! is `ok` when every receiver of the scenario delivered it, `degraded`
//! when some did not (see `receivers`), `lost` while the filter
//! re-converges after a divergence, or the filter's own `collapsed`,
//! `degenerate`.
//!
//! # Late samples
//!
//! A sample of a tick already closed is *late*. With the static motion
//! model it is still exact to use it (the state has not moved): it is
//! assimilated into the open tick (or, between ticks, into the next one).
//! With a moving model it is used the same way if it is at most
//! `daemon.reorder_window_s` older than the filter's time, an approximation
//! (its likelihood is evaluated on the cloud of a later time; between ticks
//! the weight applies to each particle's path, exactly); older ones are
//! dropped as `too_late`. Either way it is counted.
//!
//! # Validation at the edge
//!
//! [`Admission::admit`] checks, in this order: the key, the
//! encoding, the wire version, decoding, the key against the message, the
//! scenario, the receiver (admitted by default if it is one of the
//! scenario's; `daemon.admit_unknown_receivers` admits others, up to
//! `daemon.max_receivers`), finite numbers, sane ranges (value modulus,
//! position, speed, centre frequency, gain), the time against `seq * dt`,
//! the future horizon (`daemon.max_future_s`) and duplicates (a window of
//! [`DEDUP_WINDOW`] recent steps per receiver). A rejected sample is
//! counted by [`Reject`] reason, logged with a `warn!` at most once per
//! second per reason (with the count of those not logged), and never
//! reaches the filter.
//!
//! # Residuals, divergence, checkpoints
//!
//! Each sample of the open tick is scored against the cloud; receivers
//! with persistently bad scores are left out for a while, and a tick whose
//! evidence stays far below expectation re-initialises the filter from the
//! prior and the tick's data ([`crate::service::daemon::health`]). [`Assimilator::snapshot`]
//! and [`Assimilator::restore`] carry the whole state through a
//! [`crate::service::daemon::checkpoint`] file.
//!
//! # Failover
//!
//! [`failover::serve_scenario`] wraps the serving of one scenario in a
//! zenoh-liveliness election: a standby daemon serves (from the shared
//! checkpoint, read then) once the primary's token has gone.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

pub mod admission;
pub mod assimilator;
pub mod checkpoint;
pub mod failover;
pub mod health;
pub mod pool;
pub mod run;
pub mod scenarios;
pub mod ticks;
pub mod warn;

pub use admission::{Admission, Raw, Refusal, Reject, DEDUP_WINDOW, MAX_CENTER_FREQUENCY_HZ, MAX_LNA_GAIN_DB};

pub use assimilator::{Assimilator, Snapshot, MAX_MERGED_TICKS};
pub use run::{DaemonConfig, DaemonReport};
pub use scenarios::run;
pub use scenarios::{run_many, Added, Daemon, DaemonError, DeclareConfig, PoolConfig};
pub use ticks::{CloseReason, OpenTickSnapshot, MAX_BUFFERED_SAMPLES};

use crate::service::wire::HealthCounters;

/// Most particles a residual score looks at (a systematic subset beyond).
pub const SCORE_PARTICLES: usize = 4096;

/// The daemon's counters (the health topic publishes them; a checkpoint
/// keeps them).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Samples offered, valid or not.
    pub received: u64,
    /// Samples assimilated (late ones included).
    pub assimilated: u64,
    /// Late samples assimilated (static model, or within the reorder window).
    pub late_assimilated: u64,
    /// Samples not used, by reason.
    pub rejected: BTreeMap<Reject, u64>,
    /// Ticks closed, by reason.
    pub ticks: BTreeMap<String, u64>,
    /// Estimates not published because a number was not finite.
    pub non_finite_estimates: u64,
    /// Times the filter was found lost and re-initialised.
    pub recoveries: u64,
    /// Times a receiver was left out for bad residuals.
    pub exclusions: u64,
    /// Ticks merged into a later tick's update (overload policy).
    pub merged_ticks: u64,
    /// Times the overload policy cut the particle count, and restored it.
    pub particle_cuts: u64,
    pub particle_restores: u64,
}

impl Counters {
    /// Total rejected samples.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }

    /// Samples rejected for `reason`.
    pub fn rejected_for(&self, reason: Reject) -> u64 {
        self.rejected.get(&reason).copied().unwrap_or(0)
    }

    fn to_health(&self) -> HealthCounters {
        let too_late = self.rejected_for(Reject::TooLate);
        HealthCounters {
            received: self.received,
            used: self.assimilated,
            late_used: self.late_assimilated,
            late_dropped: too_late,
            dropped: too_late + self.rejected_for(Reject::Excluded),
            rejected: self
                .rejected
                .iter()
                .map(|(r, n)| (r.as_str().to_string(), *n))
                .collect(),
            rejected_total: self.rejected_total(),
            ticks: self.ticks.clone(),
            non_finite_estimates: self.non_finite_estimates,
            recoveries: self.recoveries,
            exclusions: self.exclusions,
        }
    }
}
