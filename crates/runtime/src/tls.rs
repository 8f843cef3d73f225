//! Mutual TLS and the router's access control.
//!
//! A deployment's certificates live in one directory (`asor certs init`):
//! `ca.pem`, and per identity `{name}.pem` + `{name}.key` whose common name
//! is the identity ([`asor_proto::acl`]). With them a session speaks TLS
//! only, presents its own certificate and accepts peers whose certificate
//! the deployment's CA signed. The router also enforces the grants of
//! [`asor_proto::acl::grants`], deny by default, by certificate name
//! ([`acl_json`]); what it refuses is counted ([`acl_denied`]).

use crate::RuntimeError;
use asor_proto::acl::{self, Grant};
use asor_proto::keys::{self, Name};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The CA certificate of a certificate directory.
pub const CA_FILE: &str = "ca.pem";

/// One identity's files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The deployment's CA certificate.
    pub ca: PathBuf,
    /// The identity's certificate.
    pub cert: PathBuf,
    /// Its private key.
    pub key: PathBuf,
}

impl TlsFiles {
    /// The files of `identity` in `dir`; an error naming what is missing.
    pub fn find(dir: &Path, identity: &str) -> Result<TlsFiles, RuntimeError> {
        let f = TlsFiles {
            ca: dir.join(CA_FILE),
            cert: dir.join(format!("{identity}.pem")),
            key: dir.join(format!("{identity}.key")),
        };
        for p in [&f.ca, &f.cert, &f.key] {
            if !p.is_file() {
                return Err(RuntimeError::Config {
                    what: format!("TLS identity {identity:?}"),
                    why: format!(
                        "{} is missing (make the certificates with `asor certs init {}`)",
                        p.display(),
                        dir.display()
                    ),
                });
            }
        }
        Ok(f)
    }
}

/// Turns `c` into a mutual-TLS session presenting `files`: its `tcp/`
/// endpoints become `tls/`, only TLS links are accepted, and with `acl`
/// (a router) the access control is enforced.
pub fn apply(
    c: &mut zenoh::Config,
    files: &TlsFiles,
    acl: Option<&str>,
) -> Result<(), RuntimeError> {
    let mut sets = Vec::new();
    for key in ["listen/endpoints", "connect/endpoints"] {
        let read = |why: String| RuntimeError::Config {
            what: format!("reading {key}"),
            why,
        };
        let now = c.get_json(key).map_err(|e| read(e.to_string()))?;
        let v: Value = serde_json::from_str(&now).map_err(|e| read(e.to_string()))?;
        sets.push((key, to_tls(v).to_string()));
    }
    let path = |p: &Path| Value::String(p.display().to_string()).to_string();
    sets.extend([
        ("transport/link/protocols", json!(["tls"]).to_string()),
        ("transport/link/tls/root_ca_certificate", path(&files.ca)),
        ("transport/link/tls/enable_mtls", "true".to_owned()),
        ("transport/link/tls/listen_certificate", path(&files.cert)),
        ("transport/link/tls/listen_private_key", path(&files.key)),
        ("transport/link/tls/connect_certificate", path(&files.cert)),
        ("transport/link/tls/connect_private_key", path(&files.key)),
    ]);
    if let Some(a) = acl {
        sets.push(("access_control", a.to_owned()));
    }
    for (key, value) in sets {
        c.insert_json5(key, &value)
            .map_err(|e| RuntimeError::Config {
                what: format!("setting {key}"),
                why: e.to_string(),
            })?;
    }
    Ok(())
}

/// `tcp/…` endpoints (in a list, or in a per-mode object of lists) as `tls/…`.
fn to_tls(v: Value) -> Value {
    match v {
        Value::String(s) => Value::String(match s.strip_prefix("tcp/") {
            Some(rest) => format!("tls/{rest}"),
            None => s,
        }),
        Value::Array(a) => Value::Array(a.into_iter().map(to_tls).collect()),
        Value::Object(o) => Value::Object(o.into_iter().map(|(k, v)| (k, to_tls(v))).collect()),
        other => other,
    }
}

/// Zenoh's `access_control` block for `robot`: deny by default; each
/// identity of [`acl::grants`] (matched by its certificate's common name)
/// may put on what it publishes and subscribe to what it consumes; every
/// identity may learn of subscribers and liveliness tokens (so publishers
/// know whom to send to and `asor status` sees who is alive). `routers`
/// are the other hosts' names (`router-{host}` certificates).
pub fn acl_json(robot: &Name, routers: &[String]) -> String {
    let all = keys::robot_all(robot);
    let grants = acl::grants(robot, routers);
    let mut rules = vec![
        json!({ "id": "learn", "permission": "allow", "flows": ["egress"],
                "messages": ["declare_subscriber", "liveliness_token", "reply", "declare_queryable"],
                "key_exprs": [all] }),
        json!({ "id": "watch", "permission": "allow", "flows": ["ingress"],
                "messages": ["declare_liveliness_subscriber", "liveliness_query"],
                "key_exprs": [all] }),
    ];
    rules.push(
        json!({ "id": "relay", "permission": "allow", "flows": ["ingress", "egress"],
        "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                     "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
        "key_exprs": [all] }),
    );
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for Grant {
        identity,
        publishes,
        subscribes,
    } in &grants
    {
        let (put, sub, recv) = (
            format!("{identity}-put"),
            format!("{identity}-sub"),
            format!("{identity}-recv"),
        );
        rules.push(
            json!({ "id": put, "permission": "allow", "flows": ["ingress"],
            "messages": ["put", "delete", "liveliness_token"], "key_exprs": publishes }),
        );
        rules.push(
            json!({ "id": sub, "permission": "allow", "flows": ["ingress"],
            "messages": ["declare_subscriber"], "key_exprs": subscribes }),
        );
        rules.push(
            json!({ "id": recv, "permission": "allow", "flows": ["egress"],
            "messages": ["put", "delete"], "key_exprs": subscribes }),
        );
        subjects.push(json!({ "id": identity, "cert_common_names": [identity] }));
        let mut mine = vec![put, sub, recv, "learn".to_owned(), "watch".to_owned()];
        if identity.starts_with(acl::ROUTER_PREFIX) {
            // Another host's router relays everything its own router let
            // through, queries and declarations included.
            mine.push("relay".to_owned());
        }
        policies.push(json!({ "rules": mine, "subjects": [identity] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
    .to_string()
}

/// A `zenohd` configuration (JSON5) for a host's router: mode router on
/// `listen`, dialling `connect` (another host's router), multicast scouting
/// off, TLS only with `files` (the host's `router-{host}` identity), the
/// same message-size bound as every session of the workspace, and the
/// access control `acl` ([`acl_json`]). What `asor up` sets on the router
/// it hosts, for the systemd path where `zenohd` runs instead.
pub fn zenohd_config(
    files: &TlsFiles,
    listen: &[String],
    connect: &[String],
    acl: &str,
    header: &str,
) -> Result<String, RuntimeError> {
    let acl: Value = serde_json::from_str(acl).map_err(|e| RuntimeError::Config {
        what: "access control".into(),
        why: e.to_string(),
    })?;
    let tls = |eps: &[String]| to_tls(json!(eps));
    let p = |p: &Path| p.display().to_string();
    let c = json!({
        "mode": "router",
        "listen": { "endpoints": tls(listen) },
        "connect": { "endpoints": tls(connect) },
        "scouting": { "multicast": { "enabled": false } },
        "transport": { "link": {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate": p(&files.ca),
                "enable_mtls": true,
                "listen_certificate": p(&files.cert),
                "listen_private_key": p(&files.key),
                "connect_certificate": p(&files.cert),
                "connect_private_key": p(&files.key),
            },
            "rx": { "max_message_size": crate::config::MAX_ZENOH_MESSAGE },
        }},
        "access_control": acl,
    });
    let body = serde_json::to_string_pretty(&c).map_err(|e| RuntimeError::Config {
        what: "zenohd config".into(),
        why: e.to_string(),
    })?;
    let mut out = String::new();
    for line in header.lines() {
        out.push_str("// ");
        out.push_str(line);
        out.push('\n');
    }
    out.push_str(&body);
    out.push('\n');
    Ok(out)
}

static DENIED: AtomicU64 = AtomicU64::new(0);

/// Messages this process's router refused by its access control so far
/// (counted from Zenoh's own trace events by [`crate::init_tracing`]).
pub fn acl_denied() -> u64 {
    DENIED.load(Ordering::Relaxed)
}

/// Where Zenoh reports access-control decisions.
pub(crate) const ACL_TARGET: &str = "zenoh::net::routing::interceptor::access_control";

/// Counts Zenoh's "… is unauthorized to …" events.
pub(crate) struct DenialCounter;

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for DenialCounter {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        struct Find(bool);
        impl tracing::field::Visit for Find {
            fn record_debug(&mut self, f: &tracing::field::Field, v: &dyn std::fmt::Debug) {
                if f.name() == "message" && format!("{v:?}").contains("is unauthorized to") {
                    self.0 = true;
                }
            }
        }
        let mut found = Find(false);
        event.record(&mut found);
        if found.0 {
            DENIED.fetch_add(1, Ordering::Relaxed);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tcp_endpoints_become_tls_ones() {
        let v = json!({"router": ["tcp/127.0.0.1:7447"], "peer": ["tcp/10.0.0.1:1", "tls/x:2"]});
        assert_eq!(
            to_tls(v),
            json!({"router": ["tls/127.0.0.1:7447"], "peer": ["tls/10.0.0.1:1", "tls/x:2"]})
        );
    }

    #[test]
    fn the_acl_denies_by_default_and_names_each_identity() {
        let a: Value =
            serde_json::from_str(&acl_json(&Name::new("r").unwrap(), &["b".into()])).unwrap();
        assert_eq!(a["default_permission"], "deny");
        let subjects: Vec<&str> = a["subjects"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["cert_common_names"][0].as_str().unwrap())
            .collect();
        for who in ["motor", "arm", "operator", "launcher", "router-b"] {
            assert!(subjects.contains(&who), "{who}");
        }
        // The motor's put rule holds its own keys only.
        let rule = a["rules"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["id"] == "motor-put")
            .unwrap();
        assert_eq!(
            rule["key_exprs"],
            json!([keys::service_all(&Name::new("r").unwrap(), "motor")])
        );
    }

    #[test]
    fn zenoh_refusals_are_counted_whatever_the_printed_level() {
        crate::init_tracing();
        let before = acl_denied();
        tracing::trace!(target: ACL_TARGET, "{} on {} is unauthorized to {} on {}", "camera", "face", "Put (ingress)", "k");
        tracing::trace!(target: ACL_TARGET, "Using cached result: {} is unauthorized to {} on {}", "camera", "Put", "k");
        tracing::trace!(target: ACL_TARGET, "{} is authorized to {} on {}", "motor", "Put", "k");
        tracing::trace!(target: "elsewhere", "x is unauthorized to y");
        assert_eq!(acl_denied() - before, 2);
    }

    #[test]
    fn a_zenohd_config_is_tls_only_with_the_acl_and_zenoh_reads_it() {
        let f = TlsFiles {
            ca: "/etc/asor/certs/ca.pem".into(),
            cert: "/etc/asor/certs/router-robot.pem".into(),
            key: "/etc/asor/certs/router-robot.key".into(),
        };
        let acl = acl_json(&Name::new("al5d").unwrap(), &["compute".into()]);
        let text = zenohd_config(
            &f,
            &["tcp/0.0.0.0:7447".into()],
            &[],
            &acl,
            "written by a test\nsecond line",
        )
        .unwrap();
        assert!(text.starts_with("// written by a test\n// second line\n"));
        let c = zenoh::Config::from_json5(&text).unwrap();
        let get = |k: &str| c.get_json(k).unwrap();
        assert_eq!(get("mode"), "\"router\"");
        let listen: Value = serde_json::from_str(&get("listen/endpoints")).unwrap();
        let listen = listen.get("router").unwrap_or(&listen).clone();
        assert_eq!(listen, json!(["tls/0.0.0.0:7447"]));
        assert_eq!(get("transport/link/protocols"), r#"["tls"]"#);
        assert_eq!(get("transport/link/tls/enable_mtls"), "true");
        assert_eq!(
            get("transport/link/tls/root_ca_certificate"),
            "\"/etc/asor/certs/ca.pem\""
        );
        assert_eq!(
            get("transport/link/rx/max_message_size"),
            crate::config::MAX_ZENOH_MESSAGE.to_string()
        );
        assert_eq!(get("scouting/multicast/enabled"), "false");
        assert_eq!(get("access_control/enabled"), "true");
        assert_eq!(get("access_control/default_permission"), "\"deny\"");
    }

    #[test]
    fn missing_files_are_named() {
        let dir = std::env::temp_dir().join("asor-tls-missing");
        let e = TlsFiles::find(&dir, "motor").unwrap_err().to_string();
        assert!(e.contains("ca.pem") && e.contains("asor certs init"), "{e}");
    }
}
