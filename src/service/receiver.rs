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

use crate::model::scenario::Scenario;
use crate::model::simulate::SimulatedReceiver;
use crate::service::iq::{IqConfig, IqError, IqSource};
use crate::service::keys::Topics;
use crate::service::transport::{self, Session, TransportError};
use crate::service::wire::{Format, SampleMsg, TruthMsg};

/// Where a receiver's samples come from.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum SampleSource {
    /// The simulator: the twin's samples for the seed.
    #[default]
    Simulated,
    /// A SigMF recording made into tick samples ([`crate::service::iq`]).
    Sigmf {
        meta: std::path::PathBuf,
        /// The track file (GPX or CSV); `None`: the captures' geolocation.
        track: Option<std::path::PathBuf>,
        iq: IqConfig,
    },
    /// Live IQ from an rtl_tcp server ([`crate::service::rtl_tcp`]); the
    /// samples go out as their windows complete, not at `rate_hz`.
    RtlTcp {
        rtl: crate::service::rtl_tcp::RtlConfig,
        /// The track file (GPX or CSV; its absolute times read against the
        /// stream's start).
        track: std::path::PathBuf,
        iq: IqConfig,
    },
}

/// The samples of one receiver, tick by tick.
enum Samples {
    Simulated(Box<SimulatedReceiver>),
    Iq(Box<IqSource>),
}

impl Samples {
    fn open(cfg: &ReceiverConfig, index: usize) -> Result<Self, ReceiverError> {
        match &cfg.source {
            SampleSource::Simulated => Ok(Self::Simulated(Box::new(SimulatedReceiver::new(
                &cfg.scenario,
                index,
                cfg.seed,
            )))),
            SampleSource::RtlTcp { .. } => Err(ReceiverError::Iq(IqError::Setup(
                "an rtl_tcp source is live: it has no tick-by-tick reader".into(),
            ))),
            SampleSource::Sigmf { meta, track, iq } => Ok(Self::Iq(Box::new(IqSource::open(
                &cfg.scenario,
                &cfg.receiver,
                meta,
                track.as_deref(),
                iq.clone(),
            )?))),
        }
    }

    /// The last step the source can give.
    fn last_step(&self) -> Option<u32> {
        match self {
            Self::Simulated(_) => None,
            Self::Iq(src) => Some(src.last_step()),
        }
    }

    /// Step k's message, or `None` when the source has nothing for it.
    fn sample(&mut self, scenario: &str, k: u32) -> Result<Option<SampleMsg>, ReceiverError> {
        match self {
            Self::Simulated(sim) => Ok(Some(SampleMsg::from_observation(scenario, &sim.sample(k)))),
            Self::Iq(src) => Ok(src.sample(k)?.map(|s| {
                let mut m = SampleMsg::from_observation(scenario, &s.obs);
                m.position_sigma_m = s.position_sigma_m;
                m
            })),
        }
    }
}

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
    /// The simulator, or a recording.
    pub source: SampleSource,
    /// Where the reported positions come from (`--position`): the drone's
    /// autopilot or gpsd instead of the source's own track; each sample
    /// carries the position interpolated to its tick's wall-clock time and
    /// the accuracy reported with it.
    pub position: Option<crate::service::position::PositionSource>,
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
            source: SampleSource::Simulated,
            position: None,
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

/// The frame a track file's geodetic positions go through: the
/// scenario's, or (for a local-only scenario, whose tracks are then in
/// x_m, y_m, z_m) one at 0 N 0 E that no local track uses.
fn track_frame(s: &Scenario) -> crate::model::geodetic::LocalFrame {
    s.geodetic_frame().unwrap_or_else(|| {
        crate::model::geodetic::LocalFrame::new(crate::model::geodetic::Geodetic {
            lat_deg: 0.0,
            lon_deg: 0.0,
            alt_m: 0.0,
        })
    })
}

/// Several receivers on one session, side by side: the channels of one
/// wideband recording (`emloc-rx --channel FREQ=SCENARIO`), each publishing
/// to its own scenario; then close `session`.
///
/// # Errors
/// The first [`ReceiverError`] of a channel (the others run to their end).
pub async fn run_channels(
    session: Session,
    cfgs: Vec<ReceiverConfig>,
    token: CancellationToken,
) -> Result<Vec<ReceiverReport>, ReceiverError> {
    let results = futures_util::future::join_all(cfgs.iter().map(|c| publish(&session, c, &token))).await;
    transport::close(session).await;
    results.into_iter().collect()
}

/// Open the configured source once and drop it: a bad recording or track
/// is refused before any session opens.
///
/// # Errors
/// [`ReceiverError`] as [`run`] would give it.
pub fn check_source(cfg: &ReceiverConfig) -> Result<(), ReceiverError> {
    let (index, _) = cfg.check()?;
    match &cfg.source {
        SampleSource::RtlTcp { track, .. } => {
            let frame = track_frame(&cfg.scenario);
            // absolute times are read against the stream's start later;
            // any epoch shows whether the file parses
            let epoch = crate::service::track::Epoch { secs: 0, nanos: 0 };
            crate::service::track::read_file(track, &frame, Some(epoch)).map_err(IqError::from)?;
            Ok(())
        }
        _ => Samples::open(cfg, index).map(drop),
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
    Iq(#[from] IqError),
    #[error("{0}")]
    Stream(String),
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

/// The scenario's topics, and the publisher of this receiver's samples.
async fn sample_publisher(
    session: &Session,
    cfg: &ReceiverConfig,
) -> Result<(Topics, transport::Publisher), ReceiverError> {
    let topics = Topics::new(&cfg.scenario.name).map_err(TransportError::from)?;
    let key = topics.sample(&cfg.receiver).map_err(TransportError::from)?;
    let samples = transport::publisher(session, key, cfg.format).await?;
    Ok((topics, samples))
}

async fn publish(
    session: &Session,
    cfg: &ReceiverConfig,
    token: &CancellationToken,
) -> Result<ReceiverReport, ReceiverError> {
    let (index, rate) = cfg.check()?;
    let s = &cfg.scenario;
    if let SampleSource::RtlTcp { rtl, track, iq } = &cfg.source {
        return publish_live(session, cfg, rtl, track, iq, token).await;
    }
    let period = Duration::from_secs_f64(1.0 / rate);
    let mut source = Samples::open(cfg, index)?;
    let steps = match (cfg.steps, source.last_step()) {
        (Some(n), _) => n,
        (None, Some(last)) => s.steps.min(last),
        (None, None) => s.steps,
    };
    let (topics, samples) = sample_publisher(session, cfg).await?;
    let publish_truth = match cfg.truth {
        // a recording's truth is not the scenario's to tell
        TruthPolicy::Auto => index == 0 && cfg.source == SampleSource::Simulated,
        TruthPolicy::Always => true,
        TruthPolicy::Never => false,
    };
    let truth_pub = match publish_truth {
        true => Some(transport::publisher(session, topics.truth(), cfg.format).await?),
        false => None,
    };
    let positions = Positions::start(cfg, token);
    let emitter = s.truth().emitter;
    let first = cfg.first_step.unwrap_or(1).max(1);
    if let Samples::Simulated(sim) = &mut source {
        for k in 1..first {
            sim.sample(k);
        }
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
        if let Some(p) = &truth_pub {
            p.put(&TruthMsg::new(&s.name, u64::from(k), s.dt_s * f64::from(k), &emitter))
                .await?;
        }
        let Some(mut msg) = source.sample(&s.name, k)? else {
            warn!(receiver = %cfg.receiver, step = k, "no sample: the recording or the track does not cover this tick");
            continue;
        };
        if let Some(p) = &positions {
            p.apply(&mut msg, due.into_std());
        }
        samples.put(&msg).await?;
        published += 1;
        debug!(receiver = %cfg.receiver, seq = msg.seq, t_s = msg.t_s, "sample published");
    }
    info!(receiver = %cfg.receiver, published, "done");
    Ok(ReceiverReport {
        published,
        cancelled: false,
    })
}

/// The rtl_tcp receiver: read the stream (a task, through a bounded
/// buffer), cut it into tick windows, publish each tick's sample as its
/// window completes, until the last step, the stream's end or `token`.
async fn publish_live(
    session: &Session,
    cfg: &ReceiverConfig,
    rtl: &crate::service::rtl_tcp::RtlConfig,
    track_file: &std::path::Path,
    iq: &IqConfig,
    token: &CancellationToken,
) -> Result<ReceiverReport, ReceiverError> {
    use crate::service::rtl_tcp::{self, Event, TickWindows};
    let s = &cfg.scenario;
    let setup = |m: String| ReceiverError::Iq(IqError::Setup(m));
    let spec = s
        .receivers
        .iter()
        .find(|r| r.id == cfg.receiver)
        .ok_or_else(|| setup(format!("receiver {:?} is not in the scenario", cfg.receiver)))?;
    crate::service::iq::require_physical(s).map_err(setup)?;
    let frame = track_frame(s);
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    let epoch = iq.epoch.or(Some(crate::service::track::Epoch {
        secs: i64::try_from(now.as_secs()).unwrap_or(0),
        nanos: now.subsec_nanos(),
    }));
    let track = crate::service::track::read_file(track_file, &frame, epoch).map_err(IqError::from)?;
    let f_e = iq.emitter_frequency_hz.unwrap_or(s.emitter.frequency_hz);
    let offset = f_e - spec.center_frequency_hz;
    let search = iq
        .search_hz
        .unwrap_or_else(|| crate::service::iq::default_search_hz(s, f_e, track.max_speed_mps(), iq.integration_s));
    if offset.abs() + search >= rtl.sample_rate_hz / 2.0 {
        return Err(setup(format!(
            "the tone at f_e - f_r = {offset:.1} Hz (+- {search:.1} Hz) is outside the {} S/s stream's band",
            rtl.sample_rate_hz
        )));
    }
    let (_, samples) = sample_publisher(session, cfg).await?;
    let steps = cfg.steps.unwrap_or(s.steps);
    let first = cfg.first_step.unwrap_or(1).max(1);
    let mut windows = TickWindows::new(
        s.dt_s,
        iq.integration_s,
        rtl.sample_rate_hz,
        offset,
        search,
        first,
        steps,
    );
    // the stream's first ticks go out within milliseconds: wait until the
    // daemon hears this key, as the paced receivers do
    if !samples.wait_for_subscribers(cfg.wait_for_subscriber, token).await? && !token.is_cancelled() {
        warn!(receiver = %cfg.receiver, waited_s = cfg.wait_for_subscriber.as_secs_f64(), "no subscriber yet; reading anyway");
    }
    let positions = Positions::start(cfg, token);
    let (tx, mut rx) = tokio::sync::mpsc::channel(rtl.buffer_chunks.max(1));
    let reader_token = token.child_token();
    let reader = tokio::spawn(rtl_tcp::read_stream(rtl.clone(), tx, reader_token.clone()));
    info!(receiver = %cfg.receiver, address = %rtl.address, key = samples.key(), steps, "reading rtl_tcp");
    let mut published = 0;
    let mut cancelled = false;
    let mut ended = None;
    'stream: while !windows.done() {
        let ev = tokio::select! {
            biased;
            _ = token.cancelled() => { cancelled = true; break 'stream; }
            ev = rx.recv() => ev,
        };
        match ev {
            Some(Event::Iq(chunk)) => {
                for (k, fit) in windows.push(&chunk) {
                    let t_k = f64::from(k) * s.dt_s;
                    let (Some(fit), Some(state)) = (fit, track.state_at(t_k)) else {
                        warn!(receiver = %cfg.receiver, step = k, "no sample: the stream or the track does not cover this tick");
                        continue;
                    };
                    let x = crate::service::iq::tick_sample(
                        &cfg.receiver,
                        k,
                        t_k,
                        &state,
                        spec.lna_gain_db,
                        spec.center_frequency_hz,
                        fit,
                        iq.iq_scale,
                    );
                    let mut m = SampleMsg::from_observation(&s.name, &x.obs);
                    m.position_sigma_m = x.position_sigma_m;
                    if let Some(p) = &positions {
                        p.apply(&mut m, std::time::Instant::now());
                    }
                    samples.put(&m).await?;
                    published += 1;
                }
            }
            Some(Event::End(why)) => {
                ended = Some(why);
                break;
            }
            None => break,
        }
    }
    reader_token.cancel();
    drop(rx);
    let overruns = reader.await.unwrap_or(0);
    info!(receiver = %cfg.receiver, published, overruns, "done");
    match ended {
        Some(why) if !token.is_cancelled() => Err(ReceiverError::Stream(format!(
            "the rtl_tcp stream ended after {published} samples: {why}"
        ))),
        _ => Ok(ReceiverReport { published, cancelled }),
    }
}

/// The `--position` feed of a running receiver.
struct Positions {
    feed: crate::service::position::Feed,
    frame: crate::model::geodetic::LocalFrame,
    _stop: tokio_util::sync::DropGuard,
}

impl Positions {
    /// Start collecting, if the receiver has a position source.
    fn start(cfg: &ReceiverConfig, token: &CancellationToken) -> Option<Self> {
        let source = cfg.position.clone()?;
        let frame = cfg.scenario.geodetic_frame()?;
        let feed = crate::service::position::Feed::new(std::time::Instant::now());
        let stop = token.child_token();
        tokio::spawn(crate::service::position::collect(source, feed.clone(), stop.clone()));
        Some(Self {
            feed,
            frame,
            _stop: stop.drop_guard(),
        })
    }

    /// Put the position at `at` (and its accuracy) into `msg`; without a
    /// fix yet the source's own stays.
    fn apply(&self, msg: &mut SampleMsg, at: std::time::Instant) {
        match self.feed.state_at(self.feed.seconds_at(at), &self.frame) {
            Some(st) => {
                msg.position_m = st.position_m;
                msg.velocity_mps = st.velocity_mps;
                msg.position_sigma_m = st.sigma_m;
            }
            None => debug!(receiver = %msg.receiver, seq = msg.seq, "no position fix yet: the source's position stays"),
        }
    }
}
