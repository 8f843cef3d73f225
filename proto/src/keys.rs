//! Every key expression of the pipeline, built here and nowhere else.
//!
//! A key is `asor/@v3/{robot}/{publisher}/{topic}`: named by the service that
//! publishes it, never by its consumer. `@v3` is a verbatim chunk, so nodes of
//! another protocol version never hear each other; bump it together with
//! [`crate::PROTOCOL_VERSION`]. The robot comes early, so `asor/@v3/{robot}/**`
//! records everything one robot does.
//!
//! | key (after `asor/@v3/{robot}/`) | payload | publisher | QoS |
//! |---|---|---|---|
//! | `camera/frame` | [`Frame`] | camera, sim | latest-only |
//! | `augmentor/frame` | [`Frame`] | augmentor | latest-only |
//! | `attention/map` | [`Attention`] | attention | reliable, block |
//! | `vision/latent` | [`Latent`] | vision | reliable, block |
//! | `vision/reconstruction` | [`Reconstruction`] | vision | latest-only |
//! | `motor/command` | [`MotorCommand`] | motor | reliable, block |
//! | `arm/state` | [`ArmState`] | arm bridge, sim | reliable, block |
//! | `task/spec` | [`TaskMsg`] | task driver | reliable, block |
//! | `arm/ssc32` | raw SSC-32 ASCII lines (no envelope) | arm bridge (`sim` backend) | reliable, block |
//! | `{service}/health` | [`Health`] | every service | best effort |
//! | `{service}/alive/{instance}` | liveliness token (`instance`: the session's [`Origin`]) | every service | |
//! | `launcher/replace` | [`ReplaceRequest`] | operator (`asor replace`) | reliable |
//! | `launcher/replace/report` | [`ReplaceReport`] | launcher | reliable |
//! | `launcher/handover` | [`Handover`] | launcher | reliable |

use crate::{
    ArmState, Attention, Episode, Frame, Handover, Health, Latent, MotorCommand, Origin,
    Reconstruction, ReplaceReport, ReplaceRequest, TaskMsg,
};
use std::fmt;
use std::marker::PhantomData;

/// The prefix of every key: project and protocol version.
pub const PREFIX: &str = "asor/@v3";
/// Longest robot or service name in bytes.
pub const MAX_NAME_LEN: usize = 64;

/// Why a robot or service name was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    /// The name is empty.
    #[error("empty name")]
    Empty,
    /// The name is longer than [`MAX_NAME_LEN`].
    #[error("name longer than {MAX_NAME_LEN} bytes")]
    TooLong,
    /// The name holds a character outside `[A-Za-z0-9_-]` (so no `/`, `*`,
    /// `$`, `#`, `?`, `@` or space can change the key's structure).
    #[error("invalid character {0:?} in name (allowed: A-Z a-z 0-9 _ -)")]
    BadChar(char),
}

/// A validated key chunk: a robot or a service name.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Name(String);

impl Name {
    /// Validates a name: 1 ..= [`MAX_NAME_LEN`] bytes of `[A-Za-z0-9_-]`.
    pub fn new(s: &str) -> Result<Name, NameError> {
        if s.is_empty() {
            return Err(NameError::Empty);
        }
        if s.len() > MAX_NAME_LEN {
            return Err(NameError::TooLong);
        }
        if let Some(c) = s
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
        {
            return Err(NameError::BadChar(c));
        }
        Ok(Name(s.to_owned()))
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Name {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for Name {
    type Err = NameError;
    fn from_str(s: &str) -> Result<Name, NameError> {
        Name::new(s)
    }
}

/// A topic: a publisher chunk and a topic chunk, bound to its payload type.
#[derive(Debug)]
pub struct Topic<M> {
    /// The publishing service's key chunk.
    pub publisher: &'static str,
    /// The topic chunk.
    pub topic: &'static str,
    _payload: PhantomData<fn() -> M>,
}

impl<M> Clone for Topic<M> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M> Copy for Topic<M> {}

impl<M> Topic<M> {
    const fn new(publisher: &'static str, topic: &'static str) -> Topic<M> {
        Topic {
            publisher,
            topic,
            _payload: PhantomData,
        }
    }

    /// The key of this topic for one robot.
    pub fn at(&self, robot: &Name) -> Key<M> {
        Key::new(format!(
            "{PREFIX}/{robot}/{}/{}",
            self.publisher, self.topic
        ))
    }
}

/// A complete key expression bound to its payload type.
#[derive(Debug)]
pub struct Key<M> {
    key: String,
    _payload: PhantomData<fn() -> M>,
}

impl<M> Clone for Key<M> {
    fn clone(&self) -> Self {
        Key::new(self.key.clone())
    }
}

impl<M> PartialEq for Key<M> {
    fn eq(&self, other: &Self) -> bool {
        self.key == other.key
    }
}

impl<M> Key<M> {
    fn new(key: String) -> Key<M> {
        Key {
            key,
            _payload: PhantomData,
        }
    }

    /// The key expression.
    pub fn as_str(&self) -> &str {
        &self.key
    }
}

impl<M> fmt::Display for Key<M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.key)
    }
}

/// A service of the pipeline: the key chunk it joins the bus and publishes
/// under, and the binary that runs it. Each service's names are defined
/// here once: the service declares itself with its constant, the launcher
/// reads [`SERVICES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Service {
    /// The name on the bus (a key chunk, a valid [`Name`]).
    pub name: &'static str,
    /// The binary's name.
    pub bin: &'static str,
}

/// The simulator (plays the camera hardware and the SSC-32 board).
pub const SIM: Service = Service {
    name: "sim",
    bin: "asor-sim",
};
/// The camera stage.
pub const CAMERA: Service = Service {
    name: "camera",
    bin: "asor-camera",
};
/// The augmentor stage.
pub const AUGMENTOR: Service = Service {
    name: "augmentor",
    bin: "asor-augmentor",
};
/// The attention stage.
pub const ATTENTION: Service = Service {
    name: "attention",
    bin: "asor-attention",
};
/// The vision stage (encoder and generator).
pub const VISION: Service = Service {
    name: "vision",
    bin: "asor-vision",
};
/// The motor stage (LSTM-MDN).
pub const MOTOR: Service = Service {
    name: "motor",
    bin: "asor-motor",
};
/// The arm bridge.
pub const ARM: Service = Service {
    name: "arm",
    bin: "asor-arm-bridge",
};
/// Every service of the pipeline, in the order of the stream.
pub const SERVICES: [Service; 7] = [SIM, CAMERA, AUGMENTOR, ATTENTION, VISION, MOTOR, ARM];

/// Raw frames of the simulated camera (the simulator plays camera hardware).
pub const SIM_FRAME: Topic<Frame> = Topic::new(SIM.name, "frame");
/// Finished episodes, judged by the simulator.
pub const SIM_EPISODE: Topic<Episode> = Topic::new(SIM.name, "episode");
/// Camera frames, preprocessed to the model's input size.
pub const CAMERA_FRAME: Topic<Frame> = Topic::new(CAMERA.name, "frame");
/// Augmented frames (pasted clutter).
pub const AUGMENTOR_FRAME: Topic<Frame> = Topic::new(AUGMENTOR.name, "frame");
/// Attention maps and masked frames.
pub const ATTENTION_MAP: Topic<Attention> = Topic::new(ATTENTION.name, "map");
/// Latents of masked frames.
pub const VISION_LATENT: Topic<Latent> = Topic::new(VISION.name, "latent");
/// Reconstructions from latents.
pub const VISION_RECONSTRUCTION: Topic<Reconstruction> = Topic::new(VISION.name, "reconstruction");
/// Arm commands.
pub const MOTOR_COMMAND: Topic<MotorCommand> = Topic::new(MOTOR.name, "command");
/// Arm state.
pub const ARM_STATE: Topic<ArmState> = Topic::new(ARM.name, "state");
/// The task of the current episode.
pub const TASK_SPEC: Topic<TaskMsg> = Topic::new("task", "spec");

/// The simulated serial line: the arm bridge's `sim` backend publishes the
/// exact SSC-32 bytes it would write to the port (no codec envelope), and the
/// simulator process executes them. Reliable, blocking.
pub fn arm_serial(robot: &Name) -> String {
    format!("{PREFIX}/{robot}/arm/ssc32")
}

/// Where `asor down` asks every launcher of `robot` to stop (an empty put).
pub fn launcher_down(robot: &Name) -> String {
    format!("{PREFIX}/{robot}/launcher/down")
}

/// The health key of one service.
pub fn health(robot: &Name, service: &Name) -> Key<Health> {
    Key::new(format!("{PREFIX}/{robot}/{service}/health"))
}

/// The health keys of every service of one robot (a wildcard, for subscribers).
pub fn health_all(robot: &Name) -> Key<Health> {
    Key::new(format!("{PREFIX}/{robot}/*/health"))
}

/// The liveliness-token key of one instance of a service: two instances
/// of a service (during `asor replace`) hold two tokens.
pub fn alive(robot: &Name, service: &Name, instance: &Origin) -> String {
    format!("{PREFIX}/{robot}/{service}/alive/{instance}")
}

/// The liveliness-token keys of every instance of one service (a wildcard).
pub fn alive_of(robot: &Name, service: &Name) -> String {
    format!("{PREFIX}/{robot}/{service}/alive/*")
}

/// The service and instance chunks of a liveliness-token key made by [`alive`].
pub fn parse_alive(key: &str) -> Option<(&str, &str)> {
    let rest = key.strip_prefix(PREFIX)?.strip_prefix('/')?;
    let mut parts = rest.split('/');
    let (_robot, service, alive, instance) =
        (parts.next()?, parts.next()?, parts.next()?, parts.next()?);
    (alive == "alive" && !instance.is_empty() && parts.next().is_none())
        .then_some((service, instance))
}

/// The service chunk of a liveliness-token key made by [`alive`].
pub fn service_of_alive(key: &str) -> Option<&str> {
    parse_alive(key).map(|(s, _)| s)
}

/// Where `asor replace` asks the launcher of `robot` to replace services.
pub fn launcher_replace(robot: &Name) -> Key<ReplaceRequest> {
    Key::new(format!("{PREFIX}/{robot}/launcher/replace"))
}

/// Where the launcher answers replace requests.
pub fn launcher_replace_report(robot: &Name) -> Key<ReplaceReport> {
    Key::new(format!("{PREFIX}/{robot}/launcher/replace/report"))
}

/// Where the launcher tells the arm bridge which motor instance drives the arm.
pub fn launcher_handover(robot: &Name) -> Key<Handover> {
    Key::new(format!("{PREFIX}/{robot}/launcher/handover"))
}

/// A key outside the pipeline's topics for raw-byte benchmarks
/// (`{robot}/raw/{topic}`): nothing of the pipeline subscribes to it.
pub fn bench_raw(robot: &Name, topic: &str) -> String {
    format!("{PREFIX}/{robot}/raw/{topic}")
}

/// The liveliness-token keys of every instance of every service of one
/// robot (a wildcard).
pub fn alive_all(robot: &Name) -> String {
    format!("{PREFIX}/{robot}/*/alive/*")
}

/// Everything one service of one robot publishes: its topics, health and
/// liveliness token (a wildcard, for access control).
pub fn service_all(robot: &Name, service: &str) -> String {
    format!("{PREFIX}/{robot}/{service}/**")
}

/// Everything one robot publishes (a wildcard, for recorders).
pub fn robot_all(robot: &Name) -> String {
    format!("{PREFIX}/{robot}/**")
}
