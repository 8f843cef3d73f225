//! Camera frames. Published by `camera` (or `sim`), and re-published
//! augmented by `augmentor`.

use crate::codec::{DecodeError, Kind, MAX_IMAGE_SIDE, Message, Reader, Writer};
use crate::header::Header;

/// One RGB8 image, row-major, 3 bytes per pixel, top row first.
///
/// QoS: latest-only; consumers must tolerate gaps (check `header.seq`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Identity and capture time.
    pub header: Header,
    /// Width in pixels, 1 ..= [`MAX_IMAGE_SIDE`].
    pub width: u32,
    /// Height in pixels, 1 ..= [`MAX_IMAGE_SIDE`].
    pub height: u32,
    /// `width * height * 3` bytes.
    pub rgb: Vec<u8>,
}

impl Message for Frame {
    const KIND: Kind = Kind::Frame;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        w.u32(self.width);
        w.u32(self.height);
        w.u32(self.rgb.len() as u32);
        w.bytes(&self.rgb);
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let width = r.u32()?;
        let height = r.u32()?;
        for side in [width, height] {
            if side == 0 {
                return Err(DecodeError::BadShape("an image side is zero"));
            }
            if side > MAX_IMAGE_SIDE {
                return Err(DecodeError::TooLarge {
                    what: "image side",
                    got: side.into(),
                    max: MAX_IMAGE_SIDE.into(),
                });
            }
        }
        let len = r.u32()? as usize;
        if len != width as usize * height as usize * 3 {
            return Err(DecodeError::BadShape(
                "RGB length is not width x height x 3",
            ));
        }
        let rgb = r.take_vec(len)?;
        Ok(Frame {
            header,
            width,
            height,
            rgb,
        })
    }
}
