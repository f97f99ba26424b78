//! Helpers of the streaming integration tests: a free loopback port per
//! test, a timeout around every await, and the whole pipeline (daemon,
//! receivers, a watcher) as tasks with in-process zenoh sessions.
#![allow(dead_code)]

use std::future::Future;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use emloc::model::scenario::Scenario;
use emloc::service::daemon::{self, DaemonConfig, DaemonReport};
use emloc::service::keys::Topics;
use emloc::service::receiver::{self, ReceiverConfig};
use emloc::service::transport::{self, Received, Role, ZenohOptions};
use emloc::service::wire::{EstimateMsg, Format};
use tokio_util::sync::CancellationToken;

/// `tcp/127.0.0.1:<port>` with a port free now and reserved for this
/// process ([`transport::free_loopback_port`]).
pub fn free_endpoint() -> String {
    transport::loopback_endpoint(transport::free_loopback_port().expect("a free loopback port"))
}

/// Child processes killed when the test ends, however it ends.
#[derive(Default)]
pub struct Children(pub Vec<(String, Child)>);

impl Children {
    pub fn get(&mut self, name: &str) -> &mut Child {
        &mut self
            .0
            .iter_mut()
            .find(|(n, _)| n == name)
            .expect("a child of that name")
            .1
    }

    pub fn remove(&mut self, name: &str) -> Child {
        let i = self
            .0
            .iter()
            .position(|(n, _)| n == name)
            .expect("a child of that name");
        self.0.remove(i).1
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Start `bin` with `args`, `RUST_LOG=log`, no stdin.
pub fn spawn(bin: &str, args: &[&str], log: &str, stdout: Stdio, stderr: Stdio) -> Child {
    Command::new(bin)
        .args(args)
        .env("RUST_LOG", log)
        .stdin(Stdio::null())
        .stdout(stdout)
        .stderr(stderr)
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {bin}: {e}"))
}

/// Lines of a child's pipe, on a channel (a thread reads them).
pub fn lines(pipe: impl std::io::Read + Send + 'static) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(pipe).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

/// The first line on `rx` within `secs` that satisfies `wanted`, with the
/// lines before it (a child's log lines may come first: zenoh warns of a
/// late scouting under load, for one).
pub fn first_line_where(
    rx: &mpsc::Receiver<String>,
    secs: u64,
    wanted: impl Fn(&str) -> bool,
) -> Result<String, Vec<String>> {
    let until = std::time::Instant::now() + Duration::from_secs(secs);
    let mut before = Vec::new();
    loop {
        let left = until.saturating_duration_since(std::time::Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) if wanted(&line) => return Ok(line),
            Ok(line) => before.push(line),
            Err(_) => return Err(before),
        }
    }
}

/// Await `f`, failing the test after `secs`.
pub async fn within<T>(secs: u64, what: &str, f: impl Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(secs), f)
        .await
        .unwrap_or_else(|_| panic!("timed out after {secs} s: {what}"))
}

pub struct Pipeline {
    /// Every estimate the watcher received, decoded, with its raw payload.
    pub estimates: Vec<(EstimateMsg, Received)>,
    pub daemon: DaemonReport,
}

/// A session connected to the daemon at `opts`, subscribed to the
/// estimates of `scenario`, once it has a peer (at most 15 s).
pub async fn estimate_watcher(
    opts: &ZenohOptions,
    scenario: &str,
    token: &CancellationToken,
) -> (transport::Session, transport::Subscriber) {
    let watcher = within(10, "watcher session", transport::open(opts, Role::Connector))
        .await
        .expect("watcher session");
    let key = Topics::new(scenario).expect("a scenario name").estimate();
    let sub = within(10, "subscribe", transport::subscribe(&watcher, key))
        .await
        .expect("subscribe");
    assert!(
        within(
            15,
            "watcher connects",
            transport::wait_for_peer(&watcher, Duration::from_secs(10), token)
        )
        .await,
        "the watcher found no peer"
    );
    (watcher, sub)
}

/// The next estimate on `sub`, decoded, within `secs`.
pub async fn next_estimate(sub: &transport::Subscriber, secs: u64) -> EstimateMsg {
    let r = within(secs, "next estimate", sub.recv()).await.expect("session open");
    r.decode().expect("an estimate decodes")
}

/// A daemon task listening on a loopback endpoint of its own (a fresh
/// port), with an in-process session: what the streaming tests start with.
pub struct Loopback {
    /// What the test's other sessions connect with.
    pub opts: ZenohOptions,
    /// Stops the daemon, and whatever the test hands it to.
    pub token: CancellationToken,
    /// The daemon session's zenoh id.
    pub zid: zenoh::session::ZenohId,
    daemon: tokio::task::JoinHandle<Result<DaemonReport, transport::TransportError>>,
}

impl Loopback {
    /// `cfg`'s daemon on a free loopback port.
    pub async fn start(cfg: DaemonConfig) -> Self {
        Self::start_on(ZenohOptions::loopback(&free_endpoint()), cfg).await
    }

    /// `cfg`'s daemon listening with `opts`.
    pub async fn start_on(opts: ZenohOptions, cfg: DaemonConfig) -> Self {
        let token = CancellationToken::new();
        let session = within(10, "daemon session", transport::open(&opts, Role::Listener))
            .await
            .expect("daemon session");
        let zid = session.zid();
        let daemon = tokio::spawn(daemon::run(session, cfg, token.clone()));
        Self {
            opts,
            token,
            zid,
            daemon,
        }
    }

    /// A new session connected to the daemon's endpoint.
    pub async fn connect(&self) -> transport::Session {
        within(10, "session", transport::open(&self.opts, Role::Connector))
            .await
            .expect("a session")
    }

    /// Whether the daemon task still runs.
    pub fn is_running(&self) -> bool {
        !self.daemon.is_finished()
    }

    /// Stop the daemon (cancel the token) and take its report, within `secs`.
    pub async fn stop(self, secs: u64) -> DaemonReport {
        self.token.cancel();
        within(secs, "daemon stops", self.daemon)
            .await
            .expect("daemon task")
            .expect("daemon run")
    }
}

/// Run a daemon and one receiver task per receiver of `s` on loopback,
/// at `rate_hz`, and collect `s.steps` estimates with a watcher session.
pub async fn run_pipeline(s: &Scenario, seed: u64, format: Format, rate_hz: f64) -> Pipeline {
    let mut cfg = DaemonConfig::new(s.clone());
    cfg.seed = seed;
    cfg.format = format;
    let lb = Loopback::start(cfg).await;
    let (watcher, sub) = estimate_watcher(&lb.opts, &s.name, &lb.token).await;

    let mut receivers = Vec::new();
    for r in &s.receivers {
        let session = lb.connect().await;
        let mut cfg = ReceiverConfig::new(s.clone(), &r.id);
        cfg.seed = seed;
        cfg.rate_hz = Some(rate_hz);
        cfg.format = format;
        cfg.wait_for_subscriber = Duration::from_secs(10);
        receivers.push(tokio::spawn(receiver::run(session, cfg, lb.token.clone())));
    }

    let mut estimates = Vec::new();
    while estimates.len() < s.steps as usize {
        let r = within(20, "next estimate", sub.recv())
            .await
            .expect("watcher session closed");
        let e: EstimateMsg = r.decode().expect("an estimate decodes");
        estimates.push((e, r));
    }
    for task in receivers {
        let report = within(10, "receiver ends", task)
            .await
            .expect("receiver task")
            .expect("receiver run");
        assert_eq!(report.published, s.steps);
        assert!(!report.cancelled);
    }
    let daemon = lb.stop(10).await;
    within(10, "watcher closes", transport::close(watcher)).await;
    Pipeline { estimates, daemon }
}

/// |a - b| <= tol * max(|a|, |b|, floor).
pub fn close_rel(a: f64, b: f64, tol: f64, floor: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs()).max(floor)
}

/// A streamed estimate is the offline twin's, exactly (docs/OPERATIONS.md:
/// the same filter on the same data in the same order, and bincode and
/// JSON carry each f64 exactly).
pub fn assert_twin(e: &EstimateMsg, w: &emloc::filter::Estimate) {
    let tick = e.seq;
    assert_eq!(e.seq, w.step);
    assert_eq!(e.t_s, w.t_s, "tick {tick} time");
    assert_eq!(e.mean_m, w.mean_m, "tick {tick} mean");
    assert_eq!(e.cov_m2, w.cov_m2, "tick {tick} covariance");
    assert_eq!(e.ess, w.ess, "tick {tick} ess");
    assert_eq!(e.samples_tick, w.samples, "tick {tick} samples");
    assert_eq!(e.resampled, w.resampled, "tick {tick} resampled");
    let le = w.log_evidence.is_finite().then_some(w.log_evidence);
    assert_eq!(e.log_evidence, le, "tick {tick} log evidence");
    assert_eq!(e.velocity_mps, w.velocity_mps, "tick {tick} velocity");
    assert_eq!(e.velocity_cov_m2ps2, w.velocity_cov, "tick {tick} velocity covariance");
    assert_eq!(
        e.amplitude.map(|a| [a.mean, a.std]),
        w.amplitude,
        "tick {tick} amplitude"
    );
    assert_eq!(e.stage, w.stage, "tick {tick} stage");
    assert_eq!(e.status.to_filter(), w.status, "tick {tick} status");
}

/// Run `emloc` with `args`, killing it after `limit`; its stdout as JSON.
pub fn emloc_json(args: &[&str], limit: Duration) -> serde_json::Value {
    let mut child = Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start emloc");
    let deadline = std::time::Instant::now() + limit;
    loop {
        if child.try_wait().expect("wait for emloc").is_some() {
            break;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("emloc {args:?} still running after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().expect("emloc output");
    assert!(out.status.success(), "emloc {args:?}: {}", out.status);
    let text = String::from_utf8(out.stdout).expect("utf-8 output");
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("not one JSON object ({e}): {text}"))
}

pub fn u(v: &serde_json::Value, pointer: &str) -> u64 {
    v.pointer(pointer)
        .and_then(serde_json::Value::as_u64)
        .unwrap_or_else(|| panic!("{pointer} missing in {v}"))
}

pub fn f(v: &serde_json::Value, pointer: &str) -> f64 {
    v.pointer(pointer)
        .and_then(serde_json::Value::as_f64)
        .unwrap_or_else(|| panic!("{pointer} missing in {v}"))
}

/// Whether `python3` imports `module`; when it does not, says so (with the
/// pip package to install), and fails in CI (`CI` set), where `.ci/run`
/// installs it.
pub fn python_imports(module: &str, package: &str) -> bool {
    let ok = Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must install {package} (.ci/python-requirements.txt)"
        );
        eprintln!("skipped: python3 cannot import {module} (pip install {package})");
    }
    ok
}

/// One receiver task per receiver of `s`, at `rate_hz`, connected to `opts`.
pub async fn spawn_receivers(
    opts: &ZenohOptions,
    s: &Scenario,
    rate_hz: f64,
    token: &CancellationToken,
) -> Vec<tokio::task::JoinHandle<Result<receiver::ReceiverReport, receiver::ReceiverError>>> {
    let mut out = Vec::new();
    for r in &s.receivers {
        let session = within(10, "receiver session", transport::open(opts, Role::Connector))
            .await
            .expect("receiver session");
        let mut cfg = ReceiverConfig::new(s.clone(), &r.id);
        cfg.rate_hz = Some(rate_hz);
        cfg.wait_for_subscriber = Duration::from_secs(10);
        out.push(tokio::spawn(receiver::run(session, cfg, token.clone())));
    }
    out
}
