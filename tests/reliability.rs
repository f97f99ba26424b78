//! Issue 5 in-process, over real zenoh sessions on loopback (distinct
//! ports, a timeout around every await): every kind of bad input is
//! rejected and counted while the estimates stay the twin's; the health
//! topic is published and answers queries; a checkpoint is restored exactly,
//! and a corrupt or foreign one is refused with its reason and a fresh start.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{within, Loopback};
use emloc::eval::twin;
use emloc::model::scenario::Scenario;
use emloc::model::simulate::SimulatedReceiver;
use emloc::service::daemon::checkpoint;
use emloc::service::daemon::health::ReceiverState;
use emloc::service::daemon::{DaemonConfig, DaemonReport, Snapshot};
use emloc::service::keys::Topics;
use emloc::service::receiver::{self, ReceiverConfig, TruthPolicy};
use emloc::service::transport::{self, Publisher, Role, Session, ZenohOptions};
use emloc::service::wire::{
    self, EstimateMsg, EstimateStatus, Format, HealthMsg, HealthStatus, SampleMsg, BINCODE_ENCODING, JSON_ENCODING,
};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

const SEED: u64 = 1;

/// The paper scenario, `steps` long, with a fast health period.
fn scenario(steps: u32) -> Scenario {
    let mut s = Scenario::paper();
    s.steps = steps;
    s.daemon.health_every_s = 0.2;
    s
}

async fn session(opts: &ZenohOptions, role: Role) -> Session {
    within(10, "open a session", transport::open(opts, role))
        .await
        .expect("zenoh session")
}

/// The daemon as a task on its own session and loopback port.
async fn start_daemon(s: &Scenario, checkpoint: Option<PathBuf>) -> Loopback {
    let mut cfg = DaemonConfig::new(s.clone());
    cfg.seed = SEED;
    cfg.checkpoint = checkpoint;
    Loopback::start(cfg).await
}

/// One receiver task per receiver of `s`, steps `first..=last` at `rate_hz`.
async fn start_receivers(
    s: &Scenario,
    opts: &ZenohOptions,
    first: u32,
    last: u32,
    rate_hz: f64,
    token: &CancellationToken,
) -> Vec<JoinHandle<Result<receiver::ReceiverReport, receiver::ReceiverError>>> {
    let mut out = Vec::new();
    for r in &s.receivers {
        let mut cfg = ReceiverConfig::new(s.clone(), &r.id);
        cfg.seed = SEED;
        cfg.rate_hz = Some(rate_hz);
        cfg.first_step = Some(first);
        cfg.steps = Some(last - first + 1);
        cfg.truth = TruthPolicy::Never;
        cfg.wait_for_subscriber = Duration::from_secs(10);
        let session = session(opts, Role::Connector).await;
        out.push(tokio::spawn(receiver::run(session, cfg, token.clone())));
    }
    out
}

/// A connected watcher session and its estimate subscriber.
async fn watcher(s: &Scenario, opts: &ZenohOptions, token: &CancellationToken) -> (Session, transport::Subscriber) {
    common::estimate_watcher(opts, &s.name, token).await
}

async fn next_estimate(sub: &transport::Subscriber) -> EstimateMsg {
    common::next_estimate(sub, 20).await
}

/// The offline twin's estimates of the scenario for the run seed.
fn twin_estimates(s: &Scenario) -> Vec<emloc::filter::Estimate> {
    twin::run_once(s, SEED).estimates
}

/// A publisher on `key` that has found the daemon's subscriber.
async fn publisher(session: &Session, key: String, token: &CancellationToken) -> Publisher {
    let p = within(
        10,
        "declare publisher",
        transport::publisher(session, key, Format::Bincode),
    )
    .await
    .expect("publisher");
    let matched = within(
        15,
        "publisher matches",
        p.wait_for_subscribers(Duration::from_secs(10), token),
    )
    .await
    .expect("matching status");
    assert!(matched, "no subscriber for {}", p.key());
    p
}

/// Every kind of bad input, and the reason each must be counted under.
fn bad_inputs(s: &Scenario) -> Vec<(&'static str, &'static str, Vec<u8>, &'static str)> {
    // drone1's own stream: step 1 is exactly what drone1 sends
    let step1 = SampleMsg::from_observation(&s.name, &SimulatedReceiver::new(s, 0, SEED).sample(1));
    let step0 = SampleMsg::from_observation(&s.name, &SimulatedReceiver::new(s, 0, SEED).sample(0));
    let enc = |m: &SampleMsg| wire::encode(m, Format::Bincode).unwrap();
    let edit = |f: &dyn Fn(&mut SampleMsg)| {
        let mut m = step1.clone();
        f(&mut m);
        enc(&m)
    };
    let good = enc(&step1);
    // a version after this build's
    let mut future = good.clone();
    future[0] = u8::try_from(emloc::service::wire::SAMPLE_VERSION + 1).unwrap();
    // a NaN and an infinity that no encoder would write, patched into the
    // bytes: value.re is the 16 bytes of `value` before the two absent
    // options (one byte each) that end a version-2 sample
    assert!(step1.noise_sigma.is_none() && step1.position_sigma_m.is_none());
    let mut nan = good.clone();
    let at = nan.len() - 2 - 16;
    nan[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    let mut inf = good.clone();
    inf[45..53].copy_from_slice(&f64::INFINITY.to_le_bytes());
    let json = serde_json::to_vec(&step1).unwrap();
    vec![
        ("drone1", BINCODE_ENCODING, b"\x01\x00not a sample".to_vec(), "decode"),
        (
            "drone1",
            JSON_ENCODING,
            b"{\"version\":1,\"scenario\":".to_vec(),
            "decode",
        ),
        ("drone1", "text/plain", good.clone(), "encoding"),
        ("drone1", BINCODE_ENCODING, future, "version"),
        (
            "drone1",
            BINCODE_ENCODING,
            edit(&|m| m.scenario = "other".into()),
            "wrong_scenario",
        ),
        ("drone2", JSON_ENCODING, json, "key_mismatch"),
        (
            "intruder",
            BINCODE_ENCODING,
            edit(&|m| m.receiver = "intruder".into()),
            "unknown_receiver",
        ),
        ("drone1", BINCODE_ENCODING, nan, "non_finite"),
        ("drone1", BINCODE_ENCODING, inf, "non_finite"),
        ("drone1", BINCODE_ENCODING, edit(&|m| m.value.re = 1e20), "out_of_range"),
        (
            "drone1",
            BINCODE_ENCODING,
            edit(&|m| m.position_m[0] = -1e10),
            "out_of_range",
        ),
        (
            "drone1",
            BINCODE_ENCODING,
            edit(&|m| m.velocity_mps = [1e6, 0.0, 0.0]),
            "out_of_range",
        ),
        (
            "drone1",
            BINCODE_ENCODING,
            edit(&|m| m.center_frequency_hz = -1.0),
            "out_of_range",
        ),
        (
            "drone1",
            BINCODE_ENCODING,
            edit(&|m| m.lna_gain_db = 1000.0),
            "out_of_range",
        ),
        ("drone1", BINCODE_ENCODING, edit(&|m| m.t_s += 0.25), "time_mismatch"),
        (
            "drone1",
            BINCODE_ENCODING,
            edit(&|m| {
                m.seq = 10_000_000;
                m.t_s = 10_000_000.0;
            }),
            "future",
        ),
        // step 1 again (the same bytes drone1 sent): one of the two is a duplicate
        ("drone1", BINCODE_ENCODING, good, "duplicate"),
        // step 0, which nobody sent, 10+ s behind the random-walk filter
        ("drone1", BINCODE_ENCODING, enc(&step0), "too_late"),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn every_kind_of_bad_input_is_counted_and_the_estimates_stay_the_twins() {
    let s = scenario(60);
    let lb = start_daemon(&s, None).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let (w, sub) = watcher(&s, &opts, &token).await;
    let topics = Topics::new(&s.name).unwrap();
    let health_sub = within(10, "subscribe health", transport::subscribe(&w, topics.health()))
        .await
        .unwrap();
    let attacker = session(&opts, Role::Connector).await;
    let mut pubs = std::collections::HashMap::new();
    for id in ["drone1", "drone2", "intruder"] {
        pubs.insert(id, publisher(&attacker, topics.sample(id).unwrap(), &token).await);
    }
    let receivers = start_receivers(&s, &opts, 1, s.steps, 50.0, &token).await;

    let inputs = bad_inputs(&s);
    let mut estimates = Vec::new();
    while estimates.len() < s.steps as usize {
        let e = next_estimate(&sub).await;
        if e.seq == 10 {
            // the daemon is running: everything at once
            for (id, encoding, bytes, _) in &inputs {
                within(5, "bad put", pubs[id].put_raw(bytes.clone(), encoding))
                    .await
                    .unwrap();
            }
        }
        estimates.push(e);
    }
    // every estimate is the twin's: nothing bad reached the filter
    let offline = twin_estimates(&s);
    for (k, e) in estimates.iter().enumerate() {
        assert_eq!(e.seq, k as u64 + 1);
        assert_eq!(e.receivers.len(), 4, "tick {}", e.seq);
        assert_eq!(e.status, EstimateStatus::Ok, "tick {}", e.seq);
        assert!(e.mean_m.iter().chain(e.cov_m2.as_flattened()).all(|v| v.is_finite()));
        common::assert_twin(e, &offline[k]);
    }
    let last = estimates.last().unwrap();
    let truth = s.emitter.position_m;
    assert!((last.mean_m[0] - truth[0]).abs() < 3_000.0, "{:?}", last.mean_m);
    assert!((last.mean_m[1] - truth[1]).abs() < 10_000.0, "{:?}", last.mean_m);

    // the health topic: published periodically, and on demand
    let periodic: HealthMsg = within(5, "periodic health", health_sub.recv())
        .await
        .unwrap()
        .decode()
        .expect("health decodes");
    assert_eq!(periodic.scenario, "paper");
    let replies = within(
        10,
        "health query",
        transport::get(&w, topics.health(), Duration::from_secs(5)),
    )
    .await
    .unwrap();
    assert_eq!(replies.len(), 1, "one daemon answers");
    assert_eq!(replies[0].encoding, JSON_ENCODING);
    let h: HealthMsg = replies[0].decode().unwrap();
    let mut want = std::collections::BTreeMap::<String, u64>::new();
    for (_, _, _, reason) in &inputs {
        *want.entry((*reason).to_string()).or_default() += 1;
    }
    assert_eq!(h.counters.rejected, want, "every rejection is named and counted");
    assert_eq!(h.counters.used, 4 * u64::from(s.steps));
    assert_eq!(h.counters.late_dropped, 1);
    assert_eq!(h.counters.received, 4 * u64::from(s.steps) + inputs.len() as u64);
    assert_eq!(h.status, HealthStatus::Ok);
    assert_eq!(h.last_tick, Some(u64::from(s.steps)));
    assert!(h.uptime_s > 0.0 && h.ess.is_some());
    assert_eq!(h.estimates, u64::from(s.steps));
    assert!(h
        .receivers
        .iter()
        .all(|r| r.state == ReceiverState::Active && r.expected));
    assert_eq!(h.receivers.len(), 4, "the intruder is not tracked");

    for task in receivers {
        within(10, "receiver ends", task).await.unwrap().unwrap();
    }
    assert!(lb.is_running(), "the daemon keeps running");
    token.cancel();
    let report = lb.stop(10).await;
    assert_eq!(report.counters.rejected_total(), inputs.len() as u64);
    assert_eq!(report.counters.recoveries, 0);
    within(10, "close", transport::close(w)).await;
    within(10, "close", transport::close(attacker)).await;
}

/// One daemon run: receivers publish `first..=last`; returns the estimates
/// and the daemon's report.
async fn run_with_checkpoint(s: &Scenario, path: &Path, first: u32, last: u32) -> (Vec<EstimateMsg>, DaemonReport) {
    let lb = start_daemon(s, Some(path.to_path_buf())).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let (w, sub) = watcher(s, &opts, &token).await;
    let receivers = start_receivers(s, &opts, first, last, 100.0, &token).await;
    let mut estimates = Vec::new();
    while estimates.len() < (last - first + 1) as usize {
        estimates.push(next_estimate(&sub).await);
    }
    for task in receivers {
        within(10, "receiver ends", task).await.unwrap().unwrap();
    }
    token.cancel();
    let report = lb.stop(10).await;
    within(10, "close", transport::close(w)).await;
    (estimates, report)
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("emloc-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_checkpoint_resumes_exactly_and_a_corrupt_or_foreign_one_is_refused() {
    let s = scenario(40);
    let offline = twin_estimates(&s);
    let dir = temp_dir("ckpt-inproc");
    let path = dir.join("paper.ckpt");

    // a first run writes its checkpoint on shutdown
    let (first, report) = run_with_checkpoint(&s, &path, 1, 20).await;
    assert_eq!(first.len(), 20);
    assert!(report.checkpoint.writes >= 1, "{:?}", report.checkpoint);
    assert_eq!(report.checkpoint.last_tick, Some(20));
    assert_eq!(report.checkpoint.refused, None);
    let snap: Snapshot = checkpoint::read(&s, &path).unwrap().expect("a checkpoint");
    assert_eq!(snap.last_closed, Some(20));

    // the next run resumes from it: the same estimates as one run of 40
    let (second, report) = run_with_checkpoint(&s, &path, 21, 30).await;
    assert_eq!(report.checkpoint.restored_tick, Some(20));
    assert_eq!(second[0].seq, 21);
    assert_eq!(second[0].samples_total, 84, "the counters carry on");
    for e in &second {
        common::assert_twin(e, &offline[e.seq as usize - 1]);
    }

    // a corrupt checkpoint: refused with the reason, kept aside, fresh start
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x5a;
    std::fs::write(&path, &bytes).unwrap();
    let (third, report) = run_with_checkpoint(&s, &path, 1, 5).await;
    let refused = report.checkpoint.refused.clone().expect("refused");
    assert!(refused.starts_with("corrupt: body checksum"), "{refused}");
    assert!(!refused.contains('\n'));
    assert_eq!(report.checkpoint.restored_tick, None);
    assert!(
        dir.join("paper.ckpt.refused").exists(),
        "the refused file is kept aside as PATH.refused"
    );
    assert_eq!(third[0].samples_total, 4, "a fresh start");
    for e in &third {
        common::assert_twin(e, &offline[e.seq as usize - 1]);
    }

    // a checkpoint of another scenario: refused, named
    let mut other = s.clone();
    other.name = "other".into();
    let foreign = emloc::service::daemon::Assimilator::new(&other, SEED).snapshot();
    checkpoint::write_atomic(&path, &checkpoint::encode(&other, &foreign).unwrap()).unwrap();
    let (_, report) = run_with_checkpoint(&s, &path, 1, 2).await;
    let refused = report.checkpoint.refused.expect("refused");
    assert_eq!(refused, "checkpoint of scenario \"other\", not \"paper\"");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The next estimate whose tick is at least `seq` (puts made to fail leave
/// holes in the stream).
async fn estimate_from(sub: &transport::Subscriber, seq: u64) -> EstimateMsg {
    loop {
        let e = next_estimate(sub).await;
        if e.seq >= seq {
            return e;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_unexplainable_sample_from_an_excluded_receiver_and_failing_puts_do_not_stop_the_daemon() {
    let mut s = scenario(40);
    // let a value through that no particle can explain: its likelihood
    // underflows to 0 (score -inf) for every particle
    s.daemon.max_abs_value = 1e300;
    let mut cfg = DaemonConfig::new(s.clone());
    cfg.seed = SEED;
    let fail_puts = cfg.fail_puts.clone();
    let lb = Loopback::start(cfg).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let (w, sub) = watcher(&s, &opts, &token).await;
    let topics = Topics::new(&s.name).unwrap();
    let health_sub = within(10, "subscribe health", transport::subscribe(&w, topics.health()))
        .await
        .unwrap();
    let sender = session(&opts, Role::Connector).await;
    let mut pubs = Vec::new();
    let mut rxs = Vec::new();
    for (i, r) in s.receivers.iter().enumerate() {
        pubs.push(publisher(&sender, topics.sample(&r.id).unwrap(), &token).await);
        rxs.push(SimulatedReceiver::new(&s, i, SEED));
    }
    let mut last = 0;
    for k in 1..=s.steps {
        for (i, rx) in rxs.iter_mut().enumerate() {
            let mut m = SampleMsg::from_observation(&s.name, &rx.sample(k));
            if i == 0 && k >= 5 {
                // drone1's gain is wrong by a factor of 100: persistently
                // bad residuals, so it is left out
                m.value.re *= 100.0;
                m.value.im *= 100.0;
            }
            if i == 0 && k == 20 {
                m.value.re = 1e300;
            }
            within(5, "put", pubs[i].put(&m)).await.unwrap();
        }
        if k == 25 {
            fail_puts.store(3, std::sync::atomic::Ordering::SeqCst);
        }
        // one tick at a time: wait for its estimate (or a later one)
        if !(25..=28).contains(&k) {
            last = estimate_from(&sub, u64::from(k)).await.seq;
        }
    }
    assert_eq!(last, u64::from(s.steps), "estimates go on after the failed puts");
    let h: HealthMsg = within(
        10,
        "health query",
        transport::get(&w, topics.health(), Duration::from_secs(5)),
    )
    .await
    .unwrap()[0]
        .decode()
        .expect("health decodes: every number finite");
    let d1 = h.receivers.iter().find(|r| r.id == "drone1").unwrap();
    assert_eq!(d1.state, ReceiverState::Excluded, "{d1:?}");
    assert!(d1.last_deficit_nats.is_some_and(f64::is_finite), "{d1:?}");
    assert!(h.counters.rejected["excluded"] >= 1);
    assert_eq!(h.overload.publish_failures, 3);
    // the periodic health keeps coming, and decodes
    for _ in 0..2 {
        let r = within(5, "periodic health", health_sub.recv()).await.unwrap();
        let p: HealthMsg = r.decode().expect("periodic health decodes");
        assert!(p
            .receivers
            .iter()
            .all(|r| r.last_deficit_nats.is_none_or(f64::is_finite)));
    }
    assert!(lb.is_running(), "the daemon keeps running");
    token.cancel();
    let report = lb.stop(10).await;
    assert_eq!(report.overload.publish_failures, 3);
    // every tick got its estimate; at most the three failed puts are missing
    assert!(
        (u64::from(s.steps) - 3..=u64::from(s.steps)).contains(&report.estimates),
        "{}",
        report.estimates
    );
    within(10, "close", transport::close(w)).await;
    within(10, "close", transport::close(sender)).await;
}
