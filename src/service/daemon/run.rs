//! The daemon's process: the zenoh side on the async runtime, the filter on
//! its own thread, a bounded queue between them.
//!
//! ```text
//!  zenoh subscriber --> intake --(bounded queue)--> filter thread (Assimilator)
//!                         |                            |   checkpoints (encoded here)
//!  health queries <-- latest health <-- snapshot ------+
//!  estimates      <-- publisher task <-- estimates ----+
//! ```
//!
//! - The intake only moves payloads into the queue: it never runs the
//!   filter, so sample intake, health queries and timers never wait behind
//!   a tick. A sample that finds the queue full (`daemon.queue_samples`) is
//!   refused as `overflow`: counted, logged, in health.
//! - Health queries are answered at once from the filter thread's latest
//!   health (at most [`SNAPSHOT_EVERY`] old) with the live load figures.
//! - Overload: the lag is the age of the oldest sample not yet assimilated.
//!   Past `daemon.max_lag_s` health says `overloaded` and the filter merges
//!   ticks ([`Assimilator::set_catch_up`]) until its queue is empty.
//! - A weighted subsample of the cloud goes with an estimate at most every
//!   `daemon.cloud_every_s` (`daemon.cloud_particles`; a queue of one: when
//!   its publisher is behind, clouds are skipped, never waited for).
//! - Estimates, clouds and health are published with [`Congestion::Drop`]: a
//!   stalled subscriber loses its own copies, nobody else waits. A failed
//!   put is logged and counted; the daemon goes on.
//! - On the way out (cancellation, or the session closing) the intake
//!   stops, the filter thread assimilates what is queued, closes the open
//!   ticks, writes its last checkpoint and hands back its report; the
//!   remaining estimates and a last health are published; then the session
//!   closes.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use serde::{Deserialize, Serialize};
use tokio::sync::mpsc::{unbounded_channel, UnboundedReceiver, UnboundedSender};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use super::checkpoint::{self, CheckpointError};
use super::health::ReceiverState;
use super::warn::Warner;
use super::{Assimilator, Counters, Snapshot};
use crate::model::scenario::Scenario;
use crate::service::keys::Topics;
use crate::service::transport::{self, Congestion, Publisher, Received, Session, TransportError};
use crate::service::wire::{
    CheckpointHealth, CloudMsg, EstimateMsg, FailoverHealth, Format, HealthMsg, HealthStatus, OverloadHealth,
};

/// How often the filter thread refreshes the health the zenoh side serves.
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

/// Run the daemon until `token` is cancelled (or the session closes):
/// restore the checkpoint if there is one, subscribe to
/// `emloc/v1/<scenario>/rx/*/sample`, feed an [`Assimilator`] on the
/// filter thread, publish its estimates, publish and answer queries for its
/// health on `emloc/v1/<scenario>/health`, checkpoint periodically; on the
/// way out assimilate what is queued, close the remaining ticks, publish
/// them, write a last checkpoint, and close `session`. Estimates are
/// published whether or not anyone subscribes.
///
/// # Errors
/// [`TransportError`] when the subscriber, publishers or queryable cannot
/// be declared (the session is closed in every case). A put that fails and
/// a checkpoint that cannot be read or written are not errors: they are
/// logged, counted, and the daemon goes on.
pub async fn run(
    session: Session,
    cfg: DaemonConfig,
    token: CancellationToken,
) -> Result<DaemonReport, TransportError> {
    let result = serve(&session, &cfg, &token).await;
    transport::close(session).await;
    result
}

/// A payload and when it arrived.
struct Input {
    received: Received,
    arrived: Instant,
}

/// The filter thread's latest health, and when its last sample was taken.
struct Latest {
    /// `None` until the filter thread has started (restored its checkpoint).
    health: Option<HealthMsg>,
    /// How long the last sample taken had waited, and when it was taken.
    waited: Duration,
    taken_at: Instant,
}

/// What the zenoh side and the filter thread share.
struct Shared {
    started: Instant,
    dt_s: f64,
    max_lag: Duration,
    capacity: usize,
    queued: AtomicUsize,
    overflowed: AtomicU64,
    published: AtomicU64,
    publish_failures: AtomicU64,
    /// The filter thread is working on a sample (not waiting for one).
    busy: AtomicBool,
    latest: Mutex<Latest>,
    /// The last estimate handed to the publisher: the reply to a `get` on
    /// the estimate key (a subscriber that joins mid-run).
    last_estimate: Mutex<Option<EstimateMsg>>,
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

    /// Leave the filter thread's latest health (if given) and the wait of
    /// the sample it just took (if any), under one lock.
    fn record(&self, health: Option<HealthMsg>, taken: Option<(Duration, Instant)>) {
        let mut latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(h) = health {
            latest.health = Some(h);
        }
        if let Some((waited, at)) = taken {
            latest.waited = waited;
            latest.taken_at = at;
        }
    }

    /// The health to publish or to answer with: the filter thread's, with
    /// the live load figures.
    fn health(&self, now: Instant) -> HealthMsg {
        let latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        let mut h = latest
            .health
            .clone()
            .expect("served only after the filter thread's first health");
        let lag = self.lag(&latest, now);
        drop(latest);
        h.uptime_s = now.saturating_duration_since(self.started).as_secs_f64();
        h.estimates = self.published.load(Ordering::Acquire);
        let lag_s = lag.as_secs_f64();
        h.overload.lag_s = lag_s;
        h.overload.lag_ticks = (lag_s / self.dt_s).floor() as u64;
        h.overload.queued_samples = self.queued.load(Ordering::Acquire) as u64;
        h.overload.queue_capacity = self.capacity as u64;
        h.overload.overflowed = self.overflowed.load(Ordering::Acquire);
        h.overload.publish_failures = self.publish_failures.load(Ordering::Acquire);
        // overloaded while the lag is past max_lag_s, and while the overload
        // policy keeps the filter below its configured particles (it is then
        // keeping up only by running degraded)
        let cut = h.particles < h.overload.particles_configured;
        if (lag > self.max_lag || cut) && h.status != HealthStatus::Lost {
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
    let injected = fail_puts
        .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| n.checked_sub(1))
        .is_ok();
    let result = if injected {
        Err(TransportError::Zenoh("injected publish failure".into()))
    } else {
        publisher.put(msg).await
    };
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

/// [`run`] without closing `session`: failover serves a scenario, stops
/// and serves it again on one session.
pub(crate) async fn serve(
    session: &Session,
    cfg: &DaemonConfig,
    token: &CancellationToken,
) -> Result<DaemonReport, TransportError> {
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
        }),
        last_estimate: Mutex::new(None),
    });
    // unbounded channel, bounded by `queued` (a sync_channel would allocate
    // every slot up front: 96 bytes x daemon.queue_samples)
    let (in_tx, in_rx) = mpsc::channel::<Input>();
    let (out_tx, out_rx) = unbounded_channel::<EstimateMsg>();
    // clouds: at most one waiting; a newer one replaces nothing, it is
    // dropped (the cloud is the first thing a slow consumer loses)
    let (cloud_tx, cloud_rx) = tokio::sync::mpsc::channel::<CloudMsg>(1);
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel::<()>();
    let filter = {
        let (cfg, shared) = (cfg.clone(), shared.clone());
        std::thread::Builder::new()
            .name("emloc-filter".into())
            .spawn(move || filter_thread(&cfg, &shared, &in_rx, &out_tx, &cloud_tx, ready_tx))
            .map_err(|e| TransportError::Config(format!("cannot start the filter thread: {e}")))?
    };
    // the checkpoint is restored and the first health is there (the
    // subscriber holds what arrives meanwhile)
    let _ = ready_rx.await;
    let publishing = tokio::spawn(publish_estimates(
        estimates,
        out_rx,
        shared.clone(),
        cfg.fail_puts.clone(),
    ));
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
    intake(&samples, &in_tx, &shared, token).await;
    drop(in_tx); // the filter thread takes what is queued, then stops
    let exit = match tokio::task::spawn_blocking(move || filter.join()).await {
        Ok(Ok(exit)) => exit,
        Ok(Err(panic)) => std::panic::resume_unwind(panic),
        Err(e) => std::panic::resume_unwind(e.into_panic()),
    };
    if let Err(e) = publishing.await {
        warn!(reason = %e, "estimate publisher ended abnormally");
    }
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
    Ok(DaemonReport {
        estimates: published,
        counters,
        checkpoint: exit.checkpoint,
        overload: last.overload,
    })
}

/// Move samples from zenoh into the filter thread's queue until `token`
/// is cancelled or the subscriber closes; refuse (and count) what finds it
/// full.
async fn intake(samples: &transport::Subscriber, queue: &Sender<Input>, shared: &Shared, token: &CancellationToken) {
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
                shared.queued.fetch_add(1, Ordering::AcqRel);
                if queue.send(Input { received, arrived: Instant::now() }).is_err() {
                    shared.queued.fetch_sub(1, Ordering::AcqRel);
                    warn!("filter thread gone");
                    return;
                }
            }
        }
    }
}

/// Publish the filter thread's estimates until it stops.
async fn publish_estimates(
    publisher: Publisher,
    mut estimates: UnboundedReceiver<EstimateMsg>,
    shared: Arc<Shared>,
    fail_puts: Arc<AtomicU64>,
) {
    let mut warner = Warner::new();
    while let Some(msg) = estimates.recv().await {
        if put_counted(&publisher, &msg, &shared, &fail_puts, &mut warner).await {
            shared.published.fetch_add(1, Ordering::AcqRel);
        }
        *shared.last_estimate.lock().unwrap_or_else(|e| e.into_inner()) = Some(msg);
    }
}

/// Publish the filter thread's clouds until it stops.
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

/// What the filter thread hands back.
struct FilterExit {
    counters: Counters,
    checkpoint: CheckpointHealth,
}

/// The filter thread: restore or start the assimilator, take samples from
/// the queue in arrival order, close ticks when due, checkpoint, refresh
/// the shared health; when the queue is closed and empty, flush and write
/// the last checkpoint.
fn filter_thread(
    cfg: &DaemonConfig,
    shared: &Shared,
    queue: &mpsc::Receiver<Input>,
    estimates: &UnboundedSender<EstimateMsg>,
    clouds: &tokio::sync::mpsc::Sender<CloudMsg>,
    ready: tokio::sync::oneshot::Sender<()>,
) -> FilterExit {
    let cloud_particles = cfg.scenario.daemon.cloud_particles;
    let cloud_every = Duration::from_secs_f64(cfg.scenario.daemon.cloud_every_s);
    let dt_s = cfg.scenario.dt_s;
    // the last estimate published while the filter was behind: when, and
    // its tick (how fast estimates advance against the data's time)
    let mut behind_from: Option<(Instant, u64)> = None;
    let mut next_cloud = Instant::now();
    let mut checkpoints = Checkpoints::new(cfg, shared.started);
    let mut a = checkpoints.start(cfg, shared.started);
    let mut overflow_seen = 0;
    let mut lagging = false;
    let mut next_snapshot = Instant::now();
    let health_of = |a: &Assimilator, c: &Checkpoints, now: Instant| {
        let mut h = a.health(now);
        h.checkpoint = c.health.clone();
        h.failover = cfg.failover.clone().map(|f| FailoverHealth {
            from_checkpoint_tick: c.health.restored_tick,
            ..f
        });
        h
    };
    shared.record(Some(health_of(&a, &checkpoints, Instant::now())), None);
    let _ = ready.send(());
    let send = |out: Vec<EstimateMsg>| {
        for msg in out {
            // the publisher task ends only after this thread: never closed
            let _ = estimates.send(msg);
        }
    };
    loop {
        let now = Instant::now();
        let wake = [a.deadline(now), checkpoints.next_due, Some(next_snapshot)]
            .into_iter()
            .flatten()
            .min()
            .expect("the snapshot time is always set");
        shared.busy.store(false, Ordering::Release);
        let got = queue.recv_timeout(wake.saturating_duration_since(now));
        shared.busy.store(true, Ordering::Release);
        let now = Instant::now();
        let mut taken = None;
        let out = match got {
            Ok(Input { received, arrived }) => {
                let left = shared.queued.fetch_sub(1, Ordering::AcqRel) - 1;
                let waited = now.saturating_duration_since(arrived);
                taken = Some((waited, now));
                // overload policy: merge ticks from when the lag passes
                // max_lag_s until the queue is empty
                if waited > shared.max_lag {
                    if !lagging {
                        warn!(
                            lag_s = waited.as_secs_f64(),
                            queued = left,
                            "overloaded: merging ticks until the filter has caught up"
                        );
                    }
                    lagging = true;
                } else if left == 0 && lagging {
                    lagging = false;
                    info!(merged_ticks = a.counters().merged_ticks, "caught up");
                }
                a.set_catch_up(lagging && left > 0);
                a.offer_payload(&received.key, &received.encoding, &received.payload, now)
            }
            Err(RecvTimeoutError::Timeout) => a.poll(now),
            Err(RecvTimeoutError::Disconnected) => break,
        };
        if let Some(last) = out.last() {
            let update = now.elapsed();
            let queued = shared.queued.load(Ordering::Acquire);
            // while behind, the wall time per second of data from one
            // estimate to the next (the thread is busy all along)
            let mut pace = None;
            if lagging {
                if let Some((t, seq)) = behind_from.filter(|(_, seq)| last.seq > *seq) {
                    pace = Some(now.saturating_duration_since(t).as_secs_f64() / ((last.seq - seq) as f64 * dt_s));
                }
                behind_from = Some((now, last.seq));
            } else {
                behind_from = None;
            }
            if shed_or_restore(&mut a, update, shared.max_lag, pace, lagging, queued) {
                // the next pace is measured with the new count
                behind_from = None;
            }
        }
        a.count_overflow(shared.overflow_since(&mut overflow_seen));
        let published_any = !out.is_empty();
        let last_seq = out.last().map(|e| e.seq);
        send(out);
        if let Some(seq) = last_seq.filter(|_| cloud_particles > 0 && now >= next_cloud) {
            if let Some(c) = a.cloud(seq, cloud_particles) {
                // full: the publisher is behind; this one is not needed
                let _ = clouds.try_send(c);
            }
            next_cloud = now + cloud_every;
        }
        if checkpoints.due(now) && a.checkpointable() {
            checkpoints.write(&a, &cfg.scenario, now, false);
        }
        let health = (published_any || now >= next_snapshot).then(|| {
            next_snapshot = now + SNAPSHOT_EVERY;
            health_of(&a, &checkpoints, now)
        });
        shared.record(health, taken);
    }
    a.set_catch_up(false);
    let now = Instant::now();
    a.count_overflow(shared.overflow_since(&mut overflow_seen));
    send(a.flush(now));
    checkpoints.write(&a, &cfg.scenario, now, true);
    shared.record(Some(health_of(&a, &checkpoints, now)), None);
    shared.busy.store(false, Ordering::Release);
    FilterExit {
        counters: a.counters().clone(),
        checkpoint: checkpoints.health,
    }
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

/// Checkpoint bookkeeping of the filter thread.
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

    /// Encode and write atomically (on the filter thread: never on the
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
    info!(status = %h.status, tick = ?h.last_tick, ess = ?h.ess, received = c.received, used = c.used,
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
