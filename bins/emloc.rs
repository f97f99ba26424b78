//! `emloc`: the identical-twin experiment, the live demo, the estimate
//! watcher, the accuracy report, the benchmarks and a zenoh router. Each
//! command's arm calls into `emloc::tools` (the twin: `tools::twin`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

use emloc::model::scenario::Scenario;

/// `config/scenarios/iq.toml`: the scenario of `emloc demo --sigmf`.
const IQ_TOML: &str = include_str!("../config/scenarios/iq.toml");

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
    Twin(emloc::tools::twin::TwinArgs),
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
        Some(_) => Some(emloc::tools::cli::load_scenario_noted(a.config.as_ref())?.name),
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
        _ => (
            emloc::tools::cli::load_scenario_noted(a.config.as_ref())?,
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
        Command::Twin(a) => emloc::tools::twin::command(a),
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
