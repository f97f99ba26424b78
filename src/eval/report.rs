//! `emloc report`: the accuracy report (docs/ACCURACY.md) — every method on
//! several geometries against the Cramér-Rao bound and the classical
//! baselines, over many seeds, with a plot of error and bound per step.

use std::fmt::Write as _;
use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::eval::plotting::{
    draw_legend, legend_height, length_label, log_ticks, write_svg, Figure, LegendEntry, Swatch, FONT,
};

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

/// One method's line in a case's plot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeriesPlot {
    pub method: String,
    pub runs: usize,
    /// RMS over runs of the per-step error, [x, y], m.
    pub per_step_rms: Vec<[f64; 2]>,
}

/// What a case's plot shows: kept in `plots.json` beside the plots, so
/// `emloc report --replot` redraws them without rerunning the experiments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CasePlot {
    pub label: String,
    pub series: Vec<SeriesPlot>,
    /// The bound after each step, [x, y], m (`None` while not finite).
    pub bound_per_step: Vec<[Option<f64>; 2]>,
}

/// One point of the position-error plot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PositionPoint {
    pub setting: String,
    pub sigma_m: f64,
    pub correlation_s: f64,
    /// Final error of the worse axis, m (RMS over runs).
    pub final_error_m: f64,
}

/// What the position-error plot shows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PositionPlot {
    pub points: Vec<PositionPoint>,
    /// Each phase stage's bound (worse axis, no position error), m.
    pub stage_bounds: Vec<(String, f64)>,
}

/// Every plot of the report, as data (`docs/ACCURACY/plots.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlotData {
    pub cases: Vec<CasePlot>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position: Option<PositionPlot>,
}

/// The plot data of a case's outcomes.
pub fn case_plot(label: &str, outs: &[Outcome]) -> CasePlot {
    CasePlot {
        label: label.to_string(),
        series: outs
            .iter()
            .map(|o| SeriesPlot {
                method: o.method.clone(),
                runs: o.report.runs,
                per_step_rms: o.per_step_rms.clone(),
            })
            .collect(),
        bound_per_step: outs
            .first()
            .map(|o| {
                o.report
                    .crlb_per_step
                    .iter()
                    .map(|b| [b[0].is_finite().then_some(b[0]), b[1].is_finite().then_some(b[1])])
                    .collect()
            })
            .unwrap_or_default(),
    }
}

/// The plot data of the position-error study.
pub fn position_plot(rows: &[PositionRow]) -> PositionPlot {
    PositionPlot {
        points: rows
            .iter()
            .map(|r| PositionPoint {
                setting: r.setting.to_string(),
                sigma_m: r.sigma_m,
                correlation_s: r.correlation_s,
                final_error_m: r.report.final_error_x_m.max(r.report.final_error_y_m),
            })
            .collect(),
        stage_bounds: rows
            .first()
            .map(|r| {
                r.report
                    .stages
                    .iter()
                    .map(|st| (st.name.clone(), st.crlb_x_m.max(st.crlb_y_m)))
                    .collect()
            })
            .unwrap_or_default(),
    }
}

/// Write every plot of `data` into `dir` (SVG) and `data` itself as
/// `plots.json`; returns the SVG paths, cases first.
///
/// # Errors
/// A drawing or file error naming the file.
pub fn write_plots(dir: &Path, data: &PlotData) -> anyhow::Result<Vec<std::path::PathBuf>> {
    use anyhow::Context as _;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let json = dir.join("plots.json");
    let text = serde_json::to_string_pretty(data).context("serialising the plot data")?;
    std::fs::write(&json, text + "\n").with_context(|| format!("writing {}", json.display()))?;
    let mut out = Vec::new();
    for c in &data.cases {
        let file = dir.join(format!("{}.svg", c.label));
        write_svg(&CaseFigure(c), &file).with_context(|| format!("writing {}", file.display()))?;
        out.push(file);
    }
    if let Some(p) = &data.position {
        let file = dir.join("position_error.svg");
        write_svg(&PositionFigure(p), &file).with_context(|| format!("writing {}", file.display()))?;
        out.push(file);
    }
    Ok(out)
}

/// Read `dir/plots.json` (written by [`write_plots`]).
///
/// # Errors
/// A missing or malformed file, named.
pub fn read_plots(dir: &Path) -> anyhow::Result<PlotData> {
    use anyhow::Context as _;
    let json = dir.join("plots.json");
    let text = std::fs::read_to_string(&json)
        .with_context(|| format!("reading {} (run `emloc report` once first)", json.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not the report's plot data", json.display()))
}

const SERIES_COLORS: [RGBColor; 5] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
];

/// A log axis of lengths over `lo..hi` m: decades labelled with their unit.
fn length_log_axis(
    lo: f64,
    hi: f64,
) -> plotters::coord::combinators::WithKeyPoints<plotters::coord::combinators::LogCoord<f64>> {
    let (bold, light) = log_ticks(lo, hi);
    (lo..hi).log_scale().with_key_points(bold).with_light_points(light)
}

/// The smallest positive and the largest finite value of `vals`, widened
/// to a log range with room above and below.
fn log_span(vals: impl Iterator<Item = f64>, floor: f64) -> (f64, f64) {
    let (lo, hi) = vals
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let lo = if lo.is_finite() { lo.max(floor) } else { floor };
    let hi = hi.max(lo * 10.0);
    (lo / 1.5, hi * 1.5)
}

/// A case's plot: per-step RMS error and the bound, x and y.
struct CaseFigure<'a>(&'a CasePlot);

impl Figure for CaseFigure<'_> {
    fn size(&self) -> (u32, u32) {
        (1100, 520)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let c = self.0;
        let n = c
            .bound_per_step
            .len()
            .max(c.series.first().map_or(0, |s| s.per_step_rms.len()))
            .max(2);
        let mut entries: Vec<LegendEntry> = c
            .series
            .iter()
            .enumerate()
            .map(|(i, s)| {
                LegendEntry::new(
                    Swatch::Line {
                        color: SERIES_COLORS[i % SERIES_COLORS.len()],
                        width: 2,
                    },
                    format!("{} (RMS over {} runs)", s.method, s.runs),
                )
            })
            .collect();
        entries.push(LegendEntry::new(
            Swatch::Dashed { color: BLACK, width: 2 },
            "Cramér-Rao bound",
        ));
        let lh = legend_height(entries.len(), 3);
        let (top, rest) = root.split_vertically(34);
        top.titled(
            &format!("{}: error per step (RMS over runs) and the bound", c.label),
            (FONT, 19),
        )?;
        let (body, legend) = rest.split_vertically(rest.dim_in_pixel().1 - lh);
        let halves = body.split_evenly((1, 2));
        for (axis, area) in halves.iter().enumerate() {
            let vals = c
                .series
                .iter()
                .flat_map(|s| s.per_step_rms.iter().map(move |e| e[axis]))
                .chain(c.bound_per_step.iter().filter_map(|b| b[axis]));
            let (lo, hi) = log_span(vals, 0.01);
            let name = ["x", "y"][axis];
            let mut chart = ChartBuilder::on(area)
                .caption(format!("{name} error"), (FONT, 16))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(1..n, length_log_axis(lo, hi))?;
            chart
                .configure_mesh()
                .x_desc("step")
                .y_desc(format!("{name} error (log scale)"))
                .y_label_formatter(&|v| length_label(*v))
                .label_style((FONT, 14))
                .axis_desc_style((FONT, 15))
                .bold_line_style(BLACK.mix(0.15))
                .light_line_style(BLACK.mix(0.05))
                .draw()?;
            for (i, s) in c.series.iter().enumerate() {
                let color = SERIES_COLORS[i % SERIES_COLORS.len()];
                chart.draw_series(LineSeries::new(
                    s.per_step_rms
                        .iter()
                        .enumerate()
                        .map(|(k, e)| (k + 1, e[axis].clamp(lo, hi))),
                    color.stroke_width(2),
                ))?;
            }
            chart.draw_series(DashedLineSeries::new(
                c.bound_per_step
                    .iter()
                    .enumerate()
                    .filter_map(|(k, b)| b[axis].map(|v| (k + 1, v.clamp(lo, hi)))),
                7,
                4,
                BLACK.stroke_width(2),
            ))?;
        }
        draw_legend(&legend, &entries, 3)?;
        Ok(())
    }
}

/// The position-error study: final error against the receivers' position
/// error, log-log, with the stage bounds.
struct PositionFigure<'a>(&'a PositionPlot);

impl Figure for PositionFigure<'_> {
    fn size(&self) -> (u32, u32) {
        (960, 640)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let p = self.0;
        let mut lines: Vec<(String, f64)> = Vec::new();
        for pt in &p.points {
            if !lines.iter().any(|(s, c)| *s == pt.setting && *c == pt.correlation_s) {
                lines.push((pt.setting.clone(), pt.correlation_s));
            }
        }
        let (xlo, xhi) = log_span(p.points.iter().map(|q| q.sigma_m), 1e-4);
        let (ylo, yhi) = log_span(
            p.points
                .iter()
                .map(|q| q.final_error_m.max(1e-3))
                .chain(p.stage_bounds.iter().map(|b| b.1)),
            1e-3,
        );
        let mut entries: Vec<LegendEntry> = lines
            .iter()
            .enumerate()
            .map(|(i, (setting, corr))| {
                LegendEntry::new(
                    Swatch::Line {
                        color: SERIES_COLORS[i % SERIES_COLORS.len()],
                        width: 2,
                    },
                    if *corr > 0.0 {
                        format!("{setting}, correlated (T = {corr} s)")
                    } else {
                        format!("{setting}, white")
                    },
                )
            })
            .collect();
        let bounds: Vec<&(String, f64)> = p.stage_bounds.iter().filter(|b| b.1 > ylo && b.1 < yhi).collect();
        for b in &bounds {
            entries.push(LegendEntry::new(
                Swatch::Dashed { color: BLACK, width: 1 },
                format!("bound, {} ({})", b.0, length_label(b.1)),
            ));
        }
        let lh = legend_height(entries.len(), 2);
        let (top, rest) = root.split_vertically(34);
        top.titled(
            "paper scenario: final error against receiver position error",
            (FONT, 19),
        )?;
        let (body, legend) = rest.split_vertically(rest.dim_in_pixel().1 - lh);
        let mut chart = ChartBuilder::on(&body)
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(75)
            .build_cartesian_2d(length_log_axis(xlo, xhi), length_log_axis(ylo, yhi))?;
        chart
            .configure_mesh()
            .x_desc("receiver position error S per axis (log scale)")
            .y_desc("final error, worse axis (RMS over runs, log scale)")
            .x_label_formatter(&|v| length_label(*v))
            .y_label_formatter(&|v| length_label(*v))
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 15))
            .bold_line_style(BLACK.mix(0.15))
            .light_line_style(BLACK.mix(0.05))
            .draw()?;
        for (i, (setting, corr)) in lines.iter().enumerate() {
            let color = SERIES_COLORS[i % SERIES_COLORS.len()];
            let pts: Vec<(f64, f64)> = p
                .points
                .iter()
                .filter(|q| q.setting == *setting && q.correlation_s == *corr)
                .map(|q| (q.sigma_m, q.final_error_m.max(1e-3)))
                .collect();
            chart.draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?;
            chart.draw_series(pts.iter().map(|q| Circle::new(*q, 4, color.filled())))?;
        }
        for b in bounds {
            chart.draw_series(DashedLineSeries::new(
                vec![(xlo, b.1), (xhi, b.1)],
                7,
                4,
                BLACK.stroke_width(1),
            ))?;
        }
        draw_legend(&legend, &entries, 2)?;
        Ok(())
    }
}

const METHODS: &str = "## Methods\n\n\
- `paper`: Algorithm 1 exactly (random walk of Eq. 6 with the paper's 5 % model error, resampling every step).\n\
- `sir`: bootstrap filter with ESS-triggered resampling; for a still emitter it degenerates (no move, no jitter), for a moving one it has only the process noise to keep diversity.\n\
- `liu_west`: static emitter; at each resampling the cloud is shrunk towards its mean and jittered with the same covariance (Liu & West 2001, delta = 0.98).\n\
- `resample_move` (the default): static or constant-velocity emitter. Each tick's likelihood enters by adaptive tempering (exponent raised in stages that keep ESS >= `ess_threshold` N, N/2 by default, found by a bracketed secant search on ln ESS), each stage followed by resampling (`filter.resampling`) and random-walk Metropolis sweeps (proposal: the cloud's covariance, scale adapted to 15-45 % acceptance) whose target is the posterior of all data so far (IBIS, Chopin 2002; SMC samplers). A tick whose weights keep ESS >= N/2 costs one reweighting: no resampling, no moves. The sweeps stop once the cloud has mixed, when on every coordinate they move the particles' correlation with their positions after the resampling is at most `mcmc_mixed_correlation` (0.8), and after `mcmc_moves` (5) at most: on the paper scenario about 1.2 sweeps a move, with |s| unknown 2.4, on the moving emitter 2.4. `process_noise_m` is ignored.\n\
  *Bounded cost.* A move reads at most `filter.history_window` raw samples (default 256) plus a second-order Taylor summary of older ones, each sample expanded at the cloud's mean at its fold (when the cloud's spread is below 2 % of the sample's range), the particles' cached history updated by the folded terms alone (1 + 4 + 16 numbers, whatever the number of samples; a hard cap of 8 windows folds regardless). So a sweep costs O(N x window), never O(N x history). For a moving state there is no fixed expansion point: samples older than the window leave the MCMC target (the particles still carry what they said). `tests/methods.rs` checks that a 32-sample window with the summary matches the full history. *Delayed acceptance* (`filter.mcmc_delayed_acceptance`, on by default): once the cloud's spread is below 10 % of every raw sample's range (16 raw samples or more, still emitter, no phase stage), each proposal is first screened with the second-order expansion of the completed ticks at the cloud's mean, and only those that pass are evaluated on the raw window; a second test with the screen's error keeps the target exact (Christen & Fox 2005). Under a phase stage the screen is a quadratic fitted before each sweep to the whole target's values at the cloud (used when its rms error is at most 0.5 nat), the survivors evaluated on the whole target. The counter `mcmc_exact_evaluations` (in `emloc twin --json`) tells how many proposals were evaluated exactly. *Estimate before the moves*: a tick whose importance weights need a move but keep ESS >= N/4 is estimated from those weights, and its tempering, resampling and moves run afterwards (`Filter::settle`; the daemon runs them after publishing, the twin at its next step: one code path, the same filter either way).\n\n";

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
