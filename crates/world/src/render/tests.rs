//! Renderer tests: each pins one promised property and fails without it.

use super::shade::encode;
use super::*;

const RED: Material = Material {
    albedo: [0.8, 0.1, 0.1],
    pattern: Pattern::Plain,
    specular: 0.0,
    shininess: 16.0,
};

const GREY: Material = Material {
    albedo: [0.5, 0.5, 0.5],
    pattern: Pattern::Plain,
    specular: 0.0,
    shininess: 16.0,
};

/// Straight down from 1.2 m onto the origin; image up is world +Y.
fn top_camera(size: u32) -> Camera {
    Camera {
        eye: [0.0, 0.0, 1.2],
        target: [0.0, 0.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fovy_deg: 40.0,
        width: size,
        height: size,
    }
}

fn light() -> Light {
    Light {
        direction: [1.0, 0.0, -1.0],
        colour: [1.0, 1.0, 1.0],
        intensity: 0.8,
        ambient: 0.25,
    }
}

fn table() -> Table {
    Table {
        min: [-0.4, -0.4],
        max: [0.4, 0.4],
        z: 0.0,
        material: GREY,
        id: 100,
    }
}

fn opts(ss: u32) -> RenderOptions {
    RenderOptions {
        supersample: ss,
        shadows: false,
        noise_std: 0.0,
        noise_seed: 0,
        background: [0.05, 0.05, 0.1],
    }
}

fn item(mesh: &Mesh, at: [f32; 3], material: Material, id: u16) -> DrawItem<'_> {
    DrawItem {
        mesh,
        pose: Pose {
            rotation: [0.0, 0.0, 0.0, 1.0],
            translation: at,
        },
        material,
        id,
        casts_shadow: true,
    }
}

fn luma(f: &Frame, p: [f32; 2]) -> f32 {
    let c = f.pixel(p[0] as u32, p[1] as u32).expect("inside the image");
    c.iter().map(|&v| v as f32).sum::<f32>() / 3.0
}

/// A cluttered table: most mesh kinds and patterns, some rotated, noisy.
fn busy_scene(size: u32) -> (Camera, Vec<Mesh>, RenderOptions) {
    let meshes = vec![
        Mesh::cuboid([0.03, 0.03, 0.03]),
        Mesh::cylinder(0.03, 0.04, 16),
        Mesh::ring(0.04, 0.025, 0.01, 20),
        Mesh::bowl(0.06, 0.035, 0.05, 0.006, 20),
        Mesh::dumbbell(0.05, 0.008, 0.02, 0.012, 16),
        Mesh::towel([0.08, 0.05, 0.012], 3),
    ];
    let camera = Camera {
        eye: [0.05, -0.35, 0.9],
        target: [0.0, 0.0, 0.0],
        up: [0.0, 0.0, 1.0],
        fovy_deg: 45.0,
        width: size,
        height: size,
    };
    let o = RenderOptions {
        supersample: 2,
        shadows: true,
        noise_std: 2.0,
        noise_seed: 7,
        background: [0.05, 0.05, 0.06],
    };
    (camera, meshes, o)
}

fn busy_items(meshes: &[Mesh]) -> Vec<DrawItem<'_>> {
    let mats = [
        Material {
            albedo: [0.9, 0.9, 0.9],
            pattern: Pattern::Qr { seed: 3 },
            specular: 0.1,
            shininess: 20.0,
        },
        Material {
            albedo: [0.1, 0.3, 0.8],
            pattern: Pattern::Plain,
            specular: 0.5,
            shininess: 40.0,
        },
        Material {
            albedo: [0.8, 0.7, 0.1],
            pattern: Pattern::Plain,
            specular: 0.3,
            shininess: 30.0,
        },
        Material {
            albedo: [0.7, 0.2, 0.2],
            pattern: Pattern::Plain,
            specular: 0.6,
            shininess: 60.0,
        },
        Material {
            albedo: [0.2, 0.2, 0.22],
            pattern: Pattern::Plain,
            specular: 0.8,
            shininess: 80.0,
        },
        Material {
            albedo: [0.3, 0.6, 0.5],
            pattern: Pattern::TowelFolds,
            specular: 0.0,
            shininess: 1.0,
        },
        Material {
            albedo: [0.7, 0.8, 0.9],
            pattern: Pattern::Bubbles,
            specular: 0.4,
            shininess: 50.0,
        },
    ];
    let mut out = Vec::new();
    for k in 0..12 {
        let m = &meshes[k % meshes.len()];
        let (lo, _) = m.aabb();
        let ang = k as f32 * 0.9;
        let (s, c) = (0.5 * ang).sin_cos();
        let x = -0.25 + 0.17 * (k % 4) as f32;
        let y = -0.2 + 0.17 * (k / 4) as f32;
        out.push(DrawItem {
            mesh: m,
            pose: Pose {
                rotation: [0.0, 0.0, s, c],
                translation: [x, y, -lo[2]],
            },
            material: if k == 6 { mats[6] } else { mats[k % 6] },
            id: k as u16,
            casts_shadow: true,
        });
    }
    out
}

fn wood_table() -> Table {
    Table {
        min: [-0.45, -0.35],
        max: [0.45, 0.35],
        z: 0.0,
        material: Material {
            albedo: [0.45, 0.27, 0.13],
            pattern: Pattern::Wood,
            specular: 0.15,
            shininess: 30.0,
        },
        id: 200,
    }
}

#[test]
fn same_inputs_give_same_bytes_and_the_seed_moves_the_noise() {
    let (camera, meshes, o) = busy_scene(64);
    let items = busy_items(&meshes);
    let t = wood_table();
    let a = render(&camera, &light(), Some(&t), &items, &o);
    let b = render(&camera, &light(), Some(&t), &items, &o);
    assert_eq!(a, b);
    let c = render(
        &camera,
        &light(),
        Some(&t),
        &items,
        &RenderOptions { noise_seed: 8, ..o },
    );
    assert_ne!(a.rgb, c.rgb);
    assert_eq!(a.ids, c.ids);
    // Without noise the seed does nothing.
    let quiet = RenderOptions {
        noise_std: 0.0,
        ..o
    };
    let d = render(&camera, &light(), Some(&t), &items, &quiet);
    let e = render(
        &camera,
        &light(),
        Some(&t),
        &items,
        &RenderOptions {
            noise_seed: 99,
            ..quiet
        },
    );
    assert_eq!(d, e);
    assert_ne!(a.rgb, d.rgb);
    // The noise has about the requested spread.
    let diffs: Vec<f32> = a
        .rgb
        .iter()
        .zip(&d.rgb)
        .map(|(&x, &y)| x as f32 - y as f32)
        .collect();
    let var = diffs.iter().map(|d| d * d).sum::<f32>() / diffs.len() as f32;
    assert!((var.sqrt() - 2.0).abs() < 0.3, "noise std {}", var.sqrt());
}

#[test]
fn a_reused_renderer_matches_a_fresh_render() {
    let (camera, meshes, o) = busy_scene(48);
    let items = busy_items(&meshes);
    let t = wood_table();
    let mut r = Renderer::new();
    // A bigger, different frame first, so stale buffer contents would show.
    let big = Camera {
        width: 80,
        height: 60,
        ..camera
    };
    let first = r.render(
        &big,
        &light(),
        Some(&t),
        &items[..3],
        &RenderOptions {
            supersample: 3,
            ..o
        },
    );
    assert_eq!(
        first,
        render(
            &big,
            &light(),
            Some(&t),
            &items[..3],
            &RenderOptions {
                supersample: 3,
                ..o
            }
        )
    );
    let again = r.render(&camera, &light(), Some(&t), &items, &o);
    assert_eq!(again, render(&camera, &light(), Some(&t), &items, &o));
    let no_shadow = RenderOptions {
        shadows: false,
        ..o
    };
    assert_eq!(
        r.render(&camera, &light(), None, &items[4..], &no_shadow),
        render(&camera, &light(), None, &items[4..], &no_shadow)
    );
}

#[test]
fn a_cuboid_shows_at_its_projected_pixel_with_its_id() {
    // Eye 1 m above the origin, 90° fov, 64 px: a point (x, y, 0) lands at
    // pixel (32 + 32x, 32 − 32y).
    let camera = Camera {
        eye: [0.0, 0.0, 1.0],
        target: [0.0, 0.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fovy_deg: 90.0,
        width: 64,
        height: 64,
    };
    let cube = Mesh::cuboid([0.05, 0.05, 0.01]);
    let items = [item(&cube, [0.25, 0.25, 0.0], RED, 7)];
    let f = render(&camera, &light(), None, &items, &opts(1));
    assert_eq!(f.width, 64);
    assert_eq!(f.rgb.len(), 64 * 64 * 3);
    assert_eq!(f.id(40, 24), Some(7));
    let [r, g, b] = f.pixel(40, 24).unwrap();
    assert!(r > 150 && g < 100 && b < 100 && r > g + 80, "{r} {g} {b}");
    assert_eq!(camera.project([0.25, 0.25, 0.0]), Some([40.0, 24.0]));
    // Mirrored position: nothing there, background colour.
    assert_eq!(f.id(24, 40), Some(NO_ID));
    assert_eq!(f.id(23, 40), Some(NO_ID));
    let bg = encode(0.05).round() as u8;
    assert_eq!(f.pixel(24, 40), Some([bg, bg, encode(0.1).round() as u8]));
    // The cube is about 0.1 m · 32 px/m = 3.2 px wide.
    let n = f.ids.iter().filter(|&&i| i == 7).count();
    assert!((9..=20).contains(&n), "{n} pixels");
    // Ids are NO_ID wherever there is neither object nor table.
    assert_eq!(f.ids.iter().filter(|&&i| i != NO_ID && i != 7).count(), 0);
}

#[test]
fn the_table_fills_its_rectangle_and_background_shows_outside() {
    let camera = top_camera(64);
    let small = Table {
        min: [-0.1, -0.1],
        max: [0.1, 0.1],
        ..table()
    };
    let f = render(&camera, &light(), Some(&small), &[], &opts(2));
    assert_eq!(f.id(32, 32), Some(100));
    assert_eq!(f.id(1, 1), Some(NO_ID));
    assert!(luma(&f, [32.0, 32.0]) > luma(&f, [1.0, 1.0]) + 40.0);
    let [lx, ly] = camera.project([0.09, 0.0, 0.0]).unwrap();
    assert_eq!(f.id(lx as u32, ly as u32), Some(100));
    let [ox, oy] = camera.project([0.12, 0.0, 0.0]).unwrap();
    assert_eq!(f.id(ox as u32, oy as u32), Some(NO_ID));
}

#[test]
fn supersampling_blends_silhouettes_and_single_samples_do_not() {
    // A very flat, rotated box: only its top face and the table are visible,
    // each uniformly lit, and its edges cross pixels at all angles.
    let camera = top_camera(64);
    // Zero thickness: the side faces have no area and are never drawn.
    let slab = Mesh::cuboid([0.1, 0.07, 0.0]);
    let q = (0.3f32).sin_cos();
    let items = [DrawItem {
        pose: Pose {
            rotation: [0.0, 0.0, q.0, q.1],
            translation: [0.0, 0.0, 0.0005],
        },
        ..item(&slab, [0.0; 3], RED, 1)
    }];
    let t = Table {
        min: [-1.0, -1.0],
        max: [1.0, 1.0],
        ..table()
    };
    let one = render(&camera, &light(), Some(&t), &items, &opts(1));
    let obj = one.pixel(32, 32).unwrap();
    let tab = one.pixel(2, 2).unwrap();
    assert_ne!(obj, tab);
    for k in 0..64 * 64 {
        let p = [one.rgb[3 * k], one.rgb[3 * k + 1], one.rgb[3 * k + 2]];
        assert!(p == obj || p == tab, "pixel {k}: {p:?}");
    }
    let two = render(&camera, &light(), Some(&t), &items, &opts(2));
    let mixed = (0..64 * 64)
        .filter(|&k| {
            let p = [two.rgb[3 * k], two.rgb[3 * k + 1], two.rgb[3 * k + 2]];
            p != obj && p != tab
        })
        .count();
    assert!(mixed > 20, "{mixed} blended pixels");
    // Ids agree with the single-sample ones away from the edges.
    assert_eq!(two.id(32, 32), Some(1));
    assert_eq!(two.id(2, 2), Some(100));
}

/// Luma at the table point `p` for one cube resting at `cube_at`.
fn table_luma(p: [f32; 3], cube_z: f32, shadows: bool, casts: bool) -> f32 {
    let camera = top_camera(96);
    let cube = Mesh::cuboid([0.05, 0.05, 0.05]);
    let items = [DrawItem {
        casts_shadow: casts,
        ..item(&cube, [0.0, 0.0, cube_z], RED, 1)
    }];
    let o = RenderOptions { shadows, ..opts(2) };
    let f = render(&camera, &light(), Some(&table()), &items, &o);
    let px = camera.project(p).unwrap();
    assert_eq!(
        f.id(px[0] as u32, px[1] as u32),
        Some(100),
        "{p:?} is not table"
    );
    luma(&f, px)
}

#[test]
fn objects_cast_shadows_along_the_light() {
    // The light travels toward +X and down at 45°: a 10 cm cube at the origin
    // shades the table over x ∈ (0.05, 0.15).
    let in_shadow = [0.1, 0.0, 0.0];
    let lit = table_luma(in_shadow, 0.05, false, true);
    let dark = table_luma(in_shadow, 0.05, true, true);
    assert!(dark < lit - 20.0, "shadowed {dark} vs lit {lit}");
    // Against the light there is no shadow.
    let behind = [-0.1, 0.0, 0.0];
    assert_eq!(
        table_luma(behind, 0.05, true, true),
        table_luma(behind, 0.05, false, true)
    );
    // An item that does not cast shadows leaves the table lit.
    assert_eq!(table_luma(in_shadow, 0.05, true, false), lit);
}

#[test]
fn a_lifted_object_casts_an_offset_shadow() {
    // Lifted by 0.2 m the shadow moves 0.2 m along +X: to x ∈ (0.15, 0.35).
    let near = [0.1, 0.0, 0.0];
    let far = [0.3, 0.0, 0.0];
    let resting_near = table_luma(near, 0.05, true, true);
    let resting_far = table_luma(far, 0.05, true, true);
    let lifted_near = table_luma(near, 0.25, true, true);
    let lifted_far = table_luma(far, 0.25, true, true);
    assert!(resting_near < lifted_near - 20.0);
    assert!(lifted_far < resting_far - 20.0);
}

#[test]
fn qr_pattern_has_black_and_white_cells() {
    let camera = top_camera(128);
    let cube = Mesh::cuboid([0.12, 0.12, 0.12]);
    let white_qr = Material {
        albedo: [1.0, 1.0, 1.0],
        pattern: Pattern::Qr { seed: 5 },
        specular: 0.0,
        shininess: 1.0,
    };
    let items = [item(&cube, [0.0, 0.0, 0.12], white_qr, 1)];
    let bright = Light {
        direction: [0.0, 0.0, -1.0],
        ambient: 0.2,
        intensity: 0.9,
        ..light()
    };
    let f = render(&camera, &bright, Some(&table()), &items, &opts(2));
    let face: Vec<f32> = (0..128 * 128)
        .filter(|&k| f.ids[k] == 1)
        .map(|k| {
            f.rgb[3 * k..3 * k + 3]
                .iter()
                .map(|&v| v as f32)
                .sum::<f32>()
                / 3.0
        })
        .collect();
    assert!(face.len() > 1000);
    let black = face.iter().filter(|&&l| l < 50.0).count();
    let white = face.iter().filter(|&&l| l > 220.0).count();
    assert!(black > 100 && white > 100, "black {black} white {white}");
    // A different seed gives a different code.
    let other = [DrawItem {
        material: Material {
            pattern: Pattern::Qr { seed: 6 },
            ..white_qr
        },
        ..items[0]
    }];
    let g = render(&camera, &bright, Some(&table()), &other, &opts(2));
    assert_ne!(f.rgb, g.rgb);
}

#[test]
fn patterns_change_the_surface() {
    let camera = top_camera(96);
    let slab = Mesh::cuboid([0.15, 0.15, 0.01]);
    let render_with = |pattern| {
        let m = Material { pattern, ..GREY };
        let items = [item(&slab, [0.0, 0.0, 0.01], m, 1)];
        let f = render(&camera, &light(), None, &items, &opts(2));
        // The middle of the top face, clear of the edges.
        let l: Vec<f32> = (38..58)
            .flat_map(|y| (38..58).map(move |x| (x, y)))
            .map(|(x, y)| f.pixel(x, y).unwrap()[0] as f32)
            .collect();
        let mean = l.iter().sum::<f32>() / l.len() as f32;
        (l.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / l.len() as f32).sqrt()
    };
    let plain = render_with(Pattern::Plain);
    assert!(plain < 0.6, "plain varies: {plain}");
    for p in [Pattern::Bubbles, Pattern::TowelFolds, Pattern::Wood] {
        let s = render_with(p);
        assert!(s > 3.0, "{p:?} is flat: {s}");
    }
}

#[test]
fn triangles_behind_the_camera_are_clipped_not_fatal() {
    // A big quad through the camera's position: half of it is behind the eye.
    let camera = Camera {
        eye: [0.0, 0.0, 0.3],
        target: [0.0, 1.0, 0.3],
        up: [0.0, 0.0, 1.0],
        fovy_deg: 60.0,
        width: 32,
        height: 32,
    };
    let floor = Mesh {
        positions: vec![
            [-5.0, -5.0, 0.0],
            [5.0, -5.0, 0.0],
            [5.0, 5.0, 0.0],
            [-5.0, 5.0, 0.0],
        ],
        normals: vec![[0.0, 0.0, 1.0]; 4],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
    };
    let items = [item(&floor, [0.0; 3], RED, 3)];
    let f = render(&camera, &light(), None, &items, &opts(2));
    // The lower half of the image sees the floor, the upper half sky.
    assert_eq!(f.id(16, 30), Some(3));
    assert_eq!(f.id(16, 2), Some(NO_ID));
    // Same through the table path, with shadows from an object beside the eye.
    let t = Table {
        min: [-5.0, -5.0],
        max: [5.0, 5.0],
        ..table()
    };
    let cube = Mesh::cuboid([0.05, 0.05, 0.05]);
    let items = [item(&cube, [0.0, 0.6, 0.05], RED, 1)];
    let o = RenderOptions {
        shadows: true,
        ..opts(2)
    };
    let down = Camera {
        target: [0.0, 1.0, 0.0],
        ..camera
    };
    // A grazing light throws shadows metres long, past the guard band.
    let grazing = Light {
        direction: [1.0, 0.3, -0.05],
        ..light()
    };
    for l in [light(), grazing] {
        let g = render(&down, &l, Some(&t), &items, &o);
        assert_eq!(g.id(16, 20), Some(1));
        assert_eq!(g.id(2, 31), Some(100));
    }
}

#[test]
fn broken_geometry_is_skipped_without_panicking() {
    let camera = top_camera(32);
    let nan = f32::NAN;
    let inf = f32::INFINITY;
    let bad = Mesh {
        positions: vec![
            [nan, 0.0, 0.0],
            [0.1, 0.0, 0.0],
            [0.0, 0.1, 0.0],
            [1e30, 1e30, 0.0],
            [-1e30, 1e30, 0.0],
            [inf, -inf, 0.0],
            [0.0, 0.0, 1.2],
        ],
        normals: vec![[nan; 3]; 3],
        triangles: vec![
            [0, 1, 2],
            [3, 4, 5],
            [1, 2, 9],
            [3, 4, 1],
            [6, 1, 2],
            [1, 1, 1],
        ],
    };
    let cube = Mesh::cuboid([0.05; 3]);
    let mut items = vec![item(&bad, [0.0; 3], RED, 1)];
    items.push(DrawItem {
        pose: Pose {
            rotation: [nan, 0.0, 0.0, 1.0],
            translation: [0.0; 3],
        },
        ..item(&cube, [0.0; 3], RED, 2)
    });
    items.push(DrawItem {
        pose: Pose {
            rotation: [0.0; 4],
            translation: [0.0; 3],
        },
        ..item(&cube, [0.0; 3], RED, 3)
    });
    items.push(item(&cube, [nan, 0.0, 0.0], RED, 4));
    let o = RenderOptions {
        shadows: true,
        noise_std: nan,
        background: [nan, inf, -1.0],
        ..opts(3)
    };
    let f = render(&camera, &light(), Some(&table()), &items, &o);
    assert_eq!(f.rgb.len(), 32 * 32 * 3);
    // The NaN triangle is gone; none of the broken items shows.
    assert!(f.ids.iter().all(|&i| i == 100 || i == 1 || i == NO_ID));
    let (n1, _) = (f.ids.iter().filter(|&&i| i == 1).count(), 0);
    assert!(n1 < 32 * 32);
    // Degenerate cameras, lights and sizes.
    let weird = [
        Camera {
            eye: [0.0; 3],
            target: [0.0; 3],
            ..top_camera(8)
        },
        Camera {
            fovy_deg: nan,
            up: [nan; 3],
            ..top_camera(8)
        },
        Camera {
            up: [0.0, 0.0, 1.0],
            fovy_deg: 0.0,
            ..top_camera(8)
        },
        Camera {
            width: 0,
            ..top_camera(8)
        },
        Camera {
            width: 1,
            height: 3,
            ..top_camera(8)
        },
    ];
    let dark = Light {
        direction: [0.0; 3],
        colour: [nan; 3],
        intensity: -1.0,
        ambient: inf,
    };
    for c in &weird {
        for l in [&light(), &dark] {
            let f = render(c, l, Some(&table()), &items, &o);
            assert_eq!(f.rgb.len(), 3 * (c.width * c.height) as usize);
            assert_eq!(f.ids.len(), (c.width * c.height) as usize);
        }
    }
    let huge_ss = RenderOptions {
        supersample: 1000,
        ..opts(0)
    };
    let f = render(&top_camera(8), &light(), Some(&table()), &[], &huge_ss);
    assert_eq!(f.ids.len(), 64);
}

#[test]
fn the_top_down_camera_with_z_up_uses_world_y_as_image_up() {
    let camera = Camera {
        up: [0.0, 0.0, 1.0],
        ..top_camera(64)
    };
    let p = camera.project([0.0, 0.1, 0.0]).unwrap();
    assert!((p[0] - 32.0).abs() < 1e-3 && p[1] < 32.0);
    let q = camera.project([0.1, 0.0, 0.0]).unwrap();
    assert!(q[0] > 32.0 && (q[1] - 32.0).abs() < 1e-3);
    assert_eq!(camera.project([0.0, 0.0, 2.0]), None);
}

#[test]
fn nearer_surfaces_hide_farther_ones() {
    let camera = top_camera(64);
    let big = Mesh::cuboid([0.1, 0.1, 0.02]);
    let small = Mesh::cuboid([0.03, 0.03, 0.03]);
    // Drawn in both orders: depth, not order, decides.
    for flip in [false, true] {
        let mut items = vec![
            item(&big, [0.0, 0.0, 0.02], GREY, 1),
            item(&small, [0.0, 0.0, 0.07], RED, 2),
        ];
        if flip {
            items.reverse();
        }
        let f = render(&camera, &light(), Some(&table()), &items, &opts(2));
        assert_eq!(f.id(32, 32), Some(2));
        let [x, y] = camera.project([0.07, 0.07, 0.04]).unwrap();
        assert_eq!(f.id(x as u32, y as u32), Some(1));
    }
}

#[test]
fn shared_edges_leave_no_cracks() {
    // A fan of thin triangles around a centre, all the same colour, over a
    // black background: any crack or double blend would show as a pixel
    // different from the fan's colour.
    let n = 37;
    let mut m = Mesh {
        positions: vec![[0.0, 0.0, 0.0]],
        normals: vec![[0.0, 0.0, 1.0]],
        triangles: Vec::new(),
    };
    for i in 0..n {
        let a = i as f32 / n as f32 * std::f32::consts::TAU;
        m.positions.push([0.3 * a.cos(), 0.3 * a.sin(), 0.0]);
        m.normals.push([0.0, 0.0, 1.0]);
        m.triangles.push([0, 1 + i, 1 + (i + 1) % n]);
    }
    let camera = top_camera(64);
    let f = render(
        &camera,
        &light(),
        None,
        &[item(&m, [0.0; 3], RED, 1)],
        &opts(1),
    );
    let centre = f.pixel(32, 32).unwrap();
    for y in 16..48 {
        for x in 16..48 {
            let [px, py] = [x as f32 + 0.5 - 32.0, y as f32 + 0.5 - 32.0];
            // Well inside the fan's inscribed circle (radius ≈ 0.3 m ≈ 35 px).
            if px.hypot(py) < 20.0 {
                assert_eq!(f.pixel(x, y), Some(centre), "crack at {x},{y}");
                assert_eq!(f.id(x, y), Some(1));
            }
        }
    }
}

#[test]
fn a_renderer_recomputes_what_it_caches_when_any_input_changes() {
    // The renderer keeps what depends only on camera, light, table and
    // supersampling between calls: every change, however small, must show.
    let (camera, meshes, o) = busy_scene(40);
    let items = busy_items(&meshes);
    let t = wood_table();
    let nudge = |x: f32| f32::from_bits(x.to_bits() + 1);
    let mut tinted = t;
    tinted.material.albedo[1] = nudge(tinted.material.albedo[1]);
    let mut moved = camera;
    moved.eye[0] += 0.01;
    let mut dimmer = light();
    dimmer.ambient = nudge(dimmer.ambient);
    let mut zero = camera;
    zero.target[0] = -0.0;
    let cases: [(Camera, Light, Option<Table>, u32); 8] = [
        (camera, light(), Some(t), 2),
        (camera, light(), Some(tinted), 2),
        (moved, light(), Some(t), 2),
        (camera, dimmer, Some(t), 2),
        (camera, light(), None, 2),
        (camera, light(), Some(t), 1),
        (zero, light(), Some(t), 2),
        (camera, light(), Some(t), 2),
    ];
    let mut r = Renderer::new();
    for (k, (c, l, tb, ss)) in cases.iter().enumerate() {
        let opts = RenderOptions {
            supersample: *ss,
            noise_seed: k as u64,
            ..o
        };
        let got = r.render(c, l, tb.as_ref(), &items, &opts);
        assert_eq!(got, render(c, l, tb.as_ref(), &items, &opts), "case {k}");
    }
    // The nudged inputs really are different scenes.
    let quiet = RenderOptions {
        noise_std: 0.0,
        ..o
    };
    let a = r.render(&camera, &light(), Some(&t), &items, &quiet);
    let b = r.render(&moved, &light(), Some(&t), &items, &quiet);
    assert_ne!(a.rgb, b.rgb);
    assert_eq!(a, render(&camera, &light(), Some(&t), &items, &quiet));
}

/// The benchmark's scene (`benches/sim.rs`), rendered `n` times at `size`²;
/// returns an FNV-1a hash of every frame's bytes and ids.
fn bench_scene_hash(size: u32, n: usize) -> u64 {
    let spec = crate::SceneSpec::for_task(
        asor_proto::TaskSpec::PAPER[0],
        crate::Clutter::exactly(3),
        11,
    )
    .expect("scene");
    let mut sim = crate::Sim::new(&spec, crate::SimConfig::default());
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for _ in 0..n {
        let f = std::hint::black_box(sim.render(size));
        for b in f
            .rgb
            .iter()
            .copied()
            .chain(f.ids.iter().flat_map(|i| i.to_le_bytes()))
        {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// Instruction-count probes for callgrind (`--toggle-collect` on
/// `Renderer::render`): twenty frames of the benchmark scene. They print
/// the frames' hash, to compare outputs across changes.
#[test]
#[ignore]
fn probe_bench_scene_64() {
    println!("hash64 {:016x}", bench_scene_hash(64, 20));
}

#[test]
#[ignore]
fn probe_bench_scene_128() {
    println!("hash128 {:016x}", bench_scene_hash(128, 20));
}
