//! Tensors on the wire: a dtype, a shape and raw little-endian bytes.
//!
//! No candle types cross the wire; the model crate converts a [`TensorView`]
//! into its own tensors. Decoding a view borrows the data from the received
//! bytes. Floats are not reinterpreted in place (that would need `unsafe` or
//! aligned buffers), so [`TensorView::f32_iter`] reads them one by one.

use crate::codec::{DecodeError, MAX_RANK, MAX_TENSOR_ELEMENTS, Reader, Writer};

/// Element type of a tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum DType {
    /// Unsigned bytes (images).
    U8 = 1,
    /// Unsigned 16-bit integers.
    U16 = 2,
    /// Signed 32-bit integers.
    I32 = 3,
    /// 32-bit floats; every element must be finite.
    F32 = 4,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::U16 => 2,
            DType::I32 | DType::F32 => 4,
        }
    }

    /// The dtype of a tag byte.
    pub fn from_tag(tag: u8) -> Option<DType> {
        [DType::U8, DType::U16, DType::I32, DType::F32]
            .into_iter()
            .find(|d| *d as u8 == tag)
    }
}

/// An owned tensor.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Tensor {
    /// Element type.
    pub dtype: DType,
    /// Dimensions, outermost first (row-major); none is zero.
    pub shape: Vec<u32>,
    /// Elements in row-major order, little-endian.
    pub data: Vec<u8>,
}

/// A tensor whose data borrows from a received message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorView<'a> {
    /// Element type.
    pub dtype: DType,
    /// Dimensions, outermost first.
    pub shape: Vec<u32>,
    /// Elements in row-major order, little-endian.
    pub data: &'a [u8],
}

fn numel(shape: &[u32]) -> usize {
    shape.iter().map(|&d| d as usize).product()
}

impl Tensor {
    /// A float tensor. Panics if `values` does not have `shape`'s element
    /// count: that is a bug at the call site, not bad input.
    pub fn from_f32(shape: &[u32], values: &[f32]) -> Tensor {
        assert_eq!(numel(shape), values.len(), "shape and data disagree");
        let mut data = Vec::with_capacity(values.len() * 4);
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        Tensor {
            dtype: DType::F32,
            shape: shape.to_vec(),
            data,
        }
    }

    /// A byte tensor. Panics if `data` does not have `shape`'s element count.
    pub fn from_u8(shape: &[u32], data: Vec<u8>) -> Tensor {
        assert_eq!(numel(shape), data.len(), "shape and data disagree");
        Tensor {
            dtype: DType::U8,
            shape: shape.to_vec(),
            data,
        }
    }

    /// Borrows this tensor as a view.
    pub fn view(&self) -> TensorView<'_> {
        TensorView {
            dtype: self.dtype,
            shape: self.shape.clone(),
            data: &self.data,
        }
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }

    /// The elements as floats, if the dtype is [`DType::F32`].
    pub fn to_f32_vec(&self) -> Option<Vec<f32>> {
        self.view().f32_iter().map(Iterator::collect)
    }

    /// Encodes this tensor alone (no envelope), for files and tests.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = Writer::default();
        w.tensor(self);
        w.into_inner()
    }
}

impl<'a> TensorView<'a> {
    /// Decodes a tensor encoded alone by [`Tensor::to_bytes`], borrowing its
    /// data; the bytes must hold exactly one tensor.
    pub fn parse(bytes: &'a [u8]) -> Result<TensorView<'a>, DecodeError> {
        let mut r = Reader::new(bytes);
        let t = r.tensor_view()?;
        r.finish()?;
        Ok(t)
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }

    /// The elements as floats, if the dtype is [`DType::F32`].
    pub fn f32_iter(&self) -> Option<impl Iterator<Item = f32> + 'a> {
        let data: &'a [u8] = self.data;
        (self.dtype == DType::F32).then(|| {
            data.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        })
    }

    /// The raw bytes, if the dtype is [`DType::U8`].
    pub fn as_u8(&self) -> Option<&'a [u8]> {
        (self.dtype == DType::U8).then_some(self.data)
    }

    /// Copies the view into an owned tensor.
    pub fn to_owned(&self) -> Tensor {
        Tensor {
            dtype: self.dtype,
            shape: self.shape.clone(),
            data: self.data.to_vec(),
        }
    }
}

/// Checks a tensor against the limits of the codec (used by constructors
/// that take untrusted shapes, e.g. from a file).
pub fn check_shape(shape: &[u32]) -> Result<(), DecodeError> {
    if shape.len() > MAX_RANK {
        return Err(DecodeError::TooLarge {
            what: "tensor rank",
            got: shape.len() as u64,
            max: MAX_RANK as u64,
        });
    }
    let mut n: u64 = 1;
    for &d in shape {
        if d == 0 {
            return Err(DecodeError::BadShape("a tensor dimension is zero"));
        }
        n = n.saturating_mul(u64::from(d));
    }
    if n > MAX_TENSOR_ELEMENTS {
        return Err(DecodeError::TooLarge {
            what: "tensor elements",
            got: n,
            max: MAX_TENSOR_ELEMENTS,
        });
    }
    Ok(())
}
