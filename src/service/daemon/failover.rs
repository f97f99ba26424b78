//! Failover of one scenario between daemons, with zenoh liveliness tokens
//! (docs/OPERATIONS.md, "Failover"; the keys are in docs/WIRE.md).
//!
//! ```text
//! emloc/v1/<scenario>/daemon/primary/<id>   held while daemon <id> serves the scenario
//! emloc/v1/<scenario>/daemon/standby/<id>   held while daemon <id> stands by for it
//! ```
//!
//! zenoh removes a token for every peer when the link to its session
//! closes, so a killed daemon's token goes at once. Each daemon watches
//! the scenario's tokens (a liveliness subscriber with history) and keeps
//! a [`View`] of them; what it does is a pure function of that view
//! ([`elect`], [`yields_to`]):
//!
//! - **A standby takes over** when no primary token has been alive for
//!   `takeover_after` (from its start, or from the last primary's
//!   disappearance) and its id is the smallest of the live standbys'. The
//!   others keep waiting, now watching the new primary.
//! - **A daemon started without `--standby`** first waits until it is
//!   connected to a peer, at most `discover` (the binary gives
//!   [`DISCOVERY`] when it has somewhere to connect to, zero when it only
//!   listens), and looks at the tokens its peers hold: if a primary is
//!   alive it stands by instead, as if started with `--standby`; else it
//!   serves. So a primary that comes back after a standby took over
//!   becomes the standby.
//! - **Two primaries** (a start that missed the other's token, two
//!   standbys that each thought they were the smallest, a network
//!   partition that healed): the one with the larger id steps down to
//!   standby; the smallest id keeps serving.
//!
//! Taking over: declare the primary token (first, so that the other
//! standbys see it), undeclare the standby token, then serve the scenario
//! the normal daemon path ([`ServeFn`]: in `emloc-filterd`, the shared
//! filter pool of [`super::Daemon`]): it reads the
//! checkpoint now (a standby never reads nor writes it before), so with a
//! checkpoint file shared with the old primary the filter resumes from the
//! old primary's last checkpoint, and otherwise from the prior. Its health
//! says so in [`FailoverHealth`].
//!
//! Ids are compared as strings (byte order) and must be unique per
//! scenario: two daemons with one id are one token to zenoh, and a standby
//! that sees a primary token of its own id waits.

use std::collections::BTreeSet;
use std::time::{Duration, Instant, SystemTime};

use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use super::run::{DaemonConfig, DaemonReport};
use crate::service::keys::{self, DaemonToken, Topics};
use crate::service::transport::{self, LivelinessToken, LivelinessWatch, Session, TransportError};
use crate::service::wire::{FailoverHealth, FailoverRole};

/// Longest a daemon started without `--standby`, with somewhere to
/// connect to, waits for a link before it looks for a live primary.
pub const DISCOVERY: Duration = Duration::from_secs(1);

/// Default of `--takeover-after-s`.
pub const DEFAULT_TAKEOVER_AFTER: Duration = Duration::from_secs(2);

/// How often a standby logs that it is standing by.
pub const STANDBY_LOG_EVERY: Duration = Duration::from_secs(10);

/// Failover options of a daemon (the same for every scenario it serves).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FailoverConfig {
    /// The daemon's id in its tokens; `None`: the zenoh session id.
    pub daemon_id: Option<String>,
    /// Start as a standby: serve only once no primary is alive.
    pub standby: bool,
    /// How long no primary must be alive before a standby takes over.
    pub takeover_after: Duration,
    /// Started without `--standby`: how long to wait for a first link
    /// (then for the peers' tokens) before looking for a live primary;
    /// zero: serve at once unless a primary is already known.
    pub discover: Duration,
}

impl Default for FailoverConfig {
    fn default() -> Self {
        Self {
            daemon_id: None,
            standby: false,
            takeover_after: DEFAULT_TAKEOVER_AFTER,
            discover: Duration::ZERO,
        }
    }
}

/// The live daemon tokens of one scenario, by id.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct View {
    pub primaries: BTreeSet<String>,
    pub standbys: BTreeSet<String>,
}

impl View {
    /// Apply a token's appearance (`alive`) or disappearance.
    pub fn apply(&mut self, role: FailoverRole, daemon: &str, alive: bool) {
        let set = match role {
            FailoverRole::Primary => &mut self.primaries,
            FailoverRole::Standby => &mut self.standbys,
        };
        if alive {
            set.insert(daemon.to_string());
        } else {
            set.remove(daemon);
        }
    }
}

/// What a waiting daemon does now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Serve the scenario.
    TakeOver,
    /// A primary is alive: wait for its token to go.
    PrimaryAlive,
    /// No primary, but not for `grace` yet.
    Grace,
    /// No primary for long enough, but a standby with a smaller id is
    /// alive: it takes over.
    Defer,
}

/// The election of a waiting daemon `me`: take over when no primary token
/// is alive (one of `me`'s own id counts: another process with the same id,
/// or `me`'s token on its way out), none has been for `grace`
/// (`absent_for`: since when; `None` while one is), and, if `defer`,
/// no live standby has a smaller id than `me`.
pub fn elect(view: &View, me: &str, absent_for: Option<Duration>, grace: Duration, defer: bool) -> Decision {
    if !view.primaries.is_empty() {
        return Decision::PrimaryAlive;
    }
    if absent_for.is_none_or(|a| a < grace) {
        return Decision::Grace;
    }
    if defer && view.standbys.iter().any(|s| s.as_str() < me) {
        return Decision::Defer;
    }
    Decision::TakeOver
}

/// The primary a serving daemon `me` steps down for: the smallest id of the
/// other live primaries, if it is smaller than `me`.
pub fn yields_to<'a>(view: &'a View, me: &str) -> Option<&'a str> {
    view.primaries
        .iter()
        .map(String::as_str)
        .find(|p| *p != me)
        .filter(|p| *p < me)
}

/// What one scenario's failover did, returned when it stops.
#[derive(Debug, Clone)]
pub struct FailoverReport {
    pub daemon_id: String,
    /// Its role when it stopped.
    pub role: FailoverRole,
    pub takeovers: u64,
    pub step_downs: u64,
    /// The report of the last time it served, if it did.
    pub served: Option<DaemonReport>,
}

/// How a daemon serves a scenario once it is primary: declare its topics,
/// run its filter until the token is cancelled, hand back its report (in
/// a daemon of many scenarios, on the shared filter pool:
/// [`super::Daemon::add_scenario_with_failover`]).
pub type ServeFn<'a> = dyn Fn(
        DaemonConfig,
        CancellationToken,
    ) -> std::pin::Pin<Box<dyn std::future::Future<Output = Result<DaemonReport, TransportError>> + Send + 'a>>
    + Send
    + Sync
    + 'a;

/// Serve `cfg`'s scenario with failover until `token` is cancelled or the
/// session closes: stand by or serve (with `serve`) as the module docs
/// say, declaring the scenario's primary or standby token for `session`.
/// Does not close the session (one session serves several scenarios).
///
/// # Errors
/// [`TransportError`] when the daemon id is not one key chunk, when a
/// token or the liveliness subscriber cannot be declared, or when serving
/// fails to declare its subscribers and publishers.
pub async fn serve_scenario(
    session: &Session,
    cfg: DaemonConfig,
    fo: &FailoverConfig,
    token: &CancellationToken,
    serve: &ServeFn<'_>,
) -> Result<FailoverReport, TransportError> {
    let topics = Topics::new(&cfg.scenario.name)?;
    let me = fo.daemon_id.clone().unwrap_or_else(|| transport::session_id(session));
    // checks the id before anything is declared
    topics.daemon_token(FailoverRole::Primary, &me)?;
    let watch = transport::watch_liveliness(session, topics.daemon_tokens()).await?;
    let mut s = Supervisor {
        session,
        topics,
        me: me.clone(),
        watch,
        view: View::default(),
        absent_since: Some(Instant::now()),
        health: FailoverHealth {
            daemon_id: me,
            role: FailoverRole::Standby,
            started_as_standby: fo.standby,
            takeovers: 0,
            taken_over_at_unix_s: None,
            from_checkpoint_tick: None,
            step_downs: 0,
        },
        served: None,
        standby_token: None,
    };
    // a daemon started normally only looks for a primary, once it has a
    // link (and the peers' tokens have had time to come: wait_for_peer
    // waits a little after the first link), holding no standby token
    let mut standing_by = fo.standby;
    if !standing_by && !fo.discover.is_zero() {
        transport::wait_for_peer(session, fo.discover, token).await;
    }
    let result = loop {
        let grace = if standing_by { fo.takeover_after } else { Duration::ZERO };
        match s.wait(standing_by, grace, token).await? {
            Waited::Stopped => break Ok(()),
            Waited::PrimarySeen => {
                warn!(scenario = %s.topics.scenario(), daemon = %s.me, primaries = ?s.view.primaries,
                      "another daemon is primary for the scenario: standing by");
                standing_by = true;
                continue;
            }
            Waited::TakeOver => {}
        }
        let takeover = standing_by;
        match s.serve(&cfg, takeover, token, serve).await? {
            Served::Stopped => break Ok(()),
            Served::SteppedDown => standing_by = true,
        }
    };
    result.map(|()| FailoverReport {
        daemon_id: s.me,
        role: s.health.role,
        takeovers: s.health.takeovers,
        step_downs: s.health.step_downs,
        served: s.served,
    })
}

enum Waited {
    TakeOver,
    /// Looking for a primary (started without `--standby`), one was found.
    PrimarySeen,
    Stopped,
}

enum Served {
    Stopped,
    SteppedDown,
}

struct Supervisor<'a> {
    session: &'a Session,
    topics: Topics,
    me: String,
    watch: LivelinessWatch,
    view: View,
    /// Since when no primary token has been alive (`None` while one is).
    absent_since: Option<Instant>,
    health: FailoverHealth,
    served: Option<DaemonReport>,
    /// The standby token between the decision to take over and the
    /// declaration of the primary token.
    standby_token: Option<LivelinessToken>,
}

impl Supervisor<'_> {
    /// Apply one liveliness change; `false` once the session is closed.
    fn apply(&mut self, change: Option<transport::Liveliness>) -> bool {
        let Some(change) = change else { return false };
        match keys::parse_daemon_token(&change.key) {
            Some(DaemonToken { scenario, role, daemon }) if scenario == self.topics.scenario() => {
                debug!(scenario = %scenario, role = %role, daemon = %daemon, alive = change.alive, "daemon token");
                let had_primary = !self.view.primaries.is_empty();
                self.view.apply(role, &daemon, change.alive);
                match (had_primary, self.view.primaries.is_empty()) {
                    (true, true) => self.absent_since = Some(Instant::now()),
                    (_, false) => self.absent_since = None,
                    (false, true) => {}
                }
            }
            _ => debug!(key = %change.key, "not a daemon token of this scenario"),
        }
        true
    }

    fn token_key(&self, role: FailoverRole) -> String {
        self.topics
            .daemon_token(role, &self.me)
            .expect("the id was checked at the start")
    }

    /// Wait (holding the standby token if `standing_by`) until this daemon
    /// is to serve, a primary is found (when not `standing_by`), or `token`
    /// is cancelled.
    async fn wait(
        &mut self,
        standing_by: bool,
        grace: Duration,
        token: &CancellationToken,
    ) -> Result<Waited, TransportError> {
        let held = if standing_by {
            Some(transport::declare_token(self.session, self.token_key(FailoverRole::Standby)).await?)
        } else {
            None
        };
        if standing_by {
            info!(scenario = %self.topics.scenario(), daemon = %self.me, takeover_after_s = grace.as_secs_f64(),
                  primaries = ?self.view.primaries, "standby: watching the primary's token");
        }
        let mut next_log = tokio::time::Instant::now() + STANDBY_LOG_EVERY;
        let outcome = loop {
            while let Some(change) = self.watch.try_recv() {
                self.apply(Some(change));
            }
            let now = Instant::now();
            let absent_for = self.absent_since.map(|t| now.saturating_duration_since(t));
            let decision = elect(&self.view, &self.me, absent_for, grace, standing_by);
            match decision {
                Decision::TakeOver => break Waited::TakeOver,
                Decision::PrimaryAlive if !standing_by => break Waited::PrimarySeen,
                _ => {}
            }
            let wake = match (decision, self.absent_since) {
                (Decision::Grace, Some(t)) => Some(tokio::time::Instant::from_std(t + grace)),
                _ => None,
            };
            tokio::select! {
                _ = token.cancelled() => break Waited::Stopped,
                change = self.watch.recv() => {
                    if !self.apply(change) {
                        break Waited::Stopped;
                    }
                }
                _ = sleep_until(wake) => {}
                _ = tokio::time::sleep_until(next_log), if standing_by => {
                    next_log += STANDBY_LOG_EVERY;
                    info!(scenario = %self.topics.scenario(), daemon = %self.me, role = "standby",
                          state = ?decision, primaries = ?self.view.primaries, standbys = ?self.view.standbys,
                          takeovers = self.health.takeovers, "failover health");
                }
            }
        };
        if !matches!(outcome, Waited::TakeOver) {
            undeclare(held).await;
            return Ok(outcome);
        }
        self.standby_token = held;
        Ok(outcome)
    }

    /// Serve the scenario holding the primary token until `token` is
    /// cancelled, the session closes, or another primary with a smaller id
    /// is found (then stop serving).
    async fn serve(
        &mut self,
        cfg: &DaemonConfig,
        takeover: bool,
        token: &CancellationToken,
        serve: &ServeFn<'_>,
    ) -> Result<Served, TransportError> {
        let primary = transport::declare_token(self.session, self.token_key(FailoverRole::Primary)).await?;
        // the primary token first, then the standby token goes: another
        // standby sees one or the other all along, never neither
        undeclare(self.standby_token.take()).await;
        self.health.role = FailoverRole::Primary;
        if takeover {
            self.health.takeovers += 1;
            self.health.taken_over_at_unix_s = Some(unix_now_s());
            warn!(scenario = %self.topics.scenario(), daemon = %self.me, takeovers = self.health.takeovers,
                  "no primary alive: taking the scenario over");
        } else {
            info!(scenario = %self.topics.scenario(), daemon = %self.me, "no other primary: serving");
        }
        let mut cfg = cfg.clone();
        cfg.failover = Some(self.health.clone());
        let stop = CancellationToken::new();
        let serving = serve(cfg, stop.clone());
        tokio::pin!(serving);
        let mut outcome = None;
        let result = loop {
            tokio::select! {
                result = &mut serving => break result,
                _ = token.cancelled(), if outcome.is_none() => {
                    outcome = Some(Served::Stopped);
                    stop.cancel();
                }
                change = self.watch.recv(), if outcome.is_none() => {
                    if !self.apply(change) {
                        outcome = Some(Served::Stopped);
                        stop.cancel();
                    } else if let Some(other) = yields_to(&self.view, &self.me) {
                        warn!(scenario = %self.topics.scenario(), daemon = %self.me, other = %other,
                              "another primary with a smaller id serves the scenario: stepping down");
                        self.health.step_downs += 1;
                        outcome = Some(Served::SteppedDown);
                        stop.cancel();
                    }
                }
            }
        };
        undeclare(Some(primary)).await;
        self.health.role = FailoverRole::Standby;
        self.served = Some(result?);
        // serving ended by itself: the session is closing
        Ok(outcome.unwrap_or(Served::Stopped))
    }
}

async fn undeclare(token: Option<LivelinessToken>) {
    if let Some(t) = token {
        let key = t.key().to_string();
        if let Err(e) = t.undeclare().await {
            debug!(key = %key, reason = %e, "token not undeclared (the session is closing)");
        }
    }
}

fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(primaries: &[&str], standbys: &[&str]) -> View {
        View {
            primaries: primaries.iter().map(|s| s.to_string()).collect(),
            standbys: standbys.iter().map(|s| s.to_string()).collect(),
        }
    }

    const GRACE: Duration = Duration::from_secs(2);
    const LONG: Option<Duration> = Some(Duration::from_secs(3));

    #[test]
    fn a_standby_waits_while_a_primary_lives() {
        let v = view(&["p"], &["b"]);
        assert_eq!(elect(&v, "b", None, GRACE, true), Decision::PrimaryAlive);
        // even if the clock says long ago: the token is what counts
        assert_eq!(elect(&v, "b", LONG, GRACE, true), Decision::PrimaryAlive);
        // a primary token with the standby's own id (a duplicate id)
        assert_eq!(
            elect(&view(&["b"], &["b"]), "b", LONG, GRACE, true),
            Decision::PrimaryAlive
        );
    }

    #[test]
    fn a_standby_takes_over_after_the_grace_period_only() {
        let v = view(&[], &["b"]);
        assert_eq!(
            elect(&v, "b", Some(Duration::from_millis(1999)), GRACE, true),
            Decision::Grace
        );
        assert_eq!(elect(&v, "b", Some(GRACE), GRACE, true), Decision::TakeOver);
        assert_eq!(elect(&v, "b", None, GRACE, true), Decision::Grace);
        // its own token need not have come back to it yet
        assert_eq!(elect(&view(&[], &[]), "b", LONG, GRACE, true), Decision::TakeOver);
    }

    #[test]
    fn of_several_standbys_the_smallest_id_takes_over() {
        let v = view(&[], &["b", "c", "d"]);
        let takers: Vec<&str> = ["b", "c", "d"]
            .into_iter()
            .filter(|me| elect(&v, me, LONG, GRACE, true) == Decision::TakeOver)
            .collect();
        assert_eq!(takers, ["b"]);
        assert_eq!(elect(&v, "c", LONG, GRACE, true), Decision::Defer);
        // the smallest one is gone: the next one
        let v = view(&[], &["c", "d"]);
        assert_eq!(elect(&v, "c", LONG, GRACE, true), Decision::TakeOver);
        assert_eq!(elect(&v, "d", LONG, GRACE, true), Decision::Defer);
        // byte order: "a10" < "a9"
        assert_eq!(
            elect(&view(&[], &["a10", "a9"]), "a9", LONG, GRACE, true),
            Decision::Defer
        );
    }

    #[test]
    fn a_daemon_started_normally_does_not_defer_to_standbys() {
        let v = view(&[], &["a"]);
        assert_eq!(elect(&v, "z", LONG, GRACE, false), Decision::TakeOver);
        assert_eq!(
            elect(&view(&["p"], &[]), "z", LONG, GRACE, false),
            Decision::PrimaryAlive
        );
    }

    #[test]
    fn of_two_primaries_the_larger_id_yields() {
        let v = view(&["a", "b"], &[]);
        assert_eq!(yields_to(&v, "b"), Some("a"));
        assert_eq!(yields_to(&v, "a"), None);
        assert_eq!(yields_to(&view(&["b"], &[]), "b"), None);
        assert_eq!(yields_to(&view(&["a", "b", "c"], &[]), "c"), Some("a"));
        assert_eq!(yields_to(&view(&[], &["a"]), "b"), None);
    }

    #[test]
    fn the_view_follows_appearances_and_disappearances() {
        let mut v = View::default();
        v.apply(FailoverRole::Primary, "a", true);
        v.apply(FailoverRole::Standby, "b", true);
        v.apply(FailoverRole::Primary, "a", true);
        assert_eq!(v, view(&["a"], &["b"]));
        v.apply(FailoverRole::Primary, "a", false);
        v.apply(FailoverRole::Standby, "c", false);
        assert_eq!(v, view(&[], &["b"]));
    }
}
