//! Tests of the networks, losses, checkpoints and the runner on the tiny
//! configuration.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Optimizer, ParamsAdamW, VarBuilder, VarMap};

use asor_proto::TaskSpec;

use crate::*;

/// Deterministic pseudo-random values in [-1, 1].
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// `n` structured images: a background colour and a bright square, each
/// drawn from `seed` (something a small auto-encoder can learn).
fn blobs(n: usize, s: usize, seed: u64) -> Vec<f32> {
    let r = values(n * 6, seed);
    let mut out = vec![0f32; n * 3 * s * s];
    for i in 0..n {
        let (cx, cy) = (
            (r[i * 6] + 1.0) * 0.35 * s as f32,
            (r[i * 6 + 1] + 1.0) * 0.35 * s as f32,
        );
        for c in 0..3 {
            let bg = r[i * 6 + 2 + c] * 0.5;
            for y in 0..s {
                for x in 0..s {
                    let inside = (x as f32 - cx).abs() < s as f32 / 6.0
                        && (y as f32 - cy).abs() < s as f32 / 6.0;
                    out[((i * 3 + c) * s + y) * s + x] =
                        if inside { 0.9 - 0.3 * c as f32 } else { bg };
                }
            }
        }
    }
    out
}

fn batch(cfg: &ModelConfig, seqs: usize, seed: u64) -> TrainBatch {
    let dev = Device::Cpu;
    let n = seqs * cfg.seq_len;
    let s = cfg.size;
    let tasks: Vec<TaskSpec> = (0..n)
        .map(|i| TaskSpec::PAPER[(i / cfg.seq_len) % 10])
        .collect();
    let (t13, t17) = task_tensors(&tasks, &dev).unwrap();
    let (shape, colour) = class_labels(&tasks, &dev).unwrap();
    let streams = streams_for(cfg);
    let images = streams
        .iter()
        .enumerate()
        .map(|(k, st)| {
            let v = blobs(n, s, seed * 10 + k as u64);
            (*st, Tensor::from_vec(v, (n, 3, s, s), &dev).unwrap())
        })
        .collect();
    let joints: Vec<f32> = values(n * 7, seed + 99)
        .iter()
        .map(|v| 0.5 + 0.2 * v)
        .collect();
    let (negative13, _) = task_tensors(&negative_tasks(&tasks), &dev).unwrap();
    // O_EAC negatives on elements 0 and 2, O_RC on element 1.
    let neg = |rows: Vec<u32>| {
        let m = rows.len();
        let t: Vec<TaskSpec> = rows
            .iter()
            .map(|&r| TaskSpec::PAPER[(r as usize + 3) % 10])
            .collect();
        StreamNegatives {
            stream: Stream::Eac,
            rows: Tensor::from_vec(rows, m, &dev).unwrap(),
            code13: task_tensors(&t, &dev).unwrap().0,
        }
    };
    let clutter_negatives = vec![
        neg(vec![0, 2]),
        StreamNegatives {
            stream: Stream::Rc,
            ..neg(vec![1])
        },
    ];
    TrainBatch {
        images,
        task13: t13,
        negative13,
        clutter_negatives,
        task17: t17,
        shape,
        colour,
        joints: Tensor::from_vec(joints, (seqs, cfg.seq_len, 7), &dev).unwrap(),
        noise: Tensor::from_vec(
            values(streams.len() * n * cfg.dz, seed + 7),
            (streams.len() * n, cfg.dz),
            &dev,
        )
        .unwrap(),
        prior_z: Tensor::from_vec(values(n * cfg.dz, seed + 8), (n, cfg.dz), &dev).unwrap(),
        // Elements 0 and 2 have a clean twin of their O_RC frame.
        rc_twins: Some(RcTwins {
            rows: Tensor::from_vec(vec![0u32, 2], 2, &dev).unwrap(),
            images: Tensor::from_vec(blobs(2, s, seed * 10 + 50), (2, 3, s, s), &dev).unwrap(),
        }),
    }
}

fn trainable_vars(vm: &VarMap, dis: bool) -> Vec<(String, Var)> {
    let data = vm.data().lock().unwrap();
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| !k.contains("running_") && k.starts_with(DIS_PREFIX) == dis)
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn every_method_builds_with_the_right_shapes() {
    let dev = Device::Cpu;
    for m in Method::ALL {
        let cfg = ModelConfig::tiny(m);
        let (_vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
        let b = batch(&cfg, 2, 1);
        let x = &b.images[0].1;
        let n = x.dim(0).unwrap();
        let noise = Tensor::zeros((n, cfg.dz), DType::F32, &dev).unwrap();
        let v = model.vision(x, &b.task13, &noise, Mode::Train).unwrap();
        assert_eq!(v.encoded.z.dims(), &[n, cfg.dz]);
        assert_eq!(
            v.generated.dims(),
            &[n, cfg.gen_channels(), cfg.size, cfg.size]
        );
        let a = cfg.att_side();
        match (&v.attention, m.explicit_attention()) {
            (Some(att), true) => {
                assert_eq!(att.mask.dims(), &[n, a * a]);
                assert_eq!(att.shape_logits.dims(), &[n, 9]);
                assert_eq!(att.colour_logits.dims(), &[n, 6]);
                let mx: f32 = att.mask.max_all().unwrap().to_scalar().unwrap();
                let mn: f32 = att.mask.min_all().unwrap().to_scalar().unwrap();
                assert!(
                    (0.0..=1.0).contains(&mn) && mx <= 1.0,
                    "{m}: mask in [{mn}, {mx}]"
                );
                assert_eq!(v.masked.as_ref().unwrap().dims(), x.dims());
            }
            (None, false) => assert!(v.masked.is_none()),
            _ => panic!("{m}: attention present = {}", v.attention.is_some()),
        }
        let g: Vec<f32> = v.generated.flatten_all().unwrap().to_vec1().unwrap();
        assert!(g.iter().all(|v| v.is_finite() && v.abs() <= 1.0));
        let l = model.losses(&b, &LossOptions::default()).unwrap();
        for (k, val) in l.scalars().unwrap() {
            assert!(val.is_finite(), "{m}: {k} = {val}");
        }
    }
}

#[test]
fn gradients_reach_every_trainable_variable() {
    let dev = Device::Cpu;
    for m in Method::ALL {
        // The exact mask gradient is zero wherever every cell sits in its flat
        // (closed or clipped) region, which an unseeded init reaches now and
        // then (CI saw `tfa: att.fc_mix0.bias gradient norm 0`); the wiring is
        // checked under the straight-through gradient, whose forward is the same.
        let mut cfg = ModelConfig::tiny(m);
        cfg.size = 64;
        let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
        let opts = LossOptions {
            mask_grad: MaskGrad::StraightThrough,
            ..LossOptions::default()
        };
        let l = model.losses(&batch(&cfg, 2, 3), &opts).unwrap();
        let g_net = l.net.backward().unwrap();
        let g_dis = l.dis.backward().unwrap();
        for (name, var) in trainable_vars(&vm, false) {
            let g = g_net
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{m}: no gradient for {name}"));
            let norm: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(
                norm.is_finite() && norm > 0.0,
                "{m}: {name} gradient norm {norm}"
            );
        }
        for (name, var) in trainable_vars(&vm, true) {
            assert!(
                g_dis.get(var.as_tensor()).is_some(),
                "{m}: D loss misses {name}"
            );
        }
        // The D loss on detached fakes never reaches the generator.
        for (name, var) in trainable_vars(&vm, false) {
            if name.starts_with("gen.") || name.starts_with("enc.") {
                assert!(
                    g_dis.get(var.as_tensor()).is_none(),
                    "{m}: D loss reaches {name}"
                );
            }
        }
    }
}

/// A frozen attention network gets no gradient and keeps its running
/// statistics, while the encoder, generator and motor network still train.
#[test]
fn a_frozen_attention_network_neither_trains_nor_moves_its_statistics() {
    let dev = Device::Cpu;
    let mut cfg = ModelConfig::tiny(Method::AsorEa);
    cfg.size = 64;
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    let stats = |vm: &VarMap| -> Vec<(String, Vec<f32>)> {
        let data = vm.data().lock().unwrap();
        let mut v: Vec<_> = data
            .iter()
            .filter(|(k, _)| k.starts_with(ATT_PREFIX) && k.contains("running_"))
            .map(|(k, v)| (k.clone(), v.flatten_all().unwrap().to_vec1().unwrap()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let before = stats(&vm);
    assert!(!before.is_empty());
    let opts = LossOptions {
        att_frozen: true,
        ..LossOptions::default()
    };
    let l = model.losses(&batch(&cfg, 2, 3), &opts).unwrap();
    let g = l.net.backward().unwrap();
    for (name, var) in trainable_vars(&vm, false) {
        let got = g.get(var.as_tensor()).is_some();
        assert_eq!(
            got,
            !name.starts_with(ATT_PREFIX),
            "{name}: gradient {}",
            if got { "present" } else { "missing" }
        );
    }
    assert!(
        !l.scalars().unwrap().iter().any(|(n, _)| *n == "att_class"),
        "the attention terms are left out"
    );
    assert_eq!(stats(&vm), before, "the running statistics moved");
}

fn grad_of(g: &candle_core::backprop::GradStore, v: &Var) -> Option<Vec<f32>> {
    g.get(v.as_tensor())
        .map(|t| t.flatten_all().unwrap().to_vec1().unwrap())
}

#[test]
fn the_straight_through_mask_is_the_same_forward_and_reaches_every_attention_weight() {
    let dev = Device::Cpu;
    // 16 attention cells: with the exact gradient the mask often sits
    // entirely in its flat region; straight-through still passes a gradient.
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 3);
    let b = batch(&cfg, 2, 4);
    let st = LossOptions {
        mask_grad: MaskGrad::StraightThrough,
        ..LossOptions::default()
    };
    let exact = model.losses(&b, &LossOptions::default()).unwrap();
    let through = model.losses(&b, &st).unwrap();
    let (e, t) = (exact.scalars().unwrap(), through.scalars().unwrap());
    for ((k, a), (_, c)) in e.iter().zip(&t) {
        assert!((a - c).abs() <= 1e-5 * a.abs().max(1.0), "{k}: {a} vs {c}");
    }
    let g = through.net.backward().unwrap();
    for (name, var) in trainable_vars(&vm, false) {
        if !name.starts_with(ATT_PREFIX) {
            continue;
        }
        let v = grad_of(&g, &var).unwrap_or_else(|| panic!("no gradient for {name}"));
        let norm: f32 = v.iter().map(|x| x * x).sum();
        assert!(norm.is_finite() && norm > 0.0, "{name}: {norm}");
    }
}

#[test]
fn the_mask_terms_factor_scales_only_the_l1_and_similarity_terms() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 5);
    let b = batch(&cfg, 2, 6);
    let at = |f: f64| {
        let o = LossOptions {
            mask_terms: f,
            ..LossOptions::default()
        };
        model.losses(&b, &o).unwrap().scalars().unwrap()
    };
    let (full, off) = (at(1.0), at(0.0));
    let get = |s: &[(&str, f32)], k: &str| s.iter().find(|(n, _)| *n == k).unwrap().1 as f64;
    let want = weights::ATT_L1 * get(&full, "att_l1")
        + weights::ATT_SIMILARITY * get(&full, "att_similarity");
    let got = get(&full, "total/net") - get(&off, "total/net");
    assert!(
        (got - want).abs() <= 1e-4 * want.abs().max(1.0),
        "{got} vs {want}"
    );
}

#[test]
fn cutting_the_masked_frame_term_keeps_it_out_of_the_attention_gradient_only() {
    let dev = Device::Cpu;
    let mut cfg = ModelConfig::tiny(Method::AsorEa);
    cfg.size = 64;
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 9);
    let b = batch(&cfg, 2, 8);
    let st = LossOptions {
        mask_grad: MaskGrad::StraightThrough,
        ..LossOptions::default()
    };
    let cut = LossOptions {
        cut_rec_att: true,
        ..st
    };
    let vars = trainable_vars(&vm, false);
    let whole = model.losses(&b, &st).unwrap();
    let g_whole = whole.net.backward().unwrap();
    // The same losses without the masked-frame term: its weighted value
    // taken off again, so its gradient is exactly zero everywhere.
    let rec_att = &whole.terms.iter().find(|(k, _)| *k == "rec_att").unwrap().1;
    let g_without = (&whole.net - (rec_att * weights::REC_ATT).unwrap())
        .unwrap()
        .backward()
        .unwrap();
    let parted = model.losses(&b, &cut).unwrap();
    assert!(parted.rec_att_cut.is_some());
    let g_cut = parted.net_grads(&vars).unwrap();
    let (v_whole, v_cut) = (
        whole.net.to_scalar::<f32>().unwrap(),
        parted.net.to_scalar::<f32>().unwrap()
            + parted
                .rec_att_cut
                .as_ref()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
    );
    assert!(
        (v_whole - v_cut).abs() <= 1e-5 * v_whole.abs(),
        "{v_whole} vs {v_cut}"
    );
    let mut att_differs = false;
    // One tolerance for the whole network: a bias in front of a batch norm
    // has a true gradient of zero and a computed one of rounding noise.
    let scale = vars
        .iter()
        .filter_map(|(_, v)| grad_of(&g_whole, v))
        .flatten()
        .fold(0f32, |m, x| m.max(x.abs()));
    let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-4 * scale);
    for (name, var) in &vars {
        let (w, c) = (grad_of(&g_whole, var), grad_of(&g_cut, var));
        if name.starts_with(ATT_PREFIX) {
            // The attention network sees the losses without the masked-frame term.
            let wo = grad_of(&g_without, var).unwrap();
            assert!(
                same(&c.clone().unwrap(), &wo),
                "{name}: not the cut gradient"
            );
            att_differs |= !same(&w.unwrap(), &wo);
        } else {
            // Everything else gets the whole sum.
            assert_eq!(c.is_some(), w.is_some(), "{name}");
            if let (Some(c), Some(w)) = (c, w) {
                assert!(same(&c, &w), "{name}: gradient changed");
            }
        }
    }
    assert!(
        att_differs,
        "the masked-frame term never reached the attention network"
    );
}

/// Redraws every weight from a fixed seed (candle's CPU generator cannot be
/// seeded, and a test on its draws would be flaky).
fn seed_weights(vm: &VarMap, seed: u64) {
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().filter(|k| k.ends_with("weight")).collect();
    names.sort();
    let mut state = seed | 1;
    let mut uniform = move || {
        // xorshift64*, then the top 24 bits as a float in (0, 1).
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        ((state.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 40) as f32 + 0.5) / (1u64 << 24) as f32
    };
    for name in names {
        let var = &data[name];
        let v: Vec<f32> = (0..var.elem_count())
            .map(|_| {
                let (u1, u2) = (uniform(), uniform());
                (-2.0 * u1.ln()).sqrt()
                    * (std::f32::consts::TAU * u2).cos()
                    * crate::layers::INIT_STD as f32
            })
            .collect();
        var.set(&Tensor::from_vec(v, var.shape(), var.device()).unwrap())
            .unwrap();
    }
}

#[test]
fn overfitting_a_handful_of_frames_lowers_the_loss() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 7);
    let b = batch(&cfg, 2, 5);
    let vars: Vec<Var> = trainable_vars(&vm, false)
        .into_iter()
        .map(|v| v.1)
        .collect();
    let mut opt = asor_kernels::AdamW::new(
        vars,
        ParamsAdamW {
            lr: 2e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let score = |l: &Losses| -> (f32, f32) {
        let s = l.scalars().unwrap();
        let get = |k: &str| s.iter().find(|(n, _)| *n == k).unwrap().1;
        for (k, v) in &s {
            assert!(v.is_finite(), "{k} = {v}");
        }
        (get("rec"), get("motor"))
    };
    let first = score(&model.losses(&b, &LossOptions::default()).unwrap());
    for _ in 0..50 {
        let l = model.losses(&b, &LossOptions::default()).unwrap();
        opt.step(&l.net.backward().unwrap()).unwrap();
    }
    let last = score(&model.losses(&b, &LossOptions::default()).unwrap());
    assert!(
        last.0 < 0.7 * first.0,
        "reconstruction loss {} -> {}",
        first.0,
        last.0
    );
    assert!(
        last.1 < first.1 - 1.0,
        "motor loss {} -> {}",
        first.1,
        last.1
    );
}

#[test]
fn checkpoint_round_trip_gives_identical_outputs() {
    let dev = Device::Cpu;
    let dir = std::env::temp_dir().join(format!("asor-model-ckpt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for m in Method::ALL {
        let cfg = ModelConfig::tiny(m);
        let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
        // Move the running statistics away from their initial values.
        let b = batch(&cfg, 2, 11);
        model.losses(&b, &LossOptions::default()).unwrap();
        let ck = dir.join(m.name());
        checkpoint::save(&ck, &cfg, &vm, &[]).unwrap();
        assert_eq!(checkpoint::read_config(&ck).unwrap(), cfg);
        let frame = values(3 * cfg.size * cfg.size, 42);
        let run = |model: AsorModel| {
            let mut r = Runner::new(model);
            r.reset(TaskSpec::PAPER[3]).unwrap();
            let a = r.step(&frame).unwrap();
            let b = r.step(&frame).unwrap();
            (a, b)
        };
        // The saved model, as inference sees it, against a reloaded one.
        let tensors: std::collections::HashMap<String, Tensor> = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().copy().unwrap()))
            .collect();
        let same = AsorModel::new(
            &cfg,
            VarBuilder::from_tensors(tensors, DType::F32, &dev),
            false,
        )
        .unwrap();
        let (a1, b1) = run(same);
        let (a2, b2) = run(checkpoint::load(&ck, &dev).unwrap());
        assert_eq!(a1.row, a2.row, "{m}");
        assert_eq!(b1.row, b2.row, "{m}");
        assert_eq!(a1.reconstruction, a2.reconstruction, "{m}");
        assert_eq!(a1.attention, a2.attention, "{m}");
        // The state carries: the second step differs from the first.
        assert_ne!(a1.row, b1.row, "{m}: motor state not carried");
        for v in a1.row {
            assert!(v.is_finite());
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn runner_rejects_bad_frames() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::NoAttention);
    let (_vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    let mut r = Runner::new(model);
    let frame = values(3 * cfg.size * cfg.size, 1);
    assert!(
        matches!(r.step(&frame), Err(ModelError::Input(_))),
        "no task yet"
    );
    r.reset(TaskSpec::PAPER[0]).unwrap();
    assert!(matches!(r.step(&frame[1..]), Err(ModelError::Input(_))));
    let mut nan = frame.clone();
    nan[17] = f32::NAN;
    assert!(matches!(r.step(&nan), Err(ModelError::Input(_))));
    r.step(&frame).unwrap();
}

#[test]
fn loading_a_checkpoint_with_a_missing_tensor_names_it() {
    let dev = Device::Cpu;
    let dir = std::env::temp_dir().join(format!("asor-model-bad-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = ModelConfig::tiny(Method::Tfa);
    let (vm, _) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    vm.data().lock().unwrap().remove("mdn.mu_.weight");
    checkpoint::save(&dir, &cfg, &vm, &[]).unwrap();
    let err = checkpoint::load(&dir, &dev)
        .err()
        .expect("must fail")
        .to_string();
    assert!(err.contains("mdn.mu_.weight"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn mdn_nll_matches_a_hand_computed_gaussian() {
    let dev = Device::Cpu;
    // One component, mean 0, sigma 1 in 7 dims: nll(y) = |y|²/2 + 3.5·log(2π).
    let mix = crate::nets::Mixture {
        mu: Tensor::zeros((1, 7, 1), DType::F32, &dev).unwrap(),
        sigma: Tensor::ones((1, 1), DType::F32, &dev).unwrap(),
        log_pi: Tensor::zeros((1, 1), DType::F32, &dev).unwrap(),
    };
    let y = Tensor::from_vec(vec![1f32, 0., 0., 0., 0., 0., 1.], (1, 7), &dev).unwrap();
    let nll: f32 = mix.nll(&y).unwrap().to_scalar().unwrap();
    let want = 1.0 + 3.5 * (2.0 * std::f32::consts::PI).ln();
    assert!((nll - want).abs() < 1e-5, "{nll} vs {want}");
}

#[test]
fn a_checkpoint_caught_mid_swap_is_put_back() {
    let dev = Device::Cpu;
    let dir = std::env::temp_dir().join(format!("asor-model-recover-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = ModelConfig::tiny(Method::NoAttention);
    let (vm, _model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    let ck = dir.join("checkpoint");
    checkpoint::save(&ck, &cfg, &vm, &[("note.txt", b"first".to_vec())]).unwrap();
    assert!(!checkpoint::recover(&ck).unwrap(), "nothing to recover");
    // A save that stopped after moving the old directory aside.
    std::fs::rename(&ck, dir.join(".checkpoint.old")).unwrap();
    std::fs::create_dir_all(dir.join(".checkpoint.partial")).unwrap();
    assert!(checkpoint::recover(&ck).unwrap());
    assert_eq!(std::fs::read(ck.join("note.txt")).unwrap(), b"first");
    assert_eq!(checkpoint::read_config(&ck).unwrap(), cfg);
    // The next save goes through as usual.
    checkpoint::save(&ck, &cfg, &vm, &[("note.txt", b"second".to_vec())]).unwrap();
    assert_eq!(std::fs::read(ck.join("note.txt")).unwrap(), b"second");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_attention_losses_are_the_joint_losses_attention_terms_and_train_only_it() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 11);
    let b = batch(&cfg, 2, 12);
    let o = LossOptions {
        mask_terms: 0.5,
        att_l1_scale: 1.0,
        mask_grad: MaskGrad::StraightThrough,
        cut_rec_att: true,
        cut_split: true,
        att_negatives: false,
        att_clutter_negatives: false,
        att_classify_masked: false,
        att_rc_pairs: false,
        att_rc_scale: 1.0,
        att_frozen: false,
        att_area_floor: 0.0,
        att_area_ceiling: None,
    };
    let joint = model.losses(&b, &o).unwrap().scalars().unwrap();
    let alone = model.attention_losses(&b, &o).unwrap().unwrap();
    let terms = alone.scalars().unwrap();
    let get = |s: &[(&str, f32)], k: &str| s.iter().find(|(n, _)| *n == k).unwrap().1 as f64;
    for k in ["att_l1", "att_class", "att_similarity"] {
        let (a, j) = (get(&terms, k), get(&joint, k));
        assert!((a - j).abs() <= 1e-5 * j.abs().max(1.0), "{k}: {a} vs {j}");
    }
    let want = get(&terms, "att_class") * weights::ATT_CLASS
        + 0.5
            * (weights::ATT_L1 * get(&terms, "att_l1")
                + weights::ATT_SIMILARITY * get(&terms, "att_similarity"));
    let total = get(&terms, "total/net");
    assert!(
        (total - want).abs() <= 1e-5 * want.abs(),
        "{total} vs {want}"
    );
    let grads = alone.net.backward().unwrap();
    let mut att_grads = 0;
    let mut all = trainable_vars(&vm, false);
    all.extend(trainable_vars(&vm, true));
    for (name, var) in all {
        let g = grad_of(&grads, &var);
        if name.starts_with(ATT_PREFIX) {
            att_grads += usize::from(g.is_some_and(|g| g.iter().any(|x| *x != 0.0)));
        } else {
            assert!(
                g.is_none(),
                "{name} has a gradient from the attention losses"
            );
        }
    }
    assert!(att_grads > 4, "only {att_grads} attention variables learn");
    // Without explicit attention there is nothing to train alone.
    let cfg = ModelConfig::tiny(Method::NoAttention);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 11);
    assert!(
        model
            .attention_losses(&batch(&cfg, 2, 12), &o)
            .unwrap()
            .is_none()
    );
}

#[test]
fn the_area_floor_costs_each_frames_shortfall_and_pushes_a_shut_mask_open() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 13);
    let b = batch(&cfg, 2, 14);
    let with = |floor: f64, mask_terms: f64| LossOptions {
        mask_terms,
        mask_grad: MaskGrad::StraightThrough,
        att_area_floor: floor,
        ..LossOptions::default()
    };
    let get = |s: &[(&str, f32)], k: &str| s.iter().find(|(n, _)| *n == k).map(|x| x.1 as f64);
    let none = model
        .attention_losses(&b, &with(0.0, 1.0))
        .unwrap()
        .unwrap();
    let none_s = none.scalars().unwrap();
    assert_eq!(get(&none_s, "att_floor"), None, "no floor, no term");
    // A floor above every frame's open share: the shortfall is the floor
    // less the mean open share (the L1), for every frame alike.
    let l1 = get(&none_s, "att_l1").unwrap();
    assert!(l1 < 0.9, "the tiny mask is open on {l1}");
    for mask_terms in [1.0, 0.25] {
        let high = model
            .attention_losses(&b, &with(0.999, mask_terms))
            .unwrap()
            .unwrap();
        let s = high.scalars().unwrap();
        let floor = get(&s, "att_floor").unwrap();
        // Jensen: the mean shortfall is at least the shortfall of the mean.
        assert!(floor >= 0.999 - l1 - 1e-5, "{floor} vs {}", 0.999 - l1);
        let off = model
            .attention_losses(&b, &with(0.0, mask_terms))
            .unwrap()
            .unwrap()
            .scalars()
            .unwrap();
        let got = get(&s, "total/net").unwrap() - get(&off, "total/net").unwrap();
        let want = mask_terms * weights::ATT_FLOOR * floor;
        assert!((got - want).abs() <= 1e-4 * want, "{got} vs {want}");
    }
    // A floor of zero-ish costs nothing and changes nothing.
    let tiny = model
        .attention_losses(&b, &with(1e-9, 1.0))
        .unwrap()
        .unwrap();
    let t = tiny.scalars().unwrap();
    assert!(get(&t, "att_floor").unwrap() <= 1e-9);
    // The floor's own gradient opens the mask: it lowers the loss by
    // raising every cell's logit, so its gradient on the logits' bias is
    // negative (the other terms' gradients are the same with and without).
    let bias = trainable_vars(&vm, false)
        .into_iter()
        .find(|(n, _)| n.starts_with(ATT_PREFIX) && n.ends_with("fc_mix0.bias"))
        .expect("the mask logits' bias")
        .1;
    let g = |o: &LossOptions| {
        let l = model.attention_losses(&b, o).unwrap().unwrap();
        grad_of(&l.net.backward().unwrap(), &bias).unwrap()[0]
    };
    let (g_floor, g_none) = (g(&with(0.999, 1.0)), g(&with(0.0, 1.0)));
    assert!(
        g_floor - g_none < 0.0,
        "the floor's gradient on the bias: {}",
        g_floor - g_none
    );
}

#[test]
fn the_area_ceiling_costs_each_frames_excess_and_pushes_a_wide_mask_shut() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 13);
    let b = batch(&cfg, 2, 14);
    let with = |ceiling: Option<f64>, mask_terms: f64| LossOptions {
        mask_terms,
        mask_grad: MaskGrad::StraightThrough,
        att_area_ceiling: ceiling,
        ..LossOptions::default()
    };
    let get = |s: &[(&str, f32)], k: &str| s.iter().find(|(n, _)| *n == k).map(|x| x.1 as f64);
    let none = model
        .attention_losses(&b, &with(None, 1.0))
        .unwrap()
        .unwrap();
    let none_s = none.scalars().unwrap();
    assert_eq!(get(&none_s, "att_ceiling"), None, "no ceiling, no term");
    let l1 = get(&none_s, "att_l1").unwrap();
    assert!(l1 > 0.01, "the tiny mask is open on only {l1}");
    // A ceiling below every frame's open share: the excess is the mean
    // open share (the L1) less the ceiling.
    let low = 1e-4;
    for mask_terms in [1.0, 0.25] {
        let s = model
            .attention_losses(&b, &with(Some(low), mask_terms))
            .unwrap()
            .unwrap()
            .scalars()
            .unwrap();
        let excess = get(&s, "att_ceiling").unwrap();
        // Jensen: the mean excess is at least the excess of the mean.
        assert!(excess >= l1 - low - 1e-5, "{excess} vs {}", l1 - low);
        assert!(excess <= l1, "{excess} vs {l1}");
        let off = model
            .attention_losses(&b, &with(None, mask_terms))
            .unwrap()
            .unwrap()
            .scalars()
            .unwrap();
        let got = get(&s, "total/net").unwrap() - get(&off, "total/net").unwrap();
        let want = mask_terms * weights::ATT_FLOOR * excess;
        assert!((got - want).abs() <= 1e-4 * want, "{got} vs {want}");
    }
    // A ceiling of the whole frame costs nothing.
    let all = model
        .attention_losses(&b, &with(Some(1.0), 1.0))
        .unwrap()
        .unwrap();
    assert_eq!(get(&all.scalars().unwrap(), "att_ceiling"), Some(0.0));
    // The ceiling's own gradient shuts the mask: it lowers the loss by
    // lowering every cell's logit, so its gradient on the logits' bias is
    // positive (the other terms' gradients are the same with and without).
    let bias = trainable_vars(&vm, false)
        .into_iter()
        .find(|(n, _)| n.starts_with(ATT_PREFIX) && n.ends_with("fc_mix0.bias"))
        .expect("the mask logits' bias")
        .1;
    let g = |o: &LossOptions| {
        let l = model.attention_losses(&b, o).unwrap().unwrap();
        grad_of(&l.net.backward().unwrap(), &bias).unwrap()[0]
    };
    let (g_ceiling, g_none) = (g(&with(Some(low), 1.0)), g(&with(None, 1.0)));
    assert!(
        g_ceiling - g_none > 0.0,
        "the ceiling's gradient on the bias: {}",
        g_ceiling - g_none
    );
}

#[test]
fn negative_tasks_name_a_paper_object_absent_from_the_clean_frame() {
    let tasks: Vec<TaskSpec> = (0..40).map(|i| TaskSpec::PAPER[i % 10]).collect();
    let neg = negative_tasks(&tasks);
    let mut seen = std::collections::HashSet::new();
    for (t, n) in tasks.iter().zip(&neg) {
        assert!(n.shape != t.shape && n.colour != t.colour, "{t} → {n}");
        assert_eq!(n.action, t.action);
        assert!(
            TaskSpec::PAPER
                .iter()
                .any(|p| p.shape == n.shape && p.colour == n.colour),
            "{n} is no paper object"
        );
        seen.insert((n.shape, n.colour));
    }
    assert!(seen.len() >= 6, "the negatives rotate: {seen:?}");
}

#[test]
fn negatives_join_the_classification_mean_and_train_the_attention() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 13);
    let b = batch(&cfg, 2, 14);
    let base = LossOptions {
        mask_grad: MaskGrad::StraightThrough,
        ..LossOptions::default()
    };
    let with = LossOptions {
        att_negatives: true,
        ..base
    };
    let get = |s: &[(&str, f32)], k: &str| s.iter().find(|(n, _)| *n == k).map(|v| v.1 as f64);
    for joint in [false, true] {
        let run = |o: &LossOptions| {
            if joint {
                model.losses(&b, o).unwrap().scalars().unwrap()
            } else {
                model
                    .attention_losses(&b, o)
                    .unwrap()
                    .unwrap()
                    .scalars()
                    .unwrap()
            }
        };
        let (off, on) = (run(&base), run(&with));
        assert!(get(&off, "att_negatives").is_none());
        let neg = get(&on, "att_negatives").unwrap();
        // 5 streams of n frames, 2 clean streams of negatives.
        let want = (5.0 * get(&off, "att_class").unwrap() + 2.0 * neg) / 7.0;
        let got = get(&on, "att_class").unwrap();
        assert!((got - want).abs() < 1e-5, "joint {joint}: {got} vs {want}");
        // The cluttered negatives: 3 more frames (2 O_EAC, 1 O_RC).
        let n = b.task13.dim(0).unwrap() as f64;
        let clutter = LossOptions {
            att_clutter_negatives: true,
            ..base
        };
        let on = run(&clutter);
        let neg = get(&on, "att_negatives").unwrap();
        let want = (5.0 * n * get(&off, "att_class").unwrap() + 3.0 * neg) / (5.0 * n + 3.0);
        let got = get(&on, "att_class").unwrap();
        assert!((got - want).abs() < 1e-5, "joint {joint}: {got} vs {want}");
    }
}

#[test]
fn rendered_pairs_add_a_similarity_term_that_trains_the_attention() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 21);
    let mut b = batch(&cfg, 2, 22);
    let base = LossOptions {
        mask_grad: MaskGrad::StraightThrough,
        ..LossOptions::default()
    };
    let with = LossOptions {
        att_rc_pairs: true,
        ..base
    };
    let get = |s: &[(&str, f32)], k: &str| s.iter().find(|(n, _)| *n == k).map(|v| v.1 as f64);
    for joint in [false, true] {
        let losses = |b: &TrainBatch, o: &LossOptions| {
            if joint {
                model.losses(b, o).unwrap()
            } else {
                model.attention_losses(b, o).unwrap().unwrap()
            }
        };
        let off = losses(&b, &base).scalars().unwrap();
        assert!(get(&off, "att_rc_pairs").is_none(), "off by default");
        let l = losses(&b, &with);
        let on = l.scalars().unwrap();
        let rc = get(&on, "att_rc_pairs").unwrap();
        assert!(
            rc > 0.0,
            "joint {joint}: different pictures, different masked frames"
        );
        // The attention network gets a gradient from the term alone.
        let att_vars: Vec<(String, candle_core::Var)> = {
            let data = vm.data().lock().unwrap();
            data.iter()
                .filter(|(k, _)| k.starts_with(ATT_PREFIX) && k.ends_with("weight"))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect()
        };
        let term = model.attention_losses(&b, &with).unwrap().unwrap();
        let rc_t = term
            .terms
            .iter()
            .find(|(n, _)| *n == "att_rc_pairs")
            .unwrap()
            .1
            .clone();
        let g = rc_t.backward().unwrap();
        let moved = att_vars
            .iter()
            .filter_map(|(_, v)| g.get(v.as_tensor()))
            .map(|t| {
                t.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .sum::<f32>();
        assert!(moved > 0.0, "joint {joint}: no gradient into the attention");
    }
    // The scale weighs the term alone: the attention loss moves by
    // 10 · (scale − 1) · rc, the same term either way.
    let at = |o: &LossOptions| {
        let l = model.attention_losses(&b, o).unwrap().unwrap();
        let v: f32 = l.net.to_scalar().unwrap();
        (
            f64::from(v),
            get(&l.scalars().unwrap(), "att_rc_pairs").unwrap(),
        )
    };
    let (full, rc1) = at(&with);
    let (third, rc3) = at(&LossOptions {
        att_rc_scale: 0.3,
        ..with
    });
    assert!(
        (rc1 - rc3).abs() <= 1e-6 * rc1.abs().max(1.0),
        "{rc1} vs {rc3}"
    );
    let want = 10.0 * (0.3 - 1.0) * rc1;
    assert!(
        ((third - full) - want).abs() <= 1e-3 * want.abs().max(1e-3),
        "scale 0.3 moved the loss by {} (want {want})",
        third - full
    );
    // A twin that is its O_RC frame gives the same masked frame: zero.
    let rc = b
        .images
        .iter()
        .find(|(k, _)| *k == Stream::Rc)
        .unwrap()
        .1
        .clone();
    let tw = b.rc_twins.as_mut().unwrap();
    tw.images = rc.index_select(&tw.rows, 0).unwrap();
    let on = model
        .attention_losses(&b, &with)
        .unwrap()
        .unwrap()
        .scalars()
        .unwrap();
    assert!(get(&on, "att_rc_pairs").unwrap() < 1e-9);
    // No twins: no term, even with the option.
    b.rc_twins = None;
    let on = model
        .attention_losses(&b, &with)
        .unwrap()
        .unwrap()
        .scalars()
        .unwrap();
    assert!(get(&on, "att_rc_pairs").is_none());
}

#[test]
fn clutter_negatives_train_the_attention_and_leave_the_running_averages() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 17);
    let b = batch(&cfg, 2, 18);
    let opts = LossOptions {
        mask_grad: MaskGrad::StraightThrough,
        att_clutter_negatives: true,
        att_classify_masked: true,
        ..LossOptions::default()
    };
    let running = |vm: &VarMap| -> Vec<Vec<f32>> {
        let data = vm.data().lock().unwrap();
        let mut keys: Vec<&String> = data.keys().filter(|k| k.contains("running_")).collect();
        keys.sort();
        keys.iter()
            .map(|k| {
                data[*k]
                    .as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            })
            .collect()
    };
    // The main pass alone moves the averages; the extra passes (masked
    // frames, negatives) must not move them further.
    let plain = LossOptions {
        mask_grad: MaskGrad::StraightThrough,
        ..LossOptions::default()
    };
    let before = running(&vm);
    model.attention_losses(&b, &plain).unwrap().unwrap();
    let after_plain = running(&vm);
    assert_ne!(before, after_plain);
    // Reset the averages, then the full step must land on the same ones.
    {
        let data = vm.data().lock().unwrap();
        let mut keys: Vec<&String> = data.keys().filter(|k| k.contains("running_")).collect();
        keys.sort();
        for (k, v) in keys.iter().zip(&before) {
            let t = Tensor::from_vec(v.clone(), data[*k].as_tensor().shape(), &dev).unwrap();
            data[*k].set(&t).unwrap();
        }
    }
    let losses = model.attention_losses(&b, &opts).unwrap().unwrap();
    assert_eq!(
        running(&vm),
        after_plain,
        "the extra passes moved the averages"
    );
    let neg = losses
        .terms
        .iter()
        .find(|(n, _)| *n == "att_negatives")
        .map(|(_, t)| t.clone())
        .expect("a negatives term");
    let vars: Vec<Var> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .filter(|(k, _)| k.starts_with(ATT_PREFIX) && !k.contains("running_"))
        .map(|(_, v)| v.clone())
        .collect();
    let grads = neg.backward().unwrap();
    let reached = vars
        .iter()
        .filter(|v| grads.get(v.as_tensor()).is_some())
        .count();
    assert!(
        reached > 4,
        "the negatives reach {reached} attention tensors"
    );
}

#[test]
fn an_absent_paper_task_is_absent_from_the_frame() {
    let t = TaskSpec::PAPER[0];
    let other = TaskSpec::PAPER[2];
    let present = vec![(t.shape, t.colour), (other.shape, other.colour)];
    let mut seen = std::collections::HashSet::new();
    for i in 0..20 {
        let a = absent_paper_task(t, &present, i).unwrap();
        assert!(!present.contains(&(a.shape, a.colour)), "{a} is present");
        assert_eq!(a.action, t.action);
        seen.insert((a.shape, a.colour));
    }
    assert!(seen.len() >= 2, "the negatives rotate: {seen:?}");
    let all: Vec<_> = TaskSpec::PAPER
        .iter()
        .map(|p| (p.shape, p.colour))
        .collect();
    assert!(absent_paper_task(t, &all, 0).is_none());
}

#[test]
fn the_masked_frame_classifier_cannot_see_what_the_mask_hides() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny(Method::AsorEa);
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 15);
    let att = model.attention.as_ref().unwrap();
    let (s, a) = (cfg.size, cfg.att_side());
    let n = 2;
    // A mask open on the top-left quarter of the cells only.
    let mut m = vec![0f32; n * a * a];
    for i in 0..n {
        for y in 0..a / 2 {
            for x in 0..a / 2 {
                m[i * a * a + y * a + x] = 1.0;
            }
        }
    }
    let mask = Tensor::from_vec(m, (n, a * a), &dev).unwrap();
    let up = layers::resize(&mask.reshape((n, a, a)).unwrap(), s, s)
        .unwrap()
        .unsqueeze(1)
        .unwrap();
    let x1 = Tensor::from_vec(blobs(n, s, 1), (n, 3, s, s), &dev).unwrap();
    let x2 = Tensor::from_vec(blobs(n, s, 2), (n, 3, s, s), &dev).unwrap();
    // Same pixels inside the mask, other pixels outside it.
    let inside = up.broadcast_as(x1.shape()).unwrap();
    let keep = inside.gt(0.0f32).unwrap();
    let x2 = keep.where_cond(&x1, &x2).unwrap();
    let logits = |x: &Tensor| {
        let masked = x.broadcast_mul(&up).unwrap();
        let (sh, co) = att.classify_masked(&masked, &mask, Mode::Eval).unwrap();
        let mut v: Vec<f32> = sh.flatten_all().unwrap().to_vec1().unwrap();
        v.extend(co.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        v
    };
    let (l1, l2) = (logits(&x1), logits(&x2));
    // Bit for bit: the masked frames are the same tensors.
    assert_eq!(l1, l2);
    // Other pixels inside the mask do change them (the test can fail).
    let x3 = Tensor::from_vec(blobs(n, s, 3), (n, 3, s, s), &dev).unwrap();
    let x3 = keep.where_cond(&x3, &x1).unwrap();
    let l3 = logits(&x3);
    assert_ne!(l1, l3);
}

#[test]
fn the_local_classifier_reads_only_near_the_open_cells_and_not_the_masks_size() {
    let dev = Device::Cpu;
    let mut cfg = ModelConfig::tiny(Method::AsorEa);
    cfg.local_classifier = true;
    let (vm, model) = checkpoint::trainable(&cfg, None, &dev).unwrap();
    seed_weights(&vm, 19);
    let att = model.attention.as_ref().unwrap();
    assert!(att.has_local_classifier());
    let (s, a) = (cfg.size, cfg.att_side());
    // One open cell, the top-left one; its features see pixels [0, 8)².
    let mut m = vec![0f32; a * a];
    m[0] = 1.0;
    let mask = Tensor::from_vec(m.clone(), (1, a * a), &dev).unwrap();
    let x = blobs(1, s, 21);
    let logits = |x: &[f32], mask: &Tensor| {
        let t = Tensor::from_vec(x.to_vec(), (1, 3, s, s), &dev).unwrap();
        let (sh, co) = att.classify_local(&t, mask, Mode::Eval).unwrap().unwrap();
        let mut v: Vec<f32> = sh.flatten_all().unwrap().to_vec1().unwrap();
        v.extend(co.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        v
    };
    let base = logits(&x, &mask);
    let edit = |x0: usize, y0: usize| {
        let mut y = x.clone();
        for c in 0..3 {
            for py in y0..y0 + 4 {
                for px in x0..x0 + 4 {
                    y[(c * s + py) * s + px] = 0.9;
                }
            }
        }
        y
    };
    assert_eq!(
        logits(&edit(s - 8, s - 8), &mask),
        base,
        "a far pixel leaked in"
    );
    assert_ne!(
        logits(&edit(2, 2), &mask),
        base,
        "the open cell is not read"
    );
    // A mean, not a sum: half the weight, the same answer (up to the 1e-3).
    let half = Tensor::from_vec(m.iter().map(|v| v * 0.5).collect(), (1, a * a), &dev).unwrap();
    for (p, q) in logits(&x, &half).iter().zip(&base) {
        assert!((p - q).abs() < 1e-2 * (1.0 + q.abs()), "{p} vs {q}");
    }
}
