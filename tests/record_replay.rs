//! Record and replay (docs/RECORDING.md), in-process over zenoh on
//! loopback: a recording of a live run, replayed into a fresh daemon with
//! the same seed, gives the recorded estimate stream byte for byte; a
//! recording cut at any byte reads up to its last whole record, and a cut
//! one replays up to it; the twin's recordings replay to the daemon's
//! stream too; a recorder writes FILE.partial and renames it to FILE when
//! it ends (SIGINT, SIGTERM), so one that fails, stops before anything
//! came, or is killed leaves an existing FILE as it was; a recorder
//! killed with SIGKILL leaves a readable .partial file.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use common::{free_endpoint, within, Loopback as Daemon};
use emloc::model::scenario::Scenario;
use emloc::service::daemon::{DaemonConfig, DaemonReport};
use emloc::service::keys::{self, Topic, Topics};
use emloc::service::receiver::{self, ReceiverConfig};
use emloc::service::record::{self, RecordConfig, Recorder, ReplayConfig};
use emloc::service::recording::{self, Recording};
use emloc::service::transport::{self, Received, Role, Session, Subscriber, ZenohOptions};
use emloc::service::wire::{EstimateMsg, Format, SampleMsg};
use tokio_util::sync::CancellationToken;

fn scenario(steps: u32) -> Scenario {
    let text = emloc::model::scenario::PAPER_TOML.replace("steps = 100", &format!("steps = {steps}"));
    Scenario::from_toml_str(&text, "paper, shorter").unwrap()
}

async fn session(opts: &ZenohOptions, role: Role) -> Session {
    within(10, "session", transport::open(opts, role))
        .await
        .expect("session")
}

/// A daemon of `s` with `seed` on a new loopback endpoint.
async fn start_daemon(s: &Scenario, seed: u64, format: Format) -> Daemon {
    let mut cfg = DaemonConfig::new(s.clone());
    cfg.seed = seed;
    cfg.format = format;
    Daemon::start(cfg).await
}

/// A watcher of the daemon's estimates, connected.
async fn watcher(d: &Daemon, s: &Scenario) -> (Session, Subscriber) {
    common::estimate_watcher(&d.opts, &s.name, &d.token).await
}

/// Wait until `s` is connected to `n` peers (the daemon and the recorder:
/// a receiver that publishes before it knows the recorder sends its first
/// samples to the daemon only).
async fn wait_peers(s: &Session, want: &[zenoh::session::ZenohId]) {
    within(20, "peers connect", async {
        loop {
            let peers: Vec<_> = s.info().peers_zid().await.collect();
            if want.iter().all(|z| peers.contains(z)) {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
}

/// Receivers of `s` on sessions that see the `peers` first.
async fn start_receivers(
    s: &Scenario,
    seed: u64,
    rate_hz: f64,
    d: &Daemon,
    peers: &[zenoh::session::ZenohId],
) -> Vec<tokio::task::JoinHandle<Result<receiver::ReceiverReport, receiver::ReceiverError>>> {
    let mut sessions = Vec::new();
    for _ in &s.receivers {
        sessions.push(session(&d.opts, Role::Connector).await);
    }
    for x in &sessions {
        wait_peers(x, peers).await;
    }
    let mut tasks = Vec::new();
    for (r, session) in s.receivers.iter().zip(sessions) {
        let mut cfg = ReceiverConfig::new(s.clone(), &r.id);
        cfg.seed = seed;
        cfg.rate_hz = Some(rate_hz);
        cfg.wait_for_subscriber = Duration::from_secs(10);
        tasks.push(tokio::spawn(receiver::run(session, cfg, d.token.clone())));
    }
    tasks
}

async fn next_estimates(sub: &Subscriber, n: usize) -> Vec<Received> {
    let mut out = Vec::new();
    while out.len() < n {
        let r = within(30, "next estimate", sub.recv())
            .await
            .expect("watcher session closed");
        out.push(r);
    }
    out
}

/// A live run of `s` (daemon, four receivers at 200 Hz) recorded by an
/// in-process recorder to `path`.
async fn record_live_run(s: &Scenario, seed: u64, path: &Path) -> record::RecordReport {
    let d = start_daemon(s, seed, Format::Bincode).await;
    let rec_session = session(&d.opts, Role::Connector).await;
    let cfg = RecordConfig {
        out: path.to_path_buf(),
        scenario: Some(s.name.clone()),
        scenario_toml: Some(s.to_toml_string()),
        seed: Some(seed),
        clouds: false,
        estimates: Some(u64::from(s.steps)),
        duration: Some(Duration::from_secs(60)),
        wait_for_peer: Duration::from_secs(10),
        endpoints: "test".into(),
    };
    let token = CancellationToken::new();
    let recorder = within(20, "recorder starts", Recorder::start(&rec_session, cfg, &token))
        .await
        .expect("recorder");
    let t = token.clone();
    let recording = tokio::spawn(async move { recorder.run(&t).await });
    let receivers = start_receivers(s, seed, 200.0, &d, &[d.zid, rec_session.zid()]).await;
    for task in receivers {
        let report = within(30, "receiver ends", task).await.unwrap().unwrap();
        assert_eq!(report.published, s.steps);
    }
    let report = within(40, "recorder ends", recording)
        .await
        .unwrap()
        .expect("recording");
    within(10, "recorder session closes", transport::close(rec_session)).await;
    let daemon = d.stop(15).await;
    assert_eq!(daemon.counters.assimilated, 4 * u64::from(s.steps));
    report
}

/// Replay `rec` into a fresh daemon of `s` with `seed` and collect `n`
/// estimates; returns them and the daemon's report.
async fn replay_into_daemon(
    s: &Scenario,
    seed: u64,
    format: Format,
    rec: &Recording,
    n: usize,
) -> (Vec<Received>, DaemonReport) {
    let d = start_daemon(s, seed, format).await;
    let (w, sub) = watcher(&d, s).await;
    let player = session(&d.opts, Role::Connector).await;
    let cfg = ReplayConfig {
        settle: Duration::from_millis(200),
        ..ReplayConfig::default()
    };
    let report = within(60, "replay", record::replay(&player, rec, &cfg, &d.token))
        .await
        .expect("replay");
    assert_eq!(report.samples, rec.samples().count() as u64, "every sample published");
    assert!(!report.cancelled);
    let got = next_estimates(&sub, n).await;
    within(10, "player closes", transport::close(player)).await;
    within(10, "watcher closes", transport::close(w)).await;
    (got, d.stop(15).await)
}

fn estimate_payloads(rec: &Recording) -> Vec<Vec<u8>> {
    rec.estimates().map(|m| m.payload.clone()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_recorded_run_replays_to_the_same_estimate_stream_byte_for_byte() {
    let s = scenario(30);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let report = record_live_run(&s, 1, &path).await;
    assert_eq!(report.estimates, 30);
    assert_eq!(report.samples, 120);
    // health comes every second: a run this short may hold none
    assert_eq!(
        report.messages,
        report.samples + report.estimates + report.truth + report.health
    );

    let rec = recording::read(&path).expect("the recording reads");
    assert!(rec.truncated.is_none(), "{:?}", rec.truncated);
    assert_eq!(rec.info.get("log_time").map(String::as_str), Some("arrival_unix_ns"));
    assert_eq!(rec.scenario(&path).unwrap().as_ref(), Some(&s));
    assert_eq!(rec.samples().count(), 120);
    let recorded = estimate_payloads(&rec);
    assert_eq!(recorded.len(), 30);
    // log times are arrival times: non-decreasing, and now-ish
    let times: Vec<u64> = rec.messages.iter().map(|m| m.log_time_ns).collect();
    assert!(times.windows(2).all(|w| w[0] <= w[1]));
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    assert!(now - times[0] < 120_000_000_000, "log time is not arrival time");
    // every sample is stored exactly as published: it decodes, on its key
    for m in rec.samples() {
        let sample: SampleMsg = emloc::service::wire::decode(&m.payload, m.format().unwrap()).unwrap();
        assert_eq!(m.key, Topics::new(&s.name).unwrap().sample(&sample.receiver).unwrap());
    }

    let (replayed, daemon) = replay_into_daemon(&s, 1, Format::Bincode, &rec, 30).await;
    assert_eq!(daemon.counters.assimilated, 120, "no sample lost");
    assert_eq!(daemon.counters.rejected_total(), 0, "{:?}", daemon.counters);
    assert_eq!(daemon.overload.overflowed, 0);
    for (k, (got, want)) in replayed.iter().zip(&recorded).enumerate() {
        assert_eq!(&got.payload, want, "estimate {} differs", k + 1);
    }

    // another seed gives another stream: the comparison can fail
    let (other, _) = replay_into_daemon(&s, 2, Format::Bincode, &rec, 30).await;
    assert_ne!(other.last().unwrap().payload, *recorded.last().unwrap());
}

/// Reads of every prefix of `bytes`: each is a prefix of the whole
/// file's messages, says where its last whole record ends, and reading
/// just the whole records gives the same messages.
fn check_cuts(bytes: &[u8], full: &Recording) {
    let n = full.messages.len();
    let mut last_count = 0;
    let mut first_complete = None;
    // every byte in the first 4 KiB (header, metadata, scenario, channels),
    // then every 7th, and the end
    let cuts = (0..4096.min(bytes.len()))
        .chain((4096..bytes.len()).step_by(7))
        .chain([bytes.len()]);
    for cut in cuts {
        let r = match recording::read_from(&bytes[..cut], "cut") {
            Ok(r) => r,
            Err(e) => panic!("cut at {cut}: {e}"),
        };
        let m = r.messages.len();
        assert!(m >= last_count, "cut at {cut}: fewer messages than a shorter cut");
        last_count = m;
        assert_eq!(r.messages[..], full.messages[..m], "cut at {cut}: not a prefix");
        if cut == bytes.len() {
            assert!(r.truncated.is_none());
            assert_eq!(m, n);
            continue;
        }
        let t = r
            .truncated
            .as_ref()
            .unwrap_or_else(|| panic!("cut at {cut}: not reported as cut"));
        assert_eq!(t.file_bytes, cut as u64);
        assert!(t.whole_bytes <= cut as u64, "cut at {cut}: {t}");
        if cut >= 8 && cut % 97 == 0 {
            let again = recording::read_from(&bytes[..t.whole_bytes as usize], "whole").unwrap();
            assert_eq!(again.messages, r.messages, "cut at {cut}: whole records re-read");
        }
        if r.scenario_toml.is_some() {
            assert_eq!(r.scenario_toml, full.scenario_toml);
        }
        if m == n && first_complete.is_none() {
            first_complete = Some(cut);
        }
    }
    // every message is in the data section: a cut in the summary loses none
    let first_complete = first_complete.expect("some cut before the end has every message");
    assert!(first_complete < bytes.len() - 16, "{first_complete} of {}", bytes.len());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_recording_cut_anywhere_reads_and_replays_up_to_its_last_whole_record() {
    let s = scenario(24);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    record_live_run(&s, 3, &path).await;
    let bytes = std::fs::read(&path).unwrap();
    let full = recording::read(&path).unwrap();
    check_cuts(&bytes, &full);

    // cut at 60 %: the ticks whose four samples are all in it replay to
    // the recorded estimates exactly
    let cut = bytes.len() * 6 / 10;
    let cut_path = dir.path().join("cut.mcap");
    std::fs::write(&cut_path, &bytes[..cut]).unwrap();
    let rec = recording::read(&cut_path).unwrap();
    assert!(rec.truncated.is_some());
    let mut per_tick: BTreeMap<u64, usize> = BTreeMap::new();
    for m in rec.samples() {
        let sm: SampleMsg = emloc::service::wire::decode(&m.payload, m.format().unwrap()).unwrap();
        *per_tick.entry(sm.seq).or_default() += 1;
    }
    let complete = per_tick.iter().take_while(|(_, &c)| c == 4).count();
    assert!((5..24).contains(&complete), "{per_tick:?}");
    let recorded = estimate_payloads(&full);
    let (replayed, daemon) = replay_into_daemon(&s, 3, Format::Bincode, &rec, complete).await;
    assert_eq!(daemon.counters.received, rec.samples().count() as u64);
    for k in 0..complete {
        assert_eq!(replayed[k].payload, recorded[k], "estimate {}", k + 1);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_twins_recording_replays_to_the_daemons_stream() {
    let s = scenario(20);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("twin.mcap");
    let twin = recording::record_twin(&s, 5, Format::Json, &path).unwrap();
    assert_eq!(twin.estimates.len(), 20);
    let rec = recording::read(&path).unwrap();
    assert!(rec.truncated.is_none());
    assert_eq!(rec.info.get("log_time").map(String::as_str), Some("simulated_ns"));
    assert_eq!(rec.info.get("seed").map(String::as_str), Some("5"));
    // log time is the simulated time of each step
    for m in &rec.messages {
        if let Some(Topic::Estimate { .. }) = keys::parse(&m.key) {
            let e: EstimateMsg = serde_json::from_slice(&m.payload).unwrap();
            assert_eq!(m.log_time_ns, (e.t_s * 1e9).round() as u64);
        }
    }
    let recorded = estimate_payloads(&rec);
    let (replayed, daemon) = replay_into_daemon(&s, 5, Format::Json, &rec, 20).await;
    assert_eq!(daemon.counters.assimilated, 80);
    for (k, (got, want)) in replayed.iter().zip(&recorded).enumerate() {
        assert_eq!(
            String::from_utf8_lossy(&got.payload),
            String::from_utf8_lossy(want),
            "estimate {}",
            k + 1
        );
    }
}

/// `emloc record --scenario <s> --connect <d> --out <path>` as a child
/// process, and its zenoh id once the daemon sees it (the recorder is the
/// daemon's only other peer).
async fn spawn_recorder(d: &Daemon, s: &Scenario, path: &Path) -> (std::process::Child, zenoh::session::ZenohId) {
    let endpoint = d.opts.connect[0].clone();
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args(["record", "--scenario", &s.name, "--connect", &endpoint, "--out"])
        .arg(path)
        .env("RUST_LOG", "warn")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("emloc record starts");
    let probe = session(&d.opts, Role::Connector).await;
    let recorder_zid = within(20, "the recorder connects", async {
        loop {
            let peers: Vec<_> = probe.info().peers_zid().await.filter(|z| *z != d.zid).collect();
            if let Some(z) = peers.first() {
                break *z;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    within(10, "probe closes", transport::close(probe)).await;
    (child, recorder_zid)
}

/// A finished recording of another run, to stand in for a user's file.
fn an_existing_recording(path: &Path) -> Vec<u8> {
    recording::record_twin(&scenario(5), 9, Format::Json, path).expect("a twin recording");
    std::fs::read(path).unwrap()
}

fn signal(child: &std::process::Child, sig: i32) {
    let pid = i32::try_from(child.id()).unwrap();
    // SAFETY: kill(2) on a child this test started and has not reaped
    assert_eq!(unsafe { libc::kill(pid, sig) }, 0, "kill({pid}, {sig})");
}

/// Wait for a child, at most `secs`; its exit status and stderr.
fn finish_child(mut child: std::process::Child, secs: u64) -> (std::process::ExitStatus, String) {
    let deadline = std::time::Instant::now() + Duration::from_secs(secs);
    while child.try_wait().unwrap().is_none() {
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("the child still runs after {secs} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    (out.status, String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn a_recorder_that_finds_no_peer_leaves_an_existing_file_as_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("keep.mcap");
    let before = an_existing_recording(&path);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args(["record", "--wait-s", "1", "--connect", &free_endpoint(), "--out"])
        .arg(&path)
        .env("RUST_LOG", "warn")
        .stdin(std::process::Stdio::null())
        .output()
        .expect("emloc record runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("no zenoh peer"), "{stderr}");
    assert_eq!(std::fs::read(&path).unwrap(), before, "the existing recording changed");
    assert!(!recording::partial_path(&path).exists(), "a .partial file was left");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_interrupted_recorder_replaces_the_file_with_a_complete_recording() {
    let s = scenario(400);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let before = an_existing_recording(&path);
    let d = start_daemon(&s, 1, Format::Bincode).await;
    let (child, recorder_zid) = spawn_recorder(&d, &s, &path).await;
    let receivers = start_receivers(&s, 1, 100.0, &d, &[d.zid, recorder_zid]).await;
    tokio::time::sleep(Duration::from_millis(1000)).await;
    // while it records, the old file is still whole at its path
    assert_eq!(std::fs::read(&path).unwrap(), before);
    assert!(recording::partial_path(&path).exists());
    signal(&child, libc::SIGINT);
    let (status, stderr) = finish_child(child, 20);
    assert!(status.success(), "{status}: {stderr}");
    let rec = recording::read(&path).expect("the recording reads");
    assert!(rec.truncated.is_none(), "{:?}", rec.truncated);
    assert!(rec.samples().count() >= 100, "{} samples", rec.samples().count());
    assert_eq!(rec.info.get("source").map(String::as_str), Some("record"));
    assert!(!recording::partial_path(&path).exists());
    d.token.cancel();
    for task in receivers {
        let _ = within(20, "receiver ends", task).await;
    }
    d.stop(15).await;
}

#[test]
fn a_recorder_stopped_before_anything_came_leaves_an_existing_file_as_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("keep.mcap");
    let before = an_existing_recording(&path);
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args(["record", "--wait-s", "30", "--connect", &free_endpoint(), "--out"])
        .arg(&path)
        .env("RUST_LOG", "warn")
        .stdin(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("emloc record starts");
    // it is waiting for a peer once its .partial file exists
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while !recording::partial_path(&path).exists() {
        assert!(std::time::Instant::now() < deadline, "no .partial file");
        std::thread::sleep(Duration::from_millis(10));
    }
    signal(&child, libc::SIGTERM);
    let (status, stderr) = finish_child(child, 20);
    assert!(status.success(), "{status}: {stderr}");
    assert!(stderr.contains("left as it was"), "{stderr}");
    assert_eq!(std::fs::read(&path).unwrap(), before, "the existing recording changed");
    assert!(!recording::partial_path(&path).exists(), "a .partial file was left");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_killed_recorder_leaves_a_partial_file_that_reads_to_its_last_whole_record() {
    let s = scenario(400);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("killed.mcap");
    let before = an_existing_recording(&path);
    let d = start_daemon(&s, 1, Format::Bincode).await;
    let (mut child, recorder_zid) = spawn_recorder(&d, &s, &path).await;
    // every receiver sees the daemon and the recorder first
    let receivers = start_receivers(&s, 1, 100.0, &d, &[d.zid, recorder_zid]).await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    child.kill().expect("SIGKILL the recorder");
    child.wait().unwrap();
    assert_eq!(
        std::fs::read(&path).unwrap(),
        before,
        "a killed recorder touched the file"
    );
    let partial = recording::partial_path(&path);
    let size = std::fs::metadata(&partial).unwrap().len();
    let rec = recording::read(&partial).expect("a killed recording reads");
    let t = rec.truncated.as_ref().expect("no footer after SIGKILL");
    assert_eq!(t.file_bytes, size);
    // ~1.5 s at 400 samples/s were sent; at most the last FLUSH_EVERY
    // (100 ms) of them may be lost
    let samples = rec.samples().count();
    assert!(samples >= 200, "only {samples} samples in a killed recording ({t})");
    assert!(rec.estimates().count() >= 40, "{t}");
    // the next recorder to that path says what the .partial is
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args(["record", "--wait-s", "1", "--connect", &free_endpoint(), "--out"])
        .arg(&path)
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("killed while it did"), "{stderr}");
    assert_eq!(
        std::fs::metadata(&partial).unwrap().len(),
        size,
        "the .partial was touched"
    );
    d.token.cancel();
    for task in receivers {
        let _ = within(20, "receiver ends", task).await;
    }
    d.stop(15).await;
}
