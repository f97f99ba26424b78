//! Interoperability with a client written by others: the official Python
//! zenoh package (`eclipse-zenoh`, installed by `.ci/run`) publishes the
//! samples in JSON and decodes the daemon's estimates by the rules of
//! docs/WIRE.md (`clients/python/emloc_client.py`):
//!
//! - the estimates it reads equal the offline twin's for the same seed;
//! - a moving emitter's estimates (velocity and its covariance) have the
//!   same shapes and values whether the daemon publishes bincode or JSON;
//! - with no daemon, `publish` and `watch` say so on stderr and exit
//!   non-zero, in bounded time.
//!
//! Every wait is on a signal (a line printed, a process ending), bounded.
//! Without the Python package the tests say so and pass, except in CI
//! (`CI` set), where they fail.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use common::{free_endpoint, lines, spawn, Children};
use emloc::eval::twin;
use emloc::model::scenario::Scenario;
use emloc::service::wire::{self, Format, SampleMsg};
use serde_json::Value;

const CLIENT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/clients/python/emloc_client.py");

fn python_has_zenoh() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import zenoh"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !ok {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must install eclipse-zenoh (.ci/python-requirements.txt)"
        );
        eprintln!("skipped: python3 cannot import zenoh (pip install eclipse-zenoh==1.10.2)");
    }
    ok
}

/// A directory of this test's files, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("emloc-py-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The samples a receiver in another language would send, as JSON lines.
fn write_samples(s: &Scenario, seed: u64, path: &Path) {
    let mut text = Vec::new();
    for tick in twin::simulate(s, seed) {
        for obs in &tick {
            let msg = SampleMsg::from_observation(&s.name, obs);
            text.extend(wire::encode(&msg, Format::Json).unwrap());
            text.push(b'\n');
        }
    }
    std::fs::write(path, text).unwrap();
}

/// Wait for `child` to exit, at most `secs`.
fn finish(child: &mut Child, secs: u64, what: &str) -> ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(
            start.elapsed() < Duration::from_secs(secs),
            "{what} did not exit within {secs} s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Every line left on a pipe whose process has ended (until the pipe
/// closes), at most `secs`.
fn drain(rx: &std::sync::mpsc::Receiver<String>, secs: u64) -> Vec<String> {
    let deadline = Instant::now() + Duration::from_secs(secs);
    let mut out = Vec::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) => out.push(line),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return out,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => panic!("a pipe still open after {secs} s: {out:?}"),
        }
    }
}

fn python(args: &[&str], stdout: Stdio) -> Child {
    Command::new("python3")
        .arg(CLIENT)
        .args(args)
        .stdin(Stdio::null())
        .stdout(stdout)
        .stderr(Stdio::piped())
        .spawn()
        .expect("start python3")
}

/// The real daemon (`--config`, `--encoding`), the Python watcher and the
/// Python publisher of `samples`: the `steps` estimates the watcher
/// printed, as JSON.
fn stream(config: Option<&Path>, scenario: &str, encoding: &str, samples: &Path, steps: u32) -> Vec<Value> {
    let endpoint = free_endpoint();
    let mut children = Children::default();
    let mut args = vec!["--listen", endpoint.as_str(), "--encoding", encoding];
    let config = config.map(|c| c.to_str().unwrap().to_string());
    if let Some(c) = &config {
        args.extend(["--config", c.as_str()]);
    }
    children.0.push((
        "emloc-filterd".into(),
        spawn(
            env!("CARGO_BIN_EXE_emloc-filterd"),
            &args,
            "warn",
            Stdio::null(),
            Stdio::inherit(),
        ),
    ));
    let count = steps.to_string();
    let mut watch = python(
        &[
            "watch",
            "--connect",
            &endpoint,
            "--scenario",
            scenario,
            "--count",
            &count,
            "--timeout-s",
            "60",
            "--wait-s",
            "20",
        ],
        Stdio::piped(),
    );
    let out = lines(watch.stdout.take().unwrap());
    let err = lines(watch.stderr.take().unwrap());
    children.0.push(("python watch".into(), watch));
    // the watcher is subscribed and a daemon has answered it: publish
    let ready = err
        .recv_timeout(Duration::from_secs(30))
        .expect("the python watcher is ready within 30 s");
    assert_eq!(
        ready,
        format!("ready: connected to {endpoint}; daemon of {scenario} answered"),
        "python watcher"
    );

    let mut publish = python(
        &[
            "publish",
            "--connect",
            &endpoint,
            "--samples",
            samples.to_str().unwrap(),
        ],
        Stdio::null(),
    );
    let publish_err = lines(publish.stderr.take().unwrap());
    let status = finish(&mut publish, 60, "python publish");
    let said = drain(&publish_err, 10);
    assert!(status.success(), "python publish: {status}: {said:?}");
    assert!(
        said.iter().any(|l| l.ends_with("keys; the daemon counted them all")),
        "{said:?}"
    );

    let mut got = Vec::new();
    while got.len() < steps as usize {
        let line = out
            .recv_timeout(Duration::from_secs(30))
            .expect("an estimate within 30 s");
        got.push(serde_json::from_str::<Value>(&line).unwrap_or_else(|e| panic!("{e}: {line}")));
    }
    let status = finish(children.get("python watch"), 10, "python watch");
    assert!(status.success(), "python watch: {status}");
    got
}

#[test]
fn python_zenoh_client_publishes_samples_and_decodes_estimates() {
    if !python_has_zenoh() {
        return;
    }
    const STEPS: u32 = 25;
    let dir = TempDir::new("paper");
    let mut s = Scenario::paper();
    s.steps = STEPS;
    let samples = dir.0.join("samples.jsonl");
    write_samples(&s, s.seed, &samples);
    let got = stream(None, "paper", "bincode", &samples, STEPS);

    let want = twin::run_once(&s, s.seed).estimates;
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(g["seq"].as_u64().unwrap(), w.step);
        assert_eq!(g["samples_tick"].as_u64().unwrap(), 4);
        for a in 0..3 {
            let m = g["mean_m"][a].as_f64().unwrap();
            assert!(
                (m - w.mean_m[a]).abs() <= 1e-9 * w.mean_m[a].abs().max(1.0),
                "seq {} axis {a}: {m} vs {}",
                w.step,
                w.mean_m[a]
            );
            for b in 0..3 {
                let c = g["cov_m2"][a][b].as_f64().unwrap();
                assert!((c - w.cov_m2[a][b]).abs() <= 1e-9 * w.cov_m2[a][b].abs().max(1.0));
            }
        }
    }
}

/// `a` and `b` have the same shape (keys, array lengths, null or not)
/// and the same numbers; `at` names the place in messages.
fn same(a: &Value, b: &Value, at: &str) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let (kx, ky): (Vec<_>, Vec<_>) = (x.keys().collect(), y.keys().collect());
            assert_eq!(kx, ky, "{at}: keys");
            for (k, v) in x {
                same(v, &y[k], &format!("{at}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}: {a} vs {b}");
            for (i, (v, w)) in x.iter().zip(y).enumerate() {
                same(v, w, &format!("{at}[{i}]"));
            }
        }
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-12 * x.abs().max(y.abs()), "{at}: {x} vs {y}");
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

/// A 3x3 matrix as JSON gives it: 3 rows of 3 numbers.
fn assert_rows(v: &Value, at: &str) {
    let rows = v.as_array().unwrap_or_else(|| panic!("{at}: not an array: {v}"));
    assert_eq!(rows.len(), 3, "{at}: {v}");
    for r in rows {
        let r = r
            .as_array()
            .unwrap_or_else(|| panic!("{at}: a row is not an array: {v}"));
        assert_eq!(r.len(), 3, "{at}: {v}");
        assert!(r.iter().all(Value::is_number), "{at}: {v}");
    }
}

/// A moving emitter (constant velocity, with a velocity prior box):
/// what the Python client prints does not depend on the daemon's
/// encoding, `velocity_cov_m2ps2` included (bincode gave a flat list of 9).
#[test]
fn python_client_decodes_a_moving_emitter_alike_from_bincode_and_json() {
    if !python_has_zenoh() {
        return;
    }
    const STEPS: u32 = 12;
    let dir = TempDir::new("moving");
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios/moving.toml"))
        .unwrap()
        .replacen("steps = 100", &format!("steps = {STEPS}"), 1)
        .replacen("particles = 1000", "particles = 300", 1);
    let config = dir.0.join("moving.toml");
    std::fs::write(&config, text).unwrap();
    let s = Scenario::from_file(&config).unwrap();
    assert_eq!(s.motion(), emloc::model::scenario::MotionKind::ConstantVelocity);
    let samples = dir.0.join("samples.jsonl");
    write_samples(&s, s.seed, &samples);

    let bincode = stream(Some(&config), "moving", "bincode", &samples, STEPS);
    let json = stream(Some(&config), "moving", "json", &samples, STEPS);
    for (b, j) in bincode.iter().zip(&json) {
        let at = format!("seq {}", b["seq"]);
        for e in [b, j] {
            assert_rows(&e["cov_m2"], &format!("{at} cov_m2"));
            assert_rows(&e["velocity_cov_m2ps2"], &format!("{at} velocity_cov_m2ps2"));
            assert_eq!(e["velocity_mps"].as_array().map(Vec::len), Some(3), "{at}: {e}");
        }
        same(b, j, &at);
    }
}

/// No daemon: `publish` used to drop everything and exit 0, `watch` to
/// exit 1 without a word.
#[test]
fn python_client_without_a_daemon_says_so_and_fails() {
    if !python_has_zenoh() {
        return;
    }
    let dir = TempDir::new("nobody");
    let mut s = Scenario::paper();
    s.steps = 2;
    let samples = dir.0.join("samples.jsonl");
    write_samples(&s, s.seed, &samples);
    let endpoint = free_endpoint();
    let started = Instant::now();

    let mut publish = python(
        &[
            "publish",
            "--connect",
            &endpoint,
            "--samples",
            samples.to_str().unwrap(),
            "--timeout-s",
            "1",
        ],
        Stdio::null(),
    );
    let err = lines(publish.stderr.take().unwrap());
    let status = finish(&mut publish, 20, "python publish");
    let said = drain(&err, 10);
    assert_eq!(status.code(), Some(2), "{said:?}");
    let keys: Vec<String> = (1..=4).map(|i| format!("emloc/v1/paper/rx/drone{i}/sample")).collect();
    assert_eq!(
        said,
        [format!(
            "emloc_client: error: no subscriber for {} after 1 s (no zenoh peer at {endpoint}): is emloc-filterd \
             running there? nothing was published",
            keys.join(", ")
        )]
    );

    let mut watch = python(
        &["watch", "--connect", &endpoint, "--count", "1", "--wait-s", "1"],
        Stdio::null(),
    );
    let err = lines(watch.stderr.take().unwrap());
    let status = finish(&mut watch, 20, "python watch");
    let said = drain(&err, 10);
    assert_eq!(status.code(), Some(2), "{said:?}");
    assert_eq!(
        said,
        [format!(
            "emloc_client: error: no zenoh peer at {endpoint} after 1 s: is emloc-filterd running and listening there?"
        )]
    );
    assert!(started.elapsed() < Duration::from_secs(20), "{:?}", started.elapsed());
}
