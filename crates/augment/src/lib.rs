//! Training inputs for ASOR: the model's preprocessing, the five image
//! streams of a training batch, and live synthetic clutter.
//!
//! Used by the trainer, the evaluator and the augmentor service, so it has
//! no candle, tokio or zenoh; its only randomness is [`asor_world::Rng`]
//! with an explicit seed.
//!
//! # The streams (paper §3 names, the authors' code names, our sources)
//!
//! | paper | authors' code (`get_next_batch`) | here ([`Batch`]) | built from |
//! |---|---|---|---|
//! | O_D: demonstrations without clutter | `images_dem` | `d` | `demos-clean/` episodes: sequences of `seq_len` frames `step_size` rows apart |
//! | O_DA: O_D + synthetic clutter | `images_dem_mix` | `da` | the same frames + 1–2 distractor cut-outs from `cutouts/`, one layout per sequence |
//! | O_E: empty table, robot only | (folder 6009) | (not a stream) | `empty/` stills |
//! | O_EA: O_E + the synthetic target | `images_single` | `ea` | an `empty/` still + the target's cut-out at a random cell |
//! | O_EAC: O_EA + synthetic clutter | `images_single_mix` | `eac` | the same image + 1–2 distractor cut-outs |
//! | O_RC: real clutter | `images_multi` (folders 6001–6008) | `rc` | a `real-clutter/` still whose label holds the target (rendered by the simulator, hence "real") |
//!
//! Every stream has one image per element (`seqs * seq_len` of them), as in
//! the authors' loader. The labels (task, joint targets) come from the demo
//! rows and are never changed by augmentation.
//!
//! # The authors' augmentation, and what we add
//!
//! * Paste (`seed-code.md` §4): [`asor_data::paste_in_cell`] with
//!   [`asor_data::PasteJitter::from_random`]: grid cell origin
//!   `(col, row) * size / 5`, offset `±size/32`, rotation `-15..=14`°, hard
//!   alpha; distinct cells without replacement; distinct distractor objects,
//!   never the target's shape and colour. Pasting happens on the source
//!   frame before resizing and the crop shift (the authors paste before the
//!   homography).
//! * Crop jitter (§1, the homography noise of ±10/224 of the width): one
//!   shift per demo sequence (all its frames, O_D and O_DA alike), one per
//!   still (O_EA and O_EAC share theirs, O_RC has its own). See
//!   [`Preprocess`] for why there is no mirror and no fixed keystone.
//! * Ours: a distractor layout may hide at most half of the target's
//!   visible pixels; otherwise it is redrawn ([`layout::draw_layout`]). For
//!   O_DA the target's pixels come from re-rendering the episode's first
//!   frame from its seed ([`Sources::episode_target`]); for O_EAC they are
//!   the pasted target's mask.
//! * Determinism: [`Sampler::batch`] is a pure function of the sources, the
//!   configuration, the seed and the batch index; sequences are spread over
//!   the tasks evenly (every run of `T` consecutive sequences holds each of
//!   the `T` tasks once).
#![deny(missing_docs)]

pub mod error;
pub mod layout;
pub mod live;
pub mod preprocess;
pub mod sampler;
pub mod sources;

#[cfg(test)]
mod fixture;
#[cfg(test)]
mod tests;

pub use error::AugmentError;
pub use layout::{Layout, LayoutItem, TargetMask};
pub use live::LiveClutter;
pub use preprocess::{Preprocess, chw_to_rgb};
pub use sampler::{Batch, ElementInfo, Sampler, SamplerConfig};
pub use sources::{EpisodeTarget, MaskSource, REAL_CLUTTER_CLEAN_DIR, Sources};
