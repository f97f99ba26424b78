//! Mutual TLS and access control: the PEM files of a process, and the
//! rules of [`PublishPolicy`] (docs/SECURITY.md).

use super::*;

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
