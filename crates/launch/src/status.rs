//! `asor status`: which services of a robot are alive and how they are doing.

use asor_proto::Health;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write;

/// A service instance: its service name and its instance id (the origin
/// its messages carry, hex).
pub type Instance = (String, String);

/// The status table: one row per service instance that is alive or
/// reported health (two of one service while `asor replace` runs), with
/// what it runs (its labels, e.g. `checkpoint=…`) after its extras.
pub fn table(alive: &BTreeSet<Instance>, health: &BTreeMap<Instance, Health>) -> String {
    let names: BTreeSet<&Instance> = alive.iter().chain(health.keys()).collect();
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<12} {:<8} {:<5} {:>8} {:>8} {:>9} {:>7} {:>7}  extras",
        "service", "instance", "alive", "in Hz", "out Hz", "malformed", "stale", "unsafe"
    );
    if names.is_empty() {
        let _ = writeln!(s, "(no service is alive)");
    }
    for n in names {
        let yes = if alive.contains(n) { "yes" } else { "no" };
        let short: String = n.1.chars().take(8).collect();
        match health.get(n) {
            Some(h) => {
                let extras: Vec<String> = h
                    .extra
                    .iter()
                    .map(|(k, v)| format!("{k}={v}"))
                    .chain(h.labels.iter().map(|(k, v)| format!("{k}={v}")))
                    .collect();
                let _ = writeln!(
                    s,
                    "{:<12} {:<8} {:<5} {:>8.1} {:>8.1} {:>9} {:>7} {:>7}  {}",
                    n.0,
                    short,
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
                    "{:<12} {:<8} {:<5} {:>8} {:>8} {:>9} {:>7} {:>7}  (no health report)",
                    n.0, short, yes, "-", "-", "-", "-", "-"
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
        let i = |n: &str, id: &str| (n.to_owned(), id.to_owned());
        let alive: BTreeSet<Instance> = [i("motor", "abcdef0123"), i("camera", "c0ffee")].into();
        let mut health = BTreeMap::new();
        health.insert(
            i("motor", "abcdef0123"),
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
                labels: vec![("checkpoint".into(), "models/x".into())],
            },
        );
        health.insert(
            i("arm", "a1"),
            Health {
                header: Header::new("arm"),
                service: "arm".into(),
                uptime_ns: 1,
                in_hz: 0.0,
                out_hz: 10.0,
                counters: Counters::default(),
                extra: vec![],
                labels: vec![],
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
            lines[3].starts_with("motor")
                && lines[3].contains("resets=1")
                && lines[3].contains(" abcdef01 ")
                && lines[3].ends_with("checkpoint=models/x"),
            "{t}"
        );
        assert!(
            lines[3].contains("  3 ") && lines[3].contains("  5 "),
            "{t}"
        );
        assert!(table(&BTreeSet::new(), &BTreeMap::new()).contains("no service is alive"));
    }
}
