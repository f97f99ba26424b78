//! A receiver's reported track from outside the simulator: points (time,
//! position in the scenario's frame, and the accuracy the source claimed),
//! from a SigMF recording's capture geolocations, a GPX file or a CSV file,
//! interpolated to any time (docs/SIGNALS.md).
//!
//! Times are seconds on the scenario's clock (t = 0 at the epoch, the ticks
//! at k dt): absolute times (GPX, RFC 3339, Unix seconds) are read against
//! an [`Epoch`]. Geodetic positions go through the scenario's frame
//! ([`crate::model::geodetic::LocalFrame`]).

use std::path::Path;

use crate::model::geodetic::{Geodetic, LocalFrame};
use crate::model::propagation::Vec3;

/// The UTC instant of the scenario's t = 0: whole seconds and nanoseconds
/// since the Unix epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Epoch {
    pub secs: i64,
    pub nanos: u32,
}

impl Epoch {
    /// Parse an RFC 3339 time.
    pub fn parse(s: &str) -> Option<Self> {
        crate::service::sigmf::parse_datetime(s).map(|(secs, nanos)| Self { secs, nanos })
    }

    /// Scenario time of an absolute instant, s (exact to the nanosecond for
    /// the differences a recording spans).
    pub fn seconds_to(&self, secs: i64, nanos: u32) -> f64 {
        (secs - self.secs) as f64 + (f64::from(nanos) - f64::from(self.nanos)) * 1e-9
    }

    /// The absolute instant of scenario time `t_s`.
    pub fn at(&self, t_s: f64) -> (i64, u32) {
        let whole = t_s.floor();
        let mut nanos = (((t_s - whole) * 1e9).round() as i64) + i64::from(self.nanos);
        let mut secs = self.secs + whole as i64;
        secs += nanos.div_euclid(1_000_000_000);
        nanos = nanos.rem_euclid(1_000_000_000);
        (secs, nanos as u32)
    }
}

/// One reported position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackPoint {
    pub t_s: f64,
    pub position_m: Vec3,
    /// The source's claimed 1-sigma accuracy, horizontal and vertical, m.
    pub sigma_m: Option<[f64; 2]>,
}

/// Why a track cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

/// Time-ordered points, interpolated linearly.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    points: Vec<TrackPoint>,
    /// How far past either end the end segment is extrapolated, s.
    pub max_extrapolate_s: f64,
}

/// The receiver's state from a track at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackState {
    pub position_m: Vec3,
    pub velocity_mps: Vec3,
    pub sigma_m: Option<[f64; 2]>,
}

impl Track {
    /// A track from points in any order (sorted here; repeated times keep
    /// the first).
    pub fn new(mut points: Vec<TrackPoint>) -> Self {
        points.retain(|p| p.t_s.is_finite() && p.position_m.iter().all(|v| v.is_finite()));
        points.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        // points closer than a microsecond are one report (and would make
        // the velocity's division blow up)
        points.dedup_by(|b, a| b.t_s - a.t_s < 1e-6);
        let spacing = if points.len() >= 2 {
            (points[points.len() - 1].t_s - points[0].t_s) / (points.len() - 1) as f64
        } else {
            0.0
        };
        Self {
            points,
            max_extrapolate_s: spacing.max(1.0),
        }
    }

    pub fn points(&self) -> &[TrackPoint] {
        &self.points
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The largest speed between consecutive points, m/s.
    pub fn max_speed_mps(&self) -> f64 {
        self.points
            .windows(2)
            .map(|w| {
                let d =
                    crate::model::propagation::norm(crate::model::propagation::sub(w[1].position_m, w[0].position_m));
                d / (w[1].t_s - w[0].t_s)
            })
            .fold(0.0, f64::max)
    }

    /// Position (linear between the neighbouring points), velocity (that
    /// segment's) and accuracy at `t_s`; `None` beyond the ends by more
    /// than `max_extrapolate_s`. One point is a still receiver.
    pub fn state_at(&self, t_s: f64) -> Option<TrackState> {
        let p = &self.points;
        match p.len() {
            0 => None,
            1 => Some(TrackState {
                position_m: p[0].position_m,
                velocity_mps: [0.0; 3],
                sigma_m: p[0].sigma_m,
            }),
            n => {
                if t_s < p[0].t_s - self.max_extrapolate_s || t_s > p[n - 1].t_s + self.max_extrapolate_s {
                    return None;
                }
                let i = p.partition_point(|q| q.t_s <= t_s).clamp(1, n - 1);
                let (a, b) = (&p[i - 1], &p[i]);
                let dt = b.t_s - a.t_s;
                let w = (t_s - a.t_s) / dt;
                let v: Vec3 = std::array::from_fn(|k| (b.position_m[k] - a.position_m[k]) / dt);
                let pos: Vec3 = std::array::from_fn(|k| a.position_m[k] + (b.position_m[k] - a.position_m[k]) * w);
                let sigma_m = match (a.sigma_m, b.sigma_m) {
                    (Some(x), Some(y)) => Some([x[0].max(y[0]), x[1].max(y[1])]),
                    (x, y) => x.or(y),
                };
                let finite = pos.iter().chain(&v).all(|x| x.is_finite());
                finite.then_some(TrackState {
                    position_m: pos,
                    velocity_mps: v,
                    sigma_m,
                })
            }
        }
    }
}

fn read_text(path: &Path) -> Result<String, TrackError> {
    std::fs::read_to_string(path).map_err(|source| TrackError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Read a track file: GPX (`.gpx`, or text that starts with `<`) or CSV.
///
/// # Errors
/// [`TrackError`] for an unreadable or malformed file, or one with no
/// points.
pub fn read_file(path: &Path, frame: &LocalFrame, epoch: Option<Epoch>) -> Result<Track, TrackError> {
    let text = read_text(path)?;
    let name = path.display().to_string();
    let is_gpx = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("gpx")) || text.trim_start().starts_with('<');
    let points = if is_gpx {
        parse_gpx(&text, frame, epoch)
    } else {
        parse_csv(&text, frame, epoch)
    }
    .map_err(|message| TrackError::Invalid {
        path: name.clone(),
        message,
    })?;
    if points.is_empty() {
        return Err(TrackError::Invalid {
            path: name,
            message: "no track points".into(),
        });
    }
    Ok(Track::new(points))
}

fn epoch_needed(epoch: Option<Epoch>) -> Result<Epoch, String> {
    epoch.ok_or_else(|| {
        "its times are absolute, and the recording has no core:datetime to place them: give --epoch".to_string()
    })
}

/// GPX 1.0/1.1 track points (`trkpt`, `rtept` or `wpt` with `lat`, `lon`,
/// `ele`, `time`; `hdop`/`vdop` are not accuracies and are ignored).
///
/// # Errors
/// One phrase: bad XML, a point without a time or with bad coordinates.
pub fn parse_gpx(text: &str, frame: &LocalFrame, epoch: Option<Epoch>) -> Result<Vec<TrackPoint>, String> {
    gpx_points(text, frame, epoch).map_err(|e| one_line(&e))
}

/// `e` on one line: the XML and CSV parsers quote the input they stopped
/// at, which may hold line breaks.
fn one_line(e: &str) -> String {
    e.replace('\r', "\\r").replace('\n', "\\n")
}

fn gpx_points(text: &str, frame: &LocalFrame, epoch: Option<Epoch>) -> Result<Vec<TrackPoint>, String> {
    use quick_xml::events::Event;
    let mut reader = quick_xml::Reader::from_str(text);
    let mut out = Vec::new();
    let mut current: Option<(f64, f64, f64, Option<f64>)> = None;
    let mut field: Option<&'static str> = None;
    let mut count = 0usize;
    loop {
        let ev = reader
            .read_event()
            .map_err(|e| format!("not GPX: XML error at byte {}: {e}", reader.buffer_position()))?;
        match ev {
            Event::Empty(e) if matches!(e.local_name().as_ref(), b"trkpt" | b"rtept" | b"wpt") => {
                return Err(format!("track point {} has no <time>", count + 1));
            }
            Event::Start(e) if matches!(e.local_name().as_ref(), b"trkpt" | b"rtept" | b"wpt") => {
                count += 1;
                let (mut lat, mut lon) = (None, None);
                for a in e.attributes().flatten() {
                    let v = std::str::from_utf8(&a.value)
                        .ok()
                        .and_then(|s| s.trim().parse::<f64>().ok());
                    match a.key.local_name().as_ref() {
                        b"lat" => lat = v,
                        b"lon" => lon = v,
                        _ => {}
                    }
                }
                let (lat, lon) = lat
                    .zip(lon)
                    .filter(|(la, lo)| (-90.0..=90.0).contains(la) && (-180.0..=180.0).contains(lo))
                    .ok_or_else(|| format!("track point {count}: lat and lon must be degrees in range"))?;
                current = Some((lat, lon, 0.0, None));
            }
            Event::Start(e) if current.is_some() => {
                field = match e.local_name().as_ref() {
                    b"ele" => Some("ele"),
                    b"time" => Some("time"),
                    _ => None,
                };
            }
            Event::Text(t) if current.is_some() && field.is_some() => {
                let s = t.decode().map_err(|e| format!("track point {count}: {e}"))?;
                let s = s.trim();
                let cur = current.as_mut().expect("checked");
                match field {
                    Some("ele") => {
                        cur.2 = s
                            .parse::<f64>()
                            .ok()
                            .filter(|v| v.is_finite())
                            .ok_or_else(|| format!("track point {count}: ele {s:?} is not a number"))?
                    }
                    Some("time") => {
                        let (secs, nanos) = crate::service::sigmf::parse_datetime(s)
                            .ok_or_else(|| format!("track point {count}: time {s:?} is not an RFC 3339 time"))?;
                        cur.3 = Some(epoch_needed(epoch)?.seconds_to(secs, nanos));
                    }
                    _ => {}
                }
            }
            Event::End(e) => {
                if matches!(e.local_name().as_ref(), b"trkpt" | b"rtept" | b"wpt") {
                    let (lat, lon, alt, t) = current.take().expect("a point was open");
                    let t_s = t.ok_or_else(|| format!("track point {count} has no <time>"))?;
                    out.push(TrackPoint {
                        t_s,
                        position_m: frame.to_enu(Geodetic {
                            lat_deg: lat,
                            lon_deg: lon,
                            alt_m: alt,
                        }),
                        sigma_m: None,
                    });
                }
                field = None;
            }
            Event::Eof => break,
            _ => {}
        }
    }
    if current.is_some() {
        return Err(format!("track point {count} is not closed"));
    }
    Ok(out)
}

/// CSV with a header: a time column `t_s` (scenario seconds), `unix_s` or
/// `time` (RFC 3339), and either `x_m,y_m,z_m` (the scenario's frame) or
/// `lat_deg,lon_deg,alt_m`; optional `sigma_h_m`, `sigma_v_m`.
///
/// # Errors
/// One phrase naming the line and column.
pub fn parse_csv(text: &str, frame: &LocalFrame, epoch: Option<Epoch>) -> Result<Vec<TrackPoint>, String> {
    csv_points(text, frame, epoch).map_err(|e| one_line(&e))
}

/// CSV tracks need the `csv` crate, which comes with the `tools` feature.
#[cfg(not(feature = "tools"))]
fn csv_points(_: &str, _: &LocalFrame, _: Option<Epoch>) -> Result<Vec<TrackPoint>, String> {
    Err("not GPX, and this emloc was built without the `tools` feature, which reads CSV tracks".into())
}

#[cfg(feature = "tools")]
fn csv_points(text: &str, frame: &LocalFrame, epoch: Option<Epoch>) -> Result<Vec<TrackPoint>, String> {
    let mut rd = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(text.as_bytes());
    let header = rd.headers().map_err(|e| format!("not CSV: {e}"))?.clone();
    let col = |name: &str| header.iter().position(|h| h == name);
    let time = col("t_s")
        .map(|i| (i, 0))
        .or_else(|| col("unix_s").map(|i| (i, 1)))
        .or_else(|| col("time").map(|i| (i, 2)))
        .ok_or("the header needs a time column: t_s, unix_s or time")?;
    let local = [col("x_m"), col("y_m"), col("z_m")];
    let geo = [col("lat_deg"), col("lon_deg"), col("alt_m")];
    let (cols, is_geo) = match (local, geo) {
        ([Some(x), Some(y), Some(z)], _) => ([x, y, z], false),
        (_, [Some(a), Some(b), Some(c)]) => ([a, b, c], true),
        _ => return Err("the header needs x_m,y_m,z_m or lat_deg,lon_deg,alt_m".into()),
    };
    let sig = [col("sigma_h_m"), col("sigma_v_m")];
    let mut out = Vec::new();
    for (n, rec) in rd.records().enumerate() {
        let line = n + 2;
        let rec = rec.map_err(|e| format!("line {line}: {e}"))?;
        let num = |i: usize, what: &str| -> Result<f64, String> {
            let s = rec.get(i).unwrap_or("");
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("line {line}: {what} {s:?} is not a number"))
        };
        let t_s = match time.1 {
            0 => num(time.0, "t_s")?,
            1 => {
                let u = num(time.0, "unix_s")?;
                let secs = u.floor();
                epoch_needed(epoch)?.seconds_to(secs as i64, ((u - secs) * 1e9).round() as u32)
            }
            _ => {
                let s = rec.get(time.0).unwrap_or("");
                let (secs, nanos) = crate::service::sigmf::parse_datetime(s)
                    .ok_or_else(|| format!("line {line}: time {s:?} is not an RFC 3339 time"))?;
                epoch_needed(epoch)?.seconds_to(secs, nanos)
            }
        };
        let v = [num(cols[0], "x")?, num(cols[1], "y")?, num(cols[2], "z")?];
        let position_m = if is_geo {
            if !(-90.0..=90.0).contains(&v[0]) || !(-180.0..=180.0).contains(&v[1]) {
                return Err(format!("line {line}: latitude / longitude out of range"));
            }
            frame.to_enu(Geodetic {
                lat_deg: v[0],
                lon_deg: v[1],
                alt_m: v[2],
            })
        } else {
            v
        };
        let sigma_m = match sig {
            [Some(h), Some(vv)] => Some([num(h, "sigma_h_m")?, num(vv, "sigma_v_m")?]),
            _ => None,
        };
        out.push(TrackPoint {
            t_s,
            position_m,
            sigma_m,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> LocalFrame {
        LocalFrame::new(Geodetic {
            lat_deg: 45.0,
            lon_deg: 7.0,
            alt_m: 0.0,
        })
    }

    #[test]
    fn interpolation_is_exact_on_a_straight_track() {
        let pts: Vec<TrackPoint> = (0..5)
            .map(|i| {
                let t = f64::from(i) * 2.0 - 0.01;
                TrackPoint {
                    t_s: t,
                    position_m: [100.0 + 69.0 * t, -5.0 + 72.4 * t, 12000.0],
                    sigma_m: None,
                }
            })
            .collect();
        let tr = Track::new(pts);
        for t in [0.0, 1.0, 3.3, 8.0] {
            let s = tr.state_at(t).unwrap();
            assert!((s.position_m[0] - (100.0 + 69.0 * t)).abs() < 1e-9);
            assert!((s.velocity_mps[1] - 72.4).abs() < 1e-9);
        }
        assert!(tr.state_at(20.0).is_none());
        assert!((tr.max_speed_mps() - (69f64.hypot(72.4))).abs() < 1e-9);
    }

    /// quick-xml quotes the text where it stopped, line breaks and all
    /// (what tests/fuzz.rs found); the error stays one line.
    #[test]
    fn a_broken_gpx_gets_a_one_line_error() {
        let gpx = "<gpx><trk><trkseg><trkpt lat=\"45\" lon=\"7\"><time>2026-01-01T00:00:00Z</time></tr\n</trkseg></trk></gpx>";
        let epoch = Epoch::parse("2026-01-01T00:00:00Z");
        let e = parse_gpx(gpx, &frame(), epoch).unwrap_err();
        assert!(e.starts_with("not GPX") && !e.contains('\n'), "{e}");
        let e = parse_csv("t_s,x_m\n\"0\n,1", &frame(), epoch).unwrap_err();
        assert!(!e.contains('\n'), "{e}");
    }

    #[test]
    fn gpx_and_csv_read_through_the_frame() {
        let f = frame();
        let epoch = Epoch::parse("2026-01-01T00:00:00Z");
        let p = f.to_geodetic([1000.0, 2000.0, 300.0]);
        let gpx = format!(
            r#"<?xml version="1.0"?><gpx version="1.1" creator="t" xmlns="http://www.topografix.com/GPX/1/1">
            <trk><trkseg><trkpt lat="{:.12}" lon="{:.12}"><ele>{:.6}</ele><time>2026-01-01T00:00:01.5Z</time></trkpt>
            </trkseg></trk></gpx>"#,
            p.lat_deg, p.lon_deg, p.alt_m
        );
        let pts = parse_gpx(&gpx, &f, epoch).unwrap();
        assert_eq!(pts.len(), 1);
        assert_eq!(pts[0].t_s, 1.5);
        for (a, b) in pts[0].position_m.iter().zip([1000.0, 2000.0, 300.0]) {
            assert!((a - b).abs() < 1e-3, "{a} vs {b}");
        }
        assert!(parse_gpx(&gpx, &f, None).unwrap_err().contains("--epoch"));
        assert!(parse_gpx("<gpx><trkpt lat=\"91\" lon=\"0\"></trkpt></gpx>", &f, epoch).is_err());
        let csv = "t_s,x_m,y_m,z_m\n1,2,3,4\n2,3,4,5\n";
        let pts = parse_csv(csv, &f, None).unwrap();
        assert_eq!(pts[1].position_m, [3.0, 4.0, 5.0]);
        assert!(parse_csv("t_s,x_m,y_m,z_m\n1,2,x,4\n", &f, None)
            .unwrap_err()
            .contains("line 2"));
        assert!(parse_csv("a,b\n1,2\n", &f, None).is_err());
    }

    #[test]
    fn epoch_arithmetic_is_exact() {
        let e = Epoch::parse("2026-01-01T00:00:00.25Z").unwrap();
        let (s, n) = e.at(99.99);
        assert_eq!(e.seconds_to(s, n), 99.99);
        assert_eq!(e.at(-0.5), (e.secs - 1, 750_000_000));
    }
}
