//! What every plot of the crate shares, so that the paper's figures
//! ([`crate::eval::figures`]) and the accuracy report
//! ([`crate::eval::report`]) read the same way: an embedded font (no system
//! fonts), lengths in km when the numbers are large, log axes with ticks at
//! the decades labelled with their unit ("100 m", "1 km"), legends drawn in
//! a strip of their own so they hide no data, and one drawing written both
//! as PNG and as SVG.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

/// The font family every plot uses: DejaVu Sans, registered from the
/// `dejavu` crate's bytes, so text renders the same on any machine.
pub const FONT: &str = "sans-serif";

/// Register the embedded font once. Every plotting entry point calls it.
///
/// # Errors
/// When the embedded font does not parse (it always does).
pub fn init_fonts() -> anyhow::Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
            && plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold()).is_ok()
    });
    anyhow::ensure!(ok, "the embedded DejaVu Sans font did not load");
    Ok(())
}

/// A unit for lengths on an axis: metres, or kilometres once the numbers
/// are large.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LengthUnit {
    /// Metres per unit.
    pub metres: f64,
    pub name: &'static str,
}

impl LengthUnit {
    pub const M: LengthUnit = LengthUnit { metres: 1.0, name: "m" };
    pub const KM: LengthUnit = LengthUnit {
        metres: 1000.0,
        name: "km",
    };

    /// km when the largest magnitude shown (m) reaches 10 km (tick labels
    /// would otherwise carry five digits), else m.
    pub fn for_magnitude(max_abs_m: f64) -> LengthUnit {
        if max_abs_m.is_finite() && max_abs_m >= 10_000.0 {
            Self::KM
        } else {
            Self::M
        }
    }

    /// The unit for values spread over `lo..hi` metres.
    pub fn for_range(lo_m: f64, hi_m: f64) -> LengthUnit {
        Self::for_magnitude(lo_m.abs().max(hi_m.abs()))
    }

    /// Metres in this unit.
    pub fn of(self, v_m: f64) -> f64 {
        v_m / self.metres
    }
}

/// A number with at most `digits` significant digits and no trailing zeros
/// ("2", "0.25", "12.5").
pub fn short_number(v: f64, digits: usize) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let mag = v.abs().log10().floor() as i32;
    let decimals = (digits as i32 - 1 - mag).max(0) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// A linear axis's tick label: the number without trailing zeros
/// ("-10", "122.5", "0.3").
pub fn tick_label(v: f64) -> String {
    let s = format!("{v:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

/// A length with its unit chosen by size, for log-axis ticks: "5 mm",
/// "20 cm", "100 m", "1 km", "20 km".
pub fn length_label(v_m: f64) -> String {
    let a = v_m.abs();
    let (value, unit) = if a >= 1000.0 {
        (v_m / 1000.0, "km")
    } else if a >= 1.0 || a == 0.0 {
        (v_m, "m")
    } else if a >= 0.01 {
        (v_m * 100.0, "cm")
    } else {
        (v_m * 1000.0, "mm")
    };
    format!("{} {unit}", short_number(value, 3))
}

/// A power of ten as "10⁻³", "10⁰", "10²" (the exponent rounded).
pub fn power_of_ten_label(v: f64) -> String {
    const SUP: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
    let e = v.log10().round() as i64;
    let mut s = String::from("10");
    if e < 0 {
        s.push('⁻');
    }
    for d in e.unsigned_abs().to_string().chars() {
        s.push(SUP[d.to_digit(10).unwrap_or(0) as usize]);
    }
    s
}

/// Tick positions of a log axis over `lo..hi` (both > 0): the decades
/// inside the range (labelled), and 2..9 times each decade (grid lines
/// only). When the range holds fewer than two decades, 2 and 5 times each
/// decade are labelled too, so an axis never shows a single label.
pub fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let (mut bold, mut light) = (Vec::new(), Vec::new());
    if !(lo > 0.0 && hi > lo && hi.is_finite()) {
        return (bold, light);
    }
    let first = lo.log10().floor() as i32;
    let last = hi.log10().ceil() as i32;
    let inside = |v: f64| v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9);
    let decades = (first..=last).map(|e| 10f64.powi(e)).filter(|v| inside(*v)).count();
    for e in first..=last {
        let d = 10f64.powi(e);
        for m in 1..10 {
            let v = d * f64::from(m);
            if !inside(v) {
                continue;
            }
            if m == 1 || (decades < 2 && (m == 2 || m == 5)) {
                bold.push(v);
            } else {
                light.push(v);
            }
        }
    }
    (bold, light)
}

/// A range that holds every finite value of `vals` with `pad` of its span
/// on each side (a span of at least `min_span`), or `None` when there is
/// no finite value.
pub fn padded_range(vals: impl IntoIterator<Item = f64>, pad: f64, min_span: f64) -> Option<(f64, f64)> {
    let (lo, hi) = vals
        .into_iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if lo > hi {
        return None;
    }
    let span = (hi - lo).max(min_span);
    let mid = 0.5 * (lo + hi);
    Some((mid - span * (0.5 + pad), mid + span * (0.5 + pad)))
}

/// The pieces of the polyline `pts` that lie within `lo..=hi` in y, cut
/// where it crosses a bound (drawing outside the axes would spill over
/// the frame: plotters does not clip).
pub fn clip_y(pts: &[(f64, f64)], lo: f64, hi: f64) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    let inside = |y: f64| y >= lo && y <= hi;
    let cross = |a: (f64, f64), b: (f64, f64), y: f64| (a.0 + (b.0 - a.0) * (y - a.1) / (b.1 - a.1), y);
    for (i, &p) in pts.iter().enumerate() {
        if !p.1.is_finite() {
            if cur.len() > 1 {
                out.push(std::mem::take(&mut cur));
            }
            cur.clear();
            continue;
        }
        let prev = if i > 0 && pts[i - 1].1.is_finite() {
            Some(pts[i - 1])
        } else {
            None
        };
        match (prev, inside(p.1)) {
            (None, true) => cur.push(p),
            (None, false) => {}
            (Some(q), true) => {
                if !inside(q.1) {
                    cur.push(cross(q, p, if q.1 > hi { hi } else { lo }));
                }
                cur.push(p);
            }
            (Some(q), false) => {
                if inside(q.1) {
                    cur.push(cross(q, p, if p.1 > hi { hi } else { lo }));
                    out.push(std::mem::take(&mut cur));
                } else if (q.1 > hi && p.1 < lo) || (q.1 < lo && p.1 > hi) {
                    // passes right through the range
                    let (a, b) = if q.1 > hi { (hi, lo) } else { (lo, hi) };
                    out.push(vec![cross(q, p, a), cross(q, p, b)]);
                }
            }
        }
    }
    if cur.len() > 1 {
        out.push(cur);
    }
    out
}

/// How a legend entry is drawn.
#[derive(Debug, Clone, Copy)]
pub enum Swatch {
    Line { color: RGBColor, width: u32 },
    Dashed { color: RGBColor, width: u32 },
    Dot { color: RGBColor, radius: i32 },
    Cross { color: RGBColor },
    Triangle { color: RGBColor },
    Band { color: RGBColor, opacity: f64 },
}

/// One legend entry.
#[derive(Debug, Clone)]
pub struct LegendEntry {
    pub swatch: Swatch,
    pub label: String,
}

impl LegendEntry {
    pub fn new(swatch: Swatch, label: impl Into<String>) -> Self {
        Self {
            swatch,
            label: label.into(),
        }
    }
}

/// Height in pixels of a legend strip of `entries` laid out in `columns`.
pub fn legend_height(entries: usize, columns: usize) -> u32 {
    let rows = entries.div_ceil(columns.max(1)) as u32;
    rows * 22 + 10
}

/// Draw `entries` in `area` (a strip outside every plot, so the legend
/// hides no data), `columns` to a row.
///
/// # Errors
/// The backend's drawing errors.
pub fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[LegendEntry],
    columns: usize,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let (w, _) = area.dim_in_pixel();
    let columns = columns.max(1);
    let col_w = (w as i32 - 20) / columns as i32;
    let font = (FONT, 15).into_font().color(&BLACK);
    for (i, e) in entries.iter().enumerate() {
        let x = 10 + (i % columns) as i32 * col_w;
        let y = 8 + (i / columns) as i32 * 22 + 8;
        let (a, b) = ((x + 2, y), (x + 30, y));
        match e.swatch {
            Swatch::Line { color, width } => {
                area.draw(&PathElement::new(vec![a, b], color.stroke_width(width)))?;
            }
            Swatch::Dashed { color, width } => {
                for k in 0..3 {
                    let s = x + 2 + k * 11;
                    area.draw(&PathElement::new(vec![(s, y), (s + 6, y)], color.stroke_width(width)))?;
                }
            }
            Swatch::Dot { color, radius } => {
                area.draw(&Circle::new((x + 16, y), radius, color.filled()))?;
            }
            Swatch::Cross { color } => {
                area.draw(&Cross::new((x + 16, y), 6, color.stroke_width(3)))?;
            }
            Swatch::Triangle { color } => {
                area.draw(&TriangleMarker::new((x + 16, y), 6, color.filled()))?;
            }
            Swatch::Band { color, opacity } => {
                area.draw(&Rectangle::new(
                    [(x + 2, y - 6), (x + 30, y + 6)],
                    color.mix(opacity).filled(),
                ))?;
            }
        }
        area.draw(&Text::new(e.label.clone(), (x + 38, y - 8), font.clone()))?;
    }
    Ok(())
}

/// A figure drawn once per backend: `draw` gets the whole canvas.
pub trait Figure {
    /// Canvas size in pixels.
    fn size(&self) -> (u32, u32);
    /// Draw on a white canvas.
    ///
    /// # Errors
    /// The backend's drawing errors.
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static;
}

/// Write `fig` as `<stem>.png` and `<stem>.svg` under `dir`; returns both
/// paths.
///
/// # Errors
/// A drawing or file error, naming the file.
pub fn write_png_svg(fig: &impl Figure, dir: &Path, stem: &str) -> anyhow::Result<[PathBuf; 2]> {
    use anyhow::Context as _;
    let png = dir.join(format!("{stem}.png"));
    let svg = dir.join(format!("{stem}.svg"));
    write_png(fig, &png).with_context(|| format!("writing {}", png.display()))?;
    write_svg(fig, &svg).with_context(|| format!("writing {}", svg.display()))?;
    Ok([png, svg])
}

/// Write `fig` as a PNG.
///
/// # Errors
/// A drawing or file error.
pub fn write_png(fig: &impl Figure, path: &Path) -> anyhow::Result<()> {
    init_fonts()?;
    let root = BitMapBackend::new(path, fig.size()).into_drawing_area();
    root.fill(&WHITE)?;
    fig.draw(&root)?;
    root.present()?;
    Ok(())
}

/// Write `fig` as an SVG.
///
/// # Errors
/// A drawing or file error.
pub fn write_svg(fig: &impl Figure, path: &Path) -> anyhow::Result<()> {
    init_fonts()?;
    let root = SVGBackend::new(path, fig.size()).into_drawing_area();
    root.fill(&WHITE)?;
    fig.draw(&root)?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn km_once_numbers_are_large() {
        assert_eq!(LengthUnit::for_magnitude(9_999.0), LengthUnit::M);
        assert_eq!(LengthUnit::for_magnitude(10_000.0), LengthUnit::KM);
        assert_eq!(LengthUnit::for_range(-150_000.0, 100_000.0), LengthUnit::KM);
        assert_eq!(LengthUnit::for_range(-800.0, 900.0), LengthUnit::M);
        assert_eq!(LengthUnit::for_magnitude(f64::NAN), LengthUnit::M);
        assert!((LengthUnit::KM.of(123_686.0) - 123.686).abs() < 1e-12);
    }

    #[test]
    fn length_labels_carry_their_unit() {
        assert_eq!(length_label(1000.0), "1 km");
        assert_eq!(length_label(20_000.0), "20 km");
        assert_eq!(length_label(100.0), "100 m");
        assert_eq!(length_label(1.0), "1 m");
        assert_eq!(length_label(0.1), "10 cm");
        assert_eq!(length_label(0.005), "5 mm");
        assert_eq!(length_label(2500.0), "2.5 km");
        assert_eq!(short_number(0.25, 3), "0.25");
        assert_eq!(tick_label(-10.0), "-10");
        assert_eq!(tick_label(122.5), "122.5");
        assert_eq!(tick_label(0.1 + 0.2), "0.3");
        assert_eq!(tick_label(-0.0), "0");
        assert_eq!(short_number(12.5, 3), "12.5");
    }

    #[test]
    fn powers_of_ten_are_superscripts() {
        assert_eq!(power_of_ten_label(1e-4), "10⁻⁴");
        assert_eq!(power_of_ten_label(1.0), "10⁰");
        assert_eq!(power_of_ten_label(100.0), "10²");
        assert_eq!(power_of_ten_label(1e12), "10¹²");
    }

    #[test]
    fn log_ticks_label_the_decades() {
        let (bold, light) = log_ticks(30.0, 20_000.0);
        assert_eq!(bold, vec![100.0, 1000.0, 10_000.0]);
        assert!(light.contains(&50.0) && light.contains(&2000.0) && light.contains(&20_000.0));
        assert!(!light.contains(&30_000.0) && !light.contains(&20.0));
        // under two decades: 1, 2, 5 labelled
        let (bold, _) = log_ticks(150.0, 4000.0);
        assert_eq!(bold, vec![200.0, 500.0, 1000.0, 2000.0]);
        assert!(log_ticks(0.0, 10.0).0.is_empty());
        assert!(log_ticks(10.0, 1.0).0.is_empty());
    }

    #[test]
    fn clipping_keeps_what_is_inside() {
        let pts = [(0.0, 0.0), (1.0, 10.0), (2.0, 0.0), (3.0, -10.0), (4.0, 10.0)];
        let parts = clip_y(&pts, -5.0, 5.0);
        assert_eq!(parts.len(), 3, "{parts:?}");
        assert_eq!(parts[0], vec![(0.0, 0.0), (0.5, 5.0)]);
        assert_eq!(parts[1], vec![(1.5, 5.0), (2.0, 0.0), (2.5, -5.0)]);
        assert_eq!(parts[2], vec![(3.25, -5.0), (3.75, 5.0)]);
        for p in parts.iter().flatten() {
            assert!(p.1 >= -5.0 && p.1 <= 5.0);
        }
        assert!(clip_y(&[(0.0, 9.0), (1.0, 8.0)], 0.0, 1.0).is_empty());
    }

    #[test]
    fn padded_range_covers_the_values() {
        let (lo, hi) = padded_range([1.0, 3.0, f64::NAN], 0.1, 0.0).unwrap();
        assert!((lo - 0.8).abs() < 1e-12 && (hi - 3.2).abs() < 1e-12);
        let (lo, hi) = padded_range([2.0], 0.0, 1.0).unwrap();
        assert!((lo - 1.5).abs() < 1e-12 && (hi - 2.5).abs() < 1e-12);
        assert!(padded_range([f64::NAN], 0.1, 1.0).is_none());
    }
}
