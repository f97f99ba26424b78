//! `emloc`: the identical-twin experiment, the live demo, the estimate
//! watcher, the accuracy report, the benchmarks and a zenoh router.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use emloc::eval::twin;
use emloc::tools::cli::usage_error;

/// `config/scenarios/iq.toml`: the scenario of `emloc demo --sigmf`.
const IQ_TOML: &str = include_str!("../config/scenarios/iq.toml");
use emloc::model::scenario::{LikelihoodKind, MethodKind, MotionKind, Scenario, ScenarioError};

#[derive(Parser)]
#[command(
    name = "emloc",
    version,
    about = "Locate a radio emitter from the samples of moving receivers (particle filter, offline or over zenoh)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the paper's identical-twin experiment (Sect. 5) and score it (Eq. 9).
    ///
    /// Simulates the truth of the scenario, adds the noise of Sect. 5.1, runs
    /// the filter and prints RMSE over all steps, over the second half, and
    /// the final error (mean / RMS over runs). Run r uses seed + r.
    Twin(TwinArgs),
    /// Benchmark the filter's inner loop against a scalar reference.
    ///
    /// Prints, for 1e3..1e6 particles, 4 receivers, the complex and the
    /// amplitude likelihood and 1 and 2 threads, the median time of the
    /// likelihood pass, of a whole step of Algorithm 1, and of a plain scalar
    /// loop (libm sin_cos) measured in the same run.
    Bench(BenchArgs),
    /// Regenerate docs/ACCURACY.md: every method on five geometries against
    /// the Cramér-Rao bound and the classical baselines, with plots.
    ///
    /// Run from the repository root (it reads config/ and writes docs/).
    Report(ReportArgs),
    /// Print live estimates published by emloc-filterd.
    ///
    /// Subscribes to emloc/v1/<scenario>/estimate (every scenario by default;
    /// --scenario NAME, or the name in --config FILE) and prints one line per
    /// estimate, with the error against the truth topic when a receiver
    /// publishes it; --json prints each estimate message as one JSON object
    /// per line (fields: docs/WIRE.md). On stderr it says whether it reached
    /// a peer and whether a daemon answers; no peer within --wait-s is an
    /// error naming the endpoints tried (exit 1).
    Watch(WatchArgs),
    /// Run the streaming service on loopback and score it.
    ///
    /// Launches one emloc-filterd and one emloc-rx per receiver (the paper
    /// scenario: four) as child processes, shows the live estimates and ends
    /// with the error against the truth next to the offline twin's for the
    /// same seed. About 30 s with the defaults; Ctrl-C stops the children.
    Demo(DemoArgs),
    /// Load-test emloc-filterd as a child process on loopback.
    ///
    /// Generates N receivers around the paper's emitter, publishes their
    /// samples from one process tick by tick (at --rate, or as fast as the
    /// daemon takes them) for a fixed time, and reports samples published /
    /// used / not used, the rate assimilated, estimate latency (last sample of
    /// a tick to its estimate, p50/p99/max) and the daemon's RSS at start,
    /// end and peak. The soak: --receivers 32 --rate 50 --duration-s 30.
    /// --mode suite runs what emloc bench reports.
    Loadtest(emloc::tools::loadtest::LoadtestArgs),
    /// Record a scenario's samples, estimates, truth and health to an MCAP file.
    ///
    /// Subscribes to emloc/v1/<scenario>/** (every scenario by default) and
    /// stores each payload exactly as it arrived, one channel per topic, log
    /// time = arrival time (ns since the Unix epoch). With --config the
    /// scenario file is stored too. It writes FILE.partial; Ctrl-C, SIGTERM,
    /// --estimates N or --duration-s T finish it and rename it to FILE, so a
    /// recorder that fails never truncates an existing FILE, and one that is
    /// killed leaves a FILE.partial that reads up to its last whole record.
    /// The mcap CLI and Foxglove open it (docs/RECORDING.md).
    Record(emloc::tools::record::RecordArgs),
    /// Publish the samples of a recording to a daemon again.
    ///
    /// On the keys they were recorded on (or --scenario NAME), in recorded
    /// order and encoding, as fast as possible (default) or at the recorded
    /// pace times --speed. A daemon with the recording's seed then publishes
    /// the recorded estimates byte for byte. Ends with the daemon's counters.
    Replay(emloc::tools::record::ReplayArgs),
    /// Export estimates (points, 2-sigma ellipses) and receiver tracks as
    /// GeoJSON, KML, CSV or GPX.
    ///
    /// From a recording, or --live from a running daemon (written after
    /// --count N estimates, --timeout-s, or Ctrl-C). GeoJSON, KML and GPX
    /// need the scenario's geodetic origin (from the recording's scenario or
    /// --config); GeoJSON and KML take --local for planar metres instead.
    /// CSV: one row per estimate with the full covariance (header in
    /// docs/RECORDING.md). GPX (for handheld GNSS units): each receiver's
    /// track, the estimates as a track, and waypoints (--waypoints).
    Export(emloc::tools::export::ExportArgs),
    /// Serve a live map page of the streaming service (docs/WEB.md).
    ///
    /// Subscribes to the emloc topics (every scenario, or the one of
    /// --scenario / --config) and serves one page, built into the binary,
    /// that updates live over Server-Sent Events: the receivers and their
    /// tracks, the particle cloud, the estimate with its 1- and 2-sigma
    /// ellipses, the truth when a receiver publishes it, stage, ESS,
    /// status, per-receiver health, the error against the truth and the
    /// Cramér-Rao bound, and a scale bar. Open the printed URL; pan with
    /// the mouse, zoom with the wheel, F fits. Several browsers may watch
    /// at once; pages reconnect by themselves, and a restarted daemon is
    /// picked up again. Ctrl-C stops.
    Web(emloc::tools::web::WebArgs),
    /// Send live estimates to TAK as Cursor-on-Target events (docs/TAK.md).
    ///
    /// Subscribes to the estimates of the scenarios of --config (each needs
    /// a geodetic origin) and sends one CoT XML event per estimate to --cot
    /// udp://HOST:PORT (a datagram each; multicast works) or tcp://HOST:PORT
    /// (a TAK Server's CoT input; reconnects with backoff, a bounded queue
    /// in between). One marker per scenario (uid PREFIX-<scenario>), at the
    /// estimate's latitude and longitude, with ce / le from its covariance
    /// and the 2-sigma error ellipse. A bad --cot, a scenario without an
    /// origin or a TCP server that cannot be reached at start: one line,
    /// exit 2. Ctrl-C stops.
    Tak(emloc::tools::tak::TakArgs),
    /// Run a zenoh router, for a deployment over several hosts (docs/DEPLOY.md).
    ///
    /// The zenoh router of the zenoh crate, in this binary: no separate
    /// zenoh install. Receivers, daemons and watchers connect to it as
    /// clients (--mode client --connect tcp/<host>:7447). Routers joined by
    /// --connect form a mesh: a client of any router reaches every other
    /// router's clients; each router retries its --connect endpoints until
    /// they answer, so routers may start in any order. Loopback only by
    /// default (tcp/127.0.0.1:7447); multicast scouting is off. Prints where
    /// it listens and whom it connects to, then logs each router and peer
    /// that links up or goes away (RUST_LOG=warn silences that). Ctrl-C or
    /// SIGTERM stops it.
    Router(emloc::tools::router::RouterArgs),
    /// Start a scenario on a running emloc-filterd, without a restart.
    ///
    /// Validates FILE here first (exit 2 when it is not a valid scenario),
    /// then sends its text with a zenoh get on
    /// emloc/v1/<scenario>/declare to the nearest daemon started with
    /// --accept-declare. Prints the daemon's reply: one JSON line (scenario,
    /// seed, particles, keys) on stdout when the scenario runs (again
    /// declaring the same document is not an error); the daemon's message
    /// and exit 1 when it refuses (an invalid document, another document
    /// under that name, its --max-scenarios reached), or when no daemon
    /// answers within --timeout-s (docs/WIRE.md, docs/OPERATIONS.md).
    Declare(emloc::tools::declare::DeclareArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum LikelihoodArg {
    Complex,
    Amplitude,
}

#[derive(Clone, Copy, ValueEnum)]
enum MethodArg {
    Paper,
    Sir,
    LiuWest,
    ResampleMove,
}

impl From<MethodArg> for MethodKind {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Paper => MethodKind::Paper,
            MethodArg::Sir => MethodKind::Sir,
            MethodArg::LiuWest => MethodKind::LiuWest,
            MethodArg::ResampleMove => MethodKind::ResampleMove,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum MotionArg {
    Static,
    RandomWalk,
    ConstantVelocity,
}

impl From<MotionArg> for MotionKind {
    fn from(m: MotionArg) -> Self {
        match m {
            MotionArg::Static => MotionKind::Static,
            MotionArg::RandomWalk => MotionKind::RandomWalk,
            MotionArg::ConstantVelocity => MotionKind::ConstantVelocity,
        }
    }
}

/// A name as the command line spells it: `resample-move`.
fn flag_value(name: &str) -> String {
    name.replace('_', "-")
}

#[derive(Args)]
struct ReportArgs {
    /// Seeds per method on the other scenarios.
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// Seeds per method on the paper scenario.
    #[arg(long, default_value_t = 100)]
    paper_runs: usize,
    /// Where to write the report (plots go to a folder beside it).
    #[arg(long, default_value = "docs/ACCURACY.md")]
    out: PathBuf,
    /// Seeds per point of the receiver-position-error study.
    #[arg(long, default_value_t = 10)]
    position_runs: usize,
    /// Leave out the phase section (the phase stages on every case and the
    /// position-error study, most of the report's time).
    #[arg(long)]
    no_phase: bool,
    /// Redraw the plots from the data the last full run kept beside them
    /// (<out folder>/plots.json), without rerunning the experiments; the
    /// Markdown is left as it is.
    #[arg(long)]
    replot: bool,
}

#[derive(Args)]
struct BenchArgs {
    /// Shorter measurements (under a minute in all).
    #[arg(long)]
    quick: bool,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Particle counts to measure (comma-separated); default 1e3,1e4,1e5,1e6.
    #[arg(long, value_delimiter = ',')]
    sizes: Option<Vec<usize>>,
    /// Also write the report as Markdown to this file (docs/PERFORMANCE.md).
    #[arg(long)]
    write_doc: Option<PathBuf>,
    /// Only the in-process filter rows (paper and default methods): no
    /// phase-stage table, no daemon processes (latency, rate, memory).
    #[arg(long)]
    filter_only: bool,
    /// Thread counts for the rows (comma-separated); default 1,2.
    #[arg(long, value_delimiter = ',')]
    threads: Option<Vec<usize>>,
}

#[derive(Args)]
struct TwinArgs {
    /// Scenario file (TOML); default: the built-in paper scenario.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Number of runs (seeds seed, seed+1, ...).
    #[arg(long, default_value_t = 1)]
    runs: usize,
    /// Base seed (overrides the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// Number of particles (overrides filter.particles).
    #[arg(long)]
    particles: Option<usize>,
    /// Likelihood (overrides filter.likelihood).
    #[arg(long, value_enum)]
    likelihood: Option<LikelihoodArg>,
    /// Method (overrides filter.method). Without --motion the motion stays
    /// the scenario's if its file names one, else becomes the method's
    /// default (random-walk for paper, static for the others); a note on
    /// stderr says when that is not the motion the scenario ran.
    #[arg(long, value_enum)]
    method: Option<MethodArg>,
    /// Motion model (overrides filter.motion). Without --method the method
    /// stays the scenario's if its file names one, else becomes the
    /// motion's default (sir for random-walk, resample-move otherwise).
    #[arg(long, value_enum)]
    motion: Option<MotionArg>,
    /// With the complex likelihood, use the samples' phase (true) or only
    /// their modulus (false); overrides filter.use_phase. Default: true for
    /// resample_move (the phase stages, docs/MODEL.md) and paper (Eq. 8 as
    /// written), false for sir and liu_west.
    #[arg(long, value_name = "BOOL")]
    use_phase: Option<bool>,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Skip the classical baselines (RSS least squares, ML grid) on the same data.
    #[arg(long)]
    no_baselines: bool,
    /// Also write run 0 (seed --seed, or the scenario's) to this MCAP file in
    /// the layout of emloc record (JSON payloads, log time = simulated
    /// time), for emloc replay and emloc export. Only with --runs 1.
    #[arg(long, value_name = "FILE")]
    record: Option<PathBuf>,
    /// Write the paper's figures of the first run (the base seed) into DIR,
    /// each as PNG and SVG: fig2_initial (the initial cloud and the truth),
    /// fig3_resampling (the weighted cloud before and after resampling at
    /// --plot-step), fig4_estimate (x and y against time, truth, 2-sigma band).
    #[arg(long, value_name = "DIR")]
    plot: Option<PathBuf>,
    /// The step of Fig. 3 (1-based); default: the paper's t = 6 s (step 6 at
    /// dt_s = 1), or the last step of a shorter run.
    #[arg(long, value_name = "K", requires = "plot")]
    plot_step: Option<u64>,
    /// Also write run 0's receivers as SigMF IQ recordings into DIR
    /// (DIR/<receiver>.sigmf-meta and .sigmf-data): the physical phase model
    /// with the scenario's nuisances, one capture per tick (docs/SIGNALS.md),
    /// for emloc-rx --sigmf. Only with --runs 1.
    #[arg(long, value_name = "DIR")]
    sigmf: Option<PathBuf>,
    /// The recordings' sample rate, S/s.
    #[arg(long, value_name = "HZ", default_value_t = 48_000.0, requires = "sigmf")]
    sigmf_rate: f64,
    /// The recordings' core:datatype: cf32_le, ci16_le, ci8, cu8, ...
    #[arg(long, value_name = "TYPE", default_value = "cf32_le", requires = "sigmf")]
    sigmf_datatype: String,
    /// The IQ window about each tick, s (the receiver integrates the same).
    #[arg(long, value_name = "SECS", default_value_t = 0.02, requires = "sigmf")]
    integration_s: f64,
    /// Data units per model unit.
    #[arg(long, value_name = "X", default_value_t = 1.0, requires = "sigmf")]
    iq_scale: f64,
    /// UTC of the scenario's t = 0 (RFC 3339).
    #[arg(long, value_name = "TIME", default_value = emloc::service::sigmf_twin::DEFAULT_EPOCH, requires = "sigmf")]
    epoch: String,
}

/// The scenario file, or the built-in paper scenario, with a note on
/// stderr for each key it sets that the filter does not use.
fn load_scenario(path: Option<&PathBuf>) -> Result<Scenario> {
    let s = emloc::tools::cli::load_scenario(path.map(|p| p.as_path()))?;
    for note in emloc::tools::cli::scenario_notes(&s, path.map(|p| p.as_path())) {
        eprintln!("{note}");
    }
    Ok(s)
}

/// Apply flag overrides and validate by the file's rules, so a bad
/// combination gets the same one-line error as a bad file (origin: the
/// file "with" the flags). Returns the notes to print: a motion or method
/// that a --method or --motion implies and that differs from the one the
/// scenario ran, and keys of the file that the overrides leave unused.
fn apply_overrides(file: &Scenario, origin: &str, a: &TwinArgs) -> Result<(Scenario, Vec<String>)> {
    let mut s = file.clone();
    let mut flags = Vec::new();
    if let Some(seed) = a.seed {
        s.seed = seed;
        flags.push(format!("--seed {seed}"));
    }
    if let Some(n) = a.particles {
        s.filter.particles = n;
        flags.push(format!("--particles {n}"));
    }
    if let Some(l) = a.likelihood {
        s.filter.likelihood = match l {
            LikelihoodArg::Complex => LikelihoodKind::Complex,
            LikelihoodArg::Amplitude => LikelihoodKind::Amplitude,
        };
        flags.push(format!(
            "--likelihood {}",
            flag_value(&twin::serde_name(&s.filter.likelihood))
        ));
    }
    if let Some(m) = a.method {
        // the file's motion, if it names one, stays; else the method's default
        s.filter.method = Some(m.into());
        flags.push(format!("--method {}", flag_value(MethodKind::from(m).as_str())));
    }
    if let Some(m) = a.motion {
        s.filter.motion = Some(m.into());
        flags.push(format!("--motion {}", flag_value(MotionKind::from(m).as_str())));
    }
    if let Some(p) = a.use_phase {
        s.filter.use_phase = Some(p);
        flags.push(format!("--use-phase {p}"));
    }
    if flags.is_empty() {
        return Ok((s, Vec::new()));
    }
    let origin = format!("{origin} with {}", flags.join(" "));
    s.validate_values(&origin)?;
    let mut notes = Vec::new();
    let (before, after) = ((file.method(), file.motion()), (s.method(), s.motion()));
    let ran = |what: &str, name: &str, stated: bool, default_of: &str| {
        if stated {
            format!("the scenario ran {what} {name}, as its file says")
        } else {
            format!("the scenario ran {what} {name}, the default of {default_of}")
        }
    };
    if a.motion.is_none() && after.1 != before.1 {
        notes.push(format!(
            "note: --method {} runs motion {}, the default of {}; {} (--motion {} keeps it)",
            flag_value(after.0.as_str()),
            after.1.as_str(),
            after.0.as_str(),
            ran(
                "motion",
                before.1.as_str(),
                file.filter.motion.is_some(),
                before.0.as_str()
            ),
            flag_value(before.1.as_str()),
        ));
    }
    if a.method.is_none() && after.0 != before.0 {
        notes.push(format!(
            "note: --motion {} runs method {}, the default of {}; {}",
            flag_value(after.1.as_str()),
            after.0.as_str(),
            after.1.as_str(),
            ran(
                "method",
                before.0.as_str(),
                file.filter.method.is_some(),
                before.1.as_str()
            ),
        ));
    }
    let unused_before = file.unused_keys();
    for u in s.unused_keys() {
        if unused_before.iter().any(|b| b.field == u.field) {
            continue; // noted when the file was read
        }
        let asked = match u.field {
            "filter.use_phase" => a.use_phase.is_some(),
            "filter.motion" => a.motion.is_some(),
            _ => false,
        };
        if u.error && asked {
            return Err(ScenarioError::Invalid {
                origin,
                field: u.field.to_string(),
                message: u.message,
            }
            .into());
        }
        notes.push(format!("note: {origin}: {u}"));
    }
    Ok((s, notes))
}

fn twin_cmd(a: TwinArgs) -> Result<()> {
    anyhow::ensure!(a.runs >= 1, "--runs must be at least 1");
    let file = load_scenario(a.config.as_ref())?;
    let origin = a
        .config
        .as_ref()
        .map_or("the built-in paper scenario".to_string(), |p| p.display().to_string());
    let (s, notes) = apply_overrides(&file, &origin, &a)?;
    for note in notes {
        eprintln!("{note}");
    }
    let plot_step = a
        .plot_step
        .unwrap_or_else(|| emloc::eval::figures::default_plot_step(&s));
    anyhow::ensure!(
        (1..=u64::from(s.steps)).contains(&plot_step),
        "--plot-step {plot_step} is outside the scenario's steps 1..={}",
        s.steps
    );
    let bar = indicatif::ProgressBar::new(a.runs as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} runs, {elapsed}")
            .expect("valid template"),
    );
    bar.set_prefix(format!("twin {}", s.name));
    anyhow::ensure!(
        a.record.is_none() || a.runs == 1,
        "--record writes one run: use it with --runs 1 (got --runs {})",
        a.runs
    );
    anyhow::ensure!(
        a.sigmf.is_none() || a.runs == 1,
        "--sigmf writes one run: use it with --runs 1 (got --runs {})",
        a.runs
    );
    let sigmf_cfg = match &a.sigmf {
        Some(_) => Some(emloc::service::sigmf_twin::SigmfTwinConfig {
            sample_rate_hz: a.sigmf_rate,
            datatype: emloc::service::sigmf::DataType::parse(&a.sigmf_datatype)
                .map_err(|why| usage_error(format!("--sigmf-datatype {:?}: {why}", a.sigmf_datatype)))?,
            integration_s: a.integration_s,
            iq_scale: a.iq_scale,
            epoch: emloc::service::track::Epoch::parse(&a.epoch)
                .ok_or_else(|| usage_error(format!("--epoch {:?} is not an RFC 3339 time", a.epoch)))?,
        }),
        None => None,
    };
    let report = twin::run_twin_with(&s, a.runs, !a.no_baselines, &|_| bar.inc(1));
    bar.finish_and_clear();
    if let (Some(dir), Some(cfg)) = (&a.sigmf, &sigmf_cfg) {
        let w = emloc::service::sigmf_twin::write(&s, s.seed, dir, cfg)
            .map_err(|e| usage_error(e.to_string()))
            .with_context(|| format!("writing SigMF recordings into {}", dir.display()))?;
        eprintln!(
            "wrote {} SigMF recordings ({} samples each, {}) into {}{}",
            w.meta_files.len(),
            w.samples_per_receiver,
            cfg.datatype.name(),
            dir.display(),
            if w.clipped > 0 {
                format!("; {} values clipped: lower --iq-scale", w.clipped)
            } else {
                String::new()
            }
        );
    }
    if let Some(path) = &a.record {
        let rec = emloc::service::recording::record_twin(&s, s.seed, emloc::service::wire::Format::Json, path)?;
        eprintln!(
            "recorded run 0 ({} messages; {}) to {}",
            rec.messages,
            emloc::tools::record::location_fix_note(rec.location_fixes),
            path.display()
        );
    }
    if a.json {
        println!("{}", serde_json::to_string(&report).context("serialising the report")?);
    } else {
        println!(
            "scenario {}: method {}, motion {}, likelihood {}, {} particles, {} steps, {} runs ({:.2} s)",
            report.scenario,
            report.method,
            report.motion,
            if report.crlb_with_phase_m.is_some() {
                format!("{} (modulus only)", report.likelihood)
            } else {
                report.likelihood.clone()
            },
            report.particles,
            report.steps,
            report.runs,
            report.seconds
        );
        let m = emloc::eval::report::metres;
        let row = |name: &str, x: f64, y: f64| println!("{:<28} {:>12} {:>12}", name, m(x), m(y));
        println!("{:<28} {:>12} {:>12}", "", "x (m)", "y (m)");
        row("RMSE, all steps (mean)", report.rmse_x_m, report.rmse_y_m);
        row("  std over runs", report.rmse_x_m_std, report.rmse_y_m_std);
        row("RMSE, second half", report.rmse_x_m_last50, report.rmse_y_m_last50);
        row("final error (RMS)", report.final_error_x_m, report.final_error_y_m);
        if let Some(v) = report.rmse_velocity_mps {
            println!("{:<28} {:>12.2} m/s", "velocity RMSE", v);
        }
        for st in &report.stages {
            println!(
                "{:<28} {:>12} {:>12}   (in force {:.1} steps per run; last stage of {} runs)",
                format!("bound, {}", st.name),
                m(st.crlb_x_m),
                m(st.crlb_y_m),
                st.steps_in_force,
                st.final_in_runs
            );
        }
        row("Cramér-Rao bound, last step", report.crlb_x_m, report.crlb_y_m);
        println!(
            "{:<28} {:>12.2} {:>12.2}",
            "final error / bound", report.final_over_crlb[0], report.final_over_crlb[1]
        );
        if let Some([bx, by]) = report.crlb_with_phase_m {
            println!(
                "{:<28} {:>12.3} {:>12.3}   (phase not used: filter.use_phase = false; the bound above is the modulus')",
                "bound with the phase", bx, by
            );
        }
        if let Some(b) = &report.baselines {
            for (name, v) in [
                ("RSS LS per snapshot", &b.rss_ls_snapshot),
                ("RSS LS stacked", &b.rss_ls_stacked),
                ("ML grid search", &b.ml_grid),
            ] {
                println!(
                    "{:<28} {:>12.1} {:>12.1}   (RMSE all steps; final {:.1} / {:.1})",
                    name, v.rmse_x_m, v.rmse_y_m, v.final_error_x_m, v.final_error_y_m
                );
            }
        }
        println!(
            "mean ESS {:.1} of {}; collapsed steps per run {:.1}",
            report.ess_mean, report.particles, report.collapsed_steps_mean
        );
        if s == Scenario::paper() {
            println!("paper (one run, Sect. 5.3): RMSE_x 987.76 m, RMSE_y 6476 m");
        }
    }
    if let Some(dir) = &a.plot {
        let c = emloc::eval::figures::capture(&s, s.seed, plot_step)?;
        for f in emloc::eval::figures::write_all(&c, dir)? {
            eprintln!("wrote {}", f.display());
        }
    }
    Ok(())
}

fn report_cmd(a: ReportArgs) -> Result<()> {
    anyhow::ensure!(
        a.runs >= 2 && a.paper_runs >= 2,
        "--runs and --paper-runs must be at least 2"
    );
    let dir = a.out.with_extension("");
    if a.replot {
        let data = emloc::eval::report::read_plots(&dir)?;
        for f in emloc::eval::report::write_plots(&dir, &data)? {
            eprintln!("wrote {}", f.display());
        }
        return Ok(());
    }
    let cases = emloc::eval::report::cases(std::path::Path::new("."), a.runs, a.paper_runs)
        .context("reading the report's scenarios (run from the repository root)")?;
    let results = emloc::eval::report::run(&cases, &|line| eprintln!("{line}"))?;
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut plots = Vec::new();
    let mut data = emloc::eval::report::PlotData {
        cases: Vec::new(),
        position: None,
    };
    for (ci, outs) in &results {
        let file = dir.join(format!("{}.svg", cases[*ci].label));
        data.cases.push(emloc::eval::report::case_plot(cases[*ci].label, outs));
        let rel = file
            .strip_prefix(a.out.parent().unwrap_or(std::path::Path::new(".")))
            .unwrap_or(&file);
        plots.push(rel.display().to_string());
    }
    let mut command = "cargo run --release -- report".to_string();
    if a.runs != 20 || a.paper_runs != 100 {
        command.push_str(&format!(" --runs {} --paper-runs {}", a.runs, a.paper_runs));
    }
    if a.position_runs != 10 {
        command.push_str(&format!(" --position-runs {}", a.position_runs));
    }
    let mut md = emloc::eval::report::markdown(&cases, &results, &plots, &command);
    if !a.no_phase {
        let rows = emloc::eval::report::run_phase(&cases, a.runs, &|line| eprintln!("{line}"))?;
        let study =
            emloc::eval::report::run_position_study(&cases[0].scenario, a.position_runs, &|line| eprintln!("{line}"))?;
        let file = dir.join("position_error.svg");
        data.position = Some(emloc::eval::report::position_plot(&study));
        let rel = file
            .strip_prefix(a.out.parent().unwrap_or(std::path::Path::new(".")))
            .unwrap_or(&file);
        md.push_str(&emloc::eval::report::phase_markdown(
            &rows,
            &study,
            &rel.display().to_string(),
        ));
    }
    emloc::eval::report::write_plots(&dir, &data)?;
    if let Ok(old) = std::fs::read_to_string(&a.out) {
        keep_hand_written(&old, &mut md);
    }
    std::fs::write(&a.out, &md).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

/// The line from which the report's file is written by hand (the realistic
/// errors study, from scripts/realistic_study.py): kept as it is when the
/// report regenerates the rest.
const HAND_WRITTEN: &str = "<!-- emloc report keeps what follows as it is -->";

/// Append to the regenerated `md` what `old` holds from [`HAND_WRITTEN`] on.
fn keep_hand_written(old: &str, md: &mut String) {
    if let Some(i) = old.find(HAND_WRITTEN) {
        if !md.ends_with("\n\n") {
            md.push('\n');
        }
        md.push_str(&old[i..]);
    }
}

fn bench_cmd(a: BenchArgs) -> Result<()> {
    let mut opts = if a.quick {
        emloc::tools::bench::BenchOptions::quick()
    } else {
        emloc::tools::bench::BenchOptions::full()
    };
    if let Some(sizes) = a.sizes {
        anyhow::ensure!(
            sizes.iter().all(|&n| (2..=50_000_000).contains(&n)),
            "--sizes must be in 2..=50000000"
        );
        opts.sizes = sizes;
    }
    if let Some(threads) = a.threads {
        anyhow::ensure!(
            threads.iter().all(|&t| (1..=1024).contains(&t)),
            "--threads must be in 1..=1024"
        );
        opts.threads = threads;
    }
    if a.filter_only {
        opts.phase = false;
        opts.processes = None;
    }
    let json = a.json;
    if !json {
        println!(
            "{:>7} {:>9} {:>10} {:>3} {:>10} {:>10} {:>11} {:>12} {:>12} {:>9}",
            "method",
            "particles",
            "likelihood",
            "thr",
            "pass_ms",
            "step_ms",
            "run_step_ms",
            "scalar_ms",
            "evals/s",
            "scalar/step"
        );
    }
    let report = emloc::tools::bench::run(&opts, &|r| {
        let line = format!(
            "{:>7} {:>9} {:>10} {:>3} {:>10.3} {:>10.3} {:>11} {:>12.3} {:>12.3e} {:>9.1}x",
            r.method,
            r.particles,
            r.likelihood,
            r.threads,
            r.pass_ms,
            r.step_ms,
            r.run_step_ms.map_or("-".to_string(), |v| format!("{v:.3}")),
            r.scalar_pass_ms,
            r.evals_per_s,
            r.step_speedup_vs_scalar_pass
        );
        if json {
            eprintln!("{line}")
        } else {
            println!("{line}")
        }
    });
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "machine: {} ({} cores, kernels: {})",
            report.machine.cpu, report.machine.cores, report.machine.simd
        );
        println!("1 and 2 threads give identical estimates: {}", report.threads_identical);
        for p in &report.phase {
            println!(
                "phase stages: {} particles, {}: {:.2} ms/step against {:.2} modulus only ({:.1}x), final stage {}",
                p.particles,
                p.nuisances,
                p.step_ms,
                p.modulus_step_ms,
                p.step_ms / p.modulus_step_ms,
                p.final_stage
            );
        }
        for c in &report.check {
            println!(
                "self-check: {} particles, {}: {:.3} ms/step checked, {:.3} unchecked ({:.2}x, {} runs each)",
                c.particles,
                c.data,
                c.step_ms,
                c.unchecked_step_ms,
                c.step_ms / c.unchecked_step_ms,
                c.runs
            );
        }
    }
    if let Some(path) = a.write_doc {
        std::fs::write(&path, emloc::tools::bench::markdown(&report))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

#[derive(Args)]
struct WatchArgs {
    /// Scenario to watch; default: every scenario.
    #[arg(long)]
    scenario: Option<String>,
    /// Scenario file (TOML): watch the scenario it names (its name gives
    /// the topics). Not with --scenario; default: every scenario.
    #[arg(long, short, conflicts_with = "scenario")]
    config: Option<PathBuf>,
    /// Accepted, like every process's --seed, and checked; it changes
    /// nothing here: the watcher simulates and filters nothing (the seeds
    /// of the daemon and the receivers make the estimates).
    #[arg(long, value_name = "S")]
    seed: Option<u64>,
    /// Seconds to wait for a zenoh peer (the daemon, or a router) before
    /// failing with an error that names the endpoints tried.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    wait_s: f64,
    /// Print each estimate as one JSON object per line (docs/WIRE.md).
    #[arg(long)]
    json: bool,
    /// Exit after N estimates.
    #[arg(long, value_name = "N")]
    count: Option<u64>,
    /// Exit after T seconds; an error if --count was given and not reached.
    #[arg(long, value_name = "T")]
    timeout_s: Option<f64>,
    #[command(flatten)]
    zenoh: emloc::tools::cli::ZenohArgs,
}

#[derive(Args)]
struct DemoArgs {
    /// Scenario file (TOML); default: the built-in paper scenario.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Steps each receiver publishes; default: the scenario's (paper: 100).
    #[arg(long, value_name = "N")]
    steps: Option<u32>,
    /// Samples per second per receiver (the paper's tick is 1 s).
    #[arg(long, value_name = "HZ", default_value_t = 4.0)]
    rate: f64,
    /// Run seed; default: the scenario's.
    #[arg(long)]
    seed: Option<u64>,
    /// Encoding of every message.
    #[arg(long, value_enum, default_value_t = emloc::tools::cli::EncodingArg::Bincode)]
    encoding: emloc::tools::cli::EncodingArg,
    /// Print only the summary, not a line per estimate.
    #[arg(long)]
    quiet: bool,
    /// Also serve the live map page (emloc web) for this demo and print
    /// its URL; it stays up --web-linger-s after the run (Ctrl-C stops it).
    #[arg(long)]
    web: bool,
    /// The page's HTTP address with --web.
    #[arg(long, value_name = "ADDR", default_value = emloc::tools::web::DEFAULT_LISTEN, requires = "web")]
    listen: String,
    /// Seconds the page stays up after the run, with --web.
    #[arg(long, value_name = "SECS", default_value_t = 300.0, requires = "web")]
    web_linger_s: f64,
    /// The real IQ path: write every receiver's SigMF recording into DIR
    /// (default: a new directory under the system's temp dir), then run each
    /// emloc-rx on its recording (--sigmf) instead of its simulator. Without
    /// --config the scenario is config/scenarios/iq.toml (built in).
    #[arg(long, value_name = "DIR", num_args = 0..=1)]
    sigmf: Option<Option<PathBuf>>,
}

fn watch_cmd(a: WatchArgs) -> Result<()> {
    emloc::tools::cli::init_tracing("warn");
    let timeout = a
        .timeout_s
        .map(std::time::Duration::try_from_secs_f64)
        .transpose()
        .context("--timeout-s must be a number of seconds >= 0")?;
    let wait_for_peer =
        std::time::Duration::try_from_secs_f64(a.wait_s).context("--wait-s must be a number of seconds >= 0")?;
    let scenario = match &a.config {
        Some(_) => Some(load_scenario(a.config.as_ref())?.name),
        None => a.scenario,
    };
    let _ = a.seed; // accepted for uniformity (see its --help)
    let cfg = emloc::service::watch::WatchConfig {
        scenario,
        json: a.json,
        count: a.count,
        timeout,
        wait_for_peer,
        endpoints: a.zenoh.connect_description(),
    };
    emloc::tools::cli::networked(
        &a.zenoh,
        emloc::service::transport::Role::Connector,
        |session, token| async move {
            emloc::service::watch::run(session, cfg, token, &mut std::io::stdout(), &mut std::io::stderr()).await?;
            Ok(())
        },
    )
}

fn demo_cmd(a: DemoArgs) -> Result<()> {
    emloc::tools::cli::init_tracing("warn");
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
        _ => (load_scenario(a.config.as_ref())?, a.config.clone()),
    };
    anyhow::ensure!(a.steps != Some(0), "--steps must be at least 1");
    anyhow::ensure!(
        a.rate.is_finite() && a.rate > 0.0,
        "--rate must be finite and > 0, got {}",
        a.rate
    );
    let exe = std::env::current_exe().context("locating the emloc binary")?;
    let bin_dir = exe.parent().context("the emloc binary has no directory")?.to_path_buf();
    let cfg = emloc::tools::demo::DemoConfig {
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
            Some(emloc::tools::demo::DemoWeb {
                listen: a.listen,
                linger: std::time::Duration::try_from_secs_f64(a.web_linger_s)
                    .context("--web-linger-s must be a number of seconds >= 0")?,
            })
        } else {
            None
        },
    };
    emloc::tools::cli::until_signal(|token| async move {
        emloc::tools::demo::run(cfg, token, &mut std::io::stdout()).await?;
        Ok(())
    })
}

fn loadtest_cmd(a: emloc::tools::loadtest::LoadtestArgs) -> Result<()> {
    emloc::tools::cli::init_tracing("warn");
    let exe = std::env::current_exe().context("locating the emloc binary")?;
    let bin_dir = exe.parent().context("the emloc binary has no directory")?.to_path_buf();
    emloc::tools::cli::until_signal(|token| async move {
        let (json, text) = emloc::tools::mesh::command(&a, &bin_dir, &token, &|l| eprintln!("{l}")).await?;
        if a.json {
            println!("{json}");
        } else {
            println!("{text}");
        }
        Ok(())
    })
}

fn web_cmd(a: emloc::tools::web::WebArgs) -> Result<()> {
    emloc::tools::cli::init_tracing("warn");
    emloc::tools::cli::until_signal(|token| async move {
        emloc::tools::web::command(&a, token, &mut std::io::stdout()).await
    })
}

fn main() {
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Demo(_) | Command::Loadtest(_)) {
        // the commands with children keep EPIPE as an error, so they still
        // clean up; the others end quietly when their reader goes away
        emloc::tools::cli::default_sigpipe();
    }
    let result = match cli.command {
        Command::Twin(a) => twin_cmd(a),
        Command::Bench(a) => bench_cmd(a),
        Command::Report(a) => report_cmd(a),
        Command::Watch(a) => watch_cmd(a),
        Command::Demo(a) => demo_cmd(a),
        Command::Loadtest(a) => loadtest_cmd(a),
        Command::Record(a) => {
            emloc::tools::cli::init_tracing("warn");
            emloc::tools::record::record_command(&a)
        }
        Command::Replay(a) => {
            emloc::tools::cli::init_tracing("warn");
            emloc::tools::record::replay_command(&a)
        }
        Command::Export(a) => {
            emloc::tools::cli::init_tracing("warn");
            emloc::tools::export::command(&a)
        }
        Command::Web(a) => web_cmd(a),
        Command::Tak(a) => {
            emloc::tools::cli::init_tracing("warn");
            emloc::tools::tak::command(&a)
        }
        Command::Router(a) => {
            emloc::tools::cli::init_tracing("info,zenoh=warn");
            emloc::tools::router::command(&a)
        }
        Command::Declare(a) => {
            emloc::tools::cli::init_tracing("warn");
            emloc::tools::cli::runtime()
                .context("starting the runtime")
                .and_then(|rt| rt.block_on(emloc::tools::declare::command(&a, &mut std::io::stdout())))
        }
    };
    if let Err(e) = result {
        eprintln!("error: {}", emloc::tools::cli::error_line(&e));
        // 2 for a bad scenario (or flag overriding it), 1 for the rest
        std::process::exit(emloc::tools::exit::code(&e));
    }
}

#[cfg(test)]
mod tests {
    use super::{keep_hand_written, HAND_WRITTEN};

    /// Regenerating the report keeps the hand-written tail, once, and a
    /// file without the marker is replaced whole.
    #[test]
    fn the_report_keeps_the_hand_written_tail() {
        let old = format!("# old\n\nstale figures\n\n{HAND_WRITTEN}\n\n## Errors of real radios\n\nby hand\n");
        let mut md = String::from("# new\n\nfresh figures\n");
        keep_hand_written(&old, &mut md);
        assert_eq!(
            md,
            format!("# new\n\nfresh figures\n\n{HAND_WRITTEN}\n\n## Errors of real radios\n\nby hand\n")
        );
        let again = md.clone();
        let mut md2 = String::from("# new\n\nfresh figures\n");
        keep_hand_written(&again, &mut md2);
        assert_eq!(md2, md, "kept once, not twice");
        let mut plain = String::from("# new\n");
        keep_hand_written("# old, no marker\n", &mut plain);
        assert_eq!(plain, "# new\n");
    }
}
