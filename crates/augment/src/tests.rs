//! Tests of the sources, the sampler and the live augmentor on generated
//! data (see [`crate::fixture`]).

use std::path::Path;

use asor_data::{DatasetKind, DatasetWriter, ManifestHeader};
use asor_proto::TaskSpec;
use asor_world::Rng;
use image::{GrayImage, RgbImage};

use crate::fixture::{self, TASKS, TempDir};
use crate::layout::{LayoutRules, draw_layout, draw_once, paste_layout};
use crate::sources::{
    CUTOUTS_DIR, DEMOS_DIR, EMPTY_DIR, REAL_CLUTTER_CLEAN_DIR, REAL_CLUTTER_DIR, task_object,
};
use crate::*;

const SIZE: u32 = 32;

fn sources() -> Sources {
    Sources::open(&fixture::shared(SIZE)).unwrap()
}

fn cfg() -> SamplerConfig {
    SamplerConfig {
        size: SIZE,
        seqs: 3,
        seq_len: 4,
        step_size: 5,
        distractors: (1, 2),
        clutter_eac: (1, 2),
        jitter_px: 2,
    }
}

fn sampler(cfg: SamplerConfig, seed: u64) -> Sampler {
    Sampler::new(sources(), cfg, seed).unwrap()
}

fn slice(v: &[f32], e: usize, size: u32) -> &[f32] {
    let len = 3 * (size * size) as usize;
    &v[e * len..(e + 1) * len]
}

fn pre() -> Preprocess {
    Preprocess { size: SIZE }
}

fn blank_mask(s: &Sources, layout: &Layout) -> GrayImage {
    let n = s.image_size();
    paste_layout(&mut RgbImage::new(n, n), s.cutouts(), layout)
}

#[test]
fn fixture_opens_and_targets_are_rebuilt_exactly() {
    let s = sources();
    assert_eq!(s.image_size(), SIZE);
    assert_eq!(s.tasks(), TASKS.to_vec());
    assert_eq!(
        s.episode_count(),
        fixture::EPISODES * TASKS.len(),
        "all episodes"
    );
    for i in 0..s.episode_count() {
        let t = s.episode_target(i).unwrap();
        assert_eq!(t.source, MaskSource::Rebuilt, "episode {i}");
        assert!(
            t.frame0_identical,
            "episode {i}: render differs from frame 0"
        );
        assert!(t.mask.count > 3, "episode {i}: target hardly visible");
    }
    assert!(s.episode_target(s.episode_count()).is_none());
}

#[test]
fn fallback_scenes_when_the_seed_does_not_rebuild() {
    let s = sources();
    let mut meta = s.episode(0).unwrap().meta().clone();
    let (_, src) = crate::sources::episode_scene(&meta);
    assert_eq!(src, MaskSource::Rebuilt);
    meta.seed ^= 1;
    let (spec, src) = crate::sources::episode_scene(&meta);
    assert_eq!(src, MaskSource::Recorded, "extra.scene is used");
    assert_eq!(spec.objects[0].x, meta.objects[0].x);
    meta.extra = serde_json::Value::Null;
    let (spec, src) = crate::sources::episode_scene(&meta);
    assert_eq!(src, MaskSource::Projected);
    assert_eq!(spec.target, Some(0));
    assert_eq!(spec.objects.len(), meta.objects.len());
    assert_eq!(spec.objects[0].y, meta.objects[0].y);
}

#[test]
fn batch_shapes_labels_and_value_range() {
    let s = sampler(cfg(), 7);
    let b = s.batch(0).unwrap();
    let n = 12;
    let len = n * 3 * (SIZE * SIZE) as usize;
    for v in [&b.d, &b.da, &b.ea, &b.eac, &b.rc] {
        assert_eq!(v.len(), len);
        assert!(v.iter().all(|x| x.is_finite() && (-1.0..=1.0).contains(x)));
    }
    assert_eq!(b.len(), n);
    for v in [
        b.rc_valid.len(),
        b.joints.len(),
        b.episode.len(),
        b.frame_index.len(),
        b.info.len(),
    ] {
        assert_eq!(v, n);
    }
    assert_eq!(b.da_layouts.len(), 3);
    for e in 0..n {
        let (seq, f) = (e / 4, e % 4);
        let first = seq * 4;
        assert_eq!(b.tasks[e], b.tasks[first]);
        assert_eq!(b.episode[e], b.episode[first]);
        assert_eq!(b.frame_index[e], b.frame_index[first] + 5 * f);
        assert_eq!(b.info[e].demo_shift, b.info[first].demo_shift);
        let ep = s.sources().episode(b.episode[e]).unwrap();
        assert_eq!(ep.meta().task, b.tasks[e]);
        // Labels are the demo row's, untouched.
        assert_eq!(b.joints[e], ep.steps()[b.frame_index[e]].targets());
        // O_D is the preprocessed demo frame.
        let frame = ep.frame(b.frame_index[e]).unwrap();
        assert_eq!(
            slice(&b.d, e, SIZE),
            pre().chw(&frame, b.info[e].demo_shift)
        );
        let (dx, dy) = b.info[e].demo_shift;
        assert!(dx.abs() <= 2 && dy.abs() <= 2);
    }
}

#[test]
fn batches_are_deterministic_and_differ_by_index_and_seed() {
    let a = sampler(cfg(), 7);
    let b = sampler(cfg(), 7);
    let a5 = a.batch(5).unwrap();
    let _ = b.batch(9).unwrap();
    assert_eq!(
        a5,
        b.batch(5).unwrap(),
        "same index, same batch, in any order"
    );
    assert_eq!(a5, a.batch(5).unwrap());
    let a6 = a.batch(6).unwrap();
    assert_ne!(a5.d, a6.d);
    assert_ne!(a5.ea, a6.ea);
    let c5 = sampler(cfg(), 8).batch(5).unwrap();
    assert_ne!(a5.ea, c5.ea, "another seed, another batch");
    // u64::MAX works too.
    assert_eq!(a.batch(u64::MAX).unwrap().len(), 12);
}

#[test]
fn tasks_are_balanced_across_sequences() {
    let one = SamplerConfig { seqs: 1, ..cfg() };
    let s = sampler(one, 3);
    for pair in 0..8u64 {
        let t0 = s.batch(2 * pair).unwrap().tasks[0];
        let t1 = s.batch(2 * pair + 1).unwrap().tasks[0];
        assert_ne!(
            t0,
            t1,
            "sequences {}, {} hold both tasks",
            2 * pair,
            2 * pair + 1
        );
    }
    let s = sampler(SamplerConfig { seqs: 2, ..cfg() }, 3);
    for i in 0..6 {
        let b = s.batch(i).unwrap();
        assert_ne!(b.tasks[0], b.tasks[4], "batch {i}");
    }
}

#[test]
fn da_has_the_same_layout_on_every_frame_of_a_sequence() {
    let s = sampler(cfg(), 11);
    let src = s.sources();
    let mut pasted_somewhere = 0;
    for index in 0..4 {
        let b = s.batch(index).unwrap();
        for seq in 0..3 {
            let layout = &b.da_layouts[seq];
            let es: Vec<usize> = (seq * 4..seq * 4 + 4).collect();
            // Exact reproduction: frame + layout, then the sequence's shift.
            for &e in &es {
                let ep = src.episode(b.episode[e]).unwrap();
                let mut f = ep.frame(b.frame_index[e]).unwrap();
                paste_layout(&mut f, src.cutouts(), layout);
                assert_eq!(slice(&b.da, e, SIZE), pre().chw(&f, b.info[e].demo_shift));
            }
            // And from the tensors alone: wherever any frame's O_DA differs
            // from its O_D, all frames hold the same (pasted) values.
            let plane = (SIZE * SIZE) as usize;
            let mut changed = 0;
            for p in 0..3 * plane {
                if es
                    .iter()
                    .any(|&e| slice(&b.da, e, SIZE)[p] != slice(&b.d, e, SIZE)[p])
                {
                    changed += 1;
                    let v = slice(&b.da, es[0], SIZE)[p];
                    for &e in &es {
                        assert_eq!(
                            slice(&b.da, e, SIZE)[p],
                            v,
                            "batch {index} seq {seq} value {p}"
                        );
                    }
                }
            }
            if !layout.is_empty() {
                // (A small cut-out at the frame's edge can be shifted out.)
                pasted_somewhere += usize::from(changed > 0);
            } else {
                assert_eq!(changed, 0);
            }
        }
    }
    assert!(pasted_somewhere >= 10, "{pasted_somewhere}");
}

#[test]
fn distractors_are_never_the_target_and_use_distinct_cells() {
    let s = sampler(cfg(), 5);
    let mut counts = [0usize; 3];
    for index in 0..10 {
        let b = s.batch(index).unwrap();
        for e in 0..b.len() {
            let target = task_object(&b.tasks[e]);
            let info = &b.info[e];
            assert_eq!(info.ea_target.object(), target);
            let da = &b.da_layouts[e / 4];
            for l in [da, &info.eac_layout] {
                assert!(l.len() <= 2);
                let mut objs: Vec<_> = l.items.iter().map(|i| i.object()).collect();
                assert!(!objs.contains(&target), "a distractor is the target");
                objs.dedup();
                assert_eq!(objs.len(), l.len(), "distinct objects");
                let cells: Vec<u8> = l.items.iter().map(|i| i.cell).collect();
                assert!(cells.iter().all(|c| (1..=16).contains(c)));
                assert!(cells.len() < 2 || cells[0] != cells[1]);
            }
            assert!(
                !info
                    .eac_layout
                    .items
                    .iter()
                    .any(|i| i.cell == info.ea_target.cell)
            );
            counts[info.eac_layout.len()] += 1;
        }
    }
    assert!(
        counts[1] > 20 && counts[2] > 20,
        "both counts drawn: {counts:?}"
    );
}

#[test]
fn layouts_never_hide_more_than_half_of_the_target() {
    let s = sampler(cfg(), 13);
    let src = s.sources();
    for index in 0..10 {
        let b = s.batch(index).unwrap();
        for seq in 0..3 {
            let t = &src.episode_target(b.episode[seq * 4]).unwrap().mask;
            let cover = blank_mask(src, &b.da_layouts[seq]);
            assert!(t.allows(&cover), "O_DA batch {index} seq {seq}");
        }
        for info in &b.info {
            let tm = TargetMask::from_gray(&blank_mask(
                src,
                &Layout {
                    items: vec![info.ea_target],
                },
            ));
            assert!(tm.count > 0);
            assert!(
                tm.allows(&blank_mask(src, &info.eac_layout)),
                "O_EAC batch {index}"
            );
        }
    }
}

#[test]
fn a_layout_that_covers_the_target_is_rejected() {
    let src = sources();
    let lib = src.cutouts();
    let objects: Vec<_> = lib
        .objects()
        .into_iter()
        .filter(|&o| o != task_object(&TASKS[0]))
        .collect();
    let mut rejected = 0;
    for seed in 0..20u64 {
        let rng = Rng::new(seed);
        let free: Vec<u8> = (1..=16).collect();
        // The naive first draw ...
        let naive = draw_once(&mut rng.clone(), 2, &objects, &free);
        // ... is exactly where the target is: it would hide all of it.
        let target = TargetMask::from_gray(&blank_mask(&src, &naive));
        assert!(target.count > 0);
        assert!(!target.allows(&blank_mask(&src, &naive)));
        let rules = LayoutRules {
            objects: &objects,
            taken_cells: &[],
            target: Some(&target),
            frame_size: (SIZE, SIZE),
        };
        // Without the rule the same stream gives the naive layout.
        let unchecked = draw_layout(
            &mut rng.clone(),
            lib,
            2,
            &LayoutRules {
                target: None,
                ..rules
            },
        );
        assert_eq!(unchecked, naive);
        let got = draw_layout(&mut rng.clone(), lib, 2, &rules);
        assert_ne!(got, naive);
        assert!(target.allows(&blank_mask(&src, &got)), "seed {seed}");
        rejected += 1;
    }
    assert_eq!(rejected, 20);

    // A target no object can avoid: with cut-outs as big as the frame,
    // every placement hides the pixel (24, 24), so the count falls to none.
    let t = TempDir::new("big-cutouts");
    let dir = t.path().join("lib");
    let mut w = asor_data::CutoutWriter::create(
        &dir,
        ManifestHeader::new(DatasetKind::Cutouts, SIZE, SIZE),
    )
    .unwrap();
    let big: Vec<_> = objects[..3].to_vec();
    for &(shape, colour) in &big {
        for cell in 1..=16u8 {
            w.add(&asor_data::Cutout {
                shape,
                colour,
                cell,
                rgba: image::RgbaImage::from_pixel(SIZE, SIZE, image::Rgba([9, 9, 9, 255])),
                offset: (0, 0),
                frame_size: (SIZE, SIZE),
            })
            .unwrap();
        }
    }
    w.finish().unwrap();
    let biglib = asor_data::CutoutLibrary::open(&dir).unwrap();
    let mut px = vec![false; (SIZE * SIZE) as usize];
    px[(24 * SIZE + 24) as usize] = true;
    let dot = TargetMask::new(SIZE, SIZE, px);
    let rules = LayoutRules {
        objects: &big,
        taken_cells: &[],
        target: Some(&dot),
        frame_size: (SIZE, SIZE),
    };
    for seed in 0..5 {
        let naive = draw_layout(
            &mut Rng::new(seed),
            &biglib,
            2,
            &LayoutRules {
                target: None,
                ..rules
            },
        );
        assert_eq!(naive.len(), 2);
        let mut scratch = RgbImage::new(SIZE, SIZE);
        assert!(!dot.allows(&paste_layout(&mut scratch, &biglib, &naive)));
        let got = draw_layout(&mut Rng::new(seed), &biglib, 2, &rules);
        assert!(got.is_empty(), "seed {seed}: {got:?}");
    }
    // A frame-sized target is hidden by no small layout.
    let all = TargetMask::new(SIZE, SIZE, vec![true; (SIZE * SIZE) as usize]);
    let rules = LayoutRules {
        objects: &objects,
        taken_cells: &[],
        target: Some(&all),
        frame_size: (SIZE, SIZE),
    };
    assert_eq!(draw_layout(&mut Rng::new(1), lib, 2, &rules).len(), 2);
}

#[test]
fn ea_differs_from_the_empty_still_only_where_the_target_was_pasted() {
    let s = sampler(cfg(), 17);
    let src = s.sources();
    for index in 0..3 {
        let b = s.batch(index).unwrap();
        for e in 0..b.len() {
            let info = &b.info[e];
            let still = src.empty().frame(info.empty_index).unwrap();
            let empty = pre().chw(&still, info.ea_shift);
            let mut img = still.clone();
            let mask = paste_layout(
                &mut img,
                src.cutouts(),
                &Layout {
                    items: vec![info.ea_target],
                },
            );
            assert_eq!(slice(&b.ea, e, SIZE), pre().chw(&img, info.ea_shift));
            let ea = slice(&b.ea, e, SIZE);
            let (dx, dy) = info.ea_shift;
            let plane = (SIZE * SIZE) as usize;
            let mut differs = 0;
            for p in 0..3 * plane {
                if ea[p] != empty[p] {
                    differs += 1;
                    let q = p % plane;
                    let (x, y) = ((q as u32 % SIZE) as i32 - dx, (q as u32 / SIZE) as i32 - dy);
                    assert!(
                        mask.get_pixel(x as u32, y as u32)[0] == 255,
                        "changed outside the target"
                    );
                }
            }
            assert!(differs > 0, "the target changes the image");
            // O_EAC = O_EA + its layout, same shift.
            paste_layout(&mut img, src.cutouts(), &info.eac_layout);
            assert_eq!(slice(&b.eac, e, SIZE), pre().chw(&img, info.ea_shift));
        }
    }
}

#[test]
fn rc_twins_are_the_stills_clean_twins_under_the_same_shift() {
    let s = sampler(cfg(), 23);
    let src = s.sources();
    assert!(src.has_clean_twins());
    let twins =
        asor_data::StillSet::open(fixture::shared(SIZE).join(REAL_CLUTTER_CLEAN_DIR)).unwrap();
    let mut seen = 0;
    for index in 0..4 {
        let b = s.batch(index).unwrap();
        assert_eq!(b.rc_twin.len(), b.rc.len());
        for e in 0..b.len() {
            match b.info[e].rc_index {
                Some(i) => {
                    let img = twins.frame(i).unwrap();
                    assert_eq!(
                        slice(&b.rc_twin, e, SIZE),
                        pre().chw(&img, b.info[e].rc_shift)
                    );
                    assert_ne!(slice(&b.rc_twin, e, SIZE), slice(&b.rc, e, SIZE));
                    seen += 1;
                }
                None => assert_eq!(slice(&b.rc_twin, e, SIZE), slice(&b.ea, e, SIZE)),
            }
        }
    }
    assert!(seen > 0);
}

#[test]
fn clean_twins_must_match_the_real_clutter_set() {
    let t = TempDir::new("twins");
    let base = fixture::shared(SIZE);
    // One twin short.
    let dir = t.path().join("short");
    fixture::copy_tree(&base, &dir);
    std::fs::remove_dir_all(dir.join(REAL_CLUTTER_CLEAN_DIR)).unwrap();
    let scratch = t.path().join("scratch");
    fixture::write_real_clutter(
        &scratch,
        Some(&dir.join(REAL_CLUTTER_CLEAN_DIR)),
        SIZE,
        &TASKS[..1],
        fixture::STILLS - 1,
    );
    let msg = Sources::open(&dir).unwrap_err().to_string();
    assert!(msg.contains("clean twins for"), "{msg}");
    // Without the directory the sources open, without twins.
    std::fs::remove_dir_all(dir.join(REAL_CLUTTER_CLEAN_DIR)).unwrap();
    let s = Sources::open(&dir).unwrap();
    assert!(!s.has_clean_twins());
    assert!(s.clean_twin_frame(0).is_err());
    let b = Sampler::new(s, cfg(), 1).unwrap().batch(0).unwrap();
    assert!(b.rc_twin.is_empty());
}

#[test]
fn rc_holds_the_target_or_is_marked_invalid() {
    let s = sampler(cfg(), 19);
    let src = s.sources();
    let rc = src.real_clutter().unwrap();
    let mut valid = 0;
    for index in 0..6 {
        let b = s.batch(index).unwrap();
        for e in 0..b.len() {
            let target = task_object(&b.tasks[e]);
            match b.info[e].rc_index {
                Some(i) => {
                    assert!(b.rc_valid[e]);
                    let l = rc.label(i).unwrap();
                    let has = l.task.is_some_and(|t| task_object(&t) == target)
                        || l.objects.iter().any(|o| (o.shape, o.colour) == target);
                    assert!(has, "O_RC still {i} lacks the target");
                    let img = rc.frame(i).unwrap();
                    assert_eq!(slice(&b.rc, e, SIZE), pre().chw(&img, b.info[e].rc_shift));
                    valid += 1;
                }
                None => {
                    assert!(!b.rc_valid[e]);
                    assert_eq!(slice(&b.rc, e, SIZE), slice(&b.eac, e, SIZE));
                }
            }
            if b.tasks[e] == TASKS[0] {
                assert!(b.rc_valid[e], "every O_RC still is for {}", TASKS[0]);
            }
        }
    }
    assert!(valid > 0);
    // Without an O_RC set every element repeats O_EAC.
    let dir = fixture::shared(SIZE);
    let parts = Sources::open_parts(
        &[&dir.join(DEMOS_DIR)],
        &dir.join(EMPTY_DIR),
        &dir.join(CUTOUTS_DIR),
        None,
    )
    .unwrap();
    let b = Sampler::new(parts, cfg(), 19).unwrap().batch(0).unwrap();
    assert!(b.rc_valid.iter().all(|v| !v));
    assert_eq!(b.rc, b.eac);
}

#[test]
fn other_model_sizes_resize() {
    let s = sampler(
        SamplerConfig {
            size: 48,
            jitter_px: 2,
            ..cfg()
        },
        1,
    );
    let b = s.batch(0).unwrap();
    assert_eq!(b.d.len(), 12 * 3 * 48 * 48);
    assert!(
        b.da.iter()
            .all(|x| x.is_finite() && (-1.0..=1.0).contains(x))
    );
}

fn open_err(dir: &Path) -> String {
    match Sources::open(dir) {
        Ok(_) => panic!("{} opened", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn clear_errors_for_bad_sources() {
    let t = TempDir::new("errors");
    let base = fixture::shared(SIZE);

    let nowhere = t.path().join("nowhere");
    let msg = open_err(&nowhere);
    assert!(
        msg.contains("nowhere") && msg.contains("does not exist"),
        "{msg}"
    );

    let dir = t.path().join("no-empty");
    fixture::copy_tree(&base, &dir);
    std::fs::remove_dir_all(dir.join(EMPTY_DIR)).unwrap();
    let msg = open_err(&dir);
    assert!(
        msg.contains("empty-table") && msg.contains("no-empty/empty"),
        "{msg}"
    );

    // Another image size than the demos'.
    let dir = t.path().join("sizes");
    fixture::copy_tree(&base, &dir);
    std::fs::remove_dir_all(dir.join(REAL_CLUTTER_DIR)).unwrap();
    fixture::write_real_clutter(&dir.join(REAL_CLUTTER_DIR), None, 16, &TASKS, 1);
    let msg = open_err(&dir);
    assert!(
        msg.contains("sizes/real-clutter") && msg.contains("16x16") && msg.contains("32x32"),
        "{msg}"
    );

    // A demo set without episodes.
    let dir = t.path().join("no-episodes");
    fixture::copy_tree(&base, &dir);
    std::fs::remove_dir_all(dir.join(DEMOS_DIR)).unwrap();
    DatasetWriter::create(
        dir.join(DEMOS_DIR),
        ManifestHeader::new(DatasetKind::Demos, SIZE, SIZE),
    )
    .unwrap();
    let msg = open_err(&dir);
    assert!(
        msg.contains("no episodes") && msg.contains("no-episodes/demos-clean"),
        "{msg}"
    );

    // A cut-out library without the target object; one with a cell missing.
    let dir = t.path().join("cutouts");
    fixture::copy_tree(&base, &dir);
    let index = dir.join(CUTOUTS_DIR).join("cutouts.json");
    let text = std::fs::read_to_string(&index).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let list = json["cutouts"].as_array_mut().unwrap();
    list.retain(|c| c["shape"] != "bowl");
    std::fs::write(&index, serde_json::to_string(&json).unwrap()).unwrap();
    let msg = open_err(&dir);
    assert!(
        msg.contains("unknown task") && msg.contains("red bowl") && msg.contains("cutouts"),
        "{msg}"
    );
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["cutouts"]
        .as_array_mut()
        .unwrap()
        .retain(|c| !(c["shape"] == "ring" && c["cell"] == 7));
    std::fs::write(&index, serde_json::to_string(&json).unwrap()).unwrap();
    let msg = open_err(&dir);
    assert!(msg.contains("blue ring") && msg.contains("[7]"), "{msg}");

    assert!(matches!(
        Sources::open_parts(&[], &base, &base, None),
        Err(AugmentError::NoDemos)
    ));
}

#[test]
fn sampler_rejects_configs_that_do_not_fit() {
    let bad = |c: SamplerConfig| match Sampler::new(sources(), c, 0) {
        Ok(_) => panic!("{c:?} accepted"),
        Err(e) => e.to_string(),
    };
    let msg = bad(SamplerConfig {
        seq_len: 6,
        ..cfg()
    });
    assert!(
        msg.contains("no episode of") && msg.contains("26 rows"),
        "{msg}"
    );
    assert!(
        bad(SamplerConfig {
            distractors: (2, 1),
            ..cfg()
        })
        .contains("empty")
    );
    assert!(
        bad(SamplerConfig {
            jitter_px: 32,
            ..cfg()
        })
        .contains("jitter_px")
    );
    assert!(bad(SamplerConfig { seqs: 0, ..cfg() }).contains("positive"));
    assert!(
        bad(SamplerConfig {
            clutter_eac: (1, 8),
            ..cfg()
        })
        .contains("other objects")
    );
    // The longest sequence that fits is accepted: 21 frames = 5 rows 5 apart.
    Sampler::new(
        sources(),
        SamplerConfig {
            seq_len: 5,
            ..cfg()
        },
        0,
    )
    .unwrap();
}

#[test]
fn live_clutter_keeps_its_layout_and_avoids_the_target() {
    let src = sources();
    let lib = src.cutouts().clone();
    let mut live = LiveClutter::new(lib, (1, 2), 4);
    let still = src.empty().frame(0).unwrap();
    let mut f = still.clone();
    live.apply(&mut f);
    assert_eq!(f, still, "no layout before new_layout");
    let task: TaskSpec = TASKS[0];
    let mut layouts = Vec::new();
    for _ in 0..30 {
        live.new_layout(Some(task));
        let l = live.layout().clone();
        assert!((1..=2).contains(&l.len()));
        assert!(l.items.iter().all(|i| i.object() != task_object(&task)));
        let (mut a, mut b) = (still.clone(), still.clone());
        live.apply(&mut a);
        live.apply(&mut b);
        assert_eq!(a, b, "same layout, same frame");
        assert_ne!(a, still);
        layouts.push(l);
    }
    layouts.dedup();
    assert!(layouts.len() > 20, "layouts change");
    // Frames of another size get resized cut-outs at the scaled grid.
    let big = image::imageops::resize(&still, 64, 64, image::imageops::FilterType::Triangle);
    let mut g = big.clone();
    let mask = live.apply_mask(&mut g);
    let pasted = mask.iter().filter(|&&v| v == 255).count();
    let mut h = still.clone();
    let small = live
        .apply_mask(&mut h)
        .iter()
        .filter(|&&v| v == 255)
        .count();
    assert!(
        pasted > 2 * small,
        "about 4x the pixels: {pasted} vs {small}"
    );
}

/// Batch build time of the CPU configuration (size 64, 2 sequences × 4
/// frames, step 5) on a 64² fixture. Prints; fails only if absurdly slow.
#[test]
fn batch_build_time_cpu_config() {
    let dir = fixture::shared(64);
    let s = Sampler::new(Sources::open(&dir).unwrap(), SamplerConfig::cpu(), 1).unwrap();
    // Warm the per-episode target masks (one render each) first.
    let t0 = std::time::Instant::now();
    for i in 0..s.sources().episode_count() {
        s.sources().episode_target(i);
    }
    let warm = t0.elapsed();
    // On-CPU time of this thread (Linux), so a loaded machine does not
    // inflate the figure.
    let cpu_ns = || -> Option<u64> {
        std::fs::read_to_string("/proc/thread-self/schedstat")
            .ok()?
            .split_whitespace()
            .next()?
            .parse()
            .ok()
    };
    let n = 20;
    let (t, c) = (std::time::Instant::now(), cpu_ns());
    for i in 0..n {
        s.batch(i).unwrap();
    }
    let per = t.elapsed() / n as u32;
    let cpu = match (c, cpu_ns()) {
        (Some(a), Some(b)) => format!("{:.2} ms", (b - a) as f64 / 1e6 / n as f64),
        _ => "?".into(),
    };
    println!(
        "asor-augment: CPU config batch (64², 2×4, step 5): {:.2} ms wall, {cpu} on CPU per batch; \
         target masks {:.1} ms per episode",
        per.as_secs_f64() * 1e3,
        warm.as_secs_f64() * 1e3 / s.sources().episode_count() as f64
    );
    assert!(per.as_secs_f64() < 2.0);
}

#[test]
fn cluttered_demo_scenes_are_rebuilt_from_their_clutter_count() {
    // `asor sim record --clutter 2-3` draws the count inside `for_task`; a
    // fixed count of what was drawn rebuilds the same scene.
    for seed in 0..6u64 {
        let task = TaskSpec::PAPER[seed as usize];
        let spec = asor_world::SceneSpec::for_task(task, asor_world::Clutter::PAPER, seed).unwrap();
        let mut meta = asor_data::EpisodeMeta::new(task, seed);
        meta.clutter = (spec.objects.len() - 1) as u32;
        meta.objects = spec
            .objects
            .iter()
            .map(|p| asor_data::SceneObject {
                shape: p.kind.shape,
                colour: p.kind.colour,
                x: p.x,
                y: p.y,
                yaw: p.yaw,
            })
            .collect();
        let (rebuilt, src) = crate::sources::episode_scene(&meta);
        assert_eq!(src, MaskSource::Rebuilt, "seed {seed}");
        assert_eq!(rebuilt, spec);
    }
}

#[test]
fn sampler_and_sources_can_be_shared_between_threads() {
    fn shared<T: Send + Sync>() {}
    shared::<Sampler>();
    shared::<Sources>();
    shared::<LiveClutter>();
    let s = sampler(cfg(), 2);
    let b3 = std::thread::scope(|sc| sc.spawn(|| s.batch(3).unwrap()).join().unwrap());
    assert_eq!(b3, s.batch(3).unwrap());
}
