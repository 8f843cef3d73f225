//! Attention maps. Published by `attention`.

use crate::codec::{DecodeError, Kind, Message, Reader, Writer};
use crate::header::Header;
use crate::tensor::{DType, Tensor};
use crate::vision::read_image_tensor;

/// The task-conditioned attention of one frame.
///
/// QoS: reliable, blocking; one per frame the attention service processed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Attention {
    /// Identity; `frame_id` and `capture_ns` are the source frame's.
    pub header: Header,
    /// The attention map, `F32 [a, a]` (the authors' a = 16), finite.
    pub map: Tensor,
    /// The frame multiplied by the upsampled map, an image tensor
    /// (`F32 [3, H, W]` in \[-1, 1\] as the encoder reads it).
    pub masked: Tensor,
}

impl Message for Attention {
    const KIND: Kind = Kind::Attention;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        w.tensor(&self.map);
        w.tensor(&self.masked);
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let map = r.tensor()?;
        if map.dtype != DType::F32 || map.shape.len() != 2 || map.shape[0] != map.shape[1] {
            return Err(DecodeError::BadShape("attention map must be F32 [a, a]"));
        }
        let masked = read_image_tensor(r)?;
        Ok(Attention {
            header,
            map,
            masked,
        })
    }
}
