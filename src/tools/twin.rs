//! `emloc twin`: the identical-twin experiment of Sect. 5 from the command
//! line. Its flags ([`TwinArgs`]) override the scenario's keys and are
//! validated by the file's rules (a bad combination gets the same one-line
//! error as a bad file); [`command`] runs [`crate::eval::twin`] with a
//! progress bar and prints the table, `--json`, the figures (`--plot`),
//! an MCAP recording (`--record`) or SigMF files (`--sigmf`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};

use crate::eval::twin;
use crate::model::scenario::{LikelihoodKind, MethodKind, MotionKind, Scenario, ScenarioError};
use crate::tools::cli::usage_error;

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
pub struct TwinArgs {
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
    #[arg(long, value_name = "TIME", default_value = crate::service::sigmf_twin::DEFAULT_EPOCH, requires = "sigmf")]
    epoch: String,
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

pub fn command(a: TwinArgs) -> Result<()> {
    anyhow::ensure!(a.runs >= 1, "--runs must be at least 1");
    let file = crate::tools::cli::load_scenario_noted(a.config.as_ref())?;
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
        .unwrap_or_else(|| crate::eval::figures::default_plot_step(&s));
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
        Some(_) => Some(crate::service::sigmf_twin::SigmfTwinConfig {
            sample_rate_hz: a.sigmf_rate,
            datatype: crate::service::sigmf::DataType::parse(&a.sigmf_datatype)
                .map_err(|why| usage_error(format!("--sigmf-datatype {:?}: {why}", a.sigmf_datatype)))?,
            integration_s: a.integration_s,
            iq_scale: a.iq_scale,
            epoch: crate::service::track::Epoch::parse(&a.epoch)
                .ok_or_else(|| usage_error(format!("--epoch {:?} is not an RFC 3339 time", a.epoch)))?,
        }),
        None => None,
    };
    let report = twin::run_twin_with(&s, a.runs, !a.no_baselines, &|_| bar.inc(1));
    bar.finish_and_clear();
    if let (Some(dir), Some(cfg)) = (&a.sigmf, &sigmf_cfg) {
        let w = crate::service::sigmf_twin::write(&s, s.seed, dir, cfg)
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
        let rec = crate::service::recording::record_twin(&s, s.seed, crate::service::wire::Format::Json, path)?;
        eprintln!(
            "recorded run 0 ({} messages; {}) to {}",
            rec.messages,
            crate::tools::record::location_fix_note(rec.location_fixes),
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
        let m = crate::eval::report::metres;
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
        let c = crate::eval::figures::capture(&s, s.seed, plot_step)?;
        for f in crate::eval::figures::write_all(&c, dir)? {
            eprintln!("wrote {}", f.display());
        }
    }
    Ok(())
}
