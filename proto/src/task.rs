//! Task specifications: `T = {a_m, (f_s, f_c)}` of the paper.
//!
//! A task names a manipulation action and the target object by shape and
//! colour. The vocabulary and the one-hot layouts follow the authors' code
//! (`seed-code.md` §5): 4 action slots (`5001`..`5004`), 8 shapes, 5 colours,
//! index = id − 1. Classifier heads add a class 0 for "fake / none".

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Manipulation action. Ids are the authors' task numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Action {
    /// `5001`: pick the target up and hold it above the table.
    PickUp,
    /// `5002`: push the target from left to right.
    Push,
}

/// Object shape, in the authors' id order (plate = 1 … ring = 8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Shape {
    /// Flat round plate.
    Plate,
    /// Plain cuboid box.
    Box,
    /// Box printed with a QR-like pattern.
    QrBox,
    /// Sheet of bubble wrap.
    BubbleWrap,
    /// Round bowl.
    Bowl,
    /// Folded towel.
    Towel,
    /// Foam dumbbell.
    Dumbbell,
    /// Flat ring.
    Ring,
}

/// Object colour, in the authors' id order (white = 1 … red = 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Colour {
    /// White.
    White,
    /// Blue.
    Blue,
    /// Black-and-white pattern.
    BlackWhite,
    /// Black.
    Black,
    /// Red.
    Red,
}

impl Action {
    /// All actions the simulator can demonstrate.
    pub const ALL: [Action; 2] = [Action::PickUp, Action::Push];
    /// Width of the action one-hot (the authors reserve 4 slots: 5001..5004).
    pub const ONE_HOT_LEN: usize = 4;

    /// The authors' numeric task id (`5001`, `5002`).
    pub fn code(self) -> u32 {
        match self {
            Action::PickUp => 5001,
            Action::Push => 5002,
        }
    }

    /// Inverse of [`Action::code`].
    pub fn from_code(code: u32) -> Option<Action> {
        match code {
            5001 => Some(Action::PickUp),
            5002 => Some(Action::Push),
            _ => None,
        }
    }

    /// Index into the action one-hot.
    pub fn index(self) -> usize {
        (self.code() - 5001) as usize
    }

    /// Canonical word(s).
    pub fn name(self) -> &'static str {
        match self {
            Action::PickUp => "pick-up",
            Action::Push => "push",
        }
    }
}

impl Shape {
    /// All shapes in id order.
    pub const ALL: [Shape; 8] = [
        Shape::Plate,
        Shape::Box,
        Shape::QrBox,
        Shape::BubbleWrap,
        Shape::Bowl,
        Shape::Towel,
        Shape::Dumbbell,
        Shape::Ring,
    ];

    /// Index into the shape one-hot (id − 1).
    pub fn index(self) -> usize {
        self as usize
    }

    /// Canonical name, as written in task sentences and on disk.
    pub fn name(self) -> &'static str {
        match self {
            Shape::Plate => "plate",
            Shape::Box => "box",
            Shape::QrBox => "qr-box",
            Shape::BubbleWrap => "bubble-wrap",
            Shape::Bowl => "bowl",
            Shape::Towel => "towel",
            Shape::Dumbbell => "dumbbell",
            Shape::Ring => "ring",
        }
    }
}

impl Colour {
    /// All colours in id order.
    pub const ALL: [Colour; 5] = [
        Colour::White,
        Colour::Blue,
        Colour::BlackWhite,
        Colour::Black,
        Colour::Red,
    ];

    /// Index into the colour one-hot (id − 1).
    pub fn index(self) -> usize {
        self as usize
    }

    /// Canonical name, as written in task sentences and on disk.
    pub fn name(self) -> &'static str {
        match self {
            Colour::White => "white",
            Colour::Blue => "blue",
            Colour::BlackWhite => "black-white",
            Colour::Black => "black",
            Colour::Red => "red",
        }
    }
}

/// A task: an action on the object of a given shape and colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct TaskSpec {
    /// What to do.
    pub action: Action,
    /// Shape of the target object.
    pub shape: Shape,
    /// Colour of the target object.
    pub colour: Colour,
}

impl TaskSpec {
    /// Builds a task.
    pub const fn new(action: Action, shape: Shape, colour: Colour) -> TaskSpec {
        TaskSpec {
            action,
            shape,
            colour,
        }
    }

    /// The ten tasks of the paper, in the order of its Table 1 rows
    /// (six pick-ups, then four pushes).
    pub const PAPER: [TaskSpec; 10] = [
        TaskSpec::new(Action::PickUp, Shape::Bowl, Colour::Red),
        TaskSpec::new(Action::PickUp, Shape::Towel, Colour::White),
        TaskSpec::new(Action::PickUp, Shape::Ring, Colour::Blue),
        TaskSpec::new(Action::PickUp, Shape::Dumbbell, Colour::Black),
        TaskSpec::new(Action::PickUp, Shape::Plate, Colour::White),
        TaskSpec::new(Action::PickUp, Shape::BubbleWrap, Colour::Red),
        TaskSpec::new(Action::Push, Shape::Bowl, Colour::Red),
        TaskSpec::new(Action::Push, Shape::Plate, Colour::White),
        TaskSpec::new(Action::Push, Shape::Box, Colour::Blue),
        TaskSpec::new(Action::Push, Shape::QrBox, Colour::BlackWhite),
    ];

    /// A short file-system friendly id, e.g. `pick-up-red-bowl`.
    pub fn slug(&self) -> String {
        format!(
            "{}-{}-{}",
            self.action.name(),
            self.colour.name(),
            self.shape.name()
        )
    }

    /// The task as the 4 + 8 + 5 = 17-dim one-hot the motor network reads
    /// (action, shape, colour), as in the authors' MDN input.
    pub fn one_hot(&self) -> [f32; Action::ONE_HOT_LEN + 8 + 5] {
        let mut v = [0.0; Action::ONE_HOT_LEN + 8 + 5];
        v[self.action.index()] = 1.0;
        v[Action::ONE_HOT_LEN + self.shape.index()] = 1.0;
        v[Action::ONE_HOT_LEN + 8 + self.colour.index()] = 1.0;
        v
    }
}

impl fmt::Display for TaskSpec {
    /// The sentence form, which [`TaskSpec::from_str`] reads back.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let shape = self.shape.name().replace('-', " ");
        let colour = match self.colour {
            Colour::BlackWhite => "black-white",
            c => c.name(),
        };
        match self.action {
            Action::PickUp => write!(f, "pick up the {colour} {shape}"),
            Action::Push => write!(f, "push the {colour} {shape} from left to right"),
        }
    }
}

/// Why a task sentence did not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseTaskError {
    /// No action word ("pick up", "push").
    #[error("no action in {0:?}: expected \"pick up\" or \"push\"")]
    NoAction(String),
    /// No known shape word.
    #[error(
        "no object shape in {0:?}: expected one of plate, box, qr box, bubble wrap, bowl, towel, dumbbell, ring"
    )]
    NoShape(String),
    /// No known colour word.
    #[error("no colour in {0:?}: expected one of white, blue, black-white, black, red")]
    NoColour(String),
    /// A word the vocabulary does not know.
    #[error("unknown word {word:?} in {sentence:?}")]
    UnknownWord {
        /// The offending word.
        word: String,
        /// The whole sentence.
        sentence: String,
    },
    /// Two different values for the same slot.
    #[error("{slot} given twice in {sentence:?}")]
    Ambiguous {
        /// Which slot: action, shape or colour.
        slot: &'static str,
        /// The whole sentence.
        sentence: String,
    },
}

/// One recognised phrase: a sequence of words and its meaning.
enum Token {
    Action(Action),
    Shape(Shape),
    Colour(Colour),
    Filler,
}

/// Phrases, longest first so "black white" wins over "black".
const PHRASES: &[(&[&str], Token)] = &[
    (&["pick", "up"], Token::Action(Action::PickUp)),
    (&["pickup"], Token::Action(Action::PickUp)),
    (&["push"], Token::Action(Action::Push)),
    (
        &["black", "and", "white"],
        Token::Colour(Colour::BlackWhite),
    ),
    (&["black", "white"], Token::Colour(Colour::BlackWhite)),
    (&["blackwhite"], Token::Colour(Colour::BlackWhite)),
    (&["bw"], Token::Colour(Colour::BlackWhite)),
    (&["white"], Token::Colour(Colour::White)),
    (&["blue"], Token::Colour(Colour::Blue)),
    (&["black"], Token::Colour(Colour::Black)),
    (&["red"], Token::Colour(Colour::Red)),
    (&["qr", "box"], Token::Shape(Shape::QrBox)),
    (&["qrbox"], Token::Shape(Shape::QrBox)),
    (&["bubble", "wrap"], Token::Shape(Shape::BubbleWrap)),
    (&["bubblewrap"], Token::Shape(Shape::BubbleWrap)),
    (&["plate"], Token::Shape(Shape::Plate)),
    (&["box"], Token::Shape(Shape::Box)),
    (&["bowl"], Token::Shape(Shape::Bowl)),
    (&["towel"], Token::Shape(Shape::Towel)),
    (&["dumbbell"], Token::Shape(Shape::Dumbbell)),
    (&["dumble"], Token::Shape(Shape::Dumbbell)),
    (&["ring"], Token::Shape(Shape::Ring)),
    (&["from", "left", "to", "right"], Token::Filler),
    (&["left", "to", "right"], Token::Filler),
    (&["the"], Token::Filler),
    (&["a"], Token::Filler),
    (&["please"], Token::Filler),
];

fn set<T: PartialEq + Copy>(
    slot: &mut Option<T>,
    value: T,
    name: &'static str,
    sentence: &str,
) -> Result<(), ParseTaskError> {
    match slot {
        Some(old) if *old != value => Err(ParseTaskError::Ambiguous {
            slot: name,
            sentence: sentence.to_owned(),
        }),
        _ => {
            *slot = Some(value);
            Ok(())
        }
    }
}

impl FromStr for TaskSpec {
    type Err = ParseTaskError;

    /// Parses sentences such as "pick up the red bowl", "Push the blue box
    /// from left to right", or the authors' "pick-up white plate".
    fn from_str(sentence: &str) -> Result<TaskSpec, ParseTaskError> {
        let lower = sentence.to_lowercase();
        let words: Vec<&str> = lower
            .split(|c: char| c.is_whitespace() || c == '-' || c == '_' || c == ',' || c == '.')
            .filter(|w| !w.is_empty())
            .collect();
        let (mut action, mut shape, mut colour) = (None, None, None);
        let mut i = 0;
        'words: while i < words.len() {
            for (phrase, token) in PHRASES {
                if words[i..].starts_with(phrase) {
                    match token {
                        Token::Action(a) => set(&mut action, *a, "action", sentence)?,
                        Token::Shape(s) => set(&mut shape, *s, "shape", sentence)?,
                        Token::Colour(c) => set(&mut colour, *c, "colour", sentence)?,
                        Token::Filler => {}
                    }
                    i += phrase.len();
                    continue 'words;
                }
            }
            return Err(ParseTaskError::UnknownWord {
                word: words[i].to_owned(),
                sentence: sentence.to_owned(),
            });
        }
        Ok(TaskSpec {
            action: action.ok_or_else(|| ParseTaskError::NoAction(sentence.to_owned()))?,
            shape: shape.ok_or_else(|| ParseTaskError::NoShape(sentence.to_owned()))?,
            colour: colour.ok_or_else(|| ParseTaskError::NoColour(sentence.to_owned()))?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_paper_sentences() {
        let t: TaskSpec = "pick up the red bowl".parse().unwrap();
        assert_eq!(t, TaskSpec::new(Action::PickUp, Shape::Bowl, Colour::Red));
        let t: TaskSpec = "Push the black-white QR box from left to right"
            .parse()
            .unwrap();
        assert_eq!(
            t,
            TaskSpec::new(Action::Push, Shape::QrBox, Colour::BlackWhite)
        );
        let t: TaskSpec = "pick-up black dumble".parse().unwrap();
        assert_eq!(
            t,
            TaskSpec::new(Action::PickUp, Shape::Dumbbell, Colour::Black)
        );
        let t: TaskSpec = "pick up the red bubble-wrap".parse().unwrap();
        assert_eq!(t.shape, Shape::BubbleWrap);
    }

    #[test]
    fn display_round_trips_for_every_paper_task() {
        for t in TaskSpec::PAPER {
            let back: TaskSpec = t.to_string().parse().unwrap();
            assert_eq!(back, t, "{t}");
            let back: TaskSpec = t.slug().parse().unwrap();
            assert_eq!(back, t, "{}", t.slug());
        }
    }

    #[test]
    fn rejects_bad_sentences_with_a_reason() {
        assert!(matches!(
            "the red bowl".parse::<TaskSpec>(),
            Err(ParseTaskError::NoAction(_))
        ));
        assert!(matches!(
            "pick up the red".parse::<TaskSpec>(),
            Err(ParseTaskError::NoShape(_))
        ));
        assert!(matches!(
            "pick up the bowl".parse::<TaskSpec>(),
            Err(ParseTaskError::NoColour(_))
        ));
        assert!(matches!(
            "pick up the green bowl".parse::<TaskSpec>(),
            Err(ParseTaskError::UnknownWord { .. })
        ));
        assert!(matches!(
            "pick up the red blue bowl".parse::<TaskSpec>(),
            Err(ParseTaskError::Ambiguous { slot: "colour", .. })
        ));
    }

    #[test]
    fn one_hot_layout_matches_the_authors() {
        let t = TaskSpec::new(Action::Push, Shape::Ring, Colour::Red);
        let v = t.one_hot();
        assert_eq!(v.iter().sum::<f32>(), 3.0);
        assert_eq!(v[1], 1.0); // 5002
        assert_eq!(v[4 + 7], 1.0); // ring = id 8
        assert_eq!(v[4 + 8 + 4], 1.0); // red = id 5
        assert_eq!(Action::from_code(5002), Some(Action::Push));
    }

    #[test]
    fn serde_uses_kebab_names() {
        let t = TaskSpec::new(Action::PickUp, Shape::QrBox, Colour::BlackWhite);
        let s = serde_json::to_string(&t).unwrap();
        assert_eq!(
            s,
            r#"{"action":"pick-up","shape":"qr-box","colour":"black-white"}"#
        );
    }
}

/// The task of an episode. Published by `task` (an operator or the
/// evaluation driver) when an episode starts.
///
/// `header.episode_id` names the episode; a new id tells the motor service
/// to reset its recurrent state.
///
/// QoS: reliable, blocking; subscribers should also query the latest one at
/// start-up.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskMsg {
    /// Identity; `episode_id` is the episode this task starts.
    pub header: crate::Header,
    /// The task.
    pub task: TaskSpec,
}

impl TaskMsg {
    pub(crate) fn encode_spec(task: &TaskSpec, w: &mut crate::codec::Writer) {
        w.u16(task.action.code() as u16);
        w.u8(task.shape.index() as u8);
        w.u8(task.colour.index() as u8);
    }

    pub(crate) fn decode_spec(
        r: &mut crate::codec::Reader<'_>,
    ) -> Result<TaskSpec, crate::DecodeError> {
        use crate::DecodeError::BadValue;
        let code = r.u16()?;
        let action = Action::from_code(code.into()).ok_or(BadValue {
            what: "task action",
            value: code.into(),
        })?;
        let s = r.u8()?;
        let shape = *Shape::ALL.get(s as usize).ok_or(BadValue {
            what: "task shape",
            value: s.into(),
        })?;
        let c = r.u8()?;
        let colour = *Colour::ALL.get(c as usize).ok_or(BadValue {
            what: "task colour",
            value: c.into(),
        })?;
        Ok(TaskSpec::new(action, shape, colour))
    }
}

impl crate::codec::Message for TaskMsg {
    const KIND: crate::codec::Kind = crate::codec::Kind::Task;

    fn header(&self) -> &crate::Header {
        &self.header
    }

    fn encode_body(&self, w: &mut crate::codec::Writer) {
        TaskMsg::encode_spec(&self.task, w);
    }

    fn decode_body(
        r: &mut crate::codec::Reader<'_>,
        header: crate::Header,
    ) -> Result<Self, crate::DecodeError> {
        Ok(TaskMsg {
            header,
            task: TaskMsg::decode_spec(r)?,
        })
    }
}
