//! Exports (docs/RECORDING.md): the GeoJSON of a recorded run parses with
//! the `geojson` crate and its points, converted back through the
//! scenario's geodetic frame, land where the estimates and the emitter
//! are; the KML parses with the `kml` crate and holds the same; the CSV
//! has the documented header and every covariance entry exactly; the
//! command line writes them from a twin recording; a live export over
//! zenoh collects a daemon's estimates.

mod common;

use std::time::Duration;

use common::{within, Loopback};
use emloc::model::geodetic::Geodetic;
use emloc::model::scenario::Scenario;
use emloc::service::daemon::DaemonConfig;
use emloc::service::receiver::{self, ReceiverConfig};
use emloc::service::recording;
use emloc::service::transport::{self, Role};
use emloc::service::wire::{EstimateMsg, Format};
use emloc::tools::export::{self, ExportData, ExportFormat, CSV_HEADER, ELLIPSE_VERTICES};

/// The paper's geometry about a geodetic origin, the default static
/// method (a tight final estimate).
fn scenario(steps: u32) -> Scenario {
    let text = emloc::model::scenario::PAPER_TOML
        .replace("method = \"paper\"", "")
        .replace("steps = 100", &format!("steps = {steps}"))
        .replace(
            "seed = 1 ",
            "seed = 1\norigin_lat_deg = 47.3769\norigin_lon_deg = 8.5417\norigin_alt_m = 400.0\n",
        );
    let s = Scenario::from_toml_str(&text, "paper about Zurich").unwrap();
    assert!(s.geodetic_frame().is_some());
    s
}

fn recorded(s: &Scenario, seed: u64) -> (tempfile::TempDir, std::path::PathBuf, Vec<EstimateMsg>) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("twin.mcap");
    let twin = recording::record_twin(s, seed, Format::Bincode, &path).unwrap();
    (dir, path, twin.estimates)
}

fn geodetic(c: &geojson::Position) -> Geodetic {
    Geodetic {
        lon_deg: c[0],
        lat_deg: c[1],
        alt_m: c[2],
    }
}

#[test]
fn geojson_points_land_on_the_estimates_and_near_the_emitter() {
    let s = scenario(60);
    let frame = s.geodetic_frame().unwrap();
    let (_dir, path, estimates) = recorded(&s, 1);
    let rec = recording::read(&path).unwrap();
    let data = ExportData::from_recording(&rec);
    let text = export::render(&data, ExportFormat::Geojson, s.geodetic_frame(), false).unwrap();
    let gj: geojson::GeoJson = text.parse().expect("the GeoJSON parses");
    let fc = geojson::FeatureCollection::try_from(gj).expect("a FeatureCollection");
    let kind = |f: &geojson::Feature| f.property("kind").and_then(|v| v.as_str()).unwrap_or("").to_string();

    let points: Vec<&geojson::Feature> = fc.features.iter().filter(|f| kind(f) == "estimate").collect();
    assert_eq!(points.len(), 60);
    for (f, e) in points.iter().zip(&estimates) {
        let geojson::GeometryValue::Point { coordinates } = &f.geometry.as_ref().unwrap().value else {
            panic!("an estimate is not a Point");
        };
        assert_eq!(f.property("seq").and_then(|v| v.as_u64()), Some(e.seq));
        let cov: [[f64; 3]; 3] = serde_json::from_value(f.property("cov_m2").unwrap().clone()).unwrap();
        assert_eq!(cov, e.cov_m2, "the full covariance, exactly");
        // back through the frame: the mean to a millimetre
        let enu = frame.to_enu(geodetic(coordinates));
        for a in 0..3 {
            assert!(
                (enu[a] - e.mean_m[a]).abs() < 2e-3,
                "seq {}: {enu:?} vs {:?}",
                e.seq,
                e.mean_m
            );
        }
    }
    // the last point is where the scenario puts the emitter, within the
    // filter's error (3 sd of its own covariance, and 2 km)
    let last = estimates.last().unwrap();
    let geojson::GeometryValue::Point { coordinates } = &points.last().unwrap().geometry.as_ref().unwrap().value else {
        unreachable!()
    };
    let enu = frame.to_enu(geodetic(coordinates));
    let truth = s.emitter.position_m;
    for a in 0..2 {
        let err = (enu[a] - truth[a]).abs();
        assert!(err < 3.0 * last.cov_m2[a][a].sqrt() + 1.0, "axis {a}: error {err} m");
        assert!(err < 2_000.0, "axis {a}: error {err} m");
    }
    // and the truth feature is the emitter itself
    let truth_f = fc
        .features
        .iter()
        .find(|f| kind(f) == "truth")
        .expect("a truth feature");
    let geojson::GeometryValue::Point { coordinates } = &truth_f.geometry.as_ref().unwrap().value else {
        panic!("a still emitter is a Point");
    };
    let t = frame.to_enu(geodetic(coordinates));
    assert!((0..3).all(|a| (t[a] - truth[a]).abs() < 2e-3), "{t:?}");

    // ellipses: closed rings, 2 sd around their point
    let ellipses: Vec<&geojson::Feature> = fc.features.iter().filter(|f| kind(f) == "ellipse_2sigma").collect();
    assert_eq!(ellipses.len(), 60);
    for (f, e) in ellipses.iter().zip(&estimates) {
        let geojson::GeometryValue::Polygon { coordinates } = &f.geometry.as_ref().unwrap().value else {
            panic!("an ellipse is not a Polygon");
        };
        let ring = &coordinates[0];
        assert_eq!(ring.len(), ELLIPSE_VERTICES + 1);
        assert_eq!(ring[0], ring[ELLIPSE_VERTICES]);
        let major = f.property("semi_major_m").and_then(|v| v.as_f64()).unwrap();
        let minor = f.property("semi_minor_m").and_then(|v| v.as_f64()).unwrap();
        assert!(major >= minor && minor >= 0.0);
        for p in ring {
            let q = frame.to_enu(geodetic(p));
            let r = (q[0] - e.mean_m[0]).hypot(q[1] - e.mean_m[1]);
            assert!(
                r >= minor - 0.01 && r <= major + 0.01,
                "seq {}: vertex at {r} m, axes {minor}..{major}",
                e.seq
            );
        }
        let conf = f.property("confidence").and_then(|v| v.as_f64()).unwrap();
        assert!((conf - 0.8647).abs() < 1e-4);
    }

    // tracks: one LineString per receiver, on its reported positions
    let tracks: Vec<&geojson::Feature> = fc.features.iter().filter(|f| kind(f) == "receiver_track").collect();
    assert_eq!(tracks.len(), 4);
    for (f, r) in tracks.iter().zip(&s.receivers) {
        assert_eq!(f.property("receiver").and_then(|v| v.as_str()), Some(r.id.as_str()));
        let geojson::GeometryValue::LineString { coordinates } = &f.geometry.as_ref().unwrap().value else {
            panic!("a track is not a LineString");
        };
        assert_eq!(coordinates.len(), 60);
        let p = frame.to_enu(geodetic(&coordinates[0]));
        let want = [
            r.position_m[0] + r.velocity_mps[0] * s.dt_s,
            r.position_m[1] + r.velocity_mps[1] * s.dt_s,
            r.position_m[2],
        ];
        assert!((0..3).all(|a| (p[a] - want[a]).abs() < 0.01), "{} {p:?} {want:?}", r.id);
    }
}

/// Every Placemark of a KML tree, with the names of the Folders above it.
fn placemarks<'a>(k: &'a kml::Kml, folder: &str, out: &mut Vec<(String, &'a kml::types::Placemark)>) {
    match k {
        kml::Kml::KmlDocument(d) => d.elements.iter().for_each(|e| placemarks(e, folder, out)),
        kml::Kml::Document { elements, .. } => elements.iter().for_each(|e| placemarks(e, folder, out)),
        kml::Kml::Folder(f) => {
            let name = f.name.clone().unwrap_or_default();
            f.elements.iter().for_each(|e| placemarks(e, &name, out));
        }
        kml::Kml::Placemark(p) => out.push((folder.to_string(), p)),
        _ => {}
    }
}

#[test]
fn the_kml_parses_and_its_points_are_the_estimates() {
    let s = scenario(30);
    let frame = s.geodetic_frame().unwrap();
    let (_dir, path, estimates) = recorded(&s, 2);
    let data = ExportData::from_recording(&recording::read(&path).unwrap());
    let text = export::render(&data, ExportFormat::Kml, s.geodetic_frame(), false).unwrap();
    assert!(text.starts_with("<?xml"));
    let k: kml::Kml = text.parse().expect("the KML parses");
    let mut found = Vec::new();
    placemarks(&k, "", &mut found);
    let in_folder = |name: &str| {
        found
            .iter()
            .filter(|(f, _)| f == name)
            .map(|(_, p)| *p)
            .collect::<Vec<_>>()
    };
    let points = in_folder("Estimates");
    assert_eq!(points.len(), 30);
    for (p, e) in points.iter().zip(&estimates) {
        let Some(kml::types::Geometry::Point(pt)) = &p.geometry else {
            panic!("an estimate placemark without a Point");
        };
        let enu = frame.to_enu(Geodetic {
            lon_deg: pt.coord.x,
            lat_deg: pt.coord.y,
            alt_m: pt.coord.z.unwrap(),
        });
        assert!((0..3).all(|a| (enu[a] - e.mean_m[a]).abs() < 2e-3), "seq {}", e.seq);
        assert_eq!(p.name.as_deref(), Some(format!("estimate {}", e.seq).as_str()));
    }
    let ellipses = in_folder("2-sigma ellipses");
    assert_eq!(ellipses.len(), 30);
    assert!(ellipses.iter().all(|p| matches!(
        &p.geometry,
        Some(kml::types::Geometry::Polygon(poly)) if poly.outer.coords.len() == ELLIPSE_VERTICES + 1
    )));
    let tracks = in_folder("Tracks");
    let lines = tracks
        .iter()
        .filter(|p| matches!(&p.geometry, Some(kml::types::Geometry::LineString(l)) if l.coords.len() == 30))
        .count();
    assert_eq!(lines, 4, "one line per receiver");
}

#[test]
fn the_csv_has_the_documented_header_and_the_full_covariance() {
    let s = scenario(12);
    let (_dir, path, estimates) = recorded(&s, 3);
    let data = ExportData::from_recording(&recording::read(&path).unwrap());
    let text = export::render(&data, ExportFormat::Csv, s.geodetic_frame(), false).unwrap();
    let mut r = csv::Reader::from_reader(text.as_bytes());
    let header: Vec<String> = r.headers().unwrap().iter().map(str::to_string).collect();
    assert_eq!(header, CSV_HEADER);
    let rows: Vec<csv::StringRecord> = r.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 12);
    let col = |name: &str| CSV_HEADER.iter().position(|h| *h == name).unwrap();
    for (row, e) in rows.iter().zip(&estimates) {
        assert_eq!(row[col("seq")].parse::<u64>().unwrap(), e.seq);
        let cov: Vec<f64> = (0..9).map(|i| row[col("cov_xx_m2") + i].parse().unwrap()).collect();
        assert_eq!(cov, e.cov_m2.as_flattened(), "seq {}", e.seq);
        assert_eq!(row[col("x_m")].parse::<f64>().unwrap(), e.mean_m[0]);
        assert!(!row[col("lat_deg")].is_empty());
        assert_eq!(&row[col("receivers")], "drone1;drone2;drone3;drone4");
    }
    // without an origin: no latitude, and GeoJSON in local metres, saying so
    let none = export::render(&data, ExportFormat::Csv, None, false).unwrap();
    let mut r = csv::Reader::from_reader(none.as_bytes());
    let first = r.records().next().unwrap().unwrap();
    assert_eq!(&first[col("lat_deg")], "");
    let local = export::render(&data, ExportFormat::Geojson, None, false).unwrap();
    let fc = geojson::FeatureCollection::try_from(local.parse::<geojson::GeoJson>().unwrap()).unwrap();
    assert!(fc.foreign_members.unwrap().contains_key("emloc_coordinates"));
    let first = fc.features[0].geometry.as_ref().unwrap();
    let geojson::GeometryValue::Point { coordinates } = &first.value else {
        panic!("{first:?}")
    };
    let want = [estimates[0].mean_m[0], estimates[0].mean_m[1]].map(|v| (v * 1e3).round() / 1e3);
    assert_eq!(coordinates.as_slice()[..2], want);
}

/// A GPX point as a geodetic position.
fn gpx_geodetic(w: &gpx::Waypoint) -> Geodetic {
    let p = w.point();
    Geodetic {
        lon_deg: p.x(),
        lat_deg: p.y(),
        alt_m: w.elevation.expect("an ele"),
    }
}

#[test]
fn the_gpx_parses_and_holds_the_tracks_and_the_estimates() {
    let s = scenario(40);
    let frame = s.geodetic_frame().unwrap();
    let (_dir, path, estimates) = recorded(&s, 1);
    let rec = recording::read(&path).unwrap();
    let data = ExportData::from_recording(&rec);
    let text = export::render(&data, ExportFormat::Gpx, s.geodetic_frame(), false).unwrap();
    let doc = gpx::read(text.as_bytes()).expect("the GPX parses");
    assert_eq!(doc.version, gpx::GpxVersion::Gpx11);
    // the default: the last estimate as the one waypoint (the truth is still: a waypoint too)
    let names: Vec<&str> = doc.waypoints.iter().filter_map(|w| w.name.as_deref()).collect();
    assert_eq!(names, ["paper estimate 40", "truth"], "{names:?}");
    let near = |w: &gpx::Waypoint, enu: [f64; 3], what: &str| {
        let back = frame.to_enu(gpx_geodetic(w));
        for a in 0..3 {
            assert!((back[a] - enu[a]).abs() < 2e-3, "{what}: {back:?} vs {enu:?}");
        }
    };
    near(&doc.waypoints[0], estimates[39].mean_m, "last estimate");
    near(&doc.waypoints[1], s.emitter.position_m, "truth");
    // a track per receiver, at the positions of its samples, then the estimates'
    let tracks: Vec<(&str, usize)> = doc
        .tracks
        .iter()
        .map(|t| (t.name.as_deref().unwrap_or(""), t.segments[0].points.len()))
        .collect();
    let mut want: Vec<(String, usize)> = s.receivers.iter().map(|r| (format!("receiver {}", r.id), 40)).collect();
    want.sort();
    want.push(("paper estimates".into(), 40));
    assert_eq!(tracks, want.iter().map(|(n, k)| (n.as_str(), *k)).collect::<Vec<_>>());
    for t in &doc.tracks[..4] {
        let id = t.name.as_deref().unwrap().strip_prefix("receiver ").unwrap();
        let samples = &data.tracks[id];
        for (p, (seq, pos)) in t.segments[0].points.iter().zip(samples) {
            assert_eq!(p.name.as_deref(), Some(format!("{id} step {seq}").as_str()));
            near(p, *pos, id);
        }
    }
    for (p, e) in doc.tracks[4].segments[0].points.iter().zip(&estimates) {
        assert_eq!(p.name.as_deref(), Some(format!("estimate {}", e.seq).as_str()));
        near(p, e.mean_m, "estimate track");
    }
    // every estimate as a waypoint, or none
    let all = export::render_with(
        &data,
        ExportFormat::Gpx,
        s.geodetic_frame(),
        false,
        export::Waypoints::All,
    )
    .unwrap();
    assert_eq!(gpx::read(all.as_bytes()).unwrap().waypoints.len(), 41);
    let none = export::render_with(
        &data,
        ExportFormat::Gpx,
        s.geodetic_frame(),
        false,
        export::Waypoints::None,
    )
    .unwrap();
    assert_eq!(gpx::read(none.as_bytes()).unwrap().waypoints.len(), 1);
    // no origin, or --local: refused, as bad input
    for (frame, local) in [(None, false), (s.geodetic_frame(), true)] {
        let e = export::render(&data, ExportFormat::Gpx, frame, local).unwrap_err();
        assert!(e.is::<emloc::tools::cli::BadInput>(), "{e}");
        assert_eq!(emloc::tools::exit::code(&e), 2);
    }
}

#[test]
fn the_command_line_records_a_twin_and_exports_it() {
    let dir = tempfile::tempdir().unwrap();
    let s = scenario(15);
    let config = dir.path().join("s.toml");
    std::fs::write(&config, s.to_toml_string()).unwrap();
    let rec = dir.path().join("t.mcap");
    let emloc = env!("CARGO_BIN_EXE_emloc");
    let out = std::process::Command::new(emloc)
        .args(["twin", "--no-baselines", "--config"])
        .arg(&config)
        .arg("--record")
        .arg(&rec)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = std::process::Command::new(emloc)
        .args(["twin", "--runs", "2", "--record"])
        .arg(&rec)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--runs 1"));
    for (format, file) in [
        ("geojson", "x.geojson"),
        ("kml", "x.kml"),
        ("csv", "x.csv"),
        ("gpx", "x.gpx"),
    ] {
        let target = dir.path().join(file);
        let out = std::process::Command::new(emloc)
            .args(["export", "--format", format, "--out"])
            .arg(&target)
            .arg(&rec)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{format}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = std::fs::read_to_string(&target).unwrap();
        match format {
            "geojson" => {
                let gj: geojson::GeoJson = text.parse().unwrap();
                assert_eq!(
                    geojson::FeatureCollection::try_from(gj).unwrap().features.len(),
                    15 * 2 + 4 + 1
                );
            }
            "kml" => {
                text.parse::<kml::Kml>().unwrap();
            }
            "gpx" => {
                let g = gpx::read(text.as_bytes()).unwrap();
                assert_eq!((g.waypoints.len(), g.tracks.len()), (2, 5));
            }
            _ => assert_eq!(text.lines().count(), 16),
        }
    }
    // a recording of the paper (no origin), exported as the README says:
    // local metres, with one note saying so; --local asks for the same
    let plain = dir.path().join("plain.mcap");
    let p = Scenario::from_toml_str(
        &emloc::model::scenario::PAPER_TOML.replace("steps = 100", "steps = 5"),
        "p",
    )
    .unwrap();
    recording::record_twin(&p, 1, Format::Json, &plain).unwrap();
    let target = dir.path().join("run.geojson");
    let out = std::process::Command::new(emloc)
        .arg("export")
        .arg(&plain)
        .args(["--format", "geojson", "--out"])
        .arg(&target)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert_eq!(
        err.lines().filter(|l| l.contains("no geodetic origin")).count(),
        1,
        "{err}"
    );
    let local: geojson::GeoJson = std::fs::read_to_string(&target).unwrap().parse().unwrap();
    let fc = geojson::FeatureCollection::try_from(local).unwrap();
    assert_eq!(fc.features.len(), 5 * 2 + 4 + 1);
    let out = std::process::Command::new(emloc)
        .args(["export", "--format", "gpx"])
        .arg(&plain)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("GPX") && err.lines().count() == 1, "{err}");
    let out = std::process::Command::new(emloc)
        .args(["export", "--local"])
        .arg(&plain)
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(!String::from_utf8_lossy(&out.stderr).contains("no geodetic origin"));
    let again: geojson::GeoJson = String::from_utf8(out.stdout).unwrap().parse().unwrap();
    assert_eq!(geojson::FeatureCollection::try_from(again).unwrap(), fc);
    // not an MCAP file: a TOML file, and one shorter than the magic; for
    // export and replay alike, one line and exit 2
    let short = dir.path().join("x.mcap");
    std::fs::write(&short, "hello\n").unwrap();
    for file in [&config, &short] {
        for cmd in ["export", "replay"] {
            let out = std::process::Command::new(emloc).arg(cmd).arg(file).output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{cmd} {}: {err}", file.display());
            assert!(err.contains("is not an MCAP file") && err.lines().count() == 1, "{err}");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_live_export_collects_the_daemons_estimates_and_tracks() {
    let s = scenario(20);
    let lb = Loopback::start(DaemonConfig::new(s.clone())).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let viewer = within(10, "viewer", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let viewer_zid = viewer.zid();
    let cfg = export::LiveConfig {
        scenario: s.name.clone(),
        count: Some(20),
        timeout: Some(Duration::from_secs(60)),
        wait_for_peer: Duration::from_secs(10),
        endpoints: opts.connect[0].clone(),
    };
    let t = token.clone();
    let live = tokio::spawn(async move {
        let mut status = Vec::new();
        let data = export::live(viewer, &cfg, &t, &mut status).await;
        (data, String::from_utf8(status).unwrap())
    });
    let mut receivers = Vec::new();
    for r in &s.receivers {
        let session = within(10, "receiver", transport::open(&opts, Role::Connector))
            .await
            .unwrap();
        within(20, "the receiver sees the viewer", async {
            while !session.info().peers_zid().await.any(|z| z == viewer_zid) {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await;
        let mut cfg = ReceiverConfig::new(s.clone(), &r.id);
        cfg.rate_hz = Some(200.0);
        cfg.wait_for_subscriber = Duration::from_secs(10);
        receivers.push(tokio::spawn(receiver::run(session, cfg, token.clone())));
    }
    let (data, status) = within(60, "live export", live).await.unwrap();
    let data = data.unwrap();
    assert!(status.contains(&format!("daemon of {} answered", s.name)), "{status}");
    token.cancel();
    for r in receivers {
        let _ = within(20, "receiver ends", r).await;
    }
    lb.stop(20).await;
    assert_eq!(data.estimates.len(), 20);
    assert_eq!(data.tracks.len(), 4);
    let text = export::render(&data, ExportFormat::Geojson, s.geodetic_frame(), false).unwrap();
    let fc = geojson::FeatureCollection::try_from(text.parse::<geojson::GeoJson>().unwrap()).unwrap();
    assert!(fc.features.len() >= 20 * 2 + 4);
}
