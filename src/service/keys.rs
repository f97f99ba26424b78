//! Every zenoh key expression of emloc, in one place.
//!
//! ```text
//! emloc/v1/<scenario>/rx/<receiver>/sample   one receiver's samples (SampleMsg)
//! emloc/v1/<scenario>/estimate               the daemon's estimates (EstimateMsg)
//! emloc/v1/<scenario>/truth                  simulated truth, for scoring only (TruthMsg)
//! emloc/v1/<scenario>/health                 the daemon's health, JSON (HealthMsg); also a queryable
//! emloc/v1/<scenario>/cloud                  a weighted subsample of the particle cloud (CloudMsg)
//! emloc/v1/<scenario>/daemon/primary/<id>    liveliness token of the daemon serving the scenario
//! emloc/v1/<scenario>/daemon/standby/<id>    liveliness token of a standby daemon of the scenario
//! emloc/v1/<scenario>/declare                a queryable: a get with a scenario document starts it
//! emloc/v1/<scenario>/recorder               no data: what `emloc-rx --wait-recorder` probes for a recorder
//! ```
//!
//! The `daemon/...` keys carry no data: they are zenoh liveliness tokens,
//! alive as long as the declaring session (docs/OPERATIONS.md, Failover).
//!
//! `v1` is the version of this key space, independent of the message
//! version inside the payloads (`wire::WIRE_VERSION`). A scenario name and
//! a receiver id are each one chunk (`[A-Za-z0-9_-]{1,64}`, the rule of
//! [`crate::model::scenario::check_key_chunk`]), so no name can smuggle a `/`, a
//! wildcard or a `$` into a key.

use crate::model::scenario::check_key_chunk;
pub use crate::service::wire::FailoverRole;

/// First chunk of every key.
pub const ROOT: &str = "emloc";
/// Version chunk of the key space.
pub const KEY_VERSION: &str = "v1";

/// A scenario name or receiver id that cannot be a key chunk.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what} {name:?} cannot be a key chunk: {reason}")]
pub struct KeyError {
    pub what: &'static str,
    pub name: String,
    pub reason: String,
}

fn chunk(what: &'static str, name: &str) -> Result<(), KeyError> {
    check_key_chunk(name).map_err(|reason| KeyError {
        what,
        name: name.to_string(),
        reason,
    })
}

/// The keys of one scenario.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    scenario: String,
}

impl Topics {
    /// # Errors
    /// [`KeyError`] when `scenario` is not one key chunk.
    pub fn new(scenario: &str) -> Result<Self, KeyError> {
        chunk("scenario", scenario)?;
        Ok(Self {
            scenario: scenario.to_string(),
        })
    }

    pub fn scenario(&self) -> &str {
        &self.scenario
    }

    /// `emloc/v1/<scenario>/rx/<receiver>/sample`.
    ///
    /// # Errors
    /// [`KeyError`] when `receiver` is not one key chunk.
    pub fn sample(&self, receiver: &str) -> Result<String, KeyError> {
        chunk("receiver", receiver)?;
        Ok(format!("{ROOT}/{KEY_VERSION}/{}/rx/{receiver}/sample", self.scenario))
    }

    /// `emloc/v1/<scenario>/rx/*/sample`: every receiver of the scenario.
    pub fn all_samples(&self) -> String {
        format!("{ROOT}/{KEY_VERSION}/{}/rx/*/sample", self.scenario)
    }

    /// `emloc/v1/<scenario>/estimate`.
    pub fn estimate(&self) -> String {
        format!("{ROOT}/{KEY_VERSION}/{}/estimate", self.scenario)
    }

    /// `emloc/v1/<scenario>/truth`.
    pub fn truth(&self) -> String {
        format!("{ROOT}/{KEY_VERSION}/{}/truth", self.scenario)
    }

    /// `emloc/v1/<scenario>/health`: the daemon's health (published, and
    /// answered on query).
    pub fn health(&self) -> String {
        format!("{ROOT}/{KEY_VERSION}/{}/health", self.scenario)
    }

    /// `emloc/v1/<scenario>/cloud`: a weighted subsample of the particles.
    pub fn cloud(&self) -> String {
        format!("{ROOT}/{KEY_VERSION}/{}/cloud", self.scenario)
    }

    /// `emloc/v1/<scenario>/daemon/<role>/<daemon>`: the liveliness token
    /// of daemon `daemon` in `role` for this scenario.
    ///
    /// # Errors
    /// [`KeyError`] when `daemon` is not one key chunk.
    pub fn daemon_token(&self, role: FailoverRole, daemon: &str) -> Result<String, KeyError> {
        chunk("daemon id", daemon)?;
        Ok(format!(
            "{ROOT}/{KEY_VERSION}/{}/daemon/{}/{daemon}",
            self.scenario,
            role.as_str()
        ))
    }

    /// `emloc/v1/<scenario>/daemon/*/*`: every daemon token of the scenario,
    /// primaries and standbys (what a standby watches).
    pub fn daemon_tokens(&self) -> String {
        format!("{ROOT}/{KEY_VERSION}/{}/daemon/*/*", self.scenario)
    }

    /// `emloc/v1/<scenario>/recorder`: a key nothing is published on, that
    /// only a subscriber to the scenario's whole key space (`emloc record`'s
    /// `emloc/v1/<scenario>/**`) matches. `emloc-rx --wait-recorder`
    /// waits until its publisher on it has a match.
    pub fn recorder_probe(&self) -> String {
        format!("{ROOT}/{KEY_VERSION}/{}/recorder", self.scenario)
    }

    /// `emloc/v1/<scenario>/declare`: a `get` on it with the scenario's
    /// document (TOML) as payload asks a daemon to run it (docs/WIRE.md).
    pub fn declare(&self) -> String {
        format!("{ROOT}/{KEY_VERSION}/{}/declare", self.scenario)
    }
}

/// `emloc/v1/*/daemon/*/*`: every daemon token of every scenario (what
/// access control lets daemons declare and anyone watch).
pub fn all_daemon_tokens() -> String {
    format!("{ROOT}/{KEY_VERSION}/*/daemon/*/*")
}

/// `emloc/v1/*/declare`: the declarations of every scenario (what a daemon
/// that accepts declarations answers, and access control restricts).
pub fn all_declares() -> String {
    format!("{ROOT}/{KEY_VERSION}/*/declare")
}

/// The `<scenario>` of a concrete `emloc/v1/<scenario>/declare` key; `None`
/// for any other key or an invalid chunk. (Not a [`Topic`]: nothing is
/// published there, it is only queried.)
pub fn parse_declare(key: &str) -> Option<String> {
    match key.split('/').collect::<Vec<_>>().as_slice() {
        [ROOT, KEY_VERSION, s, "declare"] if check_key_chunk(s).is_ok() => Some((*s).to_string()),
        _ => None,
    }
}

/// `emloc/v1/*/estimate`: the estimates of every scenario.
pub fn all_estimates() -> String {
    format!("{ROOT}/{KEY_VERSION}/*/estimate")
}

/// `emloc/v1/*/truth`: the truth of every scenario.
pub fn all_truths() -> String {
    format!("{ROOT}/{KEY_VERSION}/*/truth")
}

/// `emloc/v1/*/health`: the health of every scenario.
pub fn all_health() -> String {
    format!("{ROOT}/{KEY_VERSION}/*/health")
}

/// `emloc/v1/*/rx/*/sample`: every receiver's samples, in every scenario.
pub fn all_receivers_samples() -> String {
    format!("{ROOT}/{KEY_VERSION}/*/rx/*/sample")
}

/// `emloc/v1/*/rx/<receiver>/sample`: one receiver's samples in every
/// scenario (what access control lets that receiver publish).
///
/// # Errors
/// [`KeyError`] when `receiver` is not one key chunk.
pub fn receiver_samples(receiver: &str) -> Result<String, KeyError> {
    chunk("receiver", receiver)?;
    Ok(format!("{ROOT}/{KEY_VERSION}/*/rx/{receiver}/sample"))
}

/// `emloc/**`: the whole emloc key space, every version.
pub fn everything() -> String {
    format!("{ROOT}/**")
}

/// A concrete key of the emloc key space, parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Topic {
    Sample { scenario: String, receiver: String },
    Estimate { scenario: String },
    Truth { scenario: String },
    Health { scenario: String },
    Cloud { scenario: String },
}

/// Parse a concrete key (as received with a sample); `None` for anything
/// outside the emloc v1 key space or with an invalid chunk.
pub fn parse(key: &str) -> Option<Topic> {
    let parts: Vec<&str> = key.split('/').collect();
    let ok = |s: &str| check_key_chunk(s).is_ok();
    match parts.as_slice() {
        [ROOT, KEY_VERSION, s, "rx", r, "sample"] if ok(s) && ok(r) => Some(Topic::Sample {
            scenario: (*s).to_string(),
            receiver: (*r).to_string(),
        }),
        [ROOT, KEY_VERSION, s, "estimate"] if ok(s) => Some(Topic::Estimate {
            scenario: (*s).to_string(),
        }),
        [ROOT, KEY_VERSION, s, "truth"] if ok(s) => Some(Topic::Truth {
            scenario: (*s).to_string(),
        }),
        [ROOT, KEY_VERSION, s, "health"] if ok(s) => Some(Topic::Health {
            scenario: (*s).to_string(),
        }),
        [ROOT, KEY_VERSION, s, "cloud"] if ok(s) => Some(Topic::Cloud {
            scenario: (*s).to_string(),
        }),
        _ => None,
    }
}

/// A daemon's liveliness token, parsed (kept out of [`Topic`]: it
/// carries no message).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DaemonToken {
    pub scenario: String,
    pub role: FailoverRole,
    pub daemon: String,
}

/// Parse `emloc/v1/<scenario>/daemon/<role>/<daemon>`; `None` for any
/// other key.
pub fn parse_daemon_token(key: &str) -> Option<DaemonToken> {
    let parts: Vec<&str> = key.split('/').collect();
    let ok = |s: &str| check_key_chunk(s).is_ok();
    match parts.as_slice() {
        [ROOT, KEY_VERSION, s, "daemon", role, d] if ok(s) && ok(d) => Some(DaemonToken {
            scenario: (*s).to_string(),
            role: match *role {
                "primary" => FailoverRole::Primary,
                "standby" => FailoverRole::Standby,
                _ => return None,
            },
            daemon: (*d).to_string(),
        }),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_have_the_documented_shape() {
        let t = Topics::new("paper").unwrap();
        assert_eq!(t.sample("drone1").unwrap(), "emloc/v1/paper/rx/drone1/sample");
        assert_eq!(t.all_samples(), "emloc/v1/paper/rx/*/sample");
        assert_eq!(t.estimate(), "emloc/v1/paper/estimate");
        assert_eq!(t.truth(), "emloc/v1/paper/truth");
        assert_eq!(t.cloud(), "emloc/v1/paper/cloud");
        assert_eq!(
            parse("emloc/v1/paper/cloud"),
            Some(Topic::Cloud {
                scenario: "paper".into()
            })
        );
        assert_eq!(t.health(), "emloc/v1/paper/health");
        assert_eq!(all_estimates(), "emloc/v1/*/estimate");
        assert_eq!(all_health(), "emloc/v1/*/health");
        assert_eq!(all_receivers_samples(), "emloc/v1/*/rx/*/sample");
        assert_eq!(receiver_samples("drone1").unwrap(), "emloc/v1/*/rx/drone1/sample");
        assert!(receiver_samples("*").is_err());
        assert_eq!(everything(), "emloc/**");
    }

    #[test]
    fn bad_chunks_are_refused() {
        assert!(Topics::new("a/b").is_err());
        assert!(Topics::new("*").is_err());
        assert!(Topics::new("").is_err());
        let t = Topics::new("paper").unwrap();
        let e = t.sample("**").unwrap_err();
        assert_eq!(e.what, "receiver");
    }

    #[test]
    fn parse_inverts_the_builders() {
        let t = Topics::new("s-1").unwrap();
        assert_eq!(
            parse(&t.sample("rx_9").unwrap()),
            Some(Topic::Sample {
                scenario: "s-1".into(),
                receiver: "rx_9".into()
            })
        );
        assert_eq!(parse(&t.estimate()), Some(Topic::Estimate { scenario: "s-1".into() }));
        assert_eq!(parse(&t.truth()), Some(Topic::Truth { scenario: "s-1".into() }));
        assert_eq!(parse(&t.health()), Some(Topic::Health { scenario: "s-1".into() }));
        let primary = t.daemon_token(FailoverRole::Primary, "d-1").unwrap();
        assert_eq!(primary, "emloc/v1/s-1/daemon/primary/d-1");
        assert_eq!(
            parse_daemon_token(&primary),
            Some(DaemonToken {
                scenario: "s-1".into(),
                role: FailoverRole::Primary,
                daemon: "d-1".into()
            })
        );
        assert_eq!(parse(&primary), None);
        assert_eq!(
            parse_daemon_token(&t.daemon_token(FailoverRole::Standby, "x").unwrap()),
            Some(DaemonToken {
                scenario: "s-1".into(),
                role: FailoverRole::Standby,
                daemon: "x".into()
            })
        );
        assert_eq!(t.daemon_tokens(), "emloc/v1/s-1/daemon/*/*");
        assert_eq!(all_daemon_tokens(), "emloc/v1/*/daemon/*/*");
        assert!(t.daemon_token(FailoverRole::Primary, "a/b").is_err());
        assert_eq!(parse_daemon_token("emloc/v1/s/daemon/leader/d"), None);
        assert_eq!(parse_daemon_token("emloc/v1/s/daemon/primary/*"), None);
        assert_eq!(parse_daemon_token(&t.estimate()), None);
        assert_eq!(parse("emloc/v2/s/estimate"), None);
        assert_eq!(parse("emloc/v1/s/rx/a/b/sample"), None);
        assert_eq!(parse("emloc/v1/s/rx/$*/sample"), None);
        assert_eq!(parse_declare(&t.declare()).as_deref(), Some("s-1"));
        assert_eq!(parse_declare("emloc/v1/*/declare"), None);
        assert_eq!(parse_declare("emloc/v1/s/health"), None);
        assert_eq!(all_declares(), "emloc/v1/*/declare");
    }
}
