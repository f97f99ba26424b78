//! Many scenarios in one daemon: each with its own topics, queue, health,
//! checkpoint and overload state ([`super::run`]), all sharing one bounded
//! pool of filter threads ([`super::pool`]), round-robin so that a heavy
//! scenario cannot starve a light one; and scenarios declared at run time
//! on `emloc/v1/<scenario>/declare` (docs/WIRE.md, docs/OPERATIONS.md).
//!
//! [`Daemon`] is the handle: [`Daemon::add_scenario`] starts one more
//! (from a file at start, or a declaration), [`Daemon::accept_declarations`]
//! answers declarations, [`Daemon::wait`] runs until the cancellation token
//! and hands back every scenario's report. [`run_many`] is the whole of it
//! for a fixed list, and [`super::run()`] for one scenario.
//!
//! A declaration is validated by [`Scenario::from_toml_str`], the function
//! a `--config` file goes through, so a document the daemon refuses would
//! be refused as a file with the same message. A refused declaration
//! touches nothing that runs.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use super::failover::{self, FailoverConfig};
use super::pool::Pool;
use super::run::{self, DaemonConfig, DaemonReport, FilterTask};
use super::warn::Warner;
use crate::model::scenario::Scenario;
use crate::service::keys::{self, Topics};
use crate::service::transport::{self, Request, Session, TransportError};
use crate::service::wire::{self, DeclareErrorMsg, DeclareRefusal, DeclaredKeys, DeclaredMsg, Format};

/// Scenarios a daemon runs at most by default (`--max-scenarios`): each
/// holds its particles, its queue and a few zenoh declarations, so the
/// bound keeps a flood of declarations from exhausting the host.
pub const DEFAULT_MAX_SCENARIOS: usize = 64;

/// The default time slice of a turn: a scenario with queued samples takes
/// them for at most this long (plus the update a sample may trigger, which
/// cannot be interrupted) before the next scenario's turn. A few ms: far
/// below any tick period, and long enough that switching costs nothing.
pub const DEFAULT_SLICE: Duration = Duration::from_millis(5);

/// Largest scenario document a declaration may carry, bytes. The shipped
/// scenarios are 2-5 KiB.
pub const MAX_DECLARE_BYTES: usize = 1 << 20;

/// Run the daemon for one scenario until `token` is cancelled (or the
/// session closes): restore the checkpoint if there is one, subscribe to
/// `emloc/v1/<scenario>/rx/*/sample`, feed an [`Assimilator`](super::Assimilator) on a
/// filter thread of its own, publish its estimates, publish and answer
/// queries for its health on `emloc/v1/<scenario>/health`, checkpoint
/// periodically; on the way out assimilate what is queued, close the
/// remaining ticks, publish them, write a last checkpoint, and close
/// `session`. Estimates are published whether or not anyone subscribes.
/// Several scenarios in one daemon: [`super::run_many`] or [`Daemon`].
///
/// # Errors
/// [`TransportError`] when the subscriber, publishers or queryable cannot
/// be declared, or the filter thread cannot start (the session is closed
/// in every case). A put that fails and a checkpoint that cannot be read
/// or written are not errors: they are logged, counted, and the daemon
/// goes on.
pub async fn run(
    session: Session,
    cfg: DaemonConfig,
    token: CancellationToken,
) -> Result<DaemonReport, TransportError> {
    let pool = PoolConfig {
        filter_threads: 1,
        ..PoolConfig::default()
    };
    let daemon = Daemon::new(session, pool, 1, token)
        .await
        .map_err(|e| e.into_transport())?;
    if let Err(e) = daemon.add_scenario(cfg).await {
        daemon.close().await;
        return Err(e.into_transport());
    }
    let mut reports = daemon.wait().await;
    match reports.pop() {
        Some((_, report)) => Ok(report),
        None => Err(TransportError::Config("the scenario did not run".into())),
    }
}

/// The filter pool of a daemon.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PoolConfig {
    /// Worker threads shared by every scenario (at least 1).
    pub filter_threads: usize,
    /// Longest run of queued samples one scenario takes in a turn
    /// ([`DEFAULT_SLICE`]).
    pub slice: Duration,
}

impl Default for PoolConfig {
    /// As many threads as the machine's available parallelism.
    fn default() -> Self {
        Self {
            filter_threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            slice: DEFAULT_SLICE,
        }
    }
}

/// How declared scenarios run (what a file gets from the flags).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeclareConfig {
    /// Encoding of their estimates.
    pub format: Format,
    /// Their checkpoints: `DIR/<scenario>.ckpt`; none without.
    pub checkpoint_dir: Option<PathBuf>,
}

/// Why a scenario was not added.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("scenario {0:?} is given more than once (scenario names must be unique in a daemon)")]
    Duplicate(String),
    #[error("scenario {0:?} already runs with another document")]
    Exists(String),
    #[error("scenario {name:?}: the daemon runs {max} scenarios already (its --max-scenarios)")]
    Limit { name: String, max: usize },
    #[error("scenario {0:?}: the daemon is stopping")]
    Stopping(String),
    #[error("cannot start the filter threads: {0}")]
    Pool(String),
}

impl DaemonError {
    /// As a [`TransportError`] (what [`super::run()`] returns).
    pub fn into_transport(self) -> TransportError {
        match self {
            DaemonError::Transport(t) => t,
            other => TransportError::Config(other.to_string()),
        }
    }
}

/// A scenario added: started now (`created`), or already running with the
/// same document; the reply to its declaration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Added {
    pub created: bool,
    pub reply: DeclaredMsg,
}

/// A running daemon of many scenarios; see the module docs.
pub struct Daemon {
    inner: Arc<Inner>,
}

struct Inner {
    session: Session,
    pool: Pool<FilterTask>,
    slice: Duration,
    max_scenarios: usize,
    token: CancellationToken,
    served_by: String,
    registry: tokio::sync::Mutex<Registry>,
    /// Scenarios whose serving task has not ended, and a signal when one
    /// ends (they all end when the session closes).
    running: AtomicUsize,
    ended: Notify,
}

#[derive(Default)]
struct Registry {
    scenarios: BTreeMap<String, Entry>,
    /// Each scenario's task: its name and report once it has served (a
    /// standby that never took over has none).
    tasks: Vec<tokio::task::JoinHandle<Option<(String, DaemonReport)>>>,
    declarations: Option<tokio::task::JoinHandle<()>>,
    closed: bool,
}

struct Entry {
    scenario: Scenario,
    reply: DeclaredMsg,
}

impl Daemon {
    /// Start the filter pool of a daemon on `session` that runs at most
    /// `max_scenarios` scenarios until `token` is cancelled. It runs none
    /// yet: [`Daemon::add_scenario`].
    ///
    /// # Errors
    /// [`DaemonError::Pool`] when the threads cannot be started (the
    /// session is closed then).
    pub async fn new(
        session: Session,
        pool: PoolConfig,
        max_scenarios: usize,
        token: CancellationToken,
    ) -> Result<Self, DaemonError> {
        let workers = match Pool::new(pool.filter_threads, "emloc-filter") {
            Ok(p) => p,
            Err(e) => {
                transport::close(session).await;
                return Err(DaemonError::Pool(e.to_string()));
            }
        };
        let served_by = transport::session_id(&session);
        info!(daemon = %served_by, filter_threads = workers.threads(), max_scenarios, slice_ms = pool.slice.as_secs_f64() * 1e3,
              "filter pool started");
        Ok(Self {
            inner: Arc::new(Inner {
                session,
                pool: workers,
                slice: pool.slice,
                max_scenarios,
                token,
                served_by,
                registry: tokio::sync::Mutex::new(Registry::default()),
                running: AtomicUsize::new(0),
                ended: Notify::new(),
            }),
        })
    }

    /// The daemon's zenoh id (what each scenario's health says as
    /// `served_by`).
    pub fn id(&self) -> &str {
        &self.inner.served_by
    }

    /// The scenarios it runs, by name.
    pub async fn scenarios(&self) -> Vec<String> {
        self.inner.registry.lock().await.scenarios.keys().cloned().collect()
    }

    /// Start serving `cfg`'s scenario: declare its topics, restore its
    /// checkpoint, run its filter on the pool. A scenario of the same name
    /// and the same document is not started twice: `created` is false.
    ///
    /// # Errors
    /// [`DaemonError::Exists`] for the name of a running scenario with
    /// another document, [`DaemonError::Limit`] at `max_scenarios`,
    /// [`DaemonError::Stopping`] once the token is cancelled,
    /// [`DaemonError::Transport`] when zenoh refuses a declaration. The
    /// scenarios that run are not affected.
    pub async fn add_scenario(&self, cfg: DaemonConfig) -> Result<Added, DaemonError> {
        self.inner.add(cfg).await
    }

    /// Serve `cfg`'s scenario with failover (docs/OPERATIONS.md,
    /// "Failover"): hold its standby token and wait, or serve it on the
    /// pool as [`Daemon::add_scenario`] does while this daemon is its
    /// primary, as [`failover::serve_scenario`] decides. The name is taken
    /// at once: a declaration of it is refused as [`DaemonError::Exists`]
    /// unless it is the same document.
    ///
    /// # Errors
    /// As [`Daemon::add_scenario`], checked now; a failure later (a token
    /// or a subscriber zenoh refuses) is logged and ends that scenario only.
    pub async fn add_scenario_with_failover(&self, cfg: DaemonConfig, fo: FailoverConfig) -> Result<(), DaemonError> {
        self.inner.add_with_failover(cfg, fo).await
    }

    /// Answer declarations on `emloc/v1/*/declare` (a complete queryable:
    /// see [`transport::complete_queryable`]) until the token is
    /// cancelled; declared scenarios run as `cfg` says.
    ///
    /// # Errors
    /// [`TransportError`] when the queryable cannot be declared.
    pub async fn accept_declarations(&self, cfg: DeclareConfig) -> Result<(), TransportError> {
        let queries = transport::complete_queryable(&self.inner.session, keys::all_declares()).await?;
        info!(key = %queries.key(), max_scenarios = self.inner.max_scenarios, "accepting declarations");
        let inner = self.inner.clone();
        let task = tokio::spawn(async move {
            let mut warner = Warner::new();
            loop {
                tokio::select! {
                    biased;
                    _ = inner.token.cancelled() => break,
                    q = queries.recv() => {
                        let Some(q) = q else { break };
                        inner.answer(q, &cfg, &mut warner).await;
                    }
                }
            }
        });
        self.inner.registry.lock().await.declarations = Some(task);
        Ok(())
    }

    /// Run until the token is cancelled (or the session closes under
    /// every scenario), then stop every scenario (each assimilates what is
    /// queued, closes its ticks, writes its last checkpoint), close the
    /// session and hand back each scenario's report, by name in the order
    /// they were added.
    pub async fn wait(self) -> Vec<(String, DaemonReport)> {
        let inner = &self.inner;
        loop {
            let ended = inner.ended.notified();
            let any = !inner.registry.lock().await.tasks.is_empty();
            if inner.token.is_cancelled() || (any && inner.running.load(Ordering::Acquire) == 0) {
                break;
            }
            tokio::select! {
                _ = inner.token.cancelled() => break,
                _ = ended => {}
            }
        }
        self.close_inner().await
    }

    /// Stop at once (whether or not the token is cancelled): what
    /// [`Daemon::wait`] does after the token.
    pub async fn close(self) -> Vec<(String, DaemonReport)> {
        self.inner.token.cancel();
        self.close_inner().await
    }

    async fn close_inner(self) -> Vec<(String, DaemonReport)> {
        let (tasks, declarations) = {
            let mut reg = self.inner.registry.lock().await;
            reg.closed = true;
            (std::mem::take(&mut reg.tasks), reg.declarations.take())
        };
        // every scenario's intake ends with the token
        self.inner.token.cancel();
        if let Some(d) = declarations {
            let _ = d.await;
        }
        let mut out = Vec::new();
        for t in tasks {
            match t.await {
                Ok(Some(r)) => out.push(r),
                Ok(None) => {}
                Err(e) if e.is_panic() => std::panic::resume_unwind(e.into_panic()),
                Err(e) => warn!(reason = %e, "a scenario's task was cancelled"),
            }
        }
        transport::close(self.inner.session.clone()).await;
        // the workers are idle now; joining them blocks for a moment only
        if let Ok(inner) = Arc::try_unwrap(self.inner) {
            let _ = tokio::task::spawn_blocking(move || drop(inner)).await;
        }
        out
    }
}

impl Inner {
    async fn add(self: &Arc<Self>, cfg: DaemonConfig) -> Result<Added, DaemonError> {
        let mut reg = self.registry.lock().await;
        let reply = match self.reserve(&reg, &cfg)? {
            Ok(reply) => reply,
            Err(same) => return Ok(same),
        };
        let name = cfg.scenario.name.clone();
        let scenario = cfg.scenario.clone();
        let started = run::start(&self.session, cfg, &self.pool, self.slice, Some(self.served_by.clone())).await?;
        self.running.fetch_add(1, Ordering::AcqRel);
        let (me, token) = (self.clone(), self.token.clone());
        reg.tasks.push(tokio::spawn(async move {
            let name = started.name().to_string();
            let report = started.serve(token).await;
            me.running.fetch_sub(1, Ordering::AcqRel);
            me.ended.notify_waiters();
            Some((name, report))
        }));
        reg.scenarios.insert(
            name,
            Entry {
                scenario,
                reply: reply.clone(),
            },
        );
        Ok(Added { created: true, reply })
    }

    /// The name and the reply of `cfg`'s scenario, checked against the
    /// registry (`Ok(Err(added))`: the same document already runs).
    fn reserve(&self, reg: &Registry, cfg: &DaemonConfig) -> Result<Result<DeclaredMsg, Added>, DaemonError> {
        let name = cfg.scenario.name.clone();
        if reg.closed || self.token.is_cancelled() {
            return Err(DaemonError::Stopping(name));
        }
        if let Some(e) = reg.scenarios.get(&name) {
            return if e.scenario == cfg.scenario {
                Ok(Err(Added {
                    created: false,
                    reply: DeclaredMsg {
                        created: false,
                        ..e.reply.clone()
                    },
                }))
            } else {
                Err(DaemonError::Exists(name))
            };
        }
        if reg.scenarios.len() >= self.max_scenarios {
            return Err(DaemonError::Limit {
                name,
                max: self.max_scenarios,
            });
        }
        let topics = Topics::new(&name).map_err(TransportError::from)?;
        Ok(Ok(DeclaredMsg {
            version: wire::WIRE_VERSION,
            scenario: name,
            seed: cfg.seed,
            particles: cfg.scenario.filter.particles as u64,
            created: true,
            served_by: self.served_by.clone(),
            keys: DeclaredKeys {
                samples: topics.all_samples(),
                estimate: topics.estimate(),
                health: topics.health(),
                cloud: topics.cloud(),
            },
        }))
    }

    async fn add_with_failover(self: &Arc<Self>, cfg: DaemonConfig, fo: FailoverConfig) -> Result<(), DaemonError> {
        let mut reg = self.registry.lock().await;
        let reply = match self.reserve(&reg, &cfg)? {
            Ok(reply) => reply,
            Err(_same) => return Ok(()),
        };
        let scenario = cfg.scenario.clone();
        let name = scenario.name.clone();
        self.running.fetch_add(1, Ordering::AcqRel);
        let me = self.clone();
        reg.tasks.push(tokio::spawn(async move {
            let serve = |cfg: DaemonConfig, stop: CancellationToken| {
                let me = me.clone();
                Box::pin(async move {
                    let started = run::start(&me.session, cfg, &me.pool, me.slice, Some(me.served_by.clone())).await?;
                    Ok(started.serve(stop).await)
                })
                    as std::pin::Pin<Box<dyn std::future::Future<Output = Result<DaemonReport, TransportError>> + Send>>
            };
            let result = failover::serve_scenario(&me.session, cfg, &fo, &me.token, &serve).await;
            me.running.fetch_sub(1, Ordering::AcqRel);
            me.ended.notify_waiters();
            match result {
                Ok(r) => r.served.map(|report| (name, report)),
                Err(e) => {
                    warn!(scenario = %name, reason = %e, "failover of the scenario stopped");
                    None
                }
            }
        }));
        reg.scenarios.insert(scenario.name.clone(), Entry { scenario, reply });
        Ok(())
    }

    /// Validate, start and reply to one declaration.
    async fn answer(self: &Arc<Self>, q: Request, cfg: &DeclareConfig, warner: &mut Warner<DeclareRefusal>) {
        let key = q.key().to_string();
        let scenario = keys::parse_declare(&key).unwrap_or_default();
        let outcome = self.declare(&q, &scenario, cfg).await;
        let sent = match &outcome {
            Ok(added) => {
                info!(scenario = %scenario, created = added.created, seed = added.reply.seed,
                      particles = added.reply.particles, "scenario declared");
                q.reply(&key, &added.reply, Format::Json).await
            }
            Err((reason, message)) => {
                if let Some(quiet) = warner.due(*reason, Instant::now()) {
                    warn!(scenario = %scenario, reason = %reason, message = %message, not_logged = quiet,
                          "declaration refused");
                }
                let msg = DeclareErrorMsg {
                    version: wire::WIRE_VERSION,
                    scenario: scenario.clone(),
                    reason: *reason,
                    message: message.clone(),
                };
                q.reply_err(&msg, Format::Json).await
            }
        };
        if let Err(e) = sent {
            warn!(scenario = %scenario, reason = %e, "declaration not answered");
        }
    }

    async fn declare(
        self: &Arc<Self>,
        q: &Request,
        scenario: &str,
        cfg: &DeclareConfig,
    ) -> Result<Added, (DeclareRefusal, String)> {
        if scenario.is_empty() {
            return Err((
                DeclareRefusal::Invalid,
                format!("{} is not a declare key (emloc/v1/<scenario>/declare)", q.key()),
            ));
        }
        let len = q.payload_len();
        if len > MAX_DECLARE_BYTES {
            return Err((
                DeclareRefusal::TooLarge,
                format!("the document is {len} bytes; a daemon takes at most {MAX_DECLARE_BYTES}"),
            ));
        }
        let text = String::from_utf8(q.payload())
            .map_err(|_| (DeclareRefusal::Invalid, "the document is not UTF-8 text".to_string()))?;
        if text.trim().is_empty() {
            return Err((
                DeclareRefusal::Invalid,
                "no document: the query's payload must be the scenario's TOML".into(),
            ));
        }
        // the same validation as a --config file; off the runtime's
        // workers (it walks the receivers' tracks over every step)
        let origin = format!("declared scenario {scenario}");
        let parsed = tokio::task::spawn_blocking(move || Scenario::from_toml_str(&text, &origin))
            .await
            .map_err(|e| (DeclareRefusal::Failed, format!("validation did not finish: {e}")))?;
        let s = parsed.map_err(|e| (DeclareRefusal::Invalid, e.to_string()))?;
        if s.name != scenario {
            return Err((
                DeclareRefusal::NameMismatch,
                format!(
                    "the document's name is {:?} but it was declared on {}: declare it on {}",
                    s.name,
                    q.key(),
                    Topics::new(&s.name).map(|t| t.declare()).unwrap_or_default()
                ),
            ));
        }
        let mut dcfg = DaemonConfig::new(s);
        dcfg.format = cfg.format;
        dcfg.checkpoint = cfg.checkpoint_dir.as_ref().map(|d| d.join(format!("{scenario}.ckpt")));
        self.add(dcfg).await.map_err(|e| {
            let reason = match &e {
                DaemonError::Exists(_) | DaemonError::Duplicate(_) => DeclareRefusal::Exists,
                DaemonError::Limit { .. } => DeclareRefusal::Limit,
                DaemonError::Stopping(_) => DeclareRefusal::Stopping,
                DaemonError::Transport(_) | DaemonError::Pool(_) => DeclareRefusal::Failed,
            };
            (reason, e.to_string())
        })
    }
}

/// Run `cfgs`' scenarios in one daemon on `session`, their filters on one
/// pool as `pool` says, until `token` is cancelled; close the session and
/// hand back their reports in the order given. No declarations (see
/// [`Daemon`] for that).
///
/// # Errors
/// [`DaemonError::Duplicate`] for two scenarios of one name (nothing
/// starts), or the first scenario that cannot start (the ones started are
/// stopped). The session is closed in every case.
pub async fn run_many(
    session: Session,
    cfgs: Vec<DaemonConfig>,
    pool: PoolConfig,
    token: CancellationToken,
) -> Result<Vec<DaemonReport>, DaemonError> {
    let mut seen = std::collections::BTreeSet::new();
    if let Some(dup) = cfgs.iter().find(|c| !seen.insert(c.scenario.name.clone())) {
        let name = dup.scenario.name.clone();
        transport::close(session).await;
        return Err(DaemonError::Duplicate(name));
    }
    let daemon = Daemon::new(session, pool, cfgs.len().max(1), token).await?;
    for cfg in cfgs {
        if let Err(e) = daemon.add_scenario(cfg).await {
            daemon.close().await;
            return Err(e);
        }
    }
    Ok(daemon.wait().await.into_iter().map(|(_, r)| r).collect())
}
