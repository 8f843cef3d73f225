//! Who may say what on the bus: for each identity (the common name of the
//! certificate a session presents), the key expressions it may publish and
//! the ones it may subscribe to. The router enforces the table (deny by
//! default, `asor_runtime::acl_json`); anything not granted here is
//! refused.
//!
//! | identity | publishes | subscribes |
//! |---|---|---|
//! | each pipeline service | its own keys (`{robot}/{service}/**`: topics, health, liveliness token) | its input and `task/spec` |
//! | `launcher` | `task/spec`, `launcher/**` | everything of the robot |
//! | `operator` (`asor task`, `asor down`, `asor status`, `asor replace`) | `task/spec`, `launcher/down`, `launcher/replace`, its liveliness tokens | everything of the robot |
//! | `router-{host}` (another host's router) | everything of the robot | everything of the robot |
//!
//! So only the motor publishes `motor/command`, only the arm bridge writes
//! `arm/ssc32`, and only the launcher and an operator send `task/spec` and
//! `launcher/down`; only the launcher tells the arm bridge which motor
//! instance drives the arm (`launcher/handover`).

use crate::keys::{self, Name, Service, TASK_SPEC};

/// The identity of `asor up` (the launcher), when it is not the router itself.
pub const LAUNCHER: &str = "launcher";
/// The identity of an operator's commands: `asor task`, `asor down`, `asor status`.
pub const OPERATOR: &str = "operator";
/// Identities that start with this are routers of other hosts
/// (`router-{host}`): they relay what their own router let through.
pub const ROUTER_PREFIX: &str = "router-";

/// What one identity may do.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grant {
    /// The certificate's common name.
    pub identity: String,
    /// Key expressions it may put on (and declare liveliness tokens on).
    pub publishes: Vec<String>,
    /// Key expressions it may subscribe to (and receive puts on).
    pub subscribes: Vec<String>,
}

/// The keys `service` consumes besides `task/spec` (which every stage
/// follows).
pub fn inputs(service: Service, robot: &Name) -> Vec<String> {
    let k = |s: &str| s.to_owned();
    match service.name {
        n if n == keys::SIM.name => vec![
            keys::arm_serial(robot),
            k(keys::ARM_STATE.at(robot).as_str()),
        ],
        n if n == keys::CAMERA.name => vec![k(keys::SIM_FRAME.at(robot).as_str())],
        n if n == keys::AUGMENTOR.name => vec![k(keys::CAMERA_FRAME.at(robot).as_str())],
        n if n == keys::ATTENTION.name => vec![k(keys::AUGMENTOR_FRAME.at(robot).as_str())],
        n if n == keys::VISION.name => vec![k(keys::ATTENTION_MAP.at(robot).as_str())],
        n if n == keys::MOTOR.name => vec![k(keys::VISION_LATENT.at(robot).as_str())],
        n if n == keys::ARM.name => vec![
            k(keys::MOTOR_COMMAND.at(robot).as_str()),
            k(keys::launcher_handover(robot).as_str()),
        ],
        _ => Vec::new(),
    }
}

/// The grants of every identity of `robot`'s pipeline, plus one
/// `router-{host}` grant per name in `routers`.
pub fn grants(robot: &Name, routers: &[String]) -> Vec<Grant> {
    let all = keys::robot_all(robot);
    let task = TASK_SPEC.at(robot).as_str().to_owned();
    let mut out: Vec<Grant> = keys::SERVICES
        .iter()
        .map(|s| {
            let mut subscribes = inputs(*s, robot);
            subscribes.push(task.clone());
            Grant {
                identity: s.name.to_owned(),
                publishes: vec![keys::service_all(robot, s.name)],
                subscribes,
            }
        })
        .collect();
    out.push(Grant {
        identity: LAUNCHER.to_owned(),
        publishes: vec![task.clone(), keys::service_all(robot, LAUNCHER)],
        subscribes: vec![all.clone()],
    });
    out.push(Grant {
        identity: OPERATOR.to_owned(),
        publishes: vec![
            task,
            keys::launcher_down(robot),
            keys::launcher_replace(robot).as_str().to_owned(),
            keys::alive_all(robot),
        ],
        subscribes: vec![all.clone()],
    });
    for r in routers {
        out.push(Grant {
            identity: format!("{ROUTER_PREFIX}{r}"),
            publishes: vec![all.clone()],
            subscribes: vec![all.clone()],
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot() -> Name {
        Name::new("al5d").unwrap()
    }

    fn grant<'a>(g: &'a [Grant], who: &str) -> &'a Grant {
        g.iter().find(|g| g.identity == who).unwrap()
    }

    /// Whether a granted pattern covers `key` (the table's patterns end in
    /// `/**`, hold one `*` chunk, or are exact).
    fn covers(pattern: &str, key: &str) -> bool {
        if let Some(prefix) = pattern.strip_suffix("/**") {
            return key == prefix || key.starts_with(&format!("{prefix}/"));
        }
        let (p, k): (Vec<&str>, Vec<&str>) =
            (pattern.split('/').collect(), key.split('/').collect());
        p.len() == k.len()
            && p.iter()
                .zip(&k)
                .all(|(a, b)| a == b || (*a == "*" && !b.starts_with('@')))
    }

    fn may_publish(g: &[Grant], who: &str, key: &str) -> bool {
        g.iter()
            .filter(|g| g.identity == who)
            .any(|g| g.publishes.iter().any(|p| covers(p, key)))
    }

    #[test]
    fn only_the_motor_commands_and_only_the_bridge_writes_the_line() {
        let r = robot();
        let g = grants(&r, &["compute".into()]);
        let command = keys::MOTOR_COMMAND.at(&r).as_str().to_owned();
        let serial = keys::arm_serial(&r);
        let task = TASK_SPEC.at(&r).as_str().to_owned();
        let down = keys::launcher_down(&r);
        for who in keys::SERVICES
            .iter()
            .map(|s| s.name)
            .chain([LAUNCHER, OPERATOR])
        {
            assert_eq!(may_publish(&g, who, &command), who == "motor", "{who}");
            assert_eq!(may_publish(&g, who, &serial), who == "arm", "{who}");
            assert_eq!(
                may_publish(&g, who, &task),
                who == LAUNCHER || who == OPERATOR,
                "{who}"
            );
            assert_eq!(
                may_publish(&g, who, &down),
                who == LAUNCHER || who == OPERATOR,
                "{who}"
            );
            assert_eq!(
                may_publish(&g, who, keys::launcher_replace(&r).as_str()),
                who == LAUNCHER || who == OPERATOR,
                "{who}"
            );
            // Only the launcher says which motor drives the arm, and
            // reports on replacements.
            for k in [
                keys::launcher_handover(&r).as_str().to_owned(),
                keys::launcher_replace_report(&r).as_str().to_owned(),
            ] {
                assert_eq!(may_publish(&g, who, &k), who == LAUNCHER, "{who} {k}");
            }
        }
        // Nobody else, and another host's router relays.
        assert!(!may_publish(&g, "intruder", &command));
        assert!(may_publish(&g, "router-compute", &command));
    }

    #[test]
    fn every_service_may_publish_its_health_and_token_and_read_its_input() {
        let r = robot();
        let g = grants(&r, &[]);
        for s in keys::SERVICES {
            let name = Name::new(s.name).unwrap();
            assert!(may_publish(&g, s.name, keys::health(&r, &name).as_str()));
            assert!(may_publish(
                &g,
                s.name,
                &keys::alive(&r, &name, &crate::Origin([1; 16]))
            ));
            let mine = grant(&g, s.name);
            let inputs = inputs(s, &r);
            assert!(!inputs.is_empty(), "{}: an input", s.name);
            assert_eq!(
                mine.subscribes.len(),
                inputs.len() + 1,
                "{}: inputs and task",
                s.name
            );
            assert!(
                mine.subscribes
                    .contains(&TASK_SPEC.at(&r).as_str().to_owned())
            );
        }
        assert!(
            grant(&g, "arm")
                .subscribes
                .contains(&keys::MOTOR_COMMAND.at(&r).as_str().to_owned())
        );
        // An operator's liveliness tokens, not a service's topics.
        assert!(may_publish(
            &g,
            OPERATOR,
            &keys::alive(&r, &Name::new("status-1").unwrap(), &crate::Origin([2; 16]))
        ));
        assert!(!may_publish(&g, OPERATOR, keys::ARM_STATE.at(&r).as_str()));
    }
}
