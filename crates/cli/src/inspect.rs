//! `asor inspect`: what a checkpoint's vision sees. For a few cluttered
//! (O_RC) stills and clean demonstration frames it tiles, per row: the
//! frame, the attention map (explicit attention), the masked frame and
//! the reconstruction, each scaled ×`zoom`, into one PNG.

use std::path::Path;

use anyhow::{Context, Result};
use asor_augment::Preprocess;
use asor_data::{Dataset, StillSet};
use asor_model::{Runner, checkpoint};
use candle_core::Device;
use image::{RgbImage, imageops};

use crate::train::chw_to_rgb;

/// Writes the figure for the checkpoint in `ck` to `out`; `rows` frames of each kind.
pub fn inspect(ck: &Path, data: &Path, out: &Path, rows: usize, zoom: u32) -> Result<()> {
    let model = checkpoint::load(ck, &Device::Cpu)?;
    let cfg = model.config().clone();
    let s = cfg.size as u32;
    let pre = Preprocess { size: s };
    let mut runner = Runner::new(model);
    let rc = StillSet::open(data.join("real-clutter")).context("opening real-clutter")?;
    let demos = Dataset::open(data.join("demos-clean")).context("opening demos-clean")?;
    let mut items: Vec<(RgbImage, asor_proto::TaskSpec)> = Vec::new();
    for i in 0..rows.min(rc.len()) {
        let k = i * rc.len() / rows.max(1);
        if let Some(task) = rc.label(k).and_then(|l| l.task) {
            items.push((rc.frame(k)?, task));
        }
    }
    for i in 0..rows.min(demos.len()) {
        let ep = &demos.episodes()[i * demos.len() / rows.max(1)];
        items.push((ep.frame(ep.len() / 3)?, ep.meta().task));
    }
    let cell = s * zoom;
    let mut fig = RgbImage::from_pixel(
        4 * cell + 3 * 4,
        items.len() as u32 * (cell + 4),
        image::Rgb([255, 255, 255]),
    );
    for (r, (frame, task)) in items.iter().enumerate() {
        runner.reset(*task)?;
        let out = runner.step(&pre.chw(frame, (0, 0)))?;
        let su = s as usize;
        let mut tiles = vec![imageops::resize(
            frame,
            s,
            s,
            imageops::FilterType::Triangle,
        )];
        tiles.push(match &out.attention {
            Some(a) => {
                let side = cfg.att_side() as u32;
                let g = image::GrayImage::from_raw(
                    side,
                    side,
                    a.iter()
                        .map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)
                        .collect(),
                )
                .context("attention size")?;
                image::DynamicImage::ImageLuma8(imageops::resize(
                    &g,
                    s,
                    s,
                    imageops::FilterType::Nearest,
                ))
                .to_rgb8()
            }
            None => RgbImage::from_pixel(s, s, image::Rgb([128, 128, 128])),
        });
        tiles.push(match &out.masked {
            Some(m) => RgbImage::from_raw(s, s, chw_to_rgb(m, su)).context("masked size")?,
            None => RgbImage::from_pixel(s, s, image::Rgb([128, 128, 128])),
        });
        tiles.push(
            RgbImage::from_raw(s, s, chw_to_rgb(&out.reconstruction, su))
                .context("reconstruction size")?,
        );
        for (c, t) in tiles.iter().enumerate() {
            let big = imageops::resize(t, cell, cell, imageops::FilterType::Nearest);
            imageops::replace(
                &mut fig,
                &big,
                i64::from(c as u32 * (cell + 4)),
                i64::from(r as u32 * (cell + 4)),
            );
        }
    }
    fig.save(out)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}
