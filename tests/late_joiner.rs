//! A client that joins mid-run gets the last estimate at once, with a
//! plain zenoh `get` on `emloc/v1/<scenario>/estimate` (or on every
//! scenario's, `emloc/v1/*/estimate`): the daemon answers with the last
//! estimate it published, the same message a subscriber got, in the
//! daemon's encoding. Before the first estimate there is no reply.

mod common;

use std::time::Duration;

use common::{free_endpoint, within};
use emloc::model::scenario::Scenario;
use emloc::model::simulate::SimulatedReceiver;
use emloc::service::daemon::{self, DaemonConfig};
use emloc::service::keys::{self, Topics};
use emloc::service::transport::{self, Role, ZenohOptions};
use emloc::service::wire::{EstimateMsg, Format, SampleMsg};
use tokio_util::sync::CancellationToken;

const STEPS: u32 = 6;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_late_joiner_gets_the_last_estimate_with_a_plain_get() {
    let mut s = Scenario::paper();
    s.name = "late".into();
    let opts = ZenohOptions::loopback(&free_endpoint());
    let token = CancellationToken::new();
    let daemon_session = within(10, "daemon session", transport::open(&opts, Role::Listener))
        .await
        .unwrap();
    let daemon = tokio::spawn(daemon::run(daemon_session, DaemonConfig::new(s.clone()), token.clone()));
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
    let report = within(30, "daemon stops", daemon).await.unwrap().unwrap();
    assert_eq!(report.estimates, u64::from(STEPS));
    for c in [late, sender, early] {
        within(10, "close", transport::close(c)).await;
    }
}
