//! `emloc report`: the accuracy report (docs/ACCURACY.md) — every method on
//! several geometries against the Cramér-Rao bound and the classical
//! baselines, over many seeds, with a plot of error and bound per step.

use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;

use crate::eval::twin::{self, TwinReport};
use crate::model::scenario::{LikelihoodKind, MethodKind, PhaseOffset, Scenario};

/// One scenario of the report and the methods run on it.
pub struct Case {
    pub label: &'static str,
    pub file: &'static str,
    pub scenario: Scenario,
    pub methods: Vec<Option<MethodKind>>,
    pub runs: usize,
    pub note: &'static str,
}

/// The report's cases (files under `config/`), with `runs` seeds each and
/// `paper_runs` for the paper scenario.
pub fn cases(root: &Path, runs: usize, paper_runs: usize) -> anyhow::Result<Vec<Case>> {
    let load = |f: &str| Scenario::from_file(root.join(f));
    let mut paper = load("config/paper.toml")?;
    paper.filter.method = None;
    paper.filter.motion = None;
    Ok(vec![
        Case {
            label: "paper",
            file: "config/paper.toml",
            scenario: paper,
            methods: vec![Some(MethodKind::Paper), Some(MethodKind::Sir), Some(MethodKind::LiuWest), None],
            runs: paper_runs,
            note: "Tables 1-2, Sect. 5.1. The method was developed on this scenario.",
        },
        Case {
            label: "one_side",
            file: "config/scenarios/one_side.toml",
            scenario: load("config/scenarios/one_side.toml")?,
            methods: vec![Some(MethodKind::LiuWest), None],
            runs,
            note: "Held out of tuning: receivers all south of the emitter.",
        },
        Case {
            label: "distant",
            file: "config/scenarios/distant.toml",
            scenario: load("config/scenarios/distant.toml")?,
            methods: vec![Some(MethodKind::LiuWest), None],
            runs,
            note: "Held out of tuning: three receivers, emitter ~200 km away, 8 % noise, 150 steps.",
        },
        Case {
            label: "paper_unknown_amplitude",
            file: "config/scenarios/paper_unknown_amplitude.toml",
            scenario: load("config/scenarios/paper_unknown_amplitude.toml")?,
            methods: vec![None],
            runs,
            note: "|s| unknown (log-uniform prior 20-2000), estimated jointly; the bound marginalises ln|s|. The baselines are given the true |s|.",
        },
        Case {
            label: "moving",
            file: "config/scenarios/moving.toml",
            scenario: load("config/scenarios/moving.toml")?,
            methods: vec![None, Some(MethodKind::Sir)],
            runs,
            note: "Emitter moving at (7, -6) m/s, constant-velocity model; the bound is the posterior CRLB (Tichavsky) along the true track. The baselines assume a still emitter.",
        },
    ])
}

/// One method's result on one case.
pub struct Outcome {
    pub method: String,
    pub report: TwinReport,
    /// RMS over runs of the per-step error, [x, y], m.
    pub per_step_rms: Vec<[f64; 2]>,
}

fn with_method(s: &Scenario, m: Option<MethodKind>) -> anyhow::Result<Scenario> {
    let mut s = s.clone();
    if m.is_some() {
        s.filter.method = m;
    }
    if m == Some(MethodKind::Paper) {
        s.filter.motion = Some(crate::model::scenario::MotionKind::RandomWalk);
    }
    Ok(Scenario::from_toml_str(&s.to_toml_string(), "report")?)
}

/// Run every case; `progress` gets a line per finished method.
pub fn run(cases: &[Case], progress: &dyn Fn(&str)) -> anyhow::Result<Vec<(usize, Vec<Outcome>)>> {
    let mut all = Vec::new();
    for (ci, case) in cases.iter().enumerate() {
        let mut outs = Vec::new();
        for (mi, &m) in case.methods.iter().enumerate() {
            let s = with_method(&case.scenario, m)?;
            // the baselines do not depend on the method: run them once per case
            let report = twin::run_twin_with(&s, case.runs, mi == 0, &|_| {});
            let n = s.steps as usize;
            let per_step_rms = (0..n)
                .map(|k| {
                    let runs = report.per_run.len() as f64;
                    let sx: f64 = report.per_run.iter().map(|r| r.errors[k][0].powi(2)).sum();
                    let sy: f64 = report.per_run.iter().map(|r| r.errors[k][1].powi(2)).sum();
                    [(sx / runs).sqrt(), (sy / runs).sqrt()]
                })
                .collect();
            let name = twin::serde_name(&s.method());
            progress(&format!(
                "{}: {} ({} runs, {:.1} s)",
                case.label, name, report.runs, report.seconds
            ));
            outs.push(Outcome {
                method: if m.is_none() { format!("{name} (default)") } else { name },
                report,
                per_step_rms,
            });
        }
        all.push((ci, outs));
    }
    Ok(all)
}

/// Plot per-step RMS error and the bound for x and y (SVG).
pub fn plot(path: &Path, title: &str, outs: &[Outcome]) -> anyhow::Result<()> {
    let bound = &outs[0].report.crlb_per_step;
    let n = bound.len();
    let root = SVGBackend::new(path, (1000, 420)).into_drawing_area();
    root.fill(&WHITE)?;
    let halves = root.split_evenly((1, 2));
    let colors = [RED, BLUE, GREEN, MAGENTA, CYAN];
    for (axis, area) in halves.iter().enumerate() {
        let mut vals: Vec<f64> = outs
            .iter()
            .flat_map(|o| o.per_step_rms.iter().map(|e| e[axis]))
            .collect();
        vals.extend(bound.iter().map(|b| b[axis]).filter(|v| v.is_finite()));
        let lo = vals
            .iter()
            .copied()
            .filter(|v| *v > 0.0)
            .fold(f64::INFINITY, f64::min)
            .max(1.0);
        let hi = vals.iter().copied().fold(0.0, f64::max).max(lo * 10.0);
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{title}: {} error", ["x", "y"][axis]), ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(1..n, (lo * 0.8..hi * 1.2).log_scale())?;
        chart.configure_mesh().x_desc("step").y_desc("m").draw()?;
        for (i, o) in outs.iter().enumerate() {
            let c = colors[i % colors.len()];
            chart
                .draw_series(LineSeries::new(
                    o.per_step_rms.iter().enumerate().map(|(k, e)| (k + 1, e[axis].max(lo))),
                    c,
                ))?
                .label(format!("{} (RMS over {} runs)", o.method, o.report.runs))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], c));
        }
        chart
            .draw_series(LineSeries::new(
                bound
                    .iter()
                    .enumerate()
                    .filter(|(_, b)| b[axis].is_finite())
                    .map(|(k, b)| (k + 1, b[axis])),
                BLACK.stroke_width(2),
            ))?
            .label("Cramér-Rao bound")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLACK));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

const METHODS: &str = "## Methods\n\n\
- `paper`: Algorithm 1 exactly (random walk of Eq. 6 with the paper's 5 % model error, resampling every step).\n\
- `sir`: bootstrap filter with ESS-triggered resampling; for a still emitter it degenerates (no move, no jitter), for a moving one it has only the process noise to keep diversity.\n\
- `liu_west`: static emitter; at each resampling the cloud is shrunk towards its mean and jittered with the same covariance (Liu & West 2001, delta = 0.98).\n\
- `resample_move` (the default): static or constant-velocity emitter. Each tick's likelihood enters by adaptive tempering (exponent raised in stages that keep ESS >= `ess_threshold` N, N/2 by default, found by bisection), each stage followed by resampling (`filter.resampling`) and random-walk Metropolis sweeps (proposal: the cloud's covariance, scale adapted to 15-45 % acceptance) whose target is the posterior of all data so far (IBIS, Chopin 2002; SMC samplers). A tick whose weights keep ESS >= N/2 costs one reweighting: no resampling, no moves. The sweeps stop once the cloud has mixed, when on every coordinate they move the particles' correlation with their positions after the resampling is at most `mcmc_mixed_correlation` (0.7), and after `mcmc_moves` (5) at most: on the paper scenario 2 sweeps, on the moving emitter 3-4. `process_noise_m` is ignored.\n\
  *Bounded cost.* A move reads at most `filter.history_window` raw samples (default 256) plus a second-order Taylor summary of older ones, each sample expanded at the cloud's mean at its fold (when the cloud's spread is below 2 % of the sample's range), the particles' cached history updated by the folded terms alone (1 + 4 + 16 numbers, whatever the number of samples; a hard cap of 8 windows folds regardless). So a sweep costs O(N x window), never O(N x history). For a moving state there is no fixed expansion point: samples older than the window leave the MCMC target (the particles still carry what they said). `tests/methods.rs` checks that a 32-sample window with the summary matches the full history.\n\n";

/// The report as Markdown; `plots` names the SVG of each case.
pub fn markdown(cases: &[Case], results: &[(usize, Vec<Outcome>)], plots: &[String], command: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Accuracy\n\nRegenerate with `{command}` from the repository root; it writes this file and its plots.\n"
    );
    let _ = writeln!(
        s,
        "Each method runs on the same seeds (data stream per receiver, filter stream separate). \
         RMSE is Eq. 9 per run, then the mean over runs; the final error is the RMS over runs of the \
         error at the last step; the bound is the Cramér-Rao bound after the last step (z known, \
         `src/eval/crlb.rs`). Ratios below 1 are possible: the bound is for unbiased estimators and the \
         filter has a prior; over 20 seeds the RMS of final errors wanders by about +-16 %.\n"
    );
    s.push_str(METHODS);
    for (k, (ci, outs)) in results.iter().enumerate() {
        let case = &cases[*ci];
        let r0 = &outs[0].report;
        let _ = writeln!(s, "## {} (`{}`)\n\n{}\n", case.label, case.file, case.note);
        let _ = writeln!(
            s,
            "{} receivers, {} steps, {} particles, likelihood {}, {} runs. Bound after the last step: **{:.1} m (x), {:.1} m (y)**.\n",
            case.scenario.receivers.len(),
            case.scenario.steps,
            r0.particles,
            r0.likelihood,
            r0.runs,
            r0.crlb_x_m,
            r0.crlb_y_m
        );
        let _ = writeln!(s, "| method | RMSE x | RMSE y | RMSE x 2nd half | RMSE y 2nd half | final x | final y | final x / bound | final y / bound |");
        let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|---:|");
        for o in outs {
            let r = &o.report;
            let _ = writeln!(
                s,
                "| {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} |",
                o.method,
                r.rmse_x_m,
                r.rmse_y_m,
                r.rmse_x_m_last50,
                r.rmse_y_m_last50,
                r.final_error_x_m,
                r.final_error_y_m,
                r.final_over_crlb[0],
                r.final_over_crlb[1]
            );
        }
        if let Some(b) = &r0.baselines {
            for (name, v) in [
                ("RSS LS per snapshot", &b.rss_ls_snapshot),
                ("RSS LS stacked", &b.rss_ls_stacked),
                ("ML grid search", &b.ml_grid),
            ] {
                let _ = writeln!(
                    s,
                    "| {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} |",
                    name,
                    v.rmse_x_m,
                    v.rmse_y_m,
                    v.rmse_x_m_last50,
                    v.rmse_y_m_last50,
                    v.final_error_x_m,
                    v.final_error_y_m,
                    v.final_error_x_m / r0.crlb_x_m,
                    v.final_error_y_m / r0.crlb_y_m
                );
            }
        }
        for o in outs {
            if let Some(v) = o.report.rmse_velocity_mps {
                let bound = match o.report.crlb_velocity_mps {
                    Some([bx, by]) => format!("{bx:.2} m/s (x), {by:.2} m/s (y)"),
                    None => "not computed".to_string(),
                };
                let _ = writeln!(
                    s,
                    "\n{}: velocity RMSE {:.2} m/s (bound after the last step: {bound}).",
                    o.method, v
                );
            }
        }
        if let Some(a) = r0.crlb_amplitude_rel {
            let _ = writeln!(s, "\nBound on ln|s| after the last step: {a:.4}.");
        }
        let _ = writeln!(s, "\n![error and bound per step, {}]({})\n", case.label, plots[k]);
    }
    s
}

/// The two nuisance settings of the phase rows: a random phase offset per
/// receiver, and that plus a 20 Hz (sd) frequency offset.
pub const PHASE_SETTINGS: [(&str, f64); 2] = [("phase offset", 0.0), ("phase + 20 Hz frequency offset", 20.0)];

/// Case `s` with complex data, the default method (the phase stages) and
/// the nuisances of a [`PHASE_SETTINGS`] entry.
pub fn phase_variant(s: &Scenario, frequency_offset_hz: f64) -> anyhow::Result<Scenario> {
    let mut s = s.clone();
    if s.filter.method == Some(MethodKind::Paper) {
        s.filter.motion = None;
    }
    s.filter.method = None;
    s.filter.likelihood = LikelihoodKind::Complex;
    s.filter.use_phase = None;
    s.noise.phase_offset = PhaseOffset::Random;
    s.noise.frequency_offset_hz = frequency_offset_hz;
    Ok(Scenario::from_toml_str(&s.to_toml_string(), "report, phase")?)
}

/// One row of the phase section: a case, a nuisance setting, its run.
pub struct PhaseRow {
    pub label: &'static str,
    pub setting: &'static str,
    pub report: TwinReport,
}

/// The phase stages on every case under both nuisance settings, `runs`
/// seeds each (half of them, at least 4, for a moving emitter, whose run
/// costs more).
pub fn run_phase(cases: &[Case], runs: usize, progress: &dyn Fn(&str)) -> anyhow::Result<Vec<PhaseRow>> {
    let mut rows = Vec::new();
    for case in cases {
        for (setting, df) in PHASE_SETTINGS {
            let s = phase_variant(&case.scenario, df)?;
            let n = if s.motion() == crate::model::scenario::MotionKind::ConstantVelocity {
                (runs / 2).max(4)
            } else {
                runs
            };
            let report = twin::run_twin_with(&s, n, false, &|_| {});
            progress(&format!(
                "{}: phase stages, {setting} ({} runs, {:.1} s)",
                case.label, report.runs, report.seconds
            ));
            rows.push(PhaseRow {
                label: case.label,
                setting,
                report,
            });
        }
    }
    Ok(rows)
}

/// Receiver position errors of the study: sd S, m.
pub const POSITION_SIGMAS_M: [f64; 7] = [0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0];
/// Their time constants: white, and correlated over a minute (GNSS-like).
pub const POSITION_CORRELATIONS_S: [f64; 2] = [0.0, 60.0];

/// One point of the position-error study.
pub struct PositionRow {
    pub setting: &'static str,
    pub sigma_m: f64,
    pub correlation_s: f64,
    pub report: TwinReport,
}

/// The paper scenario under both nuisance settings with receiver position
/// errors of every [`POSITION_SIGMAS_M`] and [`POSITION_CORRELATIONS_S`].
pub fn run_position_study(paper: &Scenario, runs: usize, progress: &dyn Fn(&str)) -> anyhow::Result<Vec<PositionRow>> {
    let mut rows = Vec::new();
    for (setting, df) in PHASE_SETTINGS {
        for corr in POSITION_CORRELATIONS_S {
            for sigma in POSITION_SIGMAS_M {
                let mut s = phase_variant(paper, df)?;
                s.noise.receiver_position_sigma_m = sigma;
                s.noise.receiver_position_correlation_s = corr;
                let report = twin::run_twin_with(&s, runs, false, &|_| {});
                progress(&format!(
                    "position study: {setting}, S {sigma} m, T {corr} s: final {:.3} / {:.3} m ({:.1} s)",
                    report.final_error_x_m, report.final_error_y_m, report.seconds
                ));
                rows.push(PositionRow {
                    setting,
                    sigma_m: sigma,
                    correlation_s: corr,
                    report,
                });
            }
        }
    }
    Ok(rows)
}

/// Final error (the larger axis's RMS) against the position error, log-log,
/// one line per setting and correlation, with the stage bounds (SVG).
pub fn plot_position_study(path: &Path, rows: &[PositionRow]) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, (900, 520)).into_drawing_area();
    root.fill(&WHITE)?;
    let err = |r: &TwinReport| r.final_error_x_m.max(r.final_error_y_m).max(1e-3);
    let hi = rows.iter().map(|r| err(&r.report)).fold(1.0, f64::max) * 2.0;
    let lo = rows
        .iter()
        .map(|r| err(&r.report).min(r.report.crlb_x_m.min(r.report.crlb_y_m)))
        .fold(f64::INFINITY, f64::min)
        .max(1e-3)
        * 0.5;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "paper scenario: final error vs receiver position error",
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d((0.005f64..20.0).log_scale(), (lo..hi).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("receiver position error S per axis (m)")
        .y_desc("final error, worse axis (m, RMS over runs)")
        .x_label_formatter(&|v| format!("{v}"))
        .y_label_formatter(&|v| format!("{v}"))
        .draw()?;
    let colors = [RED, BLUE, GREEN, MAGENTA];
    let mut k = 0;
    for (setting, _) in PHASE_SETTINGS {
        for corr in POSITION_CORRELATIONS_S {
            let c = colors[k % colors.len()];
            k += 1;
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .filter(|r| r.setting == setting && r.correlation_s == corr)
                .map(|r| (r.sigma_m, err(&r.report)))
                .collect();
            let label = if corr > 0.0 {
                format!("{setting}, correlated (T = {corr} s)")
            } else {
                format!("{setting}, white")
            };
            chart
                .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], c.stroke_width(2)));
            chart.draw_series(pts.iter().map(|p| Circle::new(*p, 3, c.filled())))?;
        }
    }
    // the stage bounds (no position error), dashed
    if let Some(first) = rows.first() {
        for st in &first.report.stages {
            let b = st.crlb_x_m.max(st.crlb_y_m);
            if b > lo && b < hi {
                chart
                    .draw_series(DashedLineSeries::new(vec![(0.005, b), (20.0, b)], 6, 4, BLACK.into()))?
                    .label(format!("bound, {} ({:.3} m)", st.name, b))
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLACK));
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// The phase section of the report: the rows of every case and the
/// position-error study (table and `plot`).
pub fn phase_markdown(rows: &[PhaseRow], study: &[PositionRow], plot: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "## Phase-aided localization\n\n\
         Complex data, the default method, and nuisances the filter is not told: a random constant \
         phase per receiver, and also a frequency offset N(0, (20 Hz)^2) per receiver. The filter runs \
         its phase stages (docs/MODEL.md): the modulus, then the phase with offset and frequency \
         marginalised (second differences), then, when no frequency offset is expected, with the \
         offset only (first differences). The bound is that of the stage in force at the end \
         (`crlb::stage_bound`: the information of the data that stage uses, nuisances \
         marginalised; for the moving emitter along its exact track). \"steps\" is the mean number \
         of steps each stage was in force: amplitude / second difference / first difference.\n"
    );
    let _ = writeln!(s, "| scenario | nuisances | runs | final x | final y | bound x | bound y | final x / bound | final y / bound | steps per stage |");
    let _ = writeln!(s, "|---|---|---:|---:|---:|---:|---:|---:|---:|---|");
    for r in rows {
        let t = &r.report;
        let steps: Vec<String> = t.stages.iter().map(|st| format!("{:.0}", st.steps_in_force)).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {:.2} | {:.2} | {} |",
            r.label,
            r.setting,
            t.runs,
            metres(t.final_error_x_m),
            metres(t.final_error_y_m),
            metres(t.crlb_x_m),
            metres(t.crlb_y_m),
            t.final_over_crlb[0],
            t.final_over_crlb[1],
            steps.join(" / ")
        );
    }
    let _ = writeln!(
        s,
        "\n### Receiver position error\n\n\
         The paper scenario with an error on the receiver positions that the samples report \
         (`noise.receiver_position_sigma_m` S per axis, white or AR(1) with a 60 s time constant), \
         which the filter does not model. The phase stages read range to a fraction of the 3 m \
         wavelength, so position errors of that order break them; the final error is the RMS over \
         runs, and \"last stage\" the stage most runs ended in.\n"
    );
    let _ = writeln!(
        s,
        "| nuisances | T (s) | S (m) | final x | final y | last stage | runs ending there |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---|---:|");
    for r in study {
        let t = &r.report;
        let last = t
            .stages
            .iter()
            .enumerate()
            .max_by_key(|(i, st)| (st.final_in_runs, *i))
            .map(|(_, st)| (st.name.clone(), st.final_in_runs))
            .unwrap_or_default();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} of {} |",
            r.setting,
            r.correlation_s,
            r.sigma_m,
            metres(t.final_error_x_m),
            metres(t.final_error_y_m),
            last.0,
            last.1,
            t.runs
        );
    }
    let _ = writeln!(s, "\n![final error against receiver position error]({plot})\n");
    s
}

/// Metres with the digits that matter at their size (one decimal from
/// 100 m, two from 1 m, three below).
pub fn metres(v: f64) -> String {
    if v.abs() >= 100.0 {
        format!("{v:.1}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}
