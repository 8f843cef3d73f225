//! Session settings: from flags, from a Zenoh JSON5 file, or both.

use crate::RuntimeError;
use crate::tls::{self, TlsFiles};
use asor_proto::keys::Name;
use std::path::PathBuf;

/// The default endpoint of the local router (`zenohd` or the launcher).
pub const DEFAULT_ROUTER: &str = "tcp/127.0.0.1:7447";

/// The largest Zenoh message a session reassembles: the codec's limit
/// ([`asor_proto::codec::MAX_MESSAGE`]) plus 1 MiB for the attachment and
/// framing. Zenoh drops a larger one while it arrives, without closing the
/// link, so a peer sending 200 MiB costs the receiver at most this much
/// memory (its default is 1 GiB).
pub const MAX_ZENOH_MESSAGE: usize = asor_proto::codec::MAX_MESSAGE + (1 << 20);

/// The Zenoh role of a process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum Mode {
    /// Talks to other peers directly; the default.
    #[default]
    Peer,
    /// Talks through one router only; for hosts that should not listen.
    Client,
    /// Routes between peers and clients, possibly across hosts.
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

/// How a service joins the bus.
///
/// The defaults keep everything on loopback: a peer listening on a random
/// port of 127.0.0.1, connecting to the local router at [`DEFAULT_ROUTER`],
/// with multicast scouting off (gossip over the router finds the other peers).
/// A Zenoh JSON5 file ([`RuntimeConfig::zenoh_config`]) is read first; the
/// fields here then override what they set.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct RuntimeConfig {
    /// Robot name: the key chunk after `asor/@v3/`.
    #[arg(long, default_value = "al5d")]
    pub robot: String,
    /// A Zenoh JSON5 session config, read before the flags below.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh mode; with a config file and no flag, the file's mode stands.
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Endpoints to listen on (e.g. `tcp/127.0.0.1:0`); `none` for none.
    #[arg(long, value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Endpoints to connect to (e.g. `tcp/127.0.0.1:7447`); `none` for none.
    #[arg(long, value_delimiter = ',')]
    pub connect: Vec<String>,
    /// Turn multicast scouting on (it is off unless a config file turns it on).
    #[arg(long)]
    pub multicast_scouting: bool,
    /// Gossip scouting on or off; `None` leaves Zenoh's default (on) or the
    /// file's. Not a flag: the launcher turns it off on a router whose
    /// services are clients, so no peer is told another host's loopback
    /// addresses.
    #[arg(skip)]
    pub gossip: Option<bool>,
    /// Certificates of this deployment (`asor certs init DIR`): with them,
    /// every link is mutual TLS (`tcp/` endpoints become `tls/`, plain TCP
    /// links are refused) and the session presents `DIR/{identity}.pem`.
    #[arg(long, env = "ASOR_TLS_DIR")]
    pub tls_dir: Option<PathBuf>,
    /// The certificate to present (default: the node's service name;
    /// `operator` for `asor task`, `asor down`, `asor status`).
    #[arg(long)]
    pub tls_identity: Option<String>,
    /// A router's access control (Zenoh's `access_control` block, JSON;
    /// [`crate::tls::acl_json`]). Not a flag: the launcher sets it on the
    /// router it hosts.
    #[arg(skip)]
    pub acl: Option<String>,
    /// This process's id on the bus, the [`asor_proto::Origin`] its
    /// messages carry and its liveliness token names (hex, at most 32
    /// digits, not 0). The launcher gives every service it starts a fresh
    /// one, so it knows which instance is which; default: random.
    #[arg(long, value_parser = parse_instance)]
    pub instance: Option<String>,
}

/// Checks an `--instance` id: 1 to 32 lower-case hex digits, not all zero,
/// no leading zero (Zenoh prints ids without one).
pub fn parse_instance(s: &str) -> Result<String, String> {
    let ok = !s.is_empty()
        && s.len() <= 32
        && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
        && !s.starts_with('0');
    if ok {
        Ok(s.to_owned())
    } else {
        Err(format!(
            "{s:?} is not an instance id: 1 to 32 lower-case hex digits without a leading 0"
        ))
    }
}

impl RuntimeConfig {
    /// A loopback peer of `robot` with the defaults described above.
    pub fn loopback(robot: &str) -> RuntimeConfig {
        RuntimeConfig {
            robot: robot.to_owned(),
            zenoh_config: None,
            mode: None,
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            gossip: None,
            tls_dir: None,
            tls_identity: None,
            acl: None,
            instance: None,
        }
    }

    /// The validated robot name.
    pub fn robot(&self) -> Result<Name, RuntimeError> {
        Ok(Name::new(&self.robot)?)
    }

    /// The Zenoh config these settings describe, for a session presenting
    /// the certificate of [`RuntimeConfig::tls_identity`] (without one, of
    /// `service`).
    pub fn to_zenoh_as(&self, service: &str) -> Result<zenoh::Config, RuntimeError> {
        let mut c = self.to_zenoh()?;
        if let Some(dir) = &self.tls_dir {
            let who = self.tls_identity.as_deref().unwrap_or(service);
            tls::apply(&mut c, &TlsFiles::find(dir, who)?, self.acl.as_deref())?;
        } else if self.acl.is_some() {
            return Err(RuntimeError::Config {
                what: "access control".into(),
                why: "it matches certificate names, so it needs --tls-dir".into(),
            });
        }
        Ok(c)
    }

    /// The Zenoh config these settings describe, without TLS.
    pub fn to_zenoh(&self) -> Result<zenoh::Config, RuntimeError> {
        let from_file = self.zenoh_config.is_some();
        let mut c = match &self.zenoh_config {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| RuntimeError::Config {
                what: format!("reading {}", p.display()),
                why: e.to_string(),
            })?,
            None => zenoh::Config::default(),
        };
        let mut set = |key: &str, value: String| {
            c.insert_json5(key, &value)
                .map_err(|e| RuntimeError::Config {
                    what: format!("setting {key} = {value}"),
                    why: e.to_string(),
                })
        };
        let mode = self.mode.or((!from_file).then_some(Mode::Peer));
        if let Some(m) = mode {
            set("mode", format!("\"{}\"", m.as_str()))?;
        }
        // Without a file, a peer or router listens on loopback only (Zenoh's
        // own default is every interface) and a peer or client dials the
        // local router.
        let listen = match (&self.listen[..], from_file, mode) {
            ([], false, Some(Mode::Router)) => Some(vec![DEFAULT_ROUTER.to_owned()]),
            ([], false, Some(Mode::Peer)) => Some(vec!["tcp/127.0.0.1:0".to_owned()]),
            ([], false, _) => Some(Vec::new()),
            ([], true, _) => None,
            (l, _, _) => Some(l.to_vec()),
        };
        let connect = match (&self.connect[..], from_file, mode) {
            ([], false, Some(Mode::Router)) => Some(Vec::new()),
            ([], false, _) => Some(vec![DEFAULT_ROUTER.to_owned()]),
            ([], true, _) => None,
            (l, _, _) => Some(l.to_vec()),
        };
        if let Some(l) = listen {
            set("listen/endpoints", json_list(&l))?;
        }
        if let Some(l) = connect {
            set("connect/endpoints", json_list(&l))?;
        }
        if self.multicast_scouting || !from_file {
            set(
                "scouting/multicast/enabled",
                self.multicast_scouting.to_string(),
            )?;
        }
        if let Some(g) = self.gossip {
            set("scouting/gossip/enabled", g.to_string())?;
        }
        if let Some(id) = &self.instance {
            set(
                "id",
                format!(
                    "\"{}\"",
                    parse_instance(id).map_err(|why| RuntimeError::Config {
                        what: "--instance".into(),
                        why
                    })?
                ),
            )?;
        }
        // Always, a file's setting too: no message above the codec's limit
        // can be decoded, so none is worth the memory.
        set(
            "transport/link/rx/max_message_size",
            MAX_ZENOH_MESSAGE.to_string(),
        )?;
        Ok(c)
    }
}

fn json_list(items: &[String]) -> String {
    let items: Vec<String> = items
        .iter()
        .filter(|s| s.as_str() != "none")
        .map(|s| format!("{s:?}"))
        .collect();
    format!("[{}]", items.join(","))
}
