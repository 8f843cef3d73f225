//! Launch profiles: which services one host runs, in which order, with which
//! flags, and where the bus is.
//!
//! A profile is a JSON5 file (`deploy/profiles/*.json5`):
//!
//! ```json5
//! {
//!   name: "single-host",
//!   robot: "al5d",                    // optional, default al5d
//!   router: "tcp/127.0.0.1:7447",     // hosted by the launcher; null: an external router
//!   router_listen: [],                // more endpoints the hosted router listens on (other hosts dial them)
//!   router_connect: [],               // routers of other hosts the hosted router dials (and redials)
//!   service_mode: "peer",             // "peer" (one host) or "client" (of the local router only)
//!   zenoh_config: null,               // optional Zenoh JSON5 file for the children
//!   services: [                       // started in this order, stopped in reverse
//!     { name: "sim", bin: "asor-sim", args: ["--clock", "lockstep"], ready_timeout_s: 20, restart: true, hang_timeout_s: 30 },
//!   ],
//! }
//! ```
//!
//! `bin` is a pipeline binary's name (found next to the `asor` executable) or
//! a path (it holds a `/`; relative to the current directory). A pipeline
//! binary joins the bus under a fixed service name, and the launcher waits
//! for that name's liveliness token, so `name` must be it.
//!
//! Several hosts: each runs a launcher whose router listens on loopback for
//! its own services (`service_mode: "client"`: they talk to that router
//! only) and links to the other hosts' routers (`router_listen` on one side,
//! `router_connect` on the other). Peers would gossip their loopback
//! addresses to the other host, so a linked router needs client services.

use asor_proto::keys::{self, Name};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The hosted router's host name when a profile names none.
pub const LOCAL_HOST: &str = "local";

/// The service name a pipeline binary joins the bus as (from
/// [`asor_proto::keys::SERVICES`], where each service's names are defined).
pub fn service_of_bin(bin: &str) -> Option<&'static str> {
    keys::SERVICES.iter().find(|s| s.bin == bin).map(|s| s.name)
}

/// The pipeline's binaries.
pub fn service_bins() -> impl Iterator<Item = &'static str> {
    keys::SERVICES.iter().map(|s| s.bin)
}

/// Why a profile was refused.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// The file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The text is not JSON5 of a profile's shape.
    #[error("{path}: {why}")]
    Syntax {
        /// The file (or `<text>`).
        path: String,
        /// The parser's message.
        why: String,
    },
    /// The text parsed but says something impossible.
    #[error("{path}: {why}")]
    Invalid {
        /// The file (or `<text>`).
        path: String,
        /// What is wrong.
        why: String,
    },
}

fn default_robot() -> String {
    "al5d".to_owned()
}

fn default_ready_timeout() -> f64 {
    30.0
}

fn default_hang_timeout() -> f64 {
    30.0
}

fn default_restart() -> bool {
    true
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProfileFile {
    name: String,
    #[serde(default = "default_robot")]
    robot: String,
    #[serde(default)]
    router: Option<String>,
    #[serde(default)]
    router_listen: Vec<String>,
    #[serde(default)]
    router_connect: Vec<String>,
    #[serde(default)]
    service_mode: Option<ServiceMode>,
    #[serde(default)]
    zenoh_config: Option<PathBuf>,
    #[serde(default)]
    host: Option<String>,
    #[serde(default)]
    tls: Option<String>,
    #[serde(default)]
    plain_tcp: bool,
    services: Vec<ServiceFile>,
}

/// How the bus is secured.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Security {
    /// Mutual TLS on every link and the router's access control, with the
    /// certificates of a directory (`asor certs init`).
    Tls(TlsSource),
    /// Plain TCP, no authentication: loopback only, behind `plain_tcp: true`
    /// (or `asor up --plain-tcp`), announced loudly.
    PlainTcp,
}

/// Where the certificates come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TlsSource {
    /// A CA and certificates made for the run in `RUN_DIR/certs` (kept and
    /// reused by the next run in the same directory): one host only.
    Auto,
    /// A directory made by `asor certs init` (relative to the current directory).
    Dir(PathBuf),
}

impl Security {
    /// `tls: "auto" | DIR` (absent: auto), or `plain_tcp`.
    pub fn from_fields(tls: Option<&str>, plain_tcp: bool) -> Result<Security, String> {
        match (tls, plain_tcp) {
            (Some(_), true) => Err("`tls` and `plain_tcp` exclude each other".into()),
            (_, true) => Ok(Security::PlainTcp),
            (None | Some("auto"), false) => Ok(Security::Tls(TlsSource::Auto)),
            (Some(""), false) => Err("`tls` is empty (\"auto\" or a certificate directory)".into()),
            (Some(d), false) => Ok(Security::Tls(TlsSource::Dir(PathBuf::from(d)))),
        }
    }
}

/// How the services of a profile join the hosted router.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ServiceMode {
    /// Peers of the router that find this host's other peers by gossip and
    /// talk to them directly (one host).
    #[default]
    Peer,
    /// Clients of the router: every message goes through it (a host of
    /// several, whose router links to the others').
    Client,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ServiceFile {
    name: String,
    bin: String,
    #[serde(default)]
    args: Vec<String>,
    #[serde(default = "default_ready_timeout")]
    ready_timeout_s: f64,
    #[serde(default = "default_restart")]
    restart: bool,
    #[serde(default = "default_hang_timeout")]
    hang_timeout_s: f64,
}

/// How a service's program is found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Bin {
    /// A pipeline binary by name, next to the `asor` executable.
    Service(String),
    /// A program at a path (resolved against the current directory).
    Path(PathBuf),
}

impl Bin {
    /// The program to run, looking for pipeline binaries in `bin_dir`.
    pub fn program(&self, bin_dir: &Path) -> PathBuf {
        match self {
            Bin::Service(name) => bin_dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX)),
            Bin::Path(p) => p.clone(),
        }
    }

    /// A short name for logs.
    pub fn display(&self) -> String {
        match self {
            Bin::Service(n) => n.clone(),
            Bin::Path(p) => p.display().to_string(),
        }
    }
}

/// One service of a profile.
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceSpec {
    /// Service name on the bus (its liveliness token), and the log file's name.
    pub name: Name,
    /// The program.
    pub bin: Bin,
    /// The profile's own flags for it (after the common ones).
    pub args: Vec<String>,
    /// How long it may take to declare its liveliness token.
    pub ready_timeout: std::time::Duration,
    /// Whether it is restarted when it exits.
    pub restart: bool,
    /// How long it may stay busy on one event, or silent (no health
    /// report), while alive before it counts as hung and is restarted
    /// (`None`: never).
    pub hang_timeout: Option<std::time::Duration>,
}

/// A validated profile.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    /// Its name.
    pub name: String,
    /// The robot every service serves.
    pub robot: Name,
    /// The endpoint the launcher hosts a router on (and its services dial),
    /// or `None` for an external one.
    pub router: Option<String>,
    /// More endpoints the hosted router listens on, for other hosts' routers.
    pub router_listen: Vec<String>,
    /// Other hosts' routers the hosted router dials, and redials when a link drops.
    pub router_connect: Vec<String>,
    /// Peers or clients of the hosted router.
    pub service_mode: ServiceMode,
    /// A Zenoh JSON5 file passed to every child (`--zenoh-config`).
    pub zenoh_config: Option<PathBuf>,
    /// This host's name: the hosted router presents `router-{host}`.
    pub host: String,
    /// TLS (the default) or plain loopback TCP.
    pub security: Security,
    /// Whether the file set `service_mode` (else it follows `security`).
    mode_said: bool,
    /// Services in start order.
    pub services: Vec<ServiceSpec>,
}

/// Checks an endpoint of the transports this build has: `tcp/HOST:PORT`
/// or `tls/HOST:PORT` (with TLS on, `tcp/` endpoints are dialled as `tls/`).
pub fn check_endpoint(ep: &str) -> Result<(), String> {
    let Some(addr) = ep.strip_prefix("tcp/").or_else(|| ep.strip_prefix("tls/")) else {
        return Err(format!(
            "endpoint {ep:?} must be tcp/HOST:PORT or tls/HOST:PORT (the transports of this build)"
        ));
    };
    let Some((host, port)) = addr.rsplit_once(':') else {
        return Err(format!("endpoint {ep:?} has no :PORT"));
    };
    if host.is_empty() || host.contains('/') || host.contains(char::is_whitespace) {
        return Err(format!("endpoint {ep:?} has no valid host"));
    }
    port.parse::<u16>()
        .map_err(|_| format!("endpoint {ep:?}: port {port:?} is not a number in 0..=65535"))?;
    Ok(())
}

/// Checks how a hosted router links to other hosts: only a hosted router
/// has links or a service mode, and a linked router's services are clients.
pub fn check_links(
    router: Option<&str>,
    listen: &[String],
    connect: &[String],
    mode: ServiceMode,
) -> Result<(), String> {
    let linked = !listen.is_empty() || !connect.is_empty();
    if router.is_none() {
        if linked {
            return Err(
                "`router_listen` / `router_connect` need a hosted router (`router` is null)".into(),
            );
        }
        if mode == ServiceMode::Client {
            return Err(
                "`service_mode: \"client\"` needs a hosted router (`router` is null; the zenoh_config file sets the mode)"
                    .into(),
            );
        }
    }
    if linked && mode != ServiceMode::Client {
        return Err(
            "a router linked to other hosts (`router_listen` / `router_connect`) needs `service_mode: \"client\"`: peers would gossip their loopback addresses to the other host"
                .into(),
        );
    }
    if let Some(r) = router
        && (listen.iter().any(|l| l == r) || connect.iter().any(|c| c == r))
    {
        return Err(format!(
            "{r} is the router's own endpoint: it cannot be in `router_listen` / `router_connect` too"
        ));
    }
    Ok(())
}

/// The services' mode: as the profile says, or (unsaid) clients under TLS
/// and peers on plain TCP. Peers under TLS are refused: they would link to
/// each other directly, past the router's access control.
/// Without a hosted router the services' Zenoh file sets their mode (and
/// that router's configuration the access control).
fn resolve_mode(
    said: Option<ServiceMode>,
    security: &Security,
    hosted: bool,
) -> Result<ServiceMode, String> {
    if !hosted {
        return Ok(said.unwrap_or(ServiceMode::Peer));
    }
    match (said, security) {
        (Some(ServiceMode::Peer), Security::Tls(_)) => Err(
            "`service_mode: \"peer\"` with TLS: peers link to each other directly, past the router's access control; use \"client\" (the default with TLS) or `plain_tcp: true`"
                .into(),
        ),
        (Some(m), _) => Ok(m),
        (None, Security::Tls(_)) => Ok(ServiceMode::Client),
        (None, Security::PlainTcp) => Ok(ServiceMode::Peer),
    }
}

/// Plain TCP stays on loopback: every endpoint `tcp/127.0.0.1:…` or
/// `tcp/localhost:…`.
pub fn check_security(
    security: &Security,
    router: Option<&str>,
    listen: &[String],
    connect: &[String],
) -> Result<(), String> {
    if *security != Security::PlainTcp {
        return Ok(());
    }
    for ep in router
        .into_iter()
        .chain(listen.iter().map(String::as_str))
        .chain(connect.iter().map(String::as_str))
    {
        let loopback = ["tcp/127.0.0.1:", "tcp/localhost:", "tcp/[::1]:"]
            .iter()
            .any(|p| ep.starts_with(p));
        if !loopback {
            return Err(format!(
                "plain TCP (no TLS, no authentication) is for loopback only: {ep} is not (use TLS: `tls: \"DIR\"` from `asor certs init`)"
            ));
        }
    }
    Ok(())
}

impl Profile {
    /// Replaces how the bus is secured (`asor up --tls / --plain-tcp`) and
    /// checks the result; an unsaid service mode follows it.
    pub fn set_security(&mut self, security: Security) -> Result<(), String> {
        let hosted = self.router.is_some();
        if !self.mode_said {
            self.service_mode = resolve_mode(None, &security, hosted)?;
        }
        resolve_mode(Some(self.service_mode), &security, hosted)?;
        check_security(
            &security,
            self.router.as_deref(),
            &self.router_listen,
            &self.router_connect,
        )?;
        self.security = security;
        check_links(
            self.router.as_deref(),
            &self.router_listen,
            &self.router_connect,
            self.service_mode,
        )
    }

    /// Replaces the router's links (`asor up --router-listen / --router-connect`)
    /// and checks the result.
    pub fn set_links(
        &mut self,
        listen: Option<Vec<String>>,
        connect: Option<Vec<String>>,
    ) -> Result<(), String> {
        for (flag, eps) in [("--router-listen", &listen), ("--router-connect", &connect)] {
            for ep in eps.iter().flatten() {
                check_endpoint(ep).map_err(|e| format!("{flag}: {e}"))?;
            }
        }
        if let Some(l) = listen {
            self.router_listen = l;
        }
        if let Some(c) = connect {
            self.router_connect = c;
        }
        check_security(
            &self.security,
            self.router.as_deref(),
            &self.router_listen,
            &self.router_connect,
        )?;
        check_links(
            self.router.as_deref(),
            &self.router_listen,
            &self.router_connect,
            self.service_mode,
        )
    }

    /// Reads and validates a profile file.
    pub fn load(path: &Path) -> Result<Profile, ProfileError> {
        let text = std::fs::read_to_string(path).map_err(|source| ProfileError::Read {
            path: path.to_owned(),
            source,
        })?;
        Profile::parse(&text, &path.display().to_string())
    }

    /// Parses and validates profile text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Profile, ProfileError> {
        let f: ProfileFile = json5::from_str(text).map_err(|e| ProfileError::Syntax {
            path: origin.to_owned(),
            why: e.to_string(),
        })?;
        let invalid = |why: String| ProfileError::Invalid {
            path: origin.to_owned(),
            why,
        };
        if f.name.trim().is_empty() {
            return Err(invalid("`name` is empty".into()));
        }
        let robot =
            Name::new(&f.robot).map_err(|e| invalid(format!("robot {:?}: {e}", f.robot)))?;
        if let Some(ep) = &f.router {
            check_endpoint(ep).map_err(|e| invalid(format!("router: {e}")))?;
        }
        for (field, eps) in [
            ("router_listen", &f.router_listen),
            ("router_connect", &f.router_connect),
        ] {
            for ep in eps {
                check_endpoint(ep).map_err(|e| invalid(format!("{field}: {e}")))?;
            }
        }
        let security = Security::from_fields(f.tls.as_deref(), f.plain_tcp).map_err(invalid)?;
        let service_mode =
            resolve_mode(f.service_mode, &security, f.router.is_some()).map_err(invalid)?;
        check_security(
            &security,
            f.router.as_deref(),
            &f.router_listen,
            &f.router_connect,
        )
        .map_err(invalid)?;
        let host = f.host.unwrap_or_else(|| LOCAL_HOST.to_owned());
        Name::new(&host).map_err(|e| invalid(format!("host {host:?}: {e}")))?;
        check_links(
            f.router.as_deref(),
            &f.router_listen,
            &f.router_connect,
            service_mode,
        )
        .map_err(invalid)?;
        if service_mode == ServiceMode::Client && f.zenoh_config.is_some() {
            return Err(invalid(
                "`service_mode: \"client\"` writes the services' Zenoh file itself: drop `zenoh_config`".into(),
            ));
        }
        if f.router.is_none() && f.zenoh_config.is_none() {
            return Err(invalid(
                "`router` is null and there is no `zenoh_config`: the services would find no router"
                    .into(),
            ));
        }
        if f.services.is_empty() {
            return Err(invalid("`services` is empty".into()));
        }
        let mut services: Vec<ServiceSpec> = Vec::new();
        for s in f.services {
            let name = Name::new(&s.name)
                .map_err(|e| invalid(format!("service name {:?}: {e}", s.name)))?;
            if services.iter().any(|o| o.name == name) {
                return Err(invalid(format!("service `{name}` appears twice")));
            }
            let bin = if s.bin.contains('/') {
                Bin::Path(PathBuf::from(&s.bin))
            } else {
                match service_of_bin(&s.bin) {
                    Some(expected) if expected == name.as_str() => Bin::Service(s.bin.clone()),
                    Some(expected) => {
                        return Err(invalid(format!(
                            "service `{name}` runs {}, which joins the bus as `{expected}`: name it `{expected}`",
                            s.bin
                        )));
                    }
                    None => {
                        let known: Vec<&str> = service_bins().collect();
                        return Err(invalid(format!(
                            "service `{name}`: unknown bin {:?} (known: {}; or give a path with a `/`)",
                            s.bin,
                            known.join(", ")
                        )));
                    }
                }
            };
            if !(s.ready_timeout_s.is_finite()
                && s.ready_timeout_s > 0.0
                && s.ready_timeout_s <= 3600.0)
            {
                return Err(invalid(format!(
                    "service `{name}`: ready_timeout_s {} must be in (0, 3600]",
                    s.ready_timeout_s
                )));
            }
            if !(s.hang_timeout_s.is_finite() && (0.0..=3600.0).contains(&s.hang_timeout_s)) {
                return Err(invalid(format!(
                    "service `{name}`: hang_timeout_s {} must be in [0, 3600] (0: never judged hung)",
                    s.hang_timeout_s
                )));
            }
            services.push(ServiceSpec {
                name,
                bin,
                args: s.args,
                ready_timeout: std::time::Duration::from_secs_f64(s.ready_timeout_s),
                restart: s.restart,
                hang_timeout: (s.hang_timeout_s > 0.0)
                    .then(|| std::time::Duration::from_secs_f64(s.hang_timeout_s)),
            });
        }
        Ok(Profile {
            name: f.name,
            robot,
            router: f.router,
            router_listen: f.router_listen,
            router_connect: f.router_connect,
            service_mode,
            zenoh_config: f.zenoh_config,
            host,
            security,
            mode_said: f.service_mode.is_some(),
            services,
        })
    }

    /// The service that joins the bus as `name`, if any.
    pub fn service_named(&mut self, name: &str) -> Option<&mut ServiceSpec> {
        self.services.iter_mut().find(|s| s.name.as_str() == name)
    }

    /// Applies `--set SERVICE.FLAG=VALUE` overrides.
    pub fn apply_overrides(&mut self, sets: &[String]) -> Result<(), String> {
        for s in sets {
            let (target, value) = s
                .split_once('=')
                .ok_or_else(|| format!("--set {s:?}: expected SERVICE.FLAG=VALUE"))?;
            let (service, flag) = target
                .split_once('.')
                .ok_or_else(|| format!("--set {s:?}: expected SERVICE.FLAG=VALUE"))?;
            if flag.is_empty() || flag.starts_with('-') {
                return Err(format!(
                    "--set {s:?}: give the flag without dashes (motor.checkpoint=DIR)"
                ));
            }
            let spec = self
                .services
                .iter_mut()
                .find(|x| x.name.as_str() == service)
                .ok_or_else(|| format!("--set {s:?}: this profile has no service `{service}`"))?;
            set_flag(&mut spec.args, flag, value);
        }
        Ok(())
    }
}

/// Sets `--flag value` in `args`: replaces the value of its last occurrence
/// (`--flag value` or `--flag=value`), or appends the pair.
pub fn set_flag(args: &mut Vec<String>, flag: &str, value: &str) {
    let long = format!("--{flag}");
    let eq = format!("--{flag}=");
    for i in (0..args.len()).rev() {
        if args[i] == long && i + 1 < args.len() {
            args[i + 1] = value.to_owned();
            return;
        }
        if args[i].starts_with(&eq) {
            args[i] = format!("{eq}{value}");
            return;
        }
    }
    args.push(long);
    args.push(value.to_owned());
}

/// Flags every child gets before its profile args.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CommonFlags {
    /// Robot name.
    pub robot: String,
    /// The router endpoint to dial, if the launcher knows it.
    pub connect: Option<String>,
    /// The Zenoh file to read, if any.
    pub zenoh_config: Option<PathBuf>,
    /// The certificate directory, under TLS.
    pub tls_dir: Option<PathBuf>,
    /// The run directory.
    pub run_dir: PathBuf,
    /// One recording id for every process of the run.
    pub recording_id: String,
    /// `save`, `spawn`, `connect` or `off`.
    pub rerun: String,
    /// The viewer's gRPC address under `connect`, when the launcher knows it.
    pub rerun_url: Option<String>,
    /// Images every n-th frame.
    pub image_every: u64,
}

/// The argument list of one child: the common flags, then the service's own.
pub fn child_args(common: &CommonFlags, service: &ServiceSpec) -> Vec<String> {
    let mut a = vec!["--robot".to_owned(), common.robot.clone()];
    if let Some(z) = &common.zenoh_config {
        a.push("--zenoh-config".into());
        a.push(z.display().to_string());
    }
    if let Some(c) = &common.connect {
        a.push("--connect".into());
        a.push(c.clone());
    }
    if let Some(d) = &common.tls_dir {
        a.push("--tls-dir".into());
        a.push(d.display().to_string());
    }
    a.extend([
        "--run-dir".to_owned(),
        common.run_dir.display().to_string(),
        "--recording-id".to_owned(),
        common.recording_id.clone(),
        "--rerun".to_owned(),
        common.rerun.clone(),
        "--image-every".to_owned(),
        common.image_every.to_string(),
    ]);
    if let Some(u) = &common.rerun_url {
        a.push("--rerun-url".into());
        a.push(u.clone());
    }
    a.extend(service.args.iter().cloned());
    a
}

/// The Zenoh file of the services of a `service_mode: "client"` profile,
/// which the launcher writes into the run directory: a client of `router`
/// only (it listens on nothing and gossips nothing). A file rather than
/// `--mode client`, because the augmentor's own `--mode` shadows that flag.
pub fn client_zenoh_config(router: &str) -> String {
    format!(
        "// Written by `asor up` (service_mode: \"client\"): every service is a client of this host's router.\n\
         {{ mode: \"client\", connect: {{ endpoints: [{router:?}] }}, scouting: {{ multicast: {{ enabled: false }} }} }}\n"
    )
}

/// The endpoint a child dials for a router listening on `listen`: a router
/// on every interface (`0.0.0.0`, `[::]`) is dialled on loopback.
pub fn dial_endpoint(listen: &str) -> String {
    for proto in ["tcp", "tls"] {
        for any in ["0.0.0.0", "[::]"] {
            if let Some(port) = listen.strip_prefix(&format!("{proto}/{any}:")) {
                return format!("{proto}/127.0.0.1:{port}");
            }
        }
    }
    listen.to_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
    // comment
    {
      name: "t",
      router: "tcp/127.0.0.1:7447",
      services: [
        { name: "sim", bin: "asor-sim", args: ["--clock", "lockstep"] },
        { name: "arm", bin: "asor-arm-bridge", restart: false, ready_timeout_s: 5 },
        { name: "fake", bin: "./target/fake" },
      ],
    }"#;

    fn err(text: &str) -> String {
        Profile::parse(text, "p.json5").unwrap_err().to_string()
    }

    #[test]
    fn parses_a_profile_with_defaults() {
        let p = Profile::parse(GOOD, "p").unwrap();
        assert_eq!(p.robot.as_str(), "al5d");
        assert_eq!(p.router.as_deref(), Some("tcp/127.0.0.1:7447"));
        assert_eq!(p.services.len(), 3);
        assert_eq!(p.services[0].args, ["--clock", "lockstep"]);
        assert!(p.services[0].restart);
        assert_eq!(p.services[0].ready_timeout.as_secs(), 30);
        assert!(!p.services[1].restart);
        assert_eq!(p.services[1].ready_timeout.as_secs(), 5);
        assert_eq!(p.services[2].bin, Bin::Path("./target/fake".into()));
        assert_eq!(
            p.services[0].bin.program(Path::new("/x")),
            PathBuf::from(format!("/x/asor-sim{}", std::env::consts::EXE_SUFFIX))
        );
    }

    #[test]
    fn refuses_bad_profiles_with_clear_errors() {
        let e = err(
            r#"{name: "t", router: "tcp/127.0.0.1:7447", services: [{name: "x", bin: "asor-nope"}]}"#,
        );
        assert!(
            e.contains("unknown bin \"asor-nope\"") && e.contains("asor-motor"),
            "{e}"
        );
        let e = err(
            r#"{name: "t", router: "tcp/127.0.0.1:7447", services: [{name: "sim", bin: "asor-sim"}, {name: "sim", bin: "asor-sim"}]}"#,
        );
        assert!(e.contains("`sim` appears twice"), "{e}");
        let e = err(
            r#"{name: "t", router: "udp/127.0.0.1:7447", services: [{name: "sim", bin: "asor-sim"}]}"#,
        );
        assert!(e.contains("router") && e.contains("tcp/HOST:PORT"), "{e}");
        let e = err(
            r#"{name: "t", router: "tcp/127.0.0.1:99999", services: [{name: "sim", bin: "asor-sim"}]}"#,
        );
        assert!(e.contains("port"), "{e}");
        let e = err(
            r#"{name: "t", router: "tcp/127.0.0.1", services: [{name: "sim", bin: "asor-sim"}]}"#,
        );
        assert!(e.contains("no :PORT"), "{e}");
        let e = err(r#"{name: "t", router: null, services: [{name: "sim", bin: "asor-sim"}]}"#);
        assert!(e.contains("no `zenoh_config`"), "{e}");
        let e = err(
            r#"{name: "t", router: "tcp/127.0.0.1:7447", services: [{name: "motor", bin: "asor-arm-bridge"}]}"#,
        );
        assert!(e.contains("name it `arm`"), "{e}");
        let e = err(
            r#"{name: "t", router: "tcp/127.0.0.1:7447", services: [{name: "a/b", bin: "./x"}]}"#,
        );
        assert!(e.contains("invalid character"), "{e}");
        let e = err(
            r#"{name: "t", router: "tcp/127.0.0.1:7447", services: [{name: "sim", bin: "asor-sim", restrat: true}]}"#,
        );
        assert!(e.contains("restrat"), "{e}");
        let e = err(r#"{name: "t", router: "tcp/127.0.0.1:7447", services: []}"#);
        assert!(e.contains("empty"), "{e}");
        let e = err(
            r#"{name: "t", router: "tcp/127.0.0.1:7447", services: [{name: "sim", bin: "asor-sim", ready_timeout_s: 0}]}"#,
        );
        assert!(e.contains("ready_timeout_s"), "{e}");
        let e = err("{name: ");
        assert!(e.starts_with("p.json5: "), "{e}");
    }

    #[test]
    fn overrides_replace_or_append_flags() {
        let mut p = Profile::parse(GOOD, "p").unwrap();
        p.apply_overrides(&[
            "sim.clock=realtime".into(),
            "sim.seed=7".into(),
            "arm.backend=sim".into(),
        ])
        .unwrap();
        assert_eq!(p.services[0].args, ["--clock", "realtime", "--seed", "7"]);
        assert_eq!(p.services[1].args, ["--backend", "sim"]);
        let mut a = vec!["--x=1".to_owned()];
        set_flag(&mut a, "x", "2");
        assert_eq!(a, ["--x=2"]);
        assert!(
            p.apply_overrides(&["nope.x=1".into()])
                .unwrap_err()
                .contains("no service `nope`")
        );
        assert!(p.apply_overrides(&["sim.x".into()]).is_err());
        assert!(p.apply_overrides(&["sim.--x=1".into()]).is_err());
    }

    #[test]
    fn children_get_the_common_flags_first() {
        let p = Profile::parse(GOOD, "p").unwrap();
        let common = CommonFlags {
            robot: "al5d".into(),
            connect: Some("tcp/127.0.0.1:7447".into()),
            zenoh_config: None,
            tls_dir: None,
            run_dir: "runs/x".into(),
            recording_id: "rec".into(),
            rerun: "save".into(),
            rerun_url: None,
            image_every: 3,
        };
        assert_eq!(
            child_args(&common, &p.services[0]),
            [
                "--robot",
                "al5d",
                "--connect",
                "tcp/127.0.0.1:7447",
                "--run-dir",
                "runs/x",
                "--recording-id",
                "rec",
                "--rerun",
                "save",
                "--image-every",
                "3",
                "--clock",
                "lockstep"
            ]
        );
        assert_eq!(dial_endpoint("tcp/0.0.0.0:7447"), "tcp/127.0.0.1:7447");
        assert_eq!(dial_endpoint("tcp/10.0.0.2:7447"), "tcp/10.0.0.2:7447");
        let z = client_zenoh_config("tcp/127.0.0.1:7450");
        let cfg: serde_json::Value = json5::from_str(&z).unwrap();
        assert_eq!(cfg["mode"], "client");
        assert_eq!(cfg["connect"]["endpoints"][0], "tcp/127.0.0.1:7450");
        assert_eq!(cfg["scouting"]["multicast"]["enabled"], false);
    }

    const LINKED: &str = r#"{
      name: "t",
      router: "tcp/127.0.0.1:7447",
      router_connect: ["tcp/10.0.0.1:7447"],
      service_mode: "client",
      services: [{ name: "motor", bin: "asor-motor" }],
    }"#;

    #[test]
    fn parses_router_links_and_client_services() {
        let p = Profile::parse(LINKED, "p").unwrap();
        assert_eq!(p.router_connect, ["tcp/10.0.0.1:7447"]);
        assert!(p.router_listen.is_empty());
        assert_eq!(p.service_mode, ServiceMode::Client);
        // TLS (the default): clients; plain TCP: peers.
        let single = Profile::parse(GOOD, "p").unwrap();
        assert_eq!(single.service_mode, ServiceMode::Client);
        assert_eq!(single.security, Security::Tls(TlsSource::Auto));
        let plain = Profile::parse(
            &GOOD.replace("services:", "plain_tcp: true, services:"),
            "p",
        )
        .unwrap();
        assert_eq!(plain.service_mode, ServiceMode::Peer);
        assert_eq!(plain.security, Security::PlainTcp);
        assert!(single.router_listen.is_empty() && single.router_connect.is_empty());
        let mut q = p.clone();
        q.set_links(Some(vec!["tcp/10.0.0.2:7447".into()]), Some(vec![]))
            .unwrap();
        assert_eq!(q.router_listen, ["tcp/10.0.0.2:7447"]);
        assert!(q.router_connect.is_empty());
        let mut q = p.clone();
        let e = q
            .set_links(None, Some(vec!["udp/10.0.0.1:7447".into()]))
            .unwrap_err();
        assert!(
            e.contains("--router-connect") && e.contains("tcp/HOST:PORT"),
            "{e}"
        );
        // Peers (plain TCP) cannot be linked; under TLS the single-host
        // profile's services are clients and can.
        let mut plain = plain;
        let e = plain
            .set_links(Some(vec!["tcp/127.0.0.1:7448".into()]), None)
            .unwrap_err();
        assert!(e.contains("service_mode"), "{e}");
        let mut single = single;
        single
            .set_links(Some(vec!["tcp/10.0.0.2:7447".into()]), None)
            .unwrap();
    }

    #[test]
    fn refuses_bad_router_links() {
        let e = err(&LINKED.replace("\"client\"", "\"peer\""));
        assert!(e.contains("past the router's access control"), "{e}");
        let e = err(&LINKED.replace(
            "service_mode: \"client\",",
            "service_mode: \"peer\", plain_tcp: true,",
        ));
        assert!(e.contains("loopback only"), "{e}");
        let e = err(&LINKED.replace("tcp/10.0.0.1:7447", "tcp/10.0.0.1"));
        assert!(
            e.contains("router_connect") && e.contains("no :PORT"),
            "{e}"
        );
        let e = err(&LINKED
            .replace("router_connect", "router_listen")
            .replace("10.0.0.1", "127.0.0.1"));
        assert!(e.contains("own endpoint"), "{e}");
        let e = err(&LINKED.replace(
            "router: \"tcp/127.0.0.1:7447\",",
            "router: null, zenoh_config: \"z.json5\",",
        ));
        assert!(e.contains("need a hosted router"), "{e}");
        let e = err(&LINKED
            .replace(
                "router: \"tcp/127.0.0.1:7447\",",
                "router: null, zenoh_config: \"z.json5\",",
            )
            .replace("router_connect: [\"tcp/10.0.0.1:7447\"],", ""));
        assert!(e.contains("needs a hosted router"), "{e}");
        let e = err(&LINKED.replace("services:", "zenoh_config: \"z.json5\", services:"));
        assert!(e.contains("drop `zenoh_config`"), "{e}");
        let e = err(&LINKED.replace("\"client\"", "\"router\""));
        assert!(e.contains("router"), "{e}");
    }

    #[test]
    fn tls_is_the_default_and_plain_tcp_stays_on_loopback() {
        let dir = Profile::parse(
            &GOOD.replace("services:", "tls: \"certs\", host: \"robot\", services:"),
            "p",
        )
        .unwrap();
        assert_eq!(dir.security, Security::Tls(TlsSource::Dir("certs".into())));
        assert_eq!(dir.host, "robot");
        let e = err(&GOOD.replace("services:", "tls: \"certs\", plain_tcp: true, services:"));
        assert!(e.contains("exclude each other"), "{e}");
        let e = err(&GOOD.replace("services:", "tls: \"\", services:"));
        assert!(e.contains("`tls` is empty"), "{e}");
        let e = err(&GOOD.replace("services:", "host: \"a b\", services:"));
        assert!(e.contains("host"), "{e}");
        let e = err(&GOOD
            .replace("tcp/127.0.0.1:7447", "tcp/0.0.0.0:7447")
            .replace("services:", "plain_tcp: true, services:"));
        assert!(e.contains("loopback only"), "{e}");
        // `asor up --plain-tcp` / `--tls` on a parsed profile.
        let mut p = Profile::parse(GOOD, "p").unwrap();
        p.set_security(Security::PlainTcp).unwrap();
        assert_eq!(p.service_mode, ServiceMode::Peer);
        p.set_security(Security::Tls(TlsSource::Auto)).unwrap();
        assert_eq!(p.service_mode, ServiceMode::Client);
        let mut linked = Profile::parse(LINKED, "p").unwrap();
        assert!(
            linked
                .set_security(Security::PlainTcp)
                .unwrap_err()
                .contains("loopback only")
        );
        // An external router: the services' file sets the mode.
        let ext = Profile::parse(
            r#"{name: "t", router: null, zenoh_config: "z.json5", services: [{name: "sim", bin: "asor-sim"}]}"#,
            "p",
        )
        .unwrap();
        assert_eq!(ext.service_mode, ServiceMode::Peer);
    }
}
