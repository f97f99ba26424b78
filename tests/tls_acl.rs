//! Who may publish (issue 5, item 9): the mutual-TLS deployment of
//! `config/zenoh/tls-*.json5` on loopback, with a CA and certificates made
//! here with rcgen. The daemon runs in-process on its own `tls/127.0.0.1`
//! port; a listed receiver (`drone1`), a watcher and an intruder (a
//! certificate of the same CA, common name `intruder`, not listed) connect
//! with their own certificates. The intruder forges samples under
//! `drone1`'s key and its own, and forged estimates: with access control
//! none of it reaches the daemon's filter or the watcher; without it (the
//! control) it does. Certificate-less, plain-TCP and foreign-CA peers do
//! not get a link at all. Only the admin (`emloc-admin`) may declare a
//! scenario at run time.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::within;
use emloc::eval::twin;
use emloc::model::scenario::{Scenario, PAPER_TOML};
use emloc::service::daemon::{self, Daemon, DaemonConfig, DaemonReport, DeclareConfig, PoolConfig};
use emloc::service::keys::{FailoverRole, Topics};
use emloc::service::receiver::{self, ReceiverConfig, TruthPolicy};
use emloc::service::transport::{
    self, Received, Role, Session, TlsFiles, ZenohOptions, ADMIN_COMMON_NAME, DAEMON_COMMON_NAME,
};
use emloc::service::wire::{DeclaredMsg, EstimateMsg, Format, SampleMsg, BINCODE_ENCODING, JSON_ENCODING};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose,
};
use tokio_util::sync::CancellationToken;

/// Steps drone1 publishes.
const STEPS: u32 = 20;
/// Forged samples per key (and forged estimates) the intruder puts.
const FORGED: u64 = 5;

/// A certificate authority in a temporary directory.
struct Pki {
    dir: tempfile::TempDir,
    name: String,
    issuer: Issuer<'static, KeyPair>,
    ca_path: PathBuf,
}

impl Pki {
    fn new(name: &str) -> Self {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let mut params = CertificateParams::new(Vec::<String>::new()).expect("CA parameters");
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.distinguished_name.push(DnType::CommonName, format!("{name} CA"));
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::DigitalSignature];
        let key = KeyPair::generate().expect("a CA key");
        let cert = params.self_signed(&key).expect("the CA certificate");
        let ca_path = dir.path().join(format!("{name}-ca.pem"));
        std::fs::write(&ca_path, cert.pem()).expect("write the CA certificate");
        Self {
            dir,
            name: name.to_string(),
            issuer: Issuer::new(params, key),
            ca_path,
        }
    }

    /// A leaf certificate with common name `cn`, valid for localhost and
    /// 127.0.0.1, for both ends of a link; its files and the CA's.
    fn issue(&self, cn: &str) -> TlsFiles {
        let mut params =
            CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).expect("leaf parameters");
        params.distinguished_name.push(DnType::CommonName, cn);
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        params.use_authority_key_identifier_extension = true;
        let key = KeyPair::generate().expect("a leaf key");
        let cert = params.signed_by(&key, &self.issuer).expect("a leaf certificate");
        let at = |suffix: &str| self.dir.path().join(format!("{}-{cn}{suffix}", self.name));
        let files = TlsFiles {
            root_ca_certificate: self.ca_path.clone(),
            certificate: at(".pem"),
            private_key: at("-key.pem"),
        };
        std::fs::write(&files.certificate, cert.pem()).expect("write a certificate");
        std::fs::write(&files.private_key, key.serialize_pem()).expect("write a key");
        files
    }
}

/// `tls/127.0.0.1:<port>` with a port free now and reserved for this
/// process ([`transport::free_loopback_port`]).
fn tls_endpoint() -> String {
    format!(
        "tls/127.0.0.1:{}",
        transport::free_loopback_port().expect("a free loopback port")
    )
}

fn shipped(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config/zenoh").join(name)
}

/// A shipped TLS file with `files` for its certificates, the given
/// endpoints, and its access control on or off.
fn tls_config(
    file: &str,
    role: Role,
    files: &TlsFiles,
    listen: &[String],
    connect: &[String],
    acl: bool,
) -> zenoh::Config {
    let opts = ZenohOptions {
        config_file: Some(shipped(file)),
        listen: listen.to_vec(),
        connect: connect.to_vec(),
        ..Default::default()
    };
    let mut c = transport::build_config(&opts, role).expect("the shipped TLS file builds");
    transport::apply_tls(&mut c, files).expect("TLS paths");
    if !acl {
        c.insert_json5("access_control/enabled", "false")
            .expect("access control off");
    }
    c
}

async fn open(what: &str, config: zenoh::Config) -> Session {
    within(10, what, transport::open_config(config))
        .await
        .unwrap_or_else(|e| panic!("{what}: {e}"))
}

async fn peers(session: &Session) -> usize {
    session.info().peers_zid().await.count()
}

/// Wait (at most 10 s) until `session` has `n` peers.
async fn wait_for_peers(session: &Session, n: usize, what: &str) {
    within(10, what, async {
        while peers(session).await < n {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
}

/// The paper scenario with drone1 only and [`STEPS`] steps: every tick
/// closes on drone1's sample, so any other sample the filter took would
/// show in the counters.
fn one_receiver_scenario() -> Scenario {
    let start = PAPER_TOML.find("[[receivers]]\nid = \"drone2\"").expect("drone2");
    let end = PAPER_TOML.find("[noise]").expect("[noise]");
    let text =
        format!("{}{}", &PAPER_TOML[..start], &PAPER_TOML[end..]).replace("steps = 100", &format!("steps = {STEPS}"));
    let s = Scenario::from_toml_str(&text, "drone1 only").expect("the one-receiver scenario");
    assert_eq!(s.receivers.len(), 1);
    assert_eq!(s.receivers[0].id, "drone1");
    s
}

struct Outcome {
    daemon: DaemonReport,
    /// Everything the watcher received on the estimate key.
    watched: Vec<Received>,
}

/// The daemon, the intruder, a watcher and drone1 over mutual TLS, with
/// (`acl`) or without the shipped access-control rules on the daemon and
/// the watcher. The intruder never has any: it is the attacker.
async fn run_deployment(acl: bool) -> Outcome {
    let s = one_receiver_scenario();
    let topics = Topics::new(&s.name).unwrap();
    let pki = Pki::new("emloc");
    let daemon_ep = tls_endpoint();
    let intruder_ep = tls_endpoint();
    let token = CancellationToken::new();

    let c = tls_config(
        "tls-daemon.json5",
        Role::Listener,
        &pki.issue(DAEMON_COMMON_NAME),
        std::slice::from_ref(&daemon_ep),
        &[],
        acl,
    );
    assert_eq!(
        c.get_json("listen/endpoints").unwrap(),
        serde_json::json!([daemon_ep]).to_string(),
        "the daemon listens on its loopback TLS endpoint only"
    );
    let session = open("daemon session", c).await;
    let daemon = tokio::spawn(daemon::run(session, DaemonConfig::new(s.clone()), token.clone()));

    // The intruder listens too, and the watcher is given its address, so
    // that forged estimates have a direct link to arrive by.
    let c = tls_config(
        "tls-receiver.json5",
        Role::Connector,
        &pki.issue("intruder"),
        std::slice::from_ref(&intruder_ep),
        std::slice::from_ref(&daemon_ep),
        false,
    );
    let intruder = open("intruder session", c).await;
    let c = tls_config(
        "tls-receiver.json5",
        Role::Connector,
        &pki.issue("watcher"),
        &[],
        &[daemon_ep.clone(), intruder_ep.clone()],
        acl,
    );
    let watcher = open("watcher session", c).await;
    let sub = within(10, "subscribe", transport::subscribe(&watcher, topics.estimate()))
        .await
        .expect("subscribe to estimates");
    wait_for_peers(&watcher, 2, "the watcher links to the daemon and the intruder").await;
    wait_for_peers(&intruder, 2, "the intruder links to the daemon and the watcher").await;

    // The intruder sees the daemon's subscription to samples and the
    // watcher's to estimates (declarations are allowed), so its puts do go
    // on the wire: only the receiving side's rules can stop them.
    let forged_drone1 = transport::publisher(&intruder, topics.sample("drone1").unwrap(), Format::Bincode);
    let forged_drone1 = within(10, "intruder publisher", forged_drone1).await.unwrap();
    let own = transport::publisher(&intruder, topics.sample("intruder").unwrap(), Format::Bincode);
    let own = within(10, "intruder publisher", own).await.unwrap();
    let fake_estimates = transport::publisher(&intruder, topics.estimate(), Format::Json);
    let fake_estimates = within(10, "intruder publisher", fake_estimates).await.unwrap();
    for p in [&forged_drone1, &own, &fake_estimates] {
        let matched = within(
            15,
            "intruder matching",
            p.wait_for_subscribers(Duration::from_secs(10), &token),
        )
        .await
        .unwrap();
        assert!(
            matched,
            "{} has no subscriber: the intruder's puts would not be sent",
            p.key()
        );
    }
    let truth = twin::simulate(&s, s.seed);
    for k in 1..=FORGED {
        let mut m = SampleMsg::from_observation(&s.name, &truth[k as usize - 1][0]);
        m.value.re *= 10.0;
        m.value.im *= 10.0;
        within(5, "forged put", forged_drone1.put(&m)).await.unwrap();
        m.receiver = "intruder".into();
        within(5, "forged put", own.put(&m)).await.unwrap();
        within(5, "forged put", fake_estimates.put(&m)).await.unwrap();
    }

    // Then the listed receiver.
    let c = tls_config(
        "tls-receiver.json5",
        Role::Connector,
        &pki.issue("drone1"),
        &[],
        std::slice::from_ref(&daemon_ep),
        acl,
    );
    let rx_session = open("drone1 session", c).await;
    let mut cfg = ReceiverConfig::new(s.clone(), "drone1");
    cfg.rate_hz = Some(100.0);
    cfg.truth = TruthPolicy::Never;
    cfg.wait_for_subscriber = Duration::from_secs(10);
    let rx = tokio::spawn(receiver::run(rx_session, cfg, token.clone()));

    let mut watched = Vec::new();
    loop {
        let r = within(20, "next estimate", sub.recv())
            .await
            .expect("watcher session closed");
        let last = r.encoding == BINCODE_ENCODING && r.decode::<EstimateMsg>().is_ok_and(|e| e.seq == u64::from(STEPS));
        watched.push(r);
        if last {
            break;
        }
    }
    let report = within(10, "drone1 ends", rx)
        .await
        .expect("receiver task")
        .expect("receiver run");
    assert_eq!(report.published, STEPS);
    token.cancel();
    let daemon = within(10, "daemon stops", daemon)
        .await
        .expect("daemon task")
        .expect("daemon run");
    within(10, "intruder closes", transport::close(intruder)).await;
    within(10, "watcher closes", transport::close(watcher)).await;
    Outcome { daemon, watched }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn only_listed_receivers_samples_reach_the_filter_and_only_the_daemons_estimates_the_watcher() {
    let out = run_deployment(true).await;
    let c = &out.daemon.counters;
    // Every sample that reached the daemon is one of drone1's own: the
    // 2 x FORGED forged ones were dropped by the daemon's access control.
    assert_eq!(c.received, u64::from(STEPS), "{c:?}");
    assert_eq!(c.assimilated, u64::from(STEPS), "{c:?}");
    assert_eq!(c.rejected_total(), 0, "{c:?}");
    // The watcher saw the daemon's estimates and nothing else.
    assert_eq!(
        out.watched.len(),
        STEPS as usize,
        "forged estimates reached the watcher"
    );
    for (k, r) in out.watched.iter().enumerate() {
        assert_eq!(r.encoding, BINCODE_ENCODING, "payload {k} is not the daemon's");
        let e: EstimateMsg = r.decode().expect("an estimate");
        assert_eq!(e.seq, k as u64 + 1);
        assert_eq!(e.receivers, vec!["drone1"]);
        assert_eq!(e.samples_tick, 1);
        assert_eq!(e.samples_total, k as u64 + 1);
    }
}

/// The control: the same deployment without access control lets the
/// intruder in, so the test above is about the rules, not the topology.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn without_access_control_the_intruder_reaches_the_daemon_and_the_watcher() {
    let out = run_deployment(false).await;
    let c = &out.daemon.counters;
    // all 2 x FORGED forged samples reach the daemon; the ones under
    // drone1's key arrive first and are taken for drone1's (whose own then
    // count as duplicates)
    assert_eq!(
        c.received,
        u64::from(STEPS) + 2 * FORGED,
        "the forged samples did not all reach the daemon: {c:?}"
    );
    let forged = out.watched.iter().filter(|r| r.encoding == JSON_ENCODING).count();
    assert_eq!(
        forged as u64, FORGED,
        "the forged estimates did not all reach the watcher"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn only_peers_with_a_certificate_of_the_ca_get_a_link() {
    let pki = Pki::new("emloc");
    let rogue = Pki::new("rogue");
    let ep = tls_endpoint();
    let port = ep.rsplit(':').next().unwrap().to_string();
    let listener = tls_config(
        "tls-daemon.json5",
        Role::Listener,
        &pki.issue(DAEMON_COMMON_NAME),
        std::slice::from_ref(&ep),
        &[],
        true,
    );
    let daemon = open("daemon session", listener).await;

    let peer = |files: &TlsFiles| {
        tls_config(
            "tls-receiver.json5",
            Role::Connector,
            files,
            &[],
            std::slice::from_ref(&ep),
            true,
        )
    };
    // plain TCP to the TLS port
    let plain = ZenohOptions::loopback(&format!("tcp/127.0.0.1:{port}"));
    let plain = transport::build_config(&plain, Role::Connector).unwrap();
    // TLS that trusts the CA but presents no certificate
    let mut anonymous = peer(&pki.issue("anonymous"));
    anonymous
        .insert_json5("transport/link/tls/enable_mtls", "false")
        .unwrap();
    // a certificate named like a listed receiver, from another CA
    let mut foreign = peer(&rogue.issue("drone1"));
    foreign
        .insert_json5(
            "transport/link/tls/root_ca_certificate",
            &serde_json::to_string(&pki.ca_path).unwrap(),
        )
        .unwrap();

    let token = CancellationToken::new();
    let refused = [
        ("plain TCP", open("plain TCP", plain).await),
        ("no client certificate", open("no client certificate", anonymous).await),
        ("foreign CA", open("foreign CA", foreign).await),
    ];
    let two_s = Duration::from_secs(2);
    let linked = within(10, "refused peers wait", async {
        let (a, b, c) = tokio::join!(
            transport::wait_for_peer(&refused[0].1, two_s, &token),
            transport::wait_for_peer(&refused[1].1, two_s, &token),
            transport::wait_for_peer(&refused[2].1, two_s, &token),
        );
        [a, b, c]
    })
    .await;
    for ((what, _), linked) in refused.iter().zip(linked) {
        assert!(!linked, "a {what} peer got a link to the TLS listener");
    }
    assert_eq!(within(5, "daemon peers", peers(&daemon)).await, 0);

    // the positive control: a listed receiver's certificate links at once
    let good = open("drone1 session", peer(&pki.issue("drone1"))).await;
    assert!(
        within(
            10,
            "drone1 links",
            transport::wait_for_peer(&good, Duration::from_secs(5), &token)
        )
        .await,
        "a certificate of the CA did not get a link"
    );
    assert_eq!(within(5, "daemon peers", peers(&daemon)).await, 1);
    for (what, s) in refused {
        within(10, what, transport::close(s)).await;
    }
    within(10, "drone1 closes", transport::close(good)).await;
    within(10, "daemon closes", transport::close(daemon)).await;
}

/// The daemon tokens a standby sees over mutual TLS, with (`acl`) or
/// without the shipped daemon rules on the standby: the primary (CN
/// `emloc-daemon`) declares `.../daemon/primary/p1`, an intruder (a
/// certificate of the CA, CN `intruder`, no rules of its own) declares
/// `.../daemon/primary/0` (it would hold the standby back forever) and
/// `.../daemon/standby/0` (it would win the election). Returns what the
/// standby's liveliness subscriber and a liveliness `get` saw while all
/// three lived, and whether the primary's token went when its session
/// closed.
async fn daemon_tokens_seen(acl: bool) -> (Vec<String>, Vec<String>, bool) {
    let topics = Topics::new("paper").unwrap();
    let pki = Pki::new("emloc");
    let (primary_ep, standby_ep) = (tls_endpoint(), tls_endpoint());
    let primary_cfg = tls_config(
        "tls-daemon.json5",
        Role::Listener,
        &pki.issue(DAEMON_COMMON_NAME),
        std::slice::from_ref(&primary_ep),
        &[],
        acl,
    );
    let primary = open("primary session", primary_cfg).await;
    let standby_cfg = tls_config(
        "tls-daemon.json5",
        Role::Listener,
        &pki.issue(DAEMON_COMMON_NAME),
        std::slice::from_ref(&standby_ep),
        std::slice::from_ref(&primary_ep),
        acl,
    );
    let standby = open("standby session", standby_cfg).await;
    let watch = within(
        10,
        "liveliness subscriber",
        transport::watch_liveliness(&standby, topics.daemon_tokens()),
    )
    .await
    .unwrap();
    let intruder_cfg = tls_config(
        "tls-receiver.json5",
        Role::Connector,
        &pki.issue("intruder"),
        &[],
        std::slice::from_ref(&standby_ep),
        false,
    );
    let intruder = open("intruder session", intruder_cfg).await;
    wait_for_peers(&standby, 2, "the standby links to the primary and the intruder").await;
    let key = |role, id| topics.daemon_token(role, id).unwrap();
    let _p1 = transport::declare_token(&primary, key(FailoverRole::Primary, "p1"))
        .await
        .unwrap();
    let _forged = [
        transport::declare_token(&intruder, key(FailoverRole::Primary, "0"))
            .await
            .unwrap(),
        transport::declare_token(&intruder, key(FailoverRole::Standby, "0"))
            .await
            .unwrap(),
    ];
    // what arrives within a second
    let mut seen = Vec::new();
    let until = tokio::time::Instant::now() + Duration::from_secs(1);
    while let Ok(Some(change)) = tokio::time::timeout_at(until, watch.recv()).await {
        if change.alive {
            seen.push(change.key);
        }
    }
    seen.sort();
    let listed = within(
        10,
        "liveliness get",
        transport::live_tokens(&standby, topics.daemon_tokens(), Duration::from_secs(1)),
    )
    .await
    .unwrap();
    within(10, "close", transport::close(primary)).await;
    let gone = within(10, "the primary's token goes", async {
        while let Some(change) = watch.recv().await {
            if change.key == key(FailoverRole::Primary, "p1") && !change.alive {
                return true;
            }
        }
        false
    })
    .await;
    for s in [intruder, standby] {
        within(10, "close", transport::close(s)).await;
    }
    (seen, listed, gone)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_daemons_liveliness_tokens_reach_a_standby() {
    let p1 = "emloc/v1/paper/daemon/primary/p1".to_string();
    let (seen, listed, gone) = daemon_tokens_seen(true).await;
    assert_eq!(seen, std::slice::from_ref(&p1), "the standby's subscriber");
    assert_eq!(listed, std::slice::from_ref(&p1), "a liveliness get at the standby");
    assert!(gone, "the primary's token went with its session");
    // the control: without the rules the intruder's tokens get through,
    // so it is the rules that stop them, not the topology
    let (seen, _, _) = daemon_tokens_seen(false).await;
    assert!(seen.contains(&p1), "{seen:?}");
    assert!(
        seen.contains(&"emloc/v1/paper/daemon/primary/0".to_string()),
        "{seen:?}"
    );
}

/// A declaration of `name` (the paper scenario under that name) from
/// `session`: the replies within `secs`.
async fn declare(session: &Session, name: &str, secs: u64) -> Vec<Result<Received, Received>> {
    let mut s = Scenario::paper();
    s.name = name.into();
    let key = Topics::new(name).unwrap().declare();
    within(
        secs + 10,
        "declare",
        transport::query(
            session,
            key,
            s.to_toml_string().into_bytes(),
            "application/toml",
            Duration::from_secs(secs),
        ),
    )
    .await
    .expect("the query is sent")
}

/// Declarations of the deployment of [`declare_deployment`]: how many
/// replies each peer's declaration got, and the scenarios that run.
struct Declared {
    drone1: usize,
    intruder: usize,
    admin: Vec<Result<Received, Received>>,
    scenarios: Vec<String>,
}

/// The daemon (with `acl` or without its access control), drone1 and the
/// admin with the shipped rules, an intruder without: each declares a
/// scenario of its own.
async fn declare_deployment(acl: bool) -> Declared {
    let pki = Pki::new("emloc");
    let ep = tls_endpoint();
    let token = CancellationToken::new();
    let c = tls_config(
        "tls-daemon.json5",
        Role::Listener,
        &pki.issue(DAEMON_COMMON_NAME),
        std::slice::from_ref(&ep),
        &[],
        acl,
    );
    let session = open("daemon session", c).await;
    let pool = PoolConfig {
        filter_threads: 1,
        ..PoolConfig::default()
    };
    let d = Daemon::new(session, pool, 8, token.clone()).await.unwrap();
    d.add_scenario(DaemonConfig::new(one_receiver_scenario()))
        .await
        .unwrap();
    d.accept_declarations(DeclareConfig::default()).await.unwrap();

    let peer = |file: &str, cn: &str, acl: bool| {
        tls_config(
            file,
            Role::Connector,
            &pki.issue(cn),
            &[],
            std::slice::from_ref(&ep),
            acl,
        )
    };
    let drone1 = open("drone1 session", peer("tls-receiver.json5", "drone1", true)).await;
    let intruder = open("intruder session", peer("tls-receiver.json5", "intruder", false)).await;
    let admin = open("admin session", peer("tls-admin.json5", ADMIN_COMMON_NAME, true)).await;
    for (s, what) in [(&drone1, "drone1"), (&intruder, "intruder"), (&admin, "admin")] {
        wait_for_peers(s, 1, what).await;
    }
    // the declare queryable's declaration reaches every peer
    tokio::time::sleep(Duration::from_millis(500)).await;
    let out = Declared {
        drone1: declare(&drone1, "by-drone1", 3).await.len(),
        intruder: declare(&intruder, "by-intruder", 3).await.len(),
        admin: declare(&admin, "by-admin", 10).await,
        scenarios: d.scenarios().await,
    };
    token.cancel();
    let reports = within(30, "daemon stops", d.wait()).await;
    assert_eq!(reports.len(), out.scenarios.len());
    for (s, what) in [(drone1, "drone1"), (intruder, "intruder"), (admin, "admin")] {
        within(10, what, transport::close(s)).await;
    }
    out
}

/// Who may declare scenarios: with the shipped rules the daemon takes a
/// declaration from the admin (CN `emloc-admin`, `tls-admin.json5`) and
/// from nobody else: not from a listed receiver (whose own rules do not
/// even send it), not from an intruder without rules of its own (the
/// daemon's drop it).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn only_an_admin_may_declare_a_scenario() {
    let out = declare_deployment(true).await;
    assert_eq!(out.drone1, 0, "a receiver's declaration was answered");
    assert_eq!(out.intruder, 0, "an intruder's declaration was answered");
    assert_eq!(out.admin.len(), 1, "the admin's declaration is answered");
    let reply: DeclaredMsg = out.admin[0]
        .as_ref()
        .expect("accepted")
        .decode()
        .expect("a declared message");
    assert!(reply.created);
    assert_eq!(reply.scenario, "by-admin");
    assert_eq!(
        out.scenarios,
        ["by-admin", "paper"],
        "only the admin's scenario started"
    );
}

/// The control: without the daemon's access control the intruder's
/// declaration is taken (drone1's own rules still keep it from sending).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn without_access_control_anyone_may_declare() {
    let out = declare_deployment(false).await;
    assert_eq!(out.intruder, 1, "the intruder's declaration was not answered");
    assert_eq!(out.drone1, 0, "drone1's own rules send no declaration");
    assert_eq!(out.admin.len(), 1);
    assert_eq!(out.scenarios, ["by-admin", "by-intruder", "paper"]);
}
