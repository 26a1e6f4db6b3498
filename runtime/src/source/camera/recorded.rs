//! Replays recorded capture buffers with a camera's timing: a fixed frame interval on a clock
//! that does not wait for the consumer (a sensor keeps exposing whether or not anyone reads),
//! and optional outages during which the "device" is gone and cannot be reopened. This is how
//! the live loop is tested on machines without `/dev/video*`.

use std::io;
use std::time::{Duration, Instant};

use super::{RawCapture, RawFrame};

/// The device vanishes after `after_frames` buffers and stays away for `duration`.
#[derive(Debug, Clone, Copy)]
pub struct Outage {
    pub after_frames: usize,
    pub duration: Duration,
}

pub struct RecordedCapture {
    name: String,
    buffers: Vec<RawFrame>,
    /// Buffers to deliver in total (cycling through `buffers`); `None` = forever.
    total: Option<usize>,
    interval: Duration,
    delivered: usize,
    next_due: Option<Instant>,
    outage: Option<Outage>,
    /// With [`RecordedCapture::with_repeating_outage`]: buffers between the end of one outage
    /// and the next.
    outage_every: Option<usize>,
    /// Set while the device is gone: when it comes back.
    gone_until: Option<Instant>,
}

impl RecordedCapture {
    /// Cycles through `buffers` at `fps`, `total` buffers in all (`None` for an endless camera).
    pub fn new(
        name: impl Into<String>,
        buffers: Vec<RawFrame>,
        fps: f64,
        total: Option<usize>,
    ) -> Self {
        assert!(!buffers.is_empty(), "a recording needs at least one buffer");
        let interval = if fps > 0.0 { Duration::from_secs_f64(1.0 / fps) } else { Duration::ZERO };
        RecordedCapture {
            name: name.into(),
            buffers,
            total,
            interval,
            delivered: 0,
            next_due: None,
            outage: None,
            outage_every: None,
            gone_until: None,
        }
    }

    pub fn with_outage(mut self, outage: Outage) -> Self {
        self.outage = Some(outage);
        self
    }

    /// The device vanishes every `every` buffers, for `duration` each time (a loose cable).
    pub fn with_repeating_outage(mut self, every: usize, duration: Duration) -> Self {
        self.outage = Some(Outage { after_frames: every, duration });
        self.outage_every = Some(every);
        self
    }

    /// Buffers handed out so far.
    pub fn delivered(&self) -> usize {
        self.delivered
    }

    fn gone() -> io::Error {
        io::Error::from_raw_os_error(19) // ENODEV, what V4L2 returns after an unplug
    }
}

impl RawCapture for RecordedCapture {
    fn capture(&mut self) -> io::Result<RawFrame> {
        if self.gone_until.is_some() {
            return Err(Self::gone());
        }
        if let Some(o) = self.outage {
            if self.delivered == o.after_frames {
                self.outage = self.outage_every.map(|every| Outage {
                    after_frames: self.delivered + every,
                    duration: o.duration,
                });
                self.gone_until = Some(Instant::now() + o.duration);
                return Err(Self::gone());
            }
        }
        if self.total.is_some_and(|t| self.delivered >= t) {
            return Err(io::ErrorKind::UnexpectedEof.into());
        }
        // Camera timing: buffers are due on a fixed grid; a late reader gets the next one at
        // once but the grid never shifts.
        let now = Instant::now();
        let due = *self.next_due.get_or_insert(now);
        if due > now {
            std::thread::sleep(due - now);
        }
        self.next_due = Some(due + self.interval);
        let buf = self.buffers[self.delivered % self.buffers.len()].clone();
        self.delivered += 1;
        Ok(buf)
    }

    fn reopen(&mut self) -> io::Result<()> {
        match self.gone_until {
            Some(t) if Instant::now() < t => Err(Self::gone()),
            _ => {
                self.gone_until = None;
                self.next_due = None;
                Ok(())
            }
        }
    }

    fn describe(&self) -> String {
        format!("recording {}", self.name)
    }
}
