//! Harness for the integration tests: finds the real `asor` binary, makes
//! scratch directories, runs processes with deadlines instead of sleeps.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// The target directory of this build profile (`target/release`).
pub fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/it-<hash> -> target/<profile>
    exe.parent()
        .and_then(Path::parent)
        .expect("target profile dir")
        .to_path_buf()
}

/// Builds every binary of the workspace once per test process (`cargo test`
/// does not rebuild other packages' binaries by itself, so a test would
/// otherwise run a stale one), and returns the directory holding them.
/// `--workspace` keeps the features of the tests' own build, so nothing
/// is rebuilt twice.
pub fn build_bins() -> PathBuf {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = profile_dir();
        let mut cmd = Command::new(env!("CARGO"));
        cmd.args(["build", "--workspace", "--bins"]);
        // What `cargo test` sets for this test binary must not reach the
        // build: build scripts that read e.g. CARGO_MANIFEST_DIR would see
        // it change and rebuild (ring, then zenoh, rerun and everything
        // above: minutes, and again at the next plain `cargo build`).
        for (k, _) in std::env::vars_os() {
            let k = k.to_string_lossy();
            let set_by_cargo_test = k == "LD_LIBRARY_PATH"
                || k == "CARGO_MANIFEST_DIR"
                || k == "CARGO_MANIFEST_PATH"
                || k == "CARGO_CRATE_NAME"
                || k == "CARGO_PRIMARY_PACKAGE"
                || k == "CARGO_TARGET_TMPDIR"
                || k.starts_with("CARGO_PKG_")
                || k.starts_with("CARGO_BIN_");
            if set_by_cargo_test {
                cmd.env_remove(k.as_ref());
            }
        }
        if dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        let status = cmd.status().expect("running cargo build for the binaries");
        assert!(status.success(), "building the workspace binaries failed");
        dir
    })
    .clone()
}

/// Path of a workspace binary (`asor`, `asor-motor`, `asor-fake-service`, …),
/// built by [`build_bins`]; panics with the reason when it does not exist.
pub fn bin(name: &str) -> PathBuf {
    let p = build_bins().join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        p.is_file(),
        "{} does not exist: no workspace crate builds a binary named {name}",
        p.display()
    );
    p
}

/// Whether a workspace binary exists (for tests of services not merged yet).
pub fn has_bin(name: &str) -> bool {
    build_bins()
        .join(format!("{name}{}", std::env::consts::EXE_SUFFIX))
        .is_file()
}

/// Path of the `asor` binary of this build profile.
pub fn asor_bin() -> PathBuf {
    bin("asor")
}

/// A free TCP port on 127.0.0.1 (released before returning; good enough
/// for a router the test starts at once).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// A fresh, empty scratch directory, unique per test and process.
pub fn scratch(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join("asor-tests").join(format!(
        "{name}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("creating scratch dir");
    dir
}

/// An `asor` command with the given arguments.
pub fn asor(args: &[&str]) -> Command {
    let mut c = Command::new(asor_bin());
    c.args(args).env("RUST_LOG", "warn");
    c
}

/// Waits for a child up to `timeout`, killing it if it overruns.
pub fn wait_with_deadline(mut child: Child, timeout: Duration) -> Output {
    let start = Instant::now();
    loop {
        match child.try_wait().expect("polling child") {
            Some(_) => return child.wait_with_output().expect("collecting output"),
            None if start.elapsed() > timeout => {
                let _ = child.kill();
                let out = child.wait_with_output().expect("collecting output");
                panic!(
                    "process overran {timeout:?}; stderr: {}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            None => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

/// Runs a command to completion within `timeout`.
pub fn run(mut cmd: Command, timeout: Duration) -> Output {
    let child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawning");
    wait_with_deadline(child, timeout)
}

/// Polls `cond` every 20 ms until it holds or `timeout` passes.
pub fn eventually(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    cond()
}
