//! Hung services: alive on the bus (their liveliness token stays) but no
//! longer working. The pure watch over their health reports: a service is
//! hung when it reports being busy on one event (`busy_ms`, set by
//! `asor_runtime::serve` around each event) for its limit, or when its
//! reports stop for that long. The launcher kills a hung service and the
//! supervisor restarts it; meanwhile the arm bridge holds on its watchdog.

use std::time::{Duration, Instant};

/// Why a service counts as hung.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hang {
    /// It has been on one event this long.
    Busy(Duration),
    /// Its last health report is this old.
    Silent(Duration),
}

impl std::fmt::Display for Hang {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Hang::Busy(d) => write!(f, "busy on one event for {:.1} s", d.as_secs_f64()),
            Hang::Silent(d) => write!(f, "no health report for {:.1} s", d.as_secs_f64()),
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Seen {
    at: Instant,
    busy: Duration,
}

/// The last health report of each service, by index.
#[derive(Debug)]
pub struct HangWatch {
    limits: Vec<Option<Duration>>,
    seen: Vec<Option<Seen>>,
}

impl HangWatch {
    /// One limit per service (`None`: never judged hung).
    pub fn new(limits: impl IntoIterator<Item = Option<Duration>>) -> HangWatch {
        let limits: Vec<_> = limits.into_iter().collect();
        let seen = vec![None; limits.len()];
        HangWatch { limits, seen }
    }

    /// A health report of service `i` at `now`, busy on its current event
    /// for `busy` (zero when idle).
    pub fn report(&mut self, i: usize, now: Instant, busy: Duration) {
        if let Some(s) = self.seen.get_mut(i) {
            *s = Some(Seen { at: now, busy });
        }
    }

    /// Forgets service `i` (it was restarted: judged again from its first
    /// report, so a slow start is not a hang).
    pub fn forget(&mut self, i: usize) {
        if let Some(s) = self.seen.get_mut(i) {
            *s = None;
        }
    }

    /// The services hung at `now`, of those `alive` says are alive.
    pub fn hung(&self, now: Instant, alive: impl Fn(usize) -> bool) -> Vec<(usize, Hang)> {
        let mut out = Vec::new();
        for (i, (limit, seen)) in self.limits.iter().zip(&self.seen).enumerate() {
            let (Some(limit), Some(s)) = (limit, seen) else {
                continue;
            };
            if !alive(i) {
                continue;
            }
            let since = now.saturating_duration_since(s.at);
            if since >= *limit {
                out.push((i, Hang::Silent(since)));
            } else if s.busy > Duration::ZERO && s.busy + since >= *limit {
                out.push((i, Hang::Busy(s.busy + since)));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: Duration = Duration::from_secs(1);

    #[test]
    fn busy_or_silent_past_the_limit_is_hung_and_a_restart_is_judged_afresh() {
        let t0 = Instant::now();
        let mut w = HangWatch::new([Some(5 * S), Some(5 * S), None]);
        let all = |_| true;
        // Nothing reported yet: nothing judged (the ready timeout covers start-up).
        assert!(w.hung(t0 + 60 * S, all).is_empty());
        w.report(0, t0, Duration::ZERO);
        w.report(1, t0, 2 * S);
        w.report(2, t0, 100 * S);
        assert!(w.hung(t0 + 2 * S, all).is_empty());
        // Busy 2 s at t0, still so 3 s later: 5 s on one event.
        assert_eq!(w.hung(t0 + 3 * S, all), vec![(1, Hang::Busy(5 * S))]);
        // Idle but reporting every second: fine; silent for 5 s: hung.
        for k in 1..=4 {
            w.report(0, t0 + k * S, Duration::ZERO);
            w.report(1, t0 + k * S, Duration::ZERO);
        }
        assert!(w.hung(t0 + 8 * S, all).is_empty());
        assert_eq!(w.hung(t0 + 9 * S, all).len(), 2);
        assert_eq!(
            w.hung(t0 + 9 * S, |i| i == 1),
            vec![(1, Hang::Silent(5 * S))]
        );
        w.forget(1);
        assert_eq!(w.hung(t0 + 9 * S, all), vec![(0, Hang::Silent(5 * S))]);
    }
}
