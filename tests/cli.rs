//! The command line as a new user meets it: `emloc twin --method` says
//! when it changes the motion (and `--motion` sets it), `emloc watch`
//! takes `--config` and `--seed` like every process, fails loudly when it
//! reaches no peer and says "connected, but no estimate" apart from that,
//! and no `--help` cites an internal issue number. Every child is bounded
//! in time.

mod common;

use std::path::PathBuf;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{free_endpoint, spawn, Children};

fn emloc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_emloc"))
}

/// A quick copy of the paper scenario (5 steps, 100 particles) with
/// `edit` applied to its text, in a temp file removed on drop.
struct TempScenario(PathBuf);

impl TempScenario {
    fn new(name: &str, edit: impl Fn(String) -> String) -> Self {
        let text = emloc::model::scenario::PAPER_TOML
            .replacen("steps = 100 ", "steps = 5 ", 1)
            .replacen("particles = 1000", "particles = 100", 1);
        let path = std::env::temp_dir().join(format!("emloc-cli-{}-{name}.toml", std::process::id()));
        std::fs::write(&path, edit(text)).unwrap();
        Self(path)
    }
}

impl Drop for TempScenario {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Run `emloc twin --config FILE --runs 1 --no-baselines --json ARGS`.
fn twin(file: &TempScenario, args: &[&str]) -> (Output, String) {
    let out = emloc()
        .args(["twin", "--runs", "1", "--no-baselines", "--json", "--config"])
        .arg(&file.0)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    (out, err)
}

fn motion_of(out: &Output) -> String {
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON report");
    v["motion"].as_str().unwrap().to_string()
}

/// `--method sir` on the paper file switched the motion to static without
/// a word; now a note says so, and `--motion` keeps the random walk.
#[test]
fn twin_says_when_a_method_changes_the_motion_and_motion_sets_it() {
    let paper = TempScenario::new("paper", |t| t);
    let origin = paper.0.display().to_string();

    let (out, err) = twin(&paper, &["--method", "sir"]);
    assert!(out.status.success(), "{err}");
    assert_eq!(motion_of(&out), "static");
    let notes: Vec<&str> = err.lines().filter(|l| l.starts_with("note: ")).collect();
    assert_eq!(
        notes,
        [
            "note: --method sir runs motion static, the default of sir; the scenario ran motion random_walk, \
             the default of paper (--motion random-walk keeps it)",
            &format!(
                "note: {origin} with --method sir: filter.process_noise_m: not used: it is the random walk's step, \
                 and the motion in force is \"static\""
            ),
        ],
        "{err}"
    );

    let (out, err) = twin(&paper, &["--method", "sir", "--motion", "random-walk"]);
    assert!(out.status.success(), "{err}");
    assert_eq!(motion_of(&out), "random_walk");
    assert!(!err.contains("note:"), "{err}");

    // the reverse: a motion that implies another method than the file's default
    let still = TempScenario::new("still", |t| {
        t.replace("method = \"paper\"", "")
            .replace("process_noise_m = [498.0, 6184.3, 0.0]", "")
    });
    let (out, err) = twin(&still, &["--motion", "random-walk"]);
    assert!(out.status.success(), "{err}");
    assert_eq!(motion_of(&out), "random_walk");
    assert!(
        err.contains(
            "note: --motion random-walk runs method sir, the default of random_walk; the scenario ran method \
             resample_move, the default of static"
        ),
        "{err}"
    );
    let (out, err) = twin(&still, &[]);
    assert!(out.status.success(), "{err}");
    assert!(!err.contains("note:"), "{err}");

    // a flag that asks for what cannot be: an error naming file and flags
    let (out, err) = twin(&still, &["--motion", "constant-velocity"]);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert_eq!(
        err.trim_end(),
        format!(
            "error: {} with --motion constant-velocity: filter.motion: \"constant_velocity\" needs a velocity \
             prior box, prior_velocity_min_mps < prior_velocity_max_mps in x or y (m/s): without one every \
             particle starts with the same velocity and the velocity is not estimated",
            still.0.display()
        )
    );
    let (out, err) = twin(&paper, &["--use-phase", "true"]);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("with --use-phase true: filter.use_phase: not used with likelihood"),
        "{err}"
    );
}

/// Wait for `child` to exit, at most `secs`; its status and stderr.
fn finish(child: &mut Child, secs: u64, what: &str) -> (std::process::ExitStatus, String) {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let mut err = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
            return (status, err);
        }
        assert!(
            start.elapsed() < Duration::from_secs(secs),
            "{what} did not exit within {secs} s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn watch(args: &[&str]) -> Child {
    let mut all = vec!["watch"];
    all.extend_from_slice(args);
    // the log filter a user gets without RUST_LOG
    let log = format!("warn,{}", emloc::tools::cli::QUIET_ZENOH);
    spawn(env!("CARGO_BIN_EXE_emloc"), &all, &log, Stdio::null(), Stdio::piped())
}

/// A port nobody listens on: `emloc watch` says so on stderr, naming the
/// endpoint and the topic, and exits 1 after --wait-s (it used to wait
/// 10 s and exit 0). `--config` and `--seed` are accepted: the file's
/// scenario name gives the topic.
#[test]
fn watch_without_a_peer_fails_naming_the_endpoint() {
    let endpoint = free_endpoint();
    let moving = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios/moving.toml");
    let started = Instant::now();
    let mut w = watch(&[
        "--config",
        moving,
        "--seed",
        "7",
        "--connect",
        &endpoint,
        "--wait-s",
        "1",
    ]);
    let (status, err) = finish(&mut w, 15, "emloc watch");
    assert_eq!(status.code(), Some(1), "{err}");
    assert_eq!(
        err.trim_end(),
        format!(
            "error: no zenoh peer at {endpoint} after 1 s (watching emloc/v1/moving/estimate): is emloc-filterd \
             running and listening there? (--connect ENDPOINT)"
        )
    );
    assert!(started.elapsed() < Duration::from_secs(8), "{:?}", started.elapsed());

    // with --count, a shorter --timeout-s bounds the wait: still "no peer"
    let mut w = watch(&["--count", "1", "--timeout-s", "1.5", "--connect", &endpoint]);
    let (status, err) = finish(&mut w, 15, "emloc watch --count");
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("error: no zenoh peer at {endpoint} after 1.5 s")),
        "{err}"
    );

    // --scenario and --config both name the scenario: refused by the parser
    let mut w = watch(&["--scenario", "paper", "--config", moving, "--connect", &endpoint]);
    let (status, err) = finish(&mut w, 15, "emloc watch --scenario --config");
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains("cannot be used with"), "{err}");
}

/// A daemon but no receivers: the watcher says it is connected and that
/// the daemon answers, then that no estimate came, and a --count run
/// ends with an error that says the same (not "no peer").
#[test]
fn watch_connected_without_estimates_says_so() {
    let endpoint = free_endpoint();
    let mut children = Children::default();
    children.0.push((
        "emloc-filterd".into(),
        spawn(
            env!("CARGO_BIN_EXE_emloc-filterd"),
            &["--listen", &endpoint],
            "warn",
            Stdio::null(),
            Stdio::null(),
        ),
    ));
    let mut w = watch(&[
        "--scenario",
        "paper",
        "--count",
        "1",
        "--wait-s",
        "1",
        "--timeout-s",
        "4",
        "--connect",
        &endpoint,
    ]);
    let (status, err) = finish(&mut w, 20, "emloc watch");
    assert_eq!(status.code(), Some(1), "{err}");
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(
        lines,
        [
            format!(
                "connected to {endpoint}; daemon of paper answered; waiting for estimates on emloc/v1/paper/estimate"
            ),
            "connected, and the daemon answers, but no estimate came in 1 s: it publishes one per tick with samples \
             (are the receivers publishing?)"
                .to_string(),
            "error: timed out after 4 s with 0 of 1 estimates on emloc/v1/paper/estimate (connected, and the daemon \
             answers, but no estimate came in 4 s: it publishes one per tick with samples (are the receivers \
             publishing?))"
                .to_string(),
        ],
        "{err}"
    );
}

/// User-facing texts name no internal issue numbers.
#[test]
fn no_help_cites_an_issue() {
    let mut helps = Vec::new();
    for cmd in ["twin", "bench", "report", "watch", "demo", "loadtest"] {
        helps.push((format!("emloc {cmd}"), emloc().args([cmd, "--help"]).output().unwrap()));
    }
    helps.push(("emloc".into(), emloc().arg("--help").output().unwrap()));
    for bin in [env!("CARGO_BIN_EXE_emloc-rx"), env!("CARGO_BIN_EXE_emloc-filterd")] {
        helps.push((bin.to_string(), Command::new(bin).arg("--help").output().unwrap()));
    }
    for (name, out) in helps {
        assert!(out.status.success(), "{name} --help");
        let text = String::from_utf8_lossy(&out.stdout).to_lowercase();
        assert!(!text.contains("issue"), "{name} --help: {text}");
    }
}
