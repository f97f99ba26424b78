//! A new user's path through the binaries (issue: record, replay, export,
//! watch and web as the docs give them): no error says its cause twice;
//! `emloc-rx`, `emloc web` and `emloc export --live` fail in one line when
//! nobody is at the endpoint (unless told to go on); `emloc watch` started
//! after a run shows the run's last estimate; a scenario whose receivers
//! all went quiet is `idle`, not `lost`; `emloc-rx --steps` is a count, so
//! the README's restart recipe publishes the next 100 steps, and the first
//! tick after the pause is `degraded` as the README says. Every child is
//! bounded in time.

mod common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{free_endpoint, spawn, Children};
use emloc::service::keys::Topics;
use emloc::service::transport::{self, Role, ZenohOptions};
use emloc::service::wire::{EstimateMsg, HealthMsg, HealthStatus};

fn emloc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_emloc"))
}

/// Wait for `child` to exit, at most `secs`; its status, stdout and stderr.
fn finish(child: &mut Child, secs: u64, what: &str) -> (std::process::ExitStatus, String, String) {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let mut out = String::new();
            let mut err = String::new();
            if let Some(o) = child.stdout.as_mut() {
                o.read_to_string(&mut out).unwrap();
            }
            if let Some(e) = child.stderr.as_mut() {
                e.read_to_string(&mut err).unwrap();
            }
            return (status, out, err);
        }
        if start.elapsed() > Duration::from_secs(secs) {
            let _ = child.kill();
            panic!("{what} did not exit within {secs} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn run(bin: &str, args: &[&str], secs: u64) -> (std::process::ExitStatus, String, String) {
    let log = format!("warn,{}", emloc::tools::cli::QUIET_ZENOH);
    let mut c = spawn(bin, args, &log, Stdio::piped(), Stdio::piped());
    finish(&mut c, secs, &format!("{bin} {args:?}"))
}

/// The paper scenario, `steps` steps, with `[daemon]` settings, written
/// to `dir`.
fn scenario_file(dir: &Path, steps: u32, daemon: &str) -> PathBuf {
    let text = emloc::model::scenario::PAPER_TOML.replacen("steps = 100 ", &format!("steps = {steps} "), 1);
    let path = dir.join("paper.toml");
    std::fs::write(&path, format!("{text}\n[daemon]\n{daemon}\n")).unwrap();
    path
}

/// The error line of a failed command: no ": "-separated part of it comes
/// twice, and `cause` is in it exactly once.
fn assert_said_once(what: &str, err: &str, cause: &str) {
    let line = err
        .lines()
        .find(|l| l.contains("error: "))
        .unwrap_or_else(|| panic!("{what}: no error line in {err:?}"));
    assert_eq!(line.matches(cause).count(), 1, "{what}: {cause:?} not once in {line}");
    let parts: Vec<&str> = line.split(": ").map(str::trim).filter(|p| p.len() >= 6).collect();
    for (i, p) in parts.iter().enumerate() {
        assert!(!parts[i + 1..].contains(p), "{what}: {p:?} twice in {line}");
    }
}

#[test]
fn no_error_repeats_its_cause() {
    let dir = tempfile::tempdir().unwrap();
    let nosuch = dir.path().join("nosuch.mcap");
    let nosuch = nosuch.to_str().unwrap();
    let busy = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let busy_port = busy.local_addr().unwrap().port();
    let busy_addr = format!("127.0.0.1:{busy_port}");
    let busy_endpoint = format!("tcp/{busy_addr}");
    let bad_dir = dir.path().join("no/such/dir/x.mcap");
    let emloc_bin = env!("CARGO_BIN_EXE_emloc");
    let cases: Vec<(&str, Vec<&str>, &str)> = vec![
        (emloc_bin, vec!["replay", nosuch], "No such file or directory"),
        (emloc_bin, vec!["export", nosuch], "No such file or directory"),
        (
            emloc_bin,
            vec!["web", "--listen", "127.0.0.1:80800", "--wait-s", "0"],
            "invalid port value",
        ),
        (
            emloc_bin,
            vec!["web", "--listen", &busy_addr, "--wait-s", "0"],
            "Address already in use",
        ),
        (
            env!("CARGO_BIN_EXE_emloc-filterd"),
            vec!["--listen", &busy_endpoint],
            "Address already in use",
        ),
        (
            emloc_bin,
            vec!["record", "--wait-s", "0", "--out", bad_dir.to_str().unwrap()],
            "No such file or directory",
        ),
        (emloc_bin, vec!["twin", "--config", nosuch], "No such file or directory"),
        (
            env!("CARGO_BIN_EXE_emloc-rx"),
            vec!["--receiver", "drone1", "--config", nosuch],
            "No such file or directory",
        ),
    ];
    for (bin, args, cause) in cases {
        let (status, _, err) = run(bin, &args, 30);
        let what = format!(
            "{} {}",
            Path::new(bin).file_name().unwrap().to_string_lossy(),
            args.join(" ")
        );
        assert!(!status.success(), "{what} succeeded: {err}");
        assert_said_once(&what, &err, cause);
    }
    drop(busy);
}

#[test]
fn the_line_check_can_fail() {
    let r = std::panic::catch_unwind(|| {
        assert_said_once("t", "error: x.mcap: gone (os error 2): gone (os error 2)", "gone")
    });
    assert!(r.is_err());
}

#[test]
fn a_receiver_with_nobody_at_the_endpoint_fails_in_one_line_unless_told_to_publish() {
    let endpoint = free_endpoint();
    let started = Instant::now();
    let (status, _, err) = run(
        env!("CARGO_BIN_EXE_emloc-rx"),
        &["--receiver", "drone1", "--connect", &endpoint, "--wait-s", "1"],
        20,
    );
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(started.elapsed() < Duration::from_secs(10));
    let errors: Vec<&str> = err.lines().filter(|l| l.contains("error")).collect();
    assert_eq!(
        errors,
        [format!(
            "emloc-rx: error: no subscriber for emloc/v1/paper/rx/drone1/sample after 1 s (no zenoh peer at \
             {endpoint}): is emloc-filterd running this scenario there? (--connect ENDPOINT; --publish-anyway \
             publishes without one)"
        )],
        "{err}"
    );
    // --publish-anyway: the old behaviour, said
    let (status, _, err) = run(
        env!("CARGO_BIN_EXE_emloc-rx"),
        &[
            "--receiver",
            "drone1",
            "--connect",
            &endpoint,
            "--wait-s",
            "0.5",
            "--publish-anyway",
            "--steps",
            "2",
            "--rate",
            "50",
        ],
        20,
    );
    assert!(status.success(), "{err}");
    assert!(err.contains("publishing anyway"), "{err}");
    // --wait-recorder with a daemon but no recorder: the recorder is named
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
    let (status, _, err) = run(
        env!("CARGO_BIN_EXE_emloc-rx"),
        &[
            "--receiver",
            "drone1",
            "--connect",
            &endpoint,
            "--wait-s",
            "3",
            "--wait-recorder",
        ],
        30,
    );
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(
        err.contains("no recorder of paper after 3 s (--wait-recorder)"),
        "{err}"
    );
}

#[test]
fn the_page_server_and_the_live_export_fail_in_one_line_when_nobody_is_there() {
    let endpoint = free_endpoint();
    let started = Instant::now();
    let (status, out, err) = run(
        env!("CARGO_BIN_EXE_emloc"),
        &[
            "web",
            "--connect",
            &endpoint,
            "--listen",
            "127.0.0.1:0",
            "--wait-s",
            "1",
        ],
        20,
    );
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(out.is_empty(), "the URL was printed: {out}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.starts_with(&format!(
            "error: no zenoh peer at {endpoint} after 1 s (serving http://127.0.0.1:"
        )),
        "{err}"
    );
    // --serve-anyway serves the page, and says why it warns
    let log = format!("warn,{}", emloc::tools::cli::QUIET_ZENOH);
    let mut web = spawn(
        env!("CARGO_BIN_EXE_emloc"),
        &[
            "web",
            "--connect",
            &endpoint,
            "--listen",
            "127.0.0.1:0",
            "--wait-s",
            "0.5",
            "--serve-anyway",
        ],
        &log,
        Stdio::piped(),
        Stdio::piped(),
    );
    let lines = common::lines(web.stdout.take().unwrap());
    let first = lines.recv_timeout(Duration::from_secs(20)).expect("the URL line");
    let _ = web.kill();
    let _ = web.wait();
    assert!(first.starts_with("emloc web: http://127.0.0.1:"), "{first}");

    // export --live: the missing origin is said at once, then no peer
    let (status, _, err) = run(
        env!("CARGO_BIN_EXE_emloc"),
        &[
            "export",
            "--live",
            "--scenario",
            "paper",
            "--connect",
            &endpoint,
            "--wait-s",
            "1",
            "--timeout-s",
            "60",
        ],
        30,
    );
    assert_eq!(status.code(), Some(1), "{err}");
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 2, "{err}");
    assert!(
        lines[0].starts_with("note: the scenario has no geodetic origin"),
        "{err}"
    );
    assert_eq!(
        lines[1],
        format!(
            "error: no zenoh peer at {endpoint} after 1 s (exporting emloc/v1/paper/estimate): is emloc-filterd \
             running and listening there? (--connect ENDPOINT)"
        )
    );
    assert!(started.elapsed() < Duration::from_secs(25), "{:?}", started.elapsed());
}

/// The health of the daemon at `endpoint` for `scenario`.
async fn health(endpoint: &str, scenario: &str) -> HealthMsg {
    let session = common::within(
        10,
        "session",
        transport::open(&ZenohOptions::loopback(endpoint), Role::Connector),
    )
    .await
    .unwrap();
    let token = tokio_util::sync::CancellationToken::new();
    assert!(transport::wait_for_peer(&session, Duration::from_secs(10), &token).await);
    let key = Topics::new(scenario).unwrap().health();
    let replies = transport::get(&session, key, Duration::from_secs(3)).await.unwrap();
    transport::close(session).await;
    replies.first().expect("the daemon answers").decode().unwrap()
}

fn receivers(children: &mut Children, config: &str, endpoint: &str, extra: &[&str]) {
    for i in 1..=4 {
        let id = format!("drone{i}");
        let mut args = vec![
            "--config",
            config,
            "--receiver",
            &id,
            "--connect",
            endpoint,
            "--rate",
            "20",
        ];
        args.extend_from_slice(extra);
        children.0.push((
            format!("{id} {extra:?}"),
            spawn(
                env!("CARGO_BIN_EXE_emloc-rx"),
                &args,
                "info,zenoh=warn",
                Stdio::null(),
                Stdio::piped(),
            ),
        ));
    }
}

/// Wait for every receiver child, at most `secs`; their stderr.
fn wait_receivers(children: &mut Children, secs: u64) -> Vec<String> {
    let names: Vec<String> = children
        .0
        .iter()
        .map(|(n, _)| n.clone())
        .filter(|n| n.starts_with("drone"))
        .collect();
    names
        .into_iter()
        .map(|n| {
            let mut c = children.remove(&n);
            let (status, _, err) = finish(&mut c, secs, &n);
            assert!(status.success(), "{n}: {err}");
            err
        })
        .collect()
}

/// After a run: `emloc watch` shows its last estimate at once; the health
/// says `idle` (not `lost`) once every receiver is quiet; the README's
/// restart recipe (`--first-step 21 --steps 20` here) publishes the next
/// 20 steps, and the first tick after the pause is degraded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_a_run_watch_starts_from_its_last_estimate_the_scenario_is_idle_and_a_restart_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let config = scenario_file(dir.path(), 20, "stale_after_s = 1.0");
    let config = config.to_str().unwrap();
    let endpoint = free_endpoint();
    let mut children = Children::default();
    children.0.push((
        "emloc-filterd".into(),
        spawn(
            env!("CARGO_BIN_EXE_emloc-filterd"),
            &["--config", config, "--listen", &endpoint],
            "warn",
            Stdio::null(),
            Stdio::null(),
        ),
    ));
    receivers(&mut children, config, &endpoint, &[]);
    for err in wait_receivers(&mut children, 60) {
        assert!(err.contains("published=20"), "{err}");
    }
    // the run is over: a watcher started now prints its last estimate
    let (status, out, err) = run(
        env!("CARGO_BIN_EXE_emloc"),
        &[
            "watch",
            "--json",
            "--count",
            "1",
            "--timeout-s",
            "15",
            "--connect",
            &endpoint,
        ],
        30,
    );
    assert!(status.success(), "{err}");
    let last: EstimateMsg = serde_json::from_str(out.trim()).expect("one estimate");
    assert_eq!(last.seq, 20, "{out}");
    // every receiver quiet for stale_after_s: idle, not lost
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let h = health(&endpoint, "paper").await;
    assert_eq!(h.status, HealthStatus::Idle, "{h:?}");
    assert_eq!(h.counters.recoveries, 0);

    // the restart recipe: the next 20 steps
    let log = format!("warn,{}", emloc::tools::cli::QUIET_ZENOH);
    let mut watch = spawn(
        env!("CARGO_BIN_EXE_emloc"),
        &[
            "watch",
            "--json",
            "--count",
            "21",
            "--timeout-s",
            "60",
            "--connect",
            &endpoint,
        ],
        &log,
        Stdio::piped(),
        Stdio::null(),
    );
    let estimates = common::lines(watch.stdout.take().unwrap());
    children.0.push(("watch".into(), watch));
    // the first line is the last estimate of the run before
    let first: EstimateMsg = serde_json::from_str(&estimates.recv_timeout(Duration::from_secs(20)).unwrap()).unwrap();
    assert_eq!(first.seq, 20);
    receivers(
        &mut children,
        config,
        &endpoint,
        &["--first-step", "21", "--steps", "20"],
    );
    for err in wait_receivers(&mut children, 60) {
        assert!(err.contains("published=20"), "{err}");
    }
    let mut after: Vec<EstimateMsg> = Vec::new();
    while after.len() < 20 {
        let line = estimates
            .recv_timeout(Duration::from_secs(20))
            .expect("an estimate of the restart");
        after.push(serde_json::from_str(&line).unwrap());
    }
    let seqs: Vec<u64> = after.iter().map(|e| e.seq).collect();
    assert_eq!(seqs, (21..=40).collect::<Vec<u64>>());
    // the receivers were stale, and ticks do not wait for stale receivers:
    // the first tick closed on the first of them (degraded), and the
    // samples of the others came late and were used late; then all four
    let short: Vec<&EstimateMsg> = after.iter().take_while(|e| e.samples_tick < 4).collect();
    assert!(
        !short.is_empty(),
        "the first tick after the pause had every sample: {:?}",
        after[0]
    );
    assert!(short.iter().all(|e| e.status.as_str() == "degraded"), "{short:?}");
    // the late ones go into the next tick's update: every sample used once
    let used: u64 = after.iter().map(|e| u64::from(e.samples_tick)).sum();
    assert_eq!(used, 80, "{after:?}");
    assert!(
        after[short.len()..].iter().all(|e| e.status.as_str() == "ok"),
        "{after:?}"
    );
    let late: u64 = short.iter().map(|e| 4 - u64::from(e.samples_tick)).sum();
    let h = health(&endpoint, "paper").await;
    assert_eq!(h.counters.used, 4 * 40, "every sample used: {h:?}");
    assert_eq!(h.counters.late_used, late, "{h:?}");
}

/// The fields the README lists for `emloc twin --json` are in the report,
/// and `stages` only with the phase stages, as the README now says.
#[test]
fn the_readmes_twin_fields_are_the_reports() {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let start = readme
        .find("`--json` prints one JSON object (fields: ")
        .expect("the README's field list");
    let list = &readme[start..];
    let list = &list[..list.find(").").unwrap()];
    let fields: Vec<&str> = list.split('`').skip(3).step_by(2).collect();
    assert!(fields.len() >= 10 && fields.contains(&"stages"), "{fields:?}");
    let report = |config: &str| {
        let out = emloc()
            .args(["twin", "--runs", "1", "--no-baselines", "--json", "--config", config])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let paper = report(concat!(env!("CARGO_MANIFEST_DIR"), "/config/paper.toml"));
    for f in &fields {
        assert_eq!(
            paper.get(f).is_some(),
            *f != "stages",
            "{f} in the paper's report: {paper}"
        );
    }
    let phase = report(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/scenarios/paper_phase.toml"
    ));
    assert!(phase.get("stages").is_some_and(|s| s.is_array()), "{phase}");
}
