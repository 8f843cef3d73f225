//! `asor status`: which services of a robot are alive and how they are doing.

use asor_proto::Health;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write;

/// The status table: one row per service that is alive or reported health.
pub fn table(alive: &BTreeSet<String>, health: &BTreeMap<String, Health>) -> String {
    let names: BTreeSet<&String> = alive.iter().chain(health.keys()).collect();
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<12} {:<5} {:>8} {:>8} {:>9} {:>7} {:>7}  extras",
        "service", "alive", "in Hz", "out Hz", "malformed", "stale", "unsafe"
    );
    if names.is_empty() {
        let _ = writeln!(s, "(no service is alive)");
    }
    for n in names {
        let yes = if alive.contains(n) { "yes" } else { "no" };
        match health.get(n) {
            Some(h) => {
                let extras: Vec<String> = h.extra.iter().map(|(k, v)| format!("{k}={v}")).collect();
                let _ = writeln!(
                    s,
                    "{:<12} {:<5} {:>8.1} {:>8.1} {:>9} {:>7} {:>7}  {}",
                    n,
                    yes,
                    h.in_hz,
                    h.out_hz,
                    h.counters.dropped_malformed,
                    h.counters.dropped_stale,
                    h.counters.dropped_unsafe,
                    extras.join(" ")
                );
            }
            None => {
                let _ = writeln!(
                    s,
                    "{:<12} {:<5} {:>8} {:>8} {:>9} {:>7} {:>7}  (no health report)",
                    n, yes, "-", "-", "-", "-", "-"
                );
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use asor_proto::{Counters, Header};

    #[test]
    fn table_rows_for_alive_and_reporting_services() {
        let alive: BTreeSet<String> = ["motor".to_owned(), "camera".to_owned()].into();
        let mut health = BTreeMap::new();
        health.insert(
            "motor".to_owned(),
            Health {
                header: Header::new("motor"),
                service: "motor".into(),
                uptime_ns: 1,
                in_hz: 2.0,
                out_hz: 2.0,
                counters: Counters {
                    dropped_malformed: 3,
                    dropped_stale: 4,
                    dropped_unsafe: 5,
                    ..Counters::default()
                },
                extra: vec![("resets".into(), 1)],
            },
        );
        health.insert(
            "arm".to_owned(),
            Health {
                header: Header::new("arm"),
                service: "arm".into(),
                uptime_ns: 1,
                in_hz: 0.0,
                out_hz: 10.0,
                counters: Counters::default(),
                extra: vec![],
            },
        );
        let t = table(&alive, &health);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 4, "{t}");
        assert!(
            lines[1].starts_with("arm") && lines[1].contains(" no "),
            "{t}"
        );
        assert!(
            lines[2].starts_with("camera") && lines[2].contains("(no health report)"),
            "{t}"
        );
        assert!(
            lines[3].starts_with("motor") && lines[3].contains("resets=1"),
            "{t}"
        );
        assert!(
            lines[3].contains("  3 ") && lines[3].contains("  5 "),
            "{t}"
        );
        assert!(table(&BTreeSet::new(), &BTreeMap::new()).contains("no service is alive"));
    }
}
