//! The resolve: sample buffers to the output frame (shading each surface
//! once per pixel, the box filter, the ids, encoding and noise).

use super::math::{V3, add, scale};
use super::noise::Noise;
use super::raster::{ItemInfo, NONE, Raster};
use super::shade::Lighting;
use super::table::{TableShade, TableShare};
use super::{Frame, NO_ID, RenderOptions};

/// Resolve key of a sample that sees the table (whichever of its triangles);
/// samples that see nothing have key [`NONE`], items their triangle index.
pub(super) const TABLE_KEY: u32 = NONE - 1;

/// Per-pixel working space of [`Resolve::mixed`]: the distinct surfaces a
/// pixel's samples see.
struct Scratch {
    /// Distinct keys with their sample counts, first sample and id.
    keys: [u32; 16],
    count: [u32; 16],
    first: [u8; 16],
    ids: [u16; 16],
    /// Which distinct key each sample saw.
    which: [u8; 16],
}

/// Shading, filtering, encoding and noise: sample buffers → output frame.
pub(super) struct Resolve<'a> {
    pub(super) r: &'a Raster,
    pub(super) info: &'a [ItemInfo],
    pub(super) light: &'a Lighting,
    pub(super) table: Option<&'a TableShade>,
    /// The table's albedo and highlight per pixel centre (row-major).
    pub(super) base: &'a [V3],
    pub(super) spec: &'a [f32],
    /// The colour of a pixel wholly of unshadowed table.
    pub(super) lit: &'a [V3],
    /// Triangles from this index on are the table's.
    pub(super) table_first: u32,
    /// Shadow winding numbers, non-zero in shadow (empty without shadows).
    pub(super) mask: &'a [i16],
    pub(super) ss: usize,
}

impl Resolve<'_> {
    /// What a sample sees: an item triangle, the table, or nothing.
    #[inline]
    fn key(&self, idx: usize) -> u32 {
        let t = self.r.tri_of[idx];
        if t != NONE && t >= self.table_first {
            TABLE_KEY
        } else {
            t
        }
    }

    /// How many of the pixel's samples lie in shadow (all of them table
    /// samples when the pixel is wholly table).
    #[inline]
    fn shadow_count(&self, corner: usize) -> u32 {
        if self.mask.is_empty() {
            return 0;
        }
        let (m, sw, ss) = (self.mask, self.r.sw, self.ss);
        (0..ss)
            .map(|sy| {
                m[corner + sy * sw..corner + sy * sw + ss]
                    .iter()
                    .map(|&c| (c != 0) as u32)
                    .sum::<u32>()
            })
            .sum()
    }

    #[inline]
    fn id(&self, key: u32) -> u16 {
        if key == NONE {
            NO_ID
        } else if key == TABLE_KEY {
            self.table.map_or(NO_ID, |t| t.info.id)
        } else {
            self.info[self.r.tris[key as usize].item as usize].id
        }
    }

    pub(super) fn frame(&self, w: usize, h: usize, opts: &RenderOptions) -> Frame {
        let (ss, sw) = (self.ss, self.r.sw);
        let background = opts.background.map(|c| if c.is_finite() { c } else { 0.0 });
        let inv_n = 1.0 / (ss * ss) as f32;
        let mut row_lin = vec![0.0f32; w * 3];
        let mut rgb = vec![0u8; w * h * 3];
        let mut noise = Noise::new(opts);
        let mut ids = vec![NO_ID; w * h];
        let mut scratch = Scratch {
            keys: [0; 16],
            count: [0; 16],
            first: [0; 16],
            ids: [0; 16],
            which: [0; 16],
        };
        // The table parts of a row, coloured together afterwards in one
        // tight (vectorised) loop at the pixel centres.
        let mut table_run: Vec<TableShare> = Vec::with_capacity(2 * w);
        let half = 0.5 * ss as f32;
        for py in 0..h {
            table_run.clear();
            row_lin.fill(0.0);
            for px in 0..w {
                let corner = py * ss * sw + px * ss;
                let out = py * w + px;
                // Most pixels see one surface with all their samples: shade
                // those once, at the pixel centre.
                let c = match self.uniform(corner) {
                    Some(NONE) => background,
                    Some(t) if t < self.table_first => {
                        ids[out] = self.info[self.r.tris[t as usize].item as usize].id;
                        let (x, y) = ((px * ss) as f32 + half, (py * ss) as f32 + half);
                        self.r.shade(t, x, y, self.info, self.light)
                    }
                    Some(_) if self.table.is_some() => {
                        ids[out] = self.table.map_or(NO_ID, |t| t.info.id);
                        let shadowed = self.shadow_count(corner);
                        match self.lit.get(out) {
                            Some(&c) if shadowed == 0 => c,
                            _ => {
                                table_run.push((px as u32, shadowed as f32 * inv_n, 1.0));
                                continue;
                            }
                        }
                    }
                    _ => self.mixed(
                        px,
                        py,
                        corner,
                        &mut ids[out],
                        &mut scratch,
                        &mut table_run,
                        background,
                        inv_n,
                    ),
                };
                row_lin[3 * px..3 * px + 3].copy_from_slice(&c);
            }
            if let Some(t) = self.table {
                let row = py * w..(py + 1) * w;
                if let (Some(b), Some(sp)) = (self.base.get(row.clone()), self.spec.get(row)) {
                    t.shade_run(b, sp, &table_run, &mut row_lin);
                }
            }
            noise.encode(&row_lin, &mut rgb[py * w * 3..(py + 1) * w * 3]);
        }
        Frame {
            width: w as u32,
            height: h as u32,
            rgb,
            ids,
        }
    }

    /// The triangle (or [`NONE`]) seen by every sample of the pixel whose
    /// first sample is `corner`, if they all see the same.
    #[inline]
    fn uniform(&self, corner: usize) -> Option<u32> {
        let (t, sw) = (&self.r.tri_of, self.r.sw);
        let t0 = t[corner];
        let same = if self.ss == 2 {
            t[corner + 1] == t0 && t[corner + sw] == t0 && t[corner + sw + 1] == t0
        } else {
            (0..self.ss).all(|sy| {
                t[corner + sy * sw..corner + sy * sw + self.ss]
                    .iter()
                    .all(|&x| x == t0)
            })
        };
        same.then_some(t0)
    }

    /// A pixel whose samples see different surfaces: the box-filtered colour of its item and background samples,
    /// with its table share queued in `run`; its id is written to `id`.
    /// Each distinct item triangle is shaded once, at the first of its
    /// samples (so inside it).
    #[allow(clippy::too_many_arguments)]
    fn mixed(
        &self,
        px: usize,
        py: usize,
        corner: usize,
        id: &mut u16,
        s: &mut Scratch,
        run: &mut Vec<TableShare>,
        background: V3,
        inv_n: f32,
    ) -> V3 {
        let (ss, sw) = (self.ss, self.r.sw);
        let mut nd = 0;
        let mut shadowed = 0;
        for (k, (sy, sx)) in (0..ss)
            .flat_map(|sy| (0..ss).map(move |sx| (sy, sx)))
            .enumerate()
        {
            let idx = corner + sy * sw + sx;
            let key = self.key(idx);
            if key == TABLE_KEY {
                shadowed += self.mask.get(idx).is_some_and(|&c| c != 0) as u32;
            }
            let j = match s.keys[..nd].iter().position(|&d| d == key) {
                Some(j) => j,
                None => {
                    s.keys[nd] = key;
                    s.count[nd] = 0;
                    s.first[nd] = k as u8;
                    nd += 1;
                    nd - 1
                }
            };
            s.count[j] += 1;
            s.which[k] = j as u8;
        }
        let mut acc = [0.0f32; 3];
        for j in 0..nd {
            let key = s.keys[j];
            let weight = s.count[j] as f32 * inv_n;
            s.ids[j] = self.id(key);
            let c = if key == NONE {
                background
            } else if key == TABLE_KEY {
                run.push((px as u32, shadowed as f32 / s.count[j] as f32, weight));
                continue;
            } else {
                let k = s.first[j] as usize;
                let (x, y) = (
                    (px * ss + k % ss) as f32 + 0.5,
                    (py * ss + k / ss) as f32 + 0.5,
                );
                self.r.shade(key, x, y, self.info, self.light)
            };
            acc = add(acc, scale(c, weight));
        }
        *id = self.centre_id(corner, s);
        acc
    }

    /// The id at the pixel centre: the centre sample for odd supersampling,
    /// else the majority of the four central samples, ties to the nearest.
    fn centre_id(&self, corner: usize, s: &Scratch) -> u16 {
        let (ss, sw) = (self.ss, self.r.sw);
        let c = ss / 2;
        let id_of = |k: usize| s.ids[s.which[k] as usize];
        if ss % 2 == 1 {
            return id_of(c * ss + c);
        }
        let at = |sy: usize, sx: usize| (id_of(sy * ss + sx), self.r.depth[corner + sy * sw + sx]);
        let cand = [at(c - 1, c - 1), at(c - 1, c), at(c, c - 1), at(c, c)];
        let votes = |id: u16| cand.iter().filter(|c| c.0 == id).count();
        let mut best = cand[0];
        let mut best_votes = votes(best.0);
        for &c in &cand[1..] {
            let v = votes(c.0);
            if v > best_votes || (v == best_votes && c.1 > best.1) {
                best = c;
                best_votes = v;
            }
        }
        best.0
    }
}
