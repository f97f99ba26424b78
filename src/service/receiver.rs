//! A simulated drone receiver as a streaming task: each tick it computes
//! its own position on its track and the noisy sample of Eq. 5 (the truth
//! comes from the scenario) and publishes both on
//! `emloc/v1/<scenario>/rx/<receiver>/sample`.
//!
//! The samples are [`crate::model::simulate::SimulatedReceiver`]'s: the noise stream of
//! receiver `id` in run seed `seed` is the one `emloc twin` uses, so the
//! daemon fed by these processes sees exactly the twin's data.
//!
//! Truth: the emitter's position at each step is published on
//! `emloc/v1/<scenario>/truth` for scoring, by one receiver only (by default
//! the scenario's first: [`TruthPolicy::Auto`]), since every receiver would
//! publish the same thing. The daemon never subscribes to it.
//!
//! Timing: step k (k = 1, 2, ...) is published at `start + (k - 1) / rate`
//! on the wall clock, where `start` is when a subscriber (the daemon) was
//! found; the default rate is real time, 1 / `dt_s`.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use crate::model::propagation::Truth;
use crate::model::scenario::Scenario;
use crate::model::simulate::SimulatedReceiver;
use crate::service::keys::Topics;
use crate::service::transport::{self, Session, TransportError};
use crate::service::wire::{Format, SampleMsg, TruthMsg};

/// Who publishes the truth topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TruthPolicy {
    /// Only the scenario's first receiver.
    #[default]
    Auto,
    Always,
    Never,
}

impl std::str::FromStr for TruthPolicy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "always" => Ok(Self::Always),
            "never" => Ok(Self::Never),
            _ => Err(format!("unknown truth policy {s:?} (auto, always or never)")),
        }
    }
}

/// What one receiver task does.
#[derive(Debug, Clone)]
pub struct ReceiverConfig {
    pub scenario: Scenario,
    /// The receiver's id in the scenario.
    pub receiver: String,
    /// Run seed (the twin's run r uses `scenario.seed + r`).
    pub seed: u64,
    /// Samples per second of wall clock; `None`: real time (1 / `dt_s`).
    pub rate_hz: Option<f64>,
    /// How many steps to publish, from `first_step` on (a count, not the
    /// last step); `None`: the scenario's `steps`.
    pub steps: Option<u32>,
    /// The first step published (a receiver that joins or restarts
    /// mid-run); the noise of the steps before it is drawn and discarded,
    /// so step k is still the twin's. `None`: step 1.
    pub first_step: Option<u32>,
    pub format: Format,
    pub truth: TruthPolicy,
    /// How long to wait for a subscriber (and, with `wait_for_recorder`,
    /// a recorder) before failing ([`ReceiverError::NoSubscriber`]).
    pub wait_for_subscriber: Duration,
    /// Publish even when nothing subscribes within `wait_for_subscriber`
    /// (a warning instead of the error).
    pub publish_anyway: bool,
    /// Wait for a subscriber to the scenario's whole key space (`emloc
    /// record`'s `emloc/v1/<scenario>/**`) too, so that a recorder gets
    /// every sample: in peer mode each subscriber is reached over its own
    /// link, and the daemon's is there first.
    pub wait_for_recorder: bool,
    /// Where the session connects, for messages.
    pub endpoints: String,
}

impl ReceiverConfig {
    /// Receiver `receiver` of `scenario`, seeded with the scenario's seed,
    /// real time, every step, bincode.
    pub fn new(scenario: Scenario, receiver: &str) -> Self {
        Self {
            seed: scenario.seed,
            scenario,
            receiver: receiver.to_string(),
            rate_hz: None,
            steps: None,
            first_step: None,
            format: Format::Bincode,
            truth: TruthPolicy::Auto,
            wait_for_subscriber: Duration::from_secs(30),
            publish_anyway: false,
            wait_for_recorder: false,
            endpoints: transport::DEFAULT_ENDPOINT.to_string(),
        }
    }

    /// The receiver's index in the scenario and the rate in force.
    ///
    /// # Errors
    /// [`ReceiverError::UnknownReceiver`], [`ReceiverError::BadRate`].
    pub fn check(&self) -> Result<(usize, f64), ReceiverError> {
        let s = &self.scenario;
        let index = s.receivers.iter().position(|r| r.id == self.receiver).ok_or_else(|| {
            let ids: Vec<&str> = s.receivers.iter().map(|r| r.id.as_str()).collect();
            ReceiverError::UnknownReceiver(self.receiver.clone(), ids.join(", "))
        })?;
        let rate = self.rate_hz.unwrap_or(1.0 / s.dt_s);
        if !(rate.is_finite() && rate > 0.0) {
            return Err(ReceiverError::BadRate(rate));
        }
        Ok((index, rate))
    }
}

/// A receiver task that cannot run.
#[derive(Debug, thiserror::Error)]
pub enum ReceiverError {
    #[error("receiver {0:?} is not in the scenario (its receivers: {1})")]
    UnknownReceiver(String, String),
    #[error("--rate must be finite and > 0, got {0}")]
    BadRate(f64),
    #[error(
        "no subscriber for {key} after {seconds} s ({peers}): is emloc-filterd running this \
         scenario there? (--connect ENDPOINT; --publish-anyway publishes without one)"
    )]
    NoSubscriber { key: String, seconds: f64, peers: String },
    #[error(
        "no recorder of {scenario} after {seconds} s (--wait-recorder): start emloc record \
         --config FILE (or --scenario {scenario}) before the receivers, at the same daemon"
    )]
    NoRecorder { scenario: String, seconds: f64 },
    #[error(transparent)]
    Transport(#[from] TransportError),
}

/// What a receiver task did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReceiverReport {
    /// Samples published.
    pub published: u32,
    /// Whether the task stopped on cancellation before its last step.
    pub cancelled: bool,
}

/// Publish the receiver's samples (and, by policy, the truth) step by step
/// until the last step or `token` is cancelled; then close `session`.
///
/// # Errors
/// [`ReceiverError`] for an unknown receiver, a bad rate, or a transport
/// failure (the session is closed in every case).
pub async fn run(
    session: Session,
    cfg: ReceiverConfig,
    token: CancellationToken,
) -> Result<ReceiverReport, ReceiverError> {
    let result = publish(&session, &cfg, &token).await;
    transport::close(session).await;
    result
}

async fn publish(
    session: &Session,
    cfg: &ReceiverConfig,
    token: &CancellationToken,
) -> Result<ReceiverReport, ReceiverError> {
    let (index, rate) = cfg.check()?;
    let s = &cfg.scenario;
    let period = Duration::from_secs_f64(1.0 / rate);
    let steps = cfg.steps.unwrap_or(s.steps);
    let topics = Topics::new(&s.name).map_err(TransportError::from)?;
    let samples = transport::publisher(
        session,
        topics.sample(&cfg.receiver).map_err(TransportError::from)?,
        cfg.format,
    )
    .await?;
    let publish_truth = match cfg.truth {
        TruthPolicy::Auto => index == 0,
        TruthPolicy::Always => true,
        TruthPolicy::Never => false,
    };
    let truth_pub = match publish_truth {
        true => Some(transport::publisher(session, topics.truth(), cfg.format).await?),
        false => None,
    };
    let emitter = Truth::from_scenario(s).emitter;
    let mut sim = SimulatedReceiver::new(s, index, cfg.seed);
    let first = cfg.first_step.unwrap_or(1).max(1);
    for k in 1..first {
        sim.sample(k);
    }

    let deadline = tokio::time::Instant::now() + cfg.wait_for_subscriber;
    if !samples.wait_for_subscribers(cfg.wait_for_subscriber, token).await? && !token.is_cancelled() {
        if !cfg.publish_anyway {
            let peers = transport::neighbours(session).await;
            let peers = match peers.peers.len() + peers.routers.len() {
                0 => format!("no zenoh peer at {}", cfg.endpoints),
                n => format!("connected to {n} peers or routers through {}", cfg.endpoints),
            };
            return Err(ReceiverError::NoSubscriber {
                key: samples.key().to_string(),
                seconds: cfg.wait_for_subscriber.as_secs_f64(),
                peers,
            });
        }
        warn!(receiver = %cfg.receiver, waited_s = cfg.wait_for_subscriber.as_secs_f64(), "no subscriber yet; publishing anyway (--publish-anyway)");
    }
    if cfg.wait_for_recorder {
        // nobody publishes on this key, and only a subscriber to the whole
        // scenario (a recorder's `<scenario>/**`) matches it: once it
        // matches, that subscriber is known here, and it matches the sample
        // and truth keys as well
        let probe = transport::publisher(session, topics.recorder_probe(), cfg.format).await?;
        let left = deadline.saturating_duration_since(tokio::time::Instant::now());
        if !probe.wait_for_subscribers(left, token).await? && !token.is_cancelled() {
            return Err(ReceiverError::NoRecorder {
                scenario: s.name.clone(),
                seconds: cfg.wait_for_subscriber.as_secs_f64(),
            });
        }
    }
    let last = first.saturating_add(steps).saturating_sub(1);
    info!(receiver = %cfg.receiver, key = samples.key(), first, last, rate_hz = rate, seed = cfg.seed, "publishing");
    let start = tokio::time::Instant::now();
    let mut published = 0;
    for k in first..=last {
        let due = start + period * (k - first);
        tokio::select! {
            biased;
            _ = token.cancelled() => {
                info!(receiver = %cfg.receiver, published, "cancelled");
                return Ok(ReceiverReport { published, cancelled: true });
            }
            _ = tokio::time::sleep_until(due) => {}
        }
        let obs = sim.sample(k);
        if let Some(p) = &truth_pub {
            p.put(&TruthMsg::new(&s.name, obs.seq, obs.t_s, &emitter)).await?;
        }
        samples.put(&SampleMsg::from_observation(&s.name, &obs)).await?;
        published += 1;
        debug!(receiver = %cfg.receiver, seq = obs.seq, t_s = obs.t_s, "sample published");
    }
    info!(receiver = %cfg.receiver, published, "done");
    Ok(ReceiverReport {
        published,
        cancelled: false,
    })
}
