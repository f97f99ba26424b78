//! A viewer that stops reading must hold back nobody. The daemon runs with
//! samples published at a steady 20 ticks per second; for the first 20 s a
//! healthy subscriber alone watches the estimates, then for 60 s a second
//! session subscribes to the estimates, the cloud and the health with a
//! queue of one sample and never reads (its link stalls as soon as the
//! socket buffers are full). The healthy subscriber's estimate rate and
//! latency (last sample of a tick put -> its estimate received) in the 60 s
//! stay within 10 % of the first 20 s (latency p50: 10 % or 1 ms, whichever
//! is larger, a scheduler tick; p95: 10 % or 3 ms, the noise of a tail
//! quantile on a shared 2-core machine, or the first 20 s's p99 - p95 when
//! that is wider), and every estimate it got is the
//! offline twin's for the same seed. Before the daemon published with
//! `Drop` (it blocked), the stalled link held every put up to zenoh's 5 s
//! block timeout and then was closed.

mod common;

use std::time::{Duration, Instant};

use common::{within, Loopback};
use emloc::eval::twin;
use emloc::model::scenario::Scenario;
use emloc::model::simulate::SimulatedReceiver;
use emloc::service::daemon::DaemonConfig;
use emloc::service::keys::Topics;
use emloc::service::transport::{self, Role};
use emloc::service::wire::{EstimateMsg, Format, SampleMsg};

const RATE_HZ: f64 = 20.0;
const ALONE_S: f64 = 20.0;
const STALLED_S: f64 = 60.0;

struct Figures {
    rate_hz: f64,
    p50_ms: f64,
    p95_ms: f64,
    p99_ms: f64,
    n: usize,
}

fn figures(latencies_ms: &mut [f64], seconds: f64) -> Figures {
    latencies_ms.sort_by(f64::total_cmp);
    let n = latencies_ms.len();
    Figures {
        rate_hz: n as f64 / seconds,
        p50_ms: latencies_ms[n / 2],
        p95_ms: latencies_ms[(n * 95 / 100).min(n - 1)],
        p99_ms: latencies_ms[(n * 99 / 100).min(n - 1)],
        n,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_viewer_holds_back_nobody() {
    let mut s = Scenario::paper();
    s.name = "stall".into();
    s.steps = ((ALONE_S + STALLED_S) * RATE_HZ) as u32 + 40;
    s.daemon.cloud_particles = s.filter.particles; // the whole cloud, 32 kB
    s.daemon.cloud_every_s = 0.0; // with every estimate: 640 kB/s
    s.daemon.health_every_s = 0.1;
    let lb = Loopback::start(DaemonConfig::new(s.clone())).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let topics = Topics::new(&s.name).unwrap();

    // the healthy subscriber: estimates with their arrival times
    let viewer = within(10, "viewer session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let estimates = transport::subscribe(&viewer, topics.estimate()).await.unwrap();
    assert!(transport::wait_for_peer(&viewer, Duration::from_secs(10), &token).await);
    let (arrived_tx, mut arrived_rx) = tokio::sync::mpsc::unbounded_channel::<(EstimateMsg, Instant)>();
    let watching = tokio::spawn(async move {
        while let Some(r) = estimates.recv().await {
            let at = Instant::now();
            let e: EstimateMsg = r.decode().expect("an estimate");
            if arrived_tx.send((e, at)).is_err() {
                break;
            }
        }
    });

    // the receivers, from one session: tick k at t0 + k / rate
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
    let t0 = Instant::now();
    let stall_at = t0 + Duration::from_secs_f64(ALONE_S);
    let end_at = stall_at + Duration::from_secs_f64(STALLED_S);
    let mut put_at = vec![None; s.steps as usize + 1];
    let mut stalled = None;
    let mut k = 0u32;
    while Instant::now() < end_at {
        k += 1;
        tokio::time::sleep_until(tokio::time::Instant::from_std(
            t0 + Duration::from_secs_f64(k as f64 / RATE_HZ),
        ))
        .await;
        for (p, rx) in pubs.iter().zip(rxs.iter_mut()) {
            p.put(&SampleMsg::from_observation(&s.name, &rx.sample(k)))
                .await
                .unwrap();
        }
        put_at[k as usize] = Some(Instant::now());
        if stalled.is_none() && Instant::now() >= stall_at {
            // the stalled viewer: subscribed to everything the daemon
            // publishes, queues of one, never read
            let session = transport::open(&opts, Role::Connector).await.unwrap();
            let mut subs = Vec::new();
            for key in [topics.estimate(), topics.cloud(), topics.health()] {
                subs.push(transport::subscribe_with_queue(&session, key, 1).await.unwrap());
            }
            stalled = Some((session, subs, k));
        }
    }
    let last = k;
    // the last estimates come in, then the viewer stops
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (stalled_session, stalled_subs, stall_tick) = stalled.expect("the stall started");
    let mut alone = Vec::new();
    let mut during = Vec::new();
    let mut seen = 0;
    let mut received = Vec::new();
    while let Ok((e, at)) = arrived_rx.try_recv() {
        seen += 1;
        let seq = e.seq;
        received.push(e);
        let Some(put) = put_at.get(seq as usize).copied().flatten() else {
            continue;
        };
        let ms = at.saturating_duration_since(put).as_secs_f64() * 1e3;
        // leave out the first second of each phase (connection set-up)
        let from_start = put.saturating_duration_since(t0).as_secs_f64();
        if from_start > 1.0 && seq < u64::from(stall_tick) {
            alone.push(ms);
        } else if seq > u64::from(stall_tick) + RATE_HZ as u64 && seq <= u64::from(last) {
            during.push(ms);
        }
    }
    token.cancel();
    let report = lb.stop(30).await;
    // what the stalled viewer's queues hold once the daemon is gone: the
    // stall was real
    let mut stalled_got = 0;
    for sub in &stalled_subs {
        while let Ok(Some(_)) = tokio::time::timeout(Duration::from_millis(200), sub.recv()).await {
            stalled_got += 1;
        }
    }
    watching.abort();
    let a = figures(&mut alone, ALONE_S - 1.0);
    let d = figures(&mut during, STALLED_S - 1.0);
    eprintln!(
        "alone: {} estimates, {:.2}/s, p50 {:.2} ms, p95 {:.2} ms, p99 {:.2} ms; with a stalled viewer: {} estimates, \
         {:.2}/s, p50 {:.2} ms, p95 {:.2} ms, p99 {:.2} ms; the stalled viewer read {stalled_got} messages afterwards; \
         {seen} seen, {} published",
        a.n, a.rate_hz, a.p50_ms, a.p95_ms, a.p99_ms, d.n, d.rate_hz, d.p50_ms, d.p95_ms, d.p99_ms, report.estimates
    );
    assert_eq!(report.counters.rejected_total(), 0);
    assert_eq!(report.overload.publish_failures, 0);
    // nor did the stall change an estimate: every one the healthy viewer
    // got, before and during the stall, is the offline twin's for the same
    // seed, field for field (the filter never waited on the stalled link,
    // and the overload policy never had to act)
    assert_eq!(report.overload.particle_cuts, 0, "the overload policy cut particles");
    assert_eq!(report.overload.merged_ticks, 0, "the overload policy merged ticks");
    let offline = twin::run_once(&s, s.seed);
    let during_stall = received.iter().filter(|e| e.seq > u64::from(stall_tick)).count();
    for e in &received {
        let w = &offline.estimates[e.seq as usize - 1];
        let twin_msg = EstimateMsg::from_estimate(&s.name, w.step, w, e.samples_total, e.receivers.clone(), e.status);
        assert_eq!(&twin_msg, e, "tick {}: the streamed estimate is not the twin's", e.seq);
    }
    assert!(
        during_stall as f64 >= 0.9 * f64::from(last - stall_tick),
        "{during_stall} estimates for the {} ticks of the stall",
        last - stall_tick
    );
    assert!(
        (d.rate_hz - a.rate_hz).abs() <= 0.1 * a.rate_hz,
        "rate {:.2} vs {:.2}",
        d.rate_hz,
        a.rate_hz
    );
    // 10 %, with a floor for the timer resolution (p50) and for the noise
    // of a tail quantile of a few hundred values on a shared machine (p95):
    // 3 ms, or the gap between the first 20 s's p95 and p99 when the
    // machine's other work makes it wider (a difference within the tail's
    // own spread is not one that 380 values resolve: under a load average
    // of 11 on 2 cores the first 20 s had p95 19.7 ms and p99 50.5 ms)
    assert!(
        d.p50_ms <= a.p50_ms + (0.1 * a.p50_ms).max(1.0),
        "p50 {:.2} ms vs {:.2} ms",
        d.p50_ms,
        a.p50_ms
    );
    let tail_noise = (a.p99_ms - a.p95_ms).max(3.0);
    assert!(
        d.p95_ms <= a.p95_ms + (0.1 * a.p95_ms).max(tail_noise),
        "p95 {:.2} ms vs {:.2} ms (alone: p99 {:.2} ms)",
        d.p95_ms,
        a.p95_ms,
        a.p99_ms
    );
    // 60 s of clouds, estimates and health are ~40 MB: the stalled queues
    // got a small part of them
    let published_to_it = (STALLED_S * RATE_HZ * 2.0) as u64;
    assert!(
        stalled_got < published_to_it / 2,
        "the stalled viewer read {stalled_got}: it was not stalled"
    );
    for c in [stalled_session, viewer, sender] {
        within(10, "close", transport::close(c)).await;
    }
}
