//! The camera's pure core: preprocessing and headers. No zenoh, no clock.

use crate::SERVICE;
use asor_augment::Preprocess;
use asor_proto::{Frame, Header};
use image::RgbImage;

/// Preprocesses frames to the model's input side and stamps their headers.
#[derive(Debug, Clone)]
pub struct Core {
    pre: Preprocess,
    seq: u64,
    next_frame_id: u64,
    episode: u64,
}

impl Core {
    /// A camera whose frames come out `size`×`size`.
    pub fn new(size: u32) -> Core {
        Core {
            pre: Preprocess { size: size.max(1) },
            seq: 0,
            next_frame_id: 1,
            episode: 0,
        }
    }

    /// The output side.
    pub fn size(&self) -> u32 {
        self.pre.size
    }

    /// A new episode: its id stamps the frames of a real (or replayed) camera.
    pub fn start(&mut self, episode: u64) {
        self.episode = episode;
    }

    /// The episode id frames of this camera get (0 before any task).
    pub fn episode_id(&self) -> u64 {
        self.episode
    }

    /// The model's view of `img`: resized as [`Preprocess`] resizes, still
    /// RGB8, so every later stage gets an exact copy.
    pub fn preprocess(&self, img: &RgbImage) -> RgbImage {
        self.pre.resized(img).into_owned()
    }

    fn frame(&mut self, header: Header, img: RgbImage) -> Frame {
        self.seq += 1;
        let (width, height) = img.dimensions();
        Frame {
            header,
            width,
            height,
            rgb: img.into_raw(),
        }
    }

    /// A frame from the simulator: preprocessed, with its frame id,
    /// episode id and capture time kept. `None` if its bytes do not make an
    /// image (the codec checks this already).
    pub fn from_sim(&mut self, raw: &Frame) -> Option<Frame> {
        let img = RgbImage::from_raw(raw.width, raw.height, raw.rgb.clone())?;
        let out = self.preprocess(&img);
        let header = Header::derived(&raw.header, SERVICE.name, self.seq);
        Some(self.frame(header, out))
    }

    /// A frame of a real or replayed camera captured at `capture_ns`: a new
    /// frame id, the latest task's episode id. The ids follow the capture
    /// time in ms where it is ahead of the count, so a camera started in
    /// place of another (`asor replace`) goes on above the old one's ids
    /// and the stages do not take its frames for repeats.
    pub fn from_capture(&mut self, img: &RgbImage, capture_ns: u64) -> Frame {
        let out = self.preprocess(img);
        let frame_id = self.next_frame_id.max(capture_ns / 1_000_000);
        let header = Header {
            seq: self.seq,
            capture_ns,
            frame_id,
            episode_id: self.episode_id(),
            ..Header::new(SERVICE.name)
        };
        self.next_frame_id = frame_id + 1;
        self.frame(header, out)
    }
}

/// YUYV (YUV 4:2:2, two pixels in four bytes) to RGB8, BT.601 limited range.
/// `None` if `data` is shorter than `width * height * 2` or the width is odd.
pub fn yuyv_to_rgb(data: &[u8], width: u32, height: u32) -> Option<RgbImage> {
    let (w, h) = (width as usize, height as usize);
    if !w.is_multiple_of(2) || data.len() < w * h * 2 {
        return None;
    }
    let mut rgb = Vec::with_capacity(w * h * 3);
    let px = |y: f32, u: f32, v: f32| {
        let c = 1.164 * (y - 16.0);
        let (d, e) = (u - 128.0, v - 128.0);
        [
            (c + 1.596 * e).round().clamp(0.0, 255.0) as u8,
            (c - 0.392 * d - 0.813 * e).round().clamp(0.0, 255.0) as u8,
            (c + 2.017 * d).round().clamp(0.0, 255.0) as u8,
        ]
    };
    for q in data[..w * h * 2].chunks_exact(4) {
        let [y0, u, y1, v] = [q[0], q[1], q[2], q[3]].map(f32::from);
        rgb.extend_from_slice(&px(y0, u, v));
        rgb.extend_from_slice(&px(y1, u, v));
    }
    RgbImage::from_raw(width, height, rgb)
}
