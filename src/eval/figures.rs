//! The paper's figures from one twin run (`emloc twin --plot DIR`), each
//! written as PNG and SVG:
//!
//! - Fig. 2 (`fig2_initial`): the initial cloud drawn from the uniform
//!   prior, with the truth and the receivers' tracks;
//! - Fig. 3 (`fig3_resampling`): the weighted cloud at one step before and
//!   after resampling, the weight in colour;
//! - Fig. 4 (`fig4_estimate`): the estimated x and y against time (the
//!   mean of Sect. 4.3) with the truth and a 2-sigma band, and below them
//!   the error with its band, zoomed on the converged part.
//!
//! The clouds are read between the calls of a tick through a
//! [`twin::Observer`]: "before resampling" is the cloud with the step's
//! motion applied and weighted by the step's whole likelihood (Algorithm 1,
//! line 12: w_k = w_{k-1} p(d_k | m_k), normalised); "after" is the cloud
//! the step ends with. For `paper` (and `sir`, `liu_west` when they
//! resample) that is the resampled cloud with weights 1/N; `resample_move`
//! lets the step's likelihood in by tempering, each stage resampled and
//! moved by Metropolis sweeps, so its "after" is resampled and moved; on a
//! step whose weights keep ESS >= N/2 it does not resample at all, and the
//! figure says so.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::eval::plotting::{
    clip_y, draw_legend, legend_height, padded_range, power_of_ten_label, tick_label, write_png_svg, Figure,
    LegendEntry, LengthUnit, Swatch, FONT,
};
use crate::eval::setup::EmitterFilter;
use crate::eval::twin::{self, Observer};
use crate::filter::{normalise, Estimate};
use crate::model::scenario::Scenario;

/// Most particles drawn in a cloud; beyond it a systematic subset plus
/// the heaviest particles (an SVG of a million dots helps nobody).
pub const MAX_DRAWN: usize = 20_000;

/// Weights shown in colour from this fraction of the largest one up.
pub const WEIGHT_FLOOR: f64 = 1e-4;

/// Positions (x, y, m) and normalised weights of a cloud.
#[derive(Debug, Clone, Default)]
pub struct Cloud {
    pub x_m: Vec<f64>,
    pub y_m: Vec<f64>,
    pub w: Vec<f64>,
}

impl Cloud {
    fn of(filter: &EmitterFilter, extra_logw: Option<&[f64]>) -> Cloud {
        let p = filter.particles();
        let mut lw: Vec<f64> = match extra_logw {
            Some(l) => p
                .logw
                .iter()
                .zip(l)
                .map(|(a, b)| {
                    let v = a + b;
                    if v.is_nan() {
                        f64::NEG_INFINITY
                    } else {
                        v
                    }
                })
                .collect(),
            None => p.logw.clone(),
        };
        let mut w = Vec::new();
        if normalise(&mut lw, &mut w).is_none() {
            w = vec![1.0 / p.len().max(1) as f64; p.len()];
        }
        Cloud {
            x_m: p.pos[0].clone(),
            y_m: p.pos[1].clone(),
            w,
        }
    }

    pub fn len(&self) -> usize {
        self.w.len()
    }

    pub fn is_empty(&self) -> bool {
        self.w.is_empty()
    }

    /// Effective sample size of the weights.
    pub fn ess(&self) -> f64 {
        let s2: f64 = self.w.iter().map(|w| w * w).sum();
        if s2 > 0.0 {
            1.0 / s2
        } else {
            0.0
        }
    }

    /// Whether every weight is the same (to round-off).
    pub fn equal_weights(&self) -> bool {
        let n = self.len() as f64;
        self.w.iter().all(|w| (w * n - 1.0).abs() < 1e-9)
    }

    /// The indices drawn, lightest first (so the heaviest lie on top):
    /// all of them up to [`MAX_DRAWN`], else a systematic subset and the
    /// heaviest tenth of the budget.
    fn drawn(&self) -> Vec<usize> {
        let n = self.len();
        let mut idx: Vec<usize> = if n <= MAX_DRAWN {
            (0..n).collect()
        } else {
            let mut by_w: Vec<usize> = (0..n).collect();
            by_w.sort_by(|&a, &b| self.w[b].total_cmp(&self.w[a]));
            let mut v: Vec<usize> = by_w[..MAX_DRAWN / 10].to_vec();
            let stride = n as f64 / (MAX_DRAWN - MAX_DRAWN / 10) as f64;
            v.extend((0..MAX_DRAWN - MAX_DRAWN / 10).map(|i| (i as f64 * stride) as usize));
            v.sort_unstable();
            v.dedup();
            v
        };
        idx.sort_by(|&a, &b| self.w[a].total_cmp(&self.w[b]).then(a.cmp(&b)));
        idx
    }
}

/// What the figures need from one run.
#[derive(Debug, Clone)]
pub struct Capture {
    pub scenario: Scenario,
    pub run_seed: u64,
    pub method: String,
    pub resampling: String,
    pub initial: Cloud,
    /// The step of Fig. 3 (1-based).
    pub plot_step: u64,
    pub before: Cloud,
    pub after: Cloud,
    /// Whether the filter resampled at `plot_step`.
    pub resampled: bool,
    /// Tempering stages at `plot_step` (`resample_move`).
    pub temper_stages: u64,
    pub estimates: Vec<Estimate>,
}

struct Recorder {
    plot_step: u64,
    initial: Cloud,
    before: Cloud,
    after: Cloud,
    stages_before: u64,
    temper_stages: u64,
    resampled: bool,
}

impl Observer for Recorder {
    fn start(&mut self, filter: &EmitterFilter) {
        self.initial = Cloud::of(filter, None);
    }
    fn wants_open(&self, k: u64) -> bool {
        k == self.plot_step
    }
    fn open(&mut self, _k: u64, filter: &EmitterFilter) {
        self.before = Cloud::of(filter, Some(&filter.state().pending));
        self.stages_before = filter.counters().temper_stages;
    }
    fn closed(&mut self, k: u64, filter: &EmitterFilter, e: &Estimate) {
        if k == self.plot_step {
            self.after = Cloud::of(filter, None);
            self.resampled = e.resampled;
            self.temper_stages = filter.counters().temper_stages - self.stages_before;
        }
    }
}

/// Run the twin of `s` once (seed `run_seed`), capturing the clouds of
/// Figs. 2-3 at step `plot_step` and every estimate.
///
/// # Errors
/// `plot_step` outside `1..=s.steps`.
pub fn capture(s: &Scenario, run_seed: u64, plot_step: u64) -> anyhow::Result<Capture> {
    anyhow::ensure!(
        (1..=u64::from(s.steps)).contains(&plot_step),
        "--plot-step {plot_step} is outside the scenario's steps 1..={}",
        s.steps
    );
    let data = twin::simulate(s, run_seed);
    let mut rec = Recorder {
        plot_step,
        initial: Cloud::default(),
        before: Cloud::default(),
        after: Cloud::default(),
        stages_before: 0,
        temper_stages: 0,
        resampled: false,
    };
    let r = twin::run_observed(s, run_seed, &data, &mut rec);
    Ok(Capture {
        scenario: s.clone(),
        run_seed,
        method: twin::serde_name(&s.method()),
        resampling: twin::serde_name(&s.filter.resampling),
        initial: rec.initial,
        plot_step,
        before: rec.before,
        after: rec.after,
        resampled: rec.resampled,
        temper_stages: rec.temper_stages,
        estimates: r.estimates,
    })
}

/// The default step of Fig. 3: the paper's t = 6 s, or the last step of a
/// shorter run.
pub fn default_plot_step(s: &Scenario) -> u64 {
    let paper = (6.0 / s.dt_s).round().max(1.0) as u64;
    paper.min(u64::from(s.steps))
}

/// Write the three figures under `dir` (created if missing); returns the
/// files written.
///
/// # Errors
/// A drawing or file error naming the file.
pub fn write_all(c: &Capture, dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut out = Vec::new();
    out.extend(write_png_svg(&Fig2 { c }, dir, "fig2_initial")?);
    out.extend(write_png_svg(&Fig3 { c }, dir, "fig3_resampling")?);
    out.extend(write_png_svg(&Fig4 { c }, dir, "fig4_estimate")?);
    Ok(out)
}

const TRUTH: RGBColor = RGBColor(220, 20, 20);
const CLOUD: RGBColor = RGBColor(40, 90, 200);
const RX: RGBColor = RGBColor(0, 140, 70);
const GREY: RGBColor = RGBColor(120, 120, 120);

fn truth_xy(c: &Capture, t_s: f64) -> [f64; 2] {
    let g = c.scenario.truth().emitter.position_at(t_s);
    [g[0], g[1]]
}

fn title_font() -> FontDesc<'static> {
    (FONT, 20).into_font()
}

fn note_font() -> TextStyle<'static> {
    (FONT, 14).into_font().color(&GREY)
}

/// The x-y plane: equal scales on both axes in `unit`.
struct Plane {
    x: (f64, f64),
    y: (f64, f64),
    unit: LengthUnit,
}

impl Plane {
    fn around(xs: impl Iterator<Item = f64>, ys: impl Iterator<Item = f64>, aspect: f64) -> Plane {
        let (x0, x1) = padded_range(xs, 0.04, 10.0).unwrap_or((-1.0, 1.0));
        let (y0, y1) = padded_range(ys, 0.04, 10.0).unwrap_or((-1.0, 1.0));
        // widen the narrower side to the plot's aspect (width / height)
        let (mut w, mut h) = (x1 - x0, y1 - y0);
        if w / h < aspect {
            w = h * aspect;
        } else {
            h = w / aspect;
        }
        let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
        let x = (cx - w / 2.0, cx + w / 2.0);
        let y = (cy - h / 2.0, cy + h / 2.0);
        let unit = LengthUnit::for_magnitude(x.0.abs().max(x.1.abs()).max(y.0.abs()).max(y.1.abs()));
        Plane { x, y, unit }
    }
}

type PlaneChart<'a, DB> =
    ChartContext<'a, DB, Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>>;

fn plane_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    caption: &str,
    p: &Plane,
) -> anyhow::Result<PlaneChart<'a, DB>>
where
    DB::ErrorType: 'static,
{
    let u = p.unit;
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 17))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(u.of(p.x.0)..u.of(p.x.1), u.of(p.y.0)..u.of(p.y.1))?;
    chart
        .configure_mesh()
        .x_desc(format!("x, east ({})", u.name))
        .y_desc(format!("y, north ({})", u.name))
        .x_label_formatter(&|v| tick_label(*v))
        .y_label_formatter(&|v| tick_label(*v))
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(WHITE.mix(0.0))
        .bold_line_style(BLACK.mix(0.08))
        .draw()?;
    Ok(chart)
}

fn draw_truth<DB: DrawingBackend>(chart: &mut PlaneChart<'_, DB>, p: &Plane, g: [f64; 2]) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let u = p.unit;
    chart.draw_series(std::iter::once(Cross::new(
        (u.of(g[0]), u.of(g[1])),
        9,
        TRUTH.stroke_width(4),
    )))?;
    Ok(())
}

/// Fig. 2.
struct Fig2<'a> {
    c: &'a Capture,
}

impl Figure for Fig2<'_> {
    fn size(&self) -> (u32, u32) {
        (1000, 820)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let c = self.c;
        let s = &c.scenario;
        let (top, rest) = root.split_vertically(36);
        top.titled(
            &format!(
                "Fig. 2 - the initial particles ({} particles from the uniform prior), run seed {}",
                c.initial.len(),
                c.run_seed
            ),
            title_font(),
        )?;
        let entries = vec![
            LegendEntry::new(
                Swatch::Dot {
                    color: CLOUD,
                    radius: 3,
                },
                "particle (equal weights 1/N)",
            ),
            LegendEntry::new(
                Swatch::Dashed { color: GREY, width: 2 },
                "prior box (filter.prior_min_m .. prior_max_m)",
            ),
            LegendEntry::new(Swatch::Cross { color: TRUTH }, "true emitter"),
            LegendEntry::new(
                Swatch::Line { color: RX, width: 3 },
                format!("receiver track over the run ({:.0} s)", s.dt_s * f64::from(s.steps)),
            ),
            LegendEntry::new(Swatch::Triangle { color: RX }, "receiver at t = 0"),
        ];
        let lh = legend_height(entries.len(), 2);
        let (plot, legend) = rest.split_vertically(rest.dim_in_pixel().1 - lh);
        let truth = s.truth();
        let t_end = s.dt_s * f64::from(s.steps);
        let [lo, hi] = [s.filter.prior_min_m, s.filter.prior_max_m];
        let rx_x = truth
            .receivers
            .iter()
            .flat_map(|r| [r.state_at(0.0).position_m[0], r.state_at(t_end).position_m[0]]);
        let rx_y = truth
            .receivers
            .iter()
            .flat_map(|r| [r.state_at(0.0).position_m[1], r.state_at(t_end).position_m[1]]);
        let g = truth_xy(c, 0.0);
        let (pw, ph) = plot.dim_in_pixel();
        let plane = Plane::around(
            [lo[0], hi[0], g[0]].into_iter().chain(rx_x),
            [lo[1], hi[1], g[1]].into_iter().chain(rx_y),
            f64::from(pw.saturating_sub(100).max(1)) / f64::from(ph.saturating_sub(80).max(1)),
        );
        let u = plane.unit;
        let mut chart = plane_chart(&plot, "x-y plane (z not shown); equal scales", &plane)?;
        chart.draw_series(c.initial.drawn().into_iter().map(|i| {
            Circle::new(
                (u.of(c.initial.x_m[i]), u.of(c.initial.y_m[i])),
                2,
                CLOUD.mix(0.7).filled(),
            )
        }))?;
        let corners = [
            (lo[0], lo[1]),
            (hi[0], lo[1]),
            (hi[0], hi[1]),
            (lo[0], hi[1]),
            (lo[0], lo[1]),
        ];
        chart.draw_series(DashedLineSeries::new(
            corners.iter().map(|&(x, y)| (u.of(x), u.of(y))),
            8,
            5,
            GREY.stroke_width(2),
        ))?;
        for r in &truth.receivers {
            let a = r.state_at(0.0).position_m;
            let b = r.state_at(t_end).position_m;
            chart.draw_series(LineSeries::new(
                [(u.of(a[0]), u.of(a[1])), (u.of(b[0]), u.of(b[1]))],
                RX.stroke_width(3),
            ))?;
            chart.draw_series(std::iter::once(TriangleMarker::new(
                (u.of(a[0]), u.of(a[1])),
                7,
                RX.filled(),
            )))?;
            chart.draw_series(std::iter::once(
                EmptyElement::at((u.of(a[0]), u.of(a[1])))
                    + Text::new(r.id.clone(), (6, 6), (FONT, 14).into_font().color(&RX)),
            ))?;
        }
        draw_truth(&mut chart, &plane, g)?;
        draw_legend(&legend, &entries, 2)?;
        Ok(())
    }
}

/// Fig. 3.
struct Fig3<'a> {
    c: &'a Capture,
}

fn weight_color(rel: f64) -> RGBColor {
    // log10 of the weight over the largest, WEIGHT_FLOOR..1 onto 0..1
    let floor = WEIGHT_FLOOR.log10();
    let h = ((rel.max(1e-300).log10() - floor) / -floor).clamp(0.0, 1.0);
    ViridisRGB::get_color(h)
}

impl Fig3<'_> {
    fn what_after(&self) -> String {
        let c = self.c;
        match (c.method.as_str(), c.resampled) {
            ("resample_move", true) => format!(
                "after the step: {} tempering stage(s), each resampled ({}) and moved by Metropolis sweeps",
                c.temper_stages, c.resampling
            ),
            ("resample_move", false) => {
                "after the step: ESS stayed >= threshold, reweighted only (no resampling, no move)".to_string()
            }
            ("liu_west", true) => format!("after resampling ({}) and the Liu-West shrink and jitter", c.resampling),
            (_, true) => format!("after resampling ({}), weights 1/N", c.resampling),
            (_, false) => "after the step: ESS stayed >= threshold, not resampled".to_string(),
        }
    }
}

impl Figure for Fig3<'_> {
    fn size(&self) -> (u32, u32) {
        (1400, 760)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let c = self.c;
        let s = &c.scenario;
        let t_s = s.dt_s * c.plot_step as f64;
        let (top, rest) = root.split_vertically(76);
        top.titled(
            &format!(
                "Fig. 3 - the weighted cloud at step {} (t = {} s), method {}, run seed {}",
                c.plot_step, t_s, c.method, c.run_seed
            ),
            title_font(),
        )?;
        top.draw(&Text::new(
            "(a) before: the step's motion applied, weights w = w_prev p(d | m), normalised (Algorithm 1, line 12); colour: weight / largest weight",
            (20, 34),
            note_font(),
        ))?;
        let entries = vec![
            LegendEntry::new(Swatch::Cross { color: TRUTH }, "true emitter"),
            LegendEntry::new(
                Swatch::Dot {
                    color: weight_color(1.0),
                    radius: 3,
                },
                "particle, coloured by weight (scale on the right)",
            ),
        ];
        let lh = legend_height(entries.len(), 2);
        let (body, legend) = rest.split_vertically(rest.dim_in_pixel().1 - lh);
        let (panels, bar) = body.split_horizontally(body.dim_in_pixel().0 - 110);
        let halves = panels.split_evenly((1, 2));
        let g = truth_xy(c, t_s);
        let (pw, ph) = halves[0].dim_in_pixel();
        let both = |f: fn(&Cloud) -> &Vec<f64>| {
            let (a, b) = (f(&c.before), f(&c.after));
            a.iter().chain(b.iter()).copied().collect::<Vec<f64>>()
        };
        let plane = Plane::around(
            both(|k| &k.x_m).into_iter().chain([g[0]]),
            both(|k| &k.y_m).into_iter().chain([g[1]]),
            f64::from(pw.saturating_sub(100).max(1)) / f64::from(ph.saturating_sub(80).max(1)),
        );
        let u = plane.unit;
        let panels = [
            (
                &c.before,
                format!("(a) before resampling: ESS {:.0} of {}", c.before.ess(), c.before.len()),
            ),
            (
                &c.after,
                format!(
                    "(b) {}",
                    if c.after.equal_weights() {
                        format!("after: {} particles, equal weights", c.after.len())
                    } else {
                        format!("after: ESS {:.0} of {}", c.after.ess(), c.after.len())
                    }
                ),
            ),
        ];
        for ((cloud, caption), area) in panels.iter().zip(halves.iter()) {
            let mut chart = plane_chart(area, caption, &plane)?;
            let wmax = cloud.w.iter().copied().fold(0.0, f64::max);
            chart.draw_series(cloud.drawn().into_iter().map(|i| {
                let rel = if wmax > 0.0 { cloud.w[i] / wmax } else { 1.0 };
                Circle::new(
                    (u.of(cloud.x_m[i]), u.of(cloud.y_m[i])),
                    if rel >= 0.1 { 3 } else { 2 },
                    weight_color(rel).filled(),
                )
            }))?;
            draw_truth(&mut chart, &plane, g)?;
        }
        top.draw(&Text::new(format!("(b) {}", self.what_after()), (20, 54), note_font()))?;
        // colour bar: weight over the largest, log scale
        let (_, bh) = bar.dim_in_pixel();
        let (y0, y1) = (60i32, bh as i32 - 70);
        bar.draw(&Text::new("weight /", (10, 14), (FONT, 14).into_font()))?;
        bar.draw(&Text::new("largest", (10, 30), (FONT, 14).into_font()))?;
        let steps = 100;
        for k in 0..steps {
            let h0 = y0 + (y1 - y0) * k / steps;
            let h1 = y0 + (y1 - y0) * (k + 1) / steps;
            let rel = 10f64.powf(WEIGHT_FLOOR.log10() * f64::from(k) / f64::from(steps));
            bar.draw(&Rectangle::new([(12, h0), (36, h1 + 1)], weight_color(rel).filled()))?;
        }
        bar.draw(&Rectangle::new([(12, y0), (36, y1)], BLACK.stroke_width(1)))?;
        let decades = -WEIGHT_FLOOR.log10().round() as i32;
        for d in 0..=decades {
            let y = y0 + (y1 - y0) * d / decades;
            bar.draw(&PathElement::new(vec![(36, y), (42, y)], BLACK.stroke_width(1)))?;
            let label = if d == decades {
                format!("≤{}", power_of_ten_label(10f64.powi(-d)))
            } else {
                power_of_ten_label(10f64.powi(-d))
            };
            bar.draw(&Text::new(label, (46, y - 8), (FONT, 14).into_font()))?;
        }
        draw_legend(&legend, &entries, 2)?;
        Ok(())
    }
}

/// Fig. 4.
struct Fig4<'a> {
    c: &'a Capture,
}

impl Figure for Fig4<'_> {
    fn size(&self) -> (u32, u32) {
        (1400, 900)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let c = self.c;
        let (top, rest) = root.split_vertically(36);
        top.titled(
            &format!(
                "Fig. 4 - the estimated position against time (mean of the cloud, Sect. 4.3), method {}, {} particles, run seed {}",
                c.method,
                c.initial.len(),
                c.run_seed
            ),
            title_font(),
        )?;
        let entries = vec![
            LegendEntry::new(Swatch::Line { color: CLOUD, width: 2 }, "estimate (mean of the cloud)"),
            LegendEntry::new(
                Swatch::Band {
                    color: CLOUD,
                    opacity: 0.25,
                },
                "estimate ± 2σ (σ: the cloud's standard deviation)",
            ),
            LegendEntry::new(Swatch::Dashed { color: TRUTH, width: 2 }, "truth"),
        ];
        let lh = legend_height(entries.len(), 3);
        let (body, legend) = rest.split_vertically(rest.dim_in_pixel().1 - lh);
        let grid = body.split_evenly((2, 2));
        let t: Vec<f64> = c.estimates.iter().map(|e| e.t_s).collect();
        let t_end = t.last().copied().unwrap_or(1.0);
        for axis in 0..2 {
            let name = ["x", "y"][axis];
            let est: Vec<f64> = c.estimates.iter().map(|e| e.mean_m[axis]).collect();
            let sd: Vec<f64> = c
                .estimates
                .iter()
                .map(|e| e.cov_m2[axis][axis].max(0.0).sqrt())
                .collect();
            let truth: Vec<f64> = t.iter().map(|&ts| truth_xy(c, ts)[axis]).collect();
            // top: the estimate and the truth
            let vals = est
                .iter()
                .zip(&sd)
                .flat_map(|(m, s)| [m - 2.0 * s, m + 2.0 * s])
                .chain(truth.iter().copied());
            let (lo, hi) = padded_range(vals, 0.03, 10.0).unwrap_or((-1.0, 1.0));
            let u = LengthUnit::for_range(lo, hi);
            let mut chart = ChartBuilder::on(&grid[axis])
                .caption(format!("({}) {name} estimate and truth", ["a", "b"][axis]), (FONT, 17))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(0.0..t_end, u.of(lo)..u.of(hi))?;
            chart
                .configure_mesh()
                .x_desc("time (s)")
                .y_desc(format!("{name} ({})", u.name))
                .x_label_formatter(&|v| tick_label(*v))
                .y_label_formatter(&|v| tick_label(*v))
                .label_style((FONT, 14))
                .axis_desc_style((FONT, 15))
                .light_line_style(WHITE.mix(0.0))
                .bold_line_style(BLACK.mix(0.08))
                .draw()?;
            draw_band(&mut chart, &t, &est, &sd, 0.0, u, (u.of(lo), u.of(hi)))?;
            chart.draw_series(LineSeries::new(
                t.iter().zip(&est).map(|(&ts, &m)| (ts, u.of(m))),
                CLOUD.stroke_width(2),
            ))?;
            chart.draw_series(DashedLineSeries::new(
                t.iter().zip(&truth).map(|(&ts, &g)| (ts, u.of(g))),
                8,
                5,
                TRUTH.stroke_width(2),
            ))?;
            // bottom: the error, zoomed on the converged second half
            let err: Vec<f64> = est.iter().zip(&truth).map(|(m, g)| m - g).collect();
            let half = err.len() / 2;
            let reach = err[half..]
                .iter()
                .zip(&sd[half..])
                .map(|(e, s)| e.abs() + 2.0 * s)
                .fold(0.0, f64::max)
                * 1.3;
            let reach = if reach > 0.0 { reach } else { 1.0 };
            let clipped = err.iter().zip(&sd).any(|(e, s)| e.abs() + 2.0 * s > reach);
            let ue = LengthUnit::for_magnitude(reach);
            let mut chart = ChartBuilder::on(&grid[2 + axis])
                .caption(
                    format!(
                        "({}) {name} error (estimate − truth) ± 2σ{}",
                        ["c", "d"][axis],
                        if clipped {
                            ", zoomed: the first steps run off the scale"
                        } else {
                            ""
                        }
                    ),
                    (FONT, 17),
                )
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(0.0..t_end, -ue.of(reach)..ue.of(reach))?;
            chart
                .configure_mesh()
                .x_desc("time (s)")
                .y_desc(format!("{name} error ({})", ue.name))
                .x_label_formatter(&|v| tick_label(*v))
                .y_label_formatter(&|v| tick_label(*v))
                .label_style((FONT, 14))
                .axis_desc_style((FONT, 15))
                .light_line_style(WHITE.mix(0.0))
                .bold_line_style(BLACK.mix(0.08))
                .draw()?;
            let zeros = vec![0.0; err.len()];
            let lim = (-ue.of(reach), ue.of(reach));
            draw_band(&mut chart, &t, &err, &sd, 0.0, ue, lim)?;
            let pts: Vec<(f64, f64)> = t.iter().zip(&err).map(|(&ts, &e)| (ts, ue.of(e))).collect();
            for part in clip_y(&pts, lim.0, lim.1) {
                chart.draw_series(LineSeries::new(part, CLOUD.stroke_width(2)))?;
            }
            chart.draw_series(DashedLineSeries::new(
                t.iter().zip(&zeros).map(|(&ts, &z)| (ts, z)),
                8,
                5,
                TRUTH.stroke_width(2),
            ))?;
        }
        draw_legend(&legend, &entries, 3)?;
        Ok(())
    }
}

/// Shade `mid +- 2 sd` (shifted by `offset`, m) in `unit`, clamped to
/// `lim` (a vertical band clamped bound by bound is exactly its clip).
fn draw_band<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    t: &[f64],
    mid: &[f64],
    sd: &[f64],
    offset: f64,
    unit: LengthUnit,
    lim: (f64, f64),
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let clamp = |v: f64| unit.of(v + offset).clamp(lim.0, lim.1);
    let mut poly: Vec<(f64, f64)> = t
        .iter()
        .zip(mid)
        .zip(sd)
        .map(|((&ts, m), s)| (ts, clamp(m + 2.0 * s)))
        .collect();
    poly.extend(
        t.iter()
            .zip(mid)
            .zip(sd)
            .rev()
            .map(|((&ts, m), s)| (ts, clamp(m - 2.0 * s))),
    );
    chart.draw_series(std::iter::once(Polygon::new(poly, CLOUD.mix(0.25).filled())))?;
    Ok(())
}
