//! Binomial confidence intervals.

/// The Wilson score interval of `successes` out of `trials` at normal
/// quantile `z` (1.96 for 95 %), clamped to `[0, 1]`. With no trials the
/// interval is the whole `[0, 1]`.
pub fn wilson(successes: usize, trials: usize, z: f64) -> (f64, f64) {
    if trials == 0 {
        return (0.0, 1.0);
    }
    let n = trials as f64;
    let p = successes.min(trials) as f64 / n;
    let z2 = z * z;
    let d = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / d;
    let half = z / d * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::wilson;

    fn close(a: (f64, f64), b: (f64, f64)) -> bool {
        (a.0 - b.0).abs() < 1e-4 && (a.1 - b.1).abs() < 1e-4
    }

    #[test]
    fn wilson_matches_known_values() {
        // Reference values from the closed form, checked against published tables.
        for (k, n, want) in [
            (0, 20, (0.0, 0.161130)),
            (10, 20, (0.299295, 0.700705)),
            (20, 20, (0.838870, 1.0)),
            (1, 10, (0.017876, 0.404156)),
            (9, 10, (0.595844, 0.982124)),
            (45, 50, (0.786395, 0.956525)),
        ] {
            let got = wilson(k, n, 1.96);
            assert!(close(got, want), "{k}/{n}: {got:?} vs {want:?}");
        }
        assert_eq!(wilson(0, 0, 1.96), (0.0, 1.0));
        // Wider at higher confidence, narrower with more trials.
        let (a, b) = wilson(10, 20, 2.576);
        assert!(a < 0.2993 && b > 0.7007);
        let (a, b) = wilson(100, 200, 1.96);
        assert!(a > 0.2993 && b < 0.7007);
    }
}
