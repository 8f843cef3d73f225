use crate::*;
use asor_data::{Cutout, CutoutWriter, DatasetKind, ManifestHeader, grid_cell_origin};
use asor_proto::{Colour, Shape};
use image::{Rgba, RgbaImage};

const SIDE: u32 = 64;

/// A library of two flat-coloured squares at every cell.
fn library(tag: &str) -> (std::path::PathBuf, CutoutLibrary) {
    let dir = std::env::temp_dir().join(format!("asor-augmentor-{tag}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let mut w =
        CutoutWriter::create(&dir, ManifestHeader::new(DatasetKind::Cutouts, SIDE, SIDE)).unwrap();
    for (shape, colour, rgb) in [
        (Shape::Box, Colour::Blue, [20, 40, 230]),
        (Shape::Bowl, Colour::Red, [230, 30, 20]),
    ] {
        for cell in 1..=16u8 {
            let (x0, y0) = grid_cell_origin(cell, SIDE);
            let (x0, y0) = (x0 as u32 + 3, y0 as u32 + 3);
            let full = RgbaImage::from_fn(SIDE, SIDE, |x, y| {
                let inside = (x0..x0 + 6).contains(&x) && (y0..y0 + 6).contains(&y);
                Rgba([rgb[0], rgb[1], rgb[2], if inside { 255 } else { 0 }])
            });
            w.add(&Cutout::from_frame(shape, colour, cell, &full).unwrap())
                .unwrap();
        }
    }
    w.finish().unwrap();
    let lib = CutoutLibrary::open(&dir).unwrap();
    (dir, lib)
}

fn frame(episode_id: u64, frame_id: u64) -> Frame {
    Frame {
        header: Header {
            episode_id,
            frame_id,
            capture_ns: 77,
            ..Header::new("camera")
        },
        width: SIDE,
        height: SIDE,
        rgb: vec![128; (SIDE * SIDE * 3) as usize],
    }
}

#[test]
fn passthrough_keeps_pixels_and_derives_the_header() {
    let mut core = Core::passthrough();
    let f = frame(2, 10);
    let a = core.augment(&f).unwrap();
    assert_eq!(a.rgb, f.rgb);
    assert_eq!(
        (a.header.frame_id, a.header.episode_id, a.header.capture_ns),
        (10, 2, 77)
    );
    assert_eq!(a.header.source, "augmentor");
}

#[test]
fn clutter_is_pasted_kept_within_an_episode_and_redrawn_for_the_next() {
    let (dir, lib) = library("clutter");
    let mut core = Core::clutter(lib.clone(), Count(2, 2), 5);
    // The red bowl: only blue boxes may be pasted.
    core.start(1, TaskSpec::PAPER[0]);
    let a = core.augment(&frame(1, 1)).unwrap();
    assert_ne!(a.rgb, frame(1, 1).rgb, "something was pasted");
    let red = a.rgb.chunks_exact(3).any(|p| p[0] > 200 && p[2] < 100);
    let blue = a.rgb.chunks_exact(3).any(|p| p[2] > 200 && p[0] < 100);
    assert!(blue && !red, "the target's object is never pasted");
    let b = core.augment(&frame(1, 2)).unwrap();
    assert_eq!(a.rgb, b.rgb, "one layout per episode");
    // Another episode gets its own layout, the same on every run.
    let c = core.augment(&frame(2, 3)).unwrap();
    let mut again = Core::clutter(lib, Count(2, 2), 5);
    assert_eq!(again.augment(&frame(2, 9)).unwrap().rgb, c.rgb);
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn counts_parse() {
    assert_eq!("2-3".parse::<Count>().unwrap(), Count(2, 3));
    assert_eq!("4".parse::<Count>().unwrap(), Count(4, 4));
    assert!("3-2".parse::<Count>().is_err());
    assert!("x".parse::<Count>().is_err());
    assert!("0-17".parse::<Count>().is_err());
}
