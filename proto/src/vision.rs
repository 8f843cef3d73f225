//! Latents and reconstructions. Published by `vision` (encoder and generator).

use crate::codec::{DecodeError, Kind, MAX_IMAGE_SIDE, Message, Reader, Writer};
use crate::header::Header;
use crate::tensor::Tensor;

/// The VAE encoding of one masked frame.
///
/// QoS: reliable, blocking; the motor service consumes every one.
#[derive(Debug, Clone, PartialEq)]
pub struct Latent {
    /// Identity; `frame_id` and `capture_ns` are the source frame's.
    pub header: Header,
    /// The sampled latent (the authors feed the sample, not the mean, to the motor network).
    pub z: Vec<f32>,
    /// The posterior mean.
    pub mean: Vec<f32>,
    /// The posterior log standard deviation.
    pub logstd: Vec<f32>,
    /// The generator's mean squared error on the frame it encoded (the
    /// masked frame with explicit attention), from the posterior mean; the
    /// motor service turns it into part of its [`crate::Confidence`].
    /// Finite, ≥ 0.
    pub input_error: f32,
}

impl Message for Latent {
    const KIND: Kind = Kind::Latent;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        w.f32s(&self.z);
        w.f32s(&self.mean);
        w.f32s(&self.logstd);
        w.f32(self.input_error);
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let z = r.f32s("latent z")?;
        let mean = r.f32s("latent mean")?;
        let logstd = r.f32s("latent logstd")?;
        if z.is_empty() || mean.len() != z.len() || logstd.len() != z.len() {
            return Err(DecodeError::BadShape(
                "z, mean and logstd must have one non-zero length",
            ));
        }
        let input_error = r.f32("latent input error")?;
        if input_error < 0.0 {
            return Err(DecodeError::BadShape("input error must not be negative"));
        }
        Ok(Latent {
            header,
            z,
            mean,
            logstd,
            input_error,
        })
    }
}

/// The generator's reconstruction of a frame from its latent (for display).
///
/// QoS: latest-only; nothing downstream depends on it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reconstruction {
    /// Identity; `frame_id` and `capture_ns` are the source frame's.
    pub header: Header,
    /// An image tensor, `F32 [C, H, W]` in \[-1, 1\] or `U8 [H, W, C]`.
    pub image: Tensor,
}

impl Message for Reconstruction {
    const KIND: Kind = Kind::Reconstruction;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        w.tensor(&self.image);
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let image = read_image_tensor(r)?;
        Ok(Reconstruction { header, image })
    }
}

/// Reads a rank-3 tensor with every side at most [`MAX_IMAGE_SIDE`].
pub(crate) fn read_image_tensor(r: &mut Reader<'_>) -> Result<Tensor, DecodeError> {
    let t = r.tensor()?;
    if t.shape.len() != 3 {
        return Err(DecodeError::BadShape("an image tensor has rank 3"));
    }
    if let Some(&side) = t.shape.iter().find(|&&d| d > MAX_IMAGE_SIDE) {
        return Err(DecodeError::TooLarge {
            what: "image side",
            got: side.into(),
            max: MAX_IMAGE_SIDE.into(),
        });
    }
    Ok(t)
}
