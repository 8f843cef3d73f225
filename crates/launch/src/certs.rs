//! A deployment's certificates: one CA, and one certificate per identity of
//! [`asor_proto::acl`] (each pipeline service, `launcher`, `operator`, and
//! `router-{host}` for every host's router), made with `rcgen`.
//!
//! Layout of the directory (`asor certs init DIR`): `ca.pem`, `ca.key`,
//! and `{identity}.pem` + `{identity}.key`. Keys are ECDSA P-256, written
//! with mode 0600. `ca.key` signs new certificates (`asor certs add`); keep
//! it off the hosts that only run services.

use asor_proto::acl::{LAUNCHER, OPERATOR, ROUTER_PREFIX};
use asor_proto::keys::{Name, SERVICES};
use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose, PKCS_ECDSA_P256_SHA256,
};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The CA's private key in a certificate directory.
pub const CA_KEY: &str = "ca.key";
pub use asor_profile::LOCAL_HOST;
/// Days a certificate is valid.
pub const VALID_DAYS: i64 = 365;
const CA_NAME: &str = "asor deployment CA";

/// Why certificates could not be made.
#[derive(Debug, thiserror::Error)]
pub enum CertError {
    /// Writing or reading a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// rcgen refused.
    #[error("making {what}: {source}")]
    Rcgen {
        /// The certificate.
        what: String,
        /// Why.
        source: rcgen::Error,
    },
    /// A bad request.
    #[error("{0}")]
    Bad(String),
}

/// One host: its name (a key chunk) and the addresses other hosts dial
/// its router on (IP addresses or DNS names; `localhost` and 127.0.0.1 are
/// always in).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Host {
    /// The host's name: its router's identity is `router-{name}`.
    pub name: String,
    /// Extra subject alternative names.
    pub addresses: Vec<String>,
}

impl Host {
    /// `NAME` or `NAME=ADDR[,ADDR…]`.
    pub fn parse(s: &str) -> Result<Host, CertError> {
        let (name, addrs) = s.split_once('=').unwrap_or((s, ""));
        Name::new(name).map_err(|e| CertError::Bad(format!("host {name:?}: {e}")))?;
        Ok(Host {
            name: name.to_owned(),
            addresses: addrs
                .split(',')
                .filter(|a| !a.is_empty())
                .map(str::to_owned)
                .collect(),
        })
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CertError + '_ {
    move |source| CertError::Io {
        path: path.to_owned(),
        source,
    }
}

fn rc(what: &str) -> impl FnOnce(rcgen::Error) -> CertError + '_ {
    move |source| CertError::Rcgen {
        what: what.to_owned(),
        source,
    }
}

fn dn(cn: &str) -> DistinguishedName {
    let mut d = DistinguishedName::new();
    d.push(DnType::CommonName, cn);
    d
}

fn validity(p: &mut CertificateParams) {
    let now = time::OffsetDateTime::now_utc();
    p.not_before = now - time::Duration::days(1);
    p.not_after = now + time::Duration::days(VALID_DAYS);
}

/// The CA's parameters: the same every time, so a CA key read back signs
/// certificates that chain to the `ca.pem` made with it.
fn ca_params() -> CertificateParams {
    let mut ca = CertificateParams::default();
    ca.distinguished_name = dn(CA_NAME);
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    ca
}

fn write(path: &Path, text: &str, secret: bool) -> Result<(), CertError> {
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    if secret {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(0o600);
    }
    let mut f = o.open(path).map_err(io(path))?;
    f.write_all(text.as_bytes()).map_err(io(path))
}

/// Every identity a deployment of `hosts` needs: the pipeline services,
/// `launcher`, `operator`, and `router-{host}` per host (always
/// `router-local`, the router of a profile that names no host).
pub fn identities(hosts: &[Host]) -> Vec<(String, Vec<String>)> {
    let mut out: Vec<(String, Vec<String>)> = SERVICES
        .iter()
        .map(|s| s.name.to_owned())
        .chain([LAUNCHER.to_owned(), OPERATOR.to_owned()])
        .map(|n| (n, Vec::new()))
        .collect();
    let mut hosts = hosts.to_vec();
    if !hosts.iter().any(|h| h.name == LOCAL_HOST) {
        hosts.push(Host {
            name: LOCAL_HOST.to_owned(),
            addresses: Vec::new(),
        });
    }
    for h in hosts {
        out.push((format!("{ROUTER_PREFIX}{}", h.name), h.addresses));
    }
    out
}

/// Makes a CA and the certificates of [`identities`] in `dir` (which must
/// be missing or empty). Returns the identities written.
pub fn init(dir: &Path, hosts: &[Host]) -> Result<Vec<String>, CertError> {
    if dir.exists() && std::fs::read_dir(dir).map_err(io(dir))?.next().is_some() {
        return Err(CertError::Bad(format!(
            "{} is not empty (certificates are never overwritten; `asor certs add` adds one)",
            dir.display()
        )));
    }
    // Written beside, then renamed into place: a reader sees no
    // directory or a complete one.
    let name = dir
        .file_name()
        .map_or_else(|| "certs".into(), |n| n.to_string_lossy().into_owned());
    let tmp = dir.with_file_name(format!(".{name}.partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let ca_key = KeyPair::generate_for(&PKCS_ECDSA_P256_SHA256).map_err(rc("the CA key"))?;
    let mut params = ca_params();
    validity(&mut params);
    params.not_after = time::OffsetDateTime::now_utc() + time::Duration::days(10 * VALID_DAYS);
    let ca = params.self_signed(&ca_key).map_err(rc("the CA"))?;
    write(&tmp.join(asor_runtime::tls::CA_FILE), &ca.pem(), false)?;
    write(&tmp.join(CA_KEY), &ca_key.serialize_pem(), true)?;
    let mut names = Vec::new();
    for (name, sans) in identities(hosts) {
        issue(&tmp, &ca_key, &name, &sans)?;
        names.push(name);
    }
    std::fs::rename(&tmp, dir).map_err(io(dir))?;
    Ok(names)
}

/// Adds the certificate of `identity` (with extra names `sans`) to `dir`,
/// signed by its `ca.key`; an existing one is never overwritten.
pub fn add(dir: &Path, identity: &str, sans: &[String]) -> Result<(), CertError> {
    Name::new(identity).map_err(|e| CertError::Bad(format!("identity {identity:?}: {e}")))?;
    let p = dir.join(CA_KEY);
    let pem = std::fs::read_to_string(&p).map_err(io(&p))?;
    let ca_key = KeyPair::from_pem(&pem).map_err(rc("the CA key"))?;
    issue(dir, &ca_key, identity, sans)
}

fn issue(dir: &Path, ca_key: &KeyPair, name: &str, sans: &[String]) -> Result<(), CertError> {
    let issuer = Issuer::new(ca_params(), ca_key);
    let key = KeyPair::generate_for(&PKCS_ECDSA_P256_SHA256).map_err(rc(name))?;
    let mut all = vec!["localhost".to_owned(), "127.0.0.1".to_owned()];
    all.extend(sans.iter().cloned());
    let mut p = CertificateParams::new(all).map_err(rc(name))?;
    p.distinguished_name = dn(name);
    p.is_ca = IsCa::ExplicitNoCa;
    p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    p.extended_key_usages = vec![
        ExtendedKeyUsagePurpose::ServerAuth,
        ExtendedKeyUsagePurpose::ClientAuth,
    ];
    p.use_authority_key_identifier_extension = true;
    validity(&mut p);
    let cert = p.signed_by(&key, &issuer).map_err(rc(name))?;
    let (c, k) = (
        dir.join(format!("{name}.pem")),
        dir.join(format!("{name}.key")),
    );
    if c.exists() || k.exists() {
        return Err(CertError::Bad(format!(
            "{} already exists: certificates are never overwritten",
            c.display()
        )));
    }
    write(&c, &cert.pem(), false)?;
    write(&k, &key.serialize_pem(), true)
}

/// A `zenohd` configuration for the router of `host` (robot `robot`), for
/// the systemd path where `zenohd` runs instead of the router `asor up`
/// hosts: TLS only with `router-{host}`'s certificate, the grants of every
/// router certificate in `dir` (deny by default), listening on `listen` and
/// dialling `connect`. `certs_at` is where the directory will sit on that
/// host (default: `dir` as given, made absolute).
pub fn zenohd(
    dir: &Path,
    host: &str,
    robot: &Name,
    listen: &[String],
    connect: &[String],
    certs_at: Option<&Path>,
) -> Result<String, CertError> {
    let identity = format!("{ROUTER_PREFIX}{host}");
    asor_runtime::tls::TlsFiles::find(dir, &identity).map_err(|e| CertError::Bad(e.to_string()))?;
    let at = match certs_at {
        Some(p) => p.to_path_buf(),
        None => std::path::absolute(dir).map_err(io(dir))?,
    };
    let files = asor_runtime::tls::TlsFiles {
        ca: at.join(asor_runtime::tls::CA_FILE),
        cert: at.join(format!("{identity}.pem")),
        key: at.join(format!("{identity}.key")),
    };
    let acl = asor_runtime::tls::acl_json(robot, &router_hosts(dir)?);
    let header = format!(
        "Written by `asor certs zenohd` for host {host}, robot {robot}: run `zenohd -c THIS_FILE`.\n\
         TLS only (certificate {identity}, CA in {}), access control deny by default.",
        at.display()
    );
    asor_runtime::tls::zenohd_config(&files, listen, connect, &acl, &header)
        .map_err(|e| CertError::Bad(e.to_string()))
}

/// The hosts whose router certificates `dir` holds (`router-{host}.pem`).
pub fn router_hosts(dir: &Path) -> Result<Vec<String>, CertError> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(io(dir))? {
        let e = e.map_err(io(dir))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(host) = name
            .strip_prefix(ROUTER_PREFIX)
            .and_then(|n| n.strip_suffix(".pem"))
        {
            out.push(host.to_owned());
        }
    }
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("asor-certs-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn init_makes_one_certificate_per_identity_and_never_overwrites() {
        let d = tmp("init");
        let hosts = [Host::parse("robot=192.168.1.10,robot.lan").unwrap()];
        let names = init(&d, &hosts).unwrap();
        for n in [
            "motor",
            "arm",
            "sim",
            "launcher",
            "operator",
            "router-robot",
            "router-local",
        ] {
            assert!(names.contains(&n.to_owned()), "{n}");
            let pem = std::fs::read_to_string(d.join(format!("{n}.pem"))).unwrap();
            assert!(pem.starts_with("-----BEGIN CERTIFICATE-----"), "{n}");
            assert!(asor_runtime::tls::TlsFiles::find(&d, n).is_ok());
        }
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(d.join("motor.key"))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o077, 0, "keys are private: {mode:o}");
        assert_eq!(router_hosts(&d).unwrap(), vec!["local", "robot"]);
        assert!(init(&d, &[]).unwrap_err().to_string().contains("not empty"));
        // A new host from the same CA; an existing name is refused.
        add(&d, "router-lab", &["10.0.0.2".into()]).unwrap();
        assert_eq!(router_hosts(&d).unwrap(), vec!["lab", "local", "robot"]);
        assert!(
            add(&d, "motor", &[])
                .unwrap_err()
                .to_string()
                .contains("already exists")
        );
        assert!(add(&d, "bad/name", &[]).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }

    /// The file `asor certs zenohd` writes starts a real Zenoh router (what
    /// `zenohd -c FILE` does with the same library), and a service with a
    /// certificate of the deployment's CA joins it over TLS.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_router_runs_from_the_zenohd_config_and_a_service_joins_it_over_tls() {
        let d = tmp("zenohd");
        init(&d, &[Host::parse("robot").unwrap()]).unwrap();
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let robot = Name::new("al5d").unwrap();
        let text = zenohd(&d, "robot", &robot, std::slice::from_ref(&ep), &[], None).unwrap();
        assert!(text.contains("router-robot.pem") && text.contains("\"deny\""));
        assert!(
            zenohd(&d, "nohost", &robot, std::slice::from_ref(&ep), &[], None)
                .unwrap_err()
                .to_string()
                .contains("router-nohost"),
        );
        let router = zenoh::open(zenoh::Config::from_json5(&text).unwrap())
            .await
            .unwrap();
        let motor = asor_runtime::RuntimeConfig {
            connect: vec![ep],
            tls_dir: Some(d.clone()),
            ..asor_runtime::RuntimeConfig::loopback("al5d")
        };
        let node = tokio::time::timeout(
            std::time::Duration::from_secs(10),
            asor_runtime::Node::open(&motor, "motor"),
        )
        .await
        .expect("joining within 10 s")
        .unwrap();
        let router_zid = router.info().zid().await;
        tokio::time::timeout(std::time::Duration::from_secs(10), async {
            while !node
                .session()
                .info()
                .routers_zid()
                .await
                .any(|z| z == router_zid)
            {
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
            }
        })
        .await
        .expect("the service sees the router over TLS within 10 s");
        let _ = node.close().await;
        let _ = router.close().await;
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn hosts_parse_with_and_without_addresses() {
        assert_eq!(
            Host::parse("robot").unwrap(),
            Host {
                name: "robot".into(),
                addresses: vec![]
            }
        );
        assert_eq!(
            Host::parse("a=1.2.3.4,b").unwrap().addresses,
            vec!["1.2.3.4", "b"]
        );
        assert!(Host::parse("a b=1").is_err());
    }
}
