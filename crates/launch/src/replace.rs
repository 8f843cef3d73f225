//! `asor replace`: which services a request replaces, with which flags, and
//! in which order. Pure: the launcher ([`crate::up`]) does the starting,
//! waiting and stopping.
//!
//! - A service is named by its profile name; `FLAG=VALUE` changes the flag
//!   of every named service that has it in its profile args (or of every
//!   named service, if none has it), `SERVICE.FLAG=VALUE` one service's.
//! - The stages that run one checkpoint change together: a request that
//!   gives one of them another `--checkpoint` replaces every service of the
//!   profile that runs the same checkpoint, with the new one. With the
//!   checkpoint id in every header ([`asor_proto::Header::model`]) the old
//!   and the new stages then run side by side without mixing.
//! - The simulator and the arm bridge own the world and the serial port:
//!   the old instance stops before the new one starts. Every other service
//!   overlaps: the new instance starts, is seen ready, and only then is the
//!   old one stopped.

use asor_profile::{ServiceSpec, set_flag};

/// Services replaced stop-first (they own a device or the world).
pub const EXCLUSIVE: [&str; 2] = ["sim", "arm"];

/// The flag that names a stage's checkpoint.
pub const CHECKPOINT_FLAG: &str = "checkpoint";

/// What a request does.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plan {
    /// Profile indices of the services replaced, in profile order.
    pub members: Vec<usize>,
    /// Each member's profile args after the overrides.
    pub args: Vec<Vec<String>>,
    /// Members that joined because they run the same checkpoint as a named one.
    pub joined: Vec<usize>,
    /// Members replaced stop-first ([`EXCLUSIVE`]).
    pub exclusive: Vec<bool>,
}

/// The value of `--flag` in `args` (its last occurrence).
pub fn flag_value<'a>(args: &'a [String], flag: &str) -> Option<&'a str> {
    let long = format!("--{flag}");
    let eq = format!("--{flag}=");
    let mut found = None;
    for (i, a) in args.iter().enumerate() {
        if *a == long {
            found = args.get(i + 1).map(String::as_str);
        } else if let Some(v) = a.strip_prefix(&eq) {
            found = Some(v);
        }
    }
    found
}

/// Plans a request against the profile's services and their current args
/// (`current[i]`: service `i`'s args as its running instance got them).
pub fn plan(
    services: &[ServiceSpec],
    current: &[Vec<String>],
    names: &[String],
    set: &[String],
) -> Result<Plan, String> {
    if names.is_empty() {
        return Err("name at least one service".into());
    }
    let index = |n: &str| {
        services
            .iter()
            .position(|s| s.name.as_str() == n)
            .ok_or_else(|| {
                let all: Vec<&str> = services.iter().map(|s| s.name.as_str()).collect();
                format!(
                    "this profile has no service `{n}` (it has {})",
                    all.join(", ")
                )
            })
    };
    let mut named = Vec::new();
    for n in names {
        let i = index(n)?;
        if named.contains(&i) {
            return Err(format!("`{n}` is named twice"));
        }
        named.push(i);
    }
    let mut args: Vec<Option<Vec<String>>> = vec![None; services.len()];
    for &i in &named {
        args[i] = Some(current[i].clone());
    }
    for s in set {
        let (target, value) = s
            .split_once('=')
            .ok_or_else(|| format!("--set {s:?}: expected FLAG=VALUE or SERVICE.FLAG=VALUE"))?;
        let (service, flag) = match target.split_once('.') {
            Some((svc, f)) => (Some(svc), f),
            None => (None, target),
        };
        if flag.is_empty() || flag.starts_with('-') {
            return Err(format!(
                "--set {s:?}: give the flag without dashes (checkpoint=DIR)"
            ));
        }
        let targets: Vec<usize> = match service {
            Some(svc) => {
                let i = index(svc)?;
                if !named.contains(&i) {
                    return Err(format!(
                        "--set {s:?}: `{svc}` is not among the services replaced"
                    ));
                }
                vec![i]
            }
            None => {
                let having: Vec<usize> = named
                    .iter()
                    .copied()
                    .filter(|&i| flag_value(&current[i], flag).is_some())
                    .collect();
                if having.is_empty() {
                    named.clone()
                } else {
                    having
                }
            }
        };
        for i in targets {
            if let Some(a) = args[i].as_mut() {
                set_flag(a, flag, value);
            }
        }
    }
    // Stages of one checkpoint change together.
    let mut joined = Vec::new();
    for &i in &named {
        let (Some(old), Some(new)) = (
            flag_value(&current[i], CHECKPOINT_FLAG),
            args[i]
                .as_deref()
                .and_then(|a| flag_value(a, CHECKPOINT_FLAG)),
        ) else {
            continue;
        };
        if old == new {
            continue;
        }
        let new = new.to_owned();
        for (j, a) in current.iter().enumerate() {
            if flag_value(a, CHECKPOINT_FLAG) != Some(old) {
                continue;
            }
            match args[j].as_mut() {
                Some(b) => {
                    if flag_value(b, CHECKPOINT_FLAG) == Some(old) {
                        set_flag(b, CHECKPOINT_FLAG, &new);
                    }
                }
                None => {
                    let mut b = a.clone();
                    set_flag(&mut b, CHECKPOINT_FLAG, &new);
                    args[j] = Some(b);
                    joined.push(j);
                }
            }
        }
    }
    // No two members may end on different checkpoints that were one.
    let members: Vec<usize> = (0..services.len()).filter(|&i| args[i].is_some()).collect();
    for &a in &members {
        for &b in &members {
            let old = (
                flag_value(&current[a], CHECKPOINT_FLAG),
                flag_value(&current[b], CHECKPOINT_FLAG),
            );
            let new = (
                args[a]
                    .as_deref()
                    .and_then(|x| flag_value(x, CHECKPOINT_FLAG)),
                args[b]
                    .as_deref()
                    .and_then(|x| flag_value(x, CHECKPOINT_FLAG)),
            );
            if old.0.is_some() && old.0 == old.1 && new.0 != new.1 {
                return Err(format!(
                    "`{}` and `{}` run one checkpoint and would end on two ({} and {})",
                    services[a].name,
                    services[b].name,
                    new.0.unwrap_or("-"),
                    new.1.unwrap_or("-")
                ));
            }
        }
    }
    joined.sort_unstable();
    Ok(Plan {
        exclusive: members
            .iter()
            .map(|&i| EXCLUSIVE.contains(&services[i].name.as_str()))
            .collect(),
        args: members
            .iter()
            .map(|&i| args[i].clone().unwrap_or_default())
            .collect(),
        members,
        joined,
    })
}

/// A fresh instance id for a child (`--instance`): 32 hex digits, the first
/// not 0, drawn from `salt` (the launcher passes the time in ns), the
/// process id and a per-process count, so no two starts share one.
pub fn new_instance(salt: u128) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static STARTS: AtomicU64 = AtomicU64::new(0);
    let n = STARTS.fetch_add(1, Ordering::Relaxed);
    let seed = (salt as u64) ^ ((salt >> 64) as u64) ^ (u64::from(std::process::id()) << 40);
    let mut r = asor_world::Rng::derive(seed, n);
    let mut out = format!("{:016x}{:016x}", r.next_u64(), r.next_u64());
    if out.starts_with('0') {
        out.replace_range(0..1, "1");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use asor_profile::Profile;

    fn services() -> Vec<ServiceSpec> {
        Profile::parse(
            r#"{ name: "t", robot: "al5d", router: "tcp/127.0.0.1:7447", plain_tcp: true,
                 services: [
                   { name: "sim", bin: "asor-sim", args: [] },
                   { name: "camera", bin: "asor-camera", args: ["--source", "sim"] },
                   { name: "attention", bin: "asor-attention", args: ["--checkpoint", "models/a"] },
                   { name: "vision", bin: "asor-vision", args: ["--checkpoint", "models/a"] },
                   { name: "motor", bin: "asor-motor", args: ["--checkpoint=models/a"] },
                   { name: "arm", bin: "asor-arm-bridge", args: [] },
                 ] }"#,
            "test",
        )
        .unwrap()
        .services
    }

    fn current(s: &[ServiceSpec]) -> Vec<Vec<String>> {
        s.iter().map(|x| x.args.clone()).collect()
    }

    fn v(x: &[&str]) -> Vec<String> {
        x.iter().map(|s| (*s).to_owned()).collect()
    }

    #[test]
    fn a_new_checkpoint_for_one_stage_replaces_every_stage_of_that_checkpoint() {
        let s = services();
        let p = plan(
            &s,
            &current(&s),
            &v(&["motor"]),
            &v(&["checkpoint=models/b"]),
        )
        .unwrap();
        assert_eq!(p.members, [2, 3, 4]);
        assert_eq!(p.joined, [2, 3]);
        for a in &p.args {
            assert_eq!(flag_value(a, "checkpoint"), Some("models/b"), "{a:?}");
        }
        assert_eq!(p.exclusive, [false, false, false]);
    }

    #[test]
    fn other_flags_change_only_the_named_service_and_the_same_checkpoint_joins_nothing() {
        let s = services();
        let p = plan(
            &s,
            &current(&s),
            &v(&["motor"]),
            &v(&["confidence-min=-1", "motor.checkpoint=models/a"]),
        )
        .unwrap();
        assert_eq!(p.members, [4]);
        assert!(p.joined.is_empty());
        assert_eq!(flag_value(&p.args[0], "confidence-min"), Some("-1"));
        // A flag some named services have goes to those only.
        let p = plan(
            &s,
            &current(&s),
            &v(&["camera", "vision"]),
            &v(&["source=replay"]),
        )
        .unwrap();
        assert_eq!(flag_value(&p.args[0], "source"), Some("replay"));
        assert_eq!(flag_value(&p.args[1], "source"), None);
    }

    #[test]
    fn the_world_and_the_serial_port_are_replaced_stop_first() {
        let s = services();
        let p = plan(&s, &current(&s), &v(&["arm", "camera", "sim"]), &[]).unwrap();
        assert_eq!(p.members, [0, 1, 5]);
        assert_eq!(p.exclusive, [true, false, true]);
    }

    #[test]
    fn bad_requests_are_refused_with_the_reason() {
        let s = services();
        let c = current(&s);
        let e = |n: &[&str], set: &[&str]| plan(&s, &c, &v(n), &v(set)).unwrap_err();
        assert!(e(&[], &[]).contains("at least one"));
        assert!(e(&["planner"], &[]).contains("no service `planner`"));
        assert!(e(&["motor", "motor"], &[]).contains("twice"));
        assert!(e(&["motor"], &["checkpoint"]).contains("FLAG=VALUE"));
        assert!(e(&["motor"], &["--checkpoint=x"]).contains("without dashes"));
        assert!(e(&["motor"], &["vision.checkpoint=x"]).contains("not among"));
        // Two stages of one checkpoint told to end on two.
        assert!(
            e(
                &["vision", "motor"],
                &["vision.checkpoint=models/b", "motor.checkpoint=models/c"]
            )
            .contains("would end on two")
        );
    }

    #[test]
    fn instance_ids_are_valid_and_differ() {
        let a = new_instance(1);
        let b = new_instance(1);
        assert_ne!(a, b);
        for id in [a, b] {
            assert_eq!(asor_runtime::config::parse_instance(&id), Ok(id.clone()));
        }
    }
}
