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
//! A zenoh JSON5 file (`config/zenoh/*.json5`) replaces these defaults;
//! `--mode`, `--connect` and `--listen` override the file only when given.
//!
//! Publishers block on congestion (`CongestionControl::Block`: no silent
//! loss; zenoh closes a link that stays blocked for its 5 s timeout) and are
//! express (no batching delay). Every put carries its zenoh encoding
//! ([`wire::Format::encoding`]); subscribers decode by the encoding they
//! receive.

use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;
use zenoh::bytes::Encoding;
use zenoh::handlers::FifoChannelHandler;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

use crate::wire::{self, Format, Message, WireError};

/// The session type the library's entry points take.
pub use zenoh::Session;

/// Where the daemon listens by default (and the others connect): loopback.
/// Not zenoh's 7447, so that a local `zenohd` does not collide with it.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7448";

/// Capacity of a subscriber's queue, samples. When it is full zenoh waits,
/// and with blocking publishers the back-pressure reaches the senders.
pub const SUBSCRIBER_QUEUE: usize = 1024;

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
    Key(#[from] crate::keys::KeyError),
}

fn zerr(e: zenoh::Error) -> TransportError {
    TransportError::Zenoh(e.to_string().replace('\n', " "))
}

/// zenoh's session modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Talks to other peers directly (the default).
    #[default]
    Peer,
    /// Talks through one router (`zenohd`): for several hosts.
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

/// `tcp/127.0.0.1:<port>`.
pub fn loopback_endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

fn json_list(v: &[String]) -> String {
    serde_json::to_string(v).expect("a list of strings serialises")
}

fn insert(config: &mut zenoh::Config, key: &str, value: &str) -> Result<(), TransportError> {
    config
        .insert_json5(key, value)
        .map_err(|e| TransportError::Config(format!("{key} = {value}: {e}")))
}

/// Build the zenoh configuration of a process in `role`.
///
/// Without a file: mode (default peer), multicast scouting off, gossip on
/// (it only travels over existing links), fast connect retries, and
/// loopback endpoints by role: a listener listens on `opts.listen` (default
/// [`DEFAULT_ENDPOINT`]) and connects to `opts.connect` only if given; a
/// connector connects to `opts.connect` (default [`DEFAULT_ENDPOINT`]) and
/// listens on `opts.listen` (default `tcp/127.0.0.1:0` in peer mode,
/// nothing in client mode). With a file: the file, then the flags that are
/// given.
///
/// `role` picks which of `opts.connect` / `opts.listen` apply: a listener
/// ignores `connect` unless it is not also its `listen` (so one
/// [`ZenohOptions::loopback`] serves both sides).
///
/// # Errors
/// [`TransportError::ConfigFile`] for an unreadable or invalid file,
/// [`TransportError::Config`] for an endpoint zenoh refuses.
pub fn build_config(opts: &ZenohOptions, role: Role) -> Result<zenoh::Config, TransportError> {
    let (listen, connect) = endpoints(opts, role);
    let mut c = match &opts.config_file {
        Some(path) => {
            let mut c = zenoh::Config::from_file(path).map_err(|e| TransportError::ConfigFile {
                path: path.display().to_string(),
                message: e.to_string().replace('\n', " "),
            })?;
            if let Some(m) = opts.mode {
                insert(&mut c, "mode", &format!("{:?}", m.as_str()))?;
            }
            if !opts.listen.is_empty() {
                insert(&mut c, "listen/endpoints", &json_list(&listen))?;
            }
            if !opts.connect.is_empty() {
                insert(&mut c, "connect/endpoints", &json_list(&connect))?;
            }
            return Ok(c);
        }
        None => zenoh::Config::default(),
    };
    let mode = opts.mode.unwrap_or_default();
    insert(&mut c, "mode", &format!("{:?}", mode.as_str()))?;
    insert(&mut c, "scouting/multicast/enabled", "false")?;
    insert(&mut c, "scouting/delay", "50")?;
    insert(
        &mut c,
        "connect/retry",
        "{ period_init_ms: 50, period_max_ms: 500, period_increase_factor: 1.5 }",
    )?;
    insert(&mut c, "listen/endpoints", &json_list(&listen))?;
    insert(&mut c, "connect/endpoints", &json_list(&connect))?;
    Ok(c)
}

/// The (listen, connect) endpoints of `role` under `opts`, without a file.
fn endpoints(opts: &ZenohOptions, role: Role) -> (Vec<String>, Vec<String>) {
    let mode = opts.mode.unwrap_or_default();
    match role {
        Role::Listener => {
            let listen = if mode == Mode::Client {
                Vec::new()
            } else if opts.listen.is_empty() {
                vec![DEFAULT_ENDPOINT.to_string()]
            } else {
                opts.listen.clone()
            };
            let connect: Vec<String> = opts.connect.iter().filter(|e| !listen.contains(e)).cloned().collect();
            let connect = if mode == Mode::Client && connect.is_empty() {
                vec![DEFAULT_ENDPOINT.to_string()]
            } else {
                connect
            };
            (listen, connect)
        }
        Role::Connector => {
            let connect = if opts.connect.is_empty() {
                vec![DEFAULT_ENDPOINT.to_string()]
            } else {
                opts.connect.clone()
            };
            let listen: Vec<String> = match mode {
                Mode::Client => Vec::new(),
                _ if opts.listen.is_empty() || opts.listen == connect => vec!["tcp/127.0.0.1:0".to_string()],
                _ => opts.listen.clone(),
            };
            (listen, connect)
        }
    }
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

/// A publisher of one key, one wire format.
pub struct Publisher {
    inner: zenoh::pubsub::Publisher<'static>,
    format: Format,
    key: String,
}

/// Declare a publisher on `key`: blocking congestion control, express,
/// `format`'s encoding.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn publisher(session: &Session, key: String, format: Format) -> Result<Publisher, TransportError> {
    let inner = session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Block)
        .express(true)
        .encoding(Encoding::from(format.encoding()))
        .await
        .map_err(zerr)?;
    Ok(Publisher { inner, format, key })
}

impl Publisher {
    pub fn key(&self) -> &str {
        &self.key
    }

    pub fn format(&self) -> Format {
        self.format
    }

    /// Encode `msg` and put it, with its encoding.
    ///
    /// # Errors
    /// [`TransportError::Wire`] when the message cannot be encoded (e.g. a
    /// NaN), [`TransportError::Zenoh`] when the session is closed.
    pub async fn put<M: Message>(&self, msg: &M) -> Result<(), TransportError> {
        let bytes = wire::encode(msg, self.format)?;
        self.inner
            .put(bytes)
            .encoding(Encoding::from(self.format.encoding()))
            .await
            .map_err(zerr)
    }

    /// Put raw bytes with the encoding string `encoding`, unchecked: for
    /// tests and tools that must send what a faulty or hostile publisher
    /// would (the daemon's validation is what they exercise).
    ///
    /// # Errors
    /// [`TransportError::Zenoh`] when the session is closed.
    pub async fn put_raw(&self, bytes: Vec<u8>, encoding: &str) -> Result<(), TransportError> {
        self.inner
            .put(bytes)
            .encoding(Encoding::from(encoding.to_string()))
            .await
            .map_err(zerr)
    }

    /// Whether a subscriber anywhere matches this publisher's key.
    ///
    /// # Errors
    /// [`TransportError::Zenoh`] when the session is closed.
    pub async fn has_subscribers(&self) -> Result<bool, TransportError> {
        Ok(self.inner.matching_status().await.map_err(zerr)?.matching())
    }

    /// Wait until a subscriber matches (checked every 10 ms), at most
    /// `timeout`; `Ok(false)` on timeout or cancellation. Puts made before
    /// a subscriber is known are lost, so publishers call this first.
    ///
    /// # Errors
    /// [`TransportError::Zenoh`] when the session is closed.
    pub async fn wait_for_subscribers(
        &self,
        timeout: Duration,
        token: &CancellationToken,
    ) -> Result<bool, TransportError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            if self.has_subscribers().await? {
                return Ok(true);
            }
            if tokio::time::Instant::now() >= deadline {
                return Ok(false);
            }
            tokio::select! {
                _ = token.cancelled() => return Ok(false),
                _ = tokio::time::sleep(Duration::from_millis(10)) => {}
            }
        }
    }
}

/// One received payload: its key, its encoding string and its bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Received {
    pub key: String,
    pub encoding: String,
    pub payload: Vec<u8>,
}

impl Received {
    /// The payload's format, from its encoding.
    ///
    /// # Errors
    /// [`WireError::UnknownEncoding`].
    pub fn format(&self) -> Result<Format, WireError> {
        Format::from_encoding(&self.encoding)
    }

    /// Decode the payload by its encoding.
    ///
    /// # Errors
    /// Any [`WireError`].
    pub fn decode<M: Message>(&self) -> Result<M, WireError> {
        wire::decode(&self.payload, self.format()?)
    }
}

impl From<Sample> for Received {
    fn from(s: Sample) -> Self {
        Self {
            key: s.key_expr().as_str().to_string(),
            encoding: s.encoding().to_string(),
            payload: s.payload().to_bytes().into_owned(),
        }
    }
}

/// A subscriber; keep it alive as long as samples are wanted (dropping it
/// undeclares it).
pub struct Subscriber {
    inner: zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>,
}

/// Declare a subscriber on the key expression `key` (wildcards allowed).
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key expression or a closed
/// session.
pub async fn subscribe(session: &Session, key: String) -> Result<Subscriber, TransportError> {
    let inner = session
        .declare_subscriber(key)
        .with(zenoh::handlers::FifoChannel::new(SUBSCRIBER_QUEUE))
        .await
        .map_err(zerr)?;
    Ok(Subscriber { inner })
}

impl Subscriber {
    /// The next payload; `None` once the session is closed.
    pub async fn recv(&self) -> Option<Received> {
        self.inner.recv_async().await.ok().map(Received::from)
    }
}

/// A queryable: answers `get`s on one key expression; keep it alive as
/// long as queries should be answered (dropping it undeclares it).
pub struct Queryable {
    inner: zenoh::query::Queryable<FifoChannelHandler<zenoh::query::Query>>,
    key: String,
}

/// Declare a queryable on `key`.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn queryable(session: &Session, key: String) -> Result<Queryable, TransportError> {
    let inner = session
        .declare_queryable(key.clone())
        .with(zenoh::handlers::FifoChannel::new(64))
        .await
        .map_err(zerr)?;
    Ok(Queryable { inner, key })
}

impl Queryable {
    pub fn key(&self) -> &str {
        &self.key
    }

    /// The next query; `None` once the session is closed.
    pub async fn recv(&self) -> Option<Request> {
        self.inner.recv_async().await.ok().map(|inner| Request { inner })
    }
}

/// One query to answer.
pub struct Request {
    inner: zenoh::query::Query,
}

impl Request {
    /// The key expression asked for.
    pub fn key(&self) -> &str {
        self.inner.key_expr().as_str()
    }

    /// Reply with `msg` on `key`, encoded in `format`, with its encoding.
    ///
    /// # Errors
    /// [`TransportError::Wire`] when the message cannot be encoded,
    /// [`TransportError::Zenoh`] when the reply cannot be sent.
    pub async fn reply<M: Message>(&self, key: &str, msg: &M, format: Format) -> Result<(), TransportError> {
        let bytes = wire::encode(msg, format)?;
        self.inner
            .reply(key.to_string(), bytes)
            .encoding(Encoding::from(format.encoding()))
            .await
            .map_err(zerr)
    }
}

/// Query `key` and collect the replies that arrive within `timeout`
/// (error replies are skipped).
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn get(session: &Session, key: String, timeout: Duration) -> Result<Vec<Received>, TransportError> {
    let replies = session.get(key).timeout(timeout).await.map_err(zerr)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.into_result() {
            out.push(Received::from(sample));
        }
    }
    Ok(out)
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
