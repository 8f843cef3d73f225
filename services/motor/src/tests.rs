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
    let mut c = Core::new(model());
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
    let mut c = Core::new(model());
    c.start(task("push the blue ring")).unwrap();
    let dz = ModelConfig::tiny(Method::AsorEa).dz;
    assert!(matches!(
        c.on_latent(&latent(1, 0, dz + 1)),
        Err(Dropped::Mismatch(_))
    ));
    let c2 = c.on_latent(&latent(1, 0, dz)).unwrap();
    assert_eq!(c2.header.source, SERVICE.name);
}
