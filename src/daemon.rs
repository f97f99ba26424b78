//! The filter daemon: subscribes to every receiver of a scenario,
//! assimilates the samples as they arrive (in receiver order, see below),
//! publishes estimates (Sect. 4.3) on `emloc/v1/<scenario>/estimate`.
//!
//! The logic is [`Assimilator`], a pure state machine (no zenoh, no clock:
//! the caller passes the time) that takes raw or decoded samples and returns
//! the estimates to publish; [`run`] is the zenoh loop around it.
//!
//! # Ticks
//!
//! A tick is one step number k (`seq` of the samples; their time is
//! t = k dt). The filter sees a tick as `advance_to(k dt)` (the motion
//! model, when time advances), one `assimilate` per sample (Eq. 8), and
//! `end_tick` (weights, resampling by the method's policy, estimate). The
//! tick open is the lowest one with data that has not been closed; samples
//! of later ticks wait in a buffer (per receiver, zenoh keeps a publisher's
//! order).
//!
//! Samples of the open tick are assimilated in the scenario's receiver
//! order, each as soon as every receiver before it has been assimilated:
//! a sample that arrives in order (the usual case) is assimilated on
//! arrival; one that overtakes an earlier receiver's waits for it or for
//! the tick's close. The likelihood terms of a tick commute anyway, but
//! `resample_move` keeps its samples in arrival order for its bounded
//! history and folds the oldest by a rule that looks at each sample in
//! turn, so a fixed order is what makes a tick's estimate exactly
//! independent of arrival order, and exactly the offline twin's (which
//! assimilates in receiver order). Admitted receivers that are not in the
//! scenario come last, by id.
//!
//! The open tick closes, and its estimate is published, as soon as one of
//! these holds:
//!
//! 1. every expected receiver (the scenario's) has delivered it;
//! 2. every expected receiver that has not delivered it has delivered a
//!    later tick (so its sample of this tick is lost or will come late);
//! 3. `daemon.tick_timeout_s` (wall clock) has passed since the tick's
//!    first sample arrived;
//! 4. the buffer of later samples is full ([`MAX_BUFFERED_SAMPLES`]).
//!
//! So there is exactly one estimate per tick that received data, published
//! when the tick closes; a tick without any sample gets none.
//!
//! A sample of a tick already closed is *late*. With the static motion
//! model it is still exact to use it (the state has not moved): it is
//! assimilated into the open tick (or, between ticks, into the next one)
//! and counted as late. With any other model it is dropped and counted.
//!
//! # Validation at the edge
//!
//! [`Assimilator::offer_payload`] checks encoding, wire version, decoding,
//! the key against the message, the scenario, the receiver (admitted by
//! default if it is one of the scenario's), finite numbers, the time
//! against `seq * dt`, the future horizon and duplicates; a rejected sample
//! is counted by [`Reject`] reason, logged with a rate-limited `warn!`, and
//! never reaches the filter.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use crate::keys::{self, Topic, Topics};
use crate::measurement::Observation;
use crate::motion::MotionModel;
use crate::scenario::Scenario;
use crate::transport::{self, Session, TransportError};
use crate::twin::{self, EmitterFilter};
use crate::wire::{self, EstimateMsg, EstimateStatus, Format, Message, SampleMsg, WireError};

/// Most samples of later ticks held while a tick is open.
pub const MAX_BUFFERED_SAMPLES: usize = 65_536;

/// Duplicate detection remembers this many recent step numbers per receiver.
const DEDUP_WINDOW: u64 = 4096;

/// Why a sample was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reject {
    /// The zenoh encoding is neither bincode nor JSON.
    Encoding,
    /// Another wire version.
    Version,
    /// Bytes that are not a sample.
    Decode,
    /// A NaN or infinite number.
    NonFinite,
    /// The key's receiver or scenario differs from the message's.
    KeyMismatch,
    /// A sample of another scenario.
    WrongScenario,
    /// A receiver the daemon does not admit.
    UnknownReceiver,
    /// `t_s` is not `seq * dt_s`.
    TimeMismatch,
    /// `t_s` is more than `daemon.max_future_s` ahead of the filter.
    Future,
    /// The same `(receiver, seq)` again.
    Duplicate,
    /// A sample of a closed tick that the motion model cannot take.
    TooLate,
}

impl Reject {
    pub fn as_str(self) -> &'static str {
        match self {
            Reject::Encoding => "encoding",
            Reject::Version => "version",
            Reject::Decode => "decode",
            Reject::NonFinite => "non_finite",
            Reject::KeyMismatch => "key_mismatch",
            Reject::WrongScenario => "wrong_scenario",
            Reject::UnknownReceiver => "unknown_receiver",
            Reject::TimeMismatch => "time_mismatch",
            Reject::Future => "future",
            Reject::Duplicate => "duplicate",
            Reject::TooLate => "too_late",
        }
    }

    fn of_wire(e: &WireError) -> Self {
        match e {
            WireError::UnknownEncoding(_) => Reject::Encoding,
            WireError::Version { .. } => Reject::Version,
            WireError::NonFinite(_) => Reject::NonFinite,
            _ => Reject::Decode,
        }
    }
}

/// Why a tick closed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CloseReason {
    /// Every expected receiver delivered.
    Complete,
    /// The missing receivers have moved on to later ticks.
    Overtaken,
    /// `tick_timeout_s` passed.
    Timeout,
    /// The buffer of later samples was full.
    BufferFull,
    /// The daemon is shutting down.
    Shutdown,
}

/// The daemon's counters (the health topic of issue 5 publishes them).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Samples offered, valid or not.
    pub received: u64,
    /// Samples assimilated (late ones included).
    pub assimilated: u64,
    /// Late samples assimilated (static model).
    pub late_assimilated: u64,
    /// Samples rejected, by reason.
    pub rejected: BTreeMap<Reject, u64>,
    /// Ticks closed, by reason.
    pub ticks: BTreeMap<String, u64>,
    /// Estimates not published because a number was not finite.
    pub non_finite_estimates: u64,
}

impl Counters {
    /// Total rejected samples.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }
}

#[derive(Debug, Clone)]
struct OpenTick {
    seq: u64,
    /// Arrival of its first sample.
    opened_at: Instant,
    /// Receivers that delivered this tick's sample.
    delivered: BTreeSet<String>,
    /// Receivers whose samples this tick assimilates: `delivered` and the
    /// senders of late samples.
    contributors: BTreeSet<String>,
    /// Rank (scenario order) of the next receiver to assimilate.
    next_rank: usize,
    /// Samples that arrived before a receiver ranked earlier, by (rank, id).
    held: BTreeMap<(usize, String), Observation>,
}

/// The daemon's filter logic, free of I/O: feed it samples and the time,
/// publish what it returns.
pub struct Assimilator {
    scenario: String,
    dt_s: f64,
    filter: EmitterFilter,
    static_motion: bool,
    tick_timeout: Duration,
    max_future_s: f64,
    expected: BTreeSet<String>,
    /// Each expected receiver's rank: its index in the scenario.
    rank: HashMap<String, usize>,
    admit_unknown: bool,
    open: Option<OpenTick>,
    /// Samples of later ticks, by tick, in arrival order.
    buffer: BTreeMap<u64, Vec<(Observation, Instant)>>,
    buffered: usize,
    last_closed: Option<u64>,
    /// Late samples assimilated between ticks: they count in the next one.
    carried: BTreeSet<String>,
    /// Highest tick delivered, per receiver.
    progress: HashMap<String, u64>,
    /// Recent ticks delivered, per receiver (duplicate detection).
    seen: HashMap<String, BTreeSet<u64>>,
    counters: Counters,
    samples_total: u64,
}

impl Assimilator {
    /// The scenario's filter seeded for run `run_seed` (the twin's
    /// [`twin::build_filter`]), expecting the scenario's receivers.
    pub fn new(scenario: &Scenario, run_seed: u64) -> Self {
        Self::with_filter(scenario, twin::build_filter(scenario, run_seed))
    }

    /// Around a given filter (e.g. one restored from a checkpoint).
    pub fn with_filter(scenario: &Scenario, filter: EmitterFilter) -> Self {
        Self {
            scenario: scenario.name.clone(),
            dt_s: scenario.dt_s,
            static_motion: filter.motion.is_static(),
            filter,
            tick_timeout: Duration::from_secs_f64(scenario.daemon.tick_timeout_s),
            max_future_s: scenario.daemon.max_future_s,
            expected: scenario.receivers.iter().map(|r| r.id.clone()).collect(),
            rank: scenario
                .receivers
                .iter()
                .enumerate()
                .map(|(i, r)| (r.id.clone(), i))
                .collect(),
            admit_unknown: scenario.daemon.admit_unknown_receivers,
            open: None,
            buffer: BTreeMap::new(),
            buffered: 0,
            last_closed: None,
            carried: BTreeSet::new(),
            progress: HashMap::new(),
            seen: HashMap::new(),
            counters: Counters::default(),
            samples_total: 0,
        }
    }

    pub fn filter(&self) -> &EmitterFilter {
        &self.filter
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The last tick closed.
    pub fn last_closed(&self) -> Option<u64> {
        self.last_closed
    }

    /// The tick open, if any.
    pub fn open_tick(&self) -> Option<u64> {
        self.open.as_ref().map(|o| o.seq)
    }

    /// When [`Self::poll`] should be called next (the open tick's timeout).
    pub fn deadline(&self) -> Option<Instant> {
        self.open.as_ref().map(|o| o.opened_at + self.tick_timeout)
    }

    fn reject(&mut self, reason: Reject, receiver: &str, detail: &dyn std::fmt::Display) {
        let n = self.counters.rejected.entry(reason).or_insert(0);
        *n += 1;
        // rate-limited: the 1st, 10th, 100th, ... of each reason
        if is_log_step(*n) {
            warn!(reason = reason.as_str(), receiver, count = *n, detail = %detail, "dropped sample");
        }
    }

    /// A sample as it came off the network: key, zenoh encoding, bytes.
    /// Everything is validated here; see the module docs.
    pub fn offer_payload(&mut self, key: &str, encoding: &str, payload: &[u8], now: Instant) -> Vec<EstimateMsg> {
        self.counters.received += 1;
        let key_receiver = match keys::parse(key) {
            Some(Topic::Sample { scenario, receiver }) if scenario == self.scenario => receiver,
            _ => {
                self.reject(Reject::KeyMismatch, "", &key);
                return Vec::new();
            }
        };
        let msg = match wire::Format::from_encoding(encoding).and_then(|f| wire::decode::<SampleMsg>(payload, f)) {
            Ok(m) => m,
            Err(e) => {
                self.reject(Reject::of_wire(&e), &key_receiver, &e);
                return Vec::new();
            }
        };
        if msg.receiver != key_receiver {
            self.reject(
                Reject::KeyMismatch,
                &key_receiver,
                &format_args!("message says {:?}", msg.receiver),
            );
            return Vec::new();
        }
        self.checked_sample(&msg, now)
    }

    /// A decoded sample message.
    pub fn offer_sample(&mut self, msg: &SampleMsg, now: Instant) -> Vec<EstimateMsg> {
        self.counters.received += 1;
        self.checked_sample(msg, now)
    }

    /// One observation (the typed entry point; tests use it directly).
    pub fn offer(&mut self, obs: Observation, now: Instant) -> Vec<EstimateMsg> {
        self.counters.received += 1;
        self.observation(obs, now)
    }

    fn checked_sample(&mut self, msg: &SampleMsg, now: Instant) -> Vec<EstimateMsg> {
        if msg.scenario != self.scenario {
            self.reject(Reject::WrongScenario, &msg.receiver, &msg.scenario);
            return Vec::new();
        }
        if let Err(e) = msg.check_finite() {
            self.reject(Reject::NonFinite, &msg.receiver, &e);
            return Vec::new();
        }
        self.observation(msg.to_observation(), now)
    }

    fn observation(&mut self, obs: Observation, now: Instant) -> Vec<EstimateMsg> {
        let mut out = Vec::new();
        if let Err(reason) = self.admit(&obs) {
            let detail = format_args!("seq {} t_s {}", obs.seq, obs.t_s);
            self.reject(reason, &obs.receiver.clone(), &detail);
            return out;
        }
        let seq = obs.seq;
        let closed = self.last_closed.is_some_and(|c| seq <= c);
        match &self.open {
            Some(o) if seq == o.seq => self.deliver(obs),
            Some(o) if seq < o.seq => self.late(obs),
            None if closed => self.late(obs),
            _ => {
                self.buffer.entry(seq).or_default().push((obs, now));
                self.buffered += 1;
            }
        }
        self.settle(now, &mut out);
        out
    }

    /// Close the open tick if its timeout has passed (and any buffered tick
    /// that is then due).
    pub fn poll(&mut self, now: Instant) -> Vec<EstimateMsg> {
        let mut out = Vec::new();
        self.settle(now, &mut out);
        out
    }

    /// Close every tick with data, in order (on shutdown).
    pub fn flush(&mut self, now: Instant) -> Vec<EstimateMsg> {
        let mut out = Vec::new();
        loop {
            if self.open.is_none() && !self.open_next() {
                break;
            }
            out.extend(self.close(CloseReason::Shutdown));
        }
        if !self.carried.is_empty() {
            // late samples between ticks with no tick after them: a final
            // estimate that repeats the last tick's number
            let seq = self.last_closed.unwrap_or(0);
            self.open = Some(OpenTick {
                seq,
                opened_at: now,
                delivered: BTreeSet::new(),
                contributors: BTreeSet::new(),
                next_rank: 0,
                held: BTreeMap::new(),
            });
            out.extend(self.close(CloseReason::Shutdown));
        }
        out
    }

    fn admit(&mut self, obs: &Observation) -> Result<(), Reject> {
        if !self.admit_unknown && !self.expected.contains(&obs.receiver) {
            return Err(Reject::UnknownReceiver);
        }
        let nominal = obs.seq as f64 * self.dt_s;
        if (obs.t_s - nominal).abs() > 1e-6 * self.dt_s.max(nominal.abs()) {
            return Err(Reject::TimeMismatch);
        }
        if obs.t_s > self.filter.state.t_s + self.max_future_s {
            return Err(Reject::Future);
        }
        let seen = self.seen.entry(obs.receiver.clone()).or_default();
        if !seen.insert(obs.seq) {
            return Err(Reject::Duplicate);
        }
        let top = *seen.last().expect("just inserted");
        while seen.first().is_some_and(|&f| f + DEDUP_WINDOW < top) {
            seen.pop_first();
        }
        if seen.first().is_some_and(|&f| obs.seq < f) {
            return Err(Reject::Duplicate); // too old to tell: treat as seen
        }
        let p = self.progress.entry(obs.receiver.clone()).or_insert(obs.seq);
        *p = (*p).max(obs.seq);
        Ok(())
    }

    fn assimilate(&mut self, obs: &Observation) {
        self.filter.assimilate(obs);
        self.counters.assimilated += 1;
        self.samples_total += 1;
    }

    /// A sample of a tick already closed (or older than the open one).
    fn late(&mut self, obs: Observation) {
        if !self.static_motion {
            let detail = format!("seq {} after tick {:?} closed", obs.seq, self.last_closed);
            self.reject(Reject::TooLate, &obs.receiver.clone(), &detail);
            return;
        }
        self.assimilate(&obs);
        self.counters.late_assimilated += 1;
        debug!(receiver = %obs.receiver, seq = obs.seq, "late sample assimilated (static model)");
        match self.open.as_mut() {
            Some(o) => {
                o.contributors.insert(obs.receiver);
            }
            None => {
                self.carried.insert(obs.receiver);
            }
        }
    }

    /// Open the lowest buffered tick; false if there is none.
    fn open_next(&mut self) -> bool {
        let Some((seq, items)) = self.buffer.pop_first() else {
            return false;
        };
        self.buffered -= items.len();
        self.filter.advance_to(seq as f64 * self.dt_s);
        let opened_at = items
            .iter()
            .map(|(_, at)| *at)
            .min()
            .expect("a buffered tick has a sample");
        self.open = Some(OpenTick {
            seq,
            opened_at,
            delivered: BTreeSet::new(),
            contributors: std::mem::take(&mut self.carried),
            next_rank: 0,
            held: BTreeMap::new(),
        });
        for (obs, _) in items {
            self.deliver(obs);
        }
        true
    }

    /// A sample of the open tick: assimilate it now if every receiver
    /// ranked before it has been assimilated, else hold it; then whatever
    /// held samples it unblocks.
    fn deliver(&mut self, obs: Observation) {
        let rank = self.rank.get(&obs.receiver).copied().unwrap_or(usize::MAX);
        let o = self.open.as_mut().expect("a tick is open");
        o.contributors.insert(obs.receiver.clone());
        o.delivered.insert(obs.receiver.clone());
        o.held.insert((rank, obs.receiver.clone()), obs);
        let mut ready = Vec::new();
        while let Some(entry) = o.held.first_entry() {
            if entry.key().0 != o.next_rank {
                break;
            }
            ready.push(entry.remove());
            o.next_rank += 1;
        }
        for obs in &ready {
            self.assimilate(obs);
        }
    }

    fn close_reason(&self, now: Instant) -> Option<CloseReason> {
        let o = self.open.as_ref()?;
        let mut missing = self.expected.iter().filter(|r| !o.delivered.contains(*r)).peekable();
        if missing.peek().is_none() {
            return Some(CloseReason::Complete);
        }
        if missing.all(|r| self.progress.get(r).is_some_and(|&p| p > o.seq)) {
            return Some(CloseReason::Overtaken);
        }
        if now >= o.opened_at + self.tick_timeout {
            return Some(CloseReason::Timeout);
        }
        if self.buffered > MAX_BUFFERED_SAMPLES {
            return Some(CloseReason::BufferFull);
        }
        None
    }

    fn settle(&mut self, now: Instant, out: &mut Vec<EstimateMsg>) {
        loop {
            if self.open.is_none() && !self.open_next() {
                return;
            }
            match self.close_reason(now) {
                Some(reason) => out.extend(self.close(reason)),
                None => return,
            }
        }
    }

    fn close(&mut self, reason: CloseReason) -> Option<EstimateMsg> {
        let mut o = self.open.take()?;
        for obs in std::mem::take(&mut o.held).values() {
            self.assimilate(obs);
        }
        let receivers: BTreeSet<String> = o
            .contributors
            .into_iter()
            .chain(std::mem::take(&mut self.carried))
            .collect();
        let estimate = self.filter.end_tick();
        let all = self.expected.iter().all(|r| o.delivered.contains(r));
        let status = EstimateStatus::from_filter(estimate.status, all);
        self.last_closed = Some(self.last_closed.map_or(o.seq, |c| c.max(o.seq)));
        let key = format!("{reason:?}").to_lowercase();
        *self.counters.ticks.entry(key).or_insert(0) += 1;
        let msg = EstimateMsg::from_estimate(
            &self.scenario,
            o.seq,
            &estimate,
            self.samples_total,
            receivers.into_iter().collect(),
            status,
        );
        if let Err(e) = msg.check_finite() {
            self.counters.non_finite_estimates += 1;
            warn!(seq = o.seq, reason = %e, "estimate not published");
            return None;
        }
        debug!(seq = o.seq, close = ?reason, samples = msg.samples_tick, status = %status, "tick closed");
        Some(msg)
    }
}

/// What the daemon does.
#[derive(Debug, Clone)]
pub struct DaemonConfig {
    pub scenario: Scenario,
    /// Run seed of the filter (the twin's run r uses `scenario.seed + r`).
    pub seed: u64,
    /// Encoding of the published estimates (samples are decoded by theirs).
    pub format: Format,
}

impl DaemonConfig {
    pub fn new(scenario: Scenario) -> Self {
        Self {
            seed: scenario.seed,
            scenario,
            format: Format::Bincode,
        }
    }
}

/// What the daemon did, returned when it stops.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DaemonReport {
    pub estimates: u64,
    pub counters: Counters,
}

/// Run the daemon until `token` is cancelled (or the session closes):
/// subscribe to `emloc/v1/<scenario>/rx/*/sample`, feed an [`Assimilator`],
/// publish its estimates; on the way out close the remaining ticks, publish
/// them, and close `session`. Estimates are published whether or not anyone
/// subscribes: a watcher that joins late sees the estimates from then on.
///
/// # Errors
/// [`TransportError`] when the subscriber or publisher cannot be declared
/// or a put fails (the session is closed in every case).
pub async fn run(
    session: Session,
    cfg: DaemonConfig,
    token: CancellationToken,
) -> Result<DaemonReport, TransportError> {
    let result = serve(&session, &cfg, &token).await;
    transport::close(session).await;
    result
}

async fn serve(
    session: &Session,
    cfg: &DaemonConfig,
    token: &CancellationToken,
) -> Result<DaemonReport, TransportError> {
    let topics = Topics::new(&cfg.scenario.name)?;
    let estimates = transport::publisher(session, topics.estimate(), cfg.format).await?;
    let samples = transport::subscribe(session, topics.all_samples()).await?;
    let mut assimilator = Assimilator::new(&cfg.scenario, cfg.seed);
    let mut published = 0u64;
    info!(scenario = %cfg.scenario.name, key = %topics.all_samples(), method = ?cfg.scenario.method(),
          particles = cfg.scenario.filter.particles, seed = cfg.seed, "daemon listening");
    loop {
        let deadline = assimilator.deadline().map(tokio::time::Instant::from_std);
        let out = tokio::select! {
            biased;
            _ = token.cancelled() => break,
            received = samples.recv() => match received {
                Some(r) => assimilator.offer_payload(&r.key, &r.encoding, &r.payload, Instant::now()),
                None => {
                    warn!("subscriber closed");
                    break;
                }
            },
            _ = sleep_until(deadline) => assimilator.poll(Instant::now()),
        };
        for msg in &out {
            estimates.put(msg).await?;
            published += 1;
        }
    }
    for msg in assimilator.flush(Instant::now()) {
        estimates.put(&msg).await?;
        published += 1;
    }
    let counters = assimilator.counters().clone();
    info!(
        estimates = published,
        received = counters.received,
        assimilated = counters.assimilated,
        late = counters.late_assimilated,
        rejected = counters.rejected_total(),
        "daemon stopped"
    );
    Ok(DaemonReport {
        estimates: published,
        counters,
    })
}

/// 1, 10, 100, ...: when a repeated warning is logged again.
fn is_log_step(n: u64) -> bool {
    let mut x = n;
    while x >= 10 && x % 10 == 0 {
        x /= 10;
    }
    x == 1
}

async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::twin;

    fn scenario(static_model: bool) -> Scenario {
        let mut text = crate::scenario::PAPER_TOML.to_string();
        if static_model {
            text = text.replace("method = \"paper\"", "method = \"sir\"");
        }
        Scenario::from_toml_str(&text, "test").unwrap()
    }

    #[test]
    fn complete_ticks_close_at_once_and_match_the_twin() {
        let s = scenario(false);
        let data = twin::simulate(&s, 3);
        let want = twin::run_on_data(&s, 3, &data[..5]).estimates;
        let mut a = Assimilator::new(&s, 3);
        let now = Instant::now();
        let mut got = Vec::new();
        for tick in &data[..5] {
            for (i, obs) in tick.iter().enumerate() {
                let out = a.offer(obs.clone(), now);
                assert_eq!(out.len(), usize::from(i == 3), "one estimate, on the last receiver");
                got.extend(out);
            }
        }
        assert_eq!(got.len(), 5);
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.seq, w.step);
            assert_eq!(g.mean_m, w.mean_m);
            assert_eq!(g.status, EstimateStatus::from_filter(w.status, true));
            assert_eq!(g.receivers.len(), 4);
        }
        assert_eq!(got[4].samples_total, 20);
        assert_eq!(a.counters().ticks.get("complete"), Some(&5));
    }

    #[test]
    fn a_missing_receiver_closes_on_timeout_or_when_overtaken() {
        let s = scenario(false);
        let data = twin::simulate(&s, 1);
        let mut a = Assimilator::new(&s, 1);
        let t0 = Instant::now();
        for obs in &data[0][..3] {
            assert!(a.offer(obs.clone(), t0).is_empty());
        }
        assert_eq!(
            a.deadline(),
            Some(t0 + Duration::from_secs_f64(s.daemon.tick_timeout_s))
        );
        assert!(a.poll(t0 + Duration::from_millis(100)).is_empty());
        let out = a.poll(t0 + Duration::from_secs(3));
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].status, EstimateStatus::Degraded);
        assert_eq!(out[0].receivers, vec!["drone1", "drone2", "drone3"]);
        // tick 2: drone4 goes on to tick 3 without tick 2: overtaken
        for obs in &data[1][..3] {
            assert!(a.offer(obs.clone(), t0).is_empty());
        }
        let out = a.offer(data[2][3].clone(), t0);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].seq, 2);
        assert_eq!(a.counters().ticks.get("overtaken"), Some(&1));
        // drone4's tick 1 now is too late for the random walk
        assert!(a.offer(data[0][3].clone(), t0).is_empty());
        assert_eq!(a.counters().rejected.get(&Reject::TooLate), Some(&1));
    }

    #[test]
    fn late_samples_are_used_with_the_static_model() {
        let s = scenario(true);
        let data = twin::simulate(&s, 1);
        let mut a = Assimilator::new(&s, 1);
        let t0 = Instant::now();
        for obs in &data[0][..3] {
            a.offer(obs.clone(), t0);
        }
        assert_eq!(a.poll(t0 + Duration::from_secs(3)).len(), 1);
        // drone4's tick 1 arrives between ticks: carried into tick 2
        assert!(a.offer(data[0][3].clone(), t0).is_empty());
        let mut out = Vec::new();
        for obs in &data[1] {
            out.extend(a.offer(obs.clone(), t0));
        }
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].samples_tick, 5);
        assert_eq!(out[0].receivers.len(), 4);
        assert_ne!(out[0].status, EstimateStatus::Degraded);
        assert_eq!(a.counters().late_assimilated, 1);
    }

    #[test]
    fn bad_samples_are_counted_and_never_reach_the_filter() {
        let s = scenario(false);
        let obs = twin::simulate(&s, 1)[0][0].clone();
        let mut a = Assimilator::new(&s, 1);
        let now = Instant::now();
        let key = Topics::new("paper").unwrap().sample("drone1").unwrap();
        let good = SampleMsg::from_observation("paper", &obs);
        let bytes = wire::encode(&good, Format::Bincode).unwrap();
        a.offer_payload(&key, "text/plain", &bytes, now);
        a.offer_payload(&key, wire::BINCODE_ENCODING, &bytes[..10], now);
        let other = Topics::new("paper").unwrap().sample("drone2").unwrap();
        a.offer_payload(&other, wire::BINCODE_ENCODING, &bytes, now);
        let mut m = good.clone();
        m.scenario = "other".into();
        a.offer_sample(&m, now);
        let mut m = good.clone();
        m.receiver = "intruder".into();
        a.offer_sample(&m, now);
        let mut m = good.clone();
        m.t_s += 0.5;
        a.offer_sample(&m, now);
        let mut m = good.clone();
        m.value.re = f64::INFINITY;
        a.offer_sample(&m, now);
        a.offer_payload(&key, wire::BINCODE_ENCODING, &bytes, now);
        a.offer_payload(&key, wire::BINCODE_ENCODING, &bytes, now);
        let c = a.counters();
        for r in [
            Reject::Encoding,
            Reject::Decode,
            Reject::KeyMismatch,
            Reject::WrongScenario,
            Reject::UnknownReceiver,
            Reject::TimeMismatch,
            Reject::NonFinite,
            Reject::Duplicate,
        ] {
            assert_eq!(c.rejected.get(&r), Some(&1), "{r:?}: {c:?}");
        }
        assert_eq!(c.received, 9);
        assert_eq!(c.assimilated, 1);
        assert_eq!(a.filter().state.pending_samples, 1);
    }

    #[test]
    fn a_sample_that_overtakes_waits_for_the_receivers_before_it() {
        let s = scenario(false);
        let data = twin::simulate(&s, 1);
        let mut a = Assimilator::new(&s, 1);
        let now = Instant::now();
        let pending = |a: &Assimilator| a.filter().state.pending_samples;
        a.offer(data[0][2].clone(), now); // drone3 first: held
        assert_eq!(pending(&a), 0);
        a.offer(data[0][0].clone(), now); // drone1: assimilated
        assert_eq!(pending(&a), 1);
        a.offer(data[0][1].clone(), now); // drone2, then the held drone3
        assert_eq!(pending(&a), 3);
        let out = a.offer(data[0][3].clone(), now);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].samples_tick, 4);
    }

    #[test]
    fn flush_closes_what_is_open() {
        let s = scenario(false);
        let data = twin::simulate(&s, 1);
        let mut a = Assimilator::new(&s, 1);
        let now = Instant::now();
        a.offer(data[0][0].clone(), now);
        a.offer(data[1][0].clone(), now);
        let out = a.flush(now);
        assert_eq!(out.iter().map(|e| e.seq).collect::<Vec<_>>(), vec![1, 2]);
        assert!(out.iter().all(|e| e.status == EstimateStatus::Degraded));
    }
}
