//! Issue 5 with the real binaries as processes on loopback: one receiver of
//! four is killed (the estimates go on, `degraded`, from the other three)
//! and restarted (used again); the daemon is killed with SIGKILL mid-run
//! and restarted (it resumes from its checkpoint, no worse than before),
//! then its checkpoint is corrupted (refused, with a clear line, and a
//! fresh start). An in-process watcher session reads the estimates and
//! queries the health topic.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::{free_endpoint, lines, next_estimate, spawn, within, Children};
use emloc::model::scenario::Scenario;
use emloc::service::daemon::checkpoint;
use emloc::service::daemon::health::ReceiverState;
use emloc::service::daemon::Snapshot;
use emloc::service::keys::Topics;
use emloc::service::transport::{self, Session, Subscriber, ZenohOptions};
use emloc::service::wire::{EstimateMsg, EstimateStatus, HealthMsg};
use tokio_util::sync::CancellationToken;

/// The first line containing `what`, within `secs`; the lines before it
/// are echoed to stderr for the test log.
fn wait_for_line(rx: &mpsc::Receiver<String>, what: &str, secs: u64) -> String {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let line = rx
            .recv_timeout(left)
            .unwrap_or_else(|_| panic!("no line with {what:?} within {secs} s"));
        eprintln!("  daemon: {line}");
        if line.contains(what) {
            return line;
        }
    }
}

fn wait_exit(child: &mut Child, secs: u64, what: &str) -> std::process::ExitStatus {
    for _ in 0..secs * 20 {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("{what} did not exit within {secs} s");
}

fn sigterm(child: &Child) {
    // SAFETY: kill(2) on our own child, which has not been reaped.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) }, 0);
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("emloc-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Write `s` where the binaries can read it.
fn write_scenario(s: &Scenario, dir: &Path) -> String {
    let path = dir.join("scenario.toml");
    std::fs::write(&path, s.to_toml_string()).unwrap();
    path.display().to_string()
}

fn receiver(config: &str, id: &str, endpoint: &str, rate: &str, first_step: u64) -> Child {
    let first = first_step.to_string();
    spawn(
        env!("CARGO_BIN_EXE_emloc-rx"),
        &[
            "--config",
            config,
            "--receiver",
            id,
            "--rate",
            rate,
            "--steps",
            "1000000",
            "--first-step",
            &first,
            "--truth",
            "never",
            "--connect",
            endpoint,
        ],
        "warn",
        Stdio::null(),
        Stdio::inherit(),
    )
}

/// An in-process watcher of the paper scenario's estimates.
async fn watcher(endpoint: &str, token: &CancellationToken) -> (Session, Subscriber) {
    common::estimate_watcher(&ZenohOptions::loopback(endpoint), "paper", token).await
}

/// Read estimates until `n` in a row satisfy `ok`; returns them, and how
/// many estimates came before.
async fn until_run(
    sub: &Subscriber,
    n: usize,
    secs: u64,
    ok: impl Fn(&EstimateMsg) -> bool,
) -> (Vec<EstimateMsg>, usize) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(secs);
    let mut run = Vec::new();
    let mut before = 0;
    while run.len() < n {
        let left = deadline
            .saturating_duration_since(tokio::time::Instant::now())
            .as_secs()
            .max(1);
        let e = next_estimate(sub, left).await;
        if ok(&e) {
            run.push(e);
        } else {
            before += run.len() + 1;
            run.clear();
        }
        assert!(tokio::time::Instant::now() < deadline, "no run of {n} within {secs} s");
    }
    (run, before)
}

async fn health(w: &Session) -> HealthMsg {
    let key = Topics::new("paper").unwrap().health();
    let replies = within(10, "health query", transport::get(w, key, Duration::from_secs(5)))
        .await
        .unwrap();
    replies.first().expect("the daemon answers").decode().unwrap()
}

fn error_m(e: &EstimateMsg, truth: [f64; 3]) -> f64 {
    (e.mean_m[0] - truth[0]).hypot(e.mean_m[1] - truth[1])
}

const ALL: [&str; 4] = ["drone1", "drone2", "drone3", "drone4"];

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_killed_receiver_degrades_the_estimates_and_is_used_again_when_it_returns() {
    // Algorithm 1 on the paper's geometry, 40 ticks per second
    let mut s = Scenario::paper();
    s.daemon.tick_timeout_s = 0.3;
    s.daemon.stale_after_s = 0.4;
    s.daemon.health_every_s = 0.5;
    let dir = temp_dir("rx-kill");
    let config = write_scenario(&s, &dir);
    let endpoint = free_endpoint();
    let token = CancellationToken::new();
    let mut children = Children::default();
    let daemon = spawn(
        env!("CARGO_BIN_EXE_emloc-filterd"),
        &["--config", &config, "--listen", &endpoint],
        "warn",
        Stdio::null(),
        Stdio::inherit(),
    );
    children.0.push(("daemon".into(), daemon));
    let (w, sub) = watcher(&endpoint, &token).await;
    for id in ALL {
        children.0.push((id.into(), receiver(&config, id, &endpoint, "40", 1)));
    }

    // all four: ok
    let (healthy, _) = until_run(&sub, 20, 30, |e| e.receivers == ALL && e.status == EstimateStatus::Ok).await;
    let killed_after = healthy.last().unwrap().seq;
    let mut drone4 = children.remove("drone4");
    drone4.kill().unwrap();
    drone4.wait().unwrap();
    let killed_at = Instant::now();

    // three: degraded, and at the full rate once drone4 is stale
    let three = ["drone1", "drone2", "drone3"];
    let (degraded, before) = until_run(&sub, 40, 20, |e| {
        e.receivers == three && e.status == EstimateStatus::Degraded
    })
    .await;
    let took = killed_at.elapsed();
    let span = (degraded.last().unwrap().seq - degraded[0].seq) as f64;
    assert_eq!(span, 39.0, "consecutive ticks");
    let h = health(&w).await;
    let d4 = h.receivers.iter().find(|r| r.id == "drone4").unwrap();
    assert_eq!(d4.state, ReceiverState::Stale);
    eprintln!(
        "drone4 killed after tick {killed_after}; {before} estimates later, 40 degraded ones by {:.2} s; health {}",
        took.as_secs_f64(),
        h.status
    );
    assert!(
        took < Duration::from_secs(8),
        "degraded estimates came {took:?} after the kill"
    );
    for e in &degraded {
        assert!(e.mean_m.iter().all(|v| v.is_finite()));
        assert_eq!(e.samples_tick, 3);
    }

    // drone4 comes back a little ahead of the others (its start-up takes
    // a moment): used again at once, all four ok
    let now_seq = degraded.last().unwrap().seq;
    children.0.push((
        "drone4".into(),
        receiver(&config, "drone4", &endpoint, "40", now_seq + 40),
    ));
    let back_at = Instant::now();
    let (back, _) = until_run(&sub, 20, 20, |e| e.receivers == ALL && e.status == EstimateStatus::Ok).await;
    eprintln!(
        "drone4 restarted at step {}: four receivers again from tick {} ({:.2} s)",
        now_seq + 40,
        back[0].seq,
        back_at.elapsed().as_secs_f64()
    );
    let h = health(&w).await;
    assert!(h
        .receivers
        .iter()
        .all(|r| r.state == ReceiverState::Active && r.used > 0));
    assert_eq!(h.counters.recoveries, 0);
    assert_eq!(h.counters.exclusions, 0);

    // the error stays in the band of Algorithm 1 on these data
    let truth = s.emitter.position_m;
    let last = back.last().unwrap();
    let worst_degraded = degraded.iter().map(|e| error_m(e, truth)).fold(0.0, f64::max);
    eprintln!(
        "error: {:.0} m at tick {}, worst while degraded {:.0} m",
        error_m(last, truth),
        last.seq,
        worst_degraded
    );
    assert!((last.mean_m[0] - truth[0]).abs() < 3_000.0, "{:?}", last.mean_m);
    assert!((last.mean_m[1] - truth[1]).abs() < 12_000.0, "{:?}", last.mean_m);
    assert!(worst_degraded < 20_000.0);

    shut_down(&mut children, &token, w, &dir).await;
}

/// SIGTERM the daemon (it must exit 0), close the watcher, remove `dir`.
async fn shut_down(children: &mut Children, token: &CancellationToken, w: Session, dir: &Path) {
    sigterm(children.get("daemon"));
    let status = wait_exit(children.get("daemon"), 10, "emloc-filterd after SIGTERM");
    assert!(status.success(), "{status}");
    token.cancel();
    within(10, "close", transport::close(w)).await;
    let _ = std::fs::remove_dir_all(dir);
}

fn start_daemon(config: &str, endpoint: &str, ckpt: &str) -> (Child, mpsc::Receiver<String>) {
    let mut d = spawn(
        env!("CARGO_BIN_EXE_emloc-filterd"),
        &["--config", config, "--listen", endpoint, "--checkpoint", ckpt],
        "info,zenoh=warn",
        Stdio::null(),
        Stdio::piped(),
    );
    let err = lines(d.stderr.take().unwrap());
    (d, err)
}

/// Estimates until one comes from the daemon started after `since`
/// (the first whose tick is beyond `after`).
async fn first_after(sub: &Subscriber, after: u64) -> EstimateMsg {
    loop {
        let e = next_estimate(sub, 30).await;
        if e.seq > after {
            return e;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_sigkilled_daemon_resumes_from_its_checkpoint_and_refuses_a_corrupt_one() {
    // the default static method on the paper's geometry, 20 ticks per
    // second, a checkpoint every 0.3 s
    let text = emloc::model::scenario::PAPER_TOML.replace("method = \"paper\"", "");
    let mut s = Scenario::from_toml_str(&text, "static paper").unwrap();
    s.daemon.checkpoint_every_s = 0.3;
    s.daemon.tick_timeout_s = 0.3;
    s.daemon.stale_after_s = 0.5;
    let dir = temp_dir("daemon-kill");
    let config = write_scenario(&s, &dir);
    let ckpt = dir.join("paper.ckpt");
    let ckpt_s = ckpt.display().to_string();
    let endpoint = free_endpoint();
    let token = CancellationToken::new();
    let truth = s.emitter.position_m;
    let mut children = Children::default();
    let (daemon, err) = start_daemon(&config, &endpoint, &ckpt_s);
    children.0.push(("daemon".into(), daemon));
    wait_for_line(&err, "no checkpoint yet", 20);
    let (w, sub) = watcher(&endpoint, &token).await;
    for id in ALL {
        children.0.push((id.into(), receiver(&config, id, &endpoint, "20", 1)));
    }

    // converge, with a checkpoint of tick 30 or later on disk
    let mut last = next_estimate(&sub, 30).await;
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let on_disk = checkpoint::read::<Snapshot>(&s, &ckpt)
            .ok()
            .flatten()
            .and_then(|c| c.last_closed);
        if last.seq >= 40 && on_disk.is_some_and(|t| t >= 30) {
            break;
        }
        assert!(Instant::now() < deadline, "no checkpoint of tick 30 within 30 s");
        last = next_estimate(&sub, 10).await;
    }
    // SIGKILL mid-run: whatever was received last is the last estimate
    let mut daemon = children.remove("daemon");
    daemon.kill().unwrap();
    daemon.wait().unwrap();
    let killed_at = Instant::now();
    while let Ok(Some(r)) = tokio::time::timeout(Duration::from_millis(300), sub.recv()).await {
        last = r.decode().unwrap();
    }
    let saved: Snapshot = checkpoint::read(&s, &ckpt).unwrap().expect("the checkpoint is intact");
    let saved_tick = saved.last_closed.unwrap();
    assert!(saved_tick <= last.seq);

    // restart: it resumes from the checkpoint
    let (daemon, err) = start_daemon(&config, &endpoint, &ckpt_s);
    children.0.push(("daemon".into(), daemon));
    let line = wait_for_line(&err, "restored checkpoint", 20);
    assert!(line.contains(&format!("tick=Some({saved_tick})")), "{line}");
    let after = first_after(&sub, last.seq).await;
    let gap = killed_at.elapsed();
    let (before_m, after_m) = (error_m(&last, truth), error_m(&after, truth));
    let sd_m = (last.cov_m2[0][0] + last.cov_m2[1][1]).sqrt();
    eprintln!(
        "SIGKILL after tick {} (error {before_m:.0} m, posterior sd {sd_m:.0} m, checkpoint of tick {saved_tick}); \
         restarted, first estimate tick {} after {:.2} s: error {after_m:.0} m, samples_total {}",
        last.seq,
        after.seq,
        gap.as_secs_f64(),
        after.samples_total
    );
    assert!(after.samples_total > 4 * saved_tick, "the counters were restored");
    assert!(
        after_m <= before_m + 2.0 * sd_m + 100.0,
        "first estimate after the restart is worse: {after_m:.0} m vs {before_m:.0} m (sd {sd_m:.0} m)"
    );
    assert!(
        after_m < 5_000.0,
        "a fresh start from the prior would be tens of km off"
    );
    let h = health(&w).await;
    assert_eq!(h.checkpoint.restored_tick, Some(saved_tick));

    // SIGTERM writes a last checkpoint; corrupt it: refused, fresh start
    let mut daemon = children.remove("daemon");
    sigterm(&daemon);
    let status = wait_exit(&mut daemon, 10, "emloc-filterd after SIGTERM");
    assert!(status.success(), "{status}");
    // The stopped daemon published estimates after `after` until SIGTERM;
    // drain them (the process is gone, so nothing new comes from it) so that
    // the next estimate read is the fresh daemon's, not a queued old one.
    let mut last_old = after.seq;
    while let Ok(Some(r)) = tokio::time::timeout(Duration::from_millis(300), sub.recv()).await {
        let e: EstimateMsg = r.decode().unwrap();
        last_old = last_old.max(e.seq);
    }
    let mut bytes = std::fs::read(&ckpt).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&ckpt, &bytes).unwrap();
    let (daemon, err) = start_daemon(&config, &endpoint, &ckpt_s);
    children.0.push(("daemon".into(), daemon));
    let line = wait_for_line(&err, "checkpoint refused", 20);
    assert!(
        line.contains("starting fresh") && line.contains("corrupt: body checksum"),
        "{line}"
    );
    let fresh = first_after(&sub, last_old).await;
    eprintln!("corrupt checkpoint: {line}");
    assert!(
        fresh.samples_total <= 8,
        "a fresh start: {} samples",
        fresh.samples_total
    );
    let h = health(&w).await;
    assert!(h.checkpoint.refused.unwrap().starts_with("corrupt"));
    assert_eq!(h.checkpoint.restored_tick, None);

    shut_down(&mut children, &token, w, &dir).await;
}
