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

/// A shutdown that fires on SIGINT or SIGTERM (Ctrl-C, systemd stop).
/// Must be called inside a tokio runtime.
pub fn shutdown_on_signal() -> Shutdown {
    let (trigger, handle) = shutdown();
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
