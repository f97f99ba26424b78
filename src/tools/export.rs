//! `emloc export`: the estimates and the receivers' tracks of a recording
//! (or of a live subscription) as GeoJSON, KML or CSV (docs/RECORDING.md).
//!
//! - GeoJSON (RFC 7946: WGS 84 longitude, latitude, height): a
//!   FeatureCollection with each estimate as a Point (its seq, time,
//!   status, full covariance...), its 2-sigma ellipse as a Polygon, each
//!   receiver's track and the true emitter's as a LineString.
//! - KML: the same, as Placemarks in three Folders.
//! - CSV: one row per estimate with all nine covariance entries
//!   ([`CSV_HEADER`]).
//! - GPX 1.1, for handheld GNSS units: each receiver's track and the
//!   estimates of each scenario as `trk`s, the truth as a `trk` (or a
//!   `wpt` when it stands still), and the last estimate of each scenario
//!   (or every estimate, or none: [`Waypoints`]) as a `wpt` to navigate
//!   to. `ele` is the height above the WGS 84 ellipsoid (GPX does not say
//!   which datum; a unit that reads it as above sea level is off by the
//!   local geoid height, tens of metres). No `time`: a recording's steps
//!   have no wall-clock time in every case; step and error are in `desc`.
//!
//! Longitude and latitude need the scenario's geodetic origin
//! (`origin_lat_deg`, `origin_lon_deg`), from the recording's scenario or
//! `--config`. Without one (the paper has none: its frame is local, and
//! no shipped scenario invents a place for it) GeoJSON and KML are written
//! in the local frame, east and north metres, with a note on stderr and an
//! `emloc_coordinates` member saying so (not RFC 7946; for plotting tools
//! that take planar coordinates); `--local` asks for that frame even with
//! an origin. GPX, which has latitude and longitude only, is refused
//! without an origin (one line, exit status 2). CSV always has the local
//! metres, and latitude and longitude when known.
//!
//! The 2-sigma ellipse is that of the horizontal (east, north) 2x2 block of
//! the covariance: semi-axes twice the square roots of its eigenvalues. For
//! a 2-D Gaussian it holds 1 - e^-2 = 86.5 % of the probability
//! ([`ELLIPSE_CONFIDENCE`]), not the 95.4 % of two sigmas in one dimension.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use tokio_util::sync::CancellationToken;

use crate::model::geodetic::LocalFrame;
use crate::model::scenario::Scenario;
use crate::service::keys::{self, Topic, Topics};
use crate::service::recording::{self, Recording};
use crate::service::transport::{self, Role};
use crate::service::watch;
use crate::service::wire::{self, EstimateMsg, Format, SampleMsg, TruthMsg};

/// Probability inside the 2-sigma ellipse of a 2-D Gaussian: 1 - e^-2.
pub const ELLIPSE_CONFIDENCE: f64 = 0.864_664_716_763_387_3;
/// Vertices of an ellipse polygon (the ring repeats the first one).
pub const ELLIPSE_VERTICES: usize = 72;

/// The CSV columns, in order: row-major covariance entries `cov_<row><col>_m2`.
pub const CSV_HEADER: [&str; 26] = [
    "scenario",
    "seq",
    "t_s",
    "status",
    "x_m",
    "y_m",
    "z_m",
    "lat_deg",
    "lon_deg",
    "alt_m",
    "cov_xx_m2",
    "cov_xy_m2",
    "cov_xz_m2",
    "cov_yx_m2",
    "cov_yy_m2",
    "cov_yz_m2",
    "cov_zx_m2",
    "cov_zy_m2",
    "cov_zz_m2",
    "ellipse_semi_major_m",
    "ellipse_semi_minor_m",
    "ellipse_orientation_deg",
    "ess",
    "particles",
    "samples_tick",
    "receivers",
];

/// An export format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// RFC 7946 GeoJSON FeatureCollection.
    Geojson,
    /// KML 2.2 document.
    Kml,
    /// CSV, one row per estimate, full covariance.
    Csv,
    /// GPX 1.1: tracks and waypoints, for handheld GNSS units.
    Gpx,
}

/// Which estimates a GPX export also writes as waypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Waypoints {
    /// The last estimate of each scenario.
    #[default]
    Last,
    /// Every estimate.
    All,
    /// None (the estimates' track only).
    None,
}

/// What an export shows: the estimates, the receivers' reported tracks and
/// the truth, each in step order.
#[derive(Debug, Clone, Default)]
pub struct ExportData {
    pub estimates: Vec<EstimateMsg>,
    /// Receiver id -> (seq, position) in arrival order.
    pub tracks: BTreeMap<String, Vec<(u64, [f64; 3])>>,
    pub truth: Vec<(u64, [f64; 3])>,
    /// Payloads that did not decode.
    pub undecodable: u64,
}

impl ExportData {
    /// Take one payload on `key` (other topics are left out).
    pub fn add(&mut self, key: &str, encoding: &str, payload: &[u8]) {
        let Ok(format) = Format::from_encoding(encoding) else {
            self.undecodable += 1;
            return;
        };
        let ok = match keys::parse(key) {
            Some(Topic::Estimate { .. }) => wire::decode::<EstimateMsg>(payload, format)
                .map(|e| self.estimates.push(e))
                .is_ok(),
            Some(Topic::Sample { .. }) => wire::decode::<SampleMsg>(payload, format)
                .map(|s| self.tracks.entry(s.receiver).or_default().push((s.seq, s.position_m)))
                .is_ok(),
            Some(Topic::Truth { .. }) => wire::decode::<TruthMsg>(payload, format)
                .map(|t| self.truth.push((t.seq, t.position_m)))
                .is_ok(),
            _ => true,
        };
        if !ok {
            self.undecodable += 1;
        }
    }

    /// Every estimate, sample and truth of a recording.
    pub fn from_recording(rec: &Recording) -> Self {
        let mut d = Self::default();
        for m in &rec.messages {
            d.add(&m.key, &m.encoding, &m.payload);
        }
        d
    }
}

/// The 2-sigma ellipse of an estimate's horizontal covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct Ellipse {
    pub semi_major_m: f64,
    pub semi_minor_m: f64,
    /// Direction of the major axis, degrees counter-clockwise from east.
    pub orientation_deg: f64,
    /// The closed ring of (east, north) offsets from the mean, m,
    /// counter-clockwise ([`ELLIPSE_VERTICES`] + 1 points).
    pub ring_m: Vec<[f64; 2]>,
}

/// The 2-sigma ellipse of the (east, north) block of `cov_m2`. A
/// covariance that is not positive semi-definite in that block (round-off)
/// has its negative eigenvalues taken as zero.
pub fn ellipse_2sigma(cov_m2: &[[f64; 3]; 3]) -> Ellipse {
    let (a, b, c) = (cov_m2[0][0], 0.5 * (cov_m2[0][1] + cov_m2[1][0]), cov_m2[1][1]);
    let m = nalgebra::Matrix2::new(a, b, b, c);
    let eig = m.symmetric_eigen();
    let (i_max, i_min) = if eig.eigenvalues[0] >= eig.eigenvalues[1] {
        (0, 1)
    } else {
        (1, 0)
    };
    let major = 2.0 * eig.eigenvalues[i_max].max(0.0).sqrt();
    let minor = 2.0 * eig.eigenvalues[i_min].max(0.0).sqrt();
    let v = eig.eigenvectors.column(i_max);
    let theta = v[1].atan2(v[0]);
    let (s, co) = theta.sin_cos();
    let ring_m = (0..=ELLIPSE_VERTICES)
        .map(|k| {
            let phi = std::f64::consts::TAU * (k % ELLIPSE_VERTICES) as f64 / ELLIPSE_VERTICES as f64;
            let (u, w) = (major * phi.cos(), minor * phi.sin());
            [u * co - w * s, u * s + w * co]
        })
        .collect();
    let mut orientation_deg = theta.to_degrees();
    if orientation_deg < 0.0 {
        orientation_deg += 180.0;
    }
    if orientation_deg >= 180.0 {
        orientation_deg -= 180.0;
    }
    Ellipse {
        semi_major_m: major,
        semi_minor_m: minor,
        orientation_deg,
        ring_m,
    }
}

/// How positions become coordinates.
#[derive(Debug, Clone, Copy)]
pub enum Frame {
    /// WGS 84 longitude, latitude (degrees) and height (m).
    Geodetic(LocalFrame),
    /// East, north, up metres of the scenario's frame.
    Local,
}

impl Frame {
    /// [x, y, z] of a position in the frame's coordinate order.
    pub fn coords(&self, enu_m: [f64; 3]) -> [f64; 3] {
        match self {
            Frame::Geodetic(f) => {
                let g = f.to_geodetic(enu_m);
                [g.lon_deg, g.lat_deg, g.alt_m]
            }
            Frame::Local => enu_m,
        }
    }
}

fn round(v: f64, digits: i32) -> f64 {
    let p = 10f64.powi(digits);
    (v * p).round() / p
}

/// Coordinates as written: degrees to 1e-9 (0.1 mm), metres to 1 mm.
fn written(frame: &Frame, enu_m: [f64; 3]) -> [f64; 3] {
    let c = frame.coords(enu_m);
    match frame {
        Frame::Geodetic(_) => [round(c[0], 9), round(c[1], 9), round(c[2], 3)],
        Frame::Local => [round(c[0], 3), round(c[1], 3), round(c[2], 3)],
    }
}

fn ellipse_ring(frame: &Frame, e: &EstimateMsg, el: &Ellipse) -> Vec<[f64; 3]> {
    el.ring_m
        .iter()
        .map(|d| written(frame, [e.mean_m[0] + d[0], e.mean_m[1] + d[1], e.mean_m[2]]))
        .collect()
}

fn json_object(v: serde_json::Value) -> geojson::JsonObject {
    match v {
        serde_json::Value::Object(m) => m,
        _ => geojson::JsonObject::new(),
    }
}

fn feature(geometry: geojson::Geometry, properties: serde_json::Value) -> geojson::Feature {
    geojson::Feature {
        bbox: None,
        geometry: Some(geometry),
        id: None,
        properties: Some(json_object(properties)),
        foreign_members: None,
    }
}

/// Sorted by step, for lines.
fn by_seq(points: &[(u64, [f64; 3])]) -> Vec<(u64, [f64; 3])> {
    let mut v = points.to_vec();
    v.sort_by_key(|p| p.0);
    v.dedup_by_key(|p| p.0);
    v
}

/// The GeoJSON FeatureCollection of `data` (see the module docs).
pub fn geojson(data: &ExportData, frame: &Frame) -> String {
    let mut features = Vec::new();
    for e in &data.estimates {
        let el = ellipse_2sigma(&e.cov_m2);
        features.push(feature(
            geojson::Geometry::new_point(written(frame, e.mean_m)),
            serde_json::json!({
                "kind": "estimate",
                "scenario": e.scenario,
                "seq": e.seq,
                "t_s": e.t_s,
                "status": e.status.as_str(),
                "mean_m": e.mean_m,
                "cov_m2": e.cov_m2,
                "sd_m": [e.cov_m2[0][0].max(0.0).sqrt(), e.cov_m2[1][1].max(0.0).sqrt(), e.cov_m2[2][2].max(0.0).sqrt()],
                "ess": e.ess,
                "particles": e.particles,
                "samples_tick": e.samples_tick,
                "receivers": e.receivers,
            }),
        ));
        features.push(feature(
            geojson::Geometry::new_polygon([ellipse_ring(frame, e, &el)]),
            serde_json::json!({
                "kind": "ellipse_2sigma",
                "scenario": e.scenario,
                "seq": e.seq,
                "t_s": e.t_s,
                "confidence": ELLIPSE_CONFIDENCE,
                "semi_major_m": el.semi_major_m,
                "semi_minor_m": el.semi_minor_m,
                "orientation_deg_from_east": el.orientation_deg,
            }),
        ));
    }
    for (id, points) in &data.tracks {
        let line = by_seq(points);
        if line.len() < 2 {
            continue;
        }
        features.push(feature(
            geojson::Geometry::new_line_string(line.iter().map(|p| written(frame, p.1))),
            serde_json::json!({ "kind": "receiver_track", "receiver": id, "first_seq": line[0].0, "last_seq": line[line.len() - 1].0 }),
        ));
    }
    let truth = by_seq(&data.truth);
    if let (Some(first), Some(last)) = (truth.first(), truth.last()) {
        let geometry = if truth.len() == 1 || truth.iter().all(|p| p.1 == first.1) {
            geojson::Geometry::new_point(written(frame, first.1))
        } else {
            geojson::Geometry::new_line_string(truth.iter().map(|p| written(frame, p.1)))
        };
        features.push(feature(
            geometry,
            serde_json::json!({ "kind": "truth", "first_seq": first.0, "last_seq": last.0 }),
        ));
    }
    let mut foreign = geojson::JsonObject::new();
    if matches!(frame, Frame::Local) {
        foreign.insert(
            "emloc_coordinates".into(),
            serde_json::Value::String("local east/north/up metres, not WGS 84 (--local)".into()),
        );
    }
    let fc = geojson::FeatureCollection {
        bbox: None,
        features,
        foreign_members: (!foreign.is_empty()).then_some(foreign),
    };
    fc.to_string()
}

fn kml_coord(c: [f64; 3]) -> kml::types::Coord {
    kml::types::Coord::new(c[0], c[1], Some(c[2]))
}

fn placemark(name: String, description: String, geometry: kml::types::Geometry) -> kml::Kml {
    kml::Kml::Placemark(kml::types::Placemark {
        name: Some(name),
        description: Some(description),
        geometry: Some(geometry),
        ..Default::default()
    })
}

fn folder(name: &str, elements: Vec<kml::Kml>) -> kml::Kml {
    kml::Kml::Folder(kml::types::Folder {
        name: Some(name.to_string()),
        elements,
        ..Default::default()
    })
}

fn absolute<T: Default>(mut t: T, set: impl FnOnce(&mut T)) -> T {
    set(&mut t);
    t
}

/// The KML document of `data`: Folders of estimate Points, 2-sigma
/// ellipse Polygons, receiver-track (and truth) LineStrings; heights
/// absolute (above the ellipsoid, the geodetic frame's).
///
/// # Errors
/// The KML writer's error (none expected for these elements).
pub fn kml(data: &ExportData, frame: &Frame) -> Result<String> {
    use kml::types::{AltitudeMode, Geometry, LineString, LinearRing, Point, Polygon};
    let mut points = Vec::new();
    let mut ellipses = Vec::new();
    for e in &data.estimates {
        let el = ellipse_2sigma(&e.cov_m2);
        let c = &e.cov_m2;
        let description = format!(
            "seq {} t {} s status {}; mean {:?} m; covariance (m^2, row-major) {:?}; ess {}; {} particles; receivers {}",
            e.seq,
            e.t_s,
            e.status,
            e.mean_m,
            c,
            e.ess,
            e.particles,
            e.receivers.join(",")
        );
        let point = absolute(Point::new(0.0, 0.0, None), |p| {
            p.coord = kml_coord(written(frame, e.mean_m));
            p.altitude_mode = AltitudeMode::Absolute;
        });
        points.push(placemark(
            format!("estimate {}", e.seq),
            description,
            Geometry::Point(point),
        ));
        let ring = LinearRing {
            coords: ellipse_ring(frame, e, &el).into_iter().map(kml_coord).collect(),
            altitude_mode: AltitudeMode::Absolute,
            ..Default::default()
        };
        let polygon = Polygon {
            outer: ring,
            inner: Vec::new(),
            altitude_mode: AltitudeMode::Absolute,
            ..Default::default()
        };
        ellipses.push(placemark(
            format!("ellipse {}", e.seq),
            format!(
                "2-sigma ellipse ({:.1} % of a 2-D Gaussian): semi-axes {:.1} m and {:.1} m, major axis {:.1} deg from east",
                100.0 * ELLIPSE_CONFIDENCE,
                el.semi_major_m,
                el.semi_minor_m,
                el.orientation_deg
            ),
            Geometry::Polygon(polygon),
        ));
    }
    let mut tracks = Vec::new();
    let line = |pts: &[(u64, [f64; 3])]| LineString {
        coords: pts.iter().map(|p| kml_coord(written(frame, p.1))).collect(),
        altitude_mode: AltitudeMode::Absolute,
        ..Default::default()
    };
    for (id, pts) in &data.tracks {
        let pts = by_seq(pts);
        if pts.len() >= 2 {
            let d = format!("receiver {id}, steps {} to {}", pts[0].0, pts[pts.len() - 1].0);
            tracks.push(placemark(format!("receiver {id}"), d, Geometry::LineString(line(&pts))));
        }
    }
    let truth = by_seq(&data.truth);
    let still = truth.first().is_some_and(|f| truth.iter().all(|p| p.1 == f.1));
    if !still && truth.len() >= 2 {
        tracks.push(placemark(
            "truth".into(),
            "the simulated emitter".into(),
            Geometry::LineString(line(&truth)),
        ));
    } else if let Some(t) = truth.first() {
        let point = absolute(Point::new(0.0, 0.0, None), |p| {
            p.coord = kml_coord(written(frame, t.1));
            p.altitude_mode = AltitudeMode::Absolute;
        });
        tracks.push(placemark(
            "truth".into(),
            "the simulated emitter".into(),
            Geometry::Point(point),
        ));
    }
    let mut attrs = std::collections::HashMap::new();
    attrs.insert("xmlns".to_string(), "http://www.opengis.net/kml/2.2".to_string());
    let doc = kml::Kml::KmlDocument(kml::KmlDocument {
        version: kml::KmlVersion::V22,
        attrs,
        elements: vec![kml::Kml::Document {
            attrs: Default::default(),
            elements: vec![
                folder("Estimates", points),
                folder("2-sigma ellipses", ellipses),
                folder("Tracks", tracks),
            ],
        }],
    });
    let mut out = b"<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n".to_vec();
    kml::KmlWriter::from_writer(&mut out)
        .write(&doc)
        .map_err(|e| anyhow::anyhow!("writing KML: {e}"))?;
    out.push(b'\n');
    String::from_utf8(out).context("the KML writer wrote invalid UTF-8")
}

/// GPX's namespace (version 1.1).
pub const GPX_NAMESPACE: &str = "http://www.topografix.com/GPX/1/1";

/// A `wpt` or `trkpt` element: position, then `name` and `desc` when given.
fn gpx_point(
    w: &mut quick_xml::Writer<Vec<u8>>,
    tag: &str,
    frame: &Frame,
    enu_m: [f64; 3],
    name: Option<&str>,
    desc: Option<&str>,
) -> std::io::Result<()> {
    use quick_xml::events::BytesText;
    let [lon, lat, ele] = written(frame, enu_m);
    w.create_element(tag)
        .with_attributes([("lat", lat.to_string().as_str()), ("lon", lon.to_string().as_str())])
        .write_inner_content(|w| {
            w.create_element("ele")
                .write_text_content(BytesText::new(&ele.to_string()))?;
            if let Some(n) = name {
                w.create_element("name").write_text_content(BytesText::new(n))?;
            }
            if let Some(d) = desc {
                w.create_element("desc").write_text_content(BytesText::new(d))?;
            }
            Ok(())
        })?;
    Ok(())
}

/// A `trk` of one segment.
fn gpx_track(
    w: &mut quick_xml::Writer<Vec<u8>>,
    frame: &Frame,
    name: &str,
    kind: &str,
    points: &[(String, [f64; 3])],
) -> std::io::Result<()> {
    use quick_xml::events::BytesText;
    w.create_element("trk").write_inner_content(|w| {
        w.create_element("name").write_text_content(BytesText::new(name))?;
        w.create_element("type").write_text_content(BytesText::new(kind))?;
        w.create_element("trkseg").write_inner_content(|w| {
            for (n, p) in points {
                gpx_point(w, "trkpt", frame, *p, Some(n), None)?;
            }
            Ok(())
        })?;
        Ok(())
    })?;
    Ok(())
}

fn estimate_desc(e: &EstimateMsg) -> String {
    let el = ellipse_2sigma(&e.cov_m2);
    format!(
        "emloc estimate of {}: step {}, t {} s, status {}; 2-sigma ellipse ({:.1} %) {:.1} m by {:.1} m, \
         major axis {:.1} deg from east; height sd {:.1} m; {} receivers",
        e.scenario,
        e.seq,
        e.t_s,
        e.status,
        100.0 * ELLIPSE_CONFIDENCE,
        el.semi_major_m,
        el.semi_minor_m,
        el.orientation_deg,
        e.cov_m2[2][2].max(0.0).sqrt(),
        e.receivers.len()
    )
}

/// The GPX 1.1 document of `data` (see the module docs), in the geodetic
/// frame `frame`.
///
/// # Errors
/// The XML writer's error (none expected).
pub fn gpx(data: &ExportData, frame: &LocalFrame, waypoints: Waypoints) -> Result<String> {
    use quick_xml::events::{BytesDecl, BytesText, Event};
    let frame = Frame::Geodetic(*frame);
    let mut by_scenario: BTreeMap<&str, Vec<&EstimateMsg>> = BTreeMap::new();
    for e in &data.estimates {
        by_scenario.entry(&e.scenario).or_default().push(e);
    }
    for list in by_scenario.values_mut() {
        list.sort_by_key(|e| e.seq);
        list.dedup_by_key(|e| e.seq);
    }
    let truth = by_seq(&data.truth);
    let still = truth.first().is_some_and(|f| truth.iter().all(|p| p.1 == f.1));
    let name = by_scenario.keys().copied().collect::<Vec<_>>().join(", ");
    let mut w = quick_xml::Writer::new_with_indent(Vec::new(), b' ', 1);
    let creator = format!("emloc {}", env!("CARGO_PKG_VERSION"));
    let written: std::io::Result<()> = (|| {
        w.write_event(Event::Decl(BytesDecl::new("1.0", Some("UTF-8"), None)))?;
        w.create_element("gpx")
            .with_attributes([
                ("version", "1.1"),
                ("creator", creator.as_str()),
                ("xmlns", GPX_NAMESPACE),
            ])
            .write_inner_content(|w| {
                w.create_element("metadata").write_inner_content(|w| {
                    let title = if name.is_empty() {
                        "emloc".to_string()
                    } else {
                        format!("emloc {name}")
                    };
                    w.create_element("name").write_text_content(BytesText::new(&title))?;
                    w.create_element("desc").write_text_content(BytesText::new(
                        "emloc: estimated emitter positions and the receivers' tracks; \
                         ele is the height above the WGS 84 ellipsoid",
                    ))?;
                    Ok(())
                })?;
                for (scenario, list) in &by_scenario {
                    let chosen: &[&EstimateMsg] = match waypoints {
                        Waypoints::All => list,
                        Waypoints::Last => &list[list.len().saturating_sub(1)..],
                        Waypoints::None => &[],
                    };
                    for e in chosen {
                        let n = format!("{scenario} estimate {}", e.seq);
                        gpx_point(w, "wpt", &frame, e.mean_m, Some(&n), Some(&estimate_desc(e)))?;
                    }
                }
                if let (true, Some(t)) = (still, truth.first()) {
                    gpx_point(w, "wpt", &frame, t.1, Some("truth"), Some("the simulated emitter"))?;
                }
                for (id, points) in &data.tracks {
                    let pts: Vec<(String, [f64; 3])> = by_seq(points)
                        .iter()
                        .map(|p| (format!("{id} step {}", p.0), p.1))
                        .collect();
                    if !pts.is_empty() {
                        gpx_track(w, &frame, &format!("receiver {id}"), "receiver", &pts)?;
                    }
                }
                for (scenario, list) in &by_scenario {
                    let pts: Vec<(String, [f64; 3])> =
                        list.iter().map(|e| (format!("estimate {}", e.seq), e.mean_m)).collect();
                    gpx_track(w, &frame, &format!("{scenario} estimates"), "estimate", &pts)?;
                }
                if !still && !truth.is_empty() {
                    let pts: Vec<(String, [f64; 3])> =
                        truth.iter().map(|p| (format!("truth step {}", p.0), p.1)).collect();
                    gpx_track(w, &frame, "truth", "truth", &pts)?;
                }
                Ok(())
            })?;
        Ok(())
    })();
    written.context("writing GPX")?;
    let mut out = w.into_inner();
    out.push(b'\n');
    String::from_utf8(out).context("the GPX writer wrote invalid UTF-8")
}

/// The CSV of `data`: [`CSV_HEADER`], one row per estimate; latitude,
/// longitude and height empty without a geodetic frame.
///
/// # Errors
/// The CSV writer's error (none expected).
pub fn csv(data: &ExportData, frame: Option<&LocalFrame>) -> Result<String> {
    let mut w = ::csv::Writer::from_writer(Vec::new());
    w.write_record(CSV_HEADER)?;
    for e in &data.estimates {
        let el = ellipse_2sigma(&e.cov_m2);
        let mut row: Vec<String> = vec![
            e.scenario.clone(),
            e.seq.to_string(),
            e.t_s.to_string(),
            e.status.as_str().to_string(),
        ];
        row.extend(e.mean_m.iter().map(f64::to_string));
        match frame {
            Some(f) => {
                let g = f.to_geodetic(e.mean_m);
                row.extend([g.lat_deg, g.lon_deg, g.alt_m].iter().map(f64::to_string));
            }
            None => row.extend([String::new(), String::new(), String::new()]),
        }
        row.extend(e.cov_m2.as_flattened().iter().map(f64::to_string));
        row.extend(
            [el.semi_major_m, el.semi_minor_m, el.orientation_deg]
                .iter()
                .map(f64::to_string),
        );
        row.extend([
            e.ess.to_string(),
            e.particles.to_string(),
            e.samples_tick.to_string(),
            e.receivers.join(";"),
        ]);
        w.write_record(&row)?;
    }
    let bytes = w.into_inner().map_err(|e| anyhow::anyhow!("writing CSV: {e}"))?;
    String::from_utf8(bytes).context("the CSV writer wrote invalid UTF-8")
}

/// The frame GeoJSON and KML are written in: the geodetic one when there
/// is an origin and `local` is not asked for, else the local metres.
pub fn frame_for(frame: Option<LocalFrame>, local: bool) -> Frame {
    match (frame, local) {
        (Some(f), false) => Frame::Geodetic(f),
        _ => Frame::Local,
    }
}

/// What `emloc export` says on stderr when GeoJSON or KML come out in
/// local metres because the scenario has no origin.
pub const NO_ORIGIN_NOTE: &str = "note: the scenario has no geodetic origin (origin_lat_deg, origin_lon_deg): \
     coordinates are local east/north/up metres, not WGS 84 (not RFC 7946; the file says so in \
     \"emloc_coordinates\"); give --config FILE with an origin for longitude and latitude";

/// Write `data` in `format`. `frame`: the geodetic frame, if any; `local`
/// writes the local frame even with one ([`frame_for`]). GPX writes the
/// last estimate of each scenario as a waypoint ([`render_with`] chooses).
///
/// # Errors
/// GPX without a geodetic frame or with `local`: a one-line
/// [`BadInput`](crate::tools::cli::BadInput) saying how to give one; the
/// KML and CSV writers' errors (none expected).
pub fn render(data: &ExportData, format: ExportFormat, frame: Option<LocalFrame>, local: bool) -> Result<String> {
    render_with(data, format, frame, local, Waypoints::default())
}

/// [`render`], with the GPX waypoints chosen.
///
/// # Errors
/// As [`render`].
pub fn render_with(
    data: &ExportData,
    format: ExportFormat,
    frame: Option<LocalFrame>,
    local: bool,
    waypoints: Waypoints,
) -> Result<String> {
    use crate::tools::cli::BadInput;
    let no_origin = "no geodetic origin to give longitude and latitude: the scenario has no \
                     origin_lat_deg / origin_lon_deg (give --config FILE with them";
    match format {
        ExportFormat::Geojson => Ok(geojson(data, &frame_for(frame, local))),
        ExportFormat::Kml => kml(data, &frame_for(frame, local)),
        ExportFormat::Csv => csv(data, if local { None } else { frame.as_ref() }),
        ExportFormat::Gpx => match (frame, local) {
            (_, true) => Err(BadInput("--local: GPX holds latitude and longitude only".into()).into()),
            (None, false) => Err(BadInput(format!("GPX: {no_origin})")).into()),
            (Some(f), false) => gpx(data, &f, waypoints),
        },
    }
}

/// `emloc export`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// Recording to export (an MCAP file of emloc record or emloc twin
    /// --record). Not with --live.
    #[arg(value_name = "FILE", required_unless_present = "live", conflicts_with = "live")]
    pub file: Option<PathBuf>,
    /// Output format.
    #[arg(long, value_enum, default_value_t = ExportFormat::Geojson)]
    pub format: ExportFormat,
    /// With --format gpx: which estimates are also waypoints.
    #[arg(long, value_enum, default_value_t = Waypoints::Last)]
    pub waypoints: Waypoints,
    /// Where to write; default: standard output.
    #[arg(long, short, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Scenario file (TOML) for the geodetic origin (and, with --live, the
    /// scenario's name); overrides the scenario stored in the recording.
    #[arg(long, short, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Write GeoJSON / KML coordinates as local east/north/up metres even
    /// when the scenario has a geodetic origin (not RFC 7946; without an
    /// origin that is what they get anyway, with a note); CSV leaves
    /// latitude and longitude empty.
    #[arg(long)]
    pub local: bool,
    /// Subscribe to a running daemon instead of reading a file; the file
    /// is written after --count estimates, --timeout-s, or Ctrl-C.
    #[arg(long)]
    pub live: bool,
    /// With --live: the scenario to subscribe to (or the name in --config).
    #[arg(long, value_name = "NAME")]
    pub scenario: Option<String>,
    /// With --live: stop after N estimates.
    #[arg(long, value_name = "N")]
    pub count: Option<u64>,
    /// With --live: stop after T seconds.
    #[arg(long, value_name = "T")]
    pub timeout_s: Option<f64>,
    /// With --live: seconds to wait for a zenoh peer (the daemon, or a
    /// router) before failing with an error that names the endpoints tried.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub wait_s: f64,
    #[command(flatten)]
    pub zenoh: crate::tools::cli::ZenohArgs,
}

/// What to collect live.
#[derive(Debug, Clone)]
pub struct LiveConfig {
    pub scenario: String,
    pub count: Option<u64>,
    pub timeout: Option<Duration>,
    /// Fail when no zenoh peer is connected after this long.
    pub wait_for_peer: Duration,
    /// Where the session connects, for messages.
    pub endpoints: String,
}

/// Collect the estimates, samples and truth of a scenario from `session`
/// until `cfg.count` estimates, `cfg.timeout` or cancellation (what was
/// collected is returned in every case), then close `session`. Says on
/// `status` whether it reached a peer and a daemon first, as `emloc watch`
/// does.
///
/// # Errors
/// [`crate::service::watch::NoPeer`] when no peer comes within
/// `cfg.wait_for_peer`; transport errors (a bad scenario name, a closed
/// session).
pub async fn live(
    session: transport::Session,
    cfg: &LiveConfig,
    token: &CancellationToken,
    status: &mut (dyn Write + Send),
) -> Result<ExportData> {
    let result = async {
        let topics = Topics::new(&cfg.scenario)?;
        let estimates = transport::subscribe(&session, topics.estimate()).await?;
        let samples = transport::subscribe(&session, topics.all_samples()).await?;
        let truth = transport::subscribe(&session, topics.truth()).await?;
        let what = format!("exporting {}", topics.estimate());
        let wait = cfg.timeout.map_or(cfg.wait_for_peer, |t| t.min(cfg.wait_for_peer));
        let reached = watch::reach(&session, wait, &topics.health(), &cfg.endpoints, &what, token).await?;
        if let Some(r) = reached {
            let until = match (cfg.count, cfg.timeout) {
                (Some(n), Some(t)) => format!("{n} estimates or {} s", t.as_secs_f64()),
                (Some(n), None) => format!("{n} estimates"),
                (None, Some(t)) => format!("{} s", t.as_secs_f64()),
                (None, None) => "Ctrl-C".to_string(),
            };
            writeln!(
                status,
                "connected to {}; {}; collecting {} until {until}",
                cfg.endpoints,
                r.describe(&topics.health()),
                topics.estimate()
            )?;
        }
        let deadline = cfg.timeout.map(|t| tokio::time::Instant::now() + t);
        let mut data = ExportData::default();
        // samples and truth before estimates: a tick's samples come before
        // its estimate, so when everything is queued at once (a run that
        // went by while the peer was being reached) the last estimate
        // counted must not leave its samples unread
        loop {
            if cfg.count.is_some_and(|n| data.estimates.len() as u64 >= n) {
                break;
            }
            tokio::select! {
                biased;
                _ = token.cancelled() => break,
                _ = async { match deadline { Some(d) => tokio::time::sleep_until(d).await, None => std::future::pending().await } } => break,
                r = samples.recv() => { let Some(r) = r else { break }; data.add(&r.key, &r.encoding, &r.payload) }
                r = truth.recv() => { let Some(r) = r else { break }; data.add(&r.key, &r.encoding, &r.payload) }
                r = estimates.recv() => { let Some(r) = r else { break }; data.add(&r.key, &r.encoding, &r.payload) }
            }
        }
        // what had already come when the run stopped is part of it
        for sub in [&samples, &truth] {
            while let Some(r) = sub.try_recv() {
                data.add(&r.key, &r.encoding, &r.payload);
            }
        }
        Ok::<_, anyhow::Error>(data)
    }
    .await;
    transport::close(session).await;
    result
}

fn write_out(out: Option<&Path>, text: &str) -> Result<()> {
    match out {
        Some(p) => std::fs::write(p, text).with_context(|| format!("writing {}", p.display())),
        None => {
            let mut o = std::io::stdout().lock();
            o.write_all(text.as_bytes()).context("writing the output")?;
            o.flush().context("writing the output")
        }
    }
}

/// Run `emloc export` (a file, or `--live` inside a runtime made here).
///
/// # Errors
/// One-line errors naming the file, the flag or the missing origin.
pub fn command(a: &ExportArgs) -> Result<()> {
    crate::tools::cli::init_tracing("warn");
    let config = a.config.as_deref().map(Scenario::from_file).transpose()?;
    let (data, scenario) = if a.live {
        let name = match (&a.scenario, &config) {
            (Some(n), _) => n.clone(),
            (None, Some(s)) => s.name.clone(),
            (None, None) => bail!("--live needs --scenario NAME or --config FILE"),
        };
        let timeout = a
            .timeout_s
            .map(Duration::try_from_secs_f64)
            .transpose()
            .context("--timeout-s must be a number of seconds >= 0")?;
        let cfg = LiveConfig {
            scenario: name,
            count: a.count,
            timeout,
            wait_for_peer: Duration::try_from_secs_f64(a.wait_s)
                .context("--wait-s must be a number of seconds >= 0")?,
            endpoints: a.zenoh.connect_description(),
        };
        let frame = config.as_ref().and_then(Scenario::geodetic_frame);
        if frame.is_none() && !a.local && matches!(a.format, ExportFormat::Geojson | ExportFormat::Kml) {
            // said now, not after the run
            eprintln!("{NO_ORIGIN_NOTE}");
        }
        let cfg_ref = &cfg;
        let data = crate::tools::cli::networked(&a.zenoh, Role::Connector, |session, token| async move {
            live(session, cfg_ref, &token, &mut std::io::stderr()).await
        })?;
        (data, config)
    } else {
        let file = a.file.as_deref().context("give a recording FILE or --live")?;
        let rec = recording::read(file)?;
        if let Some(t) = &rec.truncated {
            eprintln!("warning: {}: {t}; exporting what it holds", file.display());
        }
        let scenario = match config {
            Some(s) => Some(s),
            None => rec.scenario(file)?,
        };
        (ExportData::from_recording(&rec), scenario)
    };
    if data.undecodable > 0 {
        eprintln!("warning: {} payloads did not decode and are left out", data.undecodable);
    }
    let frame = scenario.as_ref().and_then(Scenario::geodetic_frame);
    if !a.live && frame.is_none() && !a.local && matches!(a.format, ExportFormat::Geojson | ExportFormat::Kml) {
        eprintln!("{NO_ORIGIN_NOTE}");
    }
    let text = render_with(&data, a.format, frame, a.local, a.waypoints)?;
    write_out(a.out.as_deref(), &text)?;
    eprintln!(
        "exported {} estimates and {} receiver tracks{}",
        data.estimates.len(),
        data.tracks.len(),
        a.out.as_ref().map_or(String::new(), |p| format!(" to {}", p.display()))
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ellipse_has_the_covariance_axes() {
        // sd 300 m along 30 deg, 100 m across
        let t = 30f64.to_radians();
        let (s, c) = t.sin_cos();
        let (l1, l2) = (300.0f64.powi(2), 100.0f64.powi(2));
        let cov = [
            [l1 * c * c + l2 * s * s, (l1 - l2) * s * c, 0.0],
            [(l1 - l2) * s * c, l1 * s * s + l2 * c * c, 0.0],
            [0.0, 0.0, 1.0],
        ];
        let e = ellipse_2sigma(&cov);
        assert!((e.semi_major_m - 600.0).abs() < 1e-6, "{e:?}");
        assert!((e.semi_minor_m - 200.0).abs() < 1e-6, "{e:?}");
        assert!((e.orientation_deg - 30.0).abs() < 1e-6, "{e:?}");
        assert_eq!(e.ring_m.len(), ELLIPSE_VERTICES + 1);
        assert_eq!(e.ring_m[0], e.ring_m[ELLIPSE_VERTICES]);
        // every vertex is on the ellipse: d^T C^-1 d = 4
        let m = nalgebra::Matrix2::new(cov[0][0], cov[0][1], cov[1][0], cov[1][1]);
        let inv = m.try_inverse().unwrap();
        for d in &e.ring_m {
            let v = nalgebra::Vector2::new(d[0], d[1]);
            assert!(((v.transpose() * inv * v)[0] - 4.0).abs() < 1e-9);
        }
        // counter-clockwise: positive shoelace area
        let area: f64 = e.ring_m.windows(2).map(|w| w[0][0] * w[1][1] - w[1][0] * w[0][1]).sum();
        assert!(area > 0.0);
        assert!((ELLIPSE_CONFIDENCE - (1.0 - (-2.0f64).exp())).abs() < 1e-15);
    }

    #[test]
    fn a_degenerate_covariance_gives_a_flat_ellipse_not_nan() {
        let e = ellipse_2sigma(&[[4.0, 0.0, 0.0], [0.0, -1e-12, 0.0], [0.0, 0.0, 0.0]]);
        assert_eq!(e.semi_minor_m, 0.0);
        assert!((e.semi_major_m - 4.0).abs() < 1e-12);
        assert!(e.ring_m.iter().flatten().all(|v| v.is_finite()));
    }

    #[test]
    fn geojson_without_an_origin_is_in_local_metres_and_says_so() {
        let text = render(&ExportData::default(), ExportFormat::Geojson, None, false).unwrap();
        assert!(text.contains("emloc_coordinates"), "{text}");
        assert!(render(&ExportData::default(), ExportFormat::Kml, None, false).is_ok());
        assert!(render(&ExportData::default(), ExportFormat::Csv, None, false).is_ok());
    }
}
