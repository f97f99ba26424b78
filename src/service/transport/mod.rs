//! The zenoh transport: session set-up, publishers and subscribers of wire
//! messages. The only module that imports zenoh.
//!
//! Defaults (no zenoh file given): peer mode, multicast scouting off, and
//! explicit loopback endpoints: the daemon ([`Role::Listener`]) listens on
//! [`DEFAULT_ENDPOINT`], everything else ([`Role::Connector`]) connects to
//! it and listens on an ephemeral loopback port only (so that peers that
//! learn of each other by gossip can connect directly: a peer does not
//! forward other peers' data). Nothing listens on another interface.
//! zenoh's own defaults would listen on every interface and multicast, so
//! `listen/endpoints` and `scouting/multicast/enabled` are always written.
//!
//! Connect retries start at 50 ms and `scouting/delay` is 50 ms, so a
//! receiver started before its daemon connects within ~0.5 s of the
//! daemon's start instead of seconds later.
//!
//! Batches are at most [`BATCH_SIZE`] bytes (zenoh's default is 64 KiB;
//! links use the smaller of the two sides'). A received sample holds on to
//! the whole receive buffer of its batch until it is dropped, so a daemon
//! that falls behind, with [`SUBSCRIBER_QUEUE`] samples waiting, held
//! ~64 MB of buffers with zenoh's size and holds ~10 MB with this one
//! (`emloc loadtest --mode max-rate`); emloc's messages are a few hundred
//! bytes, and larger ones are fragmented.
//!
//! A router (`emloc router`, [`Role::Router`]) gets the same defaults in
//! router mode: it listens on [`DEFAULT_ROUTER_ENDPOINT`] (loopback) unless
//! told otherwise and connects to the other routers of a mesh, retrying
//! forever in the background (zenoh's default for routers) with the same
//! fast retry, so a mesh forms whatever order its routers start in.
//!
//! A zenoh JSON5 file (`config/zenoh/*.json5`) replaces these defaults;
//! `--mode`, `--connect` and `--listen` override the file only when given.
//!
//! A mutual-TLS deployment (docs/SECURITY.md, `config/zenoh/tls-*.json5`)
//! adds [`apply_tls`] and the access-control rules of [`PublishPolicy`]:
//! only listed receivers may publish samples, each under its own id, and
//! only the daemon's estimates and health are accepted by the others.
//!
//! Sample publishers block on congestion (`CongestionControl::Block`: no
//! silent loss; zenoh closes a link that stays blocked for its 5 s
//! timeout); the daemon's estimates and health drop on a congested link
//! only ([`Congestion::Drop`]), so a stalled viewer holds back no one.
//! Publishers are express (no batching delay). Every put carries its zenoh encoding
//! ([`wire::Format::encoding`]); subscribers decode by the encoding they
//! receive.
//!
//! The rooms: [`config`] (the configuration of each role and its
//! endpoints), [`pubsub`] (publishers, subscribers), [`liveliness`]
//! (tokens and their watch), [`query`] (queryables and `get`s), [`access`]
//! (mutual TLS and access control); the session's opening and closing here.

use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;
use zenoh::bytes::Encoding;
use zenoh::handlers::FifoChannelHandler;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Sample;

use crate::service::keys;
use crate::service::wire::{self, Format, Message, WireError};

/// The session type the library's entry points take.
pub use zenoh::Session;

/// Where the daemon listens by default (and the others connect): loopback.
/// Not zenoh's 7447, so that a local `zenohd` does not collide with it.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7448";

/// Where `emloc router` listens by default: zenoh's usual router port, on
/// loopback (the daemon's [`DEFAULT_ENDPOINT`] is one above it).
pub const DEFAULT_ROUTER_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Largest zenoh batch, bytes (see the module docs).
pub const BATCH_SIZE: u16 = 8192;

/// Capacity of a subscriber's queue, samples. When it is full zenoh waits,
/// and with blocking publishers the back-pressure reaches the senders.
pub const SUBSCRIBER_QUEUE: usize = 1024;

/// How long a droppable message waits for room on a congested link, us
/// (zenoh's default; the data queues hold 16 batches, not 2).
pub const DROP_WAIT_US: u32 = 1000;
/// The same for a fragmented droppable message (a large cloud), us.
pub const DROP_WAIT_FRAGMENTS_US: u32 = 2000;

/// Capacity of a queryable's queue, queries.
pub const QUERY_QUEUE: usize = 256;

/// A session or a declaration failed.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("zenoh configuration: {0}")]
    Config(String),
    #[error("cannot read zenoh configuration {path}: {message}")]
    ConfigFile { path: String, message: String },
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error(transparent)]
    Key(#[from] crate::service::keys::KeyError),
}

fn zerr(e: zenoh::Error) -> TransportError {
    TransportError::Zenoh(zenoh_message(&e.to_string()))
}

/// zenoh's session modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Talks to other peers directly (the default).
    #[default]
    Peer,
    /// Talks through one router (`emloc router`, or `zenohd`): for several hosts.
    Client,
    /// Is a router itself.
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "peer" => Ok(Mode::Peer),
            "client" => Ok(Mode::Client),
            "router" => Ok(Mode::Router),
            _ => Err(format!("unknown zenoh mode {s:?} (peer, client or router)")),
        }
    }
}

/// Which default endpoints a process gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Listens on [`DEFAULT_ENDPOINT`] (the daemon).
    Listener,
    /// Connects to [`DEFAULT_ENDPOINT`] (receivers, watchers).
    Connector,
    /// A zenoh router (`emloc router`): router mode whatever `mode` says,
    /// listens on [`DEFAULT_ROUTER_ENDPOINT`] unless `listen` is given,
    /// connects to `connect` (the other routers of a mesh) only.
    Router,
}

/// The network options of a process (the `--mode`, `--connect`,
/// `--listen` and `--zenoh-config` flags).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ZenohOptions {
    pub mode: Option<Mode>,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7448`.
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// A zenoh JSON5 configuration that replaces the defaults.
    pub config_file: Option<PathBuf>,
}

impl ZenohOptions {
    /// Options that connect to (or, for a listener, listen on) `endpoint`.
    pub fn loopback(endpoint: &str) -> Self {
        Self {
            mode: Some(Mode::Peer),
            connect: vec![endpoint.to_string()],
            listen: vec![endpoint.to_string()],
            config_file: None,
        }
    }
}

mod access;
mod config;
mod liveliness;
mod pubsub;
mod query;

pub use access::*;
pub use config::*;
use config::{insert, zenoh_message};
pub use liveliness::*;
pub use pubsub::*;
pub use query::*;

/// The zenoh ids of the routers and peers a session has a link with now,
/// in text, sorted; clients are not listed (zenoh's stable API does not
/// name them).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Neighbours {
    pub routers: Vec<String>,
    pub peers: Vec<String>,
}

/// The routers and peers `session` is linked to now (a cheap local look-up:
/// poll it).
pub async fn neighbours(session: &Session) -> Neighbours {
    let mut routers: Vec<String> = session.info().routers_zid().await.map(|z| z.to_string()).collect();
    let mut peers: Vec<String> = session.info().peers_zid().await.map(|z| z.to_string()).collect();
    routers.sort();
    peers.sort();
    Neighbours { routers, peers }
}

/// Open a session for `role`. A peer returns at once and connects in the
/// background (retrying); a client fails if its router is unreachable.
///
/// # Errors
/// [`TransportError`] when the configuration is bad or zenoh cannot start.
pub async fn open(opts: &ZenohOptions, role: Role) -> Result<Session, TransportError> {
    let config = build_config(opts, role)?;
    zenoh::open(config).await.map_err(zerr)
}

/// Open a session with a configuration already built (e.g. by
/// [`build_config`] and then [`apply_tls`]).
///
/// # Errors
/// [`TransportError::Zenoh`] when zenoh refuses the configuration (a
/// missing certificate, a listener it cannot bind, ...).
pub async fn open_config(config: zenoh::Config) -> Result<Session, TransportError> {
    zenoh::open(config).await.map_err(zerr)
}

/// Close a session, logging (not returning) a failure: used on the way
/// out of every entry point.
pub async fn close(session: Session) {
    if let Err(e) = session.close().await {
        tracing::warn!(reason = %e, "closing the zenoh session failed");
    }
}

/// Wait until the session is connected to at least one peer or router (at
/// most `timeout`), then a little longer for declarations to travel, so
/// that what is published next reaches this session's subscribers.
/// Returns whether a peer was found.
pub async fn wait_for_peer(session: &Session, timeout: Duration, token: &CancellationToken) -> bool {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let peers = session.info().peers_zid().await.count() + session.info().routers_zid().await.count();
        if peers > 0 {
            tokio::time::sleep(Duration::from_millis(200)).await;
            return true;
        }
        if tokio::time::Instant::now() >= deadline || token.is_cancelled() {
            return false;
        }
        tokio::select! {
            _ = token.cancelled() => return false,
            _ = tokio::time::sleep(Duration::from_millis(20)) => {}
        }
    }
}

/// The session's zenoh id, as lowercase hex (at most 32 characters, one
/// key chunk): the default id of a daemon in failover, what health says
/// serves a scenario, what a router prints.
pub fn session_id(session: &Session) -> String {
    session.zid().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(c: &zenoh::Config, key: &str) -> serde_json::Value {
        serde_json::from_str(&c.get_json(key).unwrap()).unwrap()
    }

    #[test]
    fn defaults_are_loopback_peers_without_multicast() {
        let c = build_config(&ZenohOptions::default(), Role::Listener).unwrap();
        assert_eq!(get(&c, "mode"), "peer");
        assert_eq!(get(&c, "scouting/multicast/enabled"), false);
        assert_eq!(get(&c, "listen/endpoints"), serde_json::json!([DEFAULT_ENDPOINT]));
        assert_eq!(get(&c, "connect/endpoints"), serde_json::json!([]));
        let c = build_config(&ZenohOptions::default(), Role::Connector).unwrap();
        assert_eq!(get(&c, "connect/endpoints"), serde_json::json!([DEFAULT_ENDPOINT]));
        assert_eq!(get(&c, "listen/endpoints"), serde_json::json!(["tcp/127.0.0.1:0"]));
        assert_eq!(get(&c, "scouting/delay"), 50);
        assert_eq!(get(&c, "transport/link/tx/batch_size"), BATCH_SIZE);
        let retry = get(&c, "connect/retry").to_string();
        assert!(retry.contains("\"period_init_ms\":50"), "{retry}");
    }

    #[test]
    fn one_loopback_option_serves_both_sides() {
        let o = ZenohOptions::loopback("tcp/127.0.0.1:9999");
        let l = build_config(&o, Role::Listener).unwrap();
        assert_eq!(get(&l, "listen/endpoints"), serde_json::json!(["tcp/127.0.0.1:9999"]));
        assert_eq!(get(&l, "connect/endpoints"), serde_json::json!([]));
        let c = build_config(&o, Role::Connector).unwrap();
        assert_eq!(get(&c, "connect/endpoints"), serde_json::json!(["tcp/127.0.0.1:9999"]));
        assert_eq!(get(&c, "listen/endpoints"), serde_json::json!(["tcp/127.0.0.1:0"]));
    }

    #[test]
    fn client_mode_does_not_listen() {
        let o = ZenohOptions {
            mode: Some(Mode::Client),
            connect: vec!["tcp/router:7447".into()],
            ..Default::default()
        };
        for role in [Role::Listener, Role::Connector] {
            let c = build_config(&o, role).unwrap();
            assert_eq!(get(&c, "mode"), "client");
            assert_eq!(get(&c, "listen/endpoints"), serde_json::json!([]));
            assert_eq!(get(&c, "connect/endpoints"), serde_json::json!(["tcp/router:7447"]));
        }
    }

    #[test]
    fn shipped_zenoh_files_parse_and_flags_override_them() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/zenoh");
        for name in ["peer-loopback.json5", "client-to-router.json5"] {
            let o = ZenohOptions {
                config_file: Some(format!("{dir}/{name}").into()),
                ..Default::default()
            };
            let c = build_config(&o, Role::Connector).unwrap();
            assert_eq!(get(&c, "scouting/multicast/enabled"), false, "{name}");
        }
        let o = ZenohOptions {
            config_file: Some(format!("{dir}/client-to-router.json5").into()),
            connect: vec!["tcp/10.0.0.1:7447".into()],
            ..Default::default()
        };
        let c = build_config(&o, Role::Connector).unwrap();
        assert_eq!(get(&c, "mode"), "client");
        assert_eq!(get(&c, "connect/endpoints"), serde_json::json!(["tcp/10.0.0.1:7447"]));
        let bad = ZenohOptions {
            config_file: Some("/nonexistent/zenoh.json5".into()),
            ..Default::default()
        };
        let e = build_config(&bad, Role::Connector).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/zenoh.json5"), "{e}");
    }

    fn shipped(name: &str) -> zenoh::Config {
        let o = ZenohOptions {
            config_file: Some(format!("{}/config/zenoh/{name}", env!("CARGO_MANIFEST_DIR")).into()),
            ..Default::default()
        };
        build_config(&o, Role::Connector).unwrap()
    }

    fn generated(rules: &serde_json::Value) -> serde_json::Value {
        let mut c = zenoh::Config::default();
        apply_access_control(&mut c, rules).unwrap();
        get(&c, "access_control")
    }

    #[test]
    fn shipped_tls_files_are_the_generated_policy_over_mutual_tls() {
        let policy = PublishPolicy::new(["drone1", "drone2", "drone3", "drone4"]);
        let d = shipped("tls-daemon.json5");
        let r = shipped("tls-receiver.json5");
        assert_eq!(get(&d, "access_control"), generated(&policy.daemon_rules().unwrap()));
        assert_eq!(get(&r, "access_control"), generated(&policy.peer_rules()));
        assert_eq!(
            get(&shipped("tls-admin.json5"), "access_control"),
            generated(&policy.admin_rules())
        );
        // declarations (2), estimates out, health queries in, replies
        // out, declare in, declare replies out, daemon tokens (3), one per
        // receiver (4)
        assert_eq!(get(&d, "access_control")["rules"].as_array().map(Vec::len), Some(13));
        let admins = &get(&d, "access_control")["subjects"];
        assert!(
            admins
                .as_array()
                .unwrap()
                .iter()
                .any(|s| s["cert_common_names"] == serde_json::json!([ADMIN_COMMON_NAME])),
            "{admins}"
        );
        // a receiver's own rules send no declaration
        let peer = get(&r, "access_control");
        assert!(!peer.to_string().contains("emloc/v1/*/declare"), "{peer}");
        assert_eq!(
            get(&r, "access_control")["subjects"][1]["cert_common_names"],
            serde_json::json!([DAEMON_COMMON_NAME])
        );
        assert_eq!(get(&d, "listen/endpoints"), serde_json::json!(["tls/127.0.0.1:7448"]));
        assert_eq!(get(&r, "listen/endpoints"), serde_json::json!([]));
        assert_eq!(get(&r, "connect/endpoints"), serde_json::json!(["tls/127.0.0.1:7448"]));
        for c in [&d, &r] {
            assert_eq!(get(c, "transport/link/protocols"), serde_json::json!(["tls"]));
            assert_eq!(get(c, "transport/link/tls/enable_mtls"), true);
            assert_eq!(get(c, "transport/link/tls/verify_name_on_connect"), true);
            assert_eq!(get(c, "scouting/multicast/enabled"), false);
            assert_eq!(
                get(c, "scouting/gossip/autoconnect"),
                serde_json::json!({ "router": [], "peer": [] })
            );
        }
    }

    #[test]
    fn apply_tls_sets_both_sides_and_tls_only() {
        let mut c = build_config(&ZenohOptions::loopback("tls/127.0.0.1:9"), Role::Listener).unwrap();
        let files = TlsFiles {
            root_ca_certificate: "/x/ca.pem".into(),
            certificate: "/x/cert.pem".into(),
            private_key: "/x/key.pem".into(),
        };
        apply_tls(&mut c, &files).unwrap();
        let tls = get(&c, "transport/link/tls");
        assert_eq!(tls["root_ca_certificate"], "/x/ca.pem");
        for side in ["listen", "connect"] {
            assert_eq!(tls[format!("{side}_certificate")], "/x/cert.pem");
            assert_eq!(tls[format!("{side}_private_key")], "/x/key.pem");
        }
        assert_eq!(tls["enable_mtls"], true);
        assert_eq!(get(&c, "transport/link/protocols"), serde_json::json!(["tls"]));
    }

    #[test]
    fn a_receiver_id_cannot_widen_a_rule() {
        assert!(PublishPolicy::new(["*"]).daemon_rules().is_err());
        assert!(PublishPolicy::new(["a/b"]).daemon_rules().is_err());
        let rules = PublishPolicy::new(["rx-7"]).daemon_rules().unwrap();
        let keys: Vec<&serde_json::Value> = rules["rules"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["id"] == "receiver-rx-7")
            .map(|r| &r["key_exprs"])
            .collect();
        assert_eq!(keys, vec![&serde_json::json!(["emloc/v1/*/rx/rx-7/sample"])]);
    }

    #[test]
    fn a_router_listens_on_loopback_and_is_a_router_whatever_the_mode() {
        let c = build_config(&ZenohOptions::default(), Role::Router).unwrap();
        assert_eq!(get(&c, "mode"), "router");
        assert_eq!(get(&c, "scouting/multicast/enabled"), false);
        assert_eq!(
            get(&c, "listen/endpoints"),
            serde_json::json!([DEFAULT_ROUTER_ENDPOINT])
        );
        assert_eq!(get(&c, "connect/endpoints"), serde_json::json!([]));
        let o = ZenohOptions {
            mode: Some(Mode::Client),
            listen: vec!["tcp/127.0.0.1:9001".into()],
            connect: vec!["tcp/127.0.0.1:9001".into(), "tcp/127.0.0.1:9002".into()],
            config_file: None,
        };
        let c = build_config(&o, Role::Router).unwrap();
        assert_eq!(get(&c, "mode"), "router");
        // its own endpoint is not a neighbour to connect to
        let e = configured_endpoints(&c, Mode::Router);
        assert_eq!(e.listen, vec!["tcp/127.0.0.1:9001"]);
        assert_eq!(e.connect, vec!["tcp/127.0.0.1:9002"]);
        let retry = get(&c, "connect/retry").to_string();
        assert!(retry.contains("\"period_init_ms\":50"), "{retry}");
    }

    #[test]
    fn a_router_file_is_read_in_router_mode() {
        let o = ZenohOptions {
            config_file: Some(format!("{}/config/zenoh/client-to-router.json5", env!("CARGO_MANIFEST_DIR")).into()),
            ..Default::default()
        };
        let c = build_config(&o, Role::Router).unwrap();
        assert_eq!(get(&c, "mode"), "router");
        let e = configured_endpoints(&c, Mode::Router);
        assert_eq!(e.connect, vec!["tcp/127.0.0.1:7447"]);
        assert!(e.listen.is_empty());
    }

    #[test]
    fn zenoh_messages_lose_their_source_paths() {
        let m = "Can not bind tcp/x: [x: in use (os error 98) at /r/zenoh-link-commons/src/tcp.rs:61.] at /r/unicast.rs:338.";
        assert_eq!(zenoh_message(m), "Can not bind tcp/x: [x: in use (os error 98)]");
        assert_eq!(zenoh_message("look at /etc/hosts"), "look at /etc/hosts");
    }

    #[test]
    fn bad_endpoint_is_a_config_error() {
        let o = ZenohOptions {
            connect: vec!["nonsense".into()],
            ..Default::default()
        };
        assert!(matches!(
            build_config(&o, Role::Connector),
            Err(TransportError::Config(_))
        ));
    }
}
