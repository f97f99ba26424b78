//! A client that joins mid-run gets the last estimate at once, with a
//! plain zenoh `get` on `emloc/v1/<scenario>/estimate` (or on every
//! scenario's, `emloc/v1/*/estimate`): the daemon answers with the last
//! estimate it published, the same message a subscriber got, in the
//! daemon's encoding. Before the first estimate there is no reply. The
//! reply comes from the daemon's cache at once, not with the next tick:
//! with a tick every 2 s, a joiner's `get` is answered in milliseconds.

mod common;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use common::{within, Loopback};
use emloc::model::scenario::Scenario;
use emloc::model::simulate::SimulatedReceiver;
use emloc::service::daemon::DaemonConfig;
use emloc::service::keys::{self, Topics};
use emloc::service::transport::{self, Role};
use emloc::service::wire::{EstimateMsg, Format, HealthMsg, SampleMsg};

const STEPS: u32 = 6;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_late_joiner_gets_the_last_estimate_with_a_plain_get() {
    let mut s = Scenario::paper();
    s.name = "late".into();
    let lb = Loopback::start(DaemonConfig::new(s.clone())).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let topics = Topics::new(&s.name).unwrap();

    // an early subscriber sees every estimate as published
    let early = within(10, "early session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let estimates = transport::subscribe(&early, topics.estimate()).await.unwrap();
    assert!(transport::wait_for_peer(&early, Duration::from_secs(10), &token).await);

    // before the first estimate: the query is answered by nobody
    let none = within(
        10,
        "get before",
        transport::get(&early, topics.estimate(), Duration::from_secs(2)),
    )
    .await
    .unwrap();
    assert!(none.is_empty(), "{} replies before any estimate", none.len());

    let sender = within(10, "sender session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let mut pubs = Vec::new();
    let mut rxs = Vec::new();
    for (i, r) in s.receivers.iter().enumerate() {
        let p = transport::publisher(&sender, topics.sample(&r.id).unwrap(), Format::Bincode)
            .await
            .unwrap();
        assert!(p.wait_for_subscribers(Duration::from_secs(10), &token).await.unwrap());
        pubs.push(p);
        rxs.push(SimulatedReceiver::new(&s, i, s.seed));
    }
    let mut last = None;
    for k in 1..=STEPS {
        for (p, rx) in pubs.iter().zip(rxs.iter_mut()) {
            p.put(&SampleMsg::from_observation(&s.name, &rx.sample(k)))
                .await
                .unwrap();
        }
        let r = within(10, "estimate", estimates.recv()).await.expect("an estimate");
        let e: EstimateMsg = r.decode().unwrap();
        assert_eq!(e.seq, u64::from(k));
        last = Some((e, r.payload.clone()));
    }
    let (last, payload) = last.unwrap();

    // the late joiner: a new session, no subscription, one get
    let late = within(10, "late session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    assert!(transport::wait_for_peer(&late, Duration::from_secs(10), &token).await);
    for key in [topics.estimate(), keys::all_estimates()] {
        let replies = within(10, "get", transport::get(&late, key.clone(), Duration::from_secs(5)))
            .await
            .unwrap();
        assert_eq!(replies.len(), 1, "{key}: one daemon, one reply");
        let r = &replies[0];
        assert_eq!(r.key, topics.estimate(), "{key}: the reply's key");
        assert_eq!(r.format().unwrap(), Format::Bincode);
        let got: EstimateMsg = r.decode().unwrap();
        assert_eq!(got, last, "{key}: the last estimate");
        assert_eq!(r.payload, payload, "{key}: the bytes the subscriber got");
    }

    token.cancel();
    let report = lb.stop(30).await;
    assert_eq!(report.estimates, u64::from(STEPS));
    for c in [late, sender, early] {
        within(10, "close", transport::close(c)).await;
    }
}

/// Seconds between ticks in the mid-run test: a reply faster than this
/// cannot have waited for the next tick.
const SLOW_TICK_S: f64 = 2.0;

/// Most a joiner may wait for the last estimate or the health, s.
const JOIN_BUDGET_S: f64 = 0.1;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_subscriber_joining_mid_run_gets_the_last_estimate_and_the_health_from_the_cache_within_100_ms() {
    let mut s = Scenario::paper();
    s.name = "late-slow".into();
    let lb = Loopback::start(DaemonConfig::new(s.clone())).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let topics = Topics::new(&s.name).unwrap();
    let early = within(10, "early session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let estimates = transport::subscribe(&early, topics.estimate()).await.unwrap();
    assert!(transport::wait_for_peer(&early, Duration::from_secs(10), &token).await);

    // the receivers: every tick's samples at once, a tick every 2 s (0.5 Hz)
    let sender = within(10, "sender session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let mut pubs = Vec::new();
    for (i, r) in s.receivers.iter().enumerate() {
        let p = transport::publisher(&sender, topics.sample(&r.id).unwrap(), Format::Bincode)
            .await
            .unwrap();
        assert!(p.wait_for_subscribers(Duration::from_secs(10), &token).await.unwrap());
        pubs.push((p, SimulatedReceiver::new(&s, i, s.seed)));
    }
    let ticking = {
        let (token, name) = (token.clone(), s.name.clone());
        tokio::spawn(async move {
            let mut every = tokio::time::interval(Duration::from_secs_f64(SLOW_TICK_S));
            for k in 1.. {
                tokio::select! {
                    _ = token.cancelled() => break,
                    _ = every.tick() => {}
                }
                for (p, rx) in pubs.iter_mut() {
                    p.put(&SampleMsg::from_observation(&name, &rx.sample(k))).await.unwrap();
                }
            }
        })
    };
    // what the early subscriber got, by tick
    let mut seen: BTreeMap<u64, Vec<u8>> = BTreeMap::new();
    while seen.len() < 2 {
        let r = within(10, "estimate", estimates.recv()).await.expect("an estimate");
        let e: EstimateMsg = r.decode().unwrap();
        seen.insert(e.seq, r.payload);
    }

    // the joiner: its session and subscription first (not timed), then
    // the gets, each timed to its last reply
    let late = within(10, "late session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let _sub = transport::subscribe(&late, topics.estimate()).await.unwrap();
    assert!(transport::wait_for_peer(&late, Duration::from_secs(10), &token).await);
    let mut estimate_ms = Vec::new();
    let mut health_ms = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        let replies = within(
            10,
            "get",
            transport::get(&late, topics.estimate(), Duration::from_secs(5)),
        )
        .await
        .unwrap();
        estimate_ms.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(replies.len(), 1);
        let got: EstimateMsg = replies[0].decode().unwrap();
        let payload = replies[0].payload.clone();
        let t = Instant::now();
        let replies = within(
            10,
            "get",
            transport::get(&late, topics.health(), Duration::from_secs(5)),
        )
        .await
        .unwrap();
        health_ms.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(replies.len(), 1);
        let h: HealthMsg = replies[0].decode().unwrap();
        assert!(
            h.last_tick >= Some(got.seq),
            "health of tick {:?}, estimate {}",
            h.last_tick,
            got.seq
        );
        // the estimate is one the early subscriber got (a tick may have
        // closed meanwhile: take what it got since)
        while let Ok(Some(r)) = tokio::time::timeout(Duration::from_millis(20), estimates.recv()).await {
            let e: EstimateMsg = r.decode().unwrap();
            seen.insert(e.seq, r.payload);
        }
        assert_eq!(
            seen.get(&got.seq),
            Some(&payload),
            "tick {}: the bytes published",
            got.seq
        );
    }
    let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    eprintln!(
        "a joiner's get, ms (tick every {SLOW_TICK_S} s): estimate {estimate_ms:.1?} best {:.1}; health {health_ms:.1?} best {:.1}",
        best(&estimate_ms),
        best(&health_ms)
    );
    // best of five: one attempt can lose its core for a while on a loaded
    // machine; the cache answers in well under the budget
    assert!(
        best(&estimate_ms) < JOIN_BUDGET_S * 1e3,
        "estimate get {estimate_ms:?} ms"
    );
    assert!(best(&health_ms) < JOIN_BUDGET_S * 1e3, "health get {health_ms:?} ms");

    token.cancel();
    within(10, "sender stops", ticking).await.unwrap();
    lb.stop(30).await;
    for c in [late, sender, early] {
        within(10, "close", transport::close(c)).await;
    }
}
