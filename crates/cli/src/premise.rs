//! The premise of ASOR, measured: objects pasted from cut-outs look
//! different from objects the renderer draws.
//!
//! For each sample an object stands alone on the table under a random
//! episode look. The *rendered* image draws it with the scene (shadow,
//! episode light, soft edges, sensor noise); the *pasted* image renders the
//! empty scene and pastes the object's cut-out (studio light, no shadow, hard
//! alpha) at the same place with the authors' jitter and rotation. Three
//! statistics are taken around the object's mask, and a logistic regression
//! trained on two thirds of the samples classifies the rest.

use crate::frames;
use crate::record::render_cutout;
use anyhow::{Context, Result};
use asor_data::{PasteJitter, paste};
use asor_world::objects::ObjectKind;
use asor_world::scene::SceneSpec;
use asor_world::view::{Look, OBJECT_ID0};
use asor_world::{Rng, Sim, SimConfig};
use image::RgbImage;

/// Names of the statistics, in feature order.
pub const FEATURES: [&str; 3] = [
    "edge step (hard = 1)",
    "interior chroma noise (levels)",
    "darkest rim sector / table",
];

/// The three statistics of one image around one object mask.
pub fn features(img: &RgbImage, mask: &[bool]) -> Option<[f32; 3]> {
    let (w, h) = (img.width() as i32, img.height() as i32);
    let lum: Vec<f32> = img
        .pixels()
        .map(|p| 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
        .collect();
    // Opponent colour channels: shading and most textures change R, G and B
    // together, while sensor noise is independent per channel.
    let rg: Vec<f32> = img
        .pixels()
        .map(|p| f32::from(p[0]) - f32::from(p[1]))
        .collect();
    let gb: Vec<f32> = img
        .pixels()
        .map(|p| f32::from(p[1]) - f32::from(p[2]))
        .collect();
    let at = |x: i32, y: i32| -> Option<usize> {
        (x >= 0 && y >= 0 && x < w && y < h).then(|| (y * w + x) as usize)
    };
    let inside = |x: i32, y: i32| at(x, y).is_some_and(|i| mask[i]);
    // Distance bands outside the mask by repeated 4-neighbour dilation.
    let mut band = vec![0u8; mask.len()];
    let mut grown: Vec<bool> = mask.to_vec();
    for k in 1..=9u8 {
        let prev = grown.clone();
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                if prev[i] {
                    continue;
                }
                let n = [(1, 0), (-1, 0), (0, 1), (0, -1)]
                    .iter()
                    .any(|(dx, dy)| at(x + dx, y + dy).is_some_and(|j| prev[j]));
                if n {
                    grown[i] = true;
                    band[i] = k;
                }
            }
        }
    }
    // 1. Edge step: how much of the inside-outside contrast the boundary pixel already has.
    let mut steps = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if !inside(x, y) {
                continue;
            }
            for (dx, dy) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let (Some(q), Some(b2)) = (at(x + dx, y + dy), at(x - 2 * dx, y - 2 * dy)) else {
                    continue;
                };
                if mask[q] || !mask[b2] || !inside(x - dx, y - dy) {
                    continue;
                }
                let b = (y * w + x) as usize;
                let full = lum[b2] - lum[q];
                if full.abs() > 25.0 {
                    steps.push(((lum[b] - lum[q]) / full).clamp(-0.5, 1.5));
                }
            }
        }
    }
    // 2. Noise: median absolute Laplacian of the opponent channels inside the
    // (eroded) object.
    let lap = |ch: &[f32], x: i32, y: i32| -> Option<f32> {
        let c = ch[at(x, y)?];
        let s: f32 = [(1, 0), (-1, 0), (0, 1), (0, -1)]
            .iter()
            .map(|(dx, dy)| at(x + dx, y + dy).map(|j| ch[j]))
            .sum::<Option<f32>>()?;
        Some((4.0 * c - s).abs())
    };
    let mut lin = Vec::new();
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let interior = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
                .iter()
                .all(|(dx, dy)| inside(x + dx, y + dy));
            if let (true, Some(a), Some(b)) = (interior, lap(&rg, x, y), lap(&gb, x, y)) {
                lin.push(a + b);
            }
        }
    }
    // 3. Shadow: darkest of 8 angular sectors of the 1..3 px rim, over the table ring.
    let (mut cx, mut cy, mut n) = (0.0, 0.0, 0.0);
    for y in 0..h {
        for x in 0..w {
            if inside(x, y) {
                cx += x as f32;
                cy += y as f32;
                n += 1.0;
            }
        }
    }
    if n < 6.0 {
        return None;
    }
    let (cx, cy) = (cx / n, cy / n);
    let mut sectors = [(0.0f32, 0u32); 8];
    let mut reference = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            match band[i] {
                1..=3 => {
                    let a = (y as f32 - cy).atan2(x as f32 - cx);
                    let s = (((a + std::f32::consts::PI) / std::f32::consts::TAU * 8.0) as usize)
                        .min(7);
                    sectors[s].0 += lum[i];
                    sectors[s].1 += 1;
                }
                5..=9 => reference.push(lum[i]),
                _ => {}
            }
        }
    }
    let darkest = sectors
        .iter()
        .filter(|(_, c)| *c >= 3)
        .map(|(s, c)| s / *c as f32)
        .fold(f32::INFINITY, f32::min);
    let med = |mut v: Vec<f32>| -> Option<f32> {
        if v.is_empty() {
            return None;
        }
        v.sort_by(f32::total_cmp);
        Some(v[v.len() / 2])
    };
    let step = med(steps)?;
    if lin.len() < 4 {
        return None;
    }
    let noise = med(lin)?;
    let shadow = darkest / med(reference)?.max(1.0);
    shadow.is_finite().then_some([step, noise, shadow])
}

/// One labelled sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The statistics.
    pub x: [f32; 3],
    /// True for a pasted object.
    pub pasted: bool,
}

/// Makes `pairs` rendered and `pairs` pasted samples at `size`².
pub fn samples(pairs: usize, size: u32, seed: u64) -> Result<Vec<Sample>> {
    let mut rng = Rng::derive(seed, 5);
    let mut out = Vec::with_capacity(2 * pairs);
    let mut i = 0;
    while out.len() < 2 * pairs && i < 20 * pairs {
        let kind = ObjectKind::ALL[i % ObjectKind::ALL.len()];
        i += 1;
        let cell = 1 + rng.below(16) as u8;
        let look = Look::random(&mut rng);
        let mut rendered_spec = SceneSpec::cutout(kind, cell);
        rendered_spec.look = look.clone();
        let jitter = PasteJitter::from_random(size, rng.next_u64(), rng.next_u64(), rng.next_u64());
        rendered_spec.objects[0].yaw = (-jitter.rotation_deg).to_radians();
        let frame = Sim::new(&rendered_spec, SimConfig::default()).render(size);
        let rendered = features(&frames::rgb(&frame), &frames::mask(&frame, OBJECT_ID0));

        let mut empty_spec = rendered_spec.clone();
        empty_spec.objects.clear();
        let mut img = frames::rgb(&Sim::new(&empty_spec, SimConfig::default()).render(size));
        let cut = render_cutout(kind, cell, size)
            .with_context(|| format!("no cut-out for {}", kind.slug()))?;
        let tl = (
            cut.offset.0 as i32 + jitter.dx,
            cut.offset.1 as i32 + jitter.dy,
        );
        let m = paste(&mut img, &cut.rgba, tl, jitter.rotation_deg);
        let pmask: Vec<bool> = m.pixels().map(|p| p[0] > 127).collect();
        let pasted = features(&img, &pmask);
        if let (Some(r), Some(p)) = (rendered, pasted) {
            out.push(Sample {
                x: r,
                pasted: false,
            });
            out.push(Sample { x: p, pasted: true });
        }
    }
    Ok(out)
}

/// A logistic-regression classifier over standardised features.
#[derive(Debug, Clone, PartialEq)]
pub struct Classifier {
    mean: [f32; 3],
    std: [f32; 3],
    w: [f32; 3],
    b: f32,
}

impl Classifier {
    /// Fits by full-batch gradient descent.
    #[allow(
        clippy::needless_range_loop,
        reason = "index math over several parallel 3-arrays"
    )]
    pub fn fit(train: &[Sample]) -> Classifier {
        let n = train.len().max(1) as f32;
        let mut mean = [0.0; 3];
        let mut std = [0.0; 3];
        for s in train {
            for k in 0..3 {
                mean[k] += s.x[k] / n;
            }
        }
        for s in train {
            for k in 0..3 {
                std[k] += (s.x[k] - mean[k]).powi(2) / n;
            }
        }
        let std = std.map(|v: f32| v.sqrt().max(1e-6));
        let mut c = Classifier {
            mean,
            std,
            w: [0.0; 3],
            b: 0.0,
        };
        for _ in 0..2000 {
            let mut gw = [0.0; 3];
            let mut gb = 0.0;
            for s in train {
                let z = c.standardise(&s.x);
                let p = c.prob(&s.x);
                let y = if s.pasted { 1.0 } else { 0.0 };
                for k in 0..3 {
                    gw[k] += (p - y) * z[k] / n;
                }
                gb += (p - y) / n;
            }
            for k in 0..3 {
                c.w[k] -= 0.5 * (gw[k] + 1e-3 * c.w[k]);
            }
            c.b -= 0.5 * gb;
        }
        c
    }

    fn standardise(&self, x: &[f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|k| (x[k] - self.mean[k]) / self.std[k])
    }

    /// Probability that a sample is pasted.
    pub fn prob(&self, x: &[f32; 3]) -> f32 {
        let z = self.standardise(x);
        let t = self.b + (0..3).map(|k| self.w[k] * z[k]).sum::<f32>();
        1.0 / (1.0 + (-t).exp())
    }

    /// Fraction of samples classified correctly.
    pub fn accuracy(&self, test: &[Sample]) -> f32 {
        let ok = test
            .iter()
            .filter(|s| (self.prob(&s.x) > 0.5) == s.pasted)
            .count();
        ok as f32 / test.len().max(1) as f32
    }
}

/// The measurement's result.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// Held-out accuracy of the classifier.
    pub accuracy: f32,
    /// Held-out samples.
    pub test_samples: usize,
    /// Training samples.
    pub train_samples: usize,
    /// Mean of each statistic over rendered samples.
    pub rendered_mean: [f32; 3],
    /// Mean of each statistic over pasted samples.
    pub pasted_mean: [f32; 3],
    /// Held-out accuracy of each statistic alone (best threshold on the training set).
    pub single_feature_accuracy: [f32; 3],
}

fn mean_of(v: &[Sample], pasted: bool) -> [f32; 3] {
    let sel: Vec<&Sample> = v.iter().filter(|s| s.pasted == pasted).collect();
    let n = sel.len().max(1) as f32;
    [0, 1, 2].map(|k| sel.iter().map(|s| s.x[k]).sum::<f32>() / n)
}

fn threshold_accuracy(train: &[Sample], test: &[Sample], k: usize) -> f32 {
    let mut best = (0.0, 0.0, true);
    for s in train {
        let t = s.x[k];
        for above in [true, false] {
            let acc = train
                .iter()
                .filter(|u| ((u.x[k] > t) == above) == u.pasted)
                .count() as f32
                / train.len() as f32;
            if acc > best.0 {
                best = (acc, t, above);
            }
        }
    }
    test.iter()
        .filter(|u| ((u.x[k] > best.1) == best.2) == u.pasted)
        .count() as f32
        / test.len().max(1) as f32
}

/// Runs the whole measurement.
pub fn measure(pairs: usize, size: u32, seed: u64) -> Result<Report> {
    let all = samples(pairs, size, seed)?;
    let cut = (all.len() * 2 / 3) & !1;
    let (train, test) = all.split_at(cut);
    let c = Classifier::fit(train);
    Ok(Report {
        accuracy: c.accuracy(test),
        test_samples: test.len(),
        train_samples: train.len(),
        rendered_mean: mean_of(&all, false),
        pasted_mean: mean_of(&all, true),
        single_feature_accuracy: [0, 1, 2].map(|k| threshold_accuracy(train, test, k)),
    })
}
