//! Per-episode metadata (`episodes/<id>/episode.json`) and the scene objects
//! it lists.

use asor_proto::task::{Colour, Shape, TaskSpec};
use serde::{Deserialize, Serialize};

/// Period of one step row in seconds (the data are about 10 Hz).
pub const STEP_PERIOD_S: f64 = 0.1;

/// One object on the table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneObject {
    /// Object shape.
    pub shape: Shape,
    /// Object colour.
    pub colour: Colour,
    /// Position on the table in metres, in the producer's world frame.
    pub x: f32,
    /// Position on the table in metres, in the producer's world frame.
    pub y: f32,
    /// Heading about the vertical axis in radians.
    pub yaw: f32,
}

impl SceneObject {
    /// Compact text form `shape:colour:x:y:yaw`, e.g. `bowl:red:0.1:-0.05:1.5`
    /// (used by the still-image label files). Floats round-trip exactly.
    pub fn to_compact(&self) -> String {
        format!(
            "{}:{}:{}:{}:{}",
            self.shape.name(),
            self.colour.name(),
            self.x,
            self.y,
            self.yaw
        )
    }

    /// Parses [`SceneObject::to_compact`]; the error says which part is bad.
    pub fn from_compact(text: &str) -> Result<SceneObject, String> {
        let parts: Vec<&str> = text.split(':').map(str::trim).collect();
        if parts.len() != 5 {
            return Err(format!(
                "object {text:?}: expected shape:colour:x:y:yaw, found {} part(s)",
                parts.len()
            ));
        }
        let shape = shape_from_name(parts[0])
            .ok_or_else(|| format!("object {text:?}: unknown shape {:?}", parts[0]))?;
        let colour = colour_from_name(parts[1])
            .ok_or_else(|| format!("object {text:?}: unknown colour {:?}", parts[1]))?;
        let num = |i: usize, what: &str| -> Result<f32, String> {
            match parts[i].parse::<f32>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(format!("object {text:?}: bad {what} {:?}", parts[i])),
            }
        };
        Ok(SceneObject {
            shape,
            colour,
            x: num(2, "x")?,
            y: num(3, "y")?,
            yaw: num(4, "yaw")?,
        })
    }
}

/// The shape with this canonical name (`Shape::name`), e.g. `qr-box`.
pub fn shape_from_name(name: &str) -> Option<Shape> {
    Shape::ALL.into_iter().find(|s| s.name() == name)
}

/// The colour with this canonical name (`Colour::name`), e.g. `black-white`.
pub fn colour_from_name(name: &str) -> Option<Colour> {
    Colour::ALL.into_iter().find(|c| c.name() == name)
}

/// Contents of `episode.json`.
///
/// [`crate::DatasetWriter::begin_episode`] overwrites `id`, `steps`,
/// `step_period_s`, `image_width` and `image_height`; the caller fills the
/// rest (use [`EpisodeMeta::new`] for defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Zero-padded sequential id, also the directory name (`000000`, ...).
    pub id: String,
    /// The task demonstrated.
    pub task: TaskSpec,
    /// The task as a sentence (by default `task.to_string()`).
    pub sentence: String,
    /// Seed the producer used for this episode.
    pub seed: u64,
    /// Number of distractor objects in the scene.
    pub clutter: u32,
    /// Every object in the scene (target included) at the start.
    pub objects: Vec<SceneObject>,
    /// Whether the episode achieved the task, if known.
    pub success: Option<bool>,
    /// Number of step rows (and frames).
    pub steps: usize,
    /// Time between step rows in seconds.
    pub step_period_s: f64,
    /// Frame width in pixels.
    pub image_width: u32,
    /// Frame height in pixels.
    pub image_height: u32,
    /// Anything else the producer wants to keep.
    #[serde(default)]
    pub extra: serde_json::Value,
}

impl EpisodeMeta {
    /// Metadata for a task with defaults: sentence from the task, no
    /// objects, no clutter, unknown success, `extra = null`.
    pub fn new(task: TaskSpec, seed: u64) -> EpisodeMeta {
        EpisodeMeta {
            id: String::new(),
            task,
            sentence: task.to_string(),
            seed,
            clutter: 0,
            objects: Vec::new(),
            success: None,
            steps: 0,
            step_period_s: STEP_PERIOD_S,
            image_width: 0,
            image_height: 0,
            extra: serde_json::Value::Null,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compact_objects_round_trip() {
        let o = SceneObject {
            shape: Shape::QrBox,
            colour: Colour::BlackWhite,
            x: 0.1 + 0.2,
            y: -0.05,
            yaw: std::f32::consts::FRAC_PI_3,
        };
        let s = o.to_compact();
        assert!(s.starts_with("qr-box:black-white:"), "{s}");
        assert_eq!(SceneObject::from_compact(&s).unwrap(), o);
        assert!(SceneObject::from_compact("bowl:red:1:2").is_err());
        assert!(
            SceneObject::from_compact("cup:red:1:2:3")
                .unwrap_err()
                .contains("shape")
        );
        assert!(
            SceneObject::from_compact("bowl:red:1:x:3")
                .unwrap_err()
                .contains("bad y")
        );
    }

    #[test]
    fn names_cover_the_vocabulary() {
        for s in Shape::ALL {
            assert_eq!(shape_from_name(s.name()), Some(s));
        }
        for c in Colour::ALL {
            assert_eq!(colour_from_name(c.name()), Some(c));
        }
        assert_eq!(shape_from_name("cup"), None);
    }
}
