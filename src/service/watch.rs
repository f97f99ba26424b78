//! Watching live estimates: subscribe to `emloc/v1/<scenario>/estimate`
//! (every scenario by default) and the matching truth topic, and print one
//! line per estimate: human-readable with the error against the truth when
//! the truth of that step has been seen, or (`--json`) the estimate message
//! as one JSON object per line, exactly the fields of
//! [`crate::service::wire::EstimateMsg`] (docs/WIRE.md).
//!
//! Estimates go to `out`; what the watcher finds on the way goes to
//! `status` (stderr for `emloc watch`), one line each: no peer within
//! [`WatchConfig::wait_for_peer`] is an error naming the endpoints tried
//! ([`WatchError::NoPeer`]); once connected, whether a daemon answers a
//! health query, and a line when no estimate has come after the same wait
//! ("connected, but no estimate yet"), so a mistyped port never looks
//! like a slow daemon. A watcher that starts after a run (or in the middle
//! of one) first prints each daemon's last estimate, which a daemon sends
//! as the reply to a get on its estimate key, as late joiners get it.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::time::Duration;

use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::service::keys::{self, Topics};
use crate::service::transport::{self, Session, TransportError};
use crate::service::wire::{EstimateMsg, HealthMsg, TruthMsg};

/// What to watch and when to stop.
#[derive(Debug, Clone)]
pub struct WatchConfig {
    /// One scenario, or every scenario.
    pub scenario: Option<String>,
    /// Print JSON lines instead of text.
    pub json: bool,
    /// Stop after this many estimates.
    pub count: Option<u64>,
    /// Stop after this long.
    pub timeout: Option<Duration>,
    /// Fail when no zenoh peer (a daemon, a router) is connected after
    /// this long (or after `timeout`, if shorter); default 10 s.
    pub wait_for_peer: Duration,
    /// Where the session connects, for messages (e.g. `tcp/127.0.0.1:7448`).
    pub endpoints: String,
}

impl Default for WatchConfig {
    fn default() -> Self {
        Self {
            scenario: None,
            json: false,
            count: None,
            timeout: None,
            wait_for_peer: DEFAULT_WAIT_FOR_PEER,
            endpoints: crate::service::transport::DEFAULT_ENDPOINT.to_string(),
        }
    }
}

/// How long the watcher waits for a peer by default.
pub const DEFAULT_WAIT_FOR_PEER: Duration = Duration::from_secs(10);

/// How long the watcher waits for a daemon's health reply once connected.
const HEALTH_QUERY: Duration = Duration::from_secs(2);

/// How watching failed.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("writing the output: {0}")]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    NoPeer(#[from] NoPeer),
    #[error("timed out after {seconds} s with {got} of {want} estimates on {key}{why}")]
    Timeout {
        seconds: f64,
        got: u64,
        want: u64,
        key: String,
        /// Why none came, when none did.
        why: String,
    },
}

/// No zenoh peer within the wait: the message every viewer (watch,
/// `export --live`, the page server) gives, naming where it dialled.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "no zenoh peer at {endpoints} after {seconds} s ({what}): \
     is emloc-filterd running and listening there? (--connect ENDPOINT)"
)]
pub struct NoPeer {
    pub endpoints: String,
    pub seconds: f64,
    /// What the viewer was after, e.g. `watching emloc/v1/paper/estimate`.
    pub what: String,
}

/// What a viewer found once connected: the scenarios whose daemon
/// answered a health query (none: a peer, but no daemon of that key yet).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Reached {
    pub daemons: Vec<String>,
}

impl Reached {
    /// `daemon of paper answered`, or `no daemon answered on <key> yet`.
    pub fn describe(&self, health_key: &str) -> String {
        if self.daemons.is_empty() {
            format!("no daemon answered on {health_key} yet")
        } else {
            format!("daemon of {} answered", self.daemons.join(", "))
        }
    }
}

/// Wait up to `wait` for a zenoh peer (a daemon, a router), then ask
/// `health_key` (wildcards allowed) which daemons answer: what `emloc
/// watch`, `emloc export --live` and `emloc web` do first, so that a
/// mistyped port is one clear error, not a silent wait. `Ok(None)` when
/// `token` is cancelled meanwhile.
///
/// # Errors
/// [`NoPeer`] when no peer is connected within `wait` (`endpoints` and
/// `what` fill its message).
pub async fn reach(
    session: &Session,
    wait: Duration,
    health_key: &str,
    endpoints: &str,
    what: &str,
    token: &CancellationToken,
) -> Result<Option<Reached>, NoPeer> {
    if !transport::wait_for_peer(session, wait, token).await {
        if token.is_cancelled() {
            return Ok(None);
        }
        return Err(NoPeer {
            endpoints: endpoints.to_string(),
            seconds: wait.as_secs_f64(),
            what: what.to_string(),
        });
    }
    let replies = tokio::select! {
        _ = token.cancelled() => return Ok(None),
        r = transport::get(session, health_key.to_string(), HEALTH_QUERY) => r.unwrap_or_default(),
    };
    let daemons = replies
        .iter()
        .map(|r| r.decode::<HealthMsg>().map_or_else(|_| r.key.clone(), |h| h.scenario))
        .collect();
    Ok(Some(Reached { daemons }))
}

/// What was watched.
#[derive(Debug, Clone, Default)]
pub struct WatchReport {
    pub estimates: u64,
    /// Payloads that did not decode.
    pub undecodable: u64,
    pub last: Option<EstimateMsg>,
}

/// The key of the estimates watched: one scenario's
/// (`emloc/v1/<scenario>/estimate`), or every scenario's.
///
/// # Errors
/// [`TransportError`] when `scenario` is not a valid key chunk.
pub fn estimate_key(scenario: Option<&str>) -> Result<String, TransportError> {
    match scenario {
        Some(s) => Ok(Topics::new(s).map_err(TransportError::from)?.estimate()),
        None => Ok(keys::all_estimates()),
    }
}

/// One human-readable line for an estimate; with the truth position, the
/// error (estimate minus truth) in x and y.
pub fn format_estimate(e: &EstimateMsg, truth_m: Option<[f64; 3]>) -> String {
    let sd = |i: usize| e.cov_m2[i][i].max(0.0).sqrt();
    let err = match truth_m {
        Some(g) => format!("  err x {:>8.1} y {:>8.1} m", e.mean_m[0] - g[0], e.mean_m[1] - g[1]),
        None => String::new(),
    };
    format!(
        "{} k {:>4} t {:>7.1} s  x {:>10.1} y {:>10.1} m  sd {:>7.1} {:>7.1} m{}  ess {:>6.1}/{}  rx {}  {}",
        e.scenario,
        e.seq,
        e.t_s,
        e.mean_m[0],
        e.mean_m[1],
        sd(0),
        sd(1),
        err,
        e.ess,
        e.particles,
        e.receivers.len(),
        e.status
    )
}

/// Print estimates to `out` until `cfg.count` estimates, `cfg.timeout`, or
/// cancellation, and what the watcher finds to `status` (one line each);
/// then close `session`.
///
/// # Errors
/// [`WatchError::NoPeer`] when no peer is connected in
/// `cfg.wait_for_peer`; [`WatchError::Timeout`] when a count was asked for
/// and not reached in time; transport and output errors.
pub async fn run(
    session: Session,
    cfg: WatchConfig,
    token: CancellationToken,
    out: &mut (dyn Write + Send),
    status: &mut (dyn Write + Send),
) -> Result<WatchReport, WatchError> {
    let result = watch(&session, &cfg, &token, out, status).await;
    transport::close(session).await;
    result
}

async fn watch(
    session: &Session,
    cfg: &WatchConfig,
    token: &CancellationToken,
    out: &mut (dyn Write + Send),
    status: &mut (dyn Write + Send),
) -> Result<WatchReport, WatchError> {
    let started = tokio::time::Instant::now();
    let estimate_key = estimate_key(cfg.scenario.as_deref())?;
    let (truth_key, health_key) = match &cfg.scenario {
        Some(s) => {
            let t = Topics::new(s).map_err(TransportError::from)?;
            (t.truth(), t.health())
        }
        None => (keys::all_truths(), keys::all_health()),
    };
    let estimates = transport::subscribe(session, estimate_key.clone()).await?;
    let truths = transport::subscribe(session, truth_key).await?;
    let wait = cfg.timeout.map_or(cfg.wait_for_peer, |t| t.min(cfg.wait_for_peer));
    let mut report = WatchReport::default();
    let what = format!("watching {estimate_key}");
    let Some(reached) = reach(session, wait, &health_key, &cfg.endpoints, &what, token).await? else {
        return Ok(report);
    };
    info!(key = %estimate_key, connected = true, "watching");
    let daemons = &reached.daemons;
    writeln!(
        status,
        "connected to {}; {}; waiting for estimates on {estimate_key}",
        cfg.endpoints,
        reached.describe(&health_key)
    )?;
    status.flush()?;
    let none_yet = |waited: f64| {
        if daemons.is_empty() {
            format!("connected, but no daemon answered on {health_key} and no estimate came in {waited:.0} s")
        } else {
            format!(
                "connected, and the daemon answers, but no estimate came in {waited:.0} s: \
                 it publishes one per tick with samples (are the receivers publishing?)"
            )
        }
    };
    let mut quiet_note = Some(tokio::time::Instant::now() + cfg.wait_for_peer);
    let deadline = cfg.timeout.map(|t| started + t);
    // truth by scenario and step, the most recent few hundred
    let mut truth: HashMap<String, BTreeMap<u64, [f64; 3]>> = HashMap::new();
    // a late joiner starts from each daemon's last estimate (a daemon
    // answers a get on its estimate key with it), unless the live stream
    // already holds it: what the subscriber queued meanwhile comes first,
    // then a last estimate newer than all of those; its live copy, if one
    // comes, is not shown again
    let replies = tokio::select! {
        _ = token.cancelled() => return Ok(report),
        r = transport::get(session, estimate_key.clone(), HEALTH_QUERY) => r.unwrap_or_default(),
    };
    let mut first: Vec<EstimateMsg> = Vec::new();
    while let Ok(Some(r)) = tokio::time::timeout(Duration::ZERO, estimates.recv()).await {
        match r.decode::<EstimateMsg>() {
            Ok(e) => first.push(e),
            Err(err) => {
                report.undecodable += 1;
                warn!(key = %r.key, reason = %err, "undecodable estimate");
            }
        }
    }
    let mut last: Vec<EstimateMsg> = replies.iter().filter_map(|r| r.decode().ok()).collect();
    last.sort_by(|a, b| a.scenario.cmp(&b.scenario));
    let mut shown_last: HashMap<String, u64> = HashMap::new();
    for e in last {
        if !first.iter().any(|q| q.scenario == e.scenario && q.seq >= e.seq) {
            shown_last.insert(e.scenario.clone(), e.seq);
            first.push(e);
        }
    }
    for e in first {
        if cfg.count.is_some_and(|n| report.estimates >= n) {
            break;
        }
        show(out, cfg.json, &e, &truth)?;
        report.estimates += 1;
        report.last = Some(e);
    }
    loop {
        if cfg.count.is_some_and(|n| report.estimates >= n) {
            break;
        }
        tokio::select! {
            biased;
            _ = token.cancelled() => break,
            _ = sleep_until(deadline) => {
                if let Some(want) = cfg.count {
                    let seconds = cfg.timeout.unwrap_or_default().as_secs_f64();
                    return Err(WatchError::Timeout {
                        seconds,
                        got: report.estimates,
                        want,
                        key: estimate_key,
                        why: if report.estimates == 0 { format!(" ({})", none_yet(seconds)) } else { String::new() },
                    });
                }
                break;
            }
            _ = sleep_until(quiet_note) => {
                quiet_note = None;
                if report.estimates == 0 {
                    writeln!(status, "{}", none_yet(cfg.wait_for_peer.as_secs_f64()))?;
                    status.flush()?;
                }
            }
            r = truths.recv() => {
                let Some(r) = r else { break };
                if let Ok(t) = r.decode::<TruthMsg>() {
                    let m = truth.entry(t.scenario).or_default();
                    m.insert(t.seq, t.position_m);
                    while m.len() > 512 {
                        m.pop_first();
                    }
                }
            }
            r = estimates.recv() => {
                let Some(r) = r else { break };
                match r.decode::<EstimateMsg>() {
                    Ok(e) => {
                        if let Some(shown) = shown_last.get(&e.scenario).copied() {
                            if e.seq >= shown {
                                shown_last.remove(&e.scenario);
                            }
                            if e.seq == shown {
                                continue;
                            }
                        }
                        show(out, cfg.json, &e, &truth)?;
                        report.estimates += 1;
                        report.last = Some(e);
                    }
                    Err(err) => {
                        report.undecodable += 1;
                        warn!(key = %r.key, reason = %err, "undecodable estimate");
                    }
                }
            }
        }
    }
    Ok(report)
}

/// Print one estimate: a JSON line, or a text line with its error against
/// the truth of its step when that has been seen.
fn show(
    out: &mut (dyn Write + Send),
    json: bool,
    e: &EstimateMsg,
    truth: &HashMap<String, BTreeMap<u64, [f64; 3]>>,
) -> std::io::Result<()> {
    if json {
        writeln!(out, "{}", serde_json::to_string(e).expect("an estimate serialises"))?;
    } else {
        let g = truth.get(&e.scenario).and_then(|m| m.get(&e.seq)).copied();
        writeln!(out, "{}", format_estimate(e, g))?;
    }
    out.flush()
}

async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}
