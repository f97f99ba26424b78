//! `emloc tak`: the live estimates as Cursor-on-Target (CoT) events for
//! TAK (ATAK, WinTAK, iTAK, TAK Server), over UDP or TCP (docs/TAK.md).
//!
//! It subscribes to the estimates of the scenarios it is given, as `emloc
//! watch` does ([`crate::service::watch::estimate_key`]), and sends one CoT
//! XML event (CoT base schema 2.0, TAK protocol version 0) per estimate:
//!
//! - `uid` `<prefix>-<scenario>`, the same for every estimate of a
//!   scenario, so TAK moves one marker instead of adding one per tick;
//!   `type` (default `a-u-G`), `how` (default `m-g`), `time` = `start` =
//!   when sent, `stale` = `time` + `--stale-s`;
//! - `<point>`: the mean's latitude and longitude (WGS 84, written with
//!   every digit of the f64), `hae` its height above the ellipsoid, `ce`
//!   and `le` from the covariance in the east-north-up frame tangent at
//!   the mean ([`crate::service::geo`]): `ce` the radius of the circle
//!   about the mean that holds [`CE_PROBABILITY`] = 1 - e^-1/2 of the
//!   horizontal Gaussian (for a circular error of standard deviation
//!   sigma per axis, exactly sigma: the schema's "circular 1-sigma"),
//!   `le` the standard deviation of the up component ("linear 1-sigma"),
//!   or [`UNKNOWN_ERROR`] when the filter does not estimate the height
//!   (its variance is zero: the height is the prior's, not measured);
//! - `<detail>`: `<contact callsign>`, the 2-sigma error ellipse as
//!   `<shape><ellipse major minor angle/></shape>` (semi-axes in m, angle
//!   in degrees clockwise from east, as `@tak-ps/node-cot` reads it),
//!   `<remarks>`, and `<__emloc>` with the step, status, ESS, receivers,
//!   the circles holding 50 % and 90 %, and the major axis's bearing from
//!   true north (unambiguous, whatever a client makes of `angle`).
//!
//! UDP sends one datagram per event (unicast, or a multicast group such as
//! TAK's SA group 239.2.3.1:6969). TCP (TAK Server's plain streaming input,
//! by default port 8087) keeps one connection, sends the events one after
//! the other, and when the connection goes it reconnects with a backoff
//! (from [`BACKOFF_MIN`] doubling to [`BACKOFF_MAX`]) while the events
//! wait in a bounded queue ([`DEFAULT_QUEUE`]) that drops the oldest when
//! full: the newest position is the one that matters. A TCP server that
//! cannot be reached at start is an error (exit status 2), not a silent
//! retry.

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};

use quick_xml::events::{BytesDecl, BytesText, Event};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpStream, UdpSocket};
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use crate::model::geodetic::LocalFrame;
use crate::service::geo::OnEarth;
use crate::service::transport::{self, Session, TransportError};
use crate::service::watch;
use crate::service::wire::EstimateMsg;
use crate::tools::export::{ellipse_2sigma, ELLIPSE_CONFIDENCE};

/// Probability inside the circle of radius `ce`: that of a circular 2-D
/// Gaussian inside one standard deviation, 1 - e^-1/2.
pub const CE_PROBABILITY: f64 = 0.393_469_340_287_366_6;
/// CoT's value for an error that is not known.
pub const UNKNOWN_ERROR: f64 = 9_999_999.0;
/// Default CoT type: an atom (`a`), unknown affiliation (`u`), ground (`G`).
pub const DEFAULT_TYPE: &str = "a-u-G";
/// Default `how`: machine-generated (`m-g`), what TAK tools send for
/// computed positions.
pub const DEFAULT_HOW: &str = "m-g";
/// Default time from an event to its stale time.
pub const DEFAULT_STALE: Duration = Duration::from_secs(60);
/// Events that wait for a TCP server by default.
pub const DEFAULT_QUEUE: usize = 256;
/// First wait before reconnecting to a TCP server.
pub const BACKOFF_MIN: Duration = Duration::from_millis(500);
/// Longest wait between reconnection attempts.
pub const BACKOFF_MAX: Duration = Duration::from_secs(30);
/// Quadrature intervals of the disc probability (Simpson's rule).
const DISC_INTERVALS: usize = 512;

/// Why `emloc tak` cannot run.
#[derive(Debug, thiserror::Error)]
pub enum TakError {
    #[error("--cot {url:?}: {why} (give udp://HOST:PORT or tcp://HOST:PORT, e.g. udp://239.2.3.1:6969)")]
    BadUrl { url: String, why: String },
    #[error("--cot {url}: cannot resolve {host}: {source}")]
    Resolve {
        url: String,
        host: String,
        source: std::io::Error,
    },
    #[error("--cot {url}: cannot reach the TAK server ({why}): is it listening there?")]
    Unreachable { url: String, why: String },
    #[error("--cot {url}: {source}")]
    Socket { url: String, source: std::io::Error },
    #[error(
        "{origin}: scenario {scenario:?} has no geodetic origin: CoT needs latitude and longitude \
         (set origin_lat_deg and origin_lon_deg in the scenario, docs/SCENARIO.md)"
    )]
    NoOrigin { origin: String, scenario: String },
    #[error(transparent)]
    Transport(#[from] TransportError),
}

impl TakError {
    /// A flag or a file that cannot work (exit status 2), as opposed to a
    /// failure while running.
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, TakError::Transport(_))
    }
}

/// The transport of `--cot`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    Udp,
    Tcp,
}

/// Where the events go: `udp://HOST:PORT` or `tcp://HOST:PORT`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CotUrl {
    pub protocol: Protocol,
    /// `HOST:PORT` as given (an IPv6 host in brackets).
    pub authority: String,
    pub host: String,
    pub port: u16,
}

impl std::fmt::Display for CotUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let scheme = match self.protocol {
            Protocol::Udp => "udp",
            Protocol::Tcp => "tcp",
        };
        write!(f, "{scheme}://{}", self.authority)
    }
}

impl std::str::FromStr for CotUrl {
    type Err = TakError;

    fn from_str(url: &str) -> Result<Self, TakError> {
        let bad = |why: &str| TakError::BadUrl {
            url: url.to_string(),
            why: why.to_string(),
        };
        let (protocol, rest) = match url.split_once("://") {
            Some(("udp", r)) => (Protocol::Udp, r),
            Some(("tcp", r)) => (Protocol::Tcp, r),
            Some((s, _)) => return Err(bad(&format!("unknown scheme {s:?}"))),
            None => return Err(bad("no scheme")),
        };
        let authority = rest.strip_suffix('/').unwrap_or(rest);
        let (host, port) = authority.rsplit_once(':').ok_or_else(|| bad("no port"))?;
        let host = host.strip_prefix('[').and_then(|h| h.strip_suffix(']')).unwrap_or(host);
        if host.is_empty()
            || host.contains(['/', '?', '#', '@', ' '])
            || (host.contains(':') && !authority.starts_with('['))
        {
            return Err(bad("no usable host"));
        }
        let port: u16 = port
            .parse()
            .map_err(|_| bad(&format!("port {port:?} is not a number from 1 to 65535")))?;
        if port == 0 {
            return Err(bad("port 0"));
        }
        Ok(Self {
            protocol,
            authority: authority.to_string(),
            host: host.to_string(),
            port,
        })
    }
}

/// What every event says besides the estimate.
#[derive(Debug, Clone)]
pub struct CotOptions {
    pub cot_type: String,
    pub how: String,
    pub stale: Duration,
    /// The uid is `<uid_prefix>-<scenario>`.
    pub uid_prefix: String,
}

impl Default for CotOptions {
    fn default() -> Self {
        Self {
            cot_type: DEFAULT_TYPE.to_string(),
            how: DEFAULT_HOW.to_string(),
            stale: DEFAULT_STALE,
            uid_prefix: "emloc".to_string(),
        }
    }
}

/// Probability that a 2-D Gaussian with standard deviations `sd_major` >=
/// `sd_minor` along its axes falls within `r` of its mean:
/// P = integral over x in (-r, r) of phi(x; sd_major) erf(sqrt(r^2 - x^2) /
/// (sd_minor sqrt 2)) dx, with x = r sin t so that the integrand is smooth
/// (Simpson's rule, [`DISC_INTERVALS`] intervals).
pub fn disc_probability(r: f64, sd_major: f64, sd_minor: f64) -> f64 {
    if r <= 0.0 {
        return 0.0;
    }
    if sd_major <= 0.0 {
        return 1.0;
    }
    let f = |t: f64| {
        let (s, c) = t.sin_cos();
        let x = r * s;
        let half = r * c.max(0.0);
        let across = if sd_minor > 0.0 {
            libm::erf(half / (sd_minor * std::f64::consts::SQRT_2))
        } else {
            1.0
        };
        let density = (-0.5 * (x / sd_major).powi(2)).exp() / (sd_major * (std::f64::consts::TAU).sqrt());
        density * across * r * c
    };
    let (a, b) = (-std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2);
    let h = (b - a) / DISC_INTERVALS as f64;
    let inner: f64 = (1..DISC_INTERVALS)
        .map(|k| f(a + k as f64 * h) * if k % 2 == 1 { 4.0 } else { 2.0 })
        .sum();
    ((f(a) + f(b) + inner) * h / 3.0).clamp(0.0, 1.0)
}

/// The radius of the circle about the mean holding probability `p` (in
/// (0, 1)) of a 2-D Gaussian with axis standard deviations `sd_major` >=
/// `sd_minor`, m (bisection on [`disc_probability`]).
pub fn circular_error_m(sd_major: f64, sd_minor: f64, p: f64) -> f64 {
    let (sd_major, sd_minor) = (sd_major.max(sd_minor), sd_minor.min(sd_major).max(0.0));
    if !sd_major.is_finite() || sd_major <= 0.0 {
        return 0.0;
    }
    // the circle of radius r holds at least what it holds of a circular
    // Gaussian of sd_major, 1 - exp(-r^2 / 2 sd_major^2): that bounds r
    let mut lo = 0.0;
    let mut hi = sd_major * (-2.0 * (1.0 - p).ln()).sqrt();
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if disc_probability(mid, sd_major, sd_minor) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// What a CoT event says about an estimate's error.
#[derive(Debug, Clone, PartialEq)]
pub struct CotError {
    /// `ce`, m: the circle holding [`CE_PROBABILITY`].
    pub ce_m: f64,
    /// `le`, m: the standard deviation of the height, or
    /// [`UNKNOWN_ERROR`].
    pub le_m: f64,
    /// Circles holding 50 % and 90 %, m.
    pub cep50_m: f64,
    pub ce90_m: f64,
    /// The 2-sigma ellipse ([`ELLIPSE_CONFIDENCE`]): semi-axes, m.
    pub ellipse_major_m: f64,
    pub ellipse_minor_m: f64,
    /// The major axis, degrees clockwise from east in [0, 180) (the
    /// `angle` of `<ellipse>`), and as a bearing from true north in [0, 180).
    pub ellipse_angle_deg: f64,
    pub major_axis_bearing_deg: f64,
}

impl CotError {
    /// From a covariance in the east-north-up frame tangent at the mean;
    /// `height_estimated`: whether the filter estimates the height at all
    /// (its variance in the scenario's frame is not zero).
    pub fn new(cov_enu_m2: &[[f64; 3]; 3], height_estimated: bool) -> Self {
        let el = ellipse_2sigma(cov_enu_m2);
        let (sd1, sd2) = (el.semi_major_m / 2.0, el.semi_minor_m / 2.0);
        let ccw_from_east = el.orientation_deg;
        Self {
            ce_m: circular_error_m(sd1, sd2, CE_PROBABILITY),
            le_m: if height_estimated {
                cov_enu_m2[2][2].max(0.0).sqrt()
            } else {
                UNKNOWN_ERROR
            },
            cep50_m: circular_error_m(sd1, sd2, 0.5),
            ce90_m: circular_error_m(sd1, sd2, 0.9),
            ellipse_major_m: el.semi_major_m,
            ellipse_minor_m: el.semi_minor_m,
            ellipse_angle_deg: (180.0 - ccw_from_east) % 180.0,
            major_axis_bearing_deg: (90.0 - ccw_from_east).rem_euclid(180.0),
        }
    }
}

/// CoT time: UTC, ISO 8601 with milliseconds, `Z`.
pub fn cot_time(t: SystemTime) -> String {
    humantime::format_rfc3339_millis(t).to_string()
}

/// The CoT event of estimate `e` in the scenario frame `frame`, sent at
/// `now`; `None` when the estimate has a number that is not finite.
pub fn cot_event(e: &EstimateMsg, frame: &LocalFrame, opts: &CotOptions, now: SystemTime) -> Option<String> {
    let finite = e.mean_m.iter().chain(e.cov_m2.as_flattened()).all(|v| v.is_finite());
    if !finite {
        return None;
    }
    let at = OnEarth::new(frame, e.mean_m, &e.cov_m2);
    let err = CotError::new(&at.cov_enu_m2, e.cov_m2[2][2] > 0.0);
    let time = cot_time(now);
    let stale = cot_time(now + opts.stale);
    let uid = format!("{}-{}", opts.uid_prefix, e.scenario);
    let callsign = format!("emloc {}", e.scenario);
    let n = |v: f64| v.to_string();
    let remarks = format!(
        "emloc estimate of {}: step {} (t {} s), status {}, {} receivers, ESS {:.0} of {}; \
         ce {:.1} m (circle of {:.1} %), le {:.1} m (1 sigma), ellipse {:.1} %",
        e.scenario,
        e.seq,
        e.t_s,
        e.status,
        e.receivers.len(),
        e.ess,
        e.particles,
        err.ce_m,
        100.0 * CE_PROBABILITY,
        err.le_m,
        100.0 * ELLIPSE_CONFIDENCE
    );
    let mut w = quick_xml::Writer::new(Vec::new());
    let written: std::io::Result<()> = (|| {
        w.write_event(Event::Decl(BytesDecl::new("1.0", Some("UTF-8"), Some("yes"))))?;
        w.create_element("event")
            .with_attributes([
                ("version", "2.0"),
                ("uid", uid.as_str()),
                ("type", opts.cot_type.as_str()),
                ("how", opts.how.as_str()),
                ("time", time.as_str()),
                ("start", time.as_str()),
                ("stale", stale.as_str()),
            ])
            .write_inner_content(|w| {
                w.create_element("point")
                    .with_attributes([
                        ("lat", n(at.position.lat_deg).as_str()),
                        ("lon", n(at.position.lon_deg).as_str()),
                        ("hae", n(at.position.alt_m).as_str()),
                        ("ce", n(err.ce_m).as_str()),
                        ("le", n(err.le_m).as_str()),
                    ])
                    .write_empty()?;
                w.create_element("detail").write_inner_content(|w| {
                    w.create_element("contact")
                        .with_attribute(("callsign", callsign.as_str()))
                        .write_empty()?;
                    w.create_element("shape").write_inner_content(|w| {
                        w.create_element("ellipse")
                            .with_attributes([
                                ("major", n(err.ellipse_major_m).as_str()),
                                ("minor", n(err.ellipse_minor_m).as_str()),
                                ("angle", n(err.ellipse_angle_deg).as_str()),
                            ])
                            .write_empty()?;
                        Ok(())
                    })?;
                    w.create_element("remarks")
                        .write_text_content(BytesText::new(&remarks))?;
                    w.create_element("__emloc")
                        .with_attributes([
                            ("scenario", e.scenario.as_str()),
                            ("seq", e.seq.to_string().as_str()),
                            ("t_s", n(e.t_s).as_str()),
                            ("status", e.status.as_str()),
                            ("ess", n(e.ess).as_str()),
                            ("particles", e.particles.to_string().as_str()),
                            ("receivers", e.receivers.join(",").as_str()),
                            ("ce_probability", n(CE_PROBABILITY).as_str()),
                            ("cep50_m", n(err.cep50_m).as_str()),
                            ("ce90_m", n(err.ce90_m).as_str()),
                            ("ellipse_probability", n(ELLIPSE_CONFIDENCE).as_str()),
                            ("major_axis_bearing_deg", n(err.major_axis_bearing_deg).as_str()),
                        ])
                        .write_empty()?;
                    Ok(())
                })?;
                Ok(())
            })?;
        Ok(())
    })();
    written.ok()?;
    String::from_utf8(w.into_inner()).ok()
}

/// A bounded queue of events that drops the oldest when full.
#[derive(Debug)]
pub struct EventQueue {
    items: Mutex<VecDeque<Arc<str>>>,
    capacity: usize,
    ready: Notify,
    dropped: AtomicU64,
}

impl EventQueue {
    pub fn new(capacity: usize) -> Self {
        Self {
            items: Mutex::new(VecDeque::new()),
            capacity: capacity.max(1),
            ready: Notify::new(),
            dropped: AtomicU64::new(0),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<Arc<str>>> {
        self.items.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Append `event`; when full, the oldest goes (and is counted).
    pub fn push(&self, event: Arc<str>) {
        let mut q = self.lock();
        while q.len() >= self.capacity {
            q.pop_front();
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
        q.push_back(event);
        drop(q);
        self.ready.notify_one();
    }

    /// Put back an event that could not be sent, first in line (unless
    /// newer ones fill the queue).
    fn unpop(&self, event: Arc<str>) {
        let mut q = self.lock();
        if q.len() < self.capacity {
            q.push_front(event);
        } else {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// The oldest event, waiting for one.
    pub async fn pop(&self) -> Arc<str> {
        loop {
            let notified = self.ready.notified();
            if let Some(e) = self.lock().pop_front() {
                return e;
            }
            notified.await;
        }
    }

    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Events dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// How many events a TCP sender wrote and how often it reconnected.
#[derive(Debug, Default)]
struct TcpCounters {
    written: AtomicU64,
    reconnects: AtomicU64,
}

/// Where events go.
enum Sink {
    Udp {
        socket: UdpSocket,
        failing: bool,
        failed: u64,
    },
    Tcp {
        queue: Arc<EventQueue>,
        counters: Arc<TcpCounters>,
        task: tokio::task::JoinHandle<()>,
    },
}

async fn resolve(url: &CotUrl) -> Result<SocketAddr, TakError> {
    let resolve_err = |source| TakError::Resolve {
        url: url.to_string(),
        host: url.host.clone(),
        source,
    };
    let mut addrs = tokio::net::lookup_host((url.host.as_str(), url.port))
        .await
        .map_err(resolve_err)?;
    addrs
        .next()
        .ok_or_else(|| resolve_err(std::io::Error::other("no address")))
}

async fn connect(addr: SocketAddr, timeout: Duration) -> std::io::Result<TcpStream> {
    let stream = tokio::time::timeout(timeout, TcpStream::connect(addr))
        .await
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::TimedOut, format!("no answer in {timeout:?}")))??;
    stream.set_nodelay(true)?;
    Ok(stream)
}

impl Sink {
    async fn open(
        url: &CotUrl,
        queue: usize,
        connect_timeout: Duration,
        token: &CancellationToken,
    ) -> Result<Self, TakError> {
        let addr = resolve(url).await?;
        let socket_err = |source| TakError::Socket {
            url: url.to_string(),
            source,
        };
        match url.protocol {
            Protocol::Udp => {
                let local: SocketAddr = if addr.is_ipv6() { "[::]:0" } else { "0.0.0.0:0" }
                    .parse()
                    .expect("a literal address");
                let socket = UdpSocket::bind(local).await.map_err(socket_err)?;
                if addr.ip().is_multicast() {
                    if let SocketAddr::V4(_) = addr {
                        socket.set_multicast_ttl_v4(1).map_err(socket_err)?;
                    }
                }
                socket.connect(addr).await.map_err(socket_err)?;
                Ok(Sink::Udp {
                    socket,
                    failing: false,
                    failed: 0,
                })
            }
            Protocol::Tcp => {
                let stream = connect(addr, connect_timeout)
                    .await
                    .map_err(|e| TakError::Unreachable {
                        url: url.to_string(),
                        why: e.to_string(),
                    })?;
                let queue = Arc::new(EventQueue::new(queue));
                let counters = Arc::new(TcpCounters::default());
                let task = tokio::spawn(tcp_sender(
                    url.to_string(),
                    addr,
                    stream,
                    queue.clone(),
                    counters.clone(),
                    connect_timeout,
                    token.clone(),
                ));
                Ok(Sink::Tcp { queue, counters, task })
            }
        }
    }

    async fn send(&mut self, url: &CotUrl, event: Arc<str>) {
        match self {
            Sink::Udp {
                socket,
                failing,
                failed,
            } => match socket.send(event.as_bytes()).await {
                Ok(_) => {
                    if *failing {
                        info!(cot = %url, failed = *failed, "sending CoT again");
                        *failing = false;
                    }
                }
                Err(e) => {
                    *failed += 1;
                    if !*failing {
                        warn!(cot = %url, reason = %e, "cannot send a CoT datagram (will keep trying; nothing listens there?)");
                        *failing = true;
                    }
                }
            },
            Sink::Tcp { queue, .. } => queue.push(event),
        }
    }

    /// Let a TCP sender write what is queued, for at most `wait`.
    async fn drain(self, wait: Duration) -> (u64, u64) {
        match self {
            Sink::Udp { failed, .. } => (failed, 0),
            Sink::Tcp { queue, counters, task } => {
                let until = tokio::time::Instant::now() + wait;
                while !queue.is_empty() && tokio::time::Instant::now() < until {
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
                task.abort();
                let _ = task.await;
                (
                    queue.dropped() + queue.len() as u64,
                    counters.reconnects.load(Ordering::Relaxed),
                )
            }
        }
    }
}

/// Write queued events to the server; on a write error or the server
/// closing, reconnect with a doubling backoff and go on with the event
/// that was being written.
async fn tcp_sender(
    url: String,
    addr: SocketAddr,
    stream: TcpStream,
    queue: Arc<EventQueue>,
    counters: Arc<TcpCounters>,
    connect_timeout: Duration,
    token: CancellationToken,
) {
    let mut stream = Some(stream);
    let mut backoff = BACKOFF_MIN;
    let mut attempt = 0u64;
    loop {
        let Some(s) = stream.as_mut() else {
            tokio::select! {
                _ = token.cancelled() => return,
                _ = tokio::time::sleep(backoff) => {}
            }
            attempt += 1;
            match connect(addr, connect_timeout).await {
                Ok(s) => {
                    info!(cot = %url, attempt, "reconnected to the TAK server");
                    counters.reconnects.fetch_add(1, Ordering::Relaxed);
                    stream = Some(s);
                    backoff = BACKOFF_MIN;
                    attempt = 0;
                }
                Err(e) => {
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                    warn!(cot = %url, attempt, reason = %e, retry_in_s = backoff.as_secs_f64(), queued = queue.len(), "cannot reconnect to the TAK server");
                }
            }
            continue;
        };
        let mut sink = [0u8; 4096];
        let lost = tokio::select! {
            _ = token.cancelled() => return,
            // whatever the server sends (TAK Server may send CoT back) is
            // read and dropped; its end is the connection's end
            r = s.read(&mut sink) => match r {
                Ok(0) => Some("the server closed the connection".to_string()),
                Ok(_) => None,
                Err(e) => Some(e.to_string()),
            },
            event = queue.pop() => match s.write_all(event.as_bytes()).await {
                Ok(()) => {
                    counters.written.fetch_add(1, Ordering::Relaxed);
                    None
                }
                Err(e) => {
                    queue.unpop(event);
                    Some(e.to_string())
                }
            },
        };
        if let Some(reason) = lost {
            warn!(cot = %url, reason = %reason, retry_in_s = backoff.as_secs_f64(), "lost the TAK server; reconnecting");
            stream = None;
        }
    }
}

/// What `emloc tak` does.
#[derive(Debug, Clone)]
pub struct TakConfig {
    pub url: CotUrl,
    /// Scenario name -> its frame.
    pub frames: BTreeMap<String, LocalFrame>,
    pub cot: CotOptions,
    /// Stop after this many events.
    pub count: Option<u64>,
    /// TCP: events that wait for the server.
    pub queue: usize,
    /// TCP: how long a connection attempt may take.
    pub connect_timeout: Duration,
    /// How long to wait for a zenoh peer before saying there is none.
    pub wait_for_peer: Duration,
    /// Where the session connects, for messages.
    pub endpoints: String,
}

/// What `emloc tak` did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TakReport {
    /// Events handed to the socket (UDP) or the queue (TCP).
    pub sent: u64,
    /// Estimates of scenarios not given, payloads that did not decode,
    /// estimates with non-finite numbers.
    pub skipped: u64,
    /// UDP: datagrams the socket refused; TCP: events dropped from a full
    /// queue or left in it at the end.
    pub lost: u64,
    /// TCP: reconnections.
    pub reconnects: u64,
}

/// Send the estimates of `cfg.frames`' scenarios as CoT until `token` is
/// cancelled (or `cfg.count` events); one status line on `status` once the
/// zenoh peer is (or is not) there; then close `session`.
///
/// # Errors
/// [`TakError`]: the target cannot be resolved or (TCP) reached, a
/// subscriber cannot be declared.
pub async fn run(
    session: Session,
    cfg: TakConfig,
    token: CancellationToken,
    status: &mut (dyn std::io::Write + Send),
) -> Result<TakReport, TakError> {
    let result = send_estimates(&session, &cfg, &token, status).await;
    transport::close(session).await;
    result
}

async fn send_estimates(
    session: &Session,
    cfg: &TakConfig,
    token: &CancellationToken,
    status: &mut (dyn std::io::Write + Send),
) -> Result<TakReport, TakError> {
    let only = match cfg.frames.keys().collect::<Vec<_>>().as_slice() {
        [one] => Some(one.as_str()),
        _ => None,
    };
    let key = watch::estimate_key(only)?;
    let sender_token = token.child_token();
    let mut sink = Sink::open(&cfg.url, cfg.queue, cfg.connect_timeout, &sender_token).await?;
    let sub = transport::subscribe(session, key.clone()).await?;
    let connected = transport::wait_for_peer(session, cfg.wait_for_peer, token).await;
    let names: Vec<&str> = cfg.frames.keys().map(String::as_str).collect();
    let line = if connected {
        format!(
            "connected to {}; sending CoT of {} to {}",
            cfg.endpoints,
            names.join(", "),
            cfg.url
        )
    } else {
        format!(
            "no zenoh peer at {} yet (is emloc-filterd running there? --connect ENDPOINT); \
             still waiting, then sending CoT of {} to {}",
            cfg.endpoints,
            names.join(", "),
            cfg.url
        )
    };
    let _ = writeln!(status, "{line}");
    let _ = status.flush();
    info!(key = %key, cot = %cfg.url, connected, "sending estimates as CoT");
    let mut report = TakReport::default();
    loop {
        if cfg.count.is_some_and(|n| report.sent >= n) {
            break;
        }
        let r = tokio::select! {
            _ = token.cancelled() => break,
            r = sub.recv() => r,
        };
        let Some(r) = r else { break };
        let event = match r.decode::<EstimateMsg>() {
            Ok(e) => cfg
                .frames
                .get(&e.scenario)
                .and_then(|f| cot_event(&e, f, &cfg.cot, SystemTime::now())),
            Err(err) => {
                warn!(key = %r.key, reason = %err, "undecodable estimate");
                None
            }
        };
        let Some(event) = event else {
            report.skipped += 1;
            debug!(key = %r.key, "no CoT event for this estimate");
            continue;
        };
        sink.send(&cfg.url, Arc::from(event)).await;
        report.sent += 1;
    }
    let (lost, reconnects) = sink.drain(Duration::from_secs(2)).await;
    sender_token.cancel();
    report.lost = lost;
    report.reconnects = reconnects;
    Ok(report)
}

/// The flags of `emloc tak`.
#[derive(Debug, Clone, clap::Args)]
pub struct TakArgs {
    /// Where to send the events: udp://HOST:PORT (one datagram each; a
    /// multicast group works, e.g. TAK's SA group udp://239.2.3.1:6969) or
    /// tcp://HOST:PORT (a TAK Server's plain CoT input, e.g. port 8087;
    /// reconnects with backoff).
    #[arg(long, value_name = "URL")]
    pub cot: String,
    /// Scenario file (TOML) or directory of them, repeatable: the
    /// scenarios whose estimates are sent, each with its geodetic origin
    /// (origin_lat_deg / origin_lon_deg), which CoT needs. Default: the
    /// built-in paper scenario, which has none (an error).
    #[arg(long, short, value_name = "FILE|DIR")]
    pub config: Vec<PathBuf>,
    /// CoT event type (MIL-STD-2525 in CoT form).
    #[arg(long = "type", value_name = "TYPE", default_value = DEFAULT_TYPE)]
    pub cot_type: String,
    /// CoT `how` (how the position was made).
    #[arg(long, value_name = "HOW", default_value = DEFAULT_HOW)]
    pub how: String,
    /// Seconds from an event to its stale time (TAK greys the marker out
    /// then, unless a newer event came).
    #[arg(long, value_name = "SECS", default_value_t = DEFAULT_STALE.as_secs_f64())]
    pub stale_s: f64,
    /// The events' uid is PREFIX-<scenario>: one marker per scenario.
    #[arg(long, value_name = "PREFIX", default_value = "emloc")]
    pub uid_prefix: String,
    /// Stop after N events (default: until Ctrl-C).
    #[arg(long, value_name = "N")]
    pub count: Option<u64>,
    /// TCP: events kept while the server is away (the oldest go first).
    #[arg(long, value_name = "N", default_value_t = DEFAULT_QUEUE)]
    pub queue: usize,
    /// TCP: seconds a connection attempt may take.
    #[arg(long, value_name = "SECS", default_value_t = 5.0)]
    pub connect_timeout_s: f64,
    /// Seconds to wait for a zenoh peer before saying none is there (it
    /// keeps waiting).
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub wait_s: f64,
    #[command(flatten)]
    pub zenoh: crate::tools::cli::ZenohArgs,
}

fn seconds(flag: &str, v: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(v)
        .map_err(|_| crate::tools::cli::BadInput(format!("{flag} must be a number of seconds >= 0, got {v}")).into())
}

impl TakArgs {
    /// The configuration these flags give, without the network.
    ///
    /// # Errors
    /// A bad `--cot`, scenario file or number (exit status 2).
    pub fn config(&self) -> anyhow::Result<TakConfig> {
        let url: CotUrl = self.cot.parse()?;
        let mut frames = BTreeMap::new();
        for (s, path) in crate::tools::filterd::load_scenarios(&self.config)? {
            let origin = path.map_or("the built-in paper scenario (give --config FILE)".to_string(), |p| {
                p.display().to_string()
            });
            let frame = s.geodetic_frame().ok_or_else(|| TakError::NoOrigin {
                origin,
                scenario: s.name.clone(),
            })?;
            frames.insert(s.name, frame);
        }
        let stale = seconds("--stale-s", self.stale_s)?;
        Ok(TakConfig {
            url,
            frames,
            cot: CotOptions {
                cot_type: self.cot_type.clone(),
                how: self.how.clone(),
                stale,
                uid_prefix: self.uid_prefix.clone(),
            },
            count: self.count,
            queue: self.queue,
            connect_timeout: seconds("--connect-timeout-s", self.connect_timeout_s)?,
            wait_for_peer: seconds("--wait-s", self.wait_s)?,
            endpoints: self.zenoh.connect_description(),
        })
    }
}

/// `emloc tak`: check the flags, open the session, send until Ctrl-C (or
/// `--count`), then print what was sent on stderr.
///
/// # Errors
/// Bad flags or files (exit status 2), an unreachable TCP server (2), a
/// session that cannot be opened.
pub fn command(a: &TakArgs) -> anyhow::Result<()> {
    crate::tools::cli::init_tracing("warn");
    let cfg = a.config()?;
    let url = cfg.url.clone();
    let report = crate::tools::cli::networked(&a.zenoh, transport::Role::Connector, |session, token| async move {
        Ok(run(session, cfg, token, &mut std::io::stderr()).await?)
    })?;
    eprintln!(
        "sent {} CoT events to {url}; {} estimates skipped, {} events lost, {} reconnections",
        report.sent, report.skipped, report.lost, report.reconnects
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_parse_and_bad_ones_say_why() {
        let u: CotUrl = "udp://239.2.3.1:6969".parse().unwrap();
        assert_eq!(
            (u.protocol, u.host.as_str(), u.port),
            (Protocol::Udp, "239.2.3.1", 6969)
        );
        let u: CotUrl = "tcp://[::1]:8087".parse().unwrap();
        assert_eq!((u.protocol, u.host.as_str(), u.port), (Protocol::Tcp, "::1", 8087));
        assert_eq!(u.to_string(), "tcp://[::1]:8087");
        for (bad, why) in [
            ("239.2.3.1:6969", "no scheme"),
            ("http://host:1", "unknown scheme"),
            ("udp://host", "no port"),
            ("udp://:6969", "no usable host"),
            ("udp://host:0", "port 0"),
            ("udp://host:99999", "not a number"),
            ("tcp://::1:8087", "no usable host"),
        ] {
            let e = bad.parse::<CotUrl>().unwrap_err().to_string();
            assert!(e.contains(why) && !e.contains('\n'), "{bad}: {e}");
            assert!(TakError::BadUrl {
                url: bad.into(),
                why: why.into()
            }
            .is_bad_input());
        }
    }

    #[test]
    fn ce_of_a_circular_error_is_its_sigma_and_other_circles_follow() {
        // circular: P(R < r) = 1 - exp(-r^2 / 2 s^2)
        for s in [0.5, 3.0, 250.0] {
            assert!((circular_error_m(s, s, CE_PROBABILITY) - s).abs() < 1e-9 * s);
            let cep = s * (2.0f64 * 2.0f64.ln()).sqrt();
            assert!((circular_error_m(s, s, 0.5) - cep).abs() < 1e-9 * s);
        }
        // a line: the circle is the interval holding p, erf(r / s sqrt 2) = p
        let r = circular_error_m(10.0, 0.0, CE_PROBABILITY);
        assert!(
            (libm::erf(r / (10.0 * std::f64::consts::SQRT_2)) - CE_PROBABILITY).abs() < 1e-9,
            "{r}"
        );
        // in between, and monotone in the minor axis
        let mid = circular_error_m(10.0, 3.0, CE_PROBABILITY);
        assert!(r < mid && mid < 10.0, "{r} {mid}");
        assert_eq!(circular_error_m(0.0, 0.0, CE_PROBABILITY), 0.0);
        assert!((CE_PROBABILITY - (1.0 - (-0.5f64).exp())).abs() < 1e-15);
    }

    #[test]
    fn the_ellipse_angle_is_clockwise_from_east_and_the_bearing_from_north() {
        // sd 30 m along the direction 30 deg north of east (counter-clockwise)
        let t = 30f64.to_radians();
        let (s, c) = t.sin_cos();
        let (l1, l2) = (900.0, 100.0);
        let cov = [
            [l1 * c * c + l2 * s * s, (l1 - l2) * s * c, 0.0],
            [(l1 - l2) * s * c, l1 * s * s + l2 * c * c, 0.0],
            [0.0, 0.0, 16.0],
        ];
        let e = CotError::new(&cov, true);
        assert!((e.ellipse_major_m - 60.0).abs() < 1e-9 && (e.ellipse_minor_m - 20.0).abs() < 1e-9);
        assert!((e.ellipse_angle_deg - 150.0).abs() < 1e-9, "{e:?}");
        assert!((e.major_axis_bearing_deg - 60.0).abs() < 1e-9, "{e:?}");
        assert!((e.le_m - 4.0).abs() < 1e-12);
        assert!(e.cep50_m < e.ce90_m && e.ce_m < e.cep50_m);
        let mut flat = cov;
        flat[2][2] = 0.0;
        assert_eq!(CotError::new(&flat, false).le_m, UNKNOWN_ERROR);
    }

    #[test]
    fn the_queue_keeps_the_newest() {
        let q = EventQueue::new(2);
        for k in 0..5 {
            q.push(Arc::from(k.to_string()));
        }
        assert_eq!((q.len(), q.dropped()), (2, 3));
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        assert_eq!(&*rt.block_on(q.pop()), "3");
        q.unpop(Arc::from("3"));
        assert_eq!(&*rt.block_on(q.pop()), "3");
        assert_eq!(&*rt.block_on(q.pop()), "4");
        assert!(q.is_empty());
    }

    #[test]
    fn an_event_escapes_what_it_quotes_and_refuses_nan() {
        let frame = LocalFrame::new(crate::model::geodetic::Geodetic {
            lat_deg: 48.0,
            lon_deg: 11.0,
            alt_m: 0.0,
        });
        let mut e: EstimateMsg = serde_json::from_value(serde_json::json!({
            "version": crate::service::wire::WIRE_VERSION, "scenario": "a&b", "seq": 3, "t_s": 3.0,
            "mean_m": [10.0, 20.0, 0.0], "cov_m2": [[4.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 1.0]],
            "ess": 10.0, "particles": 100, "samples_tick": 4, "samples_total": 12,
            "receivers": ["r<1>"], "status": "ok", "resampled": false, "log_evidence": null,
            "velocity_mps": null, "velocity_cov_m2ps2": null, "amplitude": null
        }))
        .unwrap();
        let opts = CotOptions {
            uid_prefix: "x\"y".into(),
            ..CotOptions::default()
        };
        let xml = cot_event(&e, &frame, &opts, SystemTime::UNIX_EPOCH).unwrap();
        assert!(xml.contains(r#"uid="x&quot;y-a&amp;b""#), "{xml}");
        assert!(xml.contains(r#"receivers="r&lt;1&gt;""#), "{xml}");
        assert!(xml.contains(r#"time="1970-01-01T00:00:00.000Z""#), "{xml}");
        assert!(xml.contains(r#"stale="1970-01-01T00:01:00.000Z""#), "{xml}");
        e.mean_m[0] = f64::NAN;
        assert!(cot_event(&e, &frame, &opts, SystemTime::UNIX_EPOCH).is_none());
    }
}
