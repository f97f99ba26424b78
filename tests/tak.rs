//! `emloc tak` (docs/TAK.md): Cursor-on-Target events of live estimates.
//!
//! - over UDP on loopback, received by a Python listener that parses them
//!   with `takproto` (PyPI; `.ci/run` installs it): each event's latitude
//!   and longitude are the estimate's within 1e-7 degrees, `ce` holds 1 -
//!   e^-1/2 of the estimate's horizontal Gaussian (Monte Carlo here), `le`
//!   is the height's standard deviation, the ellipse's axes are the
//!   covariance's, one uid per scenario;
//! - over TCP to a server that drops the connection: it reconnects and the
//!   events go on;
//! - bad input: one line and exit status 2.
//!
//! Every wait is bounded. Without Python's `takproto` the UDP test says so
//! and passes, except in CI (`CI` set), where it fails.

mod common;

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{first_line_where, free_endpoint, lines, spawn_receivers, within, Children};
use emloc::model::geodetic::LocalFrame;
use emloc::model::scenario::Scenario;
use emloc::service::daemon::{self, DaemonConfig};
use emloc::service::geo::OnEarth;
use emloc::service::transport::{self, Role, ZenohOptions};
use emloc::service::wire::EstimateMsg;
use emloc::tools::tak::{self, CotOptions, TakConfig, CE_PROBABILITY};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde_json::Value;
use tokio_util::sync::CancellationToken;

const LISTENER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/cot_listener.py");

/// The paper's geometry about a geodetic origin, the default static
/// method, the height estimated too (a prior 0 to 400 m high), `steps`
/// steps: its text, for `--config`, and the scenario.
fn scenario(name: &str, steps: u32) -> (String, Scenario) {
    let text = emloc::model::scenario::PAPER_TOML
        .replace("name = \"paper\"", &format!("name = \"{name}\""))
        .replace("method = \"paper\"", "")
        .replace("steps = 100", &format!("steps = {steps}"))
        .replace(
            "prior_max_m = [100000.0, 200000.0, 0.0]",
            "prior_max_m = [100000.0, 200000.0, 400.0]",
        )
        .replace(
            "seed = 1 ",
            "seed = 1\norigin_lat_deg = 48.137\norigin_lon_deg = 11.575\norigin_alt_m = 520.0\n",
        );
    let s = Scenario::from_toml_str(&text, name).expect("the test scenario is valid");
    assert!(s.geodetic_frame().is_some());
    (text, s)
}

fn write_scenario(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("scenario.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// A daemon of `s` in-process, and this test's own record of the
/// estimates it publishes (by step).
async fn daemon_and_watcher(
    s: &Scenario,
    opts: &ZenohOptions,
    token: &CancellationToken,
) -> (
    tokio::task::JoinHandle<Result<daemon::DaemonReport, transport::TransportError>>,
    transport::Session,
    Arc<Mutex<HashMap<u64, EstimateMsg>>>,
) {
    let session = within(10, "daemon session", transport::open(opts, Role::Listener))
        .await
        .expect("daemon session");
    let daemon = tokio::spawn(daemon::run(session, DaemonConfig::new(s.clone()), token.clone()));
    let (watcher, sub) = common::estimate_watcher(opts, &s.name, token).await;
    let seen: Arc<Mutex<HashMap<u64, EstimateMsg>>> = Arc::default();
    let s2 = seen.clone();
    tokio::spawn(async move {
        while let Some(r) = sub.recv().await {
            if let Ok(e) = r.decode::<EstimateMsg>() {
                s2.lock().unwrap().insert(e.seq, e);
            }
        }
    });
    (daemon, watcher, seen)
}

/// The fraction of `n` draws of N(0, cov_h) within `r` of the mean.
fn monte_carlo_inside(cov_h: [[f64; 2]; 2], r: f64, n: usize) -> f64 {
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
    // Cholesky of the 2x2 block
    let l00 = cov_h[0][0].sqrt();
    let l10 = cov_h[1][0] / l00;
    let l11 = (cov_h[1][1] - l10 * l10).max(0.0).sqrt();
    let inside = (0..n)
        .filter(|_| {
            let (a, b): (f64, f64) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
            let (x, y) = (l00 * a, l10 * a + l11 * b);
            x.hypot(y) < r
        })
        .count();
    inside as f64 / n as f64
}

/// The eigenvalues of a symmetric 2x2 block, larger first (closed form).
fn eigenvalues(c: [[f64; 2]; 2]) -> (f64, f64) {
    let m = 0.5 * (c[0][0] + c[1][1]);
    let d = (0.25 * (c[0][0] - c[1][1]).powi(2) + c[0][1] * c[1][0]).sqrt();
    (m + d, m - d)
}

fn attr(v: &Value, key: &str) -> f64 {
    v[key]
        .as_str()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{key} in {v}"))
}

/// Check one event as takproto parsed it against the estimate of its step.
fn check_event(ev: &Value, e: &EstimateMsg, frame: &LocalFrame) {
    let seq = e.seq;
    let g = frame.to_geodetic(e.mean_m);
    let (lat, lon) = (ev["lat"].as_f64().unwrap(), ev["lon"].as_f64().unwrap());
    assert!((lat - g.lat_deg).abs() < 1e-7, "step {seq}: lat {lat} vs {}", g.lat_deg);
    assert!((lon - g.lon_deg).abs() < 1e-7, "step {seq}: lon {lon} vs {}", g.lon_deg);
    assert!((ev["hae"].as_f64().unwrap() - g.alt_m).abs() < 1e-6, "step {seq}: {ev}");
    let at = OnEarth::new(frame, e.mean_m, &e.cov_m2);
    let c = at.cov_enu_m2;
    let h = [[c[0][0], c[0][1]], [c[1][0], c[1][1]]];
    // le: the height's standard deviation at the point
    let le = ev["le"].as_f64().unwrap();
    assert!(e.cov_m2[2][2] > 0.0, "the test scenario estimates the height");
    assert!(
        (le - c[2][2].sqrt()).abs() <= 1e-9 * le,
        "step {seq}: le {le} vs {}",
        c[2][2].sqrt()
    );
    // ce: the circle that holds 1 - e^-1/2 of the horizontal Gaussian
    let ce = ev["ce"].as_f64().unwrap();
    let inside = monte_carlo_inside(h, ce, 200_000);
    assert!(
        (inside - CE_PROBABILITY).abs() < 0.005,
        "step {seq}: {inside} of the mass inside ce = {ce} m, want {CE_PROBABILITY}"
    );
    // the 2-sigma ellipse: semi-axes twice the square roots of the eigenvalues
    let (l1, l2) = eigenvalues(h);
    let el = &ev["ellipse"];
    assert!(
        (attr(el, "major") - 2.0 * l1.sqrt()).abs() < 1e-6 * l1.sqrt(),
        "step {seq}: {el}"
    );
    assert!(
        (attr(el, "minor") - 2.0 * l2.max(0.0).sqrt()).abs() < 1e-6 * l1.sqrt(),
        "step {seq}: {el}"
    );
    // angle clockwise from east, bearing from north: they agree
    let angle = attr(el, "angle");
    let bearing = attr(&ev["emloc"], "major_axis_bearing_deg");
    assert!(((angle + 90.0 - bearing).rem_euclid(180.0)).min((bearing - angle - 90.0).rem_euclid(180.0)) < 1e-9);
    // the major axis: C v = l1 v for v along the bearing
    let (s, co) = bearing.to_radians().sin_cos();
    let v = [s, co]; // east, north
    let cv = [h[0][0] * v[0] + h[0][1] * v[1], h[1][0] * v[0] + h[1][1] * v[1]];
    assert!(
        (cv[0] - l1 * v[0]).abs() + (cv[1] - l1 * v[1]).abs() < 1e-6 * l1,
        "step {seq}: axis {bearing}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cot_events_over_udp_parse_with_takproto_and_land_on_the_estimates() {
    if !common::python_imports("takproto", "takproto") {
        return;
    }
    let steps = 25;
    let (text, s) = scenario("takudp", steps);
    let frame = s.geodetic_frame().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = write_scenario(dir.path(), &text);
    let endpoint = free_endpoint();
    let opts = ZenohOptions::loopback(&endpoint);
    let token = CancellationToken::new();
    let (daemon, watcher, seen) = daemon_and_watcher(&s, &opts, &token).await;
    let mut children = Children::default();

    // the listener, then emloc tak (both ready before the receivers start)
    let mut py = Command::new("python3")
        .args([LISTENER, &steps.to_string(), "30"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start python3");
    let py_out = lines(py.stdout.take().unwrap());
    let mut py_err = py.stderr.take().unwrap();
    children.0.push(("listener".into(), py));
    let ready = py_out
        .recv_timeout(Duration::from_secs(20))
        .expect("the listener says ready");
    let port = ready.strip_prefix("ready ").expect("ready PORT").to_string();
    let cot = format!("udp://127.0.0.1:{port}");
    let mut tak_child = Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args([
            "tak",
            "--cot",
            &cot,
            "--connect",
            &endpoint,
            "--count",
            &steps.to_string(),
        ])
        .arg("--config")
        .arg(&config)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start emloc tak");
    let tak_err = lines(tak_child.stderr.take().unwrap());
    children.0.push(("tak".into(), tak_child));
    let first = first_line_where(&tak_err, 20, |l| l.starts_with("connected to "))
        .unwrap_or_else(|before| panic!("no status line from emloc tak in 20 s: {before:?}"));
    assert!(first.contains(&cot), "{first}");

    let rx = spawn_receivers(&opts, &s, 10.0, &token).await;
    let mut events = Vec::new();
    let until = Instant::now() + Duration::from_secs(60);
    while events.len() < steps as usize {
        let left = until.saturating_duration_since(Instant::now());
        let line = tokio::task::block_in_place(|| py_out.recv_timeout(left)).unwrap_or_else(|_| {
            let mut err = String::new();
            let _ = py_err.read_to_string(&mut err);
            panic!("{} of {steps} events in 60 s; listener: {err}", events.len())
        });
        let v: Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line}"));
        events.push(v);
    }
    for r in rx {
        within(20, "receiver ends", r).await.unwrap().unwrap();
    }
    // emloc tak stops by itself after --count events, and says so
    let status = tokio::task::block_in_place(|| {
        let c = children.get("tak");
        let end = Instant::now() + Duration::from_secs(15);
        loop {
            if let Some(st) = c.try_wait().unwrap() {
                return st;
            }
            assert!(Instant::now() < end, "emloc tak did not stop after --count");
            std::thread::sleep(Duration::from_millis(50));
        }
    });
    assert!(status.success(), "{status}");
    let last: Vec<String> = tak_err.try_iter().collect();
    assert!(
        last.iter()
            .any(|l| l.starts_with(&format!("sent {steps} CoT events to {cot}"))),
        "{last:?}"
    );

    let seen = seen.lock().unwrap().clone();
    let mut seqs = Vec::new();
    for ev in &events {
        assert!(ev.get("error").is_none(), "{ev}");
        assert_eq!(ev["uid"], "emloc-takudp", "one uid per scenario: {ev}");
        assert_eq!(ev["type"], tak::DEFAULT_TYPE);
        assert_eq!(ev["how"], tak::DEFAULT_HOW);
        assert_eq!(ev["callsign"], "emloc takudp");
        assert_eq!(
            ev["proto_agrees"], true,
            "the TAK protobuf of the event says the same: {ev}"
        );
        let (send, stale) = (ev["send_ms"].as_u64().unwrap(), ev["stale_ms"].as_u64().unwrap());
        assert_eq!(ev["start_ms"].as_u64(), Some(send));
        assert_eq!(stale - send, tak::DEFAULT_STALE.as_millis() as u64);
        let seq: u64 = ev["emloc"]["seq"].as_str().unwrap().parse().unwrap();
        let e = seen
            .get(&seq)
            .unwrap_or_else(|| panic!("an event of step {seq}, which was never published"));
        check_event(ev, e, &frame);
        seqs.push(seq);
    }
    assert_eq!(seqs, (1..=u64::from(steps)).collect::<Vec<_>>(), "every step, in order");
    // the last estimate is tight: the test is not checking a cloud's worth of error
    let last = &seen[&u64::from(steps)];
    assert!(last.cov_m2[0][0].sqrt() < 1000.0, "{:?}", last.cov_m2);

    token.cancel();
    within(15, "daemon stops", daemon).await.unwrap().unwrap();
    within(10, "watcher closes", transport::close(watcher)).await;
}

/// The events a TCP server reads, split at `</event>`.
fn read_events(conn: &mut std::net::TcpStream, want: usize, buf: &mut String) -> Vec<String> {
    conn.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut out = Vec::new();
    let mut chunk = [0u8; 4096];
    while out.len() < want {
        while let Some(at) = buf.find("</event>") {
            let end = at + "</event>".len();
            out.push(buf[..end].to_string());
            buf.replace_range(..end, "");
        }
        if out.len() >= want {
            break;
        }
        let n = conn.read(&mut chunk).expect("events within 20 s");
        assert!(n > 0, "the sender closed the connection after {} events", out.len());
        buf.push_str(std::str::from_utf8(&chunk[..n]).unwrap());
    }
    out
}

fn seq_of(event: &str) -> u64 {
    let at = event.find("seq=\"").expect("a seq attribute") + 5;
    event[at..].split('"').next().unwrap().parse().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cot_over_tcp_comes_back_after_the_server_drops_the_connection() {
    let (_, s) = scenario("taktcp", 400);
    let endpoint = free_endpoint();
    let opts = ZenohOptions::loopback(&endpoint);
    let token = CancellationToken::new();
    let (daemon, watcher, _) = daemon_and_watcher(&s, &opts, &token).await;
    let server = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = server.local_addr().unwrap().port();
    let cfg = TakConfig {
        url: format!("tcp://127.0.0.1:{port}").parse().unwrap(),
        frames: [(s.name.clone(), s.geodetic_frame().unwrap())].into_iter().collect(),
        cot: CotOptions::default(),
        count: None,
        queue: 64,
        connect_timeout: Duration::from_secs(5),
        wait_for_peer: Duration::from_secs(10),
        endpoints: endpoint.clone(),
    };
    let session = within(10, "tak session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let tak_token = token.child_token();
    let tak_task = {
        let t = tak_token.clone();
        tokio::spawn(async move { tak::run(session, cfg, t, &mut std::io::sink()).await })
    };
    let rx = spawn_receivers(&opts, &s, 20.0, &token).await;
    let (before, after) = tokio::task::block_in_place(|| {
        let mut buf = String::new();
        let (mut conn, _) = server.accept().unwrap();
        let before = read_events(&mut conn, 5, &mut buf);
        // the server goes away mid-stream; it comes back on the same port
        drop(conn);
        let dropped_at = Instant::now();
        let (mut conn, _) = server.accept().unwrap();
        let back_in = dropped_at.elapsed();
        assert!(back_in < Duration::from_secs(5), "reconnected after {back_in:?}");
        let mut buf = String::new();
        let after = read_events(&mut conn, 5, &mut buf);
        (before, after)
    });
    for e in before.iter().chain(&after) {
        assert!(e.contains("uid=\"emloc-taktcp\""), "{e}");
        assert!(e.starts_with("<?xml"), "one whole event after another: {e}");
    }
    let (b, a): (Vec<u64>, Vec<u64>) = (
        before.iter().map(|e| seq_of(e)).collect(),
        after.iter().map(|e| seq_of(e)).collect(),
    );
    assert!(
        b.windows(2).all(|w| w[0] < w[1]) && a.windows(2).all(|w| w[0] < w[1]),
        "{b:?} {a:?}"
    );
    assert!(
        a[0] > b[b.len() - 1],
        "the events go on after the reconnection: {b:?} then {a:?}"
    );
    tak_token.cancel();
    let report = within(15, "tak stops", tak_task).await.unwrap().expect("tak run");
    assert!(report.reconnects >= 1, "{report:?}");
    assert!(report.sent >= 10, "{report:?}");
    token.cancel();
    for r in rx {
        let _ = within(20, "receiver ends", r).await;
    }
    within(15, "daemon stops", daemon).await.unwrap().unwrap();
    within(10, "watcher closes", transport::close(watcher)).await;
}

/// `emloc tak ARGS`: exit status and stderr, bounded in time.
fn tak_cli(args: &[&str]) -> (Option<i32>, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_emloc"))
        .arg("tak")
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let end = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > end {
            let _ = child.kill();
            panic!("emloc tak {args:?} did not exit within 20 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    (status.code(), err)
}

#[test]
fn bad_input_is_one_line_and_exit_status_2() {
    let dir = tempfile::tempdir().unwrap();
    let (text, _) = scenario("takbad", 5);
    let config = write_scenario(dir.path(), &text);
    let config = config.to_str().unwrap();
    let no_origin = dir.path().join("plain.toml");
    std::fs::write(&no_origin, emloc::model::scenario::PAPER_TOML).unwrap();
    // a port with nothing listening: bound, then freed
    let closed = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let refused = format!("tcp://127.0.0.1:{closed}");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--cot", "127.0.0.1:6969", "--config", config], "no scheme"),
        (
            vec!["--cot", "http://127.0.0.1:6969", "--config", config],
            "unknown scheme",
        ),
        (vec!["--cot", "udp://127.0.0.1", "--config", config], "no port"),
        (
            vec!["--cot", "udp://127.0.0.1:70000", "--config", config],
            "not a number",
        ),
        (vec!["--cot", "udp://127.0.0.1:6969"], "has no geodetic origin"),
        (
            vec!["--cot", "udp://127.0.0.1:6969", "--config", no_origin.to_str().unwrap()],
            "has no geodetic origin",
        ),
        (
            vec!["--cot", "udp://127.0.0.1:6969", "--config", config, "--stale-s=-1"],
            "--stale-s",
        ),
        (
            vec!["--cot", &refused, "--config", config, "--wait-s", "0"],
            "cannot reach the TAK server",
        ),
    ];
    for (args, want) in cases {
        let (code, err) = tak_cli(&args);
        assert_eq!(code, Some(2), "{args:?}: {err}");
        assert_eq!(err.lines().count(), 1, "{args:?}: one line, got: {err}");
        assert!(err.starts_with("error: ") && err.contains(want), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}
