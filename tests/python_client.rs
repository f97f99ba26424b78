//! Interoperability with a client written by others: the official Python
//! zenoh package (`eclipse-zenoh`, installed by `.ci/run`) publishes the
//! samples in JSON and decodes the daemon's bincode estimates by the rules
//! of docs/WIRE.md (`clients/python/emloc_client.py`). The estimates it
//! reads equal the offline twin's for the same seed.
//!
//! Without the Python package the test says so and passes, except in CI
//! (`CI` set), where it fails.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use emloc::eval::twin;
use emloc::model::scenario::Scenario;
use emloc::service::wire::{self, Format, SampleMsg};

const STEPS: u32 = 25;

struct Children(Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn python_has_zenoh() -> bool {
    Command::new("python3")
        .args(["-c", "import zenoh"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

#[test]
fn python_zenoh_client_publishes_samples_and_decodes_estimates() {
    if !python_has_zenoh() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must install eclipse-zenoh (.ci/python-requirements.txt)"
        );
        eprintln!("skipped: python3 cannot import zenoh (pip install eclipse-zenoh==1.10.2)");
        return;
    }
    let client = concat!(env!("CARGO_MANIFEST_DIR"), "/clients/python/emloc_client.py");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut s = Scenario::paper();
    s.steps = STEPS;
    let seed = s.seed;

    // the samples a receiver in another language would send, as JSON lines
    let dir = std::env::temp_dir().join(format!("emloc-py-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let samples = dir.join("samples.jsonl");
    let mut f = std::fs::File::create(&samples).unwrap();
    for tick in twin::simulate(&s, seed) {
        for obs in &tick {
            let msg = SampleMsg::from_observation(&s.name, obs);
            f.write_all(&wire::encode(&msg, Format::Json).unwrap()).unwrap();
            f.write_all(b"\n").unwrap();
        }
    }
    drop(f);

    let mut children = Children(Vec::new());
    children.0.push(
        Command::new(env!("CARGO_BIN_EXE_emloc-filterd"))
            .args(["--listen", &endpoint])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .expect("start emloc-filterd"),
    );
    let mut watch = Command::new("python3")
        .args([
            client,
            "watch",
            "--connect",
            &endpoint,
            "--scenario",
            "paper",
            "--count",
            &STEPS.to_string(),
            "--timeout-s",
            "40",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the python watcher");
    let (tx, rx) = mpsc::channel();
    let out = watch.stdout.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut err = BufReader::new(watch.stderr.take().unwrap());
    children.0.push(watch);
    let mut ready = String::new();
    err.read_line(&mut ready).unwrap();
    assert_eq!(ready.trim(), "ready", "python watcher: {ready}");
    std::thread::sleep(Duration::from_millis(500));

    let publish = Command::new("python3")
        .args([client, "publish", "--connect", &endpoint, "--samples"])
        .arg(&samples)
        .status()
        .expect("run the python publisher");
    assert!(publish.success());

    let want = twin::run_once(&s, seed).estimates;
    let mut got = Vec::new();
    while got.len() < STEPS as usize {
        let line = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("an estimate within 30 s");
        got.push(serde_json::from_str::<serde_json::Value>(&line).unwrap());
    }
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
    std::fs::remove_dir_all(&dir).ok();
}
