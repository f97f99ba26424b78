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

    // SIGINT stops a receiver mid-run and a watcher without --count: exit 0
    let rx = spawn(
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
        "warn",
        Stdio::null(),
        Stdio::inherit(),
    );
    children.0.push(("long emloc-rx".into(), rx));
    let watch = spawn(
        env!("CARGO_BIN_EXE_emloc"),
        &["watch", "--connect", &endpoint],
        "warn",
        Stdio::null(),
        Stdio::inherit(),
    );
    children.0.push(("emloc watch without --count".into(), watch));
    std::thread::sleep(Duration::from_millis(500));
    for i in [children.0.len() - 2, children.0.len() - 1] {
        let (name, child) = &mut children.0[i];
        assert!(child.try_wait().unwrap().is_none(), "{name} still runs");
        // SAFETY: kill(2) on our own child, which has not been reaped.
        assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) }, 0);
        let status = wait(child, 10, name);
        assert!(status.success(), "{name} after SIGINT: {status}");
    }

    // SIGTERM: the daemon closes its session and exits 0
    let pid = children.0[0].1.id() as libc::pid_t;
    // SAFETY: kill(2) on our own child, which has not been reaped.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let status = wait(&mut children.0[0].1, 10, "emloc-filterd after SIGTERM");
    assert!(status.success(), "emloc-filterd after SIGTERM: {status}");

    // the stream is the twin's: the first STEPS steps of the paper run, seed 1
    let offline = twin::run_once(&Scenario::paper(), 1).estimates;
    for (k, e) in estimates.iter().enumerate() {
        assert_eq!(e.seq, k as u64 + 1);
        assert_eq!(e.receivers.len(), 4);
        let w = &offline[k];
        for a in 0..3 {
            let d = (e.mean_m[a] - w.mean_m[a]).abs() / w.mean_m[a].abs().max(1.0);
            assert!(d <= 1e-9, "tick {} axis {a}: {} vs {}", e.seq, e.mean_m[a], w.mean_m[a]);
        }
    }
}
