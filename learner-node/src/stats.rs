//! Paired comparisons over evaluation starts: percentile-bootstrap confidence
//! intervals of a mean and of a ratio of means.
//!
//! Every policy is evaluated from the same starts, so policy A's value at start
//! i and policy B's at start i form a pair. Resampling whole starts (with
//! replacement) keeps those pairs together. The resamples come from a seeded
//! stream, so the same samples and seed always give the same interval.
//!
//! ```
//! use learner_node::stats::{bootstrap_mean, RESAMPLES};
//! let gain_db = [1.1, 0.7, 1.6, 0.9, 1.3, 0.4, 1.2, 1.0];
//! let e = bootstrap_mean(&gain_db, RESAMPLES, 7).unwrap();
//! assert!(e.ci95[0] > 0.0 && e.ci95[0] <= e.mean && e.mean <= e.ci95[1]);
//! ```

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Resamples the report's intervals use.
pub const RESAMPLES: usize = 2000;

/// A statistic of the whole sample with its 95 % percentile-bootstrap interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The statistic on the sample itself: the mean, or for a ratio the ratio of the means.
    pub mean: f64,
    /// [2.5 %, 97.5 %] percentiles of the statistic over the resamples.
    pub ci95: [f64; 2],
}

impl Estimate {
    /// Whether the whole interval lies above `x`.
    pub fn above(&self, x: f64) -> bool {
        self.ci95[0] > x
    }

    /// Whether the whole interval lies below `x`.
    pub fn below(&self, x: f64) -> bool {
        self.ci95[1] < x
    }
}

/// An accuracy of `right` out of `n` with its 95 % Wilson score interval
/// (`None` for `n` = 0). Unlike the normal approximation it stays inside
/// [0, 1] and is honest for the few dozen pairs a reward model is judged on.
pub fn wilson(right: usize, n: usize) -> Option<Estimate> {
    if n == 0 {
        return None;
    }
    let (k, n) = (right as f64, n as f64);
    let z = 1.959_963_984_540_054;
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    Some(Estimate {
        mean: p,
        ci95: [(centre - half).max(0.0), (centre + half).min(1.0)],
    })
}

/// Why no interval could be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum StatsError {
    #[error("a bootstrap interval needs at least 2 samples (got {got})")]
    TooFewSamples { got: usize },
    #[error("a bootstrap interval needs at least 100 resamples (got {got})")]
    TooFewResamples { got: usize },
    #[error("paired samples must have the same length (got {left} and {right})")]
    LengthMismatch { left: usize, right: usize },
    #[error("sample {index} is not a finite number ({value})")]
    NotFinite { index: usize, value: f64 },
    #[error("the denominator's mean is not positive ({mean}) in the sample or in {resamples} of the resamples: the ratio has no bounded interval")]
    DenominatorNotPositive { mean: f64, resamples: usize },
}

fn check(values: &[f64], resamples: usize) -> Result<(), StatsError> {
    if values.len() < 2 {
        return Err(StatsError::TooFewSamples { got: values.len() });
    }
    if resamples < 100 {
        return Err(StatsError::TooFewResamples { got: resamples });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(StatsError::NotFinite {
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

/// Linear interpolation between order statistics (R's type 7); `sorted` is not empty.
fn percentile(sorted: &[f64], q: f64) -> f64 {
    let h = (sorted.len() - 1) as f64 * q;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The statistic over `resamples` resamples of `n` indices drawn with replacement, and its interval.
fn bootstrap(
    n: usize,
    resamples: usize,
    seed: u64,
    statistic: impl Fn(&mut dyn Iterator<Item = usize>) -> f64,
    whole: f64,
) -> Estimate {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut stats: Vec<f64> = (0..resamples)
        .map(|_| {
            let mut draw = (0..n)
                .map(|_| rng.random_range(0..n))
                .collect::<Vec<_>>()
                .into_iter();
            statistic(&mut draw)
        })
        .collect();
    stats.sort_by(f64::total_cmp);
    Estimate {
        mean: whole,
        ci95: [percentile(&stats, 0.025), percentile(&stats, 0.975)],
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// The mean of `values` (e.g. per-start differences) with its 95 % interval.
pub fn bootstrap_mean(values: &[f64], resamples: usize, seed: u64) -> Result<Estimate, StatsError> {
    check(values, resamples)?;
    let n = values.len();
    Ok(bootstrap(
        n,
        resamples,
        seed,
        |draw| draw.map(|i| values[i]).sum::<f64>() / n as f64,
        mean(values),
    ))
}

/// The paired differences `a[i] − b[i]`, checked for equal lengths.
pub fn paired_differences(a: &[f64], b: &[f64]) -> Result<Vec<f64>, StatsError> {
    if a.len() != b.len() {
        return Err(StatsError::LengthMismatch {
            left: a.len(),
            right: b.len(),
        });
    }
    Ok(a.iter().zip(b).map(|(x, y)| x - y).collect())
}

/// mean(`num`) / mean(`den`) over paired samples, with its 95 % interval
/// (each resample keeps the pairs together). The denominator's mean must be
/// positive in the sample and in every resample.
pub fn bootstrap_ratio_of_means(
    num: &[f64],
    den: &[f64],
    resamples: usize,
    seed: u64,
) -> Result<Estimate, StatsError> {
    paired_differences(num, den)?;
    check(num, resamples)?;
    check(den, resamples)?;
    let n = num.len();
    let whole_den = mean(den);
    let bad = std::cell::Cell::new(0usize);
    let e = bootstrap(
        n,
        resamples,
        seed,
        |draw| {
            let (s_num, s_den) = draw.fold((0.0, 0.0), |(a, b), i| (a + num[i], b + den[i]));
            if s_den <= 0.0 {
                bad.set(bad.get() + 1);
            }
            s_num / s_den
        },
        mean(num) / whole_den,
    );
    if whole_den <= 0.0 || bad.get() > 0 {
        return Err(StatsError::DenominatorNotPositive {
            mean: whole_den,
            resamples: bad.get(),
        });
    }
    Ok(e)
}

/// Spearman's rank correlation of paired samples (ties take their mean
/// rank); `None` for fewer than 3 pairs or a constant sample.
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    if a.len() != b.len() || a.len() < 3 {
        return None;
    }
    fn ranks(x: &[f64]) -> Vec<f64> {
        let mut idx: Vec<usize> = (0..x.len()).collect();
        idx.sort_by(|&i, &j| x[i].total_cmp(&x[j]));
        let mut r = vec![0.0; x.len()];
        let mut i = 0;
        while i < idx.len() {
            let mut j = i;
            while j + 1 < idx.len() && x[idx[j + 1]] == x[idx[i]] {
                j += 1;
            }
            for &k in &idx[i..=j] {
                r[k] = (i + j) as f64 / 2.0 + 1.0;
            }
            i = j + 1;
        }
        r
    }
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let mean = (n + 1.0) / 2.0;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        sab += (x - mean) * (y - mean);
        saa += (x - mean) * (x - mean);
        sbb += (y - mean) * (y - mean);
    }
    (saa > 0.0 && sbb > 0.0).then(|| sab / (saa * sbb).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_hand_worked_values() {
        // 40 of 48: p = 0.833, Wilson 95 % [0.7042, 0.9130] (worked by hand in Python).
        let e = wilson(40, 48).unwrap();
        assert!((e.mean - 40.0 / 48.0).abs() < 1e-12);
        assert!((e.ci95[0] - 0.7042).abs() < 1e-3, "{e:?}");
        assert!((e.ci95[1] - 0.9130).abs() < 1e-3, "{e:?}");
        // All right: the interval still leaves room below 1 and ends at 1.
        let all = wilson(10, 10).unwrap();
        assert!(
            (all.ci95[0] - 0.7225).abs() < 1e-3 && all.ci95[1] > 0.9999,
            "{all:?}"
        );
        assert!(wilson(0, 0).is_none());
    }

    /// `n` draws of `shift` + uniform noise in [−1, 1].
    fn shifted(n: usize, shift: f64, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| shift + rng.random_range(-1.0..1.0))
            .collect()
    }

    #[test]
    fn a_known_shift_lies_inside_the_interval_and_the_interval_excludes_zero() {
        let e = bootstrap_mean(&shifted(30, 1.5, 1), RESAMPLES, 9).unwrap();
        assert!(e.ci95[0] < 1.5 && 1.5 < e.ci95[1], "{e:?}");
        assert!(e.above(0.0), "{e:?}");
        // About ±2 standard errors of uniform noise (σ = 0.577, n = 30): ±0.21.
        let width = e.ci95[1] - e.ci95[0];
        assert!((0.3..0.55).contains(&width), "{e:?}");
    }

    #[test]
    fn a_zero_difference_sample_has_an_interval_around_zero() {
        let a = shifted(16, 20.0, 2);
        let diff = paired_differences(&a, &a).unwrap();
        assert_eq!(
            bootstrap_mean(&diff, RESAMPLES, 3).unwrap().ci95,
            [0.0, 0.0]
        );
        // Noise without a shift: zero is inside, the interval is not a point.
        let e = bootstrap_mean(&shifted(16, 0.0, 4), RESAMPLES, 3).unwrap();
        assert!(
            !e.above(0.0) && !e.below(0.0) && e.ci95[1] > e.ci95[0],
            "{e:?}"
        );
    }

    #[test]
    fn intervals_cover_the_true_mean_about_95_times_in_100() {
        let covered = (0..300)
            .filter(|&k| {
                let e = bootstrap_mean(&shifted(25, 0.7, 100 + k), 1000, k).unwrap();
                e.ci95[0] <= 0.7 && 0.7 <= e.ci95[1]
            })
            .count();
        // The percentile bootstrap runs a little narrow at n = 25 (about 93 %).
        assert!((255..=297).contains(&covered), "{covered} of 300");
    }

    #[test]
    fn the_same_seed_gives_the_same_interval_and_another_seed_another() {
        let v = shifted(12, 0.3, 5);
        let e = bootstrap_mean(&v, RESAMPLES, 11).unwrap();
        assert_eq!(e, bootstrap_mean(&v, RESAMPLES, 11).unwrap());
        let other = bootstrap_mean(&v, RESAMPLES, 12).unwrap();
        assert_eq!(e.mean, other.mean);
        assert_ne!(e.ci95, other.ci95);
    }

    #[test]
    fn ratio_of_means_keeps_pairs_together() {
        let den = shifted(16, 3.0, 6);
        let num: Vec<f64> = den.iter().map(|d| 0.6 * d).collect();
        // Every resample of exact pairs has the same ratio.
        let e = bootstrap_ratio_of_means(&num, &den, RESAMPLES, 1).unwrap();
        assert!((e.mean - 0.6).abs() < 1e-12, "{e:?}");
        assert!((e.ci95[0] - 0.6).abs() < 1e-12 && (e.ci95[1] - 0.6).abs() < 1e-12);
        // Shuffled, the pairs no longer cancel: the interval opens.
        let mut shuffled = num.clone();
        shuffled.reverse();
        let e = bootstrap_ratio_of_means(&shuffled, &den, RESAMPLES, 1).unwrap();
        assert!(e.ci95[0] < 0.6 && 0.6 < e.ci95[1] && e.ci95[1] - e.ci95[0] > 0.01);
    }

    #[test]
    fn bad_samples_are_refused_with_what_is_wrong() {
        assert_eq!(
            bootstrap_mean(&[1.0], RESAMPLES, 0),
            Err(StatsError::TooFewSamples { got: 1 })
        );
        assert_eq!(
            bootstrap_mean(&[1.0, 2.0], 10, 0),
            Err(StatsError::TooFewResamples { got: 10 })
        );
        let e = bootstrap_mean(&[1.0, f64::NAN, 2.0], RESAMPLES, 0).unwrap_err();
        assert!(e.to_string().contains("sample 1"), "{e}");
        assert_eq!(
            paired_differences(&[1.0, 2.0], &[1.0]),
            Err(StatsError::LengthMismatch { left: 2, right: 1 })
        );
        let e = bootstrap_ratio_of_means(&[1.0, 1.0, 1.0], &[1.0, -1.0, 0.5], RESAMPLES, 0)
            .unwrap_err();
        assert!(
            matches!(e, StatsError::DenominatorNotPositive { resamples, .. } if resamples > 0),
            "{e}"
        );
    }

    #[test]
    fn spearman_ranks_with_ties_and_refuses_what_has_no_ranking() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert!((spearman(&a, &[10.0, 20.0, 30.0, 40.0, 50.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((spearman(&a, &[5.0, 4.0, 3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        // Monotone but not linear: still 1.
        assert!((spearman(&a, &[1.0, 8.0, 27.0, 64.0, 125.0]).unwrap() - 1.0).abs() < 1e-12);
        // Pearson of the ranks 1..5 and 2, 1, 3.5, 3.5, 5, by hand: 0.8720815992723809.
        let r = spearman(&a, &[2.0, 1.0, 4.0, 4.0, 5.0]).unwrap();
        assert!((r - 0.872_081_599_272_380_9).abs() < 1e-12, "{r}");
        assert_eq!(spearman(&a, &[1.0; 5]), None);
        assert_eq!(spearman(&a[..2], &a[..2]), None);
    }
}
