//! One scenario's part of the daemon: the zenoh side on the async
//! runtime, the filter as a task of the filter pool
//! ([`super::pool`]), a bounded queue between them.
//!
//! ```text
//!  zenoh subscriber --> intake --(bounded queue)--> filter task (Assimilator), run by
//!                         |  notify the pool           |   a worker of the pool
//!                         |                            |   checkpoints (encoded here)
//!  health queries <-- latest health <-- snapshot ------+
//!  estimates      <-- put from the filter's thread ----+
//! ```
//!
//! - The intake only moves payloads into the queue and tells the pool: it
//!   never runs the filter, so sample intake, health queries and timers
//!   never wait behind a tick. A sample that finds the queue full
//!   (`daemon.queue_samples`) is refused as `overflow`: counted, logged,
//!   in health.
//! - The filter runs in turns on a worker of the pool shared by every
//!   scenario of the daemon ([`super::scenarios`]): a turn takes the queued
//!   samples in arrival order for at most a time slice (at least one), or
//!   closes the ticks that are due. Between turns other scenarios run, so
//!   the filter's results never depend on the pool, only their timing.
//! - Health queries are answered at once from the filter's latest health
//!   (at most [`SNAPSHOT_EVERY`] old) with the live load figures.
//! - Overload: the lag is the age of the oldest sample not yet assimilated
//!   (with a shared pool that includes waiting for a worker). Past
//!   `daemon.max_lag_s` health says `overloaded` and the filter merges
//!   ticks ([`Assimilator::set_catch_up`]) until its queue is empty;
//!   health goes on saying so for `max_lag_s` after.
//! - A weighted subsample of the cloud goes with an estimate at most every
//!   `daemon.cloud_every_s` (`daemon.cloud_particles`; a queue of one: when
//!   its publisher is behind, clouds are skipped, never waited for).
//! - Estimates, clouds and health are published with [`Congestion::Drop`]: a
//!   stalled subscriber loses its own copies, nobody else waits. A failed
//!   put is logged and counted; the daemon goes on.
//! - On the way out (cancellation, or the session closing) the intake
//!   stops, the filter assimilates what is queued, closes the open ticks,
//!   writes its last checkpoint and hands back its report; the remaining
//!   estimates and a last health are published; then the session closes.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Sender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use super::checkpoint::{self, CheckpointError};
use super::health::ReceiverState;
use super::pool::{Pool, Task, Turn, Waker};
use super::warn::Warner;
use super::{Assimilator, Counters, Snapshot};
use crate::model::scenario::Scenario;
use crate::service::keys::Topics;
use crate::service::transport::{self, Congestion, Publisher, Received, Session, TransportError};
use crate::service::wire::{
    CheckpointHealth, CloudMsg, EstimateMsg, FailoverHealth, Format, HealthMsg, HealthStatus, OverloadHealth,
};

/// How often the filter refreshes the health the zenoh side serves.
pub const SNAPSHOT_EVERY: Duration = Duration::from_millis(50);

/// What the daemon does.
#[derive(Debug, Clone)]
pub struct DaemonConfig {
    pub scenario: Scenario,
    /// Run seed of the filter (the twin's run r uses `scenario.seed + r`).
    pub seed: u64,
    /// Encoding of the published estimates (samples are decoded by theirs;
    /// health is always JSON).
    pub format: Format,
    /// Checkpoint file: restored on start if it is there and valid, written
    /// every `daemon.checkpoint_every_s` and on shutdown.
    pub checkpoint: Option<PathBuf>,
    /// Fault injection for tests: the next this many puts of estimates or
    /// health fail as if zenoh had refused them.
    #[doc(hidden)]
    pub fail_puts: Arc<AtomicU64>,
    /// Failover: what health says of this daemon's role (set by
    /// [`super::failover`] when it starts serving; `from_checkpoint_tick`
    /// is filled in here). `None`: no `failover` in health.
    pub failover: Option<FailoverHealth>,
}

impl DaemonConfig {
    pub fn new(scenario: Scenario) -> Self {
        Self {
            seed: scenario.seed,
            scenario,
            format: Format::Bincode,
            checkpoint: None,
            fail_puts: Arc::new(AtomicU64::new(0)),
            failover: None,
        }
    }
}

/// What the daemon did, returned when it stops.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DaemonReport {
    pub estimates: u64,
    pub counters: Counters,
    /// Checkpoints: written, restored, refused.
    pub checkpoint: CheckpointHealth,
    /// The load figures at the end (overflow, merged ticks, publish failures).
    pub overload: OverloadHealth,
}

/// A payload and when it arrived.
struct Input {
    received: Received,
    arrived: Instant,
}

/// The filter's latest health, and when its last sample was taken.
struct Latest {
    /// `None` until the filter has started (restored its checkpoint).
    health: Option<HealthMsg>,
    /// How long the last sample taken had waited, and when it was taken.
    waited: Duration,
    taken_at: Instant,
    /// When the filter was last behind and merging ticks (the overload
    /// policy's first lever); `None` if never.
    merging_at: Option<Instant>,
}

/// What the zenoh side and the filter share.
struct Shared {
    started: Instant,
    dt_s: f64,
    max_lag: Duration,
    capacity: usize,
    queued: AtomicUsize,
    overflowed: AtomicU64,
    published: AtomicU64,
    publish_failures: AtomicU64,
    /// The filter is in a turn (a worker runs it).
    busy: AtomicBool,
    latest: Mutex<Latest>,
    /// The last estimate handed to the publisher: the reply to a `get` on
    /// the estimate key (a subscriber that joins mid-run).
    last_estimate: Mutex<Option<EstimateMsg>>,
    /// The daemon's zenoh id, in health (`served_by`).
    served_by: Option<String>,
}

impl Shared {
    /// Age of the oldest sample not yet assimilated: while samples are
    /// queued or the filter is busy, the wait of the last one it took plus
    /// the time since; 0 when it is idle with nothing queued.
    fn lag(&self, latest: &Latest, now: Instant) -> Duration {
        if self.queued.load(Ordering::Acquire) > 0 || self.busy.load(Ordering::Acquire) {
            latest.waited + now.saturating_duration_since(latest.taken_at)
        } else {
            Duration::ZERO
        }
    }

    /// Samples refused as `overflow` since `seen`, which moves on to now.
    fn overflow_since(&self, seen: &mut u64) -> u64 {
        let overflowed = self.overflowed.load(Ordering::Acquire);
        overflowed - std::mem::replace(seen, overflowed)
    }

    /// Leave the filter's latest health (if given) and the wait of
    /// the sample it just took (if any), under one lock.
    fn record(&self, health: Option<HealthMsg>, taken: Option<(Duration, Instant)>, merging: bool) {
        let mut latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        if merging {
            latest.merging_at = Some(Instant::now());
        }
        if let Some(h) = health {
            latest.health = Some(h);
        }
        if let Some((waited, at)) = taken {
            latest.waited = waited;
            latest.taken_at = at;
        }
    }

    /// The health to publish or to answer with: the filter's, with
    /// the live load figures.
    fn health(&self, now: Instant) -> HealthMsg {
        let latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        let mut h = latest
            .health
            .clone()
            .expect("served only after the filter's first health");
        let lag = self.lag(&latest, now);
        // merging ticks, or done with it within max_lag_s: a lag sampled
        // between two merged updates can be under max_lag_s, and the
        // filter keeps up then only by merging
        let merging = latest
            .merging_at
            .is_some_and(|t| now.saturating_duration_since(t) <= self.max_lag);
        drop(latest);
        h.uptime_s = now.saturating_duration_since(self.started).as_secs_f64();
        h.served_by.clone_from(&self.served_by);
        h.estimates = self.published.load(Ordering::Acquire);
        let lag_s = lag.as_secs_f64();
        h.overload.lag_s = lag_s;
        h.overload.lag_ticks = (lag_s / self.dt_s).floor() as u64;
        h.overload.queued_samples = self.queued.load(Ordering::Acquire) as u64;
        h.overload.queue_capacity = self.capacity as u64;
        h.overload.overflowed = self.overflowed.load(Ordering::Acquire);
        h.overload.publish_failures = self.publish_failures.load(Ordering::Acquire);
        // overloaded while the lag is past max_lag_s, while the overload
        // policy merges ticks (and max_lag_s after), and while it keeps the
        // filter below its configured particles (it is then keeping up only
        // by running degraded)
        let cut = h.particles < h.overload.particles_configured;
        if (lag > self.max_lag || merging || cut) && h.status != HealthStatus::Lost {
            h.status = HealthStatus::Overloaded;
        }
        h
    }
}

/// Put `msg` unless a fault is injected; a failure is logged (rate
/// limited) and counted, never returned.
async fn put_counted<M: crate::service::wire::Message>(
    publisher: &Publisher,
    msg: &M,
    shared: &Shared,
    fail_puts: &AtomicU64,
    warner: &mut Warner,
) -> bool {
    let result = match injected_failure(fail_puts) {
        Some(e) => Err(e),
        None => publisher.put(msg).await,
    };
    counted(result, publisher, shared, warner)
}

/// The test hook's failure for this put, if it says one (counted down).
fn injected_failure(fail_puts: &AtomicU64) -> Option<TransportError> {
    fail_puts
        .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| n.checked_sub(1))
        .is_ok()
        .then(|| TransportError::Zenoh("injected publish failure".into()))
}

/// Count and log a put's failure; whether it went out.
fn counted(result: Result<(), TransportError>, publisher: &Publisher, shared: &Shared, warner: &mut Warner) -> bool {
    match result {
        Ok(()) => true,
        Err(e) => {
            shared.publish_failures.fetch_add(1, Ordering::AcqRel);
            if let Some(quiet) = warner.due((), Instant::now()) {
                warn!(key = %publisher.key(), reason = %e, not_logged = quiet, "put failed; going on");
            }
            false
        }
    }
}

/// Where the filter task's estimates go: put from the filter's own thread
/// as each is made ([`Publisher::put_now`]: no hop through the runtime),
/// counted, and kept as the last estimate for late joiners' queries.
struct EstimateSink {
    publisher: Publisher,
    shared: Arc<Shared>,
    fail_puts: Arc<AtomicU64>,
    warner: Warner,
}

impl EstimateSink {
    fn publish(&mut self, out: Vec<EstimateMsg>) {
        for msg in out {
            let result = match injected_failure(&self.fail_puts) {
                Some(e) => Err(e),
                None => self.publisher.put_now(&msg),
            };
            if counted(result, &self.publisher, &self.shared, &mut self.warner) {
                self.shared.published.fetch_add(1, Ordering::AcqRel);
            }
            *self.shared.last_estimate.lock().unwrap_or_else(|e| e.into_inner()) = Some(msg);
        }
    }
}

/// A scenario whose topics are declared and whose filter task has started
/// (restored its checkpoint, left its first health): what
/// [`Started::serve`] runs until the daemon stops.
pub(crate) struct Started {
    cfg: DaemonConfig,
    shared: Arc<Shared>,
    samples: transport::Subscriber,
    in_tx: Sender<Input>,
    waker: Waker<FilterTask>,
    exit: tokio::sync::oneshot::Receiver<std::thread::Result<FilterExit>>,
    clouds: tokio::task::JoinHandle<()>,
    side: tokio::task::JoinHandle<(Publisher, Warner)>,
    aux: CancellationToken,
}

/// Declare the scenario's subscriber, publishers and queryables on
/// `session`, hand its filter to `pool` (turns of at most `slice` of
/// queued samples) and wait for its first health. `served_by` names the
/// daemon in the scenario's health.
///
/// # Errors
/// [`TransportError`] when a declaration fails (what was declared is
/// undeclared), [`TransportError::Config`] when the filter does not start.
pub(crate) async fn start(
    session: &Session,
    cfg: DaemonConfig,
    pool: &Pool<FilterTask>,
    slice: Duration,
    served_by: Option<String>,
) -> Result<Started, TransportError> {
    let started = Instant::now();
    let topics = Topics::new(&cfg.scenario.name)?;
    let estimates = transport::publisher_with(session, topics.estimate(), cfg.format, Congestion::Drop).await?;
    let health_pub = transport::publisher_with(session, topics.health(), Format::Json, Congestion::Drop).await?;
    let cloud_pub = transport::publisher_with(session, topics.cloud(), cfg.format, Congestion::DropBulk).await?;
    let health_queries = transport::queryable(session, topics.health()).await?;
    let estimate_queries = transport::queryable(session, topics.estimate()).await?;
    let samples = transport::subscribe(session, topics.all_samples()).await?;
    let d = &cfg.scenario.daemon;
    let shared = Arc::new(Shared {
        started,
        dt_s: cfg.scenario.dt_s,
        max_lag: Duration::from_secs_f64(d.max_lag_s),
        capacity: d.queue_samples,
        queued: AtomicUsize::new(0),
        overflowed: AtomicU64::new(0),
        published: AtomicU64::new(0),
        publish_failures: AtomicU64::new(0),
        busy: AtomicBool::new(true),
        latest: Mutex::new(Latest {
            health: None,
            waited: Duration::ZERO,
            taken_at: started,
            merging_at: None,
        }),
        last_estimate: Mutex::new(None),
        served_by,
    });
    // unbounded channel, bounded by `queued` (a sync_channel would allocate
    // every slot up front: 96 bytes x daemon.queue_samples)
    let (in_tx, in_rx) = mpsc::channel::<Input>();
    // clouds: at most one waiting; a newer one replaces nothing, it is
    // dropped (the cloud is the first thing a slow consumer loses)
    let (cloud_tx, cloud_rx) = tokio::sync::mpsc::channel::<CloudMsg>(1);
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel::<()>();
    let (exit_tx, mut exit_rx) = tokio::sync::oneshot::channel();
    let waker = pool.spawn(FilterTask {
        cfg: cfg.clone(),
        shared: shared.clone(),
        queue: in_rx,
        estimates: EstimateSink {
            publisher: estimates,
            shared: shared.clone(),
            fail_puts: cfg.fail_puts.clone(),
            warner: Warner::new(),
        },
        clouds: cloud_tx,
        slice,
        ready: Some(ready_tx),
        exit: Some(exit_tx),
        state: None,
    });
    // the checkpoint is restored and the first health is there (the
    // subscriber holds what arrives meanwhile)
    if ready_rx.await.is_err() {
        let why = match exit_rx.try_recv() {
            Ok(Err(panic)) => panic_message(&*panic),
            _ => "it stopped".to_string(),
        };
        return Err(TransportError::Config(format!(
            "the filter of scenario {} did not start: {why}",
            cfg.scenario.name
        )));
    }
    let clouds = tokio::spawn(publish_clouds(
        cloud_pub,
        cloud_rx,
        shared.clone(),
        cfg.fail_puts.clone(),
    ));
    let aux = CancellationToken::new();
    let side = tokio::spawn(serve_health(
        health_pub,
        Queries {
            health: health_queries,
            estimate: estimate_queries,
        },
        topics.clone(),
        shared.clone(),
        cfg.clone(),
        aux.clone(),
    ));
    info!(scenario = %cfg.scenario.name, key = %topics.all_samples(), method = ?cfg.scenario.method(),
          particles = cfg.scenario.filter.particles, seed = cfg.seed, queue = d.queue_samples,
          checkpoint = %cfg.checkpoint.as_ref().map_or("-".into(), |p| p.display().to_string()), "daemon listening");
    Ok(Started {
        cfg,
        shared,
        samples,
        in_tx,
        waker,
        exit: exit_rx,
        clouds,
        side,
        aux,
    })
}

/// A panic's message, when it has one.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic".into())
}

impl Started {
    /// The scenario's name.
    pub(super) fn name(&self) -> &str {
        &self.cfg.scenario.name
    }

    /// Take samples until `token` is cancelled (or the session closes);
    /// then let the filter assimilate what is queued, close the open
    /// ticks, write its last checkpoint; publish the rest and a last
    /// health. The session is left open (it is the daemon's).
    pub(crate) async fn serve(self, token: CancellationToken) -> DaemonReport {
        let Started {
            cfg,
            shared,
            samples,
            in_tx,
            waker,
            exit,
            clouds,
            side,
            aux,
        } = self;
        intake(&samples, &in_tx, &waker, &shared, &token).await;
        drop(in_tx); // the filter takes what is queued, then stops
        waker.notify();
        let exit = match exit.await {
            Ok(Ok(exit)) => exit,
            Ok(Err(panic)) => std::panic::resume_unwind(panic),
            Err(_) => panic!("the filter of scenario {} vanished", cfg.scenario.name),
        };
        if let Err(e) = clouds.await {
            warn!(reason = %e, "cloud publisher ended abnormally");
        }
        aux.cancel();
        let (health_pub, mut warner) = side.await.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()));
        let last = shared.health(Instant::now());
        put_counted(&health_pub, &last, &shared, &cfg.fail_puts, &mut warner).await;
        log_health(&last);
        let counters = exit.counters;
        let published = shared.published.load(Ordering::Acquire);
        info!(
            scenario = %cfg.scenario.name,
            estimates = published,
            received = counters.received,
            assimilated = counters.assimilated,
            late = counters.late_assimilated,
            rejected = counters.rejected_total(),
            merged_ticks = counters.merged_ticks,
            publish_failures = last.overload.publish_failures,
            checkpoints = exit.checkpoint.writes,
            "daemon stopped"
        );
        DaemonReport {
            estimates: published,
            counters,
            checkpoint: exit.checkpoint,
            overload: last.overload,
        }
    }
}

/// Move samples from zenoh into the filter's queue (and tell the pool)
/// until `token` is cancelled or the subscriber closes; refuse (and
/// count) what finds it full.
async fn intake(
    samples: &transport::Subscriber,
    queue: &Sender<Input>,
    waker: &Waker<FilterTask>,
    shared: &Shared,
    token: &CancellationToken,
) {
    let mut warner = Warner::new();
    loop {
        tokio::select! {
            biased;
            _ = token.cancelled() => return,
            received = samples.recv() => {
                let Some(received) = received else {
                    warn!("subscriber closed");
                    return;
                };
                // the only producer: the count cannot pass the capacity
                if shared.queued.load(Ordering::Acquire) >= shared.capacity {
                    let n = shared.overflowed.fetch_add(1, Ordering::AcqRel) + 1;
                    if let Some(quiet) = warner.due((), Instant::now()) {
                        warn!(capacity = shared.capacity, overflowed = n, not_logged = quiet,
                              "filter queue full: sample refused (overflow)");
                    }
                    continue;
                }
                let arrived = Instant::now();
                if shared.queued.fetch_add(1, Ordering::AcqRel) == 0 && !shared.busy.load(Ordering::Acquire) {
                    // the oldest sample not assimilated is this one: the
                    // lag counts from now, also while it waits for a worker
                    shared.record(None, Some((Duration::ZERO, arrived)), false);
                }
                if queue.send(Input { received, arrived }).is_err() {
                    shared.queued.fetch_sub(1, Ordering::AcqRel);
                    warn!("filter gone");
                    return;
                }
                waker.notify();
            }
        }
    }
}

/// Publish the filter's clouds until it stops.
async fn publish_clouds(
    publisher: Publisher,
    mut clouds: tokio::sync::mpsc::Receiver<CloudMsg>,
    shared: Arc<Shared>,
    fail_puts: Arc<AtomicU64>,
) {
    let mut warner = Warner::new();
    while let Some(msg) = clouds.recv().await {
        put_counted(&publisher, &msg, &shared, &fail_puts, &mut warner).await;
    }
}

/// The daemon's queryables: health, and the last estimate.
struct Queries {
    health: transport::Queryable,
    estimate: transport::Queryable,
}

/// Answer health and estimate queries and publish health periodically
/// until `stop`; hands the publisher back for the last health. A query on
/// the estimate key gets the last estimate published, in the daemon's
/// encoding, or no reply before the first one.
async fn serve_health(
    publisher: Publisher,
    queries: Queries,
    topics: Topics,
    shared: Arc<Shared>,
    cfg: DaemonConfig,
    stop: CancellationToken,
) -> (Publisher, Warner) {
    let d = &cfg.scenario.daemon;
    let mut warner = Warner::new();
    let mut next_health = next_period(d.health_every_s, Instant::now());
    let mut next_log = next_period(d.health_log_every_s, Instant::now());
    loop {
        let wake = [next_health, next_log]
            .into_iter()
            .flatten()
            .min()
            .map(tokio::time::Instant::from_std);
        tokio::select! {
            biased;
            _ = stop.cancelled() => break,
            query = queries.health.recv() => {
                let Some(q) = query else { break };
                let h = shared.health(Instant::now());
                if let Err(e) = q.reply(&topics.health(), &h, Format::Json).await {
                    warn!(reason = %e, "health query not answered");
                }
            }
            query = queries.estimate.recv() => {
                let Some(q) = query else { break };
                let last = shared.last_estimate.lock().unwrap_or_else(|e| e.into_inner()).clone();
                if let Some(e) = last {
                    if let Err(e) = q.reply(&topics.estimate(), &e, cfg.format).await {
                        warn!(reason = %e, "estimate query not answered");
                    }
                }
            }
            _ = sleep_until(wake) => {
                let now = Instant::now();
                if next_health.is_some_and(|t| now >= t) {
                    put_counted(&publisher, &shared.health(now), &shared, &cfg.fail_puts, &mut warner).await;
                    next_health = next_period(d.health_every_s, now);
                }
                if next_log.is_some_and(|t| now >= t) {
                    log_health(&shared.health(now));
                    next_log = next_period(d.health_log_every_s, now);
                }
            }
        }
    }
    (publisher, warner)
}

/// What the filter hands back when it stops.
pub(super) struct FilterExit {
    counters: Counters,
    checkpoint: CheckpointHealth,
}

/// One scenario's filter as a [`Task`] of the pool: its queue, its
/// assimilator and the bookkeeping of the overload policy, clouds,
/// checkpoints and health. The first turn restores or starts the
/// assimilator; each later turn takes queued samples in arrival order
/// (at least one, then more while the turn is shorter than `slice`), or
/// closes due ticks when nothing is queued; when the queue is closed and
/// empty the last turn flushes, writes the last checkpoint and hands back
/// the [`FilterExit`].
pub(crate) struct FilterTask {
    cfg: DaemonConfig,
    shared: Arc<Shared>,
    queue: mpsc::Receiver<Input>,
    estimates: EstimateSink,
    clouds: tokio::sync::mpsc::Sender<CloudMsg>,
    slice: Duration,
    ready: Option<tokio::sync::oneshot::Sender<()>>,
    exit: Option<tokio::sync::oneshot::Sender<std::thread::Result<FilterExit>>>,
    /// `None` until the first turn.
    state: Option<Box<FilterState>>,
}

/// The filter's state between turns.
struct FilterState {
    a: Assimilator,
    checkpoints: Checkpoints,
    /// The last estimate published while the filter was behind: when, and
    /// its tick (how fast estimates advance against the data's time).
    behind_from: Option<(Instant, u64)>,
    next_cloud: Instant,
    overflow_seen: u64,
    lagging: bool,
    next_snapshot: Instant,
}

impl Task for FilterTask {
    fn turn(&mut self, now: Instant) -> Turn {
        self.shared.busy.store(true, Ordering::Release);
        let turn = self.run_turn(now);
        self.shared.busy.store(false, Ordering::Release);
        turn
    }

    fn panicked(&mut self, payload: Box<dyn std::any::Any + Send>) {
        self.shared.busy.store(false, Ordering::Release);
        if let Some(exit) = self.exit.take() {
            let _ = exit.send(Err(payload));
        }
    }
}

impl FilterTask {
    fn run_turn(&mut self, begun: Instant) -> Turn {
        if self.state.is_none() {
            self.begin();
            return self.next();
        }
        let mut took = false;
        loop {
            match self.queue.try_recv() {
                Ok(input) => {
                    took = true;
                    self.step(Some(input));
                    if begun.elapsed() >= self.slice {
                        break;
                    }
                }
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    self.finish();
                    return Turn::Done;
                }
            }
        }
        if !took {
            // woken by its timer: close the ticks that are due
            self.step(None);
        }
        self.next()
    }

    /// Restore or start the assimilator, leave the first health.
    fn begin(&mut self) {
        let (cfg, shared) = (&self.cfg, &self.shared);
        let mut checkpoints = Checkpoints::new(cfg, shared.started);
        let a = checkpoints.start(cfg, shared.started);
        let now = Instant::now();
        shared.record(
            Some(health_of(&a, &checkpoints, cfg.failover.as_ref(), now)),
            None,
            false,
        );
        self.state = Some(Box::new(FilterState {
            a,
            checkpoints,
            behind_from: None,
            next_cloud: now,
            overflow_seen: 0,
            lagging: false,
            next_snapshot: now,
        }));
        if let Some(ready) = self.ready.take() {
            let _ = ready.send(());
        }
    }

    /// What the pool does next with this task: another turn at once while
    /// samples are queued, else at the earliest of its tick deadline, its
    /// checkpoint and its health refresh.
    fn next(&self) -> Turn {
        if self.shared.queued.load(Ordering::Acquire) > 0 {
            return Turn::Ready;
        }
        let st = self.state.as_ref().expect("started in the first turn");
        let now = Instant::now();
        let wake = [st.a.deadline(now), st.checkpoints.next_due, Some(st.next_snapshot)]
            .into_iter()
            .flatten()
            .min();
        Turn::Wait(wake)
    }

    /// One input taken (`Some`) or a poll (`None`): the body of the filter
    /// loop, with the overload policy, clouds, checkpoints and health.
    fn step(&mut self, got: Option<Input>) {
        let shared = &*self.shared;
        let cloud_particles = self.cfg.scenario.daemon.cloud_particles;
        let cloud_every = Duration::from_secs_f64(self.cfg.scenario.daemon.cloud_every_s);
        let dt_s = self.cfg.scenario.dt_s;
        let st = self.state.as_mut().expect("started in the first turn");
        let now = Instant::now();
        let mut taken = None;
        let out = match got {
            Some(Input { received, arrived }) => {
                let left = shared.queued.fetch_sub(1, Ordering::AcqRel) - 1;
                let waited = now.saturating_duration_since(arrived);
                taken = Some((waited, now));
                // overload policy: merge ticks from when the lag passes
                // max_lag_s until the queue is empty
                if waited > shared.max_lag {
                    if !st.lagging {
                        warn!(
                            scenario = %self.cfg.scenario.name,
                            lag_s = waited.as_secs_f64(),
                            queued = left,
                            "overloaded: merging ticks until the filter has caught up"
                        );
                    }
                    st.lagging = true;
                } else if left == 0 && st.lagging {
                    st.lagging = false;
                    info!(scenario = %self.cfg.scenario.name, merged_ticks = st.a.counters().merged_ticks, "caught up");
                }
                st.a.set_catch_up(st.lagging && left > 0);
                st.a.offer_payload(&received.key, &received.encoding, &received.payload, now)
            }
            None => st.a.poll(now),
        };
        if let Some(last) = out.last() {
            let update = now.elapsed();
            let queued = shared.queued.load(Ordering::Acquire);
            // while behind, the wall time per second of data from one
            // estimate to the next (the filter is busy all along)
            let mut pace = None;
            if st.lagging {
                if let Some((t, seq)) = st.behind_from.filter(|(_, seq)| last.seq > *seq) {
                    pace = Some(now.saturating_duration_since(t).as_secs_f64() / ((last.seq - seq) as f64 * dt_s));
                }
                st.behind_from = Some((now, last.seq));
            } else {
                st.behind_from = None;
            }
            if shed_or_restore(&mut st.a, update, shared.max_lag, pace, st.lagging, queued) {
                // the next pace is measured with the new count
                st.behind_from = None;
            }
        }
        st.a.count_overflow(shared.overflow_since(&mut st.overflow_seen));
        let published_any = !out.is_empty();
        let last_seq = out.last().map(|e| e.seq);
        self.estimates.publish(out);
        // the last tick's moves, now that its estimate is on its way
        st.a.run_deferred();
        if let Some(seq) = last_seq.filter(|_| cloud_particles > 0 && now >= st.next_cloud) {
            if let Some(c) = st.a.cloud(seq, cloud_particles) {
                // full: the publisher is behind; this one is not needed
                let _ = self.clouds.try_send(c);
            }
            st.next_cloud = now + cloud_every;
        }
        if st.checkpoints.due(now) && st.a.checkpointable() {
            st.checkpoints.write(&st.a, &self.cfg.scenario, now, false);
        }
        let health = (published_any || now >= st.next_snapshot).then(|| {
            st.next_snapshot = now + SNAPSHOT_EVERY;
            health_of(&st.a, &st.checkpoints, self.cfg.failover.as_ref(), now)
        });
        shared.record(health, taken, st.lagging);
    }

    /// The queue is closed and empty: flush, write the last checkpoint,
    /// leave the last health, hand back the exit.
    fn finish(&mut self) {
        let Some(mut st) = self.state.take() else {
            return;
        };
        st.a.set_catch_up(false);
        let now = Instant::now();
        st.a.count_overflow(self.shared.overflow_since(&mut st.overflow_seen));
        self.estimates.publish(st.a.flush(now));
        st.checkpoints.write(&st.a, &self.cfg.scenario, now, true);
        self.shared.record(
            Some(health_of(&st.a, &st.checkpoints, self.cfg.failover.as_ref(), now)),
            None,
            false,
        );
        if let Some(exit) = self.exit.take() {
            let _ = exit.send(Ok(FilterExit {
                counters: st.a.counters().clone(),
                checkpoint: st.checkpoints.health.clone(),
            }));
        }
    }
}

/// The assimilator's health with the checkpoint's, and the failover
/// role the daemon serves the scenario in (with the checkpoint tick it
/// resumed from).
fn health_of(a: &Assimilator, c: &Checkpoints, failover: Option<&FailoverHealth>, now: Instant) -> HealthMsg {
    let mut h = a.health(now);
    h.checkpoint = c.health.clone();
    h.failover = failover.map(|f| FailoverHealth {
        from_checkpoint_tick: c.health.restored_tick,
        ..f.clone()
    });
    h
}

/// The fewest particles the overload policy cuts to: 1/64 of the
/// scenario's count, and not below 1000 (or the scenario's count if less).
pub fn particle_floor(configured: usize) -> usize {
    (configured / 64).max(configured.min(1000))
}

/// Overload policy, second lever: the particle count is cut (at least
/// halved, down to [`particle_floor`]) when
/// - an update (the call that closed a tick) alone takes more than half of
///   `daemon.max_lag_s` (the filter is about to fall behind, or is): to
///   what should take a quarter of it;
/// - or, while the filter is behind and merges ticks, its estimates advance
///   slower than the data's time (`pace`, wall seconds per second of data
///   from one estimate to the next, above 1): merging alone does not catch
///   up, the lag grows by the difference; to what should run at half that
///   pace.
///
/// Updates under an eighth of `max_lag_s` with nothing queued double it
/// back up to the scenario's count. The gap between the thresholds keeps
/// the count from oscillating. Returns whether it cut.
fn shed_or_restore(
    a: &mut Assimilator,
    update: Duration,
    max_lag: Duration,
    pace: Option<f64>,
    lagging: bool,
    queued: usize,
) -> bool {
    let (n, configured) = a.particles();
    let too_slow = update > max_lag / 2;
    let falls_behind = pace.filter(|p| *p > 1.0);
    if (too_slow || falls_behind.is_some()) && n > particle_floor(configured) {
        // the cost of an update is about linear in the particles: aim at a
        // quarter of max_lag_s (or half the pace) at once, at least halving
        let aim = match falls_behind {
            Some(p) if !too_slow => 0.5 / p,
            _ => (max_lag.as_secs_f64() / 4.0) / update.as_secs_f64(),
        };
        let to = ((n as f64 * aim.min(0.5)) as usize).max(particle_floor(configured));
        if too_slow {
            warn!(
                update_s = update.as_secs_f64(),
                from = n,
                to,
                "overloaded: one update takes too long; fewer particles"
            );
        } else {
            warn!(
                pace,
                from = n,
                to,
                "overloaded: merging ticks does not catch up; fewer particles"
            );
        }
        a.set_particles(to);
        return true;
    }
    if !lagging && queued == 0 && update < max_lag / 8 && n < configured {
        a.set_particles((n * 2).min(configured));
    }
    false
}

/// Checkpoint bookkeeping of the filter task.
struct Checkpoints {
    path: Option<PathBuf>,
    every: Option<Duration>,
    next_due: Option<Instant>,
    /// `received` at the last write: nothing new, no write.
    received_at_last: Option<u64>,
    health: CheckpointHealth,
}

impl Checkpoints {
    fn new(cfg: &DaemonConfig, now: Instant) -> Self {
        let every = (cfg.scenario.daemon.checkpoint_every_s > 0.0)
            .then(|| Duration::from_secs_f64(cfg.scenario.daemon.checkpoint_every_s));
        Self {
            path: cfg.checkpoint.clone(),
            every,
            next_due: cfg.checkpoint.as_ref().and(every).map(|e| now + e),
            received_at_last: None,
            health: CheckpointHealth {
                path: cfg.checkpoint.as_ref().map(|p| p.display().to_string()),
                ..Default::default()
            },
        }
    }

    /// The assimilator: restored from the checkpoint if there is a valid
    /// one, else fresh. A refused file is moved aside to `PATH.refused`.
    fn start(&mut self, cfg: &DaemonConfig, now: Instant) -> Assimilator {
        let fresh = || Assimilator::new(&cfg.scenario, cfg.seed);
        let Some(path) = &self.path else {
            return fresh();
        };
        let restored = checkpoint::read::<Snapshot>(&cfg.scenario, path)
            .and_then(|snap| snap.map(|s| Assimilator::restore(&cfg.scenario, s, now)).transpose());
        match restored {
            Ok(Some(a)) => {
                info!(path = %path.display(), tick = ?a.last_closed(), samples = a.samples_total(),
                      "restored checkpoint");
                self.health.restored_tick = a.last_closed();
                self.received_at_last = Some(a.counters().received);
                a
            }
            Ok(None) => {
                info!(path = %path.display(), "no checkpoint yet; starting fresh");
                fresh()
            }
            Err(e) => {
                let reason = e.to_string();
                let aside = refused_path(path);
                let moved = std::fs::rename(path, &aside).is_ok();
                warn!(path = %path.display(), reason = %reason, kept_as = %if moved { aside.display().to_string() } else { "-".into() },
                      "checkpoint refused; starting fresh");
                self.health.refused = Some(reason);
                fresh()
            }
        }
    }

    fn due(&self, now: Instant) -> bool {
        self.next_due.is_some_and(|d| now >= d)
    }

    /// Encode and write atomically (on a filter worker: never on the
    /// async runtime).
    fn write(&mut self, a: &Assimilator, scenario: &Scenario, now: Instant, force: bool) {
        let Some(path) = self.path.clone() else {
            return;
        };
        self.next_due = self.every.map(|e| now + e);
        let received = a.counters().received;
        if !force && self.received_at_last == Some(received) {
            return;
        }
        let tick = a.last_closed();
        let result: Result<(), CheckpointError> =
            checkpoint::encode(scenario, &a.snapshot()).and_then(|bytes| checkpoint::write_atomic(&path, &bytes));
        match result {
            Ok(()) => {
                self.received_at_last = Some(received);
                self.health.writes += 1;
                self.health.last_unix_s = Some(unix_now_s());
                self.health.last_tick = tick;
                debug!(path = %path.display(), tick = ?tick, "checkpoint written");
            }
            Err(e) => {
                self.health.failures += 1;
                warn!(path = %path.display(), reason = %e, "checkpoint not written");
                self.health.last_error = Some(e.to_string());
            }
        }
    }
}

/// Where a refused checkpoint is kept: `PATH.refused` (the whole name plus
/// `.refused`, so `state.ckpt` becomes `state.ckpt.refused`).
pub fn refused_path(path: &std::path::Path) -> PathBuf {
    let mut name = path.as_os_str().to_os_string();
    name.push(".refused");
    PathBuf::from(name)
}

fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The next multiple of `every` after `now`, if periodic.
fn next_period(every_s: f64, now: Instant) -> Option<Instant> {
    (every_s > 0.0).then(|| now + Duration::from_secs_f64(every_s))
}

fn log_health(h: &HealthMsg) {
    let active = h.receivers.iter().filter(|r| r.state == ReceiverState::Active).count();
    let states: Vec<String> = h
        .receivers
        .iter()
        .filter(|r| r.state != ReceiverState::Active)
        .map(|r| format!("{}={}", r.id, r.state))
        .collect();
    let c = &h.counters;
    let o = &h.overload;
    info!(scenario = %h.scenario, status = %h.status, tick = ?h.last_tick, ess = ?h.ess, received = c.received, used = c.used,
          late = c.late_used, dropped = c.dropped, rejected = c.rejected_total, recoveries = c.recoveries,
          receivers_active = active, others = %states.join(","), checkpoints = h.checkpoint.writes,
          lag_s = o.lag_s, queued = o.queued_samples, merged_ticks = o.merged_ticks, "health");
}

async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}
