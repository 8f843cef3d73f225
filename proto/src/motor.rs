//! Motor commands. Published by `motor`.

use crate::codec::{DecodeError, Kind, Message, Reader, Writer};
use crate::header::Header;

/// Length of the authors' command row.
pub const ROW_LEN: usize = 7;

/// One arm command in the authors' dataset encoding.
///
/// `row = [open, j1, j2, j3, j4, j5, 0]`: the gripper flag (1 open, 0 closed)
/// and the pulses of channels 0..4 (base, shoulder, elbow, wrist, wrist
/// rotate) divided by 2000. `header.frame_id` and `header.capture_ns` are
/// those of the camera frame the command answers.
///
/// QoS: reliable, blocking. The arm bridge holds the arm if none arrives
/// within its watchdog time, and clamps what does arrive.
#[derive(Debug, Clone, PartialEq)]
pub struct MotorCommand {
    /// Identity; the answered frame's id and capture time.
    pub header: Header,
    /// The command row; every value finite.
    pub row: [f32; ROW_LEN],
}

impl Message for MotorCommand {
    const KIND: Kind = Kind::MotorCommand;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        for v in self.row {
            w.f32(v);
        }
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let mut row = [0.0; ROW_LEN];
        for v in &mut row {
            *v = r.f32("motor command row")?;
        }
        Ok(MotorCommand { header, row })
    }
}
