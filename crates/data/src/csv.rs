//! The steps CSV: one row per recorded step, in the column layout of the
//! authors' command files (`seed-code.md` §5):
//!
//! ```text
//! timestamp,task,user,gripper,joint1,joint2,joint3,joint4,joint5,joint6
//! 15323594758,5001,1,1,0.75,0.8,0.625,0.75,0.675,0
//! ```
//!
//! Floats are written with Rust's `{}` formatting, the shortest text that
//! parses back to the same `f32`, so a write/read round trip is bit-exact.

use std::fmt::Write as _;
use std::io::{self, Write};
use std::path::Path;

use crate::error::{DataError, Result};
use crate::fsio;

/// The header line, exactly as in the authors' command files.
pub const STEPS_HEADER: &str =
    "timestamp,task,user,gripper,joint1,joint2,joint3,joint4,joint5,joint6";

/// Number of columns of a steps row.
pub const STEPS_COLUMNS: usize = 10;

/// One recorded step: the robot command at one camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Time stamp in units of 0.1 s; the frame of this step is
    /// `camera-1/<timestamp>.png`.
    pub timestamp: u64,
    /// The authors' action code (5001 pick-up, 5002 push).
    pub task: u32,
    /// Demonstrator id.
    pub user: u32,
    /// Gripper open flag: 1 open, 0 closed, fractional in between.
    pub gripper: f32,
    /// Servo pulse widths in µs / 2000: base, shoulder, elbow, wrist,
    /// wrist rotate, and a sixth column that is always 0.
    pub joints: [f32; 6],
}

impl Step {
    /// The 7 values the motor network regresses, in file order
    /// (`gripper, joint1..joint6`, the authors' columns `3:`).
    pub fn targets(&self) -> [f32; 7] {
        let j = self.joints;
        [self.gripper, j[0], j[1], j[2], j[3], j[4], j[5]]
    }

    /// Errors if a float is NaN or infinite (it could not be stored).
    pub fn check_finite(&self) -> Result<(), String> {
        if !self.gripper.is_finite() {
            return Err(format!("gripper is {}", self.gripper));
        }
        for (i, j) in self.joints.iter().enumerate() {
            if !j.is_finite() {
                return Err(format!("joint{} is {j}", i + 1));
            }
        }
        Ok(())
    }

    /// The row text, without a line ending.
    pub fn to_row(&self) -> String {
        let mut s = String::with_capacity(96);
        // Writing into a String cannot fail.
        let _ = write!(
            s,
            "{},{},{},{}",
            self.timestamp, self.task, self.user, self.gripper
        );
        for j in self.joints {
            let _ = write!(s, ",{j}");
        }
        s
    }

    /// Parses one row (no line ending). The error says which column is bad.
    ///
    /// Integer columns also accept integral float text such as `5001.0`
    /// (pandas writes integers that way once a column held a NaN).
    pub fn parse_row(line: &str) -> Result<Step, String> {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != STEPS_COLUMNS {
            return Err(format!(
                "expected {STEPS_COLUMNS} columns, found {}",
                fields.len()
            ));
        }
        let timestamp = parse_uint(fields[0], "timestamp", u64::MAX)?;
        let task = parse_uint(fields[1], "task", u64::from(u32::MAX))? as u32;
        let user = parse_uint(fields[2], "user", u64::from(u32::MAX))? as u32;
        let gripper = parse_float(fields[3], "gripper")?;
        let mut joints = [0.0f32; 6];
        for (i, j) in joints.iter_mut().enumerate() {
            *j = parse_float(fields[4 + i], JOINT_NAMES[i])?;
        }
        Ok(Step {
            timestamp,
            task,
            user,
            gripper,
            joints,
        })
    }
}

const JOINT_NAMES: [&str; 6] = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6"];

fn parse_uint(text: &str, column: &str, max: u64) -> Result<u64, String> {
    if let Ok(v) = text.parse::<u64>() {
        if v <= max {
            return Ok(v);
        }
        return Err(format!("{column} {text:?} is out of range"));
    }
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v <= max as f64 => Ok(v as u64),
        _ => Err(format!("{column} {text:?} is not a non-negative integer")),
    }
}

fn parse_float(text: &str, column: &str) -> Result<f32, String> {
    match text.parse::<f32>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(_) => Err(format!("{column} {text:?} is not finite")),
        Err(_) => Err(format!("{column} {text:?} is not a number")),
    }
}

/// Writes the header and the rows to `out`.
pub fn write_steps<W: Write>(mut out: W, steps: &[Step]) -> io::Result<()> {
    out.write_all(steps_to_string(steps).as_bytes())?;
    out.flush()
}

/// The whole CSV text: header, then one line per step, each ending in `\n`.
pub fn steps_to_string(steps: &[Step]) -> String {
    let mut s = String::with_capacity(STEPS_HEADER.len() + 1 + steps.len() * 96);
    s.push_str(STEPS_HEADER);
    s.push('\n');
    for step in steps {
        s.push_str(&step.to_row());
        s.push('\n');
    }
    s
}

/// Parses a steps CSV (header first). `path` is only used in error messages.
///
/// Blank lines are skipped; a wrong header, a wrong column count, a bad or
/// non-finite number is an error naming the 1-based line.
pub fn parse_steps(text: &str, path: &Path) -> Result<Vec<Step>> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    parse_steps_at(text.lines(), 1, path)
}

/// Parses `lines` whose first line is the header and has line number
/// `first_line` in the file.
pub(crate) fn parse_steps_at<'a>(
    lines: impl Iterator<Item = &'a str>,
    first_line: usize,
    path: &Path,
) -> Result<Vec<Step>> {
    let csv_err = |line: usize, message: String| DataError::Csv {
        path: path.to_owned(),
        line,
        message,
    };
    let mut lines = lines.enumerate().map(|(i, l)| (first_line + i, l.trim()));
    match lines.next() {
        Some((_, h)) if h == STEPS_HEADER => {}
        Some((n, h)) => {
            return Err(csv_err(
                n,
                format!("expected the header {STEPS_HEADER:?}, found {h:?}"),
            ));
        }
        None => {
            return Err(csv_err(
                first_line,
                format!("empty file, expected the header {STEPS_HEADER:?}"),
            ));
        }
    }
    let mut steps = Vec::new();
    for (n, line) in lines {
        if line.is_empty() {
            continue;
        }
        steps.push(Step::parse_row(line).map_err(|m| csv_err(n, m))?);
    }
    Ok(steps)
}

/// Reads and parses a steps CSV file.
pub fn read_steps(path: &Path) -> Result<Vec<Step>> {
    parse_steps(&fsio::read_string(path)?, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn awkward_steps() -> Vec<Step> {
        vec![
            Step {
                timestamp: 15_323_594_758,
                task: 5001,
                user: 3,
                gripper: 1.0,
                joints: [0.75, 0.8, 0.625, 0.75, 0.675, 0.0],
            },
            Step {
                timestamp: 15_323_594_759,
                task: 5002,
                user: 0,
                gripper: 0.333_333_34,
                joints: [
                    0.1 + 0.2,
                    f32::MIN_POSITIVE,
                    1.0e-30,
                    -0.0,
                    std::f32::consts::PI / 7.0,
                    f32::MAX,
                ],
            },
        ]
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let steps = awkward_steps();
        let text = steps_to_string(&steps);
        assert!(text.starts_with(STEPS_HEADER));
        let back = parse_steps(&text, Path::new("x.csv")).unwrap();
        assert_eq!(back.len(), steps.len());
        for (a, b) in steps.iter().zip(&back) {
            assert_eq!(a.timestamp, b.timestamp);
            assert_eq!(a.task, b.task);
            assert_eq!(a.user, b.user);
            assert_eq!(a.gripper.to_bits(), b.gripper.to_bits());
            for (x, y) in a.joints.iter().zip(&b.joints) {
                assert_eq!(x.to_bits(), y.to_bits(), "{x} vs {y}");
            }
        }
        let mut buf = Vec::new();
        write_steps(&mut buf, &steps).unwrap();
        assert_eq!(String::from_utf8(buf).unwrap(), text);
    }

    #[test]
    fn reads_authors_style_rows() {
        let text =
            format!("{STEPS_HEADER}\r\n15323594758, 5001.0 ,2,1.0,0.75,0.8,0.6,0.7,0.6,0\r\n\r\n");
        let s = parse_steps(&text, Path::new("a.txt")).unwrap();
        assert_eq!(s.len(), 1);
        assert_eq!(s[0].task, 5001);
        assert_eq!(s[0].joints[2], 0.6);
    }

    fn err_of(body: &str) -> (usize, String) {
        let text = format!("{STEPS_HEADER}\n1,5001,1,1,0,0,0,0,0,0\n{body}\n");
        match parse_steps(&text, Path::new("bad.csv")) {
            Err(DataError::Csv { line, message, .. }) => (line, message),
            other => panic!("expected a CSV error, got {other:?}"),
        }
    }

    #[test]
    fn rejects_malformed_rows_with_line_numbers() {
        let (line, msg) = err_of("2,5001,1,1,0,0,0,0,0");
        assert_eq!(line, 3);
        assert!(msg.contains("expected 10 columns, found 9"), "{msg}");
        let (line, msg) = err_of("2,5001,1,1,0,0,0,0,0,0,0");
        assert_eq!(line, 3);
        assert!(msg.contains("found 11"), "{msg}");
        let (_, msg) = err_of("2,5001,1,1,0,abc,0,0,0,0");
        assert!(
            msg.contains("joint2") && msg.contains("not a number"),
            "{msg}"
        );
        let (_, msg) = err_of("2,5001,1,NaN,0,0,0,0,0,0");
        assert!(
            msg.contains("gripper") && msg.contains("not finite"),
            "{msg}"
        );
        let (_, msg) = err_of("2,5001,1,1,inf,0,0,0,0,0");
        assert!(
            msg.contains("joint1") && msg.contains("not finite"),
            "{msg}"
        );
        let (_, msg) = err_of("-2,5001,1,1,0,0,0,0,0,0");
        assert!(msg.contains("timestamp"), "{msg}");
        let (_, msg) = err_of("2,5001.5,1,1,0,0,0,0,0,0");
        assert!(msg.contains("task"), "{msg}");
        let (_, msg) = err_of("2,5001,99999999999,1,0,0,0,0,0,0");
        assert!(msg.contains("user"), "{msg}");
    }

    #[test]
    fn rejects_a_wrong_header() {
        let err = parse_steps("timestamp,task\n1,2\n", Path::new("h.csv")).unwrap_err();
        assert!(matches!(err, DataError::Csv { line: 1, .. }), "{err}");
        assert!(err.to_string().starts_with("h.csv:1:"), "{err}");
        let err = parse_steps("", Path::new("e.csv")).unwrap_err();
        assert!(matches!(err, DataError::Csv { line: 1, .. }), "{err}");
    }

    #[test]
    fn check_finite_names_the_column() {
        let mut s = awkward_steps()[0];
        assert!(s.check_finite().is_ok());
        s.joints[4] = f32::NAN;
        assert!(s.check_finite().unwrap_err().contains("joint5"));
    }
}
