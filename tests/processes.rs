//! The real binaries as processes on loopback: `emloc-filterd`, four
//! `emloc-rx`, and `emloc watch --json` reading the estimates; the daemon
//! stops cleanly on SIGTERM. The stream equals the offline twin's.

mod common;

use std::process::{Child, Stdio};
use std::time::Duration;

use common::{free_endpoint, lines, spawn, Children};
use emloc::eval::twin;
use emloc::model::scenario::Scenario;
use emloc::service::wire::EstimateMsg;

const STEPS: u32 = 30;

/// Wait for a child to exit, at most `secs`.
fn wait(child: &mut Child, secs: u64, what: &str) -> std::process::ExitStatus {
    for _ in 0..secs * 20 {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("{what} did not exit within {secs} s");
}

/// The first line on `lines` that `want` accepts, failing after `secs`
/// (or when the child closes the pipe first).
fn wait_for_line(
    lines: &std::sync::mpsc::Receiver<String>,
    secs: u64,
    what: &str,
    want: impl Fn(&str) -> bool,
) -> String {
    let deadline = std::time::Instant::now() + Duration::from_secs(secs);
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        match lines.recv_timeout(left) {
            Ok(line) if want(&line) => return line,
            Ok(_) => {}
            Err(e) => panic!("{what}: no such line within {secs} s ({e})"),
        }
    }
}

#[test]
fn the_binaries_stream_estimates_that_watch_prints_as_json() {
    let endpoint = free_endpoint();
    let mut children = Children::default();
    let daemon = spawn(
        env!("CARGO_BIN_EXE_emloc-filterd"),
        &["--listen", &endpoint],
        "warn",
        Stdio::null(),
        Stdio::inherit(),
    );
    children.0.push(("emloc-filterd".into(), daemon));

    let count = STEPS.to_string();
    let mut watch = spawn(
        env!("CARGO_BIN_EXE_emloc"),
        &[
            "watch",
            "--json",
            "--scenario",
            "paper",
            "--count",
            &count,
            "--timeout-s",
            "45",
            "--connect",
            &endpoint,
        ],
        "info",
        Stdio::piped(),
        Stdio::piped(),
    );
    let out = lines(watch.stdout.take().unwrap());
    let err = lines(watch.stderr.take().unwrap());
    children.0.push(("emloc watch".into(), watch));
    // the watcher says when it is connected and subscribed
    loop {
        let line = err
            .recv_timeout(Duration::from_secs(20))
            .expect("emloc watch starts watching within 20 s");
        if line.contains("watching") {
            assert!(line.contains("connected=true"), "{line}");
            break;
        }
    }

    for id in ["drone1", "drone2", "drone3", "drone4"] {
        let rx = spawn(
            env!("CARGO_BIN_EXE_emloc-rx"),
            &[
                "--receiver",
                id,
                "--rate",
                "50",
                "--steps",
                &count,
                "--connect",
                &endpoint,
            ],
            "warn",
            Stdio::null(),
            Stdio::inherit(),
        );
        children.0.push((format!("emloc-rx {id}"), rx));
    }

    let mut estimates = Vec::new();
    while estimates.len() < STEPS as usize {
        let line = out
            .recv_timeout(Duration::from_secs(30))
            .expect("an estimate line within 30 s");
        let e: EstimateMsg = serde_json::from_str(&line).unwrap_or_else(|e| panic!("not an estimate: {e}: {line}"));
        estimates.push(e);
    }
    let status = wait(&mut children.0[1].1, 10, "emloc watch");
    assert!(status.success(), "emloc watch: {status}");
    for (name, child) in children.0.iter_mut().skip(2) {
        let status = wait(child, 10, name);
        assert!(status.success(), "{name}: {status}");
    }

    // SIGINT stops a receiver mid-run and a watcher without --count: exit 0.
    // Each is signalled once it says it is running (a line on its stderr),
    // not after a guessed delay: the receiver once it has published a
    // sample, the watcher once it is connected and subscribed.
    let mut rx = spawn(
        env!("CARGO_BIN_EXE_emloc-rx"),
        &[
            "--receiver",
            "drone1",
            "--rate",
            "10",
            "--steps",
            "100000",
            "--truth",
            "never",
            "--connect",
            &endpoint,
        ],
        "warn,emloc::service::receiver=debug",
        Stdio::null(),
        Stdio::piped(),
    );
    let rx_err = lines(rx.stderr.take().unwrap());
    children.0.push(("long emloc-rx".into(), rx));
    let mut watch = spawn(
        env!("CARGO_BIN_EXE_emloc"),
        &["watch", "--connect", &endpoint],
        "warn,emloc::service::watch=info",
        Stdio::null(),
        Stdio::piped(),
    );
    let watch_err = lines(watch.stderr.take().unwrap());
    children.0.push(("emloc watch without --count".into(), watch));
    let started = wait_for_line(&rx_err, 20, "long emloc-rx publishes a sample", |l| {
        l.contains("sample published")
    });
    assert!(started.contains("drone1"), "{started}");
    let watching = wait_for_line(&watch_err, 20, "emloc watch without --count watches", |l| {
        l.contains("watching")
    });
    assert!(watching.contains("connected=true"), "{watching}");
    for (i, err) in [(children.0.len() - 2, &rx_err), (children.0.len() - 1, &watch_err)] {
        let (name, child) = &mut children.0[i];
        assert!(child.try_wait().unwrap().is_none(), "{name} still runs");
        // SAFETY: kill(2) on our own child, which has not been reaped.
        assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) }, 0);
        let status = wait(child, 10, name);
        assert!(status.success(), "{name} after SIGINT: {status}");
        // and it stopped for the signal: the receiver says it was cancelled
        // (its run of 100000 steps at 10 Hz was far from done)
        if name.as_str() == "long emloc-rx" {
            // read on to the end of its stderr: the line may still be in the pipe
            wait_for_line(err, 10, "long emloc-rx reports a cancelled run", |l| {
                l.contains("cancelled")
            });
        }
    }

    // SIGTERM: the daemon closes its session and exits 0
    let pid = children.0[0].1.id() as libc::pid_t;
    // SAFETY: kill(2) on our own child, which has not been reaped.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let status = wait(&mut children.0[0].1, 10, "emloc-filterd after SIGTERM");
    assert!(status.success(), "emloc-filterd after SIGTERM: {status}");

    // the stream is the twin's, exactly (serde_json with `float_roundtrip`
    // prints and reads each f64 bit for bit): the first STEPS steps of the
    // paper run, seed 1
    let offline = twin::run_once(&Scenario::paper(), 1).estimates;
    for (k, e) in estimates.iter().enumerate() {
        assert_eq!(e.seq, k as u64 + 1);
        assert_eq!(e.receivers.len(), 4);
        let w = &offline[k];
        let tick = e.seq;
        assert_eq!(e.t_s, w.t_s, "tick {tick} time");
        assert_eq!(e.mean_m, w.mean_m, "tick {tick} mean");
        assert_eq!(e.cov_m2, w.cov_m2, "tick {tick} covariance");
        assert_eq!(e.ess, w.ess, "tick {tick} ess");
        let le = w.log_evidence.is_finite().then_some(w.log_evidence);
        assert_eq!(e.log_evidence, le, "tick {tick} log evidence");
    }
}
