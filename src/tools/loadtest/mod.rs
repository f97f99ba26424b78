//! `emloc loadtest`: the real daemon process under load on loopback, for
//! the soak of issue 5 (item 8) and the latency, rate and memory figures of
//! issue 6 (items 3 and 4).
//!
//! One run ([`run`]) writes a temporary scenario (the paper's emitter, N
//! receivers on a ring or a grid around it flying straight at 50-80 m/s),
//! starts `emloc-filterd` on a free loopback port as a child process, and
//! from one in-process zenoh session publishes every receiver's samples
//! ([`SimulatedReceiver`], one blocking publisher per receiver key) tick by
//! tick, at a fixed rate or as fast as the daemon takes them (at most
//! [`MAX_RATE_IN_FLIGHT`] ticks ahead of the last estimate), for a fixed
//! time or number of ticks. It subscribes to the estimates and to the
//! health topic and reports:
//!
//! - samples published, samples the daemon used (`samples_total` of the
//!   last estimate) and the difference; rejected and dropped from the last
//!   health message's counters;
//! - the rate the daemon assimilated at while loaded: the growth of
//!   `samples_total` over the estimates' arrival times; the daemon's CPU
//!   time per sample (`/proc/<pid>/stat`);
//! - estimate latency per tick k: from just before the put of tick k's last
//!   sample to the arrival of tick k's estimate at this process's
//!   subscriber (one wall clock, this process's), p50/p99/max;
//! - the daemon's memory from `/proc/<pid>/status`: `VmRSS` before the
//!   load, after the first second of it, every second, at the end, and the
//!   peak `VmHWM`.
//!
//! The child is stopped (SIGTERM, SIGKILL after 5 s) at the end, on an
//! error and on cancellation (Ctrl-C); `kill_on_drop` covers a panic.
//!
//! [`run_suite`] runs the set that `emloc bench` folds into its report:
//! latency at 1e3 and 1e4 particles, the sustained rate at 1e3, and bytes
//! per particle from the peak RSS at 1e3 and 1e6 particles.
//!
//! Methods ([`Method`]): `paper` is Algorithm 1 (random walk, weight,
//! resample every tick), a fixed cost per tick; `default` is what a
//! scenario without `filter.method` gets (`resample_move`, static), whose
//! cost varies with the tempering stages and MCMC moves it needs. Both use
//! systematic resampling and the amplitude likelihood unless told
//! otherwise.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::process::{Child, Command};
use tokio_util::sync::CancellationToken;

use crate::model::scenario::{LikelihoodKind, MethodKind, ReceiverSpec, ResamplingKind, Scenario, ScenarioError};
use crate::model::simulate::SimulatedReceiver;
use crate::service::keys::Topics;
use crate::service::transport::{self, Publisher, Role, Session, Subscriber, TransportError, ZenohOptions};
use crate::service::wire::{EstimateMsg, Format, SampleMsg};

mod suite;

use crate::tools::procfs::{loadavg_1m, proc_cpu_s, proc_status_kb};
pub use suite::*;

/// Name of the generated scenario (its key chunk).
pub const SCENARIO_NAME: &str = "loadtest";

/// Tick period used when publishing as fast as possible, s (only the
/// samples' time stamps depend on it).
const MAX_RATE_DT_S: f64 = 1e-3;

/// Ticks published ahead of the last estimate in the max-rate runs: enough
/// that the daemon always has samples waiting (its subscriber queue holds
/// 1024), few enough that the backlog stays out of the TCP buffers. Without
/// a window, a daemon slower than the publisher fills megabytes of socket
/// buffer; a blocked writer is woken only when half of that has drained,
/// and a put blocked for 5 s makes zenoh close the link (its
/// `wait_before_close`), which loses samples.
pub const MAX_RATE_IN_FLIGHT: u64 = 256;

/// How long to wait after the last estimate for a health message that has
/// seen every sample (the daemon publishes one a second by default).
const HEALTH_WAIT: Duration = Duration::from_secs(3);

/// How the generated receivers are placed around the emitter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// Evenly on a circle of 60 km radius, flying tangentially.
    #[default]
    Ring,
    /// On a square grid with 30 km spacing centred on the emitter.
    Grid,
}

/// Which filter the daemon runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Algorithm 1: random walk, weight, resample every tick (fixed cost).
    #[default]
    Paper,
    /// The default of a scenario without `filter.method`: `resample_move`
    /// with a static emitter (variable cost).
    Default,
}

/// What one load run does.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// The directory holding `emloc-filterd`.
    pub bin_dir: PathBuf,
    pub receivers: usize,
    pub layout: Layout,
    /// Ticks per second (each receiver publishes one sample per tick);
    /// `None`: as fast as the daemon takes them (blocking back-pressure).
    pub rate_hz: Option<f64>,
    /// Stop publishing after this long, s.
    pub duration_s: f64,
    /// Stop publishing after this many ticks, if sooner.
    pub max_ticks: Option<u64>,
    /// Publish tick k only once the estimate of tick k - W has arrived
    /// (`None`: no window, only zenoh's blocking back-pressure). See
    /// [`MAX_RATE_IN_FLIGHT`].
    pub in_flight: Option<u64>,
    pub particles: usize,
    pub method: Method,
    pub likelihood: LikelihoodKind,
    pub seed: u64,
    /// A zenoh JSON5 file for both sides (the daemon gets it as
    /// `--zenoh-config`); endpoints stay the loopback ones of the run.
    pub zenoh_config: Option<PathBuf>,
}

impl LoadConfig {
    /// 4 receivers on a ring, 50 Hz, 10 s, 1e3 particles, `paper`.
    pub fn new(bin_dir: PathBuf) -> Self {
        Self {
            bin_dir,
            receivers: 4,
            layout: Layout::Ring,
            rate_hz: Some(50.0),
            duration_s: 10.0,
            max_ticks: None,
            in_flight: None,
            particles: 1000,
            method: Method::Paper,
            likelihood: LikelihoodKind::Amplitude,
            seed: 1,
            zenoh_config: None,
        }
    }

    fn check(&self) -> Result<(), LoadError> {
        let bad = |m: String| Err(LoadError::Config(m));
        if !(1..=1024).contains(&self.receivers) {
            return bad(format!("receivers must be in 1..=1024, got {}", self.receivers));
        }
        if let Some(r) = self.rate_hz {
            if !(r.is_finite() && r > 0.0 && r <= 100_000.0) {
                return bad(format!("rate must be in (0, 100000] Hz, got {r}"));
            }
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0 && self.duration_s <= 86_400.0) {
            return bad(format!("duration must be in (0, 86400] s, got {}", self.duration_s));
        }
        if self.max_ticks == Some(0) {
            return bad("ticks must be at least 1".into());
        }
        if self.in_flight == Some(0) {
            return bad("in-flight window must be at least 1 tick".into());
        }
        Ok(())
    }
}

/// How a load run failed. The child is stopped in every case.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("{0}")]
    Config(String),
    #[error("cannot find {0}; build every binary first (cargo build --release)")]
    MissingBinary(String),
    #[error("cannot start emloc-filterd: {0}")]
    Spawn(std::io::Error),
    #[error("emloc-filterd exited ({0})")]
    DaemonExited(ExitStatus),
    #[error("emloc-filterd did not come up on {0} within 15 s")]
    NoDaemon(String),
    #[error("interrupted; emloc-filterd stopped")]
    Interrupted,
    #[error("the generated scenario is invalid: {0}")]
    Scenario(#[from] ScenarioError),
    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },
    #[error(transparent)]
    Transport(#[from] TransportError),
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> LoadError {
    let what = what.into();
    move |source| LoadError::Io { what, source }
}

/// p50/p99/max of the estimate latency, ms.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Latency {
    /// Ticks with both a publish time and an estimate.
    pub ticks: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
    /// Ticks slower than 1 ms and than 3 ms.
    pub over_1ms: usize,
    pub over_3ms: usize,
}

impl Latency {
    /// Nearest-rank percentiles of `ms`.
    pub fn of(mut ms: Vec<f64>) -> Self {
        if ms.is_empty() {
            return Self::default();
        }
        ms.sort_by(f64::total_cmp);
        let n = ms.len();
        let rank = |q: f64| ms[((q * n as f64).ceil() as usize).clamp(1, n) - 1];
        Self {
            ticks: n,
            p50_ms: rank(0.50),
            p99_ms: rank(0.99),
            max_ms: ms[n - 1],
            mean_ms: ms.iter().sum::<f64>() / n as f64,
            over_1ms: ms.iter().filter(|&&x| x > 1.0).count(),
            over_3ms: ms.iter().filter(|&&x| x > 3.0).count(),
        }
    }
}

/// The daemon's memory over a run, kB (`/proc/<pid>/status`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Memory {
    /// `VmRSS` with the daemon up and idle, before the first sample.
    pub rss_idle_kb: u64,
    /// `VmRSS` after the first second of load (allocator and queues warm).
    pub rss_start_kb: u64,
    /// `VmRSS` at the end, after the last estimate.
    pub rss_end_kb: u64,
    /// `VmHWM`, the peak RSS, at the end.
    pub hwm_kb: u64,
    /// `rss_end_kb - rss_start_kb` (negative: it shrank).
    pub growth_kb: i64,
    /// Least-squares slope of `rss_series_kb` over the second half of the
    /// run, kB per minute: what is left once start-up growth is over.
    pub late_slope_kb_per_min: f64,
    /// `VmRSS` once a second from the first sample on.
    pub rss_series_kb: Vec<u64>,
}

/// What one load run measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoadReport {
    /// The machine's 1-minute load average when the run started (other
    /// work on the cores shows in the latency tail).
    pub loadavg_1m: f64,
    pub receivers: usize,
    pub layout: Layout,
    /// Ticks per second asked for; `null`: as fast as possible.
    pub rate_hz: Option<f64>,
    /// The in-flight window, ticks (`null`: none).
    pub in_flight: Option<u64>,
    pub particles: usize,
    pub method: Method,
    /// The method the daemon ran (`paper`, `resample_move`, ...).
    pub filter_method: String,
    pub likelihood: String,
    /// Wall time spent publishing, s.
    pub publish_s: f64,
    pub ticks_published: u64,
    pub samples_published: u64,
    /// `samples_published / publish_s`.
    pub published_per_s: f64,
    pub estimates: u64,
    /// Estimates by status (`ok`, `degraded`, ...).
    pub estimate_status: BTreeMap<String, u64>,
    /// Samples the daemon assimilated (`samples_total` of the last estimate).
    pub samples_used: u64,
    /// Published but not used: rejected, dropped, or lost on the way.
    pub samples_not_used: u64,
    /// Samples per second the daemon assimilated while loaded (after the
    /// first 10 % of the run), from the estimates' `samples_total`.
    pub assimilated_per_s: f64,
    /// CPU time the daemon process used from the first sample to the last
    /// estimate (every thread), s.
    pub daemon_cpu_s: f64,
    /// `daemon_cpu_s` per sample used, microseconds: the cost of a sample,
    /// less sensitive than the rates to other work on the machine.
    pub daemon_cpu_us_per_sample: f64,
    pub latency: Latency,
    pub memory: Memory,
    /// Health messages received on `emloc/v1/<scenario>/health`.
    pub health_messages: u64,
    /// `counters.rejected_total` of the last health message, if any.
    pub samples_rejected: Option<u64>,
    /// `counters.dropped` of the last health message (valid, not used).
    pub samples_dropped: Option<u64>,
    /// `status` and `counters` of the last health message (JSON), taken
    /// after the last estimate.
    pub health: Option<serde_json::Value>,
}

/// The scenario a load run gives the daemon: the paper's emitter, noise and
/// prior; `cfg.receivers` receivers placed by `cfg.layout`; tick `1/rate`.
///
/// # Errors
/// [`ScenarioError`] if the result does not validate (it always should).
pub fn scenario(cfg: &LoadConfig) -> Result<Scenario, ScenarioError> {
    let mut s = Scenario::paper();
    s.name = SCENARIO_NAME.into();
    s.dt_s = cfg.rate_hz.map_or(MAX_RATE_DT_S, |r| 1.0 / r);
    s.seed = cfg.seed;
    let planned = cfg
        .max_ticks
        .unwrap_or_else(|| (cfg.duration_s / s.dt_s).ceil() as u64)
        .clamp(1, u64::from(u32::MAX));
    s.steps = planned as u32;
    let e = s.emitter.position_m;
    let template = s.receivers[0].clone();
    let n = cfg.receivers;
    s.receivers = (0..n)
        .map(|i| {
            let speed = 50.0 + 30.0 * (i % 4) as f64 / 3.0;
            let (pos, heading) = match cfg.layout {
                Layout::Ring => {
                    let a = std::f64::consts::TAU * i as f64 / n as f64;
                    let r = 60_000.0;
                    (
                        [e[0] + r * a.cos(), e[1] + r * a.sin()],
                        a + std::f64::consts::FRAC_PI_2,
                    )
                }
                Layout::Grid => {
                    let side = (n as f64).sqrt().ceil() as usize;
                    let (row, col) = (i / side, i % side);
                    let off = |j: usize| (j as f64 - (side as f64 - 1.0) / 2.0) * 30_000.0;
                    ([e[0] + off(col), e[1] + off(row)], 0.7 * i as f64)
                }
            };
            ReceiverSpec {
                id: format!("rx{i:03}"),
                position_m: [pos[0], pos[1], 12_000.0],
                velocity_mps: [speed * heading.cos(), speed * heading.sin(), 0.0],
                ..template.clone()
            }
        })
        .collect();
    s.filter.particles = cfg.particles;
    s.filter.likelihood = cfg.likelihood;
    s.filter.resampling = ResamplingKind::Systematic;
    s.filter.method = match cfg.method {
        Method::Paper => Some(MethodKind::Paper),
        Method::Default => None,
    };
    s.filter.motion = None;
    Scenario::from_toml_str(&s.to_toml_string(), "the load test's scenario")
}

/// A scenario file in the temp directory, removed on drop.
struct TempFile(PathBuf);

impl TempFile {
    fn write(text: &str) -> Result<Self, LoadError> {
        static COUNT: AtomicU64 = AtomicU64::new(0);
        let n = COUNT.fetch_add(1, Ordering::Relaxed);
        let path = std::env::temp_dir().join(format!("emloc-loadtest-{}-{n}.toml", std::process::id()));
        std::fs::write(&path, text).map_err(io(format!("writing {}", path.display())))?;
        Ok(Self(path))
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// The daemon child process.
struct Daemon {
    child: Child,
    pid: u32,
}

impl Daemon {
    fn spawn(bin: &Path, scenario_file: &Path, endpoint: &str, cfg: &LoadConfig) -> Result<Self, LoadError> {
        let mut cmd = Command::new(bin);
        cmd.arg("--config")
            .arg(scenario_file)
            .args(["--listen", endpoint, "--seed", &cfg.seed.to_string()]);
        if let Some(z) = &cfg.zenoh_config {
            cmd.arg("--zenoh-config").arg(z);
        }
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .kill_on_drop(true);
        if std::env::var_os("RUST_LOG").is_none() {
            cmd.env("RUST_LOG", format!("warn,{}", crate::tools::cli::QUIET_ZENOH));
        }
        let child = cmd.spawn().map_err(LoadError::Spawn)?;
        let pid = child
            .id()
            .ok_or_else(|| LoadError::Spawn(std::io::Error::other("no pid")))?;
        Ok(Self { child, pid })
    }

    /// An error if the child has exited.
    fn check_alive(&mut self) -> Result<(), LoadError> {
        match self.child.try_wait() {
            Ok(Some(status)) => Err(LoadError::DaemonExited(status)),
            _ => Ok(()),
        }
    }

    /// `VmRSS` and `VmHWM`, kB.
    fn memory_kb(&self) -> (u64, u64) {
        proc_status_kb(self.pid)
    }

    /// SIGTERM, then SIGKILL if it has not exited 5 s later.
    async fn stop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            if let Ok(pid) = libc::pid_t::try_from(self.pid) {
                // SAFETY: kill(2) takes plain integers; the pid is our own
                // child's, not yet reaped (try_wait says it is running).
                unsafe {
                    libc::kill(pid, libc::SIGTERM);
                }
            }
        }
        if tokio::time::timeout(Duration::from_secs(5), self.child.wait())
            .await
            .is_err()
        {
            tracing::warn!(pid = self.pid, "emloc-filterd still running 5 s after SIGTERM; killing");
            let _ = self.child.kill().await;
        }
    }
}

fn free_port() -> Result<u16, LoadError> {
    crate::service::transport::free_loopback_port().map_err(io("reserving a loopback port"))
}

/// `bin_dir/emloc-filterd`, if it is there.
///
/// # Errors
/// [`LoadError::MissingBinary`].
pub fn daemon_binary(bin_dir: &Path) -> Result<PathBuf, LoadError> {
    let p = bin_dir.join("emloc-filterd");
    if p.is_file() {
        Ok(p)
    } else {
        Err(LoadError::MissingBinary(p.display().to_string()))
    }
}

/// One estimate as it arrived.
#[derive(Debug, Clone)]
struct Arrival {
    seq: u64,
    at: Instant,
    samples_total: u64,
    status: String,
}

#[derive(Debug, Default)]
struct Collected {
    arrivals: Vec<Arrival>,
    undecodable: u64,
    health_messages: u64,
    health: Option<serde_json::Value>,
}

/// What the collector reports as it goes: the highest tick with an
/// estimate, and `counters.received` of the last health message.
#[derive(Debug, Clone, Copy, Default)]
struct Seen {
    tick: u64,
    health_received: Option<u64>,
    /// `counters.used + counters.rejected_total` of that message: the
    /// samples it has decided on.
    health_decided: Option<u64>,
    /// `counters.used` of that message.
    health_used: Option<u64>,
}

/// Receive estimates and health messages until `stop`, reporting progress
/// on `seen`.
async fn collect(
    estimates: Subscriber,
    health: Subscriber,
    seen: tokio::sync::watch::Sender<Seen>,
    stop: CancellationToken,
) -> Collected {
    let mut c = Collected::default();
    loop {
        tokio::select! {
            biased;
            r = estimates.recv() => {
                let at = Instant::now();
                let Some(r) = r else { break };
                match r.decode::<EstimateMsg>() {
                    Ok(e) => {
                        seen.send_if_modified(|s| {
                            let higher = e.seq > s.tick;
                            s.tick = s.tick.max(e.seq);
                            higher
                        });
                        c.arrivals.push(Arrival {
                            seq: e.seq,
                            at,
                            samples_total: e.samples_total,
                            status: e.status.to_string(),
                        });
                    }
                    Err(_) => c.undecodable += 1,
                }
            }
            r = health.recv() => {
                let Some(r) = r else { break };
                c.health_messages += 1;
                if matches!(r.format(), Ok(Format::Json)) {
                    if let Ok(h) = serde_json::from_slice::<serde_json::Value>(&r.payload) {
                        let count = |p: &str| h.pointer(p).and_then(serde_json::Value::as_u64);
                        let (received, used) = (count("/counters/received"), count("/counters/used"));
                        let decided = used.zip(count("/counters/rejected_total")).map(|(u, r)| u + r);
                        seen.send_modify(|s| {
                            s.health_received = received;
                            s.health_decided = decided;
                            s.health_used = used;
                        });
                        c.health = Some(h);
                    }
                }
            }
            _ = stop.cancelled() => break,
        }
    }
    c
}

/// Run one load test; see the module docs. `progress` gets a line every
/// few seconds.
///
/// # Errors
/// [`LoadError`]; the daemon is stopped in every case.
pub async fn run(
    cfg: &LoadConfig,
    token: &CancellationToken,
    progress: &dyn Fn(&str),
) -> Result<LoadReport, LoadError> {
    cfg.check()?;
    let bin = daemon_binary(&cfg.bin_dir)?;
    let s = scenario(cfg)?;
    let file = TempFile::write(&s.to_toml_string())?;
    let endpoint = transport::loopback_endpoint(free_port()?);
    let mut daemon = Daemon::spawn(&bin, &file.0, &endpoint, cfg)?;
    let result = async {
        let opts = ZenohOptions {
            config_file: cfg.zenoh_config.clone(),
            ..ZenohOptions::loopback(&endpoint)
        };
        let session = transport::open(&opts, Role::Connector).await?;
        let r = drive(cfg, &s, &session, &endpoint, &mut daemon, token, progress).await;
        transport::close(session).await;
        r
    }
    .await;
    daemon.stop().await;
    result
}

/// The publishing loop and the bookkeeping around it.
async fn drive(
    cfg: &LoadConfig,
    s: &Scenario,
    session: &Session,
    endpoint: &str,
    daemon: &mut Daemon,
    token: &CancellationToken,
    progress: &dyn Fn(&str),
) -> Result<LoadReport, LoadError> {
    let (est_sub, health_sub, pubs) = connect(s, session, endpoint, daemon, token).await?;
    let (seen_tx, mut seen_rx) = tokio::sync::watch::channel(Seen::default());
    let stop = CancellationToken::new();
    let collector = tokio::spawn(collect(est_sub, health_sub, seen_tx, stop.clone()));
    let sims: Vec<SimulatedReceiver> = (0..s.receivers.len())
        .map(|i| SimulatedReceiver::new(s, i, cfg.seed))
        .collect();

    let (rss_idle_kb, _) = daemon.memory_kb();
    let cpu_idle_s = proc_cpu_s(daemon.pid);
    let loadavg_1m = loadavg_1m();
    let start = Instant::now();
    let mut run = Publishing {
        pubs,
        sims,
        start,
        k: 0,
        sent: Vec::new(),
        series: Vec::new(),
    };
    let outcome = run.ticks(cfg, s, daemon, &mut seen_rx, token, progress).await;
    let publish_end = Instant::now();
    let publish_s = (publish_end - start).as_secs_f64();
    if let Err(e) = outcome {
        stop.cancel();
        let _ = collector.await;
        return Err(e);
    }
    let k = run.k;
    // wait for the last tick's estimate (it closes at once when complete,
    // else on the daemon's tick timeout) while estimates keep coming
    let wait = Duration::from_secs_f64(s.daemon.tick_timeout_s + 5.0);
    let drained = wait_for_tick(&mut seen_rx, k, wait, token).await;
    if !drained && !token.is_cancelled() {
        tracing::warn!(tick = k, "no estimate of the last tick; counting what arrived");
    }
    let (rss_end_kb, hwm_kb) = daemon.memory_kb();
    let daemon_cpu_s = proc_cpu_s(daemon.pid) - cpu_idle_s;
    // a daemon that publishes its health: wait (briefly) for a message that
    // counts every sample published as received and decided on (used or
    // refused), so that samples used after the last tick's estimate (late
    // ones) count too
    let published = k * run.pubs.len() as u64;
    if seen_rx.borrow().health_received.is_some() {
        let _ = tokio::time::timeout(
            HEALTH_WAIT,
            seen_rx.wait_for(|s| {
                s.health_received.is_some_and(|r| r >= published) && s.health_decided.is_some_and(|d| d >= published)
            }),
        )
        .await;
    }
    let health_used = seen_rx.borrow().health_used;
    stop.cancel();
    let c = collector.await.unwrap_or_default();
    if token.is_cancelled() {
        return Err(LoadError::Interrupted);
    }
    let series = run.series;
    Ok(summarise(
        cfg,
        s,
        Summary {
            c,
            sent: run.sent,
            start,
            publish_end,
            publish_s,
            loadavg_1m,
            daemon_cpu_s,
            ticks: k,
            health_used,
            memory: Memory {
                rss_idle_kb,
                rss_start_kb: series.get(1).or(series.first()).copied().unwrap_or(rss_idle_kb),
                rss_end_kb,
                hwm_kb,
                growth_kb: 0,
                late_slope_kb_per_min: 0.0,
                rss_series_kb: series,
            },
        },
    ))
}

/// Subscribe to the scenario's estimates and health, wait for the daemon,
/// and declare one sample publisher per receiver once it subscribes.
async fn connect(
    s: &Scenario,
    session: &Session,
    endpoint: &str,
    daemon: &mut Daemon,
    token: &CancellationToken,
) -> Result<(Subscriber, Subscriber, Vec<Publisher>), LoadError> {
    let topics = Topics::new(&s.name).map_err(TransportError::from)?;
    let est_sub = transport::subscribe(session, topics.estimate()).await?;
    let health_sub = transport::subscribe(session, topics.health()).await?;
    if !transport::wait_for_peer(session, Duration::from_secs(15), token).await {
        if token.is_cancelled() {
            return Err(LoadError::Interrupted);
        }
        daemon.check_alive()?;
        return Err(LoadError::NoDaemon(endpoint.to_string()));
    }
    let mut pubs: Vec<Publisher> = Vec::with_capacity(s.receivers.len());
    for r in &s.receivers {
        let key = topics.sample(&r.id).map_err(TransportError::from)?;
        pubs.push(transport::publisher(session, key, Format::Bincode).await?);
    }
    for p in &pubs {
        if !p.wait_for_subscribers(Duration::from_secs(10), token).await? {
            if token.is_cancelled() {
                return Err(LoadError::Interrupted);
            }
            daemon.check_alive()?;
            return Err(LoadError::NoDaemon(endpoint.to_string()));
        }
    }
    // let the daemon learn of our estimate subscriber
    tokio::time::sleep(Duration::from_millis(200)).await;
    Ok((est_sub, health_sub, pubs))
}

/// The publishing loop's state: the receivers' publishers and simulators,
/// the ticks published, when each tick's last sample went out, the
/// daemon's memory once a second.
struct Publishing {
    pubs: Vec<Publisher>,
    sims: Vec<SimulatedReceiver>,
    start: Instant,
    k: u64,
    sent: Vec<Instant>,
    series: Vec<u64>,
}

impl Publishing {
    /// Publish tick after tick (paced by --rate, at most --in-flight ahead
    /// of the estimates) until --duration-s or --ticks; probe the daemon
    /// once a second and print a progress line every 5 s.
    async fn ticks(
        &mut self,
        cfg: &LoadConfig,
        s: &Scenario,
        daemon: &mut Daemon,
        seen_rx: &mut tokio::sync::watch::Receiver<Seen>,
        token: &CancellationToken,
        progress: &dyn Fn(&str),
    ) -> Result<(), LoadError> {
        let duration = Duration::from_secs_f64(cfg.duration_s);
        let max_ticks = cfg.max_ticks.unwrap_or(u64::MAX).min(u64::from(u32::MAX));
        let period = cfg.rate_hz.map(|r| Duration::from_secs_f64(1.0 / r));
        let start = self.start;
        let tstart = tokio::time::Instant::from_std(start);
        let mut next_probe = start;
        let mut next_line = start + Duration::from_secs(5);
        while self.k < max_ticks && start.elapsed() < duration {
            self.k += 1;
            let k = self.k;
            if let Some(p) = period {
                let due = tstart + p.mul_f64((k - 1) as f64);
                tokio::select! {
                    biased;
                    _ = token.cancelled() => return Err(LoadError::Interrupted),
                    _ = tokio::time::sleep_until(due) => {}
                }
            } else if token.is_cancelled() {
                return Err(LoadError::Interrupted);
            }
            if let Some(w) = cfg.in_flight.filter(|&w| k > w) {
                // a lost estimate must not stall the run: give up waiting
                // after the daemon's tick timeout and a margin
                let wait = Duration::from_secs_f64(s.daemon.tick_timeout_s + 5.0);
                tokio::select! {
                    biased;
                    _ = token.cancelled() => return Err(LoadError::Interrupted),
                    _ = tokio::time::timeout(wait, seen_rx.wait_for(|s| s.tick >= k - w)) => {}
                }
            }
            let last = self.pubs.len() - 1;
            for (i, (p, sim)) in self.pubs.iter().zip(&mut self.sims).enumerate() {
                let msg = SampleMsg::from_observation(&s.name, &sim.sample(k as u32));
                if i == last {
                    self.sent.push(Instant::now());
                }
                p.put(&msg).await?;
            }
            let now = Instant::now();
            if now >= next_probe {
                next_probe += Duration::from_secs(1);
                daemon.check_alive()?;
                self.series.push(daemon.memory_kb().0);
                if now >= next_line {
                    next_line += Duration::from_secs(5);
                    progress(&format!(
                        "loadtest: {:.0} s, {k} ticks, {} samples published, last estimate tick {}, daemon RSS {:.1} MB",
                        start.elapsed().as_secs_f64(),
                        k * self.pubs.len() as u64,
                        seen_rx.borrow().tick,
                        *self.series.last().unwrap_or(&0) as f64 / 1024.0
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Wait until the estimates reach tick `k`, as long as each next one comes
/// within `wait`; whether they did.
async fn wait_for_tick(
    seen_rx: &mut tokio::sync::watch::Receiver<Seen>,
    k: u64,
    wait: Duration,
    token: &CancellationToken,
) -> bool {
    let mut last = seen_rx.borrow_and_update().tick;
    while last < k {
        let advanced = tokio::select! {
            r = tokio::time::timeout(wait, seen_rx.wait_for(|s| s.tick > last)) => r.ok().and_then(Result::ok).map(|s| s.tick),
            _ = token.cancelled() => None,
        };
        match advanced {
            Some(t) => last = t,
            None => break,
        }
    }
    last >= k
}

struct Summary {
    c: Collected,
    sent: Vec<Instant>,
    start: Instant,
    publish_end: Instant,
    publish_s: f64,
    loadavg_1m: f64,
    daemon_cpu_s: f64,
    ticks: u64,
    /// `counters.used` of the last health message waited for.
    health_used: Option<u64>,
    memory: Memory,
}

/// Least-squares slope of samples taken once a second, per minute (0 for
/// fewer than 3).
fn slope_per_min(v: &[u64]) -> f64 {
    let n = v.len();
    if n < 3 {
        return 0.0;
    }
    let mx = (n - 1) as f64 / 2.0;
    let my = v.iter().map(|&y| y as f64).sum::<f64>() / n as f64;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, &y) in v.iter().enumerate() {
        let dx = i as f64 - mx;
        sxy += dx * (y as f64 - my);
        sxx += dx * dx;
    }
    60.0 * sxy / sxx
}

fn health_count(h: &Option<serde_json::Value>, pointer: &str) -> Option<u64> {
    h.as_ref()?.pointer(pointer)?.as_u64()
}

fn summarise(cfg: &LoadConfig, s: &Scenario, m: Summary) -> LoadReport {
    let Summary {
        c,
        sent,
        start,
        publish_end,
        publish_s,
        loadavg_1m,
        daemon_cpu_s,
        ticks,
        health_used,
        mut memory,
    } = m;
    memory.growth_kb = memory.rss_end_kb as i64 - memory.rss_start_kb as i64;
    let series = &memory.rss_series_kb;
    memory.late_slope_kb_per_min = slope_per_min(&series[series.len() / 2..]);
    let samples_published = ticks * s.receivers.len() as u64;
    let latencies: Vec<f64> = c
        .arrivals
        .iter()
        .filter_map(|a| {
            let t = *sent.get(usize::try_from(a.seq).ok()?.checked_sub(1)?)?;
            Some(a.at.saturating_duration_since(t).as_secs_f64() * 1e3)
        })
        .collect();
    let mut estimate_status = BTreeMap::new();
    for a in &c.arrivals {
        *estimate_status.entry(a.status.clone()).or_insert(0) += 1;
    }
    // the last estimate's count, or the daemon's own once it has decided on
    // every sample (late samples after the last estimate are used too)
    let samples_used = c
        .arrivals
        .iter()
        .map(|a| a.samples_total)
        .max()
        .unwrap_or(0)
        .max(health_used.unwrap_or(0));
    // the assimilation rate while loaded: skip the first 10 % of the run
    let from = start + (publish_end - start).mul_f64(0.1);
    let loaded: Vec<&Arrival> = c
        .arrivals
        .iter()
        .filter(|a| a.at >= from && a.at <= publish_end)
        .collect();
    let assimilated_per_s = match (loaded.first(), loaded.last()) {
        (Some(a), Some(b)) if b.at > a.at => {
            (b.samples_total - a.samples_total.min(b.samples_total)) as f64 / (b.at - a.at).as_secs_f64()
        }
        _ => 0.0,
    };
    LoadReport {
        loadavg_1m,
        receivers: s.receivers.len(),
        layout: cfg.layout,
        rate_hz: cfg.rate_hz,
        in_flight: cfg.in_flight,
        particles: s.filter.particles,
        method: cfg.method,
        filter_method: crate::eval::twin::serde_name(&s.method()),
        likelihood: crate::eval::twin::serde_name(&s.likelihood_used()),
        publish_s,
        ticks_published: ticks,
        samples_published,
        published_per_s: samples_published as f64 / publish_s.max(1e-9),
        estimates: c.arrivals.len() as u64,
        estimate_status,
        samples_used,
        samples_not_used: samples_published.saturating_sub(samples_used),
        assimilated_per_s,
        daemon_cpu_s,
        daemon_cpu_us_per_sample: daemon_cpu_s * 1e6 / samples_used.max(1) as f64,
        latency: Latency::of(latencies),
        memory,
        health_messages: c.health_messages,
        samples_rejected: health_count(&c.health, "/counters/rejected_total"),
        samples_dropped: health_count(&c.health, "/counters/dropped"),
        health: c.health.map(|h| {
            serde_json::json!({
                "status": h.get("status"),
                "counters": h.get("counters"),
            })
        }),
    }
}

/// What `emloc loadtest` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Mode {
    /// One load run with the flags given (the soak: `--receivers 32 --rate
    /// 50 --duration-s 30`; latency: `--particles 10000 --rate 200 --ticks 1000`).
    #[default]
    Run,
    /// As fast as the daemon takes the samples (`--rate` ignored), at most
    /// `--in-flight` ticks (default 256) ahead of the last estimate.
    MaxRate,
    /// Peak RSS at 1e3 and at `--particles` (default 1e6) particles: bytes per particle.
    Memory,
    /// The set `emloc bench` reports: latency at 1e3/1e4, sustained rate,
    /// memory at 1e6 (`--quick`: `paper` only, shorter).
    Suite,
}

/// The flags of `emloc loadtest`.
#[derive(Debug, Clone, clap::Args)]
pub struct LoadtestArgs {
    #[arg(long, value_enum, default_value_t = Mode::Run)]
    pub mode: Mode,
    /// The mesh test: 3 `emloc router`s in a mesh, 2 daemons
    /// (each half of the scenarios, each with a standby sharing its
    /// checkpoints), `--scenarios` x `--receivers` at `--rate` from this
    /// process; router 0 and primary A are SIGKILLed mid-run. Defaults
    /// here: 32 scenarios x 6 receivers at 10 Hz for 600 s, 1000 particles,
    /// the default method. Reports samples lost, latency p50/p99 inside
    /// and outside the kill windows, takeover time, CPU and RSS per process.
    #[arg(long, conflicts_with_all = ["mode", "ticks", "in_flight", "layout", "complex", "zenoh_config", "quick"])]
    pub mesh: bool,
    /// Receivers publishing (generated around the paper's emitter; per
    /// scenario with --mesh) [default: 4; 6 with --mesh].
    #[arg(long)]
    pub receivers: Option<usize>,
    #[arg(long, value_enum, default_value_t = Layout::Ring)]
    pub layout: Layout,
    /// Samples per second per receiver (= ticks per second) [default: 50; 10 with --mesh].
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// Publish for this long, s [default: 10; 600 with --mesh].
    #[arg(long, value_name = "S")]
    pub duration_s: Option<f64>,
    /// Stop after this many ticks, if sooner than --duration-s.
    #[arg(long, value_name = "N")]
    pub ticks: Option<u64>,
    /// Publish a tick only when the estimate of the tick N before it is in
    /// (default: none; 256 in max-rate mode, 0 there for none).
    #[arg(long, value_name = "N")]
    pub in_flight: Option<u64>,
    /// Particles of the daemon's filter (memory mode: the large count, default 1e6).
    #[arg(long)]
    pub particles: Option<usize>,
    /// The daemon's method [default: paper; default with --mesh].
    #[arg(long, value_enum)]
    pub method: Option<Method>,
    /// Use the complex likelihood (Eq. 8 as written) instead of the amplitude one.
    #[arg(long)]
    pub complex: bool,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// zenoh JSON5 file for both the daemon and the load session (endpoints
    /// are the run's loopback ones).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Suite mode: the shorter set.
    #[arg(long)]
    pub quick: bool,
    /// --mesh: scenarios, split over the two daemons.
    #[arg(long, value_name = "N", default_value_t = 32, requires = "mesh")]
    pub scenarios: usize,
    /// --mesh: SIGKILL router 0 this many seconds in [default: a third of --duration-s].
    #[arg(long, value_name = "S", requires = "mesh")]
    pub kill_router_at_s: Option<f64>,
    /// --mesh: SIGKILL primary A this many seconds in [default: two thirds of --duration-s].
    #[arg(long, value_name = "S", requires = "mesh")]
    pub kill_primary_at_s: Option<f64>,
    /// --mesh: kill nothing.
    #[arg(long, requires = "mesh", conflicts_with_all = ["kill_router_at_s", "kill_primary_at_s"])]
    pub no_kills: bool,
    /// --mesh: no standbys (a killed primary's scenarios stop).
    #[arg(long, requires = "mesh")]
    pub no_standbys: bool,
    /// --mesh: a kill window lasts this long after the kill, s.
    #[arg(long, value_name = "S", default_value_t = 10.0, requires = "mesh")]
    pub window_s: f64,
    /// --mesh: keep the work directory (scenarios, checkpoints, every process's log).
    #[arg(long, requires = "mesh")]
    pub keep: bool,
    /// Print one JSON object on stdout instead of a summary.
    #[arg(long)]
    pub json: bool,
}

/// `emloc loadtest` without `--mesh` ([`crate::tools::mesh::dispatch`] is
/// the whole command): run what `a` asks with the daemon binary in
/// `bin_dir`; returns the report as JSON and as text lines.
///
/// # Errors
/// [`LoadError`].
pub async fn command(
    a: &LoadtestArgs,
    bin_dir: &Path,
    token: &CancellationToken,
    progress: &dyn Fn(&str),
) -> Result<(serde_json::Value, String), LoadError> {
    let method = a.method.unwrap_or_default();
    let mut cfg = LoadConfig {
        receivers: a.receivers.unwrap_or(4),
        layout: a.layout,
        rate_hz: Some(a.rate.unwrap_or(50.0)),
        duration_s: a.duration_s.unwrap_or(10.0),
        max_ticks: a.ticks,
        particles: a.particles.unwrap_or(1000),
        method,
        likelihood: if a.complex {
            LikelihoodKind::Complex
        } else {
            LikelihoodKind::Amplitude
        },
        seed: a.seed,
        zenoh_config: a.zenoh_config.clone(),
        ..LoadConfig::new(bin_dir.to_path_buf())
    };
    match a.mode {
        Mode::Run | Mode::MaxRate => {
            if a.mode == Mode::MaxRate {
                cfg.rate_hz = None;
                cfg.in_flight = match a.in_flight {
                    None => Some(MAX_RATE_IN_FLIGHT),
                    Some(0) => None,
                    w => w,
                };
            } else {
                cfg.in_flight = a.in_flight;
            }
            let r = run(&cfg, token, progress).await?;
            Ok((json(&r), text(&r)))
        }
        Mode::Memory => {
            let suite = Suite {
                methods: vec![method],
                memory_particles: [1_000, a.particles.unwrap_or(1_000_000)],
                ..Suite::full()
            };
            if suite.memory_particles[1] <= suite.memory_particles[0] {
                return Err(LoadError::Config("--particles must exceed 1000 in memory mode".into()));
            }
            let row = memory_row(&cfg, method, &suite, token, progress).await?;
            let line = format!(
                "{}: peak RSS {} kB at {} particles, {} kB at {}: {:.1} bytes/particle ({:.1} gross)",
                row.filter_method,
                row.hwm_kb[0],
                row.particles[0],
                row.hwm_kb[1],
                row.particles[1],
                row.bytes_per_particle,
                row.bytes_per_particle_gross
            );
            Ok((json(&row), line))
        }
        Mode::Suite => {
            let suite = if a.quick { Suite::quick() } else { Suite::full() };
            let r = run_suite_async(bin_dir, &suite, token, progress).await?;
            let t = serde_json::to_string_pretty(&r).unwrap_or_default();
            Ok((json(&r), t))
        }
    }
}

fn json<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).unwrap_or_default()
}

/// A load report as a few lines of text.
pub fn text(r: &LoadReport) -> String {
    let rate = r
        .rate_hz
        .map_or("as fast as possible".to_string(), |h| format!("{h} Hz"));
    let m = &r.memory;
    format!(
        "loadtest: {} receivers ({:?}) at {rate}, {} particles, {} ({}), {:.1} s, load average {:.2}\n\
         samples: {} published ({:.0}/s), {} used, {} not used; {:.0}/s assimilated while loaded; daemon CPU {:.1} us/sample\n\
         estimates: {} {:?}\n\
         latency (last sample of a tick -> its estimate): p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms over {} ticks\n\
         daemon RSS: idle {:.1} MB, start {:.1} MB, end {:.1} MB (growth {:+.1} MB; second half {:+.0} kB/min), peak {:.1} MB\n\
         health: {} messages; rejected {}, dropped {}",
        r.receivers,
        r.layout,
        r.particles,
        r.filter_method,
        r.likelihood,
        r.publish_s,
        r.loadavg_1m,
        r.samples_published,
        r.published_per_s,
        r.samples_used,
        r.samples_not_used,
        r.assimilated_per_s,
        r.daemon_cpu_us_per_sample,
        r.estimates,
        r.estimate_status,
        r.latency.p50_ms,
        r.latency.p99_ms,
        r.latency.max_ms,
        r.latency.ticks,
        m.rss_idle_kb as f64 / 1024.0,
        m.rss_start_kb as f64 / 1024.0,
        m.rss_end_kb as f64 / 1024.0,
        m.growth_kb as f64 / 1024.0,
        m.late_slope_kb_per_min,
        m.hwm_kb as f64 / 1024.0,
        r.health_messages,
        r.samples_rejected.map_or("-".into(), |n| n.to_string()),
        r.samples_dropped.map_or("-".into(), |n| n.to_string()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_scenarios_validate_and_place_every_receiver() {
        for layout in [Layout::Ring, Layout::Grid] {
            let cfg = LoadConfig {
                receivers: 32,
                layout,
                ..LoadConfig::new(PathBuf::new())
            };
            let s = scenario(&cfg).unwrap();
            assert_eq!(s.receivers.len(), 32);
            assert_eq!(s.name, SCENARIO_NAME);
            assert!((s.dt_s - 0.02).abs() < 1e-12);
            let e = s.emitter.position_m;
            for r in &s.receivers {
                let d = (r.position_m[0] - e[0]).hypot(r.position_m[1] - e[1]);
                assert!(d > 1_000.0 && d < 150_000.0, "{layout:?} {}: {d}", r.id);
                let v = r.velocity_mps[0].hypot(r.velocity_mps[1]);
                assert!((49.9..=80.1).contains(&v), "{v}");
            }
        }
        let paper = scenario(&LoadConfig::new(PathBuf::new())).unwrap();
        assert_eq!(paper.method(), MethodKind::Paper);
        let default = scenario(&LoadConfig {
            method: Method::Default,
            ..LoadConfig::new(PathBuf::new())
        })
        .unwrap();
        assert_eq!(default.method(), MethodKind::ResampleMove);
    }

    #[test]
    fn percentiles_are_nearest_rank() {
        let l = Latency::of((1..=1000).map(f64::from).collect());
        assert_eq!((l.ticks, l.p50_ms, l.p99_ms, l.max_ms), (1000, 500.0, 990.0, 1000.0));
        assert_eq!(Latency::of(vec![]).ticks, 0);
        assert_eq!(Latency::of(vec![2.0]).p99_ms, 2.0);
    }

    #[test]
    fn slope_is_per_minute_of_one_second_samples() {
        let v: Vec<u64> = (0..10).map(|i| 1000 + 2 * i).collect();
        assert!((slope_per_min(&v) - 120.0).abs() < 1e-9);
        assert_eq!(slope_per_min(&[5, 6]), 0.0);
        assert_eq!(slope_per_min(&[7, 7, 7, 7]), 0.0);
    }

    #[test]
    fn bad_configs_are_refused() {
        let base = LoadConfig::new(PathBuf::new());
        for cfg in [
            LoadConfig {
                receivers: 0,
                ..base.clone()
            },
            LoadConfig {
                rate_hz: Some(f64::NAN),
                ..base.clone()
            },
            LoadConfig {
                duration_s: 0.0,
                ..base.clone()
            },
            LoadConfig {
                max_ticks: Some(0),
                ..base.clone()
            },
        ] {
            assert!(matches!(cfg.check(), Err(LoadError::Config(_))));
        }
    }
}
