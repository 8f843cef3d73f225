//! Shutdown as an argument: services take a [`Shutdown`] and stop when it
//! fires, so tests stop them deterministically and `main` ties it to signals.

use tokio::sync::watch;

/// Fires the [`Shutdown`]s made with it. Dropping it fires them too.
#[derive(Debug)]
pub struct ShutdownTrigger {
    tx: watch::Sender<bool>,
}

/// A handle that resolves once shutdown is requested. Clone it freely.
#[derive(Debug, Clone)]
pub struct Shutdown {
    rx: watch::Receiver<bool>,
}

/// A trigger and its first handle.
pub fn shutdown() -> (ShutdownTrigger, Shutdown) {
    let (tx, rx) = watch::channel(false);
    (ShutdownTrigger { tx }, Shutdown { rx })
}

impl ShutdownTrigger {
    /// Requests shutdown.
    pub fn fire(&self) {
        self.tx.send_replace(true);
    }

    /// Another handle.
    pub fn subscribe(&self) -> Shutdown {
        Shutdown {
            rx: self.tx.subscribe(),
        }
    }
}

impl Shutdown {
    /// Whether shutdown was requested.
    pub fn is_fired(&self) -> bool {
        *self.rx.borrow() || self.rx.has_changed().is_err()
    }

    /// Resolves when shutdown is requested (at once if it was).
    pub async fn wait(&mut self) {
        // An error means the trigger was dropped: that is a shutdown too.
        let _ = self.rx.wait_for(|fired| *fired).await;
    }
}

/// Set to `stdin` by a parent whose death must stop this process: the
/// launcher keeps the write end of the child's stdin open and never writes,
/// so end-of-file on stdin means the parent is gone, however it ended
/// (`kill -9` included).
pub const PARENT_PIPE_ENV: &str = "ASOR_PARENT_PIPE";

/// A shutdown that fires on SIGINT or SIGTERM (Ctrl-C, systemd stop), and
/// when stdin reaches end-of-file if [`PARENT_PIPE_ENV`] is `stdin` (the
/// launcher that started this process died).
/// Must be called inside a tokio runtime.
pub fn shutdown_on_signal() -> Shutdown {
    let (trigger, handle) = shutdown();
    let trigger = std::sync::Arc::new(trigger);
    if std::env::var_os(PARENT_PIPE_ENV).is_some_and(|v| v == "stdin") {
        let t = trigger.clone();
        let watch = std::thread::Builder::new()
            .name("parent-pipe".into())
            .spawn(move || {
                wait_for_eof(std::io::stdin().lock());
                tracing::warn!("the launcher is gone (its pipe closed): shutting down");
                t.fire();
            });
        if let Err(e) = watch {
            tracing::warn!(error = %e, "cannot watch the launcher's pipe");
        }
    }
    tokio::spawn(async move {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            match signal(SignalKind::terminate()) {
                Ok(mut term) => {
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                }
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
        }
        #[cfg(not(unix))]
        {
            let _ = tokio::signal::ctrl_c().await;
        }
        tracing::info!("shutdown requested");
        trigger.fire();
    });
    handle
}

/// Reads (and discards) until end-of-file or an error other than an
/// interrupted read.
fn wait_for_eof(mut r: impl std::io::Read) {
    let mut buf = [0u8; 256];
    loop {
        match r.read(&mut buf) {
            Ok(0) => return,
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return,
        }
    }
}

#[cfg(test)]
mod pipe_tests {
    use std::sync::mpsc::{RecvTimeoutError, channel};
    use std::time::Duration;

    #[test]
    fn the_watch_returns_at_end_of_file_only() {
        let (mut rd, mut wr) = std::io::pipe().expect("a pipe");
        let (tx, rx) = channel();
        let h = std::thread::spawn(move || {
            super::wait_for_eof(&mut rd);
            tx.send(()).unwrap();
        });
        std::io::Write::write_all(&mut wr, b"bytes are not an end").unwrap();
        assert_eq!(
            rx.recv_timeout(Duration::from_millis(200)),
            Err(RecvTimeoutError::Timeout),
            "returned while the pipe was open"
        );
        drop(wr);
        rx.recv_timeout(Duration::from_secs(10))
            .expect("no return at end of file");
        h.join().unwrap();
    }
}
