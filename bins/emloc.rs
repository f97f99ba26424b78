//! `emloc`: the identical-twin experiment, the live demo, the estimate
//! watcher, the accuracy report and the benchmarks.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use emloc::scenario::{LikelihoodKind, MethodKind, Scenario};
use emloc::twin;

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
    /// Method (overrides filter.method).
    #[arg(long, value_enum)]
    method: Option<MethodArg>,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

fn load_scenario(path: Option<&PathBuf>) -> Result<Scenario> {
    match path {
        Some(p) => Ok(Scenario::from_file(p)?),
        None => Ok(Scenario::paper()),
    }
}

/// Apply flag overrides and re-validate through the TOML path, so a bad
/// combination gets the same one-line error as a bad file.
fn apply_overrides(mut s: Scenario, a: &TwinArgs) -> Result<Scenario> {
    if let Some(seed) = a.seed {
        s.seed = seed;
    }
    if let Some(n) = a.particles {
        s.filter.particles = n;
    }
    if let Some(l) = a.likelihood {
        s.filter.likelihood = match l {
            LikelihoodArg::Complex => LikelihoodKind::Complex,
            LikelihoodArg::Amplitude => LikelihoodKind::Amplitude,
        };
    }
    if let Some(m) = a.method {
        let m = match m {
            MethodArg::Paper => MethodKind::Paper,
            MethodArg::Sir => MethodKind::Sir,
            MethodArg::LiuWest => MethodKind::LiuWest,
            MethodArg::ResampleMove => MethodKind::ResampleMove,
        };
        if m != MethodKind::Paper && s.filter.method == Some(MethodKind::Paper) && s.filter.motion.is_none() {
            // the paper's file names no motion: the other methods take the still model
            s.filter.motion = None;
        }
        s.filter.method = Some(m);
    }
    Ok(Scenario::from_toml_str(&s.to_toml_string(), "command line")?)
}

fn twin_cmd(a: TwinArgs) -> Result<()> {
    anyhow::ensure!(a.runs >= 1, "--runs must be at least 1");
    let s = apply_overrides(load_scenario(a.config.as_ref())?, &a)?;
    let bar = indicatif::ProgressBar::new(a.runs as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} runs, {elapsed}")
            .expect("valid template"),
    );
    bar.set_prefix(format!("twin {}", s.name));
    let report = twin::run_twin(&s, a.runs, &|_| bar.inc(1));
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string(&report).context("serialising the report")?);
    } else {
        println!(
            "scenario {}: method {}, motion {}, likelihood {}, {} particles, {} steps, {} runs ({:.2} s)",
            report.scenario,
            report.method,
            report.motion,
            report.likelihood,
            report.particles,
            report.steps,
            report.runs,
            report.seconds
        );
        println!("{:<28} {:>12} {:>12}", "", "x (m)", "y (m)");
        println!(
            "{:<28} {:>12.1} {:>12.1}",
            "RMSE, all steps (mean)", report.rmse_x_m, report.rmse_y_m
        );
        println!(
            "{:<28} {:>12.1} {:>12.1}",
            "  std over runs", report.rmse_x_m_std, report.rmse_y_m_std
        );
        println!(
            "{:<28} {:>12.1} {:>12.1}",
            "RMSE, second half", report.rmse_x_m_last50, report.rmse_y_m_last50
        );
        println!(
            "{:<28} {:>12.1} {:>12.1}",
            "final error (RMS)", report.final_error_x_m, report.final_error_y_m
        );
        if let Some(v) = report.rmse_velocity_mps {
            println!("{:<28} {:>12.2} m/s", "velocity RMSE", v);
        }
        println!(
            "mean ESS {:.1} of {}; collapsed steps per run {:.1}",
            report.ess_mean, report.particles, report.collapsed_steps_mean
        );
        println!("paper (one run, Sect. 5.3): RMSE_x 987.76 m, RMSE_y 6476 m");
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Twin(a) => twin_cmd(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
