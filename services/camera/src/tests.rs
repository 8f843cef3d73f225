use crate::*;
use asor_proto::Header;
use image::{Rgb, RgbImage};

fn raw(side: u32) -> Frame {
    let img = RgbImage::from_fn(side, side, |x, y| Rgb([x as u8 * 2, y as u8 * 2, 100]));
    Frame {
        header: Header {
            seq: 9,
            capture_ns: 123_456,
            frame_id: 42,
            episode_id: 5,
            ..Header::new("sim")
        },
        width: side,
        height: side,
        rgb: img.into_raw(),
    }
}

#[test]
fn sim_frames_are_resized_as_preprocess_does_and_keep_their_ids() {
    let mut core = Core::new(32);
    let f = raw(96);
    let out = core.from_sim(&f).unwrap();
    assert_eq!((out.width, out.height), (32, 32));
    assert_eq!(out.rgb.len(), 32 * 32 * 3);
    let h = &out.header;
    assert_eq!((h.frame_id, h.episode_id, h.capture_ns), (42, 5, 123_456));
    assert_eq!(h.source, "camera");
    // The model's input from the camera's frame equals the model's input
    // from the raw frame: preprocessing happened once, here.
    let pre = asor_augment::Preprocess { size: 32 };
    let raw_img = RgbImage::from_raw(96, 96, f.rgb.clone()).unwrap();
    let out_img = RgbImage::from_raw(32, 32, out.rgb.clone()).unwrap();
    assert_eq!(pre.chw(&raw_img, (0, 0)), pre.chw(&out_img, (0, 0)));
    // A frame already at the size is copied exactly.
    let same = Core::new(96).from_sim(&f).unwrap();
    assert_eq!(same.rgb, f.rgb);
}

#[test]
fn captured_frames_get_new_ids_and_the_current_episode() {
    let mut core = Core::new(16);
    let img = RgbImage::from_pixel(40, 30, Rgb([10, 20, 30]));
    let a = core.from_capture(&img, 1_000);
    assert_eq!((a.header.frame_id, a.header.episode_id), (1, 0));
    core.start(7);
    let b = core.from_capture(&img, 2_000);
    assert_eq!(
        (b.header.frame_id, b.header.episode_id, b.header.capture_ns),
        (2, 7, 2_000)
    );
    assert_eq!((b.width, b.height), (16, 16));
    assert!(b.header.seq > a.header.seq);
    // A camera started in place of this one, a second later, goes on above
    // its ids (its frames are no repeats to the stages); the old one's ids
    // stay increasing as well.
    let t = 1_700_000_000_000_000_000u64;
    let old = core.from_capture(&img, t);
    let new = Core::new(16).from_capture(&img, t + 1_000_000_000);
    assert!(new.header.frame_id > old.header.frame_id);
    assert!(core.from_capture(&img, t).header.frame_id > old.header.frame_id);
}

#[test]
fn yuyv_converts_to_rgb() {
    // White, black: Y 235 / 16 with neutral chroma.
    let img = yuyv_to_rgb(&[235, 128, 16, 128], 2, 1).unwrap();
    assert_eq!(img.get_pixel(0, 0), &Rgb([255, 255, 255]));
    assert_eq!(img.get_pixel(1, 0), &Rgb([0, 0, 0]));
    assert!(yuyv_to_rgb(&[0; 3], 2, 1).is_none());
    assert!(yuyv_to_rgb(&[0; 6], 3, 1).is_none());
}

#[test]
fn resolutions_parse() {
    assert_eq!(parse_resolution("640x480").unwrap(), (640, 480));
    assert!(parse_resolution("640").is_err());
    assert!(parse_resolution("0x4").is_err());
}
