//! The live loop: capture thread -> one-frame [`Slot`] -> inference -> sinks.
//!
//! Cameras and files share it (`--camera`, and `run --input` with `--serve`/`--display`/
//! `--snapshot-every`); only the slot policy differs (cameras drop stale frames, files wait).
//! Each frame's latency is measured from the moment the capture thread handed it over (for
//! files: the moment inference took it) to the moment its depth map exists, and compared with
//! the frame budget. A capture device that disappears is reopened with exponential backoff
//! while inference idles; the loop ends when the source ends, after `max_frames`, or when
//! `stop` is set (Ctrl-C).
//!
//! Memory is bounded for endless runs: the exit percentiles cover the last
//! [`LATENCY_HISTORY`] frames, and the periodic report only the frames since the last one.

mod slot;

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub use slot::{Put, Slot, SlotPolicy, Take};

use crate::pipeline::{infer_frame, FrameRecord};
use crate::postprocess::DepthMap;
use crate::session::Session;
use crate::sink::FrameSink;
use crate::source::FrameSource;
use crate::stats::{LatencyStats, LatencySummary};
use crate::{Error, Frame, Result};

/// Frames whose latencies the final summary keeps.
pub const LATENCY_HISTORY: usize = 10_000;

#[derive(Debug, Clone)]
pub struct LiveOptions {
    pub policy: SlotPolicy,
    /// Per-frame deadline, capture to depth map.
    pub budget: Option<Duration>,
    /// How often [`LiveEvent::Stats`] is reported.
    pub stats_every: Duration,
    /// First wait before reopening a lost device; doubles up to `backoff_max`.
    pub backoff_initial: Duration,
    pub backoff_max: Duration,
    /// Stop after this many processed frames.
    pub max_frames: Option<usize>,
}

impl Default for LiveOptions {
    fn default() -> Self {
        LiveOptions {
            policy: SlotPolicy::LatestWins,
            budget: None,
            stats_every: Duration::from_secs(5),
            backoff_initial: Duration::from_millis(100),
            backoff_max: Duration::from_secs(2),
            max_frames: None,
        }
    }
}

/// What a sink (and the HUD) knows about the frame it is shown.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameStatus {
    pub latency_ms: f64,
    /// Preprocess + network alone.
    pub infer_ms: f64,
    pub budget_ms: Option<f64>,
    /// This frame's latency exceeded the budget.
    pub missed: bool,
    /// Smoothed output rate.
    pub fps: f64,
    pub frames: u64,
    pub dropped: u64,
    pub misses: u64,
}

/// Receives every processed frame with its status. Errors stop the run (see [`FrameSink`]).
pub trait LiveSink {
    fn show(&mut self, frame: &Frame, depth: &DepthMap, status: &FrameStatus) -> Result<()>;
    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}

/// Any [`FrameSink`] (depth PNG folder, null) as a live sink that ignores the status.
pub struct PlainSink<S>(pub S);

impl<S: FrameSink> LiveSink for PlainSink<S> {
    fn show(&mut self, frame: &Frame, depth: &DepthMap, _: &FrameStatus) -> Result<()> {
        self.0.write(frame, depth)
    }
    fn finish(&mut self) -> Result<()> {
        self.0.finish()
    }
}

impl<S: LiveSink + ?Sized> LiveSink for Box<S> {
    fn show(&mut self, frame: &Frame, depth: &DepthMap, status: &FrameStatus) -> Result<()> {
        (**self).show(frame, depth, status)
    }
    fn finish(&mut self) -> Result<()> {
        (**self).finish()
    }
}

/// Counts over a stretch of the run (the whole run, or one reporting period).
#[derive(Debug, Clone, serde::Serialize)]
pub struct LiveStats {
    pub elapsed_s: f64,
    /// Frames inferred and handed to the sinks.
    pub frames: u64,
    /// Frames the source delivered (decoded ones).
    pub captured: u64,
    /// Captured frames replaced in the slot before inference reached them.
    pub dropped: u64,
    /// Frames that could not be decoded or inferred, skipped.
    pub bad_frames: u64,
    pub deadline_misses: u64,
    pub disconnects: u64,
    pub reconnects: u64,
    pub fps: f64,
    /// Capture-to-depth latency.
    pub latency: LatencySummary,
    /// Preprocess + network.
    pub inference: LatencySummary,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct LiveSummary {
    pub model: String,
    pub source: String,
    pub threads: usize,
    pub budget_ms: Option<f64>,
    /// Whether the run ended through `stop` (Ctrl-C) rather than the end of the source.
    pub interrupted: bool,
    #[serde(flatten)]
    pub stats: LiveStats,
}

pub enum LiveEvent<'a> {
    Frame(&'a FrameRecord, &'a FrameStatus),
    Skipped(&'a str),
    DeviceLost(&'a str),
    Reconnected {
        source: &'a str,
        after: Duration,
    },
    /// The periodic report: counts since the previous one.
    Stats(&'a LiveStats),
}

enum Notice {
    Skipped(String),
    Lost(String),
    Reconnected(String, Duration),
}

#[derive(Default)]
struct Counters {
    captured: AtomicU64,
    dropped: AtomicU64,
    bad: AtomicU64,
    disconnects: AtomicU64,
    reconnects: AtomicU64,
}

#[derive(Clone, Copy, Default)]
struct Snapshot {
    captured: u64,
    dropped: u64,
    bad: u64,
    disconnects: u64,
    reconnects: u64,
    frames: u64,
    misses: u64,
}

impl Counters {
    fn read(&self) -> Snapshot {
        Snapshot {
            captured: self.captured.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            bad: self.bad.load(Ordering::Relaxed),
            disconnects: self.disconnects.load(Ordering::Relaxed),
            reconnects: self.reconnects.load(Ordering::Relaxed),
            frames: 0,
            misses: 0,
        }
    }
}

fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

fn notify(tx: &SyncSender<Notice>, n: Notice) {
    // Never block capture on reporting: when the main thread is behind, the message is dropped
    // (the counters still count it).
    if let Err(TrySendError::Full(_)) = tx.try_send(n) {}
}

/// Sleeps `d` in short steps; false when `stop` was set meanwhile.
fn sleep_unless(stop: &AtomicBool, d: Duration) -> bool {
    let until = Instant::now() + d;
    while Instant::now() < until {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        std::thread::sleep((until - Instant::now()).min(Duration::from_millis(20)));
    }
    !stop.load(Ordering::Relaxed)
}

type Slotted = (Frame, Instant);

struct Capture {
    slot: Arc<Slot<Slotted>>,
    stop: Arc<AtomicBool>,
    counters: Arc<Counters>,
    notices: SyncSender<Notice>,
    backoff: (Duration, Duration),
}

impl Capture {
    fn run(self, mut source: Box<dyn FrameSource + Send>) {
        while !self.stop.load(Ordering::Relaxed) {
            match source.next_frame() {
                None => break,
                Some(Ok(frame)) => match self.slot.put((frame, Instant::now())) {
                    Put::Stored => bump(&self.counters.captured),
                    Put::Replaced => {
                        bump(&self.counters.captured);
                        bump(&self.counters.dropped);
                    }
                    // The run is over; this frame was never part of it.
                    Put::Refused => break,
                },
                Some(Err(e)) if e.is_device_lost() => {
                    bump(&self.counters.disconnects);
                    notify(&self.notices, Notice::Lost(e.to_string()));
                    if !self.reconnect(source.as_mut()) {
                        break;
                    }
                }
                Some(Err(e)) => {
                    bump(&self.counters.bad);
                    notify(&self.notices, Notice::Skipped(e.to_string()));
                }
            }
        }
        self.slot.close();
    }

    /// Retries with exponential backoff until the device is back (true) or the run stops, or
    /// the source says it can never come back (false).
    fn reconnect(&self, source: &mut (dyn FrameSource + Send)) -> bool {
        let lost_at = Instant::now();
        let (mut wait, max) = self.backoff;
        loop {
            if !sleep_unless(&self.stop, wait) {
                return false;
            }
            match source.reconnect() {
                Ok(()) => {
                    bump(&self.counters.reconnects);
                    notify(
                        &self.notices,
                        Notice::Reconnected(source.describe(), lost_at.elapsed()),
                    );
                    return true;
                }
                Err(e) if e.is_device_lost() => wait = (wait * 2).min(max),
                Err(e) => {
                    notify(&self.notices, Notice::Skipped(e.to_string()));
                    return false;
                }
            }
        }
    }
}

/// Latencies of the last `cap` frames.
struct History {
    cap: usize,
    samples: VecDeque<Duration>,
}

impl History {
    fn push(&mut self, d: Duration) {
        if self.samples.len() == self.cap {
            self.samples.pop_front();
        }
        self.samples.push_back(d);
    }
    fn summary(&self) -> LatencySummary {
        let mut s = LatencyStats::new();
        s.extend(self.samples.iter().copied());
        s.summary()
    }
}

struct Period {
    started: Instant,
    at_start: Snapshot,
    latency: LatencyStats,
    inference: LatencyStats,
}

fn stats_between(
    a: Snapshot,
    b: Snapshot,
    elapsed: Duration,
    latency: LatencySummary,
    inference: LatencySummary,
) -> LiveStats {
    let secs = elapsed.as_secs_f64();
    let frames = b.frames - a.frames;
    LiveStats {
        elapsed_s: secs,
        frames,
        captured: b.captured - a.captured,
        dropped: b.dropped - a.dropped,
        bad_frames: b.bad - a.bad,
        deadline_misses: b.misses - a.misses,
        disconnects: b.disconnects - a.disconnects,
        reconnects: b.reconnects - a.reconnects,
        fps: if secs > 0.0 { frames as f64 / secs } else { 0.0 },
        latency,
        inference,
    }
}

/// Runs `source` live through `session` into every sink. Only sink errors end the run early
/// (with that error); bad frames and lost devices are counted and reported through `on_event`.
pub fn run_live(
    session: &Session,
    source: Box<dyn FrameSource + Send>,
    sinks: &mut [Box<dyn LiveSink + '_>],
    opts: &LiveOptions,
    stop: &AtomicBool,
    mut on_event: impl FnMut(LiveEvent<'_>),
) -> Result<LiveSummary> {
    let source_name = source.describe();
    let slot = Arc::new(Slot::new(opts.policy));
    let capture_stop = Arc::new(AtomicBool::new(false));
    let counters = Arc::new(Counters::default());
    let (tx, notices) = sync_channel(64);
    let capture = Capture {
        slot: slot.clone(),
        stop: capture_stop.clone(),
        counters: counters.clone(),
        notices: tx,
        backoff: (opts.backoff_initial, opts.backoff_max),
    };
    let capture_thread = std::thread::Builder::new()
        .name("edge-depth-capture".into())
        .spawn(move || capture.run(source))
        .map_err(|e| {
            Error::bad_source(&source_name, format!("cannot start the capture thread: {e}"))
        })?;

    let started = Instant::now();
    let mut run = RunState {
        history: History { cap: LATENCY_HISTORY, samples: VecDeque::new() },
        inference: History { cap: LATENCY_HISTORY, samples: VecDeque::new() },
        period: Period {
            started,
            at_start: Snapshot::default(),
            latency: LatencyStats::new(),
            inference: LatencyStats::new(),
        },
        frames: 0,
        misses: 0,
        fps: 0.0,
        last_output: None,
    };
    let result = run.drive(
        session,
        &slot,
        &counters,
        &notices,
        sinks,
        opts,
        stop,
        &source_name,
        &mut on_event,
    );

    // Stop capture whatever happened, so no thread outlives the run holding the device. A source
    // blocked in a read that never returns (a silent pipe) is left behind after a grace period
    // instead of hanging the exit.
    capture_stop.store(true, Ordering::Relaxed);
    slot.shut();
    let grace = Instant::now() + Duration::from_secs(3);
    while !capture_thread.is_finished() && Instant::now() < grace {
        std::thread::sleep(Duration::from_millis(10));
    }
    if capture_thread.is_finished() {
        let _ = capture_thread.join();
    }
    drain(&notices, &mut on_event);
    result?;
    for sink in sinks.iter_mut() {
        sink.finish()?;
    }
    let mut end = counters.read();
    end.frames = run.frames;
    end.misses = run.misses;
    let stats = stats_between(
        Snapshot::default(),
        end,
        started.elapsed(),
        run.history.summary(),
        run.inference.summary(),
    );
    Ok(LiveSummary {
        model: session.model_name.clone(),
        source: source_name,
        threads: session.threads,
        budget_ms: opts.budget.map(|b| b.as_secs_f64() * 1e3),
        interrupted: stop.load(Ordering::Relaxed),
        stats,
    })
}

fn drain(notices: &Receiver<Notice>, on_event: &mut impl FnMut(LiveEvent<'_>)) {
    while let Ok(n) = notices.try_recv() {
        match n {
            Notice::Skipped(m) => on_event(LiveEvent::Skipped(&m)),
            Notice::Lost(m) => on_event(LiveEvent::DeviceLost(&m)),
            Notice::Reconnected(s, after) => on_event(LiveEvent::Reconnected { source: &s, after }),
        }
    }
}

struct RunState {
    history: History,
    inference: History,
    period: Period,
    frames: u64,
    misses: u64,
    fps: f64,
    last_output: Option<Instant>,
}

impl RunState {
    #[allow(clippy::too_many_arguments)]
    fn drive(
        &mut self,
        session: &Session,
        slot: &Slot<Slotted>,
        counters: &Counters,
        notices: &Receiver<Notice>,
        sinks: &mut [Box<dyn LiveSink + '_>],
        opts: &LiveOptions,
        stop: &AtomicBool,
        source_name: &str,
        on_event: &mut impl FnMut(LiveEvent<'_>),
    ) -> Result<()> {
        loop {
            drain(notices, on_event);
            self.maybe_report(counters, opts, on_event);
            if stop.load(Ordering::Relaxed)
                || opts.max_frames.is_some_and(|m| self.frames >= m as u64)
            {
                return Ok(());
            }
            let (frame, handed_over) = match slot.take(Duration::from_millis(100)) {
                Take::Item(item) => item,
                Take::Empty => continue,
                Take::Closed => return Ok(()),
            };
            // A file has no capture clock: the time a frame waited for the one before it
            // (back-pressure) is not latency. A camera frame's wait in the slot is: it ages.
            let started =
                if opts.policy == SlotPolicy::Wait { Instant::now() } else { handed_over };
            let (record, depth, infer) = match infer_frame(session, &frame) {
                Ok(done) => done,
                Err(e) => {
                    bump(&counters.bad);
                    on_event(LiveEvent::Skipped(&format!("{source_name}: {e}")));
                    continue;
                }
            };
            let latency = started.elapsed();
            let missed = opts.budget.is_some_and(|b| latency > b);
            self.frames += 1;
            self.misses += missed as u64;
            let now = Instant::now();
            if let Some(prev) = self.last_output.replace(now) {
                let rate = 1.0 / (now - prev).as_secs_f64().max(1e-6);
                // Smoothed over about ten frames, so the HUD figure is readable.
                self.fps = if self.fps == 0.0 { rate } else { 0.9 * self.fps + 0.1 * rate };
            }
            self.history.push(latency);
            self.inference.push(infer);
            self.period.latency.record(latency);
            self.period.inference.record(infer);
            let status = FrameStatus {
                latency_ms: latency.as_secs_f64() * 1e3,
                infer_ms: infer.as_secs_f64() * 1e3,
                budget_ms: opts.budget.map(|b| b.as_secs_f64() * 1e3),
                missed,
                fps: self.fps,
                frames: self.frames,
                dropped: counters.dropped.load(Ordering::Relaxed),
                misses: self.misses,
            };
            for sink in sinks.iter_mut() {
                sink.show(&frame, &depth, &status)?;
            }
            on_event(LiveEvent::Frame(&record, &status));
        }
    }

    fn maybe_report(
        &mut self,
        counters: &Counters,
        opts: &LiveOptions,
        on_event: &mut impl FnMut(LiveEvent<'_>),
    ) {
        let elapsed = self.period.started.elapsed();
        if elapsed < opts.stats_every {
            return;
        }
        let mut now = counters.read();
        now.frames = self.frames;
        now.misses = self.misses;
        let stats = stats_between(
            self.period.at_start,
            now,
            elapsed,
            self.period.latency.summary(),
            self.period.inference.summary(),
        );
        on_event(LiveEvent::Stats(&stats));
        self.period = Period {
            started: Instant::now(),
            at_start: now,
            latency: LatencyStats::new(),
            inference: LatencyStats::new(),
        };
    }
}
