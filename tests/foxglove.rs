//! Recordings for Foxglove (docs/RECORDING.md): a scenario with a
//! geodetic origin has its estimates also as `foxglove.LocationFix` on a
//! channel of their own, whose messages validate against Foxglove's
//! published JSON Schema (`tests/data/foxglove.LocationFix.json`, its
//! source in `tests/data/README.md`) with Python's `jsonschema` package
//! (`.ci/run` installs it), and say where the estimates are; without an
//! origin there is no such channel. Without Python's `jsonschema` the
//! schema check says so and passes, except in CI (`CI` set).

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Stdio};

use emloc::model::scenario::Scenario;
use emloc::service::foxglove::{LocationFix, LOCATION_FIX_SCHEMA_NAME};
use emloc::service::keys::Topics;
use emloc::service::recording;
use emloc::service::wire::{self, EstimateMsg, Format};

const SCHEMA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/foxglove.LocationFix.json");
const VALIDATE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/validate_jsonschema.py");

/// The moving emitter (constant velocity: the fixes carry a velocity)
/// about a geodetic origin, `steps` steps.
fn moving(steps: u32, origin: bool) -> Scenario {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios/moving.toml"))
        .unwrap()
        .replace("steps = 100", &format!("steps = {steps}"));
    let text = if origin {
        text.replace(
            "seed = 301",
            "seed = 301\norigin_lat_deg = -33.87\norigin_lon_deg = 151.21\norigin_alt_m = 30.0",
        )
    } else {
        text
    };
    Scenario::from_toml_str(&text, "moving").unwrap()
}

/// Every message of an MCAP file by channel topic: (channel, log time, data).
struct Channels {
    by_topic: HashMap<String, Vec<(u64, Vec<u8>)>>,
    /// topic -> (message encoding, schema name, schema encoding, schema data)
    meta: HashMap<String, (String, String, String, Vec<u8>)>,
}

fn channels(path: &Path) -> Channels {
    let bytes = std::fs::read(path).unwrap();
    let mut by_topic: HashMap<String, Vec<(u64, Vec<u8>)>> = HashMap::new();
    let mut meta = HashMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.expect("a whole MCAP file");
        let c = &m.channel;
        let schema = c
            .schema
            .as_ref()
            .map_or((String::new(), String::new(), Vec::new()), |s| {
                (s.name.clone(), s.encoding.clone(), s.data.to_vec())
            });
        meta.insert(
            c.topic.clone(),
            (c.message_encoding.clone(), schema.0, schema.1, schema.2),
        );
        by_topic
            .entry(c.topic.clone())
            .or_default()
            .push((m.log_time, m.data.to_vec()));
    }
    Channels { by_topic, meta }
}

/// Run the validator on `messages`; its exit status and output.
fn validate(dir: &Path, messages: &[Vec<u8>]) -> (bool, String) {
    let file = dir.join("fixes.jsonl");
    let mut text = Vec::new();
    for m in messages {
        text.extend_from_slice(m);
        text.push(b'\n');
    }
    std::fs::write(&file, text).unwrap();
    let out = Command::new("python3")
        .arg(VALIDATE)
        .arg(SCHEMA)
        .arg(&file)
        .stdin(Stdio::null())
        .output()
        .expect("run python3");
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), said)
}

#[test]
fn location_fixes_validate_against_foxglove_schema_and_sit_on_the_estimates() {
    let s = moving(30, true);
    let frame = s.geodetic_frame().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("twin.mcap");
    // bincode estimates: the fixes are decoded from them, then JSON
    let twin = recording::record_twin(&s, 301, Format::Bincode, &path).unwrap();
    assert_eq!(twin.location_fixes, Some(30));
    let ch = channels(&path);
    let estimate_key = Topics::new(&s.name).unwrap().estimate();
    let fix_topic = recording::location_fix_topic(&estimate_key);
    assert_eq!(fix_topic, "emloc/v1/moving/estimate/location_fix");
    let (encoding, schema_name, schema_encoding, schema) = ch.meta[&fix_topic].clone();
    assert_eq!(encoding, "json");
    assert_eq!(schema_name, LOCATION_FIX_SCHEMA_NAME);
    assert_eq!(schema_encoding, "jsonschema");
    assert_eq!(
        schema,
        std::fs::read(SCHEMA).unwrap(),
        "the channel carries Foxglove's schema as published"
    );

    let fixes = &ch.by_topic[&fix_topic];
    let estimates = &ch.by_topic[&estimate_key];
    assert_eq!(fixes.len(), estimates.len());
    for ((t_fix, fix), (t_est, est)) in fixes.iter().zip(estimates) {
        let e: EstimateMsg = wire::decode(est, Format::Bincode).unwrap();
        let f: LocationFix = serde_json::from_slice(fix).unwrap();
        assert_eq!(t_fix, t_est, "the fix has its estimate's log time");
        assert_eq!(f.timestamp.sec * 1_000_000_000 + u64::from(f.timestamp.nsec), *t_est);
        assert_eq!(f.frame_id, s.name);
        let g = frame.to_geodetic(e.mean_m);
        assert!((f.latitude - g.lat_deg).abs() < 1e-12 && (f.longitude - g.lon_deg).abs() < 1e-12);
        assert!((f.altitude - g.alt_m).abs() < 1e-6);
        assert_eq!(f.position_covariance_type, 3, "KNOWN");
        // a rotation of the estimate's covariance: symmetric, same trace
        let c = f.position_covariance;
        for (i, j) in [(0, 1), (0, 2), (1, 2)] {
            assert!((c[3 * i + j] - c[3 * j + i]).abs() <= 1e-9 * c[0].abs().max(c[4].abs()));
        }
        let trace = |m: &[f64]| m[0] + m[4] + m[8];
        let want = e.cov_m2[0][0] + e.cov_m2[1][1] + e.cov_m2[2][2];
        assert!((trace(&c) - want).abs() <= 1e-9 * want, "{} vs {want}", trace(&c));
        // the velocity, turned the same way: its length is kept
        let v = f.velocity.expect("a constant-velocity run has a velocity");
        let ve = e.velocity_mps.unwrap();
        assert!(((v.x.hypot(v.y).hypot(v.z)) - ve[0].hypot(ve[1]).hypot(ve[2])).abs() < 1e-9);
        let seq = f.metadata.iter().find(|kv| kv.key == "seq").map(|kv| kv.value.clone());
        assert_eq!(seq, Some(e.seq.to_string()));
    }

    if !common::python_imports("jsonschema", "jsonschema") {
        return;
    }
    let all: Vec<Vec<u8>> = fixes.iter().map(|(_, d)| d.clone()).collect();
    let (ok, said) = validate(dir.path(), &all);
    assert!(ok, "{said}");
    assert_eq!(said.trim(), "valid 30");
    // the validator can fail: a fix without its latitude, a covariance of 8
    let mut broken: serde_json::Value = serde_json::from_slice(&all[0]).unwrap();
    broken.as_object_mut().unwrap().remove("latitude");
    let mut short: serde_json::Value = serde_json::from_slice(&all[1]).unwrap();
    short["position_covariance"].as_array_mut().unwrap().pop();
    let (ok, said) = validate(
        dir.path(),
        &[
            serde_json::to_vec(&broken).unwrap(),
            serde_json::to_vec(&short).unwrap(),
        ],
    );
    assert!(!ok, "{said}");
    assert!(said.contains("invalid 1") && said.contains("latitude"), "{said}");
    assert!(said.contains("invalid 2: position_covariance"), "{said}");
}

#[test]
fn without_an_origin_the_recording_has_no_location_fix_channel() {
    let s = moving(5, false);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("plain.mcap");
    let twin = recording::record_twin(&s, 301, Format::Json, &path).unwrap();
    assert_eq!(twin.location_fixes, None);
    let ch = channels(&path);
    assert!(
        ch.by_topic.keys().all(|t| !t.ends_with("location_fix")),
        "{:?}",
        ch.by_topic.keys()
    );
    assert_eq!(ch.by_topic[&Topics::new(&s.name).unwrap().estimate()].len(), 5);
    // the emloc reader takes the file as before: every estimate is there
    let rec = recording::read(&path).unwrap();
    assert_eq!(rec.estimates().count(), 5);
}
