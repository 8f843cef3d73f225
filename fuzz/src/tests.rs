//! The seed corpus (`fuzz/seeds/TARGET/`) replayed through every target, and
//! a seeded mutation sweep around it: the stable toolchain's share of the
//! fuzzing, in every test run. The coverage-guided runs are `cargo fuzz`'s.

use std::path::{Path, PathBuf};

use asor_proto::{
    Colour, Frame, Header, MotorCommand, PROTOCOL_VERSION, Shape, TaskMsg, TaskSpec, Tensor, encode,
};
use asor_world::Rng;

use super::TARGETS;

fn seeds_dir(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("seeds")
        .join(target)
}

fn seeds(target: &str) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(seeds_dir(target))
        .unwrap_or_else(|e| panic!("{}: {e}", seeds_dir(target).display()))
        .map(|e| {
            let p = e.unwrap().path();
            (p.display().to_string(), std::fs::read(&p).unwrap())
        })
        .collect();
    out.sort();
    out
}

/// The wire seeds: one small message of each kind the pipeline's hot path
/// carries, written by [`write_proto_seeds`].
fn proto_seeds() -> Vec<(&'static str, Vec<u8>)> {
    let header = |source: &str| Header {
        version: PROTOCOL_VERSION,
        seq: 3,
        capture_ns: 1_700_000_000_000,
        frame_id: 9,
        episode_id: 2,
        model: 0x5eed,
        source: source.into(),
    };
    let task = TaskSpec::new(asor_proto::Action::Push, Shape::Box, Colour::Blue);
    vec![
        (
            "frame",
            encode(&Frame {
                header: header("camera"),
                width: 2,
                height: 2,
                rgb: (0..12).collect(),
            }),
        ),
        (
            "task",
            encode(&TaskMsg {
                header: header("launcher"),
                task,
            }),
        ),
        (
            "motor",
            encode(&MotorCommand {
                header: header("motor"),
                row: [0.5, 0.25, 0.75, 0.5, 0.5, 0.5, 1.0],
                confidence: Default::default(),
            }),
        ),
        (
            "handover",
            encode(&asor_proto::Handover {
                header: header("launcher"),
                stage: asor_proto::HandoverStage::Switch,
                from: Some(asor_proto::Origin([1; 16])),
                to: asor_proto::Origin([2; 16]),
            }),
        ),
        (
            "replace",
            encode(&asor_proto::ReplaceRequest {
                header: header("replace"),
                request: 7,
                services: vec!["motor".into()],
                set: vec!["checkpoint=models/asor-ea-cpu".into()],
            }),
        ),
        (
            "tensor",
            Tensor::from_f32(&[2, 2], &[0.0, 1.0, -1.0, 0.5]).to_bytes(),
        ),
    ]
}

/// Rewrites `fuzz/seeds/proto/` after a protocol change:
/// `ASOR_WRITE_FUZZ_SEEDS=1 cargo test --release --workspace write_proto_seeds -- --ignored`.
#[test]
#[ignore = "writes the proto seed corpus"]
fn write_proto_seeds() {
    assert_eq!(std::env::var("ASOR_WRITE_FUZZ_SEEDS").as_deref(), Ok("1"));
    let dir = seeds_dir("proto");
    std::fs::create_dir_all(&dir).unwrap();
    for (name, bytes) in proto_seeds() {
        std::fs::write(dir.join(name), bytes).unwrap();
    }
}

#[test]
fn the_proto_seeds_are_current_messages() {
    let on_disk = seeds("proto");
    for (name, bytes) in proto_seeds() {
        let found = on_disk
            .iter()
            .find(|(p, _)| p.ends_with(&format!("/{name}")));
        assert_eq!(
            found.map(|(_, b)| b),
            Some(&bytes),
            "fuzz/seeds/proto/{name} is stale: rewrite it with write_proto_seeds"
        );
    }
}

/// One mutation of `seed`: bit flips, byte overwrites, insertions,
/// deletions, a truncation, or a splice with another seed.
fn mutate(rng: &mut Rng, seed: &[u8], other: &[u8]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        match rng.below(6) {
            0 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] ^= 1 << rng.below(8);
            }
            1 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] = [0, 0xff, 0x7f, 0x80, b'\r', b'"', b'{', b'9'][rng.below(8)];
            }
            2 => {
                let i = rng.below(v.len() + 1);
                v.insert(i, rng.next_u64() as u8);
            }
            3 if !v.is_empty() => {
                let i = rng.below(v.len());
                v.remove(i);
            }
            4 => v.truncate(rng.below(v.len() + 1)),
            _ => {
                let cut = rng.below(v.len() + 1);
                let from = rng.below(other.len() + 1);
                v.truncate(cut);
                v.extend_from_slice(&other[from..]);
            }
        }
    }
    v
}

/// Runs `check` on every seed and `mutations` mutations of each; the first
/// input that panics, if any.
fn sweep(
    check: fn(&[u8]),
    corpus: &[(String, Vec<u8>)],
    mutations: usize,
    rng: &mut Rng,
) -> Option<Vec<u8>> {
    for (i, (_, seed)) in corpus.iter().enumerate() {
        let other = &corpus[(i + 1) % corpus.len()].1;
        let inputs = std::iter::once(seed.clone())
            .chain((0..mutations).map(|_| mutate(rng, seed, other)))
            .collect::<Vec<_>>();
        for input in inputs {
            if std::panic::catch_unwind(|| check(&input)).is_err() {
                return Some(input);
            }
        }
    }
    None
}

#[test]
fn every_seed_and_its_mutations_pass_every_target() {
    for (t, (target, check)) in TARGETS.iter().enumerate() {
        let corpus = seeds(target);
        assert!(!corpus.is_empty(), "no seeds for {target}");
        let mut rng = Rng::derive(0xf022, t as u64);
        if let Some(input) = sweep(*check, &corpus, 3_000, &mut rng) {
            panic!("{target}: input {input:?} panicked");
        }
    }
}

/// The sweep finds a planted bug: a target that panics on one byte value.
#[test]
fn the_sweep_finds_a_planted_panic() {
    fn planted(data: &[u8]) {
        assert!(!data.contains(&0xee), "planted");
    }
    let mut rng = Rng::new(5);
    let found = sweep(planted, &seeds("ssc32"), 3_000, &mut rng);
    assert!(found.is_some_and(|i| i.contains(&0xee)));
}
