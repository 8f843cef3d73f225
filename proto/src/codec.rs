//! The one binary codec of the wire.
//!
//! Every message is laid out as
//!
//! ```text
//! magic "ASOR" (4) | version u16 | kind u8 | header | body
//! header = seq u64 | capture_ns u64 | frame_id u64 | episode_id u64 | model u64 | source str
//! str    = len u16 | UTF-8 bytes            (len <= MAX_NAME)
//! text   = len u32 | UTF-8 bytes            (len <= MAX_TEXT)
//! tensor = dtype u8 | rank u8 | dims u32 x rank | byte_len u32 | raw little-endian bytes
//! ```
//!
//! All integers and floats are little-endian.
//! [`encode`] and [`decode`] are the only entry points the services use; the
//! runtime calls them, no service formats bytes itself.
//!
//! Decoding is strict: a wrong magic or version, a kind other than the one
//! asked for, a field cut short, bytes left over, an impossible shape, a size
//! over the limits below, a NaN or infinity, or invalid UTF-8 is a
//! [`DecodeError`], never a panic and never a silently fixed value.

use crate::header::Header;
use crate::tensor::{DType, TensorView};
use crate::{PROTOCOL_VERSION, Tensor};

/// The first four bytes of every message.
pub const MAGIC: [u8; 4] = *b"ASOR";
/// Largest encoded message accepted, in bytes (64 MiB).
pub const MAX_MESSAGE: usize = 64 << 20;
/// Largest number of elements in one tensor (16 Mi).
pub const MAX_TENSOR_ELEMENTS: u64 = 16 << 20;
/// Largest tensor rank.
pub const MAX_RANK: usize = 6;
/// Largest image side in pixels, for frames and image tensors.
pub const MAX_IMAGE_SIDE: u32 = 4096;
/// Longest name (source, service, counter) in bytes.
pub const MAX_NAME: usize = 128;
/// Longest text (an operator's flag value, a report) in bytes.
pub const MAX_TEXT: usize = 16 << 10;
/// Longest float vector (latents) in elements.
pub const MAX_VECTOR: usize = 1 << 16;
/// Length of the fixed envelope before the header fields.
pub const ENVELOPE_LEN: usize = 4 + 2 + 1;

/// Why bytes did not decode into a message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The first bytes are not [`MAGIC`].
    #[error("bad magic: not an ASOR message")]
    BadMagic,
    /// The message was written by another protocol version.
    #[error("wrong protocol version {got}, want {want}")]
    WrongVersion {
        /// Version in the message.
        got: u16,
        /// Version of this build.
        want: u16,
    },
    /// The kind tag names no message type.
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    /// The kind tag names another message type than the one asked for.
    #[error("message is a {got:?}, expected a {want:?}")]
    WrongKind {
        /// Kind in the message.
        got: Kind,
        /// Kind asked for.
        want: Kind,
    },
    /// A field runs past the end of the bytes.
    #[error("truncated: {need} more bytes needed at offset {at}")]
    Truncated {
        /// Offset of the field that did not fit.
        at: usize,
        /// Bytes the field needs beyond the end.
        need: usize,
    },
    /// Bytes remain after the message.
    #[error("{0} trailing bytes after the message")]
    Trailing(usize),
    /// A shape that cannot hold the data or that the message type forbids.
    #[error("bad shape: {0}")]
    BadShape(&'static str),
    /// A size over a limit of this module.
    #[error("{what} too large: {got} > {max}")]
    TooLarge {
        /// What was too large.
        what: &'static str,
        /// Its size.
        got: u64,
        /// The limit.
        max: u64,
    },
    /// A float field holds NaN or an infinity.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// A string is not UTF-8.
    #[error("invalid UTF-8 in a string field")]
    BadUtf8,
    /// An enum or flag field holds a value with no meaning.
    #[error("invalid {what} value {value}")]
    BadValue {
        /// The field.
        what: &'static str,
        /// The value found.
        value: u32,
    },
}

/// The kind tag: which message type follows the envelope.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Kind {
    /// [`crate::Frame`].
    Frame = 1,
    /// [`crate::TaskMsg`].
    Task = 2,
    /// [`crate::Attention`].
    Attention = 3,
    /// [`crate::Latent`].
    Latent = 4,
    /// [`crate::Reconstruction`].
    Reconstruction = 5,
    /// [`crate::MotorCommand`].
    MotorCommand = 6,
    /// [`crate::ArmState`].
    ArmState = 7,
    /// [`crate::Health`].
    Health = 8,
    /// [`crate::Episode`].
    Episode = 9,
    /// [`crate::Handover`].
    Handover = 10,
    /// [`crate::ReplaceRequest`].
    Replace = 11,
    /// [`crate::ReplaceReport`].
    ReplaceReport = 12,
}

impl Kind {
    /// Every kind, in tag order.
    pub const ALL: [Kind; 12] = [
        Kind::Frame,
        Kind::Task,
        Kind::Attention,
        Kind::Latent,
        Kind::Reconstruction,
        Kind::MotorCommand,
        Kind::ArmState,
        Kind::Health,
        Kind::Episode,
        Kind::Handover,
        Kind::Replace,
        Kind::ReplaceReport,
    ];

    /// The kind of a tag byte.
    pub fn from_tag(tag: u8) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| *k as u8 == tag)
    }
}

/// A message type of the wire: a [`Header`] and a body with one [`Kind`].
pub trait Message: Sized {
    /// The kind tag of this type.
    const KIND: Kind;
    /// The header.
    fn header(&self) -> &Header;
    /// Writes the body (everything after the header).
    fn encode_body(&self, w: &mut Writer);
    /// Reads the body; the header has been read already.
    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError>;
}

/// Encodes a message. Encoding does not validate: a message holding a NaN
/// encodes, and its receiver rejects it.
pub fn encode<M: Message>(m: &M) -> Vec<u8> {
    let mut w = Writer::with_capacity(64);
    let h = m.header();
    w.bytes(&MAGIC);
    w.u16(h.version);
    w.u8(M::KIND as u8);
    h.encode(&mut w);
    m.encode_body(&mut w);
    w.into_inner()
}

/// Decodes a message of type `M`, strictly (see the module docs).
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, DecodeError> {
    decode_from(&mut Reader::new(bytes))
}

/// Decodes a message of type `M` that arrived in several pieces (a
/// transport's reassembled fragments), in order, without first joining them
/// into one buffer: large fields ([`Frame`](crate::Frame) pixels, owned
/// tensors) are copied once, straight from the pieces into the message.
/// The result is the one [`decode`] gives for the joined bytes, errors
/// included: a field that can only be borrowed ([`Reader::take`],
/// [`Reader::tensor_view`]) and spans two pieces makes it join them and
/// decode again.
pub fn decode_segments<M: Message>(segments: &[&[u8]]) -> Result<M, DecodeError> {
    decode_segments_joined(segments).0
}

/// [`decode_segments`], and whether it had to join the pieces.
pub(crate) fn decode_segments_joined<M: Message>(
    segments: &[&[u8]],
) -> (Result<M, DecodeError>, bool) {
    match segments {
        [] => (decode(&[]), false),
        [one] => (decode(one), false),
        _ => {
            let mut r = Reader::segmented(segments);
            let m = decode_from(&mut r);
            if r.straddled {
                return (decode(&segments.concat()), true);
            }
            (m, false)
        }
    }
}

fn decode_from<M: Message>(r: &mut Reader<'_>) -> Result<M, DecodeError> {
    let (kind, header) = open(r)?;
    if kind != M::KIND {
        return Err(DecodeError::WrongKind {
            got: kind,
            want: M::KIND,
        });
    }
    let m = M::decode_body(r, header)?;
    r.finish()?;
    Ok(m)
}

/// Reads only the envelope and header: enough to route, order or drop a
/// message without decoding its body.
pub fn peek(bytes: &[u8]) -> Result<(Kind, Header), DecodeError> {
    open(&mut Reader::new(bytes))
}

fn open(r: &mut Reader<'_>) -> Result<(Kind, Header), DecodeError> {
    if r.remaining() > MAX_MESSAGE {
        return Err(DecodeError::TooLarge {
            what: "message",
            got: r.remaining() as u64,
            max: MAX_MESSAGE as u64,
        });
    }
    // A prefix of the magic is still "not ours": check what is there first.
    let n = r.remaining().min(4);
    let mut magic = [0; 4];
    r.clone().copy_to(&mut magic[..n]);
    if magic[..n] != MAGIC[..n] {
        return Err(DecodeError::BadMagic);
    }
    r.array::<4>()?;
    let version = r.u16()?;
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::WrongVersion {
            got: version,
            want: PROTOCOL_VERSION,
        });
    }
    let tag = r.u8()?;
    let kind = Kind::from_tag(tag).ok_or(DecodeError::UnknownKind(tag))?;
    let header = Header::decode(r, version)?;
    Ok((kind, header))
}

/// Appends little-endian fields to a buffer.
#[derive(Debug, Default)]
pub struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    /// An empty writer with room for `n` bytes.
    pub fn with_capacity(n: usize) -> Writer {
        Writer {
            buf: Vec::with_capacity(n),
        }
    }

    /// The bytes written.
    pub fn into_inner(self) -> Vec<u8> {
        self.buf
    }

    /// Raw bytes, no length.
    pub fn bytes(&mut self, b: &[u8]) {
        self.buf.extend_from_slice(b);
    }

    /// One byte.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    /// A `u16`.
    pub fn u16(&mut self, v: u16) {
        self.bytes(&v.to_le_bytes());
    }

    /// A `u32`.
    pub fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }

    /// A `u64`.
    pub fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }

    /// An `f32`.
    pub fn f32(&mut self, v: f32) {
        self.bytes(&v.to_le_bytes());
    }

    /// A flag as one byte (0 or 1).
    pub fn bool(&mut self, v: bool) {
        self.u8(u8::from(v));
    }

    /// A string with a `u16` length. Longer strings are cut at a character
    /// boundary to [`MAX_NAME`] bytes, which the decoder accepts.
    pub fn str(&mut self, s: &str) {
        let mut end = s.len().min(MAX_NAME);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.u16(end as u16);
        self.bytes(&s.as_bytes()[..end]);
    }

    /// A text with a `u32` length. Longer texts are cut at a character
    /// boundary to [`MAX_TEXT`] bytes, which the decoder accepts.
    pub fn text(&mut self, s: &str) {
        let mut end = s.len().min(MAX_TEXT);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.u32(end as u32);
        self.bytes(&s.as_bytes()[..end]);
    }

    /// A float vector with a `u32` length.
    pub fn f32s(&mut self, v: &[f32]) {
        self.u32(v.len() as u32);
        for &x in v {
            self.f32(x);
        }
    }

    /// A tensor (see the module docs for the layout).
    pub fn tensor(&mut self, t: &Tensor) {
        self.u8(t.dtype as u8);
        self.u8(t.shape.len() as u8);
        for &d in &t.shape {
            self.u32(d);
        }
        self.u32(t.data.len() as u32);
        self.bytes(&t.data);
    }
}

/// Reads little-endian fields from a byte slice, or from a message's pieces
/// in order ([`decode_segments`]), checking every length.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    /// The unread part of the current piece.
    cur: &'a [u8],
    /// The pieces after it.
    rest: &'a [&'a [u8]],
    /// Bytes read so far.
    pos: usize,
    /// Bytes not read yet, in every piece.
    left: usize,
    /// A borrowed field spanned two pieces: the caller joins them and
    /// decodes again, so the error that ended this decode never escapes.
    straddled: bool,
}

impl<'a> Reader<'a> {
    /// A reader at the start of `buf`.
    pub fn new(buf: &'a [u8]) -> Reader<'a> {
        Reader {
            cur: buf,
            rest: &[],
            pos: 0,
            left: buf.len(),
            straddled: false,
        }
    }

    fn segmented(segments: &'a [&'a [u8]]) -> Reader<'a> {
        let (cur, rest): (&[u8], &[&[u8]]) = match segments.split_first() {
            Some((c, r)) => (c, r),
            None => (&[], &[]),
        };
        Reader {
            cur,
            rest,
            pos: 0,
            left: segments.iter().map(|s| s.len()).sum(),
            straddled: false,
        }
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.left
    }

    /// Errors with [`DecodeError::Trailing`] unless every byte was read.
    pub fn finish(&self) -> Result<(), DecodeError> {
        match self.remaining() {
            0 => Ok(()),
            n => Err(DecodeError::Trailing(n)),
        }
    }

    fn check(&self, n: usize) -> Result<(), DecodeError> {
        if n > self.left {
            return Err(DecodeError::Truncated {
                at: self.pos,
                need: n - self.left,
            });
        }
        Ok(())
    }

    /// Moves past empty pieces, so `cur` is empty only at the end.
    fn settle(&mut self) {
        while self.cur.is_empty() {
            match self.rest.split_first() {
                Some((c, r)) => (self.cur, self.rest) = (c, r),
                None => break,
            }
        }
    }

    fn advance(&mut self, k: usize) {
        self.cur = &self.cur[k..];
        self.pos += k;
        self.left -= k;
    }

    /// Fills `out` from the next bytes, across pieces; `out` must not be
    /// longer than what is left.
    fn copy_to(&mut self, out: &mut [u8]) {
        let mut done = 0;
        while done < out.len() {
            self.settle();
            let k = (out.len() - done).min(self.cur.len());
            out[done..done + k].copy_from_slice(&self.cur[..k]);
            self.advance(k);
            done += k;
        }
    }

    /// The next `n` bytes, borrowed.
    pub fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        self.check(n)?;
        self.settle();
        if n > self.cur.len() {
            // Only with pieces: `decode_segments` joins them and retries.
            self.straddled = true;
            return Err(DecodeError::Truncated {
                at: self.pos,
                need: 0,
            });
        }
        let s = &self.cur[..n];
        self.advance(n);
        Ok(s)
    }

    /// The next `n` bytes, copied once into a new vector (across pieces).
    pub fn take_vec(&mut self, n: usize) -> Result<Vec<u8>, DecodeError> {
        self.check(n)?;
        let mut v = Vec::with_capacity(n);
        while v.len() < n {
            self.settle();
            let k = (n - v.len()).min(self.cur.len());
            v.extend_from_slice(&self.cur[..k]);
            self.advance(k);
        }
        Ok(v)
    }

    /// The next `n` bytes: borrowed when they lie in one piece, else copied.
    fn take_cow(&mut self, n: usize) -> Result<std::borrow::Cow<'a, [u8]>, DecodeError> {
        self.check(n)?;
        self.settle();
        if n <= self.cur.len() {
            return self.take(n).map(std::borrow::Cow::Borrowed);
        }
        self.take_vec(n).map(std::borrow::Cow::Owned)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        self.check(N)?;
        let mut a = [0; N];
        self.copy_to(&mut a);
        Ok(a)
    }

    /// One byte.
    pub fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.array::<1>()?[0])
    }

    /// A `u16`.
    pub fn u16(&mut self) -> Result<u16, DecodeError> {
        Ok(u16::from_le_bytes(self.array()?))
    }

    /// A `u32`.
    pub fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    /// A `u64`.
    pub fn u64(&mut self) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    /// A finite `f32`; `what` names the field in the error.
    pub fn f32(&mut self, what: &'static str) -> Result<f32, DecodeError> {
        let v = f32::from_le_bytes(self.array()?);
        if v.is_finite() {
            Ok(v)
        } else {
            Err(DecodeError::NonFinite(what))
        }
    }

    /// A flag byte, 0 or 1.
    pub fn bool(&mut self, what: &'static str) -> Result<bool, DecodeError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(DecodeError::BadValue {
                what,
                value: v.into(),
            }),
        }
    }

    /// A string of at most [`MAX_NAME`] bytes, borrowed.
    pub fn str(&mut self) -> Result<&'a str, DecodeError> {
        let n = self.u16()? as usize;
        if n > MAX_NAME {
            return Err(DecodeError::TooLarge {
                what: "string",
                got: n as u64,
                max: MAX_NAME as u64,
            });
        }
        std::str::from_utf8(self.take(n)?).map_err(|_| DecodeError::BadUtf8)
    }

    /// A text of at most [`MAX_TEXT`] bytes, borrowed.
    pub fn text(&mut self) -> Result<&'a str, DecodeError> {
        let n = self.u32()? as usize;
        if n > MAX_TEXT {
            return Err(DecodeError::TooLarge {
                what: "text",
                got: n as u64,
                max: MAX_TEXT as u64,
            });
        }
        std::str::from_utf8(self.take(n)?).map_err(|_| DecodeError::BadUtf8)
    }

    /// A vector of finite floats of at most [`MAX_VECTOR`] elements.
    pub fn f32s(&mut self, what: &'static str) -> Result<Vec<f32>, DecodeError> {
        let n = self.u32()? as usize;
        if n > MAX_VECTOR {
            return Err(DecodeError::TooLarge {
                what,
                got: n as u64,
                max: MAX_VECTOR as u64,
            });
        }
        let raw = self.take_cow(n * 4)?;
        let v: Vec<f32> = raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if v.iter().all(|x| x.is_finite()) {
            Ok(v)
        } else {
            Err(DecodeError::NonFinite(what))
        }
    }

    /// A tensor's dtype, shape and byte length, checked against the limits.
    fn tensor_head(&mut self) -> Result<(DType, Vec<u32>, usize), DecodeError> {
        let tag = self.u8()?;
        let dtype = DType::from_tag(tag).ok_or(DecodeError::BadValue {
            what: "dtype",
            value: tag.into(),
        })?;
        let rank = self.u8()? as usize;
        if rank > MAX_RANK {
            return Err(DecodeError::TooLarge {
                what: "tensor rank",
                got: rank as u64,
                max: MAX_RANK as u64,
            });
        }
        let mut shape = Vec::with_capacity(rank);
        let mut numel: u64 = 1;
        for _ in 0..rank {
            let d = self.u32()?;
            if d == 0 {
                return Err(DecodeError::BadShape("a tensor dimension is zero"));
            }
            // Cannot overflow: each factor is < 2^32 and the product is
            // checked against a limit < 2^32 after every step.
            numel *= u64::from(d);
            if numel > MAX_TENSOR_ELEMENTS {
                return Err(DecodeError::TooLarge {
                    what: "tensor elements",
                    got: numel,
                    max: MAX_TENSOR_ELEMENTS,
                });
            }
            shape.push(d);
        }
        let len = u64::from(self.u32()?);
        if len != numel * dtype.size() as u64 {
            return Err(DecodeError::BadShape(
                "tensor byte length does not match its shape",
            ));
        }
        Ok((dtype, shape, len as usize))
    }

    /// A tensor whose data borrows from the input: no copy.
    pub fn tensor_view(&mut self) -> Result<TensorView<'a>, DecodeError> {
        let (dtype, shape, len) = self.tensor_head()?;
        let data = self.take(len)?;
        check_finite(dtype, data)?;
        Ok(TensorView { dtype, shape, data })
    }

    /// An owned tensor, its data copied once from the input (across pieces).
    pub fn tensor(&mut self) -> Result<Tensor, DecodeError> {
        let (dtype, shape, len) = self.tensor_head()?;
        let data = self.take_vec(len)?;
        check_finite(dtype, &data)?;
        Ok(Tensor { dtype, shape, data })
    }
}

fn check_finite(dtype: DType, data: &[u8]) -> Result<(), DecodeError> {
    if dtype == DType::F32
        && !data
            .chunks_exact(4)
            .all(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite())
    {
        return Err(DecodeError::NonFinite("tensor"));
    }
    Ok(())
}
