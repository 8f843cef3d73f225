use super::*;
use asor_model::{Method, ModelConfig};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};

fn model(method: Method) -> AsorModel {
    let vb = VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu);
    AsorModel::new(&ModelConfig::tiny(method), vb, false).unwrap()
}

fn ring() -> TaskSpec {
    "push the blue ring".parse().unwrap()
}

fn attention(episode: u64, s: u32) -> Attention {
    let n = (3 * s * s) as usize;
    let v: Vec<f32> = (0..n).map(|i| ((i % 17) as f32 / 8.5) - 1.0).collect();
    Attention {
        header: Header {
            episode_id: episode,
            frame_id: 11,
            capture_ns: 99,
            ..Header::new("attention")
        },
        map: Tensor::from_f32(&[1, 1], &[1.0]),
        masked: Tensor::from_f32(&[3, s, s], &v),
    }
}

#[test]
fn latent_and_reconstruction_carry_the_frame() {
    for method in [Method::AsorEa, Method::AsorIa, Method::NoAttention] {
        let mut c = Core::new(model(method));
        let s = c.size();
        assert!(matches!(
            c.on_attention(&attention(1, s)),
            Err(Dropped::NoTask)
        ));
        c.start(ring()).unwrap();
        let o = c.on_attention(&attention(1, s)).unwrap();
        let dz = ModelConfig::tiny(method).dz;
        assert_eq!(o.latent.z.len(), dz);
        assert_eq!(o.latent.z, o.latent.mean, "z is the mean at run time");
        assert_eq!(o.reconstruction.image.shape, vec![3, s, s]);
        assert_eq!(
            (o.latent.header.frame_id, o.latent.header.capture_ns),
            (11, 99)
        );
        // Deterministic: the same input gives the same latent.
        let again = c.on_attention(&attention(1, s)).unwrap();
        assert_eq!(again.latent.mean, o.latent.mean);
    }
}

#[test]
fn a_masked_frame_of_the_wrong_shape_is_dropped() {
    let mut c = Core::new(model(Method::AsorEa));
    let s = c.size();
    c.start(ring()).unwrap();
    let mut a = attention(1, s);
    a.masked = Tensor::from_f32(&[3, s / 2, s / 2], &vec![0.0; (3 * s * s / 4) as usize]);
    assert!(matches!(c.on_attention(&a), Err(Dropped::Mismatch(_))));
}

#[test]
fn latent_statistics() {
    let l = Latent {
        header: Header::new("vision"),
        z: vec![1.0, -3.0],
        mean: vec![1.0, -3.0],
        logstd: vec![0.0, 0.0],
        input_error: 0.0,
    };
    assert_eq!(latent_stats(&l), (2.0, 1.0));
}
