//! `emloc demo`: the streaming service end to end on loopback. Launches one
//! `emloc-filterd` and one `emloc-rx` per receiver of the scenario as child
//! processes (the binaries next to the running one), watches the live
//! estimates, and ends with the error against the truth, next to the
//! offline twin's for the same seed (they are the same filter on the same
//! data, so they agree to rounding).
//!
//! Children get SIGTERM when the last estimate is in, on Ctrl-C, or on any
//! error, and SIGKILL if they have not exited 5 s later.
//!
//! With [`DemoConfig::web`] (`emloc demo --web`) the demo also serves the
//! live map page ([`crate::tools::web`]) for its daemon, prints its URL
//! before the run, and keeps it up for [`DemoWeb::linger`] after the
//! summary (Ctrl-C ends that sooner), showing the run's last state.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::Args;
use tokio::process::{Child, Command};
use tokio_util::sync::CancellationToken;

use crate::eval::twin;
use crate::model::scenario::Scenario;
use crate::service::keys::Topics;
use crate::service::transport::{self, Role, TransportError, ZenohOptions};
use crate::service::watch::format_estimate;
use crate::service::wire::{EstimateMsg, Format};

/// What the demo runs.
#[derive(Debug, Clone)]
pub struct DemoConfig {
    /// Where `emloc-rx` and `emloc-filterd` are.
    pub bin_dir: PathBuf,
    /// The scenario file the children read; `None`: the built-in paper
    /// scenario (then `scenario` must be it).
    pub scenario_file: Option<PathBuf>,
    pub scenario: Scenario,
    /// Steps each receiver publishes.
    pub steps: u32,
    /// Samples per second per receiver.
    pub rate_hz: f64,
    pub seed: u64,
    pub format: Format,
    /// Print one line per estimate.
    pub live: bool,
    /// Also serve the live map page (`emloc demo --web`).
    pub web: Option<DemoWeb>,
    /// The real IQ path (`emloc demo --sigmf`): write every receiver's SigMF
    /// recording into this directory first, and run each `emloc-rx` on its
    /// recording instead of its simulator.
    pub sigmf: Option<PathBuf>,
}

/// The live page of a demo (`emloc demo --web`).
#[derive(Debug, Clone)]
pub struct DemoWeb {
    /// The page's HTTP address, e.g. `127.0.0.1:8080`.
    pub listen: String,
    /// How long the page stays up after the run, for a look at the end
    /// state (Ctrl-C ends it sooner).
    pub linger: Duration,
}

/// How the demo failed.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error("cannot find {0}; build every binary first (cargo build --release)")]
    MissingBinary(String),
    #[error("cannot start {name}: {source}")]
    Spawn { name: String, source: std::io::Error },
    #[error("{name} exited early ({status})")]
    ChildFailed { name: String, status: ExitStatus },
    #[error("the daemon did not come up on {0} within 15 s")]
    NoDaemon(String),
    #[error("timed out after {seconds:.0} s with {got} of {want} estimates")]
    Timeout { seconds: f64, got: usize, want: u32 },
    #[error("interrupted; children stopped")]
    Interrupted,
    #[error("the SigMF recordings: {0}")]
    Sigmf(String),
    #[error("--rate must be finite and > 0, got {0}")]
    BadRate(f64),
    #[error("no free loopback port: {0}")]
    Port(std::io::Error),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("writing the output: {0}")]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Web(#[from] crate::tools::web::WebError),
}

/// The demo's result.
#[derive(Debug, Clone)]
pub struct DemoReport {
    pub estimates: Vec<EstimateMsg>,
    pub seconds: f64,
    /// The streamed run scored against the truth (Eq. 9).
    pub streamed: crate::eval::metrics::RunResult,
    /// The offline twin, same scenario and seed.
    pub twin: crate::eval::metrics::RunResult,
    /// Largest relative difference of mean and covariance between the two.
    pub max_relative_difference: f64,
}

fn free_port() -> Result<u16, DemoError> {
    crate::service::transport::free_loopback_port().map_err(DemoError::Port)
}

struct Children {
    list: Vec<(String, Child)>,
}

impl Children {
    fn spawn(&mut self, name: String, program: &Path, args: &[String]) -> Result<(), DemoError> {
        let mut cmd = Command::new(program);
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .kill_on_drop(true);
        if std::env::var_os("RUST_LOG").is_none() {
            cmd.env("RUST_LOG", format!("warn,{}", crate::tools::cli::QUIET_ZENOH));
        }
        let child = cmd.spawn().map_err(|source| DemoError::Spawn {
            name: name.clone(),
            source,
        })?;
        self.list.push((name, child));
        Ok(())
    }

    /// A child that exited with a failure, if any.
    fn failed(&mut self) -> Option<DemoError> {
        for (name, child) in &mut self.list {
            if let Ok(Some(status)) = child.try_wait() {
                if !status.success() {
                    return Some(DemoError::ChildFailed {
                        name: name.clone(),
                        status,
                    });
                }
            }
        }
        None
    }

    /// SIGTERM every child still running, wait up to 5 s, then SIGKILL.
    async fn stop(&mut self) {
        for (_, child) in &mut self.list {
            if let (Ok(None), Some(pid)) = (child.try_wait(), child.id()) {
                terminate(pid);
            }
        }
        for (name, child) in &mut self.list {
            match tokio::time::timeout(Duration::from_secs(5), child.wait()).await {
                Ok(_) => {}
                Err(_) => {
                    tracing::warn!(child = %name, "no exit 5 s after SIGTERM; killing");
                    let _ = child.kill().await;
                }
            }
        }
    }
}

/// Send SIGTERM to a child process.
fn terminate(pid: u32) {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return;
    };
    // SAFETY: kill(2) takes plain integers; the pid is our own child's,
    // not yet reaped (try_wait said it is running).
    unsafe {
        libc::kill(pid, libc::SIGTERM);
    }
}

fn binary(dir: &Path, name: &str) -> Result<PathBuf, DemoError> {
    let p = dir.join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(DemoError::MissingBinary(p.display().to_string()))
    }
}

/// Seeds of the twin band printed after the demo.
const BAND_RUNS: u64 = 20;

/// RMS over `runs` seeds from `seed` of the twin's final error (x, y): the
/// band a streamed run of the same scenario falls in.
/// Metres in 9 columns, with the decimals that matter at their size.
fn m9(v: f64) -> String {
    format!("{:>9}", crate::eval::report::metres(v))
}

fn twin_band(s: &Scenario, seed: u64, runs: u64) -> (f64, f64) {
    let finals: Vec<(f64, f64)> = (seed..seed + runs)
        .map(|r| {
            let res = twin::run_once(s, r);
            (res.final_error_x_m, res.final_error_y_m)
        })
        .collect();
    let rms = |f: fn(&(f64, f64)) -> f64| (finals.iter().map(|e| f(e).powi(2)).sum::<f64>() / runs as f64).sqrt();
    (rms(|e| e.0), rms(|e| e.1))
}

/// Run the demo; see the module docs. Writes the live lines and the
/// summary to `out`.
///
/// # Errors
/// [`DemoError`]; the children are stopped in every case.
pub async fn run(
    cfg: DemoConfig,
    token: CancellationToken,
    out: &mut (dyn Write + Send),
) -> Result<DemoReport, DemoError> {
    if !(cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0) {
        return Err(DemoError::BadRate(cfg.rate_hz));
    }
    let mut common = vec![
        "--seed".to_string(),
        cfg.seed.to_string(),
        "--encoding".into(),
        cfg.format.to_string(),
    ];
    if let Some(f) = &cfg.scenario_file {
        common.extend(["--config".to_string(), f.display().to_string()]);
    }
    if let Some(dir) = &cfg.sigmf {
        let w = crate::service::sigmf_twin::write(
            &cfg.scenario,
            cfg.seed,
            dir,
            &crate::service::sigmf_twin::SigmfTwinConfig::default(),
        )
        .map_err(|e| DemoError::Sigmf(e.to_string()))?;
        writeln!(
            out,
            "wrote {} SigMF recordings ({} samples each) into {}",
            w.meta_files.len(),
            w.samples_per_receiver,
            dir.display()
        )?;
    }
    let mut launch = Launch {
        rx_bin: binary(&cfg.bin_dir, "emloc-rx")?,
        daemon_bin: binary(&cfg.bin_dir, "emloc-filterd")?,
        endpoint: transport::loopback_endpoint(free_port()?),
        common,
        children: Children { list: Vec::new() },
        cfg: &cfg,
    };
    let page = match &cfg.web {
        Some(w) => Some(start_page(&cfg, w, &launch.endpoint, &token, out).await?),
        None => None,
    };
    let streamed = launch.stream(&token, out).await;
    launch.children.stop().await;
    let report = streamed.and_then(|(estimates, seconds)| summarise(&cfg, estimates, seconds, out));
    if let (Some((url, server, stop)), Some(w)) = (page, &cfg.web) {
        if report.is_ok() && !token.is_cancelled() {
            writeln!(
                out,
                "the page stays up at {url} for {:.0} s more, with the run's last state (Ctrl-C stops it)",
                w.linger.as_secs_f64()
            )?;
            out.flush()?;
            tokio::select! {
                _ = token.cancelled() => {}
                _ = tokio::time::sleep(w.linger) => {}
            }
        }
        stop.cancel();
        match tokio::time::timeout(Duration::from_secs(10), server).await {
            Ok(Ok(Err(e))) => tracing::warn!(reason = %e, "the page server failed"),
            Ok(_) => {}
            Err(_) => tracing::warn!("the page server did not stop within 10 s"),
        }
    }
    report
}

/// Serve the demo's page: bind, connect a session to the demo's daemon,
/// print the URL. Returns the URL, the server task and its stop token.
async fn start_page(
    cfg: &DemoConfig,
    w: &DemoWeb,
    endpoint: &str,
    token: &CancellationToken,
    out: &mut (dyn Write + Send),
) -> Result<
    (
        String,
        tokio::task::JoinHandle<Result<(), crate::tools::web::WebError>>,
        CancellationToken,
    ),
    DemoError,
> {
    let listener = crate::tools::web::bind(&w.listen).await?;
    let url = listener
        .local_addr()
        .map_or_else(|_| w.listen.clone(), |a| format!("http://{a}/"));
    let session = transport::open(&ZenohOptions::loopback(endpoint), Role::Connector).await?;
    let web_cfg = crate::tools::web::WebConfig {
        info: Some(cfg.scenario.clone()),
        endpoints: endpoint.to_string(),
        ..Default::default()
    };
    let stop = token.child_token();
    let server = tokio::spawn(crate::tools::web::run(session, listener, web_cfg, stop.clone()));
    writeln!(out, "live page: {url}")?;
    out.flush()?;
    Ok((url, server, stop))
}

/// One run of the demo: where the binaries are, the endpoint, the flags
/// every child gets, and the children.
struct Launch<'a> {
    cfg: &'a DemoConfig,
    rx_bin: PathBuf,
    daemon_bin: PathBuf,
    endpoint: String,
    /// `--seed`, `--encoding` and `--config` for every child.
    common: Vec<String>,
    children: Children,
}

impl Launch<'_> {
    /// Start the daemon, connect, start the receivers, collect estimates
    /// up to the last step. Returns them and the seconds from the
    /// receivers' start.
    async fn stream(
        &mut self,
        token: &CancellationToken,
        out: &mut (dyn Write + Send),
    ) -> Result<(Vec<EstimateMsg>, f64), DemoError> {
        let mut args = vec!["--listen".to_string(), self.endpoint.clone()];
        args.extend(self.common.iter().cloned());
        let daemon_bin = self.daemon_bin.clone();
        self.children.spawn("emloc-filterd".into(), &daemon_bin, &args)?;
        let session = transport::open(&ZenohOptions::loopback(&self.endpoint), Role::Connector).await?;
        let result = self.watch(&session, token, out).await;
        transport::close(session).await;
        result
    }

    async fn watch(
        &mut self,
        session: &transport::Session,
        token: &CancellationToken,
        out: &mut (dyn Write + Send),
    ) -> Result<(Vec<EstimateMsg>, f64), DemoError> {
        let cfg = self.cfg;
        let s = &cfg.scenario;
        let topics = Topics::new(&s.name).map_err(TransportError::from)?;
        let sub = transport::subscribe(session, topics.estimate()).await?;
        if !transport::wait_for_peer(session, Duration::from_secs(15), token).await {
            if token.is_cancelled() {
                return Err(DemoError::Interrupted);
            }
            return Err(self
                .children
                .failed()
                .unwrap_or_else(|| DemoError::NoDaemon(self.endpoint.clone())));
        }
        let start = Instant::now();
        for (i, r) in s.receivers.iter().enumerate() {
            let mut args = vec![
                "--receiver".to_string(),
                r.id.clone(),
                "--connect".into(),
                self.endpoint.clone(),
                "--rate".into(),
                cfg.rate_hz.to_string(),
                "--steps".into(),
                cfg.steps.to_string(),
            ];
            if let Some(dir) = &cfg.sigmf {
                let meta = crate::service::sigmf_twin::meta_path(dir, &r.id);
                args.extend(["--sigmf".to_string(), meta.display().to_string()]);
                if i == 0 {
                    // the recording's truth is the scenario's here: score it
                    args.extend(["--truth".to_string(), "always".into()]);
                }
            }
            args.extend(self.common.iter().cloned());
            let rx_bin = self.rx_bin.clone();
            self.children.spawn(format!("emloc-rx {}", r.id), &rx_bin, &args)?;
        }
        let truth = s.truth();
        let budget = Duration::from_secs_f64(f64::from(cfg.steps) / cfg.rate_hz + 20.0);
        let deadline = tokio::time::Instant::now() + budget;
        let mut check = tokio::time::interval(Duration::from_millis(250));
        let mut estimates: Vec<EstimateMsg> = Vec::new();
        loop {
            tokio::select! {
                biased;
                _ = token.cancelled() => return Err(DemoError::Interrupted),
                _ = tokio::time::sleep_until(deadline) => {
                    return Err(DemoError::Timeout { seconds: budget.as_secs_f64(), got: estimates.len(), want: cfg.steps });
                }
                _ = check.tick() => {
                    if let Some(e) = self.children.failed() {
                        return Err(e);
                    }
                }
                r = sub.recv() => {
                    let Some(r) = r else { break };
                    let e: EstimateMsg = match r.decode() {
                        Ok(e) => e,
                        Err(err) => {
                            tracing::warn!(reason = %err, "undecodable estimate");
                            continue;
                        }
                    };
                    if cfg.live {
                        writeln!(out, "{}", format_estimate(&e, Some(truth.emitter.position_at(e.t_s))))?;
                        out.flush()?;
                    }
                    let done = e.seq >= u64::from(cfg.steps);
                    estimates.push(e);
                    if done {
                        break;
                    }
                }
            }
        }
        Ok((estimates, start.elapsed().as_secs_f64()))
    }
}

/// Score the streamed estimates against the truth and the offline twin,
/// and print the summary.
fn summarise(
    cfg: &DemoConfig,
    estimates: Vec<EstimateMsg>,
    seconds: f64,
    out: &mut (dyn Write + Send),
) -> Result<DemoReport, DemoError> {
    let s = &cfg.scenario;
    let mut s_n = s.clone();
    s_n.steps = cfg.steps;
    let streamed =
        crate::eval::metrics::score(&s_n, cfg.seed, estimates.iter().map(EstimateMsg::to_estimate).collect());
    // the same filter offline on the same data: the twin's samples, or the
    // tick samples of the recordings as emloc-rx reads them
    let offline = match &cfg.sigmf {
        None => twin::run_once(&s_n, cfg.seed),
        Some(dir) => {
            let data =
                crate::service::sigmf_twin::read_back(s, dir, cfg.steps, &crate::service::iq::IqConfig::default())
                    .map_err(|e| DemoError::Sigmf(e.to_string()))?;
            twin::run_on_data(&s_n, cfg.seed, &data)
        }
    };
    let mut max_rel: f64 = 0.0;
    for e in &estimates {
        if let Some(w) = offline.estimates.get((e.seq as usize).wrapping_sub(1)) {
            let scale = w.mean_m.iter().map(|v| v.abs()).fold(1.0, f64::max);
            for a in 0..3 {
                max_rel = max_rel.max((e.mean_m[a] - w.mean_m[a]).abs() / scale);
                let cscale = w.cov_m2[a][a].abs().max(1e-300);
                for b in 0..3 {
                    max_rel = max_rel.max((e.cov_m2[a][b] - w.cov_m2[a][b]).abs() / cscale);
                }
            }
        }
    }
    let last = |r: &crate::eval::metrics::RunResult| {
        (
            r.final_error_x_m,
            r.final_error_y_m,
            r.final_error_x_m.hypot(r.final_error_y_m),
        )
    };
    let (sx, sy, sd) = last(&streamed);
    let (tx, ty, td) = last(&offline);
    let method = serde_json::to_value(s.method())
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default();
    writeln!(
        out,
        "\ndemo: {} estimates in {:.1} s ({} receivers at {} Hz, seed {}, method {method}, {} particles)",
        estimates.len(),
        seconds,
        s.receivers.len(),
        cfg.rate_hz,
        cfg.seed,
        s.filter.particles
    )?;
    writeln!(
        out,
        "final error vs truth:        x {} m  y {} m  distance {} m",
        m9(sx),
        m9(sy),
        m9(sd)
    )?;
    // the bound of what the filter used at the end: the stage in force
    let (bound, what) = match estimates.last().and_then(|e| e.stage) {
        Some(st) => (crate::eval::crlb::stage_bound(&s_n, st), format!("stage {}", st.name())),
        None => (crate::eval::crlb::bound(&s_n), "the filter's likelihood".to_string()),
    };
    writeln!(
        out,
        "Cramér-Rao bound, last step: x {} m  y {} m  ({what})",
        m9(bound.x_m),
        m9(bound.y_m)
    )?;
    writeln!(
        out,
        "RMSE (Eq. 9), all steps:     x {:>9.1} m  y {:>9.1} m",
        streamed.rmse_x_m, streamed.rmse_y_m
    )?;
    writeln!(
        out,
        "{}x {} m  y {} m  distance {} m",
        if cfg.sigmf.is_some() {
            "offline, same tick samples:  "
        } else {
            "offline twin, same seed:     "
        },
        m9(tx),
        m9(ty),
        m9(td)
    )?;
    writeln!(
        out,
        "streamed vs twin estimates:  max relative difference {max_rel:.1e}"
    )?;
    let (bx, by) = twin_band(&s_n, cfg.seed, BAND_RUNS);
    writeln!(
        out,
        "offline twin, seeds {}..{}: final error RMS x {} m  y {} m",
        cfg.seed,
        cfg.seed + BAND_RUNS - 1,
        m9(bx),
        m9(by)
    )?;
    Ok(DemoReport {
        estimates,
        seconds,
        streamed,
        twin: offline,
        max_relative_difference: max_rel,
    })
}

/// `config/scenarios/iq.toml`: the scenario of `emloc demo --sigmf`.
const IQ_TOML: &str = include_str!("../../config/scenarios/iq.toml");

#[derive(Args)]
pub struct DemoArgs {
    /// Scenario file (TOML); default: the built-in paper scenario.
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    /// Steps each receiver publishes; default: the scenario's (paper: 100).
    #[arg(long, value_name = "N")]
    pub steps: Option<u32>,
    /// Samples per second per receiver (the paper's tick is 1 s).
    #[arg(long, value_name = "HZ", default_value_t = 4.0)]
    pub rate: f64,
    /// Run seed; default: the scenario's.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Encoding of every message.
    #[arg(long, value_enum, default_value_t = crate::tools::cli::EncodingArg::Bincode)]
    pub encoding: crate::tools::cli::EncodingArg,
    /// Print only the summary, not a line per estimate.
    #[arg(long)]
    pub quiet: bool,
    /// Also serve the live map page (emloc web) for this demo and print
    /// its URL; it stays up --web-linger-s after the run (Ctrl-C stops it).
    #[arg(long)]
    pub web: bool,
    /// The page's HTTP address with --web.
    #[arg(long, value_name = "ADDR", default_value = crate::tools::web::DEFAULT_LISTEN, requires = "web")]
    pub listen: String,
    /// Seconds the page stays up after the run, with --web.
    #[arg(long, value_name = "SECS", default_value_t = 300.0, requires = "web")]
    pub web_linger_s: f64,
    /// The real IQ path: write every receiver's SigMF recording into DIR
    /// (default: a new directory under the system's temp dir), then run each
    /// emloc-rx on its recording (--sigmf) instead of its simulator. Without
    /// --config the scenario is config/scenarios/iq.toml (built in).
    #[arg(long, value_name = "DIR", num_args = 0..=1)]
    pub sigmf: Option<Option<PathBuf>>,
}

/// `emloc demo`: the flags checked, the scenario loaded (the built-in IQ
/// one for --sigmf without --config), [`run`] until its end or Ctrl-C.
///
/// # Errors
/// A bad flag or scenario, a child that fails, a lost estimate.
pub fn command(a: DemoArgs) -> anyhow::Result<()> {
    crate::tools::cli::init_tracing("warn");
    let sigmf = a.sigmf.as_ref().map(|d| match d {
        None => std::env::temp_dir().join(format!("emloc-demo-sigmf-{}", std::process::id())),
        Some(d) => d.clone(),
    });
    let (scenario, scenario_file) = match (&sigmf, &a.config) {
        (Some(dir), None) => {
            // the built-in IQ scenario, written where the children read it
            let s = Scenario::from_toml_str(IQ_TOML, "the built-in iq scenario")?;
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let file = dir.join("iq.toml");
            std::fs::write(&file, IQ_TOML).with_context(|| format!("writing {}", file.display()))?;
            (s, Some(file))
        }
        _ => (
            crate::tools::cli::load_scenario_noted(a.config.as_ref())?,
            a.config.clone(),
        ),
    };
    anyhow::ensure!(a.steps != Some(0), "--steps must be at least 1");
    anyhow::ensure!(
        a.rate.is_finite() && a.rate > 0.0,
        "--rate must be finite and > 0, got {}",
        a.rate
    );
    let exe = std::env::current_exe().context("locating the emloc binary")?;
    let bin_dir = exe.parent().context("the emloc binary has no directory")?.to_path_buf();
    let cfg = DemoConfig {
        bin_dir,
        scenario_file,
        sigmf,
        steps: a.steps.unwrap_or(scenario.steps),
        seed: a.seed.unwrap_or(scenario.seed),
        scenario,
        rate_hz: a.rate,
        format: a.encoding.into(),
        live: !a.quiet,
        web: if a.web {
            Some(DemoWeb {
                listen: a.listen,
                linger: std::time::Duration::try_from_secs_f64(a.web_linger_s)
                    .context("--web-linger-s must be a number of seconds >= 0")?,
            })
        } else {
            None
        },
    };
    crate::tools::cli::until_signal(|token| async move {
        run(cfg, token, &mut std::io::stdout()).await?;
        Ok(())
    })
}
