//! Library of RGBA object cut-outs, like the authors'
//! `objects_grid/proccessed/<obj>/<cell>.png` (`seed-code.md` §4): each
//! object photographed (here: rendered) at each cell of a 4×4 grid, cropped
//! to its bounding box, with transparent background.
//!
//! ```text
//! DIR/manifest.json                      kind `cutouts`, image size = full frame
//! DIR/cutouts.json                       one entry per cut-out (see CutoutEntry)
//! DIR/objects/<shape>-<colour>/<cell>.png
//! ```
//!
//! Every PNG and `cutouts.json` are written atomically; an entry is listed
//! only once its PNG is in place.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use asor_proto::task::{Colour, Shape};
use image::RgbaImage;
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::fsio;
use crate::manifest::{DatasetKind, Manifest, ManifestHeader};

/// Directory of the cut-out images.
pub const OBJECTS_DIR: &str = "objects";
/// Index file.
pub const CUTOUTS_FILE: &str = "cutouts.json";
/// Number of grid cells (4×4, numbered 1..=16 row-major).
pub const GRID_CELLS: u8 = 16;

const KIND: &str = "a cut-out library";

/// One cut-out: the object's pixels cropped to its bounding box.
#[derive(Debug, Clone, PartialEq)]
pub struct Cutout {
    /// Object shape.
    pub shape: Shape,
    /// Object colour.
    pub colour: Colour,
    /// Grid cell 1..=16 (row-major) the object stood in.
    pub cell: u8,
    /// The crop; alpha 0 outside the object.
    pub rgba: RgbaImage,
    /// Top-left pixel of the crop in the full frame.
    pub offset: (u32, u32),
    /// Size of the full frame.
    pub frame_size: (u32, u32),
}

impl Cutout {
    /// Crops a full frame with transparent background to the bounding box
    /// of its non-transparent pixels. `None` if every pixel is transparent.
    pub fn from_frame(shape: Shape, colour: Colour, cell: u8, full: &RgbaImage) -> Option<Cutout> {
        let (rgba, offset) = crop_to_alpha(full)?;
        Some(Cutout {
            shape,
            colour,
            cell,
            rgba,
            offset,
            frame_size: full.dimensions(),
        })
    }
}

/// Crops `img` to the bounding box of the pixels with non-zero alpha;
/// returns the crop and its top-left offset, or `None` if all are zero.
pub fn crop_to_alpha(img: &RgbaImage) -> Option<(RgbaImage, (u32, u32))> {
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for (x, y, p) in img.enumerate_pixels() {
        if p[3] > 0 {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
    }
    if x0 == u32::MAX {
        return None;
    }
    let crop = image::imageops::crop_imm(img, x0, y0, x1 - x0 + 1, y1 - y0 + 1).to_image();
    Some((crop, (x0, y0)))
}

/// One entry of `cutouts.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CutoutEntry {
    /// Object shape.
    pub shape: Shape,
    /// Object colour.
    pub colour: Colour,
    /// Grid cell 1..=16.
    pub cell: u8,
    /// Top-left pixel of the crop in the full frame, `[x, y]`.
    pub offset: [u32; 2],
    /// Crop size `[width, height]`.
    pub size: [u32; 2],
    /// Full frame size `[width, height]`.
    pub frame_size: [u32; 2],
    /// PNG path relative to the library directory.
    pub file: String,
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct CutoutIndex {
    cutouts: Vec<CutoutEntry>,
}

/// Relative path of a cut-out image: `objects/<shape>-<colour>/<cell>.png`.
pub fn cutout_file(shape: Shape, colour: Colour, cell: u8) -> String {
    format!(
        "{OBJECTS_DIR}/{}-{}/{cell}.png",
        shape.name(),
        colour.name()
    )
}

/// Writes a cut-out library.
#[derive(Debug)]
pub struct CutoutWriter {
    dir: PathBuf,
    manifest: Manifest,
    index: CutoutIndex,
}

impl CutoutWriter {
    /// Starts a library in `dir` (missing or empty). `header.kind` must be
    /// `cutouts`; its image size is the full frame size of every cut-out.
    pub fn create(dir: impl AsRef<Path>, header: ManifestHeader) -> Result<CutoutWriter> {
        let dir = dir.as_ref().to_owned();
        let manifest = Manifest::new(header);
        manifest.check(&Manifest::path(&dir))?;
        manifest.expect_kind(&dir, |k| k == DatasetKind::Cutouts, KIND)?;
        fsio::create_empty_dir(&dir)?;
        fsio::create_dir_all(&dir.join(OBJECTS_DIR))?;
        let w = CutoutWriter {
            dir,
            manifest,
            index: CutoutIndex::default(),
        };
        w.write_index()?;
        w.manifest.write(&w.dir)?;
        Ok(w)
    }

    fn write_index(&self) -> Result<()> {
        fsio::write_json_atomic(&self.dir.join(CUTOUTS_FILE), &self.index)
    }

    /// Adds a cut-out (its PNG, then the updated index and manifest).
    pub fn add(&mut self, cutout: &Cutout) -> Result<()> {
        let Cutout {
            shape,
            colour,
            cell,
            ref rgba,
            offset,
            frame_size,
        } = *cutout;
        let what = format!("cut-out {}-{} cell {cell}", shape.name(), colour.name());
        if !(1..=GRID_CELLS).contains(&cell) {
            return Err(DataError::Argument(format!("{what}: cell must be 1..=16")));
        }
        if frame_size != self.manifest.image_size() {
            let (w, h) = self.manifest.image_size();
            return Err(DataError::Argument(format!(
                "{what}: frame size {}x{} differs from the library's {w}x{h}",
                frame_size.0, frame_size.1
            )));
        }
        let (cw, ch) = rgba.dimensions();
        let fits = |o: u32, c: u32, f: u32| c > 0 && u64::from(o) + u64::from(c) <= u64::from(f);
        if !(fits(offset.0, cw, frame_size.0) && fits(offset.1, ch, frame_size.1)) {
            return Err(DataError::Argument(format!(
                "{what}: a {cw}x{ch} crop at {offset:?} does not fit in the frame"
            )));
        }
        if self
            .index
            .cutouts
            .iter()
            .any(|e| (e.shape, e.colour, e.cell) == (shape, colour, cell))
        {
            return Err(DataError::Argument(format!(
                "{what}: already in the library"
            )));
        }
        let file = cutout_file(shape, colour, cell);
        let path = self.dir.join(&file);
        if let Some(parent) = path.parent() {
            fsio::create_dir_all(parent)?;
        }
        fsio::write_png_rgba_atomic(&path, rgba)?;
        self.index.cutouts.push(CutoutEntry {
            shape,
            colour,
            cell,
            offset: [offset.0, offset.1],
            size: [cw, ch],
            frame_size: [frame_size.0, frame_size.1],
            file,
        });
        self.write_index()?;
        self.manifest.counts.add(None, 0, 1);
        self.manifest.write(&self.dir)
    }

    /// Number of cut-outs written.
    pub fn len(&self) -> usize {
        self.index.cutouts.len()
    }

    /// Whether none was written.
    pub fn is_empty(&self) -> bool {
        self.index.cutouts.is_empty()
    }

    /// Ends writing; returns the manifest.
    pub fn finish(self) -> Result<Manifest> {
        Ok(self.manifest)
    }
}

/// A cut-out library loaded into memory (it is small: 8 objects × 16 cells).
#[derive(Debug, Clone)]
pub struct CutoutLibrary {
    manifest: Manifest,
    cutouts: Vec<Cutout>,
    by_key: HashMap<(Shape, Colour, u8), usize>,
}

impl CutoutLibrary {
    /// Reads the manifest, the index and every cut-out image, checking the
    /// sizes against the index.
    pub fn open(dir: impl AsRef<Path>) -> Result<CutoutLibrary> {
        let dir = dir.as_ref();
        let manifest = Manifest::read(dir)?;
        manifest.expect_kind(dir, |k| k == DatasetKind::Cutouts, KIND)?;
        let index_path = dir.join(CUTOUTS_FILE);
        let index: CutoutIndex = fsio::read_json(&index_path)?;
        let mut cutouts = Vec::with_capacity(index.cutouts.len());
        let mut by_key = HashMap::new();
        for e in index.cutouts {
            let key = (e.shape, e.colour, e.cell);
            if by_key.insert(key, cutouts.len()).is_some() {
                return Err(DataError::invalid(
                    &index_path,
                    format!("{} listed twice", e.file),
                ));
            }
            if e.file.split('/').any(|c| c == ".." || c.is_empty()) {
                return Err(DataError::invalid(
                    &index_path,
                    format!("bad file name {:?}", e.file),
                ));
            }
            let path = dir.join(&e.file);
            let rgba = fsio::read_rgba(&path)?;
            fsio::check_size(&path, (e.size[0], e.size[1]), rgba.dimensions())?;
            cutouts.push(Cutout {
                shape: e.shape,
                colour: e.colour,
                cell: e.cell,
                rgba,
                offset: (e.offset[0], e.offset[1]),
                frame_size: (e.frame_size[0], e.frame_size[1]),
            });
        }
        Ok(CutoutLibrary {
            manifest,
            cutouts,
            by_key,
        })
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The cut-out of an object at a cell, if the library has it.
    pub fn get(&self, shape: Shape, colour: Colour, cell: u8) -> Option<&Cutout> {
        self.by_key
            .get(&(shape, colour, cell))
            .map(|&i| &self.cutouts[i])
    }

    /// All cut-outs in the order written.
    pub fn cutouts(&self) -> &[Cutout] {
        &self.cutouts
    }

    /// The distinct objects in the library, in order of first appearance.
    pub fn objects(&self) -> Vec<(Shape, Colour)> {
        let mut out = Vec::new();
        for c in &self.cutouts {
            if !out.contains(&(c.shape, c.colour)) {
                out.push((c.shape, c.colour));
            }
        }
        out
    }

    /// Number of cut-outs.
    pub fn len(&self) -> usize {
        self.cutouts.len()
    }

    /// Whether the library is empty.
    pub fn is_empty(&self) -> bool {
        self.cutouts.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{RED_BOWL, TempDir};
    use image::Rgba;

    /// A 20×16 frame with a disc of radius `r` at `(cx, cy)`.
    fn disc_frame(cx: i32, cy: i32, r: i32, seed: u8) -> RgbaImage {
        RgbaImage::from_fn(20, 16, |x, y| {
            let (dx, dy) = (x as i32 - cx, y as i32 - cy);
            if dx * dx + dy * dy <= r * r {
                Rgba([200, seed, x as u8 * 10, 255])
            } else {
                Rgba([0, 0, 0, 0])
            }
        })
    }

    #[test]
    fn crop_finds_the_bounding_box() {
        let (crop, off) = crop_to_alpha(&disc_frame(10, 8, 2, 0)).unwrap();
        assert_eq!(off, (8, 6));
        assert_eq!(crop.dimensions(), (5, 5));
        assert_eq!(crop.get_pixel(2, 2), &Rgba([200, 0, 100, 255]));
        assert!(crop_to_alpha(&RgbaImage::new(4, 4)).is_none());
    }

    #[test]
    fn library_round_trip() {
        let t = TempDir::new("cutouts");
        let dir = t.path().join("lib");
        let mut w =
            CutoutWriter::create(&dir, ManifestHeader::new(DatasetKind::Cutouts, 20, 16)).unwrap();
        let objects = [RED_BOWL, (Shape::QrBox, Colour::BlackWhite)];
        let mut written = Vec::new();
        for (k, &(shape, colour)) in objects.iter().enumerate() {
            for cell in [1u8, 7, 16] {
                let full = disc_frame(3 + i32::from(cell), 4 + k as i32, 2 + k as i32, cell);
                let c = Cutout::from_frame(shape, colour, cell, &full).unwrap();
                w.add(&c).unwrap();
                written.push(c);
            }
        }
        let dup = written[0].clone();
        assert!(w.add(&dup).unwrap_err().to_string().contains("already"));
        let mut bad = written[0].clone();
        bad.cell = 17;
        assert!(w.add(&bad).is_err());
        bad.cell = 2;
        bad.offset = (18, 0);
        assert!(
            w.add(&bad)
                .unwrap_err()
                .to_string()
                .contains("does not fit")
        );
        assert_eq!(w.finish().unwrap().counts.frames, 6);
        assert!(dir.join("objects/bowl-red/7.png").is_file());
        assert!(dir.join("objects/qr-box-black-white/16.png").is_file());

        let lib = CutoutLibrary::open(&dir).unwrap();
        assert_eq!(lib.len(), 6);
        assert_eq!(lib.objects(), objects.to_vec());
        for c in &written {
            let got = lib.get(c.shape, c.colour, c.cell).unwrap();
            assert_eq!(got, c);
        }
        assert!(lib.get(Shape::Ring, Colour::Blue, 1).is_none());
        assert!(lib.get(RED_BOWL.0, RED_BOWL.1, 2).is_none());
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(CUTOUTS_FILE)).unwrap())
                .unwrap();
        assert_eq!(json["cutouts"][1]["cell"], 7);
        assert_eq!(json["cutouts"][1]["frame_size"][0], 20);

        // A PNG that does not match the index is reported by name.
        let p = dir.join("objects/bowl-red/7.png");
        RgbaImage::new(3, 3).save(&p).unwrap();
        let err = CutoutLibrary::open(&dir).unwrap_err();
        assert!(err.to_string().contains("bowl-red/7.png"), "{err}");
    }
}
