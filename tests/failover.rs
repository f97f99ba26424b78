//! Issue 13, failover, with the real binaries as processes on loopback: a
//! primary `emloc-filterd` and a `--standby` one (its own listen port,
//! connected to the primary), four `emloc-rx` connected to both, an
//! in-process watcher connected to both. The primary is SIGKILLed mid-run;
//! the standby takes over (its token replaces the primary's), from the
//! shared checkpoint or, without one, from the prior, and its health says
//! so. With two standbys exactly one (the smaller id) takes over, and the
//! old primary restarted stands by instead of serving.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::{free_endpoint, lines, next_estimate, spawn, within, Children};
use emloc::model::scenario::Scenario;
use emloc::service::daemon::checkpoint;
use emloc::service::daemon::Snapshot;
use emloc::service::keys::{FailoverRole, Topics};
use emloc::service::transport::{self, Mode, Session, Subscriber, ZenohOptions};
use emloc::service::wire::{EstimateMsg, HealthMsg};
use tokio_util::sync::CancellationToken;

const ALL: [&str; 4] = ["drone1", "drone2", "drone3", "drone4"];

/// The first line containing `what` within `secs` (the lines before it
/// are echoed, prefixed with `who`).
fn wait_for_line(rx: &mpsc::Receiver<String>, who: &str, what: &str, secs: u64) -> String {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let line = rx
            .recv_timeout(left)
            .unwrap_or_else(|_| panic!("{who}: no line with {what:?} within {secs} s"));
        eprintln!("  {who}: {line}");
        if line.contains(what) {
            return line;
        }
    }
}

/// Every line received so far (echoed), without waiting.
fn drain(rx: &mpsc::Receiver<String>, who: &str) -> Vec<String> {
    let lines: Vec<String> = rx.try_iter().collect();
    for l in &lines {
        eprintln!("  {who}: {l}");
    }
    lines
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

/// The static method on the paper's geometry, 20 ticks per second, a
/// checkpoint every 0.3 s, written where the binaries read it.
fn scenario(dir: &Path) -> (Scenario, String) {
    let text = emloc::model::scenario::PAPER_TOML.replace("method = \"paper\"", "");
    let mut s = Scenario::from_toml_str(&text, "static paper").unwrap();
    s.daemon.checkpoint_every_s = 0.3;
    s.daemon.tick_timeout_s = 0.3;
    s.daemon.stale_after_s = 0.5;
    let path = dir.join("scenario.toml");
    std::fs::write(&path, s.to_toml_string()).unwrap();
    (s, path.display().to_string())
}

/// `emloc-filterd` with `args` after the scenario, its stderr on a channel.
fn daemon(config: &str, args: &[&str]) -> (Child, mpsc::Receiver<String>) {
    let mut all = vec!["--config", config];
    all.extend_from_slice(args);
    let mut d = spawn(
        env!("CARGO_BIN_EXE_emloc-filterd"),
        &all,
        "info,zenoh=warn",
        Stdio::null(),
        Stdio::piped(),
    );
    let err = lines(d.stderr.take().unwrap());
    (d, err)
}

/// A receiver connected to every daemon endpoint.
fn receiver(config: &str, id: &str, endpoints: &[&str]) -> Child {
    let mut args = vec![
        "--config",
        config,
        "--receiver",
        id,
        "--rate",
        "20",
        "--steps",
        "1000000",
        "--truth",
        "never",
    ];
    for e in endpoints {
        args.extend(["--connect", e]);
    }
    spawn(
        env!("CARGO_BIN_EXE_emloc-rx"),
        &args,
        "warn",
        Stdio::null(),
        Stdio::inherit(),
    )
}

fn watcher_options(endpoints: &[&str]) -> ZenohOptions {
    ZenohOptions {
        mode: Some(Mode::Peer),
        connect: endpoints.iter().map(|e| e.to_string()).collect(),
        listen: Vec::new(),
        config_file: None,
    }
}

async fn watcher(endpoints: &[&str], token: &CancellationToken) -> (Session, Subscriber) {
    common::estimate_watcher(&watcher_options(endpoints), "paper", token).await
}

/// Every health reply (one per serving daemon).
async fn healths(w: &Session) -> Vec<HealthMsg> {
    let key = Topics::new("paper").unwrap().health();
    let replies = within(10, "health query", transport::get(w, key, Duration::from_secs(2)))
        .await
        .unwrap();
    replies.iter().map(|r| r.decode().unwrap()).collect()
}

/// The live daemon tokens of the scenario, as `role/id`.
async fn tokens(w: &Session) -> Vec<String> {
    let key = Topics::new("paper").unwrap().daemon_tokens();
    let keys = within(
        10,
        "liveliness get",
        transport::live_tokens(w, key, Duration::from_secs(1)),
    )
    .await
    .unwrap();
    keys.iter()
        .map(|k| k.trim_start_matches("emloc/v1/paper/daemon/").to_string())
        .collect()
}

/// Poll `tokens` until they are `want` (sorted), at most `secs`.
async fn until_tokens(w: &Session, want: &[&str], secs: u64) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let got = tokens(w).await;
        if got == want {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "tokens {got:?}, not {want:?} within {secs} s"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Read estimates until one of tick 40 or later has come and a checkpoint
/// of tick 30 or later is on disk; the last estimate read.
async fn converge(sub: &Subscriber, s: &Scenario, ckpt: &Path) -> EstimateMsg {
    let mut last = next_estimate(sub, 30).await;
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let on_disk = checkpoint::read::<Snapshot>(s, ckpt)
            .ok()
            .flatten()
            .and_then(|c| c.last_closed);
        if last.seq >= 40 && on_disk.is_some_and(|t| t >= 30) {
            return last;
        }
        assert!(Instant::now() < deadline, "no checkpoint of tick 30 within 30 s");
        last = next_estimate(sub, 10).await;
    }
}

/// SIGKILL `name`, drain the estimates already on their way; the last
/// one seen, and when the kill was sent.
async fn kill(children: &mut Children, name: &str, sub: &Subscriber, mut last: EstimateMsg) -> (EstimateMsg, Instant) {
    let mut d = children.remove(name);
    let at = Instant::now();
    d.kill().unwrap();
    d.wait().unwrap();
    while let Ok(Some(r)) = tokio::time::timeout(Duration::from_millis(200), sub.recv()).await {
        let e: EstimateMsg = r.decode().unwrap();
        last = if e.seq > last.seq { e } else { last };
    }
    (last, at)
}

/// The first estimate beyond tick `after`, and how long after `since`.
async fn first_after(sub: &Subscriber, after: u64, since: Instant) -> (EstimateMsg, Duration) {
    loop {
        let e = next_estimate(sub, 20).await;
        if e.seq > after {
            return (e, since.elapsed());
        }
    }
}

/// The primary (id `p1`) on its port with `--checkpoint ckpt`, the
/// standbys (`ids`) each on its own port, connected to the primary and to
/// the standbys before them, with `--checkpoint` from `standby_ckpt`.
struct Deployment {
    endpoints: Vec<String>,
    children: Children,
    logs: Vec<(String, mpsc::Receiver<String>)>,
}

impl Deployment {
    fn start(config: &str, ckpt: &str, standbys: &[(&str, Option<&str>)]) -> Self {
        let endpoints: Vec<String> = (0..=standbys.len()).map(|_| free_endpoint()).collect();
        let mut children = Children::default();
        let mut logs = Vec::new();
        let (p, err) = daemon(
            config,
            &["--listen", &endpoints[0], "--checkpoint", ckpt, "--daemon-id", "p1"],
        );
        children.0.push(("p1".into(), p));
        wait_for_line(&err, "p1", "no other primary: serving", 20);
        logs.push(("p1".to_string(), err));
        for (i, (id, ckpt)) in standbys.iter().enumerate() {
            let mut args = vec![
                "--standby",
                "--takeover-after-s",
                "1",
                "--daemon-id",
                id,
                "--listen",
                &endpoints[i + 1],
            ];
            for e in &endpoints[..=i] {
                args.extend(["--connect", e]);
            }
            if let Some(c) = ckpt {
                args.extend(["--checkpoint", c]);
            }
            let (d, err) = daemon(config, &args);
            children.0.push((id.to_string(), d));
            wait_for_line(&err, id, "standby: watching", 20);
            logs.push((id.to_string(), err));
        }
        Self {
            endpoints,
            children,
            logs,
        }
    }

    fn endpoints(&self) -> Vec<&str> {
        self.endpoints.iter().map(String::as_str).collect()
    }

    fn log(&self, who: &str) -> &mpsc::Receiver<String> {
        &self.logs.iter().find(|(n, _)| n == who).expect("a daemon of that id").1
    }

    fn start_receivers(&mut self, config: &str) {
        let endpoints = self.endpoints();
        let rx: Vec<(String, Child)> = ALL
            .iter()
            .map(|id| (id.to_string(), receiver(config, id, &endpoints)))
            .collect();
        self.children.0.extend(rx);
    }

    /// SIGTERM daemon `id`: it must exit 0.
    fn stop(&mut self, id: &str) {
        let mut d = self.children.remove(id);
        sigterm(&d);
        let status = wait_exit(&mut d, 10, "emloc-filterd after SIGTERM");
        assert!(status.success(), "{id}: {status}");
    }
}

/// Before the kill: one primary answers health (the standbys neither
/// publish nor answer), and the tokens are the primary's and the standbys'.
async fn check_before(w: &Session, standbys: &[&str]) {
    let mut want = vec!["primary/p1".to_string()];
    want.extend(standbys.iter().map(|s| format!("standby/{s}")));
    let want: Vec<&str> = want.iter().map(String::as_str).collect();
    until_tokens(w, &want, 10).await;
    let h = healths(w).await;
    assert_eq!(h.len(), 1, "one daemon serves");
    let f = h[0].failover.as_ref().expect("failover in health");
    assert_eq!(
        (f.daemon_id.as_str(), f.role, f.takeovers),
        ("p1", FailoverRole::Primary, 0)
    );
    assert!(!f.started_as_standby);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_sigkilled_primary_is_replaced_by_its_standby_from_the_shared_checkpoint() {
    let dir = temp_dir("failover-shared");
    let (s, config) = scenario(&dir);
    let ckpt = dir.join("paper.ckpt");
    let ckpt_s = ckpt.display().to_string();
    let token = CancellationToken::new();
    let mut d = Deployment::start(&config, &ckpt_s, &[("s1", Some(&ckpt_s))]);
    let (w, sub) = watcher(&d.endpoints(), &token).await;
    d.start_receivers(&config);
    let last = converge(&sub, &s, &ckpt).await;
    check_before(&w, &["s1"]).await;
    assert!(
        !drain(d.log("s1"), "s1").iter().any(|l| l.contains("checkpoint")),
        "the standby reads no checkpoint before it takes over"
    );

    // zenoh drops the killed session's token when its links close: at once
    let tokens_watch = transport::watch_liveliness(&w, Topics::new("paper").unwrap().daemon_tokens())
        .await
        .unwrap();
    let gone = tokio::spawn(async move {
        while let Some(change) = tokens_watch.recv().await {
            if change.key.ends_with("/primary/p1") && !change.alive {
                return Some(Instant::now());
            }
        }
        None
    });
    let (last, killed_at) = kill(&mut d.children, "p1", &sub, last).await;
    let gone_at = within(10, "primary token removed", gone)
        .await
        .unwrap()
        .expect("session open");
    let token_gone = gone_at.saturating_duration_since(killed_at);
    let saved: Snapshot = checkpoint::read(&s, &ckpt).unwrap().expect("the checkpoint is intact");
    let saved_tick = saved.last_closed.unwrap();
    wait_for_line(d.log("s1"), "s1", "taking the scenario over", 10);
    let took_over = killed_at.elapsed();
    let line = wait_for_line(d.log("s1"), "s1", "restored checkpoint", 10);
    assert!(line.contains(&format!("tick=Some({saved_tick})")), "{line}");
    let (after, gap) = first_after(&sub, last.seq, killed_at).await;
    eprintln!(
        "SIGKILL after tick {} (checkpoint of tick {saved_tick}); primary token gone after {:.3} s (seen by \
         the watcher), standby took over after {:.2} s \
         (--takeover-after-s 1), first estimate tick {} after {:.2} s, samples_total {}",
        last.seq,
        token_gone.as_secs_f64(),
        took_over.as_secs_f64(),
        after.seq,
        gap.as_secs_f64(),
        after.samples_total
    );
    assert!(
        gap < Duration::from_secs(10),
        "estimates resumed {gap:?} after the kill"
    );
    assert!(after.samples_total > 4 * saved_tick, "the counters were restored");
    // the step numbers go on
    let next = next_estimate(&sub, 10).await;
    assert!(next.seq > after.seq, "{} then {}", after.seq, next.seq);

    until_tokens(&w, &["primary/s1"], 10).await;
    let h = healths(&w).await;
    assert_eq!(h.len(), 1, "one daemon serves");
    let f = h[0].failover.as_ref().expect("failover in health");
    assert_eq!(f.daemon_id, "s1");
    assert_eq!(f.role, FailoverRole::Primary);
    assert!(f.started_as_standby);
    assert_eq!(f.takeovers, 1);
    assert!(f.taken_over_at_unix_s.is_some());
    assert_eq!(f.from_checkpoint_tick, Some(saved_tick));
    assert!(saved_tick > 0);
    assert_eq!(h[0].checkpoint.restored_tick, Some(saved_tick));

    d.stop("s1");
    token.cancel();
    within(10, "close", transport::close(w)).await;
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn without_shared_storage_the_standby_takes_over_from_the_prior() {
    let dir = temp_dir("failover-prior");
    let (s, config) = scenario(&dir);
    let ckpt = dir.join("primary.ckpt");
    let ckpt_s = ckpt.display().to_string();
    let own = dir.join("standby.ckpt").display().to_string();
    let token = CancellationToken::new();
    let mut d = Deployment::start(&config, &ckpt_s, &[("s1", Some(&own))]);
    let (w, sub) = watcher(&d.endpoints(), &token).await;
    d.start_receivers(&config);
    let last = converge(&sub, &s, &ckpt).await;
    check_before(&w, &["s1"]).await;

    let (last, killed_at) = kill(&mut d.children, "p1", &sub, last).await;
    wait_for_line(d.log("s1"), "s1", "no checkpoint yet; starting fresh", 10);
    let (after, gap) = first_after(&sub, last.seq, killed_at).await;
    eprintln!(
        "SIGKILL after tick {}; the standby started from the prior, first estimate tick {} after {:.2} s, \
         samples_total {}",
        last.seq,
        after.seq,
        gap.as_secs_f64(),
        after.samples_total
    );
    assert!(
        gap < Duration::from_secs(10),
        "estimates resumed {gap:?} after the kill"
    );
    assert!(
        after.samples_total <= 8,
        "a fresh start: {} samples",
        after.samples_total
    );
    let h = healths(&w).await;
    assert_eq!(h.len(), 1);
    let f = h[0].failover.as_ref().expect("failover in health");
    assert_eq!((f.daemon_id.as_str(), f.takeovers), ("s1", 1));
    assert_eq!(f.from_checkpoint_tick, None);

    d.stop("s1");
    token.cancel();
    within(10, "close", transport::close(w)).await;
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn of_two_standbys_exactly_one_takes_over_and_the_old_primary_comes_back_as_a_standby() {
    let dir = temp_dir("failover-two");
    let (s, config) = scenario(&dir);
    let ckpt = dir.join("paper.ckpt");
    let ckpt_s = ckpt.display().to_string();
    let token = CancellationToken::new();
    let mut d = Deployment::start(&config, &ckpt_s, &[("s1", Some(&ckpt_s)), ("s2", Some(&ckpt_s))]);
    let (w, sub) = watcher(&d.endpoints(), &token).await;
    d.start_receivers(&config);
    let last = converge(&sub, &s, &ckpt).await;
    check_before(&w, &["s1", "s2"]).await;

    let (last, killed_at) = kill(&mut d.children, "p1", &sub, last).await;
    wait_for_line(d.log("s1"), "s1", "taking the scenario over", 10);
    let (after, gap) = first_after(&sub, last.seq, killed_at).await;
    eprintln!(
        "SIGKILL after tick {}; s1 took over, first estimate tick {} after {:.2} s",
        last.seq,
        after.seq,
        gap.as_secs_f64()
    );
    assert!(gap < Duration::from_secs(10));
    until_tokens(&w, &["primary/s1", "standby/s2"], 10).await;
    // s2 had a second of grace too: it saw s1's token and stayed back
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_eq!(tokens(&w).await, ["primary/s1", "standby/s2"]);
    assert!(
        !drain(d.log("s2"), "s2")
            .iter()
            .any(|l| l.contains("taking the scenario over")),
        "s2 took over too"
    );
    let h = healths(&w).await;
    assert_eq!(h.len(), 1, "one daemon serves");
    assert_eq!(h[0].failover.as_ref().unwrap().daemon_id, "s1");

    // the old primary is restarted as it was (connected to the new one):
    // it finds s1 serving and stands by
    let (p, err) = daemon(
        &config,
        &[
            "--listen",
            &d.endpoints[0],
            "--connect",
            &d.endpoints[1],
            "--checkpoint",
            &ckpt_s,
            "--daemon-id",
            "p1",
        ],
    );
    d.children.0.push(("p1".into(), p));
    wait_for_line(
        &err,
        "p1",
        "another daemon is primary for the scenario: standing by",
        10,
    );
    until_tokens(&w, &["primary/s1", "standby/p1", "standby/s2"], 10).await;
    let before = next_estimate(&sub, 10).await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let h = healths(&w).await;
    assert_eq!(h.len(), 1, "still one daemon serves");
    assert_eq!(h[0].failover.as_ref().unwrap().daemon_id, "s1");
    let later = next_estimate(&sub, 10).await;
    assert!(later.seq > before.seq);
    assert!(!drain(&err, "p1").iter().any(|l| l.contains("restored checkpoint")));

    for id in ["p1", "s2", "s1"] {
        d.stop(id);
    }
    token.cancel();
    within(10, "close", transport::close(w)).await;
    let _ = std::fs::remove_dir_all(&dir);
}
