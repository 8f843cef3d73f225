use super::*;
use asor_model::{Method, ModelConfig};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};

fn model() -> AsorModel {
    let vb = VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu);
    AsorModel::new(&ModelConfig::tiny(Method::AsorEa), vb, false).unwrap()
}

fn task(t: &str) -> TaskSpec {
    t.parse().unwrap()
}

fn latent(episode: u64, k: usize, dz: usize) -> Latent {
    let z: Vec<f32> = (0..dz)
        .map(|i| ((i + 3 * k) % 7) as f32 / 7.0 - 0.5)
        .collect();
    Latent {
        header: Header {
            episode_id: episode,
            frame_id: k as u64,
            ..Header::new("vision")
        },
        z: z.clone(),
        mean: z,
        logstd: vec![0.0; dz],
        input_error: 0.0,
    }
}

fn rows(c: &mut Core, episode: u64, n: usize) -> Vec<[f32; 7]> {
    let dz = ModelConfig::tiny(Method::AsorEa).dz;
    (0..n)
        .map(|k| c.on_latent(&latent(episode, k, dz)).unwrap().row)
        .collect()
}

#[test]
fn the_state_restarts_with_each_episode() {
    let mut c = Core::new(model(), None);
    let dz = ModelConfig::tiny(Method::AsorEa).dz;
    assert!(matches!(
        c.on_latent(&latent(1, 0, dz)),
        Err(Dropped::NoTask)
    ));
    c.start(task("pick up the red bowl")).unwrap();
    let first = rows(&mut c, 1, 4);
    assert!(first.iter().flatten().all(|v| v.is_finite()));
    assert_eq!((c.steps(), c.resets()), (4, 1));
    // A new episode starts from a fresh state: the same latents give the same rows.
    c.start(task("pick up the red bowl")).unwrap();
    assert_eq!(rows(&mut c, 2, 4), first);
    assert_eq!(c.resets(), 2);
    // The state carries: step 2 of a sequence differs from step 1 of a fresh one
    // given the same latent (the LSTM remembers).
    c.start(task("pick up the red bowl")).unwrap();
    let a = c.on_latent(&latent(3, 1, dz)).unwrap().row;
    assert_ne!(a, first[1], "a fresh state must not equal a carried one");
}

#[test]
fn a_latent_of_the_wrong_size_is_dropped() {
    let mut c = Core::new(model(), None);
    c.start(task("push the blue ring")).unwrap();
    let dz = ModelConfig::tiny(Method::AsorEa).dz;
    assert!(matches!(
        c.on_latent(&latent(1, 0, dz + 1)),
        Err(Dropped::Mismatch(_))
    ));
    let c2 = c.on_latent(&latent(1, 0, dz)).unwrap();
    assert_eq!(c2.header.source, SERVICE.name);
}

#[test]
fn commands_carry_the_calibrated_confidence_of_the_spread_and_the_input_error() {
    let dz = ModelConfig::tiny(Method::AsorEa).dz;
    // One set of weights for both cores.
    let vm = VarMap::new();
    let same = || {
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        AsorModel::new(&ModelConfig::tiny(Method::AsorEa), vb, false).unwrap()
    };
    let mut bare = Core::new(same(), None);
    bare.start(task("pick up the red bowl")).unwrap();
    let mut l = latent(1, 0, dz);
    l.input_error = 0.02;
    let c = bare.on_latent(&l).unwrap().confidence;
    assert!(c.spread > 0.0 && c.spread.is_finite(), "{c:?}");
    assert_eq!((c.input_error, c.margin), (0.02, None));
    // Calibrated at exactly these signals: margin 0; a worse input error
    // lowers it by the log ratio.
    let cal = asor_model::Calibration {
        quantile: 0.99,
        spread_q: c.spread,
        input_error_q: 0.02,
        frames: 1,
        episodes: 1,
        seed: 0,
    };
    let mut core = Core::new(same(), Some(cal));
    core.start(task("pick up the red bowl")).unwrap();
    let m = core.on_latent(&l).unwrap().confidence.margin.unwrap();
    assert!(m.abs() < 1e-5, "{m}");
    core.start(task("pick up the red bowl")).unwrap();
    l.input_error = 0.08;
    let m = core.on_latent(&l).unwrap().confidence.margin.unwrap();
    assert!((m + 4f32.ln()).abs() < 1e-4, "{m}");
}
