//! One daemon, many scenarios (docs/OPERATIONS.md, "Many scenarios in one
//! daemon"): two scenario files served by one `emloc-filterd` through a
//! mesh of two zenoh routers, each scenario with its own estimates (the
//! offline twin's for its seed) and health; more scenarios than filter
//! threads, a heavy one always backlogged, and the light ones' ticks all
//! estimated; scenarios declared at run time, and bad declarations
//! refused with a clear message while the others run on untouched.

mod common;

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use common::{assert_twin, free_endpoint, spawn, within, Children};
use emloc::eval::twin;
use emloc::model::scenario::Scenario;
use emloc::model::simulate::SimulatedReceiver;
use emloc::service::daemon::{self, Daemon, DaemonConfig, DeclareConfig, PoolConfig};
use emloc::service::keys::{self, Topics};
use emloc::service::transport::{self, Mode, Received, Role, Session, ZenohOptions};
use emloc::service::wire::{DeclareErrorMsg, DeclareRefusal, DeclaredMsg, EstimateMsg, Format, HealthMsg, SampleMsg};
use tokio_util::sync::CancellationToken;

/// The paper scenario named `name`, `steps` long, with seed `seed` and
/// `particles` particles; ticks never time out and receivers never go
/// stale within a test, so a scenario that waits for a turn of the filter
/// pool still closes each tick on its four samples (its estimates stay the
/// twin's whatever the scheduling).
fn scenario(name: &str, seed: u64, steps: u32, particles: usize) -> Scenario {
    let mut s = Scenario::paper();
    s.name = name.into();
    s.seed = seed;
    s.steps = steps;
    s.filter.particles = particles;
    s.daemon.tick_timeout_s = 60.0;
    s.daemon.stale_after_s = 120.0;
    s.validate(name).expect("a valid scenario");
    s
}

fn write_scenario(dir: &Path, s: &Scenario) -> std::path::PathBuf {
    let p = dir.join(format!("{}.toml", s.name));
    std::fs::write(&p, s.to_toml_string()).expect("write a scenario file");
    p
}

fn client(endpoint: &str) -> ZenohOptions {
    ZenohOptions {
        mode: Some(Mode::Client),
        connect: vec![endpoint.to_string()],
        ..Default::default()
    }
}

/// Publish steps `first..=last` of every receiver of `s` (noise of run
/// seed `seed`) from `session`, tick by tick, `period` apart, until done or
/// `token`; returns the steps published.
async fn publish(
    session: Session,
    s: Scenario,
    seed: u64,
    first: u32,
    last: u32,
    period: Duration,
    token: CancellationToken,
) -> u32 {
    let topics = Topics::new(&s.name).unwrap();
    let mut pubs = Vec::new();
    for (i, r) in s.receivers.iter().enumerate() {
        let p = transport::publisher(&session, topics.sample(&r.id).unwrap(), Format::Bincode)
            .await
            .unwrap();
        assert!(
            within(
                20,
                "daemon subscribes",
                p.wait_for_subscribers(Duration::from_secs(15), &token)
            )
            .await
            .unwrap(),
            "{}: no subscriber",
            p.key()
        );
        let mut rx = SimulatedReceiver::new(&s, i, seed);
        if first > 1 {
            // the same noise stream as from step 1
            for k in 1..first {
                rx.sample(k);
            }
        }
        pubs.push((p, rx));
    }
    let mut next = tokio::time::Instant::now();
    let mut published = 0;
    for k in first..=last {
        if token.is_cancelled() {
            break;
        }
        for (p, rx) in pubs.iter_mut() {
            within(10, "put", p.put(&SampleMsg::from_observation(&s.name, &rx.sample(k))))
                .await
                .unwrap();
        }
        published += 1;
        next += period;
        tokio::select! {
            _ = token.cancelled() => break,
            _ = tokio::time::sleep_until(next) => {}
        }
    }
    transport::close(session).await;
    published
}

/// One health reply from `key`, within 5 s.
async fn health(session: &Session, scenario: &str) -> Option<HealthMsg> {
    let key = Topics::new(scenario).unwrap().health();
    let replies = transport::get(session, key, Duration::from_secs(5)).await.ok()?;
    replies.first().and_then(|r| r.decode().ok())
}

/// Ask for `scenario`'s health until the daemon answers (at most 20 s).
async fn health_when_up(session: &Session, scenario: &str) -> HealthMsg {
    within(25, "the daemon answers health", async {
        loop {
            if let Some(h) = health(session, scenario).await {
                return h;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
    .await
}

/// Collect estimates from `sub` until each scenario of `want` (name,
/// count) has `count`; returns them by scenario.
async fn collect(
    sub: &transport::Subscriber,
    want: &[(&str, usize)],
    secs: u64,
) -> std::collections::BTreeMap<String, Vec<EstimateMsg>> {
    let mut got: std::collections::BTreeMap<String, Vec<EstimateMsg>> = Default::default();
    within(secs, "every scenario's estimates", async {
        while want.iter().any(|(n, c)| got.get(*n).map_or(0, Vec::len) < *c) {
            let r = sub.recv().await.expect("the watcher's session closed");
            let e: EstimateMsg = r.decode().expect("an estimate decodes");
            got.entry(e.scenario.clone()).or_default().push(e);
        }
    })
    .await;
    got
}

fn check_twin(s: &Scenario, seed: u64, got: &[EstimateMsg]) {
    let offline = twin::run_once(s, seed).estimates;
    assert_eq!(got.len(), s.steps as usize, "{}: one estimate per tick", s.name);
    for (k, e) in got.iter().enumerate() {
        assert_eq!(e.scenario, s.name);
        assert_eq!(e.seq, k as u64 + 1, "{}: estimates each tick, in order", s.name);
        assert_eq!(e.samples_tick, 4, "{} tick {}", s.name, e.seq);
        assert_twin(e, &offline[k]);
    }
}

/// Two in-process routers, B connected to A: the endpoints of A and B and
/// their sessions (keep them open).
async fn mesh() -> (String, String, Session, Session) {
    let (ep_a, ep_b) = (free_endpoint(), free_endpoint());
    let router = |listen: &str, connect: Option<&str>| ZenohOptions {
        mode: Some(Mode::Router),
        listen: vec![listen.to_string()],
        connect: connect.map(|c| vec![c.to_string()]).unwrap_or_default(),
        config_file: None,
    };
    let a = within(10, "router A", transport::open(&router(&ep_a, None), Role::Listener))
        .await
        .expect("router A");
    let b = within(
        10,
        "router B",
        transport::open(&router(&ep_b, Some(&ep_a)), Role::Listener),
    )
    .await
    .expect("router B");
    within(15, "the routers link", async {
        while b.info().routers_zid().await.count() == 0 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    (ep_a, ep_b, a, b)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_filterd_serves_two_scenario_files_through_a_router_mesh() {
    let (ep_a, ep_b, router_a, router_b) = mesh().await;
    let alpha = scenario("alpha", 1, 30, 1000);
    let beta = scenario("beta", 7, 30, 1500);
    let beta_seed = 11; // given with --seed beta=11; alpha keeps its file's
    let dir = tempfile::tempdir().unwrap();
    write_scenario(dir.path(), &alpha);
    write_scenario(dir.path(), &beta);
    let ckpt = dir.path().join("ckpt");
    std::fs::create_dir(&ckpt).unwrap();

    // the daemon: a client of router B, the scenarios' directory, a pool
    // of two threads, a checkpoint per scenario
    let mut children = Children::default();
    children.0.push((
        "emloc-filterd".into(),
        spawn(
            env!("CARGO_BIN_EXE_emloc-filterd"),
            &[
                "--config",
                dir.path().to_str().unwrap(),
                "--seed",
                &format!("beta={beta_seed}"),
                "--filter-threads",
                "2",
                "--checkpoint-dir",
                ckpt.to_str().unwrap(),
                "--mode",
                "client",
                "--connect",
                &ep_b,
            ],
            "warn",
            Stdio::null(),
            Stdio::inherit(),
        ),
    ));

    // the watcher on router B: every scenario's estimates
    let token = CancellationToken::new();
    let watcher = within(10, "watcher", transport::open(&client(&ep_b), Role::Connector))
        .await
        .unwrap();
    let sub = transport::subscribe(&watcher, keys::all_estimates()).await.unwrap();
    let up_alpha = health_when_up(&watcher, "alpha").await;
    let up_beta = health_when_up(&watcher, "beta").await;
    // one daemon serves both
    assert!(up_alpha.served_by.is_some(), "health names the daemon");
    assert_eq!(up_alpha.served_by, up_beta.served_by, "one daemon serves both");

    // the receivers on router A
    let mut senders = Vec::new();
    for (s, seed) in [(&alpha, alpha.seed), (&beta, beta_seed)] {
        let session = within(10, "sender", transport::open(&client(&ep_a), Role::Connector))
            .await
            .unwrap();
        senders.push(tokio::spawn(publish(
            session,
            s.clone(),
            seed,
            1,
            s.steps,
            Duration::from_millis(10),
            token.clone(),
        )));
    }
    let got = collect(
        &sub,
        &[("alpha", alpha.steps as usize), ("beta", beta.steps as usize)],
        90,
    )
    .await;
    for s in senders {
        assert_eq!(within(10, "sender ends", s).await.unwrap(), 30);
    }
    check_twin(&alpha, alpha.seed, &got["alpha"]);
    check_twin(&beta, beta_seed, &got["beta"]);

    // health per scenario: its own counters, ticks, checkpoint file
    for (name, particles) in [("alpha", 1000), ("beta", 1500)] {
        let h = within(30, "final health", async {
            loop {
                let h = health(&watcher, name).await.expect("health");
                if h.last_tick == Some(30) {
                    return h;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
        .await;
        assert_eq!(h.scenario, name);
        assert_eq!(h.particles, particles);
        assert_eq!(h.counters.received, 4 * 30, "{name}: {:?}", h.counters);
        assert_eq!(h.counters.used, 4 * 30, "{name}: {:?}", h.counters);
        assert_eq!(h.counters.rejected_total, 0, "{name}");
        assert_eq!(h.estimates, 30, "{name}");
        assert_eq!(
            h.checkpoint.path.as_deref(),
            Some(ckpt.join(format!("{name}.ckpt")).to_str().unwrap()),
            "{name}"
        );
    }

    // SIGTERM: both scenarios write their last checkpoint, the daemon exits 0
    let pid = children.0[0].1.id() as libc::pid_t;
    // SAFETY: kill(2) on our own child, which has not been reaped.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let status = within(30, "emloc-filterd exits", async {
        loop {
            if let Some(st) = children.0[0].1.try_wait().unwrap() {
                return st;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
    assert!(status.success(), "emloc-filterd after SIGTERM: {status}");
    for name in ["alpha", "beta"] {
        assert!(ckpt.join(format!("{name}.ckpt")).is_file(), "{name}'s checkpoint");
    }
    for s in [watcher, router_b, router_a] {
        within(10, "close", transport::close(s)).await;
    }
}

/// The light scenarios of the fairness test, and their pool.
async fn heavy_and_light(threads: usize) -> std::collections::BTreeMap<String, Vec<EstimateMsg>> {
    let endpoint = free_endpoint();
    let opts = ZenohOptions::loopback(&endpoint);
    let token = CancellationToken::new();
    let lights: Vec<Scenario> = (0..4)
        .map(|i| scenario(&format!("light{i}"), 20 + i, 20, 1000))
        .collect();
    // the heavy one: far more particles than it can update at the rate its
    // receivers publish, so it always has samples queued (and refuses some:
    // a small queue bounds what it drains at the end)
    let mut heavy = scenario("heavy", 3, 100_000, 400_000);
    heavy.daemon.queue_samples = 64;
    let session = within(10, "daemon session", transport::open(&opts, Role::Listener))
        .await
        .unwrap();
    let pool = PoolConfig {
        filter_threads: threads,
        ..PoolConfig::default()
    };
    let daemon = Daemon::new(session, pool, 8, token.clone()).await.unwrap();
    for s in std::iter::once(&heavy).chain(&lights) {
        let added = daemon.add_scenario(DaemonConfig::new(s.clone())).await.unwrap();
        assert!(added.created);
    }
    let daemon = tokio::spawn(daemon.wait());

    let watcher = within(10, "watcher", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let sub = transport::subscribe(&watcher, keys::all_estimates()).await.unwrap();
    assert!(transport::wait_for_peer(&watcher, Duration::from_secs(10), &token).await);
    for s in std::iter::once(&heavy).chain(&lights) {
        health_when_up(&watcher, &s.name).await;
    }

    // the heavy scenario's receivers first, as fast as they can: it is
    // backlogged before the light ones start
    let heavy_stop = CancellationToken::new();
    let session = transport::open(&opts, Role::Connector).await.unwrap();
    let heavy_task = tokio::spawn(publish(
        session,
        heavy.clone(),
        heavy.seed,
        1,
        heavy.steps,
        Duration::from_millis(5),
        heavy_stop.clone(),
    ));
    within(60, "the heavy scenario is backlogged", async {
        loop {
            if health(&watcher, "heavy")
                .await
                .is_some_and(|h| h.overload.queued_samples > 0)
            {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
    let mut light_tasks = Vec::new();
    for s in &lights {
        let session = transport::open(&opts, Role::Connector).await.unwrap();
        light_tasks.push(tokio::spawn(publish(
            session,
            s.clone(),
            s.seed,
            1,
            s.steps,
            Duration::from_millis(50),
            token.clone(),
        )));
    }
    let want: Vec<(&str, usize)> = lights.iter().map(|s| (s.name.as_str(), s.steps as usize)).collect();
    let got = collect(&sub, &want, 120).await;
    // the heavy one was still at work: it had samples queued after the
    // light ones were all estimated (its receivers never stopped)
    let h = health(&watcher, "heavy").await.expect("heavy health");
    eprintln!(
        "heavy: {} estimates, lag {:.2} s, queued {}, overflowed {}, merged ticks {}, particles {}",
        h.estimates,
        h.overload.lag_s,
        h.overload.queued_samples,
        h.overload.overflowed,
        h.overload.merged_ticks,
        h.particles
    );
    assert!(h.estimates > 0, "the heavy scenario made progress too");
    heavy_stop.cancel();
    within(20, "heavy sender ends", heavy_task).await.unwrap();
    for t in light_tasks {
        assert_eq!(within(10, "light sender ends", t).await.unwrap(), 20);
    }
    token.cancel();
    let reports = within(120, "daemon stops", daemon).await.unwrap();
    assert_eq!(reports.len(), 5);
    for (name, r) in &reports {
        if name.starts_with("light") {
            assert_eq!(r.counters.assimilated, 80, "{name}: {:?}", r.counters);
            assert_eq!(r.counters.merged_ticks, 0, "{name}: never behind");
        }
    }
    within(10, "watcher closes", transport::close(watcher)).await;
    got
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_heavy_scenario_does_not_starve_light_ones_on_one_filter_thread() {
    // five scenarios on one thread: the light ones' ticks are all
    // estimated, each exactly the twin's, while the heavy one always has
    // work (a scheduler that ran a scenario until its queue was empty
    // would never come back to them)
    let got = heavy_and_light(1).await;
    for i in 0..4 {
        let s = scenario(&format!("light{i}"), 20 + i, 20, 1000);
        check_twin(&s, s.seed, &got[&s.name]);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_filter_threads_give_the_same_estimates_as_one() {
    let got = heavy_and_light(2).await;
    for i in 0..4 {
        let s = scenario(&format!("light{i}"), 20 + i, 20, 1000);
        check_twin(&s, s.seed, &got[&s.name]);
    }
}

/// A declaration with a raw document, as any zenoh client would send it.
async fn declare_raw(session: &Session, scenario: &str, text: &str) -> Vec<Result<Received, Received>> {
    let key = Topics::new(scenario).unwrap().declare();
    within(
        30,
        "declare",
        transport::query(
            session,
            key,
            text.as_bytes().to_vec(),
            "application/toml",
            Duration::from_secs(20),
        ),
    )
    .await
    .unwrap()
}

fn refusal(replies: &[Result<Received, Received>]) -> DeclareErrorMsg {
    assert_eq!(replies.len(), 1, "one daemon, one reply");
    match &replies[0] {
        Err(e) => e.decode().expect("an error reply decodes"),
        Ok(r) => panic!("accepted: {}", String::from_utf8_lossy(&r.payload)),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_declared_scenario_runs_without_a_restart_and_bad_ones_are_refused() {
    let endpoint = free_endpoint();
    let opts = ZenohOptions::loopback(&endpoint);
    let token = CancellationToken::new();
    let base = scenario("base", 1, 60, 1000);
    let gamma = scenario("gamma", 5, 20, 1000);
    let session = within(10, "daemon session", transport::open(&opts, Role::Listener))
        .await
        .unwrap();
    let pool = PoolConfig {
        filter_threads: 1,
        ..PoolConfig::default()
    };
    let daemon = Daemon::new(session, pool, 2, token.clone()).await.unwrap();
    let daemon_id = daemon.id().to_string();
    daemon.add_scenario(DaemonConfig::new(base.clone())).await.unwrap();
    daemon.accept_declarations(DeclareConfig::default()).await.unwrap();
    let daemon = tokio::spawn(daemon.wait());

    let admin = within(10, "admin session", transport::open(&opts, Role::Connector))
        .await
        .unwrap();
    let sub = transport::subscribe(&admin, keys::all_estimates()).await.unwrap();
    assert!(transport::wait_for_peer(&admin, Duration::from_secs(10), &token).await);
    health_when_up(&admin, "base").await;
    // base streams all along, one tick every 50 ms
    let session = transport::open(&opts, Role::Connector).await.unwrap();
    let base_task = tokio::spawn(publish(
        session,
        base.clone(),
        base.seed,
        1,
        base.steps,
        Duration::from_millis(50),
        token.clone(),
    ));

    // bad declarations: each refused with the validation's message, the
    // daemon's scenarios unchanged
    let bad = gamma.to_toml_string().replace("particles = 1000", "particles = -5");
    let e = refusal(&declare_raw(&admin, "gamma", &bad).await);
    assert_eq!(e.reason, DeclareRefusal::Invalid);
    assert!(e.message.contains("filter.particles"), "{}", e.message);
    let e = refusal(&declare_raw(&admin, "gamma", "this is = not toml [").await);
    assert_eq!(e.reason, DeclareRefusal::Invalid);
    let e = refusal(&declare_raw(&admin, "delta", &gamma.to_toml_string()).await);
    assert_eq!(e.reason, DeclareRefusal::NameMismatch);
    assert!(
        e.message.contains("\"gamma\"") && e.message.contains("emloc/v1/gamma/declare"),
        "{}",
        e.message
    );
    let mut other_base = base.clone();
    other_base.filter.particles = 2000;
    let e = refusal(&declare_raw(&admin, "base", &other_base.to_toml_string()).await);
    assert_eq!(e.reason, DeclareRefusal::Exists);
    // the same document as the running one: idempotent
    let same = declare_raw(&admin, "base", &base.to_toml_string()).await;
    let ok: DeclaredMsg = same[0].as_ref().expect("accepted").decode().unwrap();
    assert!(!ok.created);

    // a good one, with `emloc declare`'s code: it runs at once
    let dir = tempfile::tempdir().unwrap();
    let file = write_scenario(dir.path(), &gamma);
    let args = emloc::tools::declare::DeclareArgs {
        file: file.clone(),
        timeout_s: 20.0,
        zenoh: emloc::tools::cli::ZenohArgs {
            connect: vec![endpoint.clone()],
            ..Default::default()
        },
    };
    let mut out = Vec::new();
    within(30, "emloc declare", emloc::tools::declare::send(&args, &mut out))
        .await
        .expect("declared");
    let reply: DeclaredMsg = serde_json::from_slice(&out).expect("the reply, one JSON line");
    assert!(reply.created);
    assert_eq!(reply.scenario, "gamma");
    assert_eq!(reply.seed, gamma.seed);
    assert_eq!(reply.particles, 1000);
    assert_eq!(reply.served_by, daemon_id);
    assert_eq!(reply.keys.estimate, "emloc/v1/gamma/estimate");
    let h = health_when_up(&admin, "gamma").await;
    assert_eq!(h.served_by.as_deref(), Some(daemon_id.as_str()));
    // the daemon is at its --max-scenarios (2) now
    let delta = scenario("delta", 9, 20, 1000);
    let e = refusal(&declare_raw(&admin, "delta", &delta.to_toml_string()).await);
    assert_eq!(e.reason, DeclareRefusal::Limit);
    // and `emloc declare` reports a refusal as an error with its message
    let mut out = Vec::new();
    let file = write_scenario(dir.path(), &delta);
    let args = emloc::tools::declare::DeclareArgs { file, ..args.clone() };
    let err = emloc::tools::declare::send(&args, &mut out)
        .await
        .unwrap_err()
        .to_string();
    assert!(err.contains("refused delta (limit)"), "{err}");

    let session = transport::open(&opts, Role::Connector).await.unwrap();
    let gamma_task = tokio::spawn(publish(
        session,
        gamma.clone(),
        gamma.seed,
        1,
        gamma.steps,
        Duration::from_millis(20),
        token.clone(),
    ));
    let got = collect(&sub, &[("base", 60), ("gamma", 20)], 90).await;
    assert_eq!(within(10, "gamma sender", gamma_task).await.unwrap(), 20);
    assert_eq!(within(10, "base sender", base_task).await.unwrap(), 60);
    check_twin(&gamma, gamma.seed, &got["gamma"]);
    // base was not disturbed: every tick, the twin's, nothing rejected
    check_twin(&base, base.seed, &got["base"]);
    token.cancel();
    let reports = within(60, "daemon stops", daemon).await.unwrap();
    let names: Vec<&str> = reports.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["base", "gamma"], "the refused declarations started nothing");
    for (name, r) in &reports {
        let steps = if name == "base" { 60 } else { 20 };
        assert_eq!(r.counters.received, 4 * steps, "{name}: {:?}", r.counters);
        assert_eq!(r.counters.assimilated, 4 * steps, "{name}");
        assert_eq!(r.counters.rejected_total(), 0, "{name}");
        assert_eq!(r.estimates, steps, "{name}");
    }
    within(10, "admin closes", transport::close(admin)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn run_many_refuses_two_scenarios_of_one_name_and_reports_each_scenario() {
    let opts = ZenohOptions::loopback(&free_endpoint());
    let token = CancellationToken::new();
    let a = scenario("same", 1, 10, 1000);
    let mut b = a.clone();
    b.seed = 2;
    let session = transport::open(&opts, Role::Listener).await.unwrap();
    let cfgs = vec![DaemonConfig::new(a.clone()), DaemonConfig::new(b)];
    let e = within(
        10,
        "run_many",
        daemon::run_many(session, cfgs, PoolConfig::default(), token.clone()),
    )
    .await
    .unwrap_err();
    assert!(matches!(&e, daemon::DaemonError::Duplicate(n) if n == "same"), "{e}");
    assert!(e.to_string().contains("more than once"), "{e}");

    // two distinct ones: both start, both report (in the order given)
    let session = transport::open(&opts, Role::Listener).await.unwrap();
    let other = scenario("other", 3, 10, 1000);
    let cfgs = vec![DaemonConfig::new(other), DaemonConfig::new(a)];
    let run = tokio::spawn(daemon::run_many(session, cfgs, PoolConfig::default(), token.clone()));
    let probe = transport::open(&opts, Role::Connector).await.unwrap();
    assert!(transport::wait_for_peer(&probe, Duration::from_secs(10), &token).await);
    for name in ["other", "same"] {
        assert_eq!(health_when_up(&probe, name).await.scenario, name);
    }
    token.cancel();
    let reports = within(30, "run_many stops", run).await.unwrap().unwrap();
    assert_eq!(reports.len(), 2);
    within(10, "probe closes", transport::close(probe)).await;
}
