//! The checks behind the fuzz targets in `fuzz_targets/`, one function per
//! decoder family. Each takes arbitrary bytes and panics only on a bug: a
//! decoder that panics itself, or accepts an input that does not survive a
//! round trip (what it decodes must encode back to what it read, or parse
//! back to the same value).
//!
//! `cargo +nightly fuzz run TARGET --features libfuzzer` drives them with
//! libFuzzer's coverage guidance (`fuzz/README.md`); the workspace's test
//! suite replays the seed corpus (`fuzz/seeds/`) and a seeded mutation sweep
//! through the same functions on the stable toolchain.

use std::path::Path;
use std::str::FromStr;

use asor_proto::{
    ArmState, Attention, Episode, Frame, Handover, Health, Latent, Message, MotorCommand, Origin,
    Reconstruction, ReplaceReport, ReplaceRequest, TaskMsg, TaskSpec, TensorView, decode,
    decode_segments, encode, peek,
};

/// A wire message as each of the twelve kinds, the envelope alone, a bare
/// tensor and an origin: whatever decodes must encode to the same bytes, and
/// the same bytes in pieces (as a transport reassembles them) must decode to
/// the same message or error as whole.
pub fn proto(data: &[u8]) {
    fn exact<M: Message + std::fmt::Debug>(data: &[u8]) {
        let whole = decode::<M>(data);
        if let Ok(m) = &whole {
            assert_eq!(encode(m), data, "{m:?} re-encodes to other bytes");
        }
        // Pieces whose sizes the input itself picks (1..=16 bytes, cycling).
        let step = 1 + usize::from(data.first().copied().unwrap_or(0) % 16);
        let pieces: Vec<&[u8]> = data.chunks(step).collect();
        assert_eq!(
            format!("{:?}", decode_segments::<M>(&pieces)),
            format!("{whole:?}"),
            "{:?} decodes otherwise in pieces of {step} bytes",
            M::KIND
        );
    }
    let _ = peek(data);
    exact::<Frame>(data);
    exact::<TaskMsg>(data);
    exact::<Attention>(data);
    exact::<Latent>(data);
    exact::<Reconstruction>(data);
    exact::<MotorCommand>(data);
    exact::<ArmState>(data);
    exact::<Health>(data);
    exact::<Episode>(data);
    exact::<Handover>(data);
    exact::<ReplaceRequest>(data);
    exact::<ReplaceReport>(data);
    if let Ok(t) = TensorView::parse(data) {
        assert_eq!(
            t.to_owned().to_bytes(),
            data,
            "a tensor re-encodes to other bytes"
        );
    }
    let _ = Origin::from_bytes(data);
}

/// SSC-32 bytes as the board reads them: one line parsed strictly (and a
/// parsed move formats back to itself), and the stream cut into two chunks
/// through the line decoder and the receiver, which count and skip what is
/// malformed and never leave the servos' range.
pub fn ssc32(data: &[u8]) {
    if let Ok(g) = asor_ssc32::GroupMove::parse(data) {
        let again = asor_ssc32::GroupMove::parse(g.format().as_bytes());
        assert_eq!(
            again.as_ref(),
            Ok(&g),
            "{g:?} does not format back to itself"
        );
    }
    let cut = data.first().map_or(0, |&b| usize::from(b)).min(data.len());
    let (a, b) = data.split_at(cut);
    let mut whole = asor_ssc32::LineDecoder::new();
    let mut lines = whole.push(a);
    lines.extend(whole.push(b));
    let mut rx = asor_ssc32::Receiver::new(asor_ssc32::Calibration::NONE, [1500; 6]);
    let mut moves = rx.push(a);
    moves.extend(rx.push(b));
    let bad = lines.iter().filter(|l| l.is_err()).count() as u64;
    assert_eq!(rx.malformed(), bad, "the receiver and the decoder disagree");
    assert!(moves.len() as u64 <= lines.len() as u64 - bad);
}

/// Text a person or a file gives the launcher: a launch profile (JSON5),
/// then, after a NUL byte, `--set` overrides one per line; and the same
/// bytes as a task sentence, which prints back to a sentence that parses to
/// the same task.
pub fn profile(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let (doc, sets) = text.split_once('\0').unwrap_or((text, ""));
    if let Ok(mut p) = asor_profile::Profile::parse(doc, "fuzz") {
        let sets: Vec<String> = sets.lines().map(str::to_owned).collect();
        let _ = p.apply_overrides(&sets);
    }
    if let Ok(t) = TaskSpec::from_str(text) {
        assert_eq!(t.to_string().parse::<TaskSpec>().as_ref(), Ok(&t));
    }
}

/// A dataset's files: the steps CSV (what parses writes back and parses to
/// the same rows) and `manifest.json` (what parses serialises and parses to
/// the same manifest).
pub fn dataset(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let at = Path::new("fuzz/steps.csv");
    if let Ok(steps) = asor_data::csv::parse_steps(text, at) {
        let again = asor_data::csv::parse_steps(&asor_data::csv::steps_to_string(&steps), at)
            .expect("written steps parse");
        assert_eq!(again, steps);
    }
    let at = Path::new("fuzz/manifest.json");
    if let Ok(m) = asor_data::Manifest::parse(text, at) {
        let json = serde_json::to_string(&m).expect("a manifest serialises");
        let again = asor_data::Manifest::parse(&json, at).expect("a written manifest parses");
        assert_eq!(again, m);
    }
}

/// A fuzz target's check.
pub type Check = fn(&[u8]);

/// The four targets by name, as `cargo fuzz` knows them.
pub const TARGETS: [(&str, Check); 4] = [
    ("proto", proto),
    ("ssc32", ssc32),
    ("profile", profile),
    ("dataset", dataset),
];

#[cfg(test)]
mod tests;
