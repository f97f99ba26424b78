//! Recording a scenario's traffic to an MCAP file, and replaying the
//! samples of a recording into a daemon (`emloc record`, `emloc replay`;
//! the file layout is [`crate::service::recording`], docs/RECORDING.md).
//!
//! The recorder subscribes to `emloc/v1/<scenario>/**` (every scenario by
//! default) and stores every sample, estimate, truth and health payload
//! exactly as it arrived, with its arrival time (ns since the Unix epoch)
//! as log time; clouds only when asked (they are large).
//!
//! The replayer publishes the recorded samples (and truth) on the keys
//! they were recorded on (or under another scenario name), in recorded
//! order, with their recorded encoding, as fast as possible or at the
//! recorded pace scaled by a speed. Samples block on congestion, so none
//! is lost in transit; a daemon with the recording's seed then publishes
//! the recorded estimate stream byte for byte, as long as its ticks close
//! on data (not on its wall-clock timeout) and it keeps up (no overflow,
//! no merged ticks: its health says so, and the replayer prints it).

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::{Duration, SystemTime};

use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::service::keys::{self, Topic, Topics};
use crate::service::recording::{
    self, LogClock, Recording, RecordingError, RecordingInfo, RecordingWriter, SampleLedger,
};
use crate::service::transport::{self, Publisher, Session, Subscriber, TransportError};
use crate::service::wire::{self, EstimateMsg, Format, HealthMsg, SampleMsg, TruthMsg, WireError};

/// What to record and when to stop.
#[derive(Debug, Clone)]
pub struct RecordConfig {
    pub out: PathBuf,
    /// The scenario to record; `None`: every scenario.
    pub scenario: Option<String>,
    /// The scenario document, stored in the file (exports and replays read
    /// the receivers and the geodetic origin from it).
    pub scenario_toml: Option<String>,
    /// The daemon's seed, when known, for the file's metadata.
    pub seed: Option<u64>,
    /// Record the particle clouds too.
    pub clouds: bool,
    /// Stop after this many estimates.
    pub estimates: Option<u64>,
    /// Stop after this long.
    pub duration: Option<Duration>,
    /// Fail when no zenoh peer is connected after this long.
    pub wait_for_peer: Duration,
    /// Where the session connects, for messages.
    pub endpoints: String,
}

/// How long a recorder stopping on `--estimates N` waits for the samples
/// the last estimates used (they may arrive after them).
pub const SAMPLES_AFTER_LAST_ESTIMATE: Duration = Duration::from_secs(1);

/// What was recorded.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecordReport {
    pub messages: u64,
    pub samples: u64,
    pub estimates: u64,
    pub truth: u64,
    pub health: u64,
    pub clouds: u64,
    /// Payloads on keys outside emloc's key space, or clouds not asked for.
    pub ignored: u64,
    /// Nothing was recorded, and the file that was at the output path was
    /// left as it was (not replaced by an empty recording).
    pub kept_existing: bool,
    /// `foxglove.LocationFix` messages written besides the payloads
    /// (`None`: no geodetic origin, no such channel; docs/RECORDING.md).
    pub location_fixes: Option<u64>,
}

/// How recording or replaying failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("no zenoh peer at {endpoints} after {seconds} s: is emloc-filterd (or a router) running there? (--connect ENDPOINT)")]
    NoPeer { endpoints: String, seconds: f64 },
    #[error("no subscriber for {key} after {seconds} s: start emloc-filterd for the scenario first")]
    NoSubscriber { key: String, seconds: f64 },
    #[error("recorded message {index} on {key}: {source}")]
    Rename {
        index: usize,
        key: String,
        source: WireError,
    },
    #[error("--speed must be finite and >= 0, got {0}")]
    BadSpeed(f64),
}

/// A recorder whose subscriber is declared and whose file is open: what
/// arrives from now on is recorded by [`Recorder::run`].
pub struct Recorder {
    cfg: RecordConfig,
    sub: Subscriber,
    writer: RecordingWriter,
}

impl Recorder {
    /// Open the file (`cfg.out` + `.partial`), subscribe, and wait for a
    /// peer.
    ///
    /// # Errors
    /// [`RecordError::NoPeer`] when no peer comes within
    /// `cfg.wait_for_peer`; the file's and the transport's errors. On an
    /// error the `.partial` file is removed and `cfg.out` is untouched.
    pub async fn start(session: &Session, cfg: RecordConfig, token: &CancellationToken) -> Result<Self, RecordError> {
        let key = match &cfg.scenario {
            Some(s) => format!(
                "{}/{}/{}/**",
                keys::ROOT,
                keys::KEY_VERSION,
                Topics::new(s).map_err(TransportError::from)?.scenario()
            ),
            None => format!("{}/{}/**", keys::ROOT, keys::KEY_VERSION),
        };
        let info = RecordingInfo {
            source: "record",
            clock: LogClock::Arrival,
            scenario: cfg.scenario.clone(),
            seed: cfg.seed,
        };
        // the file first, so that a bad path fails before the wait; it is
        // the `.partial` beside `cfg.out`, which stays as it is until
        // `run` finishes
        let writer = RecordingWriter::create(&cfg.out, &info, cfg.scenario_toml.as_deref())?;
        let sub = match transport::subscribe(session, key.clone()).await {
            Ok(sub) => sub,
            Err(e) => {
                writer.abandon()?;
                return Err(e.into());
            }
        };
        if !transport::wait_for_peer(session, cfg.wait_for_peer, token).await && !token.is_cancelled() {
            writer.abandon()?;
            return Err(RecordError::NoPeer {
                endpoints: cfg.endpoints.clone(),
                seconds: cfg.wait_for_peer.as_secs_f64(),
            });
        }
        info!(key = %key, out = %cfg.out.display(), "recording");
        Ok(Self { cfg, sub, writer })
    }

    /// Record until `token` is cancelled, the session closes, or a stop
    /// condition of the configuration; then finish the file and rename it
    /// to its path (so Ctrl-C leaves a complete file there). A recorder
    /// that stopped before any message came leaves an existing file at the
    /// path as it was ([`RecordReport::kept_existing`]).
    ///
    /// # Errors
    /// The file's errors (the recording so far stays readable).
    pub async fn run(mut self, token: &CancellationToken) -> Result<RecordReport, RecordError> {
        let mut report = RecordReport::default();
        let deadline = self.cfg.duration.map(|d| tokio::time::Instant::now() + d);
        let mut flush = tokio::time::interval(recording::FLUSH_EVERY);
        let mut ledger = SampleLedger::default();
        // after the last estimate asked for: until the samples it used are in
        let mut closing: Option<tokio::time::Instant> = None;
        let result = loop {
            if self.cfg.estimates.is_some_and(|n| report.estimates >= n) {
                // an estimate can overtake its tick's last samples (they come
                // over the receivers' own links): wait for them, briefly
                let complete = ledger.gaps().iter().all(|g| g.missing.is_empty());
                if complete || closing.is_some_and(|d| tokio::time::Instant::now() >= d) {
                    break Ok(());
                }
                closing.get_or_insert(tokio::time::Instant::now() + SAMPLES_AFTER_LAST_ESTIMATE);
            }
            tokio::select! {
                biased;
                _ = token.cancelled() => break Ok(()),
                _ = sleep_until(deadline) => break Ok(()),
                _ = sleep_until(closing) => {}
                _ = flush.tick() => {
                    if let Err(e) = self.writer.flush() {
                        break Err(e);
                    }
                }
                r = self.sub.recv_stamped() => {
                    let Some((r, stamp)) = r else { break Ok(()) };
                    let arrival = unix_ns(SystemTime::now());
                    let counter = match keys::parse(&r.key) {
                        Some(Topic::Sample { .. }) => &mut report.samples,
                        Some(Topic::Estimate { .. }) if closing.is_some() => continue,
                        Some(Topic::Estimate { .. }) => &mut report.estimates,
                        Some(Topic::Truth { .. }) => &mut report.truth,
                        Some(Topic::Health { .. }) => &mut report.health,
                        Some(Topic::Cloud { .. }) if self.cfg.clouds => &mut report.clouds,
                        _ => {
                            report.ignored += 1;
                            continue;
                        }
                    };
                    *counter += 1;
                    ledger.add(&r.key, &r.encoding, &r.payload);
                    if let Err(e) = self.writer.write(&r.key, &r.encoding, &r.payload, arrival, stamp.unwrap_or(arrival)) {
                        break Err(e);
                    }
                }
            }
        };
        report.messages = self.writer.messages();
        // a write failed: what was recorded stays in the `.partial` file
        // (the mcap writer closes it on drop), and `cfg.out` is untouched
        report.location_fixes = self.writer.location_fixes();
        result?;
        if report.messages == 0 && self.cfg.out.exists() {
            // stopped before anything came: an existing file is worth more
            // than an empty recording
            self.writer.abandon()?;
            report.kept_existing = true;
            return Ok(report);
        }
        self.writer.finish()?;
        Ok(report)
    }
}

/// [`Recorder::start`] and [`Recorder::run`], then close `session`.
///
/// # Errors
/// As those.
pub async fn record(
    session: Session,
    cfg: RecordConfig,
    token: CancellationToken,
) -> Result<RecordReport, RecordError> {
    let result = async {
        let recorder = Recorder::start(&session, cfg, &token).await?;
        recorder.run(&token).await
    }
    .await;
    transport::close(session).await;
    result
}

fn unix_ns(t: SystemTime) -> u64 {
    t.duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

/// How to replay.
#[derive(Debug, Clone)]
pub struct ReplayConfig {
    /// 0: as fast as possible; s > 0: the recorded gaps divided by s
    /// (1: the recorded pace).
    pub speed: f64,
    /// Publish under this scenario name instead of the recorded one (the
    /// payloads are re-encoded with the new name, in their own format).
    pub scenario: Option<String>,
    /// Publish the recorded truth too (for a watcher's errors).
    pub truth: bool,
    /// How long to wait for a subscriber (the daemon) on the first key.
    pub wait_for_subscriber: Duration,
    /// How long to wait after the last put before asking the daemon for
    /// its health (so that it has taken the last samples).
    pub settle: Duration,
    /// Collect the daemon's estimates and compare them with the recorded
    /// ones ([`ReplayReport::comparison`]; not under another scenario
    /// name, whose estimates cannot be the recorded bytes).
    pub compare: bool,
    /// With `compare`: how long to go on waiting for the daemon's
    /// estimates after the last put once none comes.
    pub compare_quiet: Duration,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            speed: 0.0,
            scenario: None,
            truth: true,
            wait_for_subscriber: Duration::from_secs(10),
            settle: Duration::from_millis(500),
            compare: true,
            compare_quiet: Duration::from_secs(3),
        }
    }
}

/// The replayed daemon's estimates against the recorded ones, matched by
/// scenario and seq.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Comparison {
    /// Estimates in the recording.
    pub recorded: u64,
    /// Of those, how many the daemon published again.
    pub came: u64,
    /// Of those, how many are identical: the same bytes (in another
    /// encoding than recorded: the same message).
    pub identical: u64,
    /// The first recorded estimate (scenario, seq) that differs or did not
    /// come.
    pub first_difference: Option<(String, u64)>,
}

impl Comparison {
    /// Every recorded estimate came again, identical.
    pub fn reproduced(&self) -> bool {
        self.identical == self.recorded
    }
}

/// What was replayed.
#[derive(Debug, Clone, Default)]
pub struct ReplayReport {
    pub samples: u64,
    pub truth: u64,
    /// Seconds from the first put to the last.
    pub seconds: f64,
    /// Whether the replay was cut short by cancellation.
    pub cancelled: bool,
    /// The health of the daemon of each scenario replayed to, asked for
    /// after the last put (a daemon that answers).
    pub daemon_health: Vec<HealthMsg>,
    /// The daemon's estimates against the recorded ones, with
    /// `cfg.compare` (none when the recording holds no estimate).
    pub comparison: Option<Comparison>,
}

type Collected = std::sync::Arc<std::sync::Mutex<HashMap<(String, u64), crate::service::transport::Received>>>;

/// Collect the estimates published on `sub` (the first of each scenario
/// and seq) into `into` until `stop`.
async fn collect_estimates(sub: Subscriber, into: Collected, stop: CancellationToken) {
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            r = sub.recv() => {
                let Some(r) = r else { return };
                if let Ok(e) = r.decode::<EstimateMsg>() {
                    into.lock().unwrap_or_else(|p| p.into_inner()).entry((e.scenario, e.seq)).or_insert(r);
                }
            }
        }
    }
}

/// Match the collected estimates with the recorded ones.
fn compare(recorded: &BTreeMap<(String, u64), &recording::RecordedMessage>, got: &Collected) -> Comparison {
    let got = got.lock().unwrap_or_else(|p| p.into_inner());
    let mut c = Comparison {
        recorded: recorded.len() as u64,
        ..Comparison::default()
    };
    for (key, m) in recorded {
        let same = got.get(key).map(|r| {
            c.came += 1;
            if r.encoding == m.encoding {
                r.payload == m.payload
            } else {
                let mine = m.format().and_then(|f| wire::decode::<EstimateMsg>(&m.payload, f).ok());
                mine.is_some() && mine == r.decode::<EstimateMsg>().ok()
            }
        });
        if same == Some(true) {
            c.identical += 1;
        } else if c.first_difference.is_none() {
            c.first_difference = Some(key.clone());
        }
    }
    c
}

/// The key and payload to publish for a recorded message, renamed to
/// `scenario` when asked.
fn renamed(m: &recording::RecordedMessage, scenario: Option<&str>) -> Result<Option<(String, Vec<u8>)>, WireError> {
    let Some(topic) = m.topic() else { return Ok(None) };
    let Some(new) = scenario else {
        return Ok(Some((m.key.clone(), m.payload.clone())));
    };
    let format = Format::from_encoding(&m.encoding)?;
    let topics = Topics::new(new).map_err(|e| WireError::UnknownEncoding(e.to_string()))?;
    match topic {
        Topic::Sample { receiver, .. } => {
            let mut s: SampleMsg = wire::decode(&m.payload, format)?;
            s.scenario = new.to_string();
            let key = topics
                .sample(&receiver)
                .map_err(|e| WireError::UnknownEncoding(e.to_string()))?;
            Ok(Some((key, wire::encode(&s, format)?)))
        }
        Topic::Truth { .. } => {
            let mut t: TruthMsg = wire::decode(&m.payload, format)?;
            t.scenario = new.to_string();
            Ok(Some((topics.truth(), wire::encode(&t, format)?)))
        }
        _ => Ok(None),
    }
}

/// Ticks a comparing replay at full speed runs ahead of the estimates that
/// came back: the daemon publishes its estimates with
/// [`transport::Congestion::Drop`], and a burst of a whole recording's
/// ticks could overfill a busy link and lose one.
pub const COMPARE_TICKS_AHEAD: u64 = 4;

/// How long a comparing replay waits for the estimates to catch up before
/// it stops pacing (a daemon that leaves a tick out must not slow the rest).
pub const COMPARE_PACE_WAIT: Duration = Duration::from_secs(2);

/// Publish the samples (and, with `cfg.truth`, the truth) of `rec` on
/// `session`, in recorded order, with their recorded encodings. Waits for
/// a subscriber on the first key first; after the last put, with
/// `cfg.compare`, collects the daemon's estimates and compares them with
/// the recorded ones ([`ReplayReport::comparison`]), then asks each
/// replayed scenario's daemon for its health.
///
/// # Errors
/// [`RecordError::NoSubscriber`] when nothing subscribes to the first key
/// in time; [`RecordError::Rename`] when a payload cannot be re-encoded
/// under `cfg.scenario`; transport errors.
pub async fn replay(
    session: &Session,
    rec: &Recording,
    cfg: &ReplayConfig,
    token: &CancellationToken,
) -> Result<ReplayReport, RecordError> {
    if !cfg.speed.is_finite() || cfg.speed < 0.0 {
        return Err(RecordError::BadSpeed(cfg.speed));
    }
    let mut report = ReplayReport::default();
    // the recorded estimates, and a collector of the daemon's, subscribed
    // before the first put
    let mut recorded: BTreeMap<(String, u64), &recording::RecordedMessage> = BTreeMap::new();
    if cfg.compare && cfg.scenario.is_none() {
        for m in rec.estimates() {
            if let Some(e) = m.format().and_then(|f| wire::decode::<EstimateMsg>(&m.payload, f).ok()) {
                recorded.entry((e.scenario, e.seq)).or_insert(m);
            }
        }
    }
    let collected: Collected = Default::default();
    let stop = token.child_token();
    let collector = if recorded.is_empty() {
        None
    } else {
        let sub = transport::subscribe(session, keys::all_estimates()).await?;
        Some(tokio::spawn(collect_estimates(sub, collected.clone(), stop.clone())))
    };
    let mut publishers: HashMap<String, Publisher> = HashMap::new();
    let mut scenarios: Vec<String> = Vec::new();
    let mut first: Option<(u64, tokio::time::Instant)> = None;
    // at full speed, a comparing replay keeps within COMPARE_TICKS_AHEAD
    // ticks of the estimates that came back
    let mut recorded_seqs: Vec<u64> = recorded.keys().map(|(_, seq)| *seq).collect();
    recorded_seqs.sort_unstable();
    let mut pace = cfg.speed == 0.0 && !recorded_seqs.is_empty();
    for (index, m) in rec.messages.iter().enumerate() {
        let is_truth = matches!(m.topic(), Some(Topic::Truth { .. }));
        if !(matches!(m.topic(), Some(Topic::Sample { .. })) || (cfg.truth && is_truth)) {
            continue;
        }
        let Some((key, payload)) = renamed(m, cfg.scenario.as_deref()).map_err(|source| RecordError::Rename {
            index,
            key: m.key.clone(),
            source,
        })?
        else {
            continue;
        };
        if token.is_cancelled() {
            report.cancelled = true;
            break;
        }
        if !publishers.contains_key(&key) {
            let p = transport::publisher(session, key.clone(), Format::Bincode).await?;
            if !is_truth && !p.wait_for_subscribers(cfg.wait_for_subscriber, token).await? {
                if token.is_cancelled() {
                    report.cancelled = true;
                    break;
                }
                return Err(RecordError::NoSubscriber {
                    key,
                    seconds: cfg.wait_for_subscriber.as_secs_f64(),
                });
            }
            if let Some(Topic::Sample { scenario, .. }) = keys::parse(&key) {
                if !scenarios.contains(&scenario) {
                    scenarios.push(scenario);
                }
            }
            publishers.insert(key.clone(), p);
        }
        if cfg.speed > 0.0 {
            let (t0, start) = *first.get_or_insert((m.log_time_ns, tokio::time::Instant::now()));
            let gap = Duration::from_nanos(m.log_time_ns.saturating_sub(t0));
            let at = start + gap.div_f64(cfg.speed);
            tokio::select! {
                _ = token.cancelled() => {
                    report.cancelled = true;
                    break;
                }
                _ = tokio::time::sleep_until(at) => {}
            }
        } else {
            first.get_or_insert((m.log_time_ns, tokio::time::Instant::now()));
            if pace && !is_truth {
                let seq = m
                    .format()
                    .and_then(|f| wire::decode::<wire::SampleMsg>(&m.payload, f).ok())
                    .map(|s| s.seq);
                if let Some(seq) = seq {
                    let due = recorded_seqs.partition_point(|&q| q + COMPARE_TICKS_AHEAD < seq);
                    let deadline = tokio::time::Instant::now() + COMPARE_PACE_WAIT;
                    while collected.lock().unwrap_or_else(|p| p.into_inner()).len() < due {
                        if tokio::time::Instant::now() >= deadline {
                            pace = false;
                            break;
                        }
                        tokio::select! {
                            _ = token.cancelled() => break,
                            _ = tokio::time::sleep(Duration::from_millis(1)) => {}
                        }
                    }
                }
            }
        }
        publishers[&key].put_raw(payload, &m.encoding).await?;
        if is_truth {
            report.truth += 1;
        } else {
            report.samples += 1;
        }
    }
    report.seconds = first.map_or(0.0, |(_, start)| start.elapsed().as_secs_f64());
    if !report.cancelled {
        tokio::select! {
            _ = token.cancelled() => {}
            _ = tokio::time::sleep(cfg.settle) => {}
        }
    }
    if let Some(task) = collector {
        // until every recorded estimate came again, or none came for a while
        let mut seen = 0;
        let mut quiet_until = tokio::time::Instant::now() + cfg.compare_quiet;
        while !report.cancelled && tokio::time::Instant::now() < quiet_until {
            let (n, complete) = {
                let got = collected.lock().unwrap_or_else(|p| p.into_inner());
                (got.len(), recorded.keys().all(|k| got.contains_key(k)))
            };
            if complete {
                break;
            }
            if n > seen {
                seen = n;
                quiet_until = tokio::time::Instant::now() + cfg.compare_quiet;
            }
            tokio::select! {
                _ = token.cancelled() => break,
                _ = tokio::time::sleep(Duration::from_millis(50)) => {}
            }
        }
        stop.cancel();
        let _ = task.await;
        report.comparison = Some(compare(&recorded, &collected));
    }
    for scenario in &scenarios {
        let key = Topics::new(scenario).map_err(TransportError::from)?.health();
        match transport::get(session, key.clone(), Duration::from_secs(2)).await {
            Ok(replies) => report
                .daemon_health
                .extend(replies.iter().filter_map(|r| r.decode::<HealthMsg>().ok())),
            Err(e) => warn!(key = %key, reason = %e, "health query failed"),
        }
    }
    Ok(report)
}
