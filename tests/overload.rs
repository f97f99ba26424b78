//! The daemon past its capacity: 1e6 particles with `resample_move`, four
//! receivers publishing ticks far faster than the filter can take them.
//! Health queries are answered within 100 ms throughout, health says
//! `overloaded`, ticks are merged so the lag stays bounded, and every
//! sample accepted is assimilated (none refused, none lost).

mod common;

use std::time::{Duration, Instant};

use common::{free_endpoint, within, Loopback};
use emloc::model::scenario::{LikelihoodKind, MethodKind, Scenario};
use emloc::service::daemon::{self, DaemonConfig};
use emloc::service::keys::Topics;
use emloc::service::receiver::{self, ReceiverConfig};
use emloc::service::transport::{self, Role, ZenohOptions};
use emloc::service::wire::{EstimateMsg, HealthMsg, HealthStatus};

/// One health query: the reply and how long it took.
async fn ask(session: &transport::Session, key: &str) -> (Option<HealthMsg>, Duration) {
    let t0 = Instant::now();
    let replies = transport::get(session, key.to_string(), Duration::from_secs(5))
        .await
        .expect("get");
    let took = t0.elapsed();
    (replies.first().and_then(|r| r.decode().ok()), took)
}

/// The paper's geometry with `resample_move` on the modulus at `particles`
/// particles, receivers never stale or timed out within a test.
fn heavy(name: &str, particles: usize, steps: u32, edit: impl Fn(&mut Scenario)) -> Scenario {
    let mut s = Scenario::paper();
    s.name = name.into();
    s.filter.method = Some(MethodKind::ResampleMove);
    s.filter.likelihood = LikelihoodKind::Amplitude;
    s.filter.motion = None;
    s.filter.particles = particles;
    s.steps = steps;
    s.daemon.tick_timeout_s = 30.0;
    s.daemon.stale_after_s = 60.0;
    edit(&mut s);
    s.validate(name).expect("a valid scenario");
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_overloaded_daemon_answers_health_says_so_and_keeps_its_lag_bounded() {
    // 480 samples/s at 1e6 particles on two cores: at 240 (60 Hz) an AMD
    // EPYC kept up between its moves in two of three full runs (at 20 Hz it
    // keeps up, overloaded only now and then). The lag sampled every 200 ms
    // can stay under max_lag_s while the filter merges ticks: health says
    // overloaded through the merging, not only at the lag's peaks
    let s = heavy("overload", 1_000_000, 1200, |s| s.daemon.max_lag_s = 1.0);
    let rate_hz = 120.0;
    let endpoint = free_endpoint();
    let lb = Loopback::start_on(ZenohOptions::loopback(&endpoint), DaemonConfig::new(s.clone())).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let topics = Topics::new(&s.name).unwrap();
    let probe = within(10, "probe session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let estimates = transport::subscribe(&probe, topics.estimate()).await.unwrap();
    assert!(transport::wait_for_peer(&probe, Duration::from_secs(10), &token).await);
    // the daemon answers once its filter thread has started
    let mut first = None;
    for _ in 0..100 {
        if let (Some(h), _) = ask(&probe, &topics.health()).await {
            first = Some(h);
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(first.expect("the daemon answers health queries").particles, 1_000_000);

    let mut receivers = Vec::new();
    for r in &s.receivers {
        let session = transport::open(&opts, Role::Connector).await.unwrap();
        let mut cfg = ReceiverConfig::new(s.clone(), &r.id);
        cfg.rate_hz = Some(rate_hz);
        cfg.wait_for_subscriber = Duration::from_secs(10);
        receivers.push(tokio::spawn(receiver::run(session, cfg, token.clone())));
    }
    let publishing = Duration::from_secs_f64(s.steps as f64 / rate_hz);
    let started = Instant::now();
    let mut latencies = Vec::new();
    let mut lags = Vec::new(); // (seconds since start, lag_s)
    let mut overloaded = 0;
    let mut last_tick = 0;
    let mut got = Vec::<EstimateMsg>::new();
    // probe every 200 ms until the daemon has closed the last tick
    while last_tick < s.steps as u64 {
        assert!(
            started.elapsed() < publishing + Duration::from_secs(90),
            "the daemon never caught up: tick {last_tick}"
        );
        let (h, took) = ask(&probe, &topics.health()).await;
        let h = h.expect("a health reply within 5 s");
        latencies.push(took);
        lags.push((started.elapsed().as_secs_f64(), h.overload.lag_s));
        overloaded += usize::from(h.status == HealthStatus::Overloaded);
        last_tick = h.last_tick.unwrap_or(0);
        while let Ok(Some(r)) = tokio::time::timeout(Duration::from_millis(1), estimates.recv()).await {
            got.push(r.decode().unwrap());
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    for r in receivers {
        let report = within(30, "receiver ends", r).await.unwrap().unwrap();
        assert_eq!(report.published, s.steps);
    }
    let h = ask(&probe, &topics.health()).await.0.expect("health");
    token.cancel();
    let report = lb.stop(60).await;
    while let Ok(Some(r)) = tokio::time::timeout(Duration::from_millis(500), estimates.recv()).await {
        got.push(r.decode().unwrap());
    }

    latencies.sort();
    let n = latencies.len();
    let p50 = latencies[n / 2];
    let p95 = latencies[n * 95 / 100];
    let worst = latencies[n - 1];
    let max_lag = lags.iter().map(|l| l.1).fold(0.0, f64::max);
    let late_half = lags
        .iter()
        .filter(|l| l.0 > publishing.as_secs_f64() / 2.0)
        .map(|l| l.1);
    let max_lag_late = late_half.fold(0.0, f64::max);
    eprintln!(
        "health replies: {n} ({overloaded} overloaded), p50 {p50:?}, p95 {p95:?}, worst {worst:?}; max lag {max_lag:.2} s (second half {max_lag_late:.2} s), caught up {:.1} s after publishing; \
         merged ticks {}, particle cuts {}, estimates {} for {} ticks",
        lags.last().unwrap().0 - publishing.as_secs_f64(),
        report.overload.merged_ticks,
        report.overload.particle_cuts,
        report.estimates,
        s.steps
    );
    eprintln!(
        "lags: {:?}",
        lags.iter()
            .map(|l| format!("{:.1}:{:.2}", l.0, l.1))
            .collect::<Vec<_>>()
    );
    assert!(overloaded > 0, "health never said overloaded: {lags:?}");
    assert!(p95 < Duration::from_millis(100), "health replies: p95 {p95:?}");
    assert!(worst < Duration::from_secs(1), "health replies: worst {worst:?}");
    // the policy acted: particles cut (an update alone took too long), and
    // ticks merged when that was not enough
    assert!(
        report.overload.particle_cuts > 0 || report.overload.merged_ticks > 0,
        "the overload policy never acted"
    );
    // without the policy the filter (about 0.5 s a tick at 1e6 particles
    // here) would end publishing minutes behind; with it the lag peaks
    // during the first update at 1e6 particles (a few seconds: an update
    // cannot be interrupted), then stays near max_lag_s
    assert!(max_lag < 20.0, "lag {max_lag:.2} s: {lags:?}");
    let end = publishing.as_secs_f64();
    let last_quarter = lags.iter().filter(|l| l.0 > 0.75 * end && l.0 < end).map(|l| l.1);
    let max_lag_end = last_quarter.fold(0.0, f64::max);
    assert!(
        max_lag_end < 3.0,
        "lag {max_lag_end:.2} s in the last quarter of publishing: {lags:?}"
    );
    let caught_up = lags.last().unwrap().0 - end;
    assert!(caught_up < 5.0, "caught up {caught_up:.1} s after publishing ended");
    // nothing accepted is lost: every sample assimilated, none refused
    let c = &report.counters;
    assert_eq!(c.received, 4 * s.steps as u64);
    assert_eq!(c.assimilated, 4 * s.steps as u64, "{c:?}");
    assert_eq!(c.rejected_total(), 0, "{c:?}");
    assert_eq!(h.counters.used, 4 * s.steps as u64);
    // merged ticks give fewer estimates, each with all its ticks' samples
    assert_eq!(report.estimates + c.merged_ticks, s.steps as u64);
    let samples: u32 = got.iter().map(|e| e.samples_tick).sum();
    assert_eq!(got.len() as u64, report.estimates, "the probe saw every estimate");
    assert_eq!(samples as u64, 4 * s.steps as u64);
    assert_eq!(got.last().unwrap().seq, s.steps as u64);
    within(10, "probe closes", transport::close(probe)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_refuses_and_counts_never_silently() {
    let s = heavy("overflow", 200_000, 100, |s| s.daemon.queue_samples = 8);
    let lb = Loopback::start(DaemonConfig::new(s.clone())).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let topics = Topics::new(&s.name).unwrap();
    let probe = transport::open(&opts, Role::Connector).await.unwrap();
    assert!(transport::wait_for_peer(&probe, Duration::from_secs(10), &token).await);
    let mut receivers = Vec::new();
    for r in &s.receivers {
        let session = transport::open(&opts, Role::Connector).await.unwrap();
        let mut cfg = ReceiverConfig::new(s.clone(), &r.id);
        cfg.rate_hz = Some(100.0);
        cfg.wait_for_subscriber = Duration::from_secs(10);
        receivers.push(tokio::spawn(receiver::run(session, cfg, token.clone())));
    }
    for r in receivers {
        within(30, "receiver ends", r).await.unwrap().unwrap();
    }
    // the daemon drains its queue, then reports
    let mut h = None;
    for _ in 0..200 {
        let (got, _) = ask(&probe, &topics.health()).await;
        let got = got.expect("health");
        if got.overload.queued_samples == 0 && got.counters.received == 4 * s.steps as u64 {
            h = Some(got);
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let h = h.expect("the daemon took or refused every sample");
    token.cancel();
    let report = lb.stop(60).await;
    let overflowed = report.overload.overflowed;
    eprintln!("overflowed {overflowed} of {} samples", 4 * s.steps);
    assert!(
        overflowed > 0,
        "a queue of 8 behind a 2e5-particle filter at 400 samples/s overflows"
    );
    assert_eq!(report.counters.rejected_for(daemon::Reject::Overflow), overflowed);
    assert_eq!(h.counters.rejected["overflow"], overflowed);
    assert_eq!(report.counters.received, 4 * s.steps as u64);
    assert_eq!(
        report.counters.assimilated + report.counters.rejected_total(),
        report.counters.received,
        "every sample used or refused with its reason: {:?}",
        report.counters
    );
    within(10, "probe closes", transport::close(probe)).await;
}
