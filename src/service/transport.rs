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

/// `tcp/127.0.0.1:<port>`.
pub fn loopback_endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Ports [`free_loopback_port`] hands out: below the kernel's ephemeral
/// range, so that no outgoing connection of any process takes one between
/// the pick and the listener's bind.
fn reservable_ports() -> std::ops::Range<u16> {
    // the ephemeral range starts at 32768 by default (Linux); read it when
    // the kernel says
    let ephemeral_start = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|t| t.split_whitespace().next()?.parse::<u16>().ok())
        .unwrap_or(32768);
    if ephemeral_start > 12_000 {
        10_000..ephemeral_start
    } else {
        // an unusual kernel setting: above the range instead
        61_000..65_000
    }
}

/// A loopback TCP port that is free now and that no other process using
/// this function gets while this one runs: picked at random below the
/// ephemeral range (port 0 would hand out an ephemeral port, which any
/// outgoing connection, of this machine's other tests say, can take before
/// the listener binds it), checked by binding it, and reserved with an
/// exclusive lock on a file under the temporary directory
/// (`emloc-ports/<port>`) held until the process exits.
///
/// # Errors
/// When no port of the range can be bound and locked.
pub fn free_loopback_port() -> std::io::Result<u16> {
    use std::os::fd::AsRawFd;
    use std::sync::Mutex;
    static HELD: Mutex<Vec<std::fs::File>> = Mutex::new(Vec::new());
    let range = reservable_ports();
    let len = u32::from(range.end - range.start);
    let dir = std::env::temp_dir().join("emloc-ports");
    std::fs::create_dir_all(&dir)?;
    let seed = std::process::id()
        ^ std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
    // an odd stride visits every port of the range once
    let start = seed.wrapping_mul(2_654_435_761) % len;
    for i in 0..len {
        let port = range.start + ((start + i * 7919) % len) as u16;
        let Ok(file) = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(dir.join(port.to_string()))
        else {
            continue;
        };
        // SAFETY: flock on a descriptor this function owns
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            continue; // another process holds it
        }
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_err() {
            continue;
        }
        HELD.lock().unwrap_or_else(|e| e.into_inner()).push(file);
        return Ok(port);
    }
    Err(std::io::Error::new(
        std::io::ErrorKind::AddrInUse,
        format!("no free loopback port in {}..{}", range.start, range.end),
    ))
}

fn json_list(v: &[String]) -> String {
    serde_json::to_string(v).expect("a list of strings serialises")
}

fn insert(config: &mut zenoh::Config, key: &str, value: &str) -> Result<(), TransportError> {
    config
        .insert_json5(key, value)
        .map_err(|e| TransportError::Config(format!("{key} = {value}: {e}")))
}

/// A zenoh error on one line, without the " at <source path>:<line>."
/// that zenoh appends to each error of a chain (a path on the build
/// machine, no use to the reader).
fn zenoh_message(m: &str) -> String {
    let mut out = m.replace('\n', " ");
    while let Some(i) = out.find(" at /") {
        // the path runs to ".rs:<line>", then an optional "."
        let rest = &out[i + 4..];
        let Some(rs) = rest.find(".rs:") else { break };
        let digits = rest[rs + 4..].chars().take_while(char::is_ascii_digit).count();
        if digits == 0 || rest[..rs].contains(' ') {
            break;
        }
        let mut end = i + 4 + rs + 4 + digits;
        if out[end..].starts_with('.') {
            end += 1;
        }
        out.replace_range(i..end, "");
    }
    out
}

/// Each endpoint parses as zenoh's `<protocol>/<address>[?<metadata>][#<config>]`:
/// checked before the configuration takes the list, whose own error is a
/// JSON5 dump.
fn check_endpoints(what: &str, list: &[String]) -> Result<(), TransportError> {
    for e in list {
        e.parse::<zenoh::config::EndPoint>().map_err(|err| {
            TransportError::Config(format!(
                "bad {what} endpoint {e:?}: {}",
                zenoh_message(&err.to_string())
            ))
        })?;
    }
    Ok(())
}

/// Build the zenoh configuration of a process in `role`.
///
/// Without a file: mode (default peer), multicast scouting off, gossip on
/// (it only travels over existing links), fast connect retries, and
/// loopback endpoints by role: a listener listens on `opts.listen` (default
/// [`DEFAULT_ENDPOINT`]) and connects to `opts.connect` only if given; a
/// connector connects to `opts.connect` (default [`DEFAULT_ENDPOINT`]) and
/// listens on `opts.listen` (default `tcp/127.0.0.1:0` in peer mode,
/// nothing in client mode); a router ([`Role::Router`]) is in router mode,
/// listens on `opts.listen` (default [`DEFAULT_ROUTER_ENDPOINT`]) and
/// connects to `opts.connect`. With a file: the file, then the flags that
/// are given (and router mode for a router).
///
/// `role` picks which of `opts.connect` / `opts.listen` apply: a listener
/// ignores `connect` unless it is not also its `listen` (so one
/// [`ZenohOptions::loopback`] serves both sides).
///
/// # Errors
/// [`TransportError::ConfigFile`] for an unreadable or invalid file,
/// [`TransportError::Config`] for an endpoint zenoh refuses.
pub fn build_config(opts: &ZenohOptions, role: Role) -> Result<zenoh::Config, TransportError> {
    check_endpoints("--listen", &opts.listen)?;
    check_endpoints("--connect", &opts.connect)?;
    let (listen, connect) = endpoints(opts, role);
    let forced_mode = match role {
        Role::Router => Some(Mode::Router),
        Role::Listener | Role::Connector => opts.mode,
    };
    let mut c = match &opts.config_file {
        Some(path) => {
            let mut c = zenoh::Config::from_file(path).map_err(|e| TransportError::ConfigFile {
                path: path.display().to_string(),
                message: zenoh_message(&e.to_string()),
            })?;
            if let Some(m) = forced_mode {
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
    let mode = forced_mode.unwrap_or_default();
    insert(&mut c, "mode", &format!("{:?}", mode.as_str()))?;
    insert(&mut c, "scouting/multicast/enabled", "false")?;
    insert(&mut c, "scouting/delay", "50")?;
    insert(
        &mut c,
        "connect/retry",
        "{ period_init_ms: 50, period_max_ms: 500, period_increase_factor: 1.5 }",
    )?;
    insert(&mut c, "transport/link/tx/batch_size", &BATCH_SIZE.to_string())?;
    // room for bursts (a backlog of ticks closing at once publishes many
    // estimates back to back): 16 batches per data queue instead of 2, so a
    // healthy but momentarily unscheduled link drops nothing; then a
    // droppable message waits at most DROP_WAIT_US for room before it is
    // dropped for that link only (zenoh: 1 ms, and 50 ms for a fragmented
    // one such as a cloud, which would let a stalled viewer slow the rest)
    insert(&mut c, "transport/link/tx/queue/size/data", "16")?;
    insert(&mut c, "transport/link/tx/queue/size/data_low", "16")?;
    insert(
        &mut c,
        "transport/link/tx/queue/congestion_control/drop",
        &format!("{{ wait_before_drop: {DROP_WAIT_US}, max_wait_before_drop_fragments: {DROP_WAIT_FRAGMENTS_US} }}"),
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
        Role::Router => {
            let listen = if opts.listen.is_empty() {
                vec![DEFAULT_ROUTER_ENDPOINT.to_string()]
            } else {
                opts.listen.clone()
            };
            let connect = opts.connect.iter().filter(|e| !listen.contains(e)).cloned().collect();
            (listen, connect)
        }
    }
}

/// The endpoints a configuration listens on and connects to, in `mode`
/// (a file may give one list per mode): what a router prints at start.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Endpoints {
    pub listen: Vec<String>,
    pub connect: Vec<String>,
}

/// The `listen/endpoints` and `connect/endpoints` of `config` for `mode`.
pub fn configured_endpoints(config: &zenoh::Config, mode: Mode) -> Endpoints {
    let list = |key: &str| -> Vec<String> {
        let value: serde_json::Value = config
            .get_json(key)
            .ok()
            .and_then(|j| serde_json::from_str(&j).ok())
            .unwrap_or_default();
        // either one list, or one per mode ({ router: [...], peer: [...] })
        let value = match value {
            serde_json::Value::Object(mut per_mode) => per_mode.remove(mode.as_str()).unwrap_or_default(),
            v => v,
        };
        serde_json::from_value(value).unwrap_or_default()
    };
    Endpoints {
        listen: list("listen/endpoints"),
        connect: list("connect/endpoints"),
    }
}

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

/// A publisher of one key, one wire format.
pub struct Publisher {
    inner: zenoh::pubsub::Publisher<'static>,
    format: Format,
    key: String,
}

/// What a publisher does when a link to a subscriber is congested.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Congestion {
    /// Wait for room (zenoh's `Block`): nothing is lost, and a slow
    /// subscriber slows the publisher. Samples use it.
    Block,
    /// Drop the message for the congested link only (zenoh's `Drop`):
    /// other subscribers get it, the publisher waits at most
    /// [`DROP_WAIT_US`]. Estimates and health use it: each one supersedes
    /// the last, and a stalled viewer must not hold back the filter or the
    /// other viewers.
    Drop,
    /// [`Congestion::Drop`] on zenoh's low-priority data queue: bulky
    /// messages (the cloud) never delay estimates and health on a slow link.
    DropBulk,
}

/// Declare a publisher on `key`: blocking congestion control, express,
/// `format`'s encoding.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn publisher(session: &Session, key: String, format: Format) -> Result<Publisher, TransportError> {
    publisher_with(session, key, format, Congestion::Block).await
}

/// [`publisher`] with the congestion policy `congestion`.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn publisher_with(
    session: &Session,
    key: String,
    format: Format,
    congestion: Congestion,
) -> Result<Publisher, TransportError> {
    let (cc, priority) = match congestion {
        Congestion::Block => (CongestionControl::Block, Priority::Data),
        Congestion::Drop => (CongestionControl::Drop, Priority::Data),
        Congestion::DropBulk => (CongestionControl::Drop, Priority::DataLow),
    };
    let inner = session
        .declare_publisher(key.clone())
        .congestion_control(cc)
        .priority(priority)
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
        self.put_now(msg)
    }

    /// [`Publisher::put`] from a thread outside the async runtime (the
    /// filter pool's): done when it returns. zenoh's put future is ready at
    /// once (the put runs on the caller's thread either way), so this is
    /// the same put without a runtime; with droppable congestion control it
    /// waits at most [`DROP_WAIT_US`] for room, so a slow subscriber never
    /// holds up the caller.
    ///
    /// # Errors
    /// As [`Publisher::put`].
    pub fn put_now<M: Message>(&self, msg: &M) -> Result<(), TransportError> {
        use zenoh::Wait;
        let bytes = wire::encode(msg, self.format)?;
        self.inner
            .put(bytes)
            .encoding(Encoding::from(self.format.encoding()))
            .wait()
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
    subscribe_with_queue(session, key, SUBSCRIBER_QUEUE).await
}

/// [`subscribe`] with a queue of `capacity` samples. When the queue is
/// full zenoh waits on this session's link: a subscriber that stops
/// reading stalls its link (tests use a queue of 1 to play a stalled
/// viewer).
///
/// # Errors
/// As [`subscribe`].
pub async fn subscribe_with_queue(
    session: &Session,
    key: String,
    capacity: usize,
) -> Result<Subscriber, TransportError> {
    let inner = session
        .declare_subscriber(key)
        .with(zenoh::handlers::FifoChannel::new(capacity.max(1)))
        .await
        .map_err(zerr)?;
    Ok(Subscriber { inner })
}

impl Subscriber {
    /// The next payload; `None` once the session is closed.
    pub async fn recv(&self) -> Option<Received> {
        self.inner.recv_async().await.ok().map(Received::from)
    }

    /// A payload already queued, without waiting; `None` when there is none.
    pub fn try_recv(&self) -> Option<Received> {
        self.inner.try_recv().ok().flatten().map(Received::from)
    }

    /// The next payload with the publisher's zenoh timestamp, ns since the
    /// Unix epoch, when it carries one (sessions with timestamping on, and
    /// what routers forward); `None` once the session is closed.
    pub async fn recv_stamped(&self) -> Option<(Received, Option<u64>)> {
        self.inner.recv_async().await.ok().map(|s| {
            let stamp = s.timestamp().and_then(|t| {
                let since = t
                    .get_time()
                    .to_system_time()
                    .duration_since(std::time::UNIX_EPOCH)
                    .ok()?;
                u64::try_from(since.as_nanos()).ok()
            });
            (Received::from(s), stamp)
        })
    }
}

/// The session's zenoh id, as lowercase hex (at most 32 characters, one
/// key chunk): the default id of a daemon in failover, what health says
/// serves a scenario, what a router prints.
pub fn session_id(session: &Session) -> String {
    session.zid().to_string()
}

/// A liveliness token: alive while it is held and its session is open
/// (zenoh removes it for every peer when the link to this session closes,
/// e.g. when the process is killed). Dropping it undeclares it.
pub struct LivelinessToken {
    inner: zenoh::liveliness::LivelinessToken,
    key: String,
}

/// Declare a liveliness token on the concrete key `key`.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn declare_token(session: &Session, key: String) -> Result<LivelinessToken, TransportError> {
    let inner = session.liveliness().declare_token(key.clone()).await.map_err(zerr)?;
    Ok(LivelinessToken { inner, key })
}

impl LivelinessToken {
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Undeclare the token now (and wait until zenoh has).
    ///
    /// # Errors
    /// [`TransportError::Zenoh`] when the session is closed (the token is
    /// gone then anyway).
    pub async fn undeclare(self) -> Result<(), TransportError> {
        self.inner.undeclare().await.map_err(zerr)
    }
}

/// A change of a liveliness token: it appeared or it disappeared.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Liveliness {
    /// The token's key.
    pub key: String,
    /// `true` when the token appeared (or was alive when the watch
    /// started), `false` when it disappeared.
    pub alive: bool,
}

/// A liveliness subscriber; dropping it undeclares it.
pub struct LivelinessWatch {
    inner: zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>,
}

/// Watch the liveliness tokens matching `key` (wildcards allowed): first
/// the tokens alive now (zenoh's history, as they are learnt from the
/// peers this session is connected to), then every change.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key expression or a closed
/// session.
pub async fn watch_liveliness(session: &Session, key: String) -> Result<LivelinessWatch, TransportError> {
    let inner = session
        .liveliness()
        .declare_subscriber(key)
        .history(true)
        .with(zenoh::handlers::FifoChannel::new(QUERY_QUEUE))
        .await
        .map_err(zerr)?;
    Ok(LivelinessWatch { inner })
}

impl LivelinessWatch {
    /// The next change; `None` once the session is closed.
    pub async fn recv(&self) -> Option<Liveliness> {
        self.inner.recv_async().await.ok().map(liveliness)
    }

    /// The next change if one has arrived, without waiting.
    pub fn try_recv(&self) -> Option<Liveliness> {
        self.inner.try_recv().ok().flatten().map(liveliness)
    }
}

fn liveliness(s: Sample) -> Liveliness {
    Liveliness {
        key: s.key_expr().as_str().to_string(),
        alive: s.kind() == zenoh::sample::SampleKind::Put,
    }
}

/// The keys of the liveliness tokens matching `key` that are alive now,
/// as the peers answer within `timeout`.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key expression or a closed
/// session.
pub async fn live_tokens(session: &Session, key: String, timeout: Duration) -> Result<Vec<String>, TransportError> {
    let replies = session.liveliness().get(key).timeout(timeout).await.map_err(zerr)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.into_result() {
            out.push(sample.key_expr().as_str().to_string());
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// Common name of the daemon's certificate in the shipped TLS set-up.
pub const DAEMON_COMMON_NAME: &str = "emloc-daemon";

/// The PEM files of one process in a mutual-TLS deployment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The CA that signs every certificate of the deployment: the only
    /// trust anchor of listeners (zenoh's connectors also trust the Web PKI
    /// roots; access control keys on common names, see docs/SECURITY.md).
    pub root_ca_certificate: PathBuf,
    /// This process's certificate. Its common name is its identity in the
    /// access-control rules: [`DAEMON_COMMON_NAME`], a receiver's id, or
    /// any other name for a watcher.
    pub certificate: PathBuf,
    /// Its private key (PKCS#8, PKCS#1 or SEC1, PEM).
    pub private_key: PathBuf,
}

fn json_path(what: &str, p: &std::path::Path) -> Result<String, TransportError> {
    let s = p
        .to_str()
        .ok_or_else(|| TransportError::Config(format!("{what} {} is not UTF-8", p.display())))?;
    Ok(serde_json::to_string(s).expect("a string serialises"))
}

/// Switch `config` to mutual TLS with `files` (`transport/link/tls`): the
/// same certificate and key to listen and to connect, a client certificate
/// signed by the CA required on every link (`enable_mtls`), the server's
/// name checked against its certificate (`verify_name_on_connect`), links
/// closed when a certificate expires, and TLS as the only link protocol
/// (`transport/link/protocols`), so that a `tcp/...` endpoint left in the
/// configuration fails instead of opening a plain-text way in.
///
/// The endpoints are not touched: they must be `tls/...`.
///
/// # Errors
/// [`TransportError::Config`] for a path that is not UTF-8 or a key zenoh
/// refuses. Missing files are reported when the session opens.
pub fn apply_tls(config: &mut zenoh::Config, files: &TlsFiles) -> Result<(), TransportError> {
    let ca = json_path("root CA certificate", &files.root_ca_certificate)?;
    let cert = json_path("certificate", &files.certificate)?;
    let key = json_path("private key", &files.private_key)?;
    let tls = "transport/link/tls";
    insert(config, &format!("{tls}/root_ca_certificate"), &ca)?;
    insert(config, &format!("{tls}/listen_certificate"), &cert)?;
    insert(config, &format!("{tls}/listen_private_key"), &key)?;
    insert(config, &format!("{tls}/connect_certificate"), &cert)?;
    insert(config, &format!("{tls}/connect_private_key"), &key)?;
    insert(config, &format!("{tls}/enable_mtls"), "true")?;
    insert(config, &format!("{tls}/verify_name_on_connect"), "true")?;
    insert(config, &format!("{tls}/close_link_on_expiration"), "true")?;
    insert(config, "transport/link/protocols", r#"["tls"]"#)
}

/// Who may publish what in a mutual-TLS deployment, as zenoh access-control
/// rules. Identities are certificate common names (zenoh's
/// `cert_common_names` subjects); every rule is deny-by-default.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PublishPolicy {
    /// The daemon's common name: the only peer whose estimates and health
    /// receivers and watchers accept.
    pub daemon: String,
    /// The receivers that may publish samples, by id. A receiver's
    /// certificate common name is its id, and it may publish under that id
    /// only: `drone1` cannot publish `drone2`'s samples.
    pub receivers: Vec<String>,
    /// The identities that may declare scenarios at run time (queries on
    /// `emloc/v1/*/declare`, and the daemon's replies to them), by
    /// certificate common name: by default [`ADMIN_COMMON_NAME`]. Receivers
    /// and watchers may not.
    pub admins: Vec<String>,
}

/// Common name of the certificate that may declare scenarios in the
/// shipped TLS set-up (`config/zenoh/tls-admin.json5`).
pub const ADMIN_COMMON_NAME: &str = "emloc-admin";

impl PublishPolicy {
    /// The daemon [`DAEMON_COMMON_NAME`] and these receivers.
    pub fn new<S: Into<String>>(receivers: impl IntoIterator<Item = S>) -> Self {
        Self {
            daemon: DAEMON_COMMON_NAME.to_string(),
            receivers: receivers.into_iter().map(Into::into).collect(),
            admins: vec![ADMIN_COMMON_NAME.to_string()],
        }
    }

    /// The daemon's `access_control`. Every peer on a TLS link may declare
    /// subscribers and queryables in `emloc/**`, receive estimates and
    /// health, and query health; a listed receiver may also put samples
    /// under its own id; another daemon (the daemon's common name) may
    /// declare failover liveliness tokens; an admin ([`Self::admins`]) may
    /// declare scenarios (`emloc/v1/*/declare`). Nothing else comes in: no
    /// samples from anyone else, no estimates, no truth, no declarations
    /// from receivers or watchers.
    ///
    /// # Errors
    /// [`crate::service::keys::KeyError`] when a receiver id is not one key chunk (so
    /// no id can widen a rule with a wildcard).
    pub fn daemon_rules(&self) -> Result<serde_json::Value, crate::service::keys::KeyError> {
        let mut rules = common_rules();
        rules.extend([
            acl_rule(
                "estimates-out",
                &["put"],
                "egress",
                &[keys::all_estimates(), keys::all_health()],
            ),
            // health, and the last estimate for a client that joins late
            acl_rule(
                "health-queries-in",
                &["query"],
                "ingress",
                &[keys::all_health(), keys::all_estimates()],
            ),
            acl_rule(
                "health-replies-out",
                &["reply"],
                "egress",
                &[keys::all_health(), keys::all_estimates()],
            ),
        ]);
        // failover (docs/OPERATIONS.md): every peer may watch and list the
        // daemons' liveliness tokens, the daemon's tokens go out to all,
        // and only a peer with the daemon's name may declare one here (an
        // intruder's token could otherwise hold a standby back, or win
        // its election)
        rules.extend([
            serde_json::json!({
                "id": "daemon-tokens-watch",
                "messages": ["declare_liveliness_subscriber", "liveliness_query"],
                "flows": ["ingress", "egress"],
                "key_exprs": [keys::all_daemon_tokens()],
                "permission": "allow",
            }),
            acl_rule(
                "daemon-tokens-out",
                &["liveliness_token"],
                "egress",
                &[keys::all_daemon_tokens()],
            ),
            acl_rule(
                "daemon-tokens-in",
                &["liveliness_token"],
                "ingress",
                &[keys::all_daemon_tokens()],
            ),
        ]);
        let mut subjects = vec![
            authenticated_subject(),
            serde_json::json!({ "id": "daemons", "cert_common_names": [self.daemon] }),
        ];
        let mut policies = vec![
            serde_json::json!({
                "id": "every-peer",
                "rules": [
                    "declarations",
                    "estimates-out",
                    "health-queries-in",
                    "health-replies-out",
                    "daemon-tokens-watch",
                    "daemon-tokens-out",
                ],
                "subjects": ["tls-peers"],
            }),
            serde_json::json!({ "id": "daemons", "rules": ["daemon-tokens-in"], "subjects": ["daemons"] }),
        ];
        if !self.admins.is_empty() {
            // declarations: queries in from the admins only, replies out
            // to them only (every other peer's declaration is dropped)
            rules.extend([
                acl_rule("declare-in", &["query"], "ingress", &[keys::all_declares()]),
                acl_rule("declare-replies-out", &["reply"], "egress", &[keys::all_declares()]),
            ]);
            subjects.push(serde_json::json!({ "id": "admins", "cert_common_names": self.admins }));
            policies.push(serde_json::json!({
                "id": "admins",
                "rules": ["declare-in", "declare-replies-out"],
                "subjects": ["admins"],
            }));
        }
        for id in &self.receivers {
            let name = format!("receiver-{id}");
            rules.push(acl_rule(&name, &["put"], "ingress", &[keys::receiver_samples(id)?]));
            subjects.push(serde_json::json!({ "id": name, "cert_common_names": [id] }));
            policies.push(serde_json::json!({ "id": name, "rules": [name], "subjects": [name] }));
        }
        Ok(access_control(rules, subjects, policies))
    }

    /// The `access_control` of an admin (`emloc declare`): a watcher's
    /// ([`Self::peer_rules`]) plus declarations out to the daemon and its
    /// replies in.
    pub fn admin_rules(&self) -> serde_json::Value {
        let mut acl = self.peer_rules();
        if let Some(rules) = acl["rules"].as_array_mut() {
            rules.extend([
                acl_rule("declare-out", &["query"], "egress", &[keys::all_declares()]),
                acl_rule("declare-replies-in", &["reply"], "ingress", &[keys::all_declares()]),
            ]);
        }
        if let Some(daemon) = acl["policies"]
            .as_array_mut()
            .and_then(|p| p.iter_mut().find(|p| p["id"] == "daemon"))
        {
            if let Some(rules) = daemon["rules"].as_array_mut() {
                rules.extend([
                    serde_json::json!("declare-out"),
                    serde_json::json!("declare-replies-in"),
                ]);
            }
        }
        acl
    }

    /// The `access_control` of a receiver or a watcher: declarations with
    /// every TLS peer; samples out, estimates and health in, health queries
    /// out, with the daemon only. No declarations of scenarios: they would
    /// not leave (and the daemon would not take them).
    pub fn peer_rules(&self) -> serde_json::Value {
        let mut rules = common_rules();
        rules.extend([
            acl_rule("samples-out", &["put"], "egress", &[keys::all_receivers_samples()]),
            acl_rule(
                "estimates-in",
                &["put", "reply"],
                "ingress",
                &[keys::all_estimates(), keys::all_health()],
            ),
            acl_rule(
                "health-queries-out",
                &["query"],
                "egress",
                &[keys::all_health(), keys::all_estimates()],
            ),
        ]);
        let subjects = vec![
            authenticated_subject(),
            serde_json::json!({ "id": "daemon", "cert_common_names": [self.daemon] }),
        ];
        let policies = vec![
            serde_json::json!({ "id": "every-peer", "rules": ["declarations"], "subjects": ["tls-peers"] }),
            serde_json::json!({
                "id": "daemon",
                "rules": ["samples-out", "estimates-in", "health-queries-out"],
                "subjects": ["daemon"],
            }),
        ];
        access_control(rules, subjects, policies)
    }
}

/// Declarations travel both ways between all TLS peers, so that publishers
/// see their subscribers; what is restricted is the data.
fn common_rules() -> Vec<serde_json::Value> {
    vec![serde_json::json!({
        "id": "declarations",
        "messages": ["declare_subscriber", "declare_queryable"],
        "flows": ["ingress", "egress"],
        "key_exprs": [keys::everything()],
        "permission": "allow",
    })]
}

/// Every peer on a TLS link: with `enable_mtls`, one whose certificate the
/// CA signed.
fn authenticated_subject() -> serde_json::Value {
    serde_json::json!({ "id": "tls-peers", "link_protocols": ["tls"] })
}

fn acl_rule(id: &str, messages: &[&str], flow: &str, key_exprs: &[String]) -> serde_json::Value {
    serde_json::json!({
        "id": id,
        "messages": messages,
        "flows": [flow],
        "key_exprs": key_exprs,
        "permission": "allow",
    })
}

fn access_control(
    rules: Vec<serde_json::Value>,
    subjects: Vec<serde_json::Value>,
    policies: Vec<serde_json::Value>,
) -> serde_json::Value {
    serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// Replace `config`'s `access_control` with `rules` (e.g.
/// [`PublishPolicy::daemon_rules`]).
///
/// # Errors
/// [`TransportError::Config`] when zenoh refuses the section.
pub fn apply_access_control(config: &mut zenoh::Config, rules: &serde_json::Value) -> Result<(), TransportError> {
    insert(config, "access_control", &rules.to_string())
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
        .with(zenoh::handlers::FifoChannel::new(QUERY_QUEUE))
        .await
        .map_err(zerr)?;
    Ok(Queryable { inner, key })
}

/// Declare a *complete* queryable on `key`: it answers every key `key`
/// matches, so a `get` with zenoh's default target (`BestMatching`)
/// reaches the nearest one only. The daemon's declare queryable is one:
/// of several daemons that accept declarations, only the nearest runs a
/// declared scenario.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn complete_queryable(session: &Session, key: String) -> Result<Queryable, TransportError> {
    let inner = session
        .declare_queryable(key.clone())
        .complete(true)
        .with(zenoh::handlers::FifoChannel::new(QUERY_QUEUE))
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

    /// The query's payload (empty when it has none).
    pub fn payload(&self) -> Vec<u8> {
        self.inner
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default()
    }

    /// The payload's length, bytes, without copying it.
    pub fn payload_len(&self) -> usize {
        self.inner.payload().map_or(0, |p| p.len())
    }

    /// Reply with an error (zenoh's `reply_err`): `msg` encoded in
    /// `format`, with its encoding. The querier sees it as an error reply,
    /// never as a sample of the key.
    ///
    /// # Errors
    /// As [`Request::reply`].
    pub async fn reply_err<M: Message>(&self, msg: &M, format: Format) -> Result<(), TransportError> {
        let bytes = wire::encode(msg, format)?;
        self.inner
            .reply_err(bytes)
            .encoding(Encoding::from(format.encoding()))
            .await
            .map_err(zerr)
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

/// Query `key` with `payload` (zenoh's default target, `BestMatching`:
/// the nearest complete queryable if there is one, else every matching
/// one; no consolidation) and collect the replies that arrive within
/// `timeout`: `Ok` a reply, `Err` an error reply (its `key` is the one
/// queried).
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn query(
    session: &Session,
    key: String,
    payload: Vec<u8>,
    encoding: &str,
    timeout: Duration,
) -> Result<Vec<Result<Received, Received>>, TransportError> {
    let replies = session
        .get(key.clone())
        .payload(payload)
        .encoding(Encoding::from(encoding.to_string()))
        .target(zenoh::query::QueryTarget::BestMatching)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(zerr)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        out.push(match reply.into_result() {
            Ok(sample) => Ok(Received::from(sample)),
            Err(e) => Err(Received {
                key: key.clone(),
                encoding: e.encoding().to_string(),
                payload: e.payload().to_bytes().into_owned(),
            }),
        });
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
