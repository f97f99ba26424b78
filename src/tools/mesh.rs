//! `emloc loadtest --mesh`: the service spread over a mesh of zenoh
//! routers, under load, with a router and a primary daemon killed mid-run
//! (issue 13, item 6). Everything runs on loopback, sized for a 2-core
//! machine.
//!
//! ```text
//!   R0 ---- R1 ---- R2        three `emloc router` processes, fully meshed
//!    \______________/
//!  primary A  [R0, R1]        shard A: scenarios 0, 2, 4, ... (one emloc-filterd)
//!  standby A  [R1, R2]        same scenarios, same checkpoint directory, --standby
//!  primary B  [R1, R2]        shard B: scenarios 1, 3, 5, ...
//!  standby B  [R2, R0]
//!  this process: publisher sessions i = 0, 1, 2 on [R_i, R_i+1]; the
//!  subscriber on [R2, R1]
//! ```
//!
//! Every process is a zenoh client of two routers (it talks through the
//! first that answers and moves to the other when it dies), so a router's
//! death costs its clients a reconnect, not the run.
//!
//! One run ([`run`]):
//! 1. writes `scenarios` scenarios (`mesh00`, `mesh01`, ...: the load
//!    test's generated geometry with `receivers` receivers each, one seed
//!    each) into two shard directories, and starts the routers, the two
//!    primaries and (after every scenario has published its health) the two
//!    standbys, each daemon with `--config <shard dir> --checkpoint-dir <dir>`;
//! 2. publishes every receiver's samples from this process at `rate_hz`
//!    (receiver j of scenario s on publisher session `(s * receivers + j) % 3`)
//!    for `duration_s`, and subscribes to every estimate and health;
//! 3. SIGKILLs router R0 at `kill_router_at_s` and primary A at
//!    `kill_primary_at_s`;
//! 4. reports, outside and inside the kill windows (`[kill - 1 s, kill +
//!    window_s]` by the time a tick was published): samples published,
//!    samples the estimates say were used, estimates missing, latency from
//!    the put of a tick's last sample to its estimate (p50 / p99 / max); the
//!    standby's takeover time (the longest silence of a shard-A scenario
//!    around the kill) and the checkpoint tick it resumed from; per process,
//!    CPU time and RSS (`/proc`).
//!
//! The logs of every child go to `<work dir>/logs/<name>.log`; the work
//! directory is printed and removed at the end unless `keep` is set or the
//! run failed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::process::{Child, Command};
use tokio_util::sync::CancellationToken;

use super::loadtest::{self, Latency, LoadConfig, LoadError, LoadtestArgs, Method};
use super::procfs;
use crate::model::scenario::Scenario;
use crate::model::simulate::SimulatedReceiver;
use crate::service::keys::{self, Topics};
use crate::service::transport::{self, Mode, Publisher, Role, Session, Subscriber, TransportError, ZenohOptions};
use crate::service::wire::{EstimateMsg, Format, SampleMsg};

/// Routers in the mesh.
pub const ROUTERS: usize = 3;

/// How long before a kill a tick counts as inside its window: its samples
/// or its estimate may have been in flight through what was killed.
const WINDOW_BEFORE_S: f64 = 1.0;

/// Missing estimates listed by name in a [`Part`].
const MISSING_EXAMPLES: usize = 40;

/// What one mesh run does.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MeshConfig {
    /// The directory holding `emloc` and `emloc-filterd`.
    pub bin_dir: PathBuf,
    pub scenarios: usize,
    /// Receivers per scenario.
    pub receivers: usize,
    /// Samples per second per receiver (= ticks per second).
    pub rate_hz: f64,
    pub duration_s: f64,
    pub particles: usize,
    pub method: Method,
    /// Run standbys beside the primaries.
    pub standbys: bool,
    /// SIGKILL router R0 this long after the first tick (none: no kill).
    pub kill_router_at_s: Option<f64>,
    /// SIGKILL primary A this long after the first tick (none: no kill).
    pub kill_primary_at_s: Option<f64>,
    /// A kill window lasts this long after the kill, s.
    pub window_s: f64,
    /// `daemon.checkpoint_every_s` of the scenarios (how much a takeover
    /// from the checkpoint rolls back).
    pub checkpoint_every_s: f64,
    pub seed: u64,
    /// Keep the work directory (scenarios, checkpoints, logs); a failed run
    /// keeps it anyway.
    pub keep: bool,
}

impl MeshConfig {
    /// The issue's figures: 32 scenarios x 6 receivers at 10 Hz (1 920
    /// samples/s) for 10 minutes, router killed at 1/3, primary at 2/3.
    pub fn new(bin_dir: PathBuf) -> Self {
        Self {
            bin_dir,
            scenarios: 32,
            receivers: 6,
            rate_hz: 10.0,
            duration_s: 600.0,
            particles: 1000,
            method: Method::Default,
            standbys: true,
            kill_router_at_s: Some(200.0),
            kill_primary_at_s: Some(400.0),
            window_s: 10.0,
            checkpoint_every_s: 2.0,
            seed: 1,
            keep: false,
        }
    }

    fn check(&self) -> Result<(), LoadError> {
        let bad = |m: &str| Err(LoadError::Config(m.into()));
        if self.scenarios < 2 {
            return bad("--scenarios: at least 2 (one per shard)");
        }
        if self.scenarios > 100 {
            return bad("--scenarios: at most 100");
        }
        if !(1..=64).contains(&self.receivers) {
            return bad("--receivers: 1 to 64 per scenario in mesh mode");
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= 100.0) {
            return bad("--rate: above 0 and at most 100 Hz in mesh mode");
        }
        if !(self.duration_s.is_finite() && self.duration_s >= 5.0) {
            return bad("--duration-s: at least 5 s in mesh mode");
        }
        for (flag, at) in [
            ("--kill-router-at-s", self.kill_router_at_s),
            ("--kill-primary-at-s", self.kill_primary_at_s),
        ] {
            if let Some(t) = at {
                if !(t.is_finite() && t > 0.0 && t < self.duration_s) {
                    return Err(LoadError::Config(format!("{flag}: within the run (0 to --duration-s)")));
                }
            }
        }
        if !(self.window_s.is_finite() && self.window_s > 0.0) {
            return bad("--window-s: above 0");
        }
        Ok(())
    }
}

/// One child process and what it cost.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ProcessFigures {
    pub name: String,
    /// CPU time (user + system), s, over the run (to its kill if killed).
    pub cpu_s: f64,
    /// `cpu_s` over the seconds it ran: cores used on average.
    pub cpu_cores: f64,
    /// `VmRSS` at the end (or at its kill), kB.
    pub rss_end_kb: u64,
    /// `VmHWM`, the peak RSS, kB.
    pub hwm_kb: u64,
    /// Killed on purpose mid-run.
    pub killed: bool,
}

/// Samples, estimates and latency over a set of ticks.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Part {
    /// Ticks of every scenario in the part (scenario-ticks).
    pub ticks: u64,
    pub samples_published: u64,
    /// `samples_tick` summed over the estimates of those ticks, and the
    /// samples of the ticks whose estimate went missing but whose samples
    /// the next estimate's `samples_total` counts.
    pub samples_used: u64,
    /// Published minus used (0 if more were used: late samples of an
    /// earlier tick counted in a later one).
    pub samples_lost: u64,
    /// Scenario-ticks without an estimate at the subscriber.
    pub estimates_missing: u64,
    /// Of those, the ones whose samples the daemon did use: the next
    /// estimate's `samples_total` counts them, so the estimate itself was
    /// dropped on its way (estimates are published droppable: each one
    /// supersedes the last, and a congested link drops rather than
    /// waits), or the tick was merged into the next.
    pub estimates_missing_samples_used: u64,
    /// The first of them: scenario, tick, s after the first tick it was
    /// published at.
    pub missing_examples: Vec<(String, u64, f64)>,
    /// From the put of a tick's last sample to its estimate's arrival.
    pub latency: Latency,
}

/// A kill and what it cost.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Kill {
    pub what: String,
    /// s after the first tick.
    pub at_s: f64,
    /// The ticks published in `[at_s - 1, at_s + window_s]`.
    pub window: Part,
    /// The longest silence of an affected scenario's estimates around the
    /// kill (median and max over those scenarios), s: for a primary, the
    /// time its standby took to take over.
    pub silence_s_median: f64,
    pub silence_s_max: f64,
    /// For a primary: the checkpoint tick each scenario resumed from
    /// (health `checkpoint.restored_tick` after the kill; `None`: from the
    /// prior or not seen), and how many scenarios' health says they were
    /// taken over (`failover.takeovers` > 0).
    pub restored_ticks: BTreeMap<String, Option<u64>>,
    pub taken_over: usize,
}

/// What one mesh run measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MeshReport {
    pub config: MeshConfig,
    pub cpu: String,
    pub cores: usize,
    pub loadavg_1m_start: f64,
    pub loadavg_1m_end: f64,
    pub ticks_published: u64,
    pub publish_s: f64,
    /// Samples published per second, all scenarios.
    pub samples_per_s: f64,
    /// Every tick outside the kill windows.
    pub outside: Part,
    pub kills: Vec<Kill>,
    pub processes: Vec<ProcessFigures>,
    /// This process (the publishers and the subscriber).
    pub driver: ProcessFigures,
    /// Estimates that did not decode, or named no scenario of the run.
    pub undecodable: u64,
}

/// A child process of the run.
struct Proc {
    name: String,
    child: Child,
    pid: u32,
    started: Instant,
    killed: bool,
    /// Figures frozen at the kill.
    last: Option<ProcessFigures>,
    /// Its standard error.
    log: PathBuf,
}

impl Proc {
    fn spawn(name: &str, bin: &Path, args: &[String], logs: &Path) -> Result<Self, LoadError> {
        let log_path = logs.join(format!("{name}.log"));
        let log = std::fs::File::create(&log_path).map_err(|source| LoadError::Io {
            what: format!("creating {}", log_path.display()),
            source,
        })?;
        let mut cmd = Command::new(bin);
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(log))
            .kill_on_drop(true);
        if std::env::var_os("RUST_LOG").is_none() {
            cmd.env(
                "RUST_LOG",
                format!("info,zenoh=warn,{}", crate::tools::cli::QUIET_ZENOH),
            );
        }
        let child = cmd.spawn().map_err(LoadError::Spawn)?;
        let pid = child
            .id()
            .ok_or_else(|| LoadError::Spawn(std::io::Error::other("no pid")))?;
        Ok(Self {
            name: name.to_string(),
            child,
            pid,
            started: Instant::now(),
            killed: false,
            last: None,
            log: log_path,
        })
    }

    fn figures(&self) -> ProcessFigures {
        if let Some(f) = &self.last {
            return f.clone();
        }
        let cpu_s = procfs::proc_cpu_s(self.pid);
        let (rss, hwm) = procfs::proc_status_kb(self.pid);
        ProcessFigures {
            name: self.name.clone(),
            cpu_s,
            cpu_cores: cpu_s / self.started.elapsed().as_secs_f64().max(1e-3),
            rss_end_kb: rss,
            hwm_kb: hwm,
            killed: self.killed,
        }
    }

    /// An error naming the process if it has exited (and was not killed).
    fn check_alive(&mut self) -> Result<(), LoadError> {
        if self.killed {
            return Ok(());
        }
        match self.child.try_wait() {
            Ok(Some(status)) => {
                // the end of its log says why (a run's CI output has no files)
                let text = std::fs::read_to_string(&self.log).unwrap_or_default();
                let lines: Vec<&str> = text.lines().collect();
                let tail = lines[lines.len().saturating_sub(5)..].join("\n  ");
                Err(LoadError::Config(format!(
                    "{} exited mid-run ({status}); the end of {}:\n  {tail}",
                    self.name,
                    self.log.display()
                )))
            }
            _ => Ok(()),
        }
    }

    async fn kill9(&mut self) {
        let mut f = self.figures();
        f.killed = true;
        self.last = Some(f);
        self.killed = true;
        let _ = self.child.kill().await;
    }

    /// SIGTERM, SIGKILL 5 s later; the figures are read first.
    async fn stop(&mut self) {
        if self.killed {
            return;
        }
        self.last = Some(self.figures());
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
            let _ = self.child.kill().await;
        }
    }
}

/// The run's processes, stopped on drop of the run (kill_on_drop) or by
/// [`Procs::stop_all`].
#[derive(Default)]
struct Procs(Vec<Proc>);

impl Procs {
    fn get(&mut self, name: &str) -> Option<&mut Proc> {
        self.0.iter_mut().find(|p| p.name == name)
    }

    fn check_alive(&mut self) -> Result<(), LoadError> {
        self.0.iter_mut().try_for_each(Proc::check_alive)
    }

    async fn stop_all(&mut self) {
        for p in self.0.iter_mut().rev() {
            p.stop().await;
        }
    }
}

/// The work directory: scenarios, checkpoints, logs.
struct WorkDir {
    path: PathBuf,
    keep: bool,
}

impl Drop for WorkDir {
    fn drop(&mut self) {
        if !self.keep {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// The generated scenarios, in order (`mesh00`, ...).
///
/// # Errors
/// [`LoadError::Scenario`] if one does not validate (it always should).
pub fn scenarios(cfg: &MeshConfig) -> Result<Vec<Scenario>, LoadError> {
    let base = LoadConfig {
        receivers: cfg.receivers,
        rate_hz: Some(cfg.rate_hz),
        duration_s: cfg.duration_s + 60.0,
        particles: cfg.particles,
        method: cfg.method,
        seed: cfg.seed,
        ..LoadConfig::new(cfg.bin_dir.clone())
    };
    (0..cfg.scenarios)
        .map(|i| {
            let mut s = loadtest::scenario(&base)?;
            s.name = format!("mesh{i:02}");
            s.seed = cfg.seed + i as u64;
            s.daemon.checkpoint_every_s = cfg.checkpoint_every_s;
            Ok(Scenario::from_toml_str(
                &s.to_toml_string(),
                "the mesh test's scenario",
            )?)
        })
        .collect()
}

fn io(what: String) -> impl FnOnce(std::io::Error) -> LoadError {
    move |source| LoadError::Io { what, source }
}

fn binary(dir: &Path, name: &str) -> Result<PathBuf, LoadError> {
    let p = dir.join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(LoadError::MissingBinary(p.display().to_string()))
    }
}

/// A zenoh client of `endpoints` (in order of preference).
fn client(endpoints: &[&String]) -> ZenohOptions {
    ZenohOptions {
        mode: Some(Mode::Client),
        connect: endpoints.iter().map(|e| (*e).clone()).collect(),
        listen: Vec::new(),
        config_file: None,
    }
}

fn connect_args(endpoints: &[&String]) -> Vec<String> {
    let mut v = vec!["--mode".to_string(), "client".to_string()];
    for e in endpoints {
        v.push("--connect".into());
        v.push((*e).clone());
    }
    v
}

/// One estimate as it arrived.
struct Arrival {
    scenario: usize,
    seq: u64,
    at: Instant,
    samples_tick: u32,
    samples_total: u64,
}

/// What the subscriber gathered.
#[derive(Default)]
struct Gathered {
    arrivals: Vec<Arrival>,
    undecodable: u64,
    /// Per scenario, the last health (JSON) and when it came.
    health: BTreeMap<usize, (Instant, serde_json::Value)>,
    /// Per scenario, the first health seen after `mark` (set by the driver).
    health_after_mark: BTreeMap<usize, serde_json::Value>,
}

/// Receive estimates and health until `stop`; `index` maps a scenario
/// name to its index; `healthy` reports how many scenarios have published
/// a health message; `mark` (an instant) collects the next health of each
/// scenario after it.
async fn gather(
    estimates: Subscriber,
    health: Subscriber,
    index: BTreeMap<String, usize>,
    healthy: tokio::sync::watch::Sender<usize>,
    mark: tokio::sync::watch::Receiver<Option<Instant>>,
    stop: CancellationToken,
) -> Gathered {
    let mut g = Gathered::default();
    loop {
        tokio::select! {
            biased;
            r = estimates.recv() => {
                let at = Instant::now();
                let Some(r) = r else { break };
                match r.decode::<EstimateMsg>().ok().and_then(|e| index.get(&e.scenario).map(|&i| (i, e))) {
                    Some((scenario, e)) => g.arrivals.push(Arrival { scenario, seq: e.seq, at, samples_tick: e.samples_tick, samples_total: e.samples_total }),
                    None => g.undecodable += 1,
                }
            }
            r = health.recv() => {
                let at = Instant::now();
                let Some(r) = r else { break };
                let Ok(h) = serde_json::from_slice::<serde_json::Value>(&r.payload) else { continue };
                let Some(&i) = h.get("scenario").and_then(|v| v.as_str()).and_then(|n| index.get(n)) else { continue };
                if let Some(m) = *mark.borrow() {
                    if at > m + Duration::from_secs(2) {
                        g.health_after_mark.entry(i).or_insert_with(|| h.clone());
                    }
                }
                g.health.insert(i, (at, h));
                let n = g.health.len();
                healthy.send_if_modified(|v| std::mem::replace(v, n) != n);
            }
            _ = stop.cancelled() => break,
        }
    }
    g
}

/// Where the run's pieces are.
struct Layout {
    emloc: PathBuf,
    filterd: PathBuf,
    endpoints: Vec<String>,
    shards: [PathBuf; 2],
    checkpoints: PathBuf,
    logs: PathBuf,
}

impl Layout {
    fn endpoint(&self, i: usize) -> &String {
        &self.endpoints[i % ROUTERS]
    }

    /// `emloc router` i: listens on its endpoint, connects to the routers
    /// before it (so the three form a full mesh in any start order).
    fn router_args(&self, i: usize) -> Vec<String> {
        let mut args = vec!["router".to_string(), "--listen".into(), self.endpoint(i).clone()];
        for j in 0..i {
            args.push("--connect".into());
            args.push(self.endpoint(j).clone());
        }
        args
    }

    /// A daemon of `shard` (0: A, 1: B), a client of routers `routers`.
    fn daemon_args(&self, shard: usize, standby: bool, routers: [usize; 2]) -> Vec<String> {
        let mut a = vec![
            "--config".to_string(),
            self.shards[shard].display().to_string(),
            "--checkpoint-dir".into(),
            self.checkpoints.display().to_string(),
        ];
        if standby {
            a.push("--standby".into());
        }
        a.extend(connect_args(&[self.endpoint(routers[0]), self.endpoint(routers[1])]));
        a
    }

    fn spawn_daemon(
        &self,
        procs: &mut Procs,
        name: &str,
        shard: usize,
        standby: bool,
        routers: [usize; 2],
    ) -> Result<(), LoadError> {
        let p = Proc::spawn(
            name,
            &self.filterd,
            &self.daemon_args(shard, standby, routers),
            &self.logs,
        )?;
        procs.0.push(p);
        Ok(())
    }
}

/// `emloc loadtest --mesh`: the mesh configuration `a` asks for.
fn mesh_config(a: &LoadtestArgs, bin_dir: &Path) -> MeshConfig {
    let mut m = MeshConfig::new(bin_dir.to_path_buf());
    m.scenarios = a.scenarios;
    m.receivers = a.receivers.unwrap_or(m.receivers);
    m.rate_hz = a.rate.unwrap_or(m.rate_hz);
    m.duration_s = a.duration_s.unwrap_or(m.duration_s);
    m.particles = a.particles.unwrap_or(m.particles);
    m.method = a.method.unwrap_or(m.method);
    m.seed = a.seed;
    m.standbys = !a.no_standbys;
    m.window_s = a.window_s;
    m.keep = a.keep;
    if a.no_kills {
        m.kill_router_at_s = None;
        m.kill_primary_at_s = None;
    } else {
        m.kill_router_at_s = Some(a.kill_router_at_s.unwrap_or(m.duration_s / 3.0));
        m.kill_primary_at_s = Some(a.kill_primary_at_s.unwrap_or(m.duration_s * 2.0 / 3.0));
    }
    m
}

/// `emloc loadtest` from its flags: [`dispatch`] with the binaries beside
/// this one, progress on stderr, the report on stdout (JSON with --json).
///
/// # Errors
/// [`LoadError`], or no directory for the running binary.
pub fn command(a: LoadtestArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    crate::tools::cli::init_tracing("warn");
    let exe = std::env::current_exe().context("locating the emloc binary")?;
    let bin_dir = exe.parent().context("the emloc binary has no directory")?.to_path_buf();
    crate::tools::cli::until_signal(|token| async move {
        let (json, text) = dispatch(&a, &bin_dir, &token, &|l| eprintln!("{l}")).await?;
        if a.json {
            println!("{json}");
        } else {
            println!("{text}");
        }
        Ok(())
    })
}

/// `emloc loadtest`: the mesh with `--mesh`, else [`loadtest::command`];
/// returns the report as JSON and as text lines.
///
/// # Errors
/// [`LoadError`].
pub async fn dispatch(
    a: &LoadtestArgs,
    bin_dir: &Path,
    token: &CancellationToken,
    progress: &dyn Fn(&str),
) -> Result<(serde_json::Value, String), LoadError> {
    if !a.mesh {
        return loadtest::command(a, bin_dir, token, progress).await;
    }
    let r = run(&mesh_config(a, bin_dir), token, progress).await?;
    Ok((serde_json::to_value(&r).unwrap_or_default(), text(&r)))
}

/// Run the mesh test; see the module docs. `progress` gets a line every
/// 10 s and one per event.
///
/// # Errors
/// [`LoadError`]: a binary missing, a process that exits on its own, a
/// scenario never served, Ctrl-C. Every child is stopped in every case.
pub async fn run(
    cfg: &MeshConfig,
    token: &CancellationToken,
    progress: &dyn Fn(&str),
) -> Result<MeshReport, LoadError> {
    cfg.check()?;
    let scenarios = scenarios(cfg)?;
    let mut work = WorkDir {
        path: std::env::temp_dir().join(format!("emloc-mesh-{}", std::process::id())),
        keep: cfg.keep,
    };
    let layout = Layout {
        emloc: binary(&cfg.bin_dir, "emloc")?,
        filterd: binary(&cfg.bin_dir, "emloc-filterd")?,
        endpoints: (0..ROUTERS)
            .map(|_| {
                transport::free_loopback_port()
                    .map(transport::loopback_endpoint)
                    .map_err(io("reserving a loopback port".into()))
            })
            .collect::<Result<_, _>>()?,
        shards: [work.path.join("shard-a"), work.path.join("shard-b")],
        checkpoints: work.path.join("checkpoints"),
        logs: work.path.join("logs"),
    };
    for d in [&layout.logs, &layout.checkpoints, &layout.shards[0], &layout.shards[1]] {
        std::fs::create_dir_all(d).map_err(io(format!("creating {}", d.display())))?;
    }
    for (i, s) in scenarios.iter().enumerate() {
        let file = layout.shards[i % 2].join(format!("{}.toml", s.name));
        std::fs::write(&file, s.to_toml_string()).map_err(io(format!("writing {}", file.display())))?;
    }
    progress(&format!(
        "mesh: {} routers on {}; work directory {}",
        ROUTERS,
        layout.endpoints.join(", "),
        work.path.display()
    ));
    let mut procs = Procs::default();
    let result = async {
        for i in 0..ROUTERS {
            procs.0.push(Proc::spawn(
                &format!("router{i}"),
                &layout.emloc,
                &layout.router_args(i),
                &layout.logs,
            )?);
        }
        // a client's session fails at once when no router of its list
        // answers yet: the daemons start once each router has accepted one
        for i in 0..ROUTERS {
            let probe = open_client(&[layout.endpoint(i)], token, &mut procs).await?;
            transport::close(probe).await;
        }
        layout.spawn_daemon(&mut procs, "primary-a", 0, false, [0, 1])?;
        layout.spawn_daemon(&mut procs, "primary-b", 1, false, [1, 2])?;
        // this process: the subscriber (away from router 0, the one killed)
        // and one publisher session per router
        let sub_session = open_client(&[layout.endpoint(2), layout.endpoint(1)], token, &mut procs).await?;
        let mut pub_sessions = Vec::with_capacity(ROUTERS);
        for i in 0..ROUTERS {
            pub_sessions.push(open_client(&[layout.endpoint(i), layout.endpoint(i + 1)], token, &mut procs).await?);
        }
        let r = drive(
            cfg,
            &layout,
            &scenarios,
            &sub_session,
            &pub_sessions,
            &mut procs,
            token,
            progress,
        )
        .await;
        for s in pub_sessions {
            transport::close(s).await;
        }
        transport::close(sub_session).await;
        r
    }
    .await;
    procs.stop_all().await;
    if result.is_err() || cfg.keep {
        // a failed run keeps its work directory, for its logs
        work.keep = true;
        progress(&format!("mesh: logs in {}", layout.logs.display()));
    }
    let mut report = result?;
    report.processes = procs.0.iter().map(Proc::figures).collect();
    Ok(report)
}

/// A client session of this process, once it reaches a router (at most 20 s).
async fn open_client(
    endpoints: &[&String],
    token: &CancellationToken,
    procs: &mut Procs,
) -> Result<Session, LoadError> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        match transport::open(&client(endpoints), Role::Connector).await {
            Ok(s) => return Ok(s),
            Err(e) if Instant::now() >= deadline => return Err(e.into()),
            Err(_) => {
                procs.check_alive()?;
                if token.is_cancelled() {
                    return Err(LoadError::Interrupted);
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        }
    }
}

/// A planned event of the run.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Event {
    KillRouter,
    KillPrimary,
}

#[allow(clippy::too_many_arguments)]
async fn drive(
    cfg: &MeshConfig,
    layout: &Layout,
    scenarios: &[Scenario],
    sub_session: &Session,
    pub_sessions: &[Session],
    procs: &mut Procs,
    token: &CancellationToken,
    progress: &dyn Fn(&str),
) -> Result<MeshReport, LoadError> {
    let index: BTreeMap<String, usize> = scenarios.iter().enumerate().map(|(i, s)| (s.name.clone(), i)).collect();
    let est_sub = transport::subscribe(sub_session, keys::all_estimates()).await?;
    let health_sub = transport::subscribe(sub_session, keys::all_health()).await?;
    let (healthy_tx, mut healthy_rx) = tokio::sync::watch::channel(0usize);
    let (mark_tx, mark_rx) = tokio::sync::watch::channel::<Option<Instant>>(None);
    let stop = CancellationToken::new();
    let gatherer = tokio::spawn(gather(est_sub, health_sub, index, healthy_tx, mark_rx, stop.clone()));
    let driven = publish(
        cfg,
        layout,
        scenarios,
        pub_sessions,
        procs,
        &mut healthy_rx,
        &mark_tx,
        token,
        progress,
    )
    .await;
    // the last estimates (a tick closes at once when complete)
    if driven.is_ok() {
        tokio::time::sleep(Duration::from_secs(3)).await;
    }
    stop.cancel();
    let gathered = gatherer.await.unwrap_or_default();
    let published = driven?;
    Ok(summarise(cfg, scenarios, published, gathered))
}

/// What the publishing loop hands to the summary.
struct Published {
    start: Instant,
    end: Instant,
    ticks: u64,
    /// `sent[s][k - 1]`: just before the put of scenario s's last sample of tick k.
    sent: Vec<Vec<Instant>>,
    /// (event, instant it happened).
    events: Vec<(Event, Instant)>,
    loadavg_start: f64,
    driver_cpu_s: f64,
    driver_rss: (u64, u64),
}

/// Start the standbys once every scenario is served, then publish every
/// receiver's samples tick by tick, killing what the plan says when.
#[allow(clippy::too_many_arguments)]
async fn publish(
    cfg: &MeshConfig,
    layout: &Layout,
    scenarios: &[Scenario],
    pub_sessions: &[Session],
    procs: &mut Procs,
    healthy: &mut tokio::sync::watch::Receiver<usize>,
    mark: &tokio::sync::watch::Sender<Option<Instant>>,
    token: &CancellationToken,
    progress: &dyn Fn(&str),
) -> Result<Published, LoadError> {
    let n = scenarios.len();
    let wait = Duration::from_secs(90);
    let up = tokio::select! {
        r = tokio::time::timeout(wait, healthy.wait_for(|&h| h >= n)) => r.is_ok(),
        _ = token.cancelled() => return Err(LoadError::Interrupted),
    };
    procs.check_alive()?;
    if !up {
        return Err(LoadError::Config(format!(
            "only {} of {n} scenarios published their health within {} s",
            *healthy.borrow(),
            wait.as_secs()
        )));
    }
    progress(&format!("mesh: {n} scenarios served by two primaries"));
    if cfg.standbys {
        layout.spawn_daemon(procs, "standby-a", 0, true, [1, 2])?;
        layout.spawn_daemon(procs, "standby-b", 1, true, [2, 0])?;
        // a standby that has not seen the primary's token yet would wait
        // its grace period anyway; give both time to come up
        tokio::time::sleep(Duration::from_secs(3)).await;
        procs.check_alive()?;
        progress("mesh: standbys up");
    }
    let mut pubs: Vec<Vec<Publisher>> = Vec::with_capacity(n);
    for (si, s) in scenarios.iter().enumerate() {
        let topics = Topics::new(&s.name).map_err(TransportError::from)?;
        let mut v = Vec::with_capacity(s.receivers.len());
        for (j, r) in s.receivers.iter().enumerate() {
            let session = &pub_sessions[(si * cfg.receivers + j) % pub_sessions.len()];
            let key = topics.sample(&r.id).map_err(TransportError::from)?;
            v.push(transport::publisher(session, key, Format::Bincode).await?);
        }
        pubs.push(v);
    }
    for p in pubs.iter().flatten() {
        if !p.wait_for_subscribers(Duration::from_secs(20), token).await? {
            if token.is_cancelled() {
                return Err(LoadError::Interrupted);
            }
            procs.check_alive()?;
            return Err(LoadError::Config(format!(
                "no daemon subscribes to {} after 20 s",
                p.key()
            )));
        }
    }
    let mut sims: Vec<Vec<SimulatedReceiver>> = scenarios
        .iter()
        .map(|s| {
            (0..s.receivers.len())
                .map(|i| SimulatedReceiver::new(s, i, s.seed))
                .collect()
        })
        .collect();
    let mut plan: Vec<(f64, Event)> = [
        cfg.kill_router_at_s.map(|t| (t, Event::KillRouter)),
        cfg.kill_primary_at_s.map(|t| (t, Event::KillPrimary)),
    ]
    .into_iter()
    .flatten()
    .collect();
    plan.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut plan = plan.into_iter().peekable();
    let mut events = Vec::new();
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz);
    let ticks = (cfg.duration_s * cfg.rate_hz).floor() as u64;
    let mut sent: Vec<Vec<Instant>> = (0..n).map(|_| Vec::with_capacity(ticks as usize)).collect();
    let loadavg_start = procfs::loadavg_1m();
    let start = Instant::now();
    let tstart = tokio::time::Instant::from_std(start);
    let mut next_line = start + Duration::from_secs(10);
    let mut next_check = start + Duration::from_secs(1);
    for k in 1..=ticks {
        tokio::select! {
            biased;
            _ = token.cancelled() => return Err(LoadError::Interrupted),
            _ = tokio::time::sleep_until(tstart + period.mul_f64((k - 1) as f64)) => {}
        }
        for (si, (ps, ss)) in pubs.iter().zip(&mut sims).enumerate() {
            let last = ps.len() - 1;
            for (j, (p, sim)) in ps.iter().zip(ss.iter_mut()).enumerate() {
                let msg = SampleMsg::from_observation(&scenarios[si].name, &sim.sample(k as u32));
                if j == last {
                    sent[si].push(Instant::now());
                }
                // a put to a router that just died is lost, not an error:
                // the session moves to its other router
                if let Err(e) = p.put(&msg).await {
                    tracing::debug!(key = %p.key(), reason = %e, "put failed");
                }
            }
        }
        let now = Instant::now();
        let elapsed = now.duration_since(start).as_secs_f64();
        while let Some(&(at, ev)) = plan.peek() {
            if elapsed < at {
                break;
            }
            plan.next();
            let name = match ev {
                Event::KillRouter => "router0",
                Event::KillPrimary => "primary-a",
            };
            if let Some(p) = procs.get(name) {
                p.kill9().await;
            }
            events.push((ev, Instant::now()));
            if ev == Event::KillPrimary {
                let _ = mark.send(Some(Instant::now()));
            }
            progress(&format!("mesh: {elapsed:.0} s: SIGKILL {name}"));
        }
        if now >= next_check {
            next_check += Duration::from_secs(1);
            procs.check_alive()?;
        }
        if now >= next_line {
            next_line += Duration::from_secs(10);
            progress(&format!(
                "mesh: {elapsed:.0} s of {:.0}, tick {k}, {} samples published, load {:.1}",
                cfg.duration_s,
                k * (n * cfg.receivers) as u64,
                procfs::loadavg_1m()
            ));
        }
    }
    let end = Instant::now();
    let me = std::process::id();
    Ok(Published {
        start,
        end,
        ticks,
        sent,
        events,
        loadavg_start,
        driver_cpu_s: procfs::proc_cpu_s(me),
        driver_rss: procfs::proc_status_kb(me),
    })
}

/// Whether a tick sent at `t` falls in one of `windows` (start, end).
fn in_window(t: Instant, windows: &[(Instant, Instant)]) -> Option<usize> {
    windows.iter().position(|(a, b)| t >= *a && t <= *b)
}

/// Gathers the figures of one part of the run.
#[derive(Default)]
struct PartAcc {
    part: Part,
    latencies: Vec<f64>,
}

impl PartAcc {
    fn finish(mut self) -> Part {
        self.part.samples_lost = self.part.samples_published.saturating_sub(self.part.samples_used);
        self.part.latency = Latency::of(self.latencies);
        self.part
    }
}

fn summarise(cfg: &MeshConfig, scenarios: &[Scenario], p: Published, g: Gathered) -> MeshReport {
    let window = Duration::from_secs_f64(cfg.window_s);
    let before = Duration::from_secs_f64(WINDOW_BEFORE_S);
    let windows: Vec<(Instant, Instant)> = p
        .events
        .iter()
        .map(|(_, at)| (at.checked_sub(before).unwrap_or(*at), *at + window))
        .collect();
    // the first arrival of each (scenario, tick)
    let mut first: BTreeMap<(usize, u64), (Instant, u32, u64)> = BTreeMap::new();
    for a in &g.arrivals {
        first
            .entry((a.scenario, a.seq))
            .or_insert((a.at, a.samples_tick, a.samples_total));
    }
    // whether the samples of a tick without an estimate were used: the
    // estimates around it (same daemon run: totals that grow by exactly
    // the next estimate's own samples and the missing ones) say so
    let used_anyway = |si: usize, k: u64, per_tick: u64| -> bool {
        let before = first.range((si, 0)..(si, k)).next_back();
        let after = first.range((si, k + 1)..(si, u64::MAX)).next();
        match (before, after) {
            (Some((&(_, kb), &(_, _, tb))), Some((&(_, ka), &(_, na, ta)))) => {
                let gap = ka - kb - 1;
                ta >= tb && ta - tb == u64::from(na) + gap * per_tick
            }
            _ => false,
        }
    };
    let mut outside = PartAcc::default();
    let mut inside: Vec<PartAcc> = windows.iter().map(|_| PartAcc::default()).collect();
    for (si, s) in scenarios.iter().enumerate() {
        for (i, &t) in p.sent[si].iter().enumerate() {
            let k = i as u64 + 1;
            let acc = match in_window(t, &windows) {
                Some(w) => &mut inside[w],
                None => &mut outside,
            };
            acc.part.ticks += 1;
            acc.part.samples_published += s.receivers.len() as u64;
            match first.get(&(si, k)) {
                Some(&(at, used, _)) => {
                    acc.part.samples_used += u64::from(used);
                    acc.latencies.push(at.saturating_duration_since(t).as_secs_f64() * 1e3);
                }
                None => {
                    acc.part.estimates_missing += 1;
                    if used_anyway(si, k, s.receivers.len() as u64) {
                        acc.part.estimates_missing_samples_used += 1;
                        acc.part.samples_used += s.receivers.len() as u64;
                    }
                    if acc.part.missing_examples.len() < MISSING_EXAMPLES {
                        let at = t.duration_since(p.start).as_secs_f64();
                        acc.part.missing_examples.push((s.name.clone(), k, at));
                    }
                }
            }
        }
    }
    let kills = p
        .events
        .iter()
        .zip(inside)
        .map(|(&(ev, at), acc)| {
            // the scenarios a kill touches: all for a router (their
            // samples or estimates may cross it), shard A for primary A
            let affected: Vec<usize> = (0..scenarios.len())
                .filter(|i| ev == Event::KillRouter || i % 2 == 0)
                .collect();
            let mut silences: Vec<f64> = affected
                .iter()
                .map(|&si| {
                    let mut times: Vec<Instant> = g
                        .arrivals
                        .iter()
                        .filter(|a| {
                            a.scenario == si
                                && a.at + Duration::from_secs(2) >= at
                                && a.at <= at + Duration::from_secs(60)
                        })
                        .map(|a| a.at)
                        .collect();
                    times.sort();
                    let mut prev = at;
                    let mut longest: f64 = 0.0;
                    for t in times {
                        if t > prev {
                            longest = longest.max(t.duration_since(prev).as_secs_f64());
                            prev = t;
                        }
                    }
                    longest
                })
                .collect();
            silences.sort_by(f64::total_cmp);
            let mut kill = Kill {
                what: match ev {
                    Event::KillRouter => "router0".into(),
                    Event::KillPrimary => "primary-a".into(),
                },
                at_s: at.duration_since(p.start).as_secs_f64(),
                window: acc.finish(),
                silence_s_median: silences.get(silences.len() / 2).copied().unwrap_or(f64::NAN),
                silence_s_max: silences.last().copied().unwrap_or(f64::NAN),
                ..Default::default()
            };
            if ev == Event::KillPrimary {
                for &si in &affected {
                    let h = g
                        .health_after_mark
                        .get(&si)
                        .or_else(|| g.health.get(&si).map(|(_, h)| h));
                    let tick = h
                        .and_then(|h| h.pointer("/checkpoint/restored_tick"))
                        .and_then(|v| v.as_u64());
                    let took = h
                        .and_then(|h| h.pointer("/failover/takeovers"))
                        .and_then(|v| v.as_u64())
                        .unwrap_or(0);
                    kill.restored_ticks.insert(scenarios[si].name.clone(), tick);
                    if took > 0 {
                        kill.taken_over += 1;
                    }
                }
            }
            kill
        })
        .collect();
    let machine = super::bench::machine();
    let publish_s = p.end.duration_since(p.start).as_secs_f64();
    let published = p.ticks * (scenarios.len() * cfg.receivers) as u64;
    MeshReport {
        config: cfg.clone(),
        cpu: machine.cpu,
        cores: machine.cores,
        loadavg_1m_start: p.loadavg_start,
        loadavg_1m_end: procfs::loadavg_1m(),
        ticks_published: p.ticks,
        publish_s,
        samples_per_s: published as f64 / publish_s.max(1e-9),
        outside: outside.finish(),
        kills,
        processes: Vec::new(),
        driver: ProcessFigures {
            name: "driver (publishers, subscriber)".into(),
            cpu_s: p.driver_cpu_s,
            cpu_cores: p.driver_cpu_s / publish_s.max(1e-9),
            rss_end_kb: p.driver_rss.0,
            hwm_kb: p.driver_rss.1,
            killed: false,
        },
        undecodable: g.undecodable,
    }
}

fn part_line(name: &str, p: &Part) -> String {
    format!(
        "{name}: {} scenario-ticks, {} samples published, {} used, {} lost, {} estimates missing ({} of them with their samples used); latency p50 {:.2} ms, p99 {:.2} ms, max {:.1} ms",
        p.ticks,
        p.samples_published,
        p.samples_used,
        p.samples_lost,
        p.estimates_missing,
        p.estimates_missing_samples_used,
        p.latency.p50_ms,
        p.latency.p99_ms,
        p.latency.max_ms
    )
}

/// The report as text lines.
pub fn text(r: &MeshReport) -> String {
    let c = &r.config;
    let mut out = vec![
        format!(
            "mesh: {} routers, 2 shards{}, {} scenarios x {} receivers at {} Hz ({:.0} samples/s) for {:.0} s, {} particles ({:?})",
            ROUTERS,
            if c.standbys { " with standbys" } else { "" },
            c.scenarios,
            c.receivers,
            c.rate_hz,
            r.samples_per_s,
            r.publish_s,
            c.particles,
            c.method
        ),
        format!(
            "machine: {} ({} cores), load average {:.1} at the start, {:.1} at the end",
            r.cpu, r.cores, r.loadavg_1m_start, r.loadavg_1m_end
        ),
        part_line("outside the kill windows", &r.outside),
    ];
    for k in &r.kills {
        out.push(part_line(
            &format!("{} killed at {:.0} s, window", k.what, k.at_s),
            &k.window,
        ));
        out.push(format!(
            "  longest silence of an affected scenario's estimates: median {:.2} s, max {:.2} s",
            k.silence_s_median, k.silence_s_max
        ));
        if !k.restored_ticks.is_empty() {
            let from_ckpt = k.restored_ticks.values().filter(|t| t.is_some_and(|t| t > 0)).count();
            out.push(format!(
                "  {} of {} scenarios say they were taken over; {} resumed from a checkpoint",
                k.taken_over,
                k.restored_ticks.len(),
                from_ckpt
            ));
        }
    }
    out.push("per process: CPU s (cores), RSS end / peak MB".into());
    for p in r.processes.iter().chain(std::iter::once(&r.driver)) {
        out.push(format!(
            "  {:<32} {:>8.1} s ({:.2}), {:>6.1} / {:>6.1} MB{}",
            p.name,
            p.cpu_s,
            p.cpu_cores,
            p.rss_end_kb as f64 / 1024.0,
            p.hwm_kb as f64 / 1024.0,
            if p.killed { "  (killed)" } else { "" }
        ));
    }
    if r.undecodable > 0 {
        out.push(format!("{} estimates did not decode", r.undecodable));
    }
    out.join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_generated_scenarios_are_distinct_and_valid() {
        let cfg = MeshConfig::new(PathBuf::from("/nonexistent"));
        let s = scenarios(&cfg).unwrap();
        assert_eq!(s.len(), 32);
        assert_eq!(s[0].name, "mesh00");
        assert_eq!(s[31].name, "mesh31");
        assert!(s.iter().all(|s| s.receivers.len() == 6));
        assert_ne!(s[0].seed, s[1].seed);
        assert!((s[0].dt_s - 0.1).abs() < 1e-12);
    }

    #[test]
    fn bad_plans_are_refused() {
        let mut cfg = MeshConfig::new(PathBuf::from("/nonexistent"));
        cfg.kill_router_at_s = Some(700.0);
        assert!(cfg.check().is_err());
        let mut cfg = MeshConfig::new(PathBuf::from("/nonexistent"));
        cfg.scenarios = 1;
        assert!(cfg.check().is_err());
        let mut cfg = MeshConfig::new(PathBuf::from("/nonexistent"));
        cfg.rate_hz = f64::NAN;
        assert!(cfg.check().is_err());
        assert!(MeshConfig::new(PathBuf::from("/nonexistent")).check().is_ok());
    }
}
