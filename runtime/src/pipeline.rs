//! The frame loop every command shares: pull a frame, preprocess, infer, hand the depth map to the
//! sink. Bad frames are skipped and counted, never fatal; the caller decides the exit code.

use std::time::Instant;

use crate::postprocess::DepthMap;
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
    pub depth_median_m: f32,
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
    pub skipped_reasons: Vec<String>,
    pub threads: usize,
    pub latency: LatencySummary,
}

fn median(values: &mut [f32]) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let mid = values.len() / 2;
    values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    values[mid]
}

/// The per-frame step every loop shares (this one and the live loop): preprocess, infer, and
/// describe the result. `latency_ms` is preprocess + network.
pub fn infer_frame(session: &Session, frame: &Frame) -> Result<(FrameRecord, DepthMap, std::time::Duration)> {
    let started = Instant::now();
    let depth = session.infer(&frame.rgb).map_err(|e| Error::bad_frame(&frame.name, e.to_string()))?;
    let elapsed = started.elapsed();
    let mut depths = depth.depth();
    let record = FrameRecord {
        index: frame.index,
        name: frame.name.clone(),
        source_width: frame.rgb.width(),
        source_height: frame.rgb.height(),
        latency_ms: elapsed.as_secs_f64() * 1e3,
        inverse_depth_min: depth.inverse.iter().copied().fold(f32::INFINITY, f32::min),
        inverse_depth_max: depth.inverse.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        depth_median_m: median(&mut depths),
    };
    Ok((record, depth, elapsed))
}

/// Runs `source` through `session` into `sink`, calling `on_event` after every frame.
/// Only sink (output) errors abort the run: they mean nothing more can be written.
pub fn run(
    session: &Session,
    source: &mut dyn FrameSource,
    sink: &mut dyn FrameSink,
    mut on_event: impl FnMut(Event<'_>),
) -> Result<RunSummary> {
    let mut stats = LatencyStats::new();
    let mut frames = 0;
    let mut skipped_reasons = Vec::new();
    while let Some(next) = source.next_frame() {
        let frame = match next {
            Ok(f) => f,
            Err(e) => {
                on_event(Event::Skipped(&e));
                skipped_reasons.push(e.to_string());
                continue;
            }
        };
        let (record, depth, elapsed) = match infer_frame(session, &frame) {
            Ok(done) => done,
            Err(e) => {
                on_event(Event::Skipped(&e));
                skipped_reasons.push(e.to_string());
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
        skipped: skipped_reasons.len(),
        skipped_reasons,
        threads: session.threads,
        latency: stats.summary(),
    })
}
