//! Child processes: started with their output in a log file, in a process
//! group of their own (a Ctrl-C reaches the launcher only, which then stops
//! them in order), watched by a task that reports their exit.
//!
//! The watching task owns the `Child` and signals it only while `try_wait`
//! says it has not been reaped, so a signal never reaches a recycled pid.

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, ExitStatus, Stdio};
use std::time::Duration;
use tokio::sync::mpsc;

/// How often an exit is looked for.
const POLL: Duration = Duration::from_millis(50);

/// A child's exit, reported by its watcher.
#[derive(Debug)]
pub struct Exited {
    /// Index of the service in the profile.
    pub index: usize,
    /// Which start of that service (1 for the first).
    pub generation: u32,
    /// How it ended (`None`: it could not be waited for).
    pub status: Option<ExitStatus>,
}

#[derive(Debug, Clone, Copy)]
enum Stop {
    Term,
    Kill,
}

/// A running child. Dropping the handle kills the child.
#[derive(Debug)]
pub struct ChildHandle {
    /// Its pid.
    pub pid: u32,
    /// Which start of the service.
    pub generation: u32,
    stop: mpsc::UnboundedSender<Stop>,
}

impl ChildHandle {
    /// Asks it to stop (SIGTERM).
    pub fn terminate(&self) {
        let _ = self.stop.send(Stop::Term);
    }

    /// Kills it (SIGKILL).
    pub fn kill(&self) {
        let _ = self.stop.send(Stop::Kill);
    }
}

/// Starts `program args` with stdout and stderr appended to `log`, and a
/// task that sends its [`Exited`] on `exits`.
pub fn spawn(
    index: usize,
    generation: u32,
    program: &Path,
    args: &[String],
    log: &Path,
    exits: mpsc::UnboundedSender<Exited>,
) -> std::io::Result<ChildHandle> {
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)?;
    writeln!(
        file,
        "=== asor up: start {generation}: {} {}",
        program.display(),
        args.join(" ")
    )?;
    // The child's stdin is a pipe whose write end only this process holds
    // (inside `child`, never written): when the launcher dies, even by
    // SIGKILL, the child reads end-of-file and shuts down
    // (`asor_runtime::PARENT_PIPE_ENV`).
    let mut child = Command::new(program)
        .args(args)
        .env(asor_runtime::PARENT_PIPE_ENV, "stdin")
        .stdin(Stdio::piped())
        .stdout(file.try_clone()?)
        .stderr(file)
        .process_group(0)
        .spawn()?;
    let pid = child.id();
    let (tx, mut rx) = mpsc::unbounded_channel();
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(POLL);
        let mut killed = false;
        loop {
            match child.try_wait() {
                Ok(None) => {}
                Ok(Some(status)) => {
                    let _ = exits.send(Exited {
                        index,
                        generation,
                        status: Some(status),
                    });
                    return;
                }
                Err(e) => {
                    tracing::warn!(pid, error = %e, "cannot wait for a child");
                    let _ = exits.send(Exited {
                        index,
                        generation,
                        status: None,
                    });
                    return;
                }
            }
            tokio::select! {
                _ = tick.tick() => {}
                s = rx.recv(), if !killed => match s {
                    Some(Stop::Term) => {
                        if let Ok(p) = i32::try_from(pid) {
                            let _ = kill(Pid::from_raw(p), Signal::SIGTERM);
                        }
                    }
                    Some(Stop::Kill) | None => {
                        let _ = child.kill();
                        killed = true;
                    }
                },
            }
        }
    });
    Ok(ChildHandle {
        pid,
        generation,
        stop: tx,
    })
}

/// The last `n` lines of a log file (for error messages).
pub fn log_tail(log: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}
