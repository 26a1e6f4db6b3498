//! Latency statistics for benchmark and run reports.
//!
//! Tail latency (p95/p99) is what decides whether a model fits a frame budget on an edge CPU,
//! so every sample is kept and percentiles are exact, computed like `numpy.percentile`'s default
//! (linear interpolation between the closest ranks) so numbers compare with Python tooling.

use std::time::Duration;

use serde::{Deserialize, Serialize};

/// Collects per-frame durations.
#[derive(Debug, Clone, Default)]
pub struct LatencyStats {
    samples: Vec<Duration>,
}

/// A serialisable summary; every time is in milliseconds. All zero when there are no samples
/// (JSON has no NaN).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LatencySummary {
    pub count: usize,
    pub mean_ms: f64,
    pub min_ms: f64,
    pub max_ms: f64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
}

impl LatencyStats {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn record(&mut self, d: Duration) {
        self.samples.push(d);
    }

    pub fn count(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn samples(&self) -> &[Duration] {
        &self.samples
    }

    pub fn min(&self) -> Option<Duration> {
        self.samples.iter().min().copied()
    }

    pub fn max(&self) -> Option<Duration> {
        self.samples.iter().max().copied()
    }

    pub fn mean(&self) -> Option<Duration> {
        if self.samples.is_empty() {
            return None;
        }
        let total: f64 = self.samples.iter().map(Duration::as_secs_f64).sum();
        Some(Duration::from_secs_f64(total / self.samples.len() as f64))
    }

    /// The `q`-th percentile (`q` in 0..=100, clamped), numpy's default linear method.
    pub fn percentile(&self, q: f64) -> Option<Duration> {
        let sorted = self.sorted_ms();
        percentile_sorted(&sorted, q).map(|ms| Duration::from_secs_f64(ms / 1e3))
    }

    /// Samples in milliseconds, ascending. Going through nanoseconds keeps whole-millisecond
    /// samples exact (20 ms is exactly 20.0), which makes reports and golden tests tidy.
    fn sorted_ms(&self) -> Vec<f64> {
        let mut v: Vec<f64> = self.samples.iter().map(|d| d.as_nanos() as f64 / 1e6).collect();
        v.sort_by(f64::total_cmp);
        v
    }

    pub fn summary(&self) -> LatencySummary {
        let sorted = self.sorted_ms();
        let ms = |v: Option<f64>| v.unwrap_or(0.0);
        let mean = (!sorted.is_empty()).then(|| sorted.iter().sum::<f64>() / sorted.len() as f64);
        LatencySummary {
            count: sorted.len(),
            mean_ms: ms(mean),
            min_ms: ms(sorted.first().copied()),
            max_ms: ms(sorted.last().copied()),
            p50_ms: ms(percentile_sorted(&sorted, 50.0)),
            p95_ms: ms(percentile_sorted(&sorted, 95.0)),
            p99_ms: ms(percentile_sorted(&sorted, 99.0)),
        }
    }
}

impl Extend<Duration> for LatencyStats {
    fn extend<I: IntoIterator<Item = Duration>>(&mut self, iter: I) {
        self.samples.extend(iter);
    }
}

impl FromIterator<Duration> for LatencyStats {
    fn from_iter<I: IntoIterator<Item = Duration>>(iter: I) -> Self {
        LatencyStats { samples: iter.into_iter().collect() }
    }
}

/// Percentile of ascending `sorted` values, numpy's default ("linear"): the value at rank
/// `q/100 * (n-1)`, interpolated between the two closest ranks. `None` when empty.
pub(crate) fn percentile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    let last = sorted.len().checked_sub(1)?;
    let rank = (q.clamp(0.0, 100.0) / 100.0) * last as f64;
    let lo = rank.floor() as usize;
    let hi = (lo + 1).min(last);
    let frac = rank - lo as f64;
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * frac)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: f64) -> Duration {
        Duration::from_secs_f64(v / 1e3)
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn stats_golden_one_to_ten_ms() {
        // numpy.percentile([1..10], [50, 95, 99]) = 5.5, 9.55, 9.91
        let stats: LatencyStats = (1..=10).rev().map(|v| ms(v as f64)).collect();
        let s = stats.summary();
        assert_eq!(s.count, 10);
        for (got, want) in [
            (s.mean_ms, 5.5),
            (s.min_ms, 1.0),
            (s.max_ms, 10.0),
            (s.p50_ms, 5.5),
            (s.p95_ms, 9.55),
            (s.p99_ms, 9.91),
        ] {
            assert!(close(got, want), "got {got}, want {want}: {s:?}");
        }
        assert_eq!(stats.min(), Some(ms(1.0)));
        assert_eq!(stats.max(), Some(ms(10.0)));
        assert!((stats.mean().unwrap().as_secs_f64() - 0.0055).abs() < 1e-9);
    }

    #[test]
    fn stats_golden_numpy_examples() {
        // numpy.percentile([15, 20, 35, 40, 50], q) for q = 0, 5, 30, 40, 50, 100
        let stats: LatencyStats = [35.0, 15.0, 50.0, 20.0, 40.0].into_iter().map(ms).collect();
        for (q, want) in
            [(0.0, 15.0), (5.0, 16.0), (30.0, 23.0), (40.0, 29.0), (50.0, 35.0), (100.0, 50.0)]
        {
            let got = stats.percentile(q).unwrap().as_secs_f64() * 1e3;
            assert!((got - want).abs() < 1e-6, "q={q}: got {got}, want {want}");
        }
        // [1, 2, 3, 4]: p95 = 3.85, p99 = 3.97
        let s = LatencyStats::from_iter([1.0, 2.0, 3.0, 4.0].map(ms)).summary();
        assert!(
            close(s.p50_ms, 2.5)
                && (s.p95_ms - 3.85).abs() < 1e-9
                && (s.p99_ms - 3.97).abs() < 1e-9,
            "{s:?}"
        );
    }

    #[test]
    fn stats_single_and_empty() {
        let mut stats = LatencyStats::new();
        assert!(stats.is_empty() && stats.percentile(50.0).is_none() && stats.mean().is_none());
        let s = stats.summary();
        assert_eq!(
            s,
            LatencySummary {
                count: 0,
                mean_ms: 0.0,
                min_ms: 0.0,
                max_ms: 0.0,
                p50_ms: 0.0,
                p95_ms: 0.0,
                p99_ms: 0.0
            }
        );
        stats.record(Duration::from_micros(2500));
        let s = stats.summary();
        assert_eq!(s.count, 1);
        assert!(
            [s.mean_ms, s.min_ms, s.max_ms, s.p50_ms, s.p95_ms, s.p99_ms]
                .iter()
                .all(|&v| close(v, 2.5)),
            "{s:?}"
        );
    }

    #[test]
    fn stats_summary_serialises_in_milliseconds() {
        let mut stats = LatencyStats::new();
        stats.extend([Duration::from_millis(10), Duration::from_millis(20)]);
        let json = serde_json::to_value(stats.summary()).unwrap();
        assert_eq!(json["count"], 2);
        assert_eq!(json["mean_ms"], 15.0);
        assert_eq!(json["max_ms"], 20.0);
        assert!((json["p95_ms"].as_f64().unwrap() - 19.5).abs() < 1e-9);
        let back: LatencySummary = serde_json::from_value(json).unwrap();
        assert_eq!(back, stats.summary());
    }
}
