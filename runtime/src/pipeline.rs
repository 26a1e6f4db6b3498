//! The frame loop every command shares: pull a frame, preprocess, infer, hand the depth map to the
//! sink. Bad frames are skipped and counted, never fatal; the caller decides the exit code.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::limits::{clip_line, MAX_SKIPPED_REASONS};

use crate::postprocess::{DepthMap, MIN_INVERSE};
use crate::session::Session;
use crate::sink::FrameSink;
use crate::source::FrameSource;
use crate::stats::{LatencyStats, LatencySummary};
use crate::{Error, Frame, Result};

/// One processed frame, as written by `--json`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FrameRecord {
    pub index: usize,
    pub name: String,
    pub source_width: u32,
    pub source_height: u32,
    /// Preprocess + network, the figure the latency statistics summarise.
    pub latency_ms: f64,
    pub inverse_depth_min: f32,
    pub inverse_depth_max: f32,
    /// `None` (JSON null) when the median pixel is beyond the depth range (inverse depth at or
    /// below [`MIN_INVERSE`]): "1000000 m" would be a made-up number.
    pub depth_median_m: Option<f32>,
}

/// What the loop reports after each frame.
pub enum Event<'a> {
    Done(&'a FrameRecord, &'a Frame, &'a DepthMap),
    Skipped(&'a Error),
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub model: String,
    pub source: String,
    pub frames: usize,
    pub skipped: usize,
    /// The first [`MAX_SKIPPED_REASONS`] reasons; `skipped` counts them all.
    pub skipped_reasons: Vec<String>,
    pub threads: usize,
    pub latency: LatencySummary,
    /// Set by the caller when a signal ended the run early (`"SIGINT"`, `"SIGTERM"`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stopped: Option<String>,
}

/// Skipped frames: all counted, the first [`MAX_SKIPPED_REASONS`] reasons kept.
#[derive(Debug, Default)]
pub struct SkipLog {
    pub count: usize,
    pub reasons: Vec<String>,
}

impl SkipLog {
    /// Counts one skipped frame; true while its reason is still kept (and worth printing).
    pub fn push(&mut self, reason: &str) -> bool {
        self.count += 1;
        if self.reasons.len() < MAX_SKIPPED_REASONS {
            self.reasons.push(clip_line(reason).into_owned());
            return true;
        }
        false
    }
}

fn median(values: &mut [f32]) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let mid = values.len() / 2;
    values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    values[mid]
}

/// Inverse depth is finite and non-negative; a model that outputs NaN, infinities or negative
/// values is broken (or not a depth model), and its frame is reported instead of written.
fn check_output_values(inverse: &[f32]) -> std::result::Result<(), String> {
    let nan = inverse.iter().filter(|v| v.is_nan()).count();
    let inf = inverse.iter().filter(|v| v.is_infinite()).count();
    let negative = inverse.iter().filter(|v| **v < 0.0 && v.is_finite()).count();
    if nan + inf + negative == 0 {
        return Ok(());
    }
    Err(format!(
        "the model's output is not an inverse-depth map: {nan} NaN, {inf} infinite and {negative} negative value(s) of {}",
        inverse.len()
    ))
}

/// The per-frame step every loop shares (this one and the live loop): preprocess, infer, and
/// describe the result. `latency_ms` is preprocess + network.
pub fn infer_frame(
    session: &Session,
    frame: &Frame,
) -> Result<(FrameRecord, DepthMap, std::time::Duration)> {
    let started = Instant::now();
    let depth =
        session.infer(&frame.rgb).map_err(|e| Error::bad_frame(&frame.name, e.to_string()))?;
    let elapsed = started.elapsed();
    check_output_values(&depth.inverse).map_err(|reason| Error::bad_frame(&frame.name, reason))?;
    let mut inverse = depth.inverse.clone();
    let median_inverse = median(&mut inverse);
    let record = FrameRecord {
        index: frame.index,
        name: frame.name.clone(),
        source_width: frame.rgb.width(),
        source_height: frame.rgb.height(),
        latency_ms: elapsed.as_secs_f64() * 1e3,
        inverse_depth_min: depth.inverse.iter().copied().fold(f32::INFINITY, f32::min),
        inverse_depth_max: depth.inverse.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        depth_median_m: (median_inverse > MIN_INVERSE).then(|| 1.0 / median_inverse),
    };
    Ok((record, depth, elapsed))
}

/// Runs `source` through `session` into `sink`, calling `on_event` after every frame.
/// Only sink (output) errors abort the run: they mean nothing more can be written.
pub fn run(
    session: &Session,
    source: &mut dyn FrameSource,
    sink: &mut dyn FrameSink,
    on_event: impl FnMut(Event<'_>),
) -> Result<RunSummary> {
    run_until(session, source, sink, &AtomicBool::new(false), on_event)
}

/// [`run`] that also ends, after the frame in hand, once `stop` is set (a signal handler's flag).
/// Events for skipped frames stop after [`MAX_SKIPPED_REASONS`]; the summary counts them all.
pub fn run_until(
    session: &Session,
    source: &mut dyn FrameSource,
    sink: &mut dyn FrameSink,
    stop: &AtomicBool,
    mut on_event: impl FnMut(Event<'_>),
) -> Result<RunSummary> {
    let mut stats = LatencyStats::new();
    let mut frames = 0;
    let mut skips = SkipLog::default();
    while !stop.load(Ordering::Relaxed) {
        let Some(next) = source.next_frame() else { break };
        let done = next.and_then(|frame| infer_frame(session, &frame).map(|d| (frame, d)));
        let (frame, (record, depth, elapsed)) = match done {
            Ok(done) => done,
            Err(e) => {
                if skips.push(&e.to_string()) {
                    on_event(Event::Skipped(&e));
                }
                continue;
            }
        };
        stats.record(elapsed);
        sink.write(&frame, &depth)?;
        frames += 1;
        on_event(Event::Done(&record, &frame, &depth));
    }
    sink.finish()?;
    Ok(RunSummary {
        model: session.model_name.clone(),
        source: source.describe(),
        frames,
        skipped: skips.count,
        skipped_reasons: skips.reasons,
        threads: session.threads,
        latency: stats.summary(),
        stopped: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Row 18: NaN, infinite and negative model outputs were written as depth, silently.
    #[test]
    fn row_18_bad_model_output_is_named_and_counted() {
        check_output_values(&[0.0, 0.5, 3.0]).unwrap();
        let err = check_output_values(&[f32::NAN, f32::INFINITY, -1.0, 0.5]).unwrap_err();
        assert!(err.contains("1 NaN, 1 infinite and 1 negative value(s) of 4"), "{err}");
    }

    /// Row 17: 10,000 bad frames kept 10,000 reasons.
    #[test]
    fn row_17_skipped_reasons_are_capped_and_all_counted() {
        let mut log = SkipLog::default();
        let printed = (0..10_000).filter(|i| log.push(&format!("frame {i}: broken"))).count();
        assert_eq!(
            (log.count, log.reasons.len(), printed),
            (10_000, MAX_SKIPPED_REASONS, MAX_SKIPPED_REASONS)
        );
        assert_eq!(log.reasons[0], "frame 0: broken");
    }
}
