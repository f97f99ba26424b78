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
//! like a slow daemon.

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
    #[error(
        "no zenoh peer at {endpoints} after {seconds} s (watching {key}): \
         is emloc-filterd running and listening there? (--connect ENDPOINT)"
    )]
    NoPeer {
        endpoints: String,
        seconds: f64,
        key: String,
    },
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
    let connected = transport::wait_for_peer(session, wait, token).await;
    info!(key = %estimate_key, connected, "watching");
    let mut report = WatchReport::default();
    if !connected {
        if token.is_cancelled() {
            return Ok(report);
        }
        return Err(WatchError::NoPeer {
            endpoints: cfg.endpoints.clone(),
            seconds: wait.as_secs_f64(),
            key: estimate_key,
        });
    }
    // a peer is there: is it a daemon of the scenario watched?
    let replies = tokio::select! {
        _ = token.cancelled() => return Ok(report),
        r = transport::get(session, health_key.clone(), HEALTH_QUERY) => r.unwrap_or_default(),
    };
    let daemons: Vec<String> = replies
        .iter()
        .map(|r| r.decode::<HealthMsg>().map_or_else(|_| r.key.clone(), |h| h.scenario))
        .collect();
    let found = if daemons.is_empty() {
        format!("no daemon answered on {health_key} yet")
    } else {
        format!("daemon of {} answered", daemons.join(", "))
    };
    writeln!(
        status,
        "connected to {}; {found}; waiting for estimates on {estimate_key}",
        cfg.endpoints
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
                        if cfg.json {
                            writeln!(out, "{}", serde_json::to_string(&e).expect("an estimate serialises"))?;
                        } else {
                            let g = truth.get(&e.scenario).and_then(|m| m.get(&e.seq)).copied();
                            writeln!(out, "{}", format_estimate(&e, g))?;
                        }
                        out.flush()?;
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

async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}
