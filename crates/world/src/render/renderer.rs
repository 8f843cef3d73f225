//! [`Renderer`]: the sample buffers kept between frames, and the cache of
//! what only the camera, light, table and supersampling decide.

use super::clip::{View, Winding};
use super::math::{V3, finite3, normalize, quat_to_mat};
use super::raster::{ItemInfo, NONE, Proj, Raster, SVert, TriRec};
use super::resolve::{Resolve, TABLE_KEY};
use super::shade::Lighting;
use super::table::TableShade;
use super::{Camera, DrawItem, Frame, Light, Mesh, Pattern, RenderOptions, Table};

/// Takes a buffer for reuse, leaving an empty one behind.
fn emptied<T>(v: &mut Vec<T>) -> Vec<T> {
    let mut v = std::mem::take(v);
    v.clear();
    v
}

/// [`render`] with working memory kept between calls.
///
/// A frame needs several sample-sized buffers (about 0.6 MB at 128×128 with
/// supersample 2). Allocated afresh per call they come back from the kernel
/// as new pages, and the page faults cost a noticeable share of a small
/// frame; a `Renderer` reuses them. Its output is bit-identical to
/// [`render`]'s for the same arguments: nothing of one call's scene carries
/// into the next. It also keeps what depends only on the camera, light,
/// table and supersampling (the table's coverage, depth and shading at each
/// pixel), recomputed whenever any of those inputs differs bitwise from the
/// last call, so reuse only saves time.
#[derive(Debug, Default)]
pub struct Renderer {
    depth: Vec<f32>,
    tri_of: Vec<u32>,
    verts: Vec<SVert>,
    tris: Vec<TriRec>,
    proj: Vec<Proj>,
    shadow: Vec<i16>,
    fixed: Fixed,
}

/// Words of a [`Fixed::key`].
const KEY_LEN: usize = 36;

/// The bits of everything [`Fixed`] depends on: camera, light, table and
/// supersampling. Compared bitwise, so a cached result is only reused for
/// inputs that would compute it identically.
fn fixed_key(camera: &Camera, light: &Light, table: Option<&Table>, ss: usize) -> [u32; KEY_LEN] {
    let mut k = [0u32; KEY_LEN];
    let mut n = 0;
    let mut put = |v: u32| {
        k[n] = v;
        n += 1;
    };
    for c in camera.eye.iter().chain(&camera.target).chain(&camera.up) {
        put(c.to_bits());
    }
    put(camera.fovy_deg.to_bits());
    put(camera.width);
    put(camera.height);
    for c in light.direction.iter().chain(&light.colour) {
        put(c.to_bits());
    }
    put(light.intensity.to_bits());
    put(light.ambient.to_bits());
    put(ss as u32);
    if let Some(t) = table {
        put(1);
        for c in t.min.iter().chain(&t.max).chain(&[t.z]) {
            put(c.to_bits());
        }
        let m = &t.material;
        for c in &m.albedo {
            put(c.to_bits());
        }
        let (tag, seed) = match m.pattern {
            Pattern::Plain => (0, 0),
            Pattern::Qr { seed } => (1, seed),
            Pattern::Bubbles => (2, 0),
            Pattern::TowelFolds => (3, 0),
            Pattern::Wood => (4, 0),
        };
        put(tag);
        put(seed);
        put(m.specular.to_bits());
        put(m.shininess.to_bits());
        put(t.id as u32);
    }
    k
}

/// What of a frame depends only on the camera, light, table and
/// supersampling (constant over an episode), computed once for them: the
/// sample buffers with only the table drawn, the table's shading set-up,
/// and its albedo and highlight at every pixel centre.
#[derive(Debug, Default)]
struct Fixed {
    key: Option<[u32; KEY_LEN]>,
    depth: Vec<f32>,
    tri_of: Vec<u32>,
    table: Option<TableShade>,
    base: Vec<V3>,
    spec: Vec<f32>,
    /// The colour of each pixel wholly of unshadowed table, as the resolve
    /// would accumulate it.
    lit: Vec<V3>,
}

impl Fixed {
    /// Recomputes everything for a `w × h` image with `ss`² samples per pixel.
    fn build(
        &mut self,
        view: &View,
        lighting: &Lighting,
        table: Option<&Table>,
        (w, h, ss): (usize, usize, usize),
    ) {
        let (sw, sh) = (w * ss, h * ss);
        let mut depth = emptied(&mut self.depth);
        depth.resize(sw * sh, 0.0);
        let mut tri_of = emptied(&mut self.tri_of);
        tri_of.resize(sw * sh, NONE);
        let mut r = Raster {
            view: *view,
            sw,
            sh,
            depth,
            tri_of,
            verts: Vec::new(),
            tris: Vec::new(),
            proj: Vec::new(),
            shared_index: Some(TABLE_KEY),
        };
        // The table is rasterised for coverage and depth only; `TableShade`
        // colours it. Both its triangles write `TABLE_KEY`, so the resolve
        // sees one surface.
        self.table = table.map(|tb| {
            let (hx, hy) = (0.5 * (tb.max[0] - tb.min[0]), 0.5 * (tb.max[1] - tb.min[1]));
            let n = [0.0, 0.0, 1.0];
            let top = Mesh {
                positions: vec![
                    [-hx, -hy, 0.0],
                    [hx, -hy, 0.0],
                    [hx, hy, 0.0],
                    [-hx, hy, 0.0],
                ],
                normals: vec![n; 4],
                triangles: vec![[0, 1, 2], [0, 2, 3]],
            };
            let centre = [tb.min[0] + hx, tb.min[1] + hy, tb.z];
            let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
            r.draw_mesh(&top, &identity, centre, u32::MAX);
            TableShade::new(tb, &r.view, lighting)
        });
        self.depth = r.depth;
        self.tri_of = r.tri_of;
        match &self.table {
            Some(t) => {
                t.fill_parts(w, h, ss, &mut self.base, &mut self.spec);
                self.lit.clear();
                self.lit
                    .extend(self.base.iter().zip(&self.spec).map(|(&b, &sp)| {
                        let c = t.colour(b, sp, 0.0);
                        // `TableShade::shade_run` adds with weight 1 to zero.
                        c.map(|v| 0.0 + 1.0 * v)
                    }));
            }
            None => {
                self.base.clear();
                self.spec.clear();
                self.lit.clear();
            }
        }
    }
}

impl Renderer {
    /// A renderer with no buffers yet (they grow on first use).
    pub fn new() -> Renderer {
        Renderer::default()
    }

    /// Renders one camera image of the scene; see [`render`].
    pub fn render(
        &mut self,
        camera: &Camera,
        light: &Light,
        table: Option<&Table>,
        items: &[DrawItem<'_>],
        opts: &RenderOptions,
    ) -> Frame {
        let (width, height) = (camera.width, camera.height);
        let (w, h) = (width as usize, height as usize);
        if w.saturating_mul(h) == 0 {
            return Frame {
                width,
                height,
                rgb: Vec::new(),
                ids: Vec::new(),
            };
        }
        let ss = opts.supersample.clamp(1, 4) as usize;
        let (sw, sh) = (w * ss, h * ss);
        let view = View::new(camera, ss as u32);
        let lighting = Lighting::new(light, view.eye);
        let table = table.filter(|t| {
            t.z.is_finite()
                && t.min.iter().chain(&t.max).all(|c| c.is_finite())
                && t.max[0] > t.min[0]
                && t.max[1] > t.min[1]
        });
        let key = fixed_key(camera, light, table, ss);
        if self.fixed.key != Some(key) {
            self.fixed.key = None;
            self.fixed.build(&view, &lighting, table, (w, h, ss));
            self.fixed.key = Some(key);
        }
        let fixed = &self.fixed;
        // Start from the table alone: items then win where strictly nearer.
        let mut depth = emptied(&mut self.depth);
        depth.extend_from_slice(&fixed.depth);
        let mut tri_of = emptied(&mut self.tri_of);
        tri_of.extend_from_slice(&fixed.tri_of);
        let mut r = Raster {
            view,
            sw,
            sh,
            depth,
            tri_of,
            verts: emptied(&mut self.verts),
            tris: emptied(&mut self.tris),
            proj: emptied(&mut self.proj),
            shared_index: None,
        };
        r.verts
            .reserve(items.iter().map(|i| i.mesh.positions.len()).sum::<usize>() + 64);
        r.tris
            .reserve(items.iter().map(|i| i.mesh.triangles.len()).sum::<usize>() / 2 + 8);
        // Shadows need a light that comes down onto the table, seen from above.
        let shadow_dir = match (opts.shadows, table, normalize(light.direction)) {
            (true, Some(tb), Some(d))
                if d[2] < -1e-3 && lighting.direct != [0.0; 3] && view.eye[2] > tb.z =>
            {
                Some(d)
            }
            _ => None,
        };
        let shadow_w = if shadow_dir.is_some() { sw } else { 0 };
        let mut shadow = Winding::new(shadow_w, sh, std::mem::take(&mut self.shadow));

        let mut info = Vec::with_capacity(items.len());
        for item in items {
            let t = item.pose.translation;
            let Some(rot) = quat_to_mat(item.pose.rotation).filter(|_| finite3(t)) else {
                continue;
            };
            let index = info.len() as u32;
            let base = r.verts.len();
            let (lo, hi) = r.draw_mesh(item.mesh, &rot, t, index);
            info.push(ItemInfo::new(&item.material, item.id, lo, hi));
            if let (Some(dir), Some(tb)) = (shadow_dir, table)
                && item.casts_shadow
            {
                r.cast_shadow(base, item.mesh, dir, tb.z, &mut shadow);
            }
        }
        // Table samples hold `TABLE_KEY`, above every item triangle.
        let table_first = r.tris.len() as u32;
        let table_shade = fixed.table.as_ref();
        shadow.finish();
        let frame = Resolve {
            r: &r,
            info: &info,
            light: &lighting,
            table: table_shade,
            base: &fixed.base,
            spec: &fixed.spec,
            lit: &fixed.lit,
            table_first,
            mask: &shadow.counts,
            ss,
        }
        .frame(w, h, opts);
        self.depth = r.depth;
        self.tri_of = r.tri_of;
        self.verts = r.verts;
        self.tris = r.tris;
        self.proj = r.proj;
        self.shadow = shadow.counts;
        frame
    }
}
