use super::*;
use asor_model::{Method, ModelConfig};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};

fn model(method: Method) -> AsorModel {
    let vb = VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu);
    AsorModel::new(&ModelConfig::tiny(method), vb, false).unwrap()
}

fn bowl() -> TaskSpec {
    "pick up the red bowl".parse().unwrap()
}

fn frame(episode: u64, frame_id: u64, side: u32) -> Frame {
    Frame {
        header: Header {
            episode_id: episode,
            frame_id,
            capture_ns: 42_000 + frame_id,
            ..Header::new("augmentor")
        },
        width: side,
        height: side,
        rgb: (0..side * side * 3).map(|i| (i * 7 % 251) as u8).collect(),
    }
}

#[test]
fn frames_wait_for_a_task_and_keep_their_ids() {
    let mut c = Core::new(model(Method::AsorEa));
    let s = c.size();
    assert!(matches!(c.on_frame(&frame(1, 0, s)), Err(Dropped::NoTask)));
    c.start(bowl()).unwrap();
    let a = c.on_frame(&frame(1, 7, s)).unwrap();
    assert_eq!(
        (a.header.frame_id, a.header.episode_id, a.header.capture_ns),
        (7, 1, 42_007)
    );
    assert_eq!(a.header.source, SERVICE.name);
    let side = s / 8;
    assert_eq!(a.map.shape, vec![side, side]);
    assert_eq!(a.masked.shape, vec![3, s, s]);
    let map = a.map.to_f32_vec().unwrap();
    assert!(map.iter().all(|v| (0.0..=1.0).contains(v)));
}

#[test]
fn methods_without_attention_pass_the_frame_through() {
    let mut c = Core::new(model(Method::NoAttention));
    let s = c.size();
    c.start(bowl()).unwrap();
    let f = frame(3, 0, s);
    let a = c.on_frame(&f).unwrap();
    assert_eq!(a.map.shape, vec![1, 1]);
    assert_eq!(a.map.to_f32_vec().unwrap(), vec![1.0]);
    // The masked frame is the preprocessed frame: back to the same bytes.
    let back = chw_to_rgb(&a.masked.to_f32_vec().unwrap(), s as usize);
    let diff = back
        .iter()
        .zip(&f.rgb)
        .map(|(a, b)| a.abs_diff(*b))
        .max()
        .unwrap();
    assert!(diff <= 1, "max byte difference {diff}");
}

#[test]
fn a_frame_of_another_size_is_resized_and_a_torn_one_dropped() {
    let mut c = Core::new(model(Method::AsorEa));
    let s = c.size();
    c.start(bowl()).unwrap();
    let a = c.on_frame(&frame(1, 0, s * 2)).unwrap();
    assert_eq!(a.masked.shape, vec![3, s, s]);
    let mut torn = frame(1, 1, s);
    torn.rgb.truncate(10);
    assert!(matches!(c.on_frame(&torn), Err(Dropped::Mismatch(_))));
}

#[test]
fn overlay_follows_the_map() {
    let o = overlay(&[0.0, 1.0, 0.0, 0.0], 2, 4);
    assert_eq!(o.len(), 4 * 4 * 4);
    // Top-right quadrant attended, the rest transparent.
    let alpha = |x: usize, y: usize| o[(y * 4 + x) * 4 + 3];
    assert_eq!(alpha(3, 0), 170);
    assert_eq!(alpha(0, 0), 0);
    assert_eq!(alpha(3, 3), 0);
}
