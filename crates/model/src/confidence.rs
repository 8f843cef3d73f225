//! A checkpoint's confidence calibration: the 99th percentiles of the
//! mixture's spread and of the generator's input error on held-out
//! demonstrations, stored beside the weights as `confidence.json`, which
//! turn the two raw signals of a step into [`Confidence::margin`].

use std::path::Path;

use asor_proto::Confidence;
use serde::{Deserialize, Serialize};

use crate::ModelError;

/// The calibration file's name, in the checkpoint directory.
pub const CALIBRATION_FILE: &str = "confidence.json";

/// The in-distribution share above which a frame counts as confident.
pub const QUANTILE: f64 = 0.99;

/// What `confidence.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The quantile of each signal taken (0.99: 1 % of the calibration
    /// frames have a negative margin on each signal).
    pub quantile: f64,
    /// The mixture spread's quantile.
    pub spread_q: f32,
    /// The input error's quantile.
    pub input_error_q: f32,
    /// Frames measured.
    pub frames: usize,
    /// Demonstrations they came from.
    pub episodes: usize,
    /// The held-out seed of their scenes.
    pub seed: u64,
}

/// The `q`-quantile of `v` (nearest rank on the sorted values); `None` if empty.
pub fn quantile(v: &[f32], q: f64) -> Option<f32> {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(f32::total_cmp);
    let i = ((q.clamp(0.0, 1.0) * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1;
    Some(s[i])
}

impl Calibration {
    /// The calibration of per-frame `spreads` and `input_errors`.
    pub fn from_samples(
        spreads: &[f32],
        input_errors: &[f32],
        episodes: usize,
        seed: u64,
    ) -> Result<Calibration, ModelError> {
        let (Some(spread_q), Some(input_error_q)) = (
            quantile(spreads, QUANTILE),
            quantile(input_errors, QUANTILE),
        ) else {
            return Err(ModelError::Input(
                "no frames to calibrate the confidence on".into(),
            ));
        };
        Ok(Calibration {
            quantile: QUANTILE,
            spread_q,
            input_error_q,
            frames: spreads.len().min(input_errors.len()),
            episodes,
            seed,
        })
    }

    /// The calibrated confidence of one step's raw signals.
    pub fn confidence(&self, spread: f32, input_error: f32) -> Confidence {
        Confidence::calibrated(spread, input_error, self.spread_q, self.input_error_q)
    }

    /// The calibration stored in checkpoint directory `dir`, if any.
    pub fn load(dir: &Path) -> Result<Option<Calibration>, ModelError> {
        let path = dir.join(CALIBRATION_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(ModelError::io(&path, e)),
        };
        let c: Calibration = serde_json::from_str(&text)
            .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
        if !(c.spread_q > 0.0 && c.input_error_q > 0.0) {
            return Err(ModelError::Config(format!(
                "{}: the quantiles must be positive",
                path.display()
            )));
        }
        Ok(Some(c))
    }

    /// Writes `confidence.json` into checkpoint directory `dir`.
    pub fn save(&self, dir: &Path) -> Result<(), ModelError> {
        let path = dir.join(CALIBRATION_FILE);
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
        std::fs::write(&path, text).map_err(|e| ModelError::io(&path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_quantile_is_the_nearest_rank() {
        let v: Vec<f32> = (1..=100).map(|i| i as f32).collect();
        assert_eq!(quantile(&v, 0.99), Some(99.0));
        assert_eq!(quantile(&v, 1.0), Some(100.0));
        assert_eq!(quantile(&v, 0.0), Some(1.0));
        assert_eq!(quantile(&[], 0.5), None);
        assert_eq!(quantile(&[f32::NAN, 2.0], 0.5), Some(2.0));
    }

    #[test]
    fn one_percent_of_the_calibration_frames_fall_below_zero_on_each_signal() {
        let spreads: Vec<f32> = (1..=1000).map(|i| i as f32 * 1e-4).collect();
        let errors: Vec<f32> = (1..=1000).rev().map(|i| i as f32 * 1e-3).collect();
        let c = Calibration::from_samples(&spreads, &errors, 10, 9001).unwrap();
        let below = |f: &dyn Fn(usize) -> Confidence| {
            (0..1000).filter(|&i| f(i).margin.unwrap() < 0.0).count()
        };
        // Each signal alone, the other at its smallest.
        assert_eq!(below(&|i| c.confidence(spreads[i], 1e-3)), 10);
        assert_eq!(below(&|i| c.confidence(1e-4, errors[i])), 10);
        // Both, independent orders: at most the union.
        let both = below(&|i| c.confidence(spreads[i], errors[i]));
        assert!((10..=20).contains(&both), "{both}");
        // A frame twice as spread as the quantile has margin −ln 2.
        let m = c.confidence(2.0 * c.spread_q, 0.0).margin.unwrap();
        assert!((m + 2f32.ln()).abs() < 1e-5, "{m}");
    }

    #[test]
    fn a_missing_file_is_none_and_a_bad_one_a_clear_error() {
        let d = std::env::temp_dir().join(format!("asor-cal-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        assert_eq!(Calibration::load(&d).unwrap(), None);
        let c = Calibration::from_samples(&[0.1, 0.2], &[0.3, 0.4], 1, 1).unwrap();
        c.save(&d).unwrap();
        assert_eq!(Calibration::load(&d).unwrap(), Some(c));
        std::fs::write(d.join(CALIBRATION_FILE), "{\"quantile\": 0.99}").unwrap();
        let e = Calibration::load(&d).unwrap_err().to_string();
        assert!(e.contains(CALIBRATION_FILE), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
