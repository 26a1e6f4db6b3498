//! V4L2 capture through the `v4l` crate: format negotiation and mmap streaming.

use std::io;
use std::time::Duration;

use v4l::buffer::Type;
use v4l::frameinterval::FrameIntervalEnum;
use v4l::framesize::FrameSizeEnum;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, Format, FourCC};

use super::{CameraConfig, DeviceInfo, FormatInfo, PixelFormat, RawCapture, RawFrame};
use crate::{Error, Result};

/// Buffers the driver fills in turn. Four is the usual minimum for steady streaming; more only
/// adds latency, since the live loop keeps just the newest frame anyway.
const BUFFERS: u32 = 4;

/// A frame that does not arrive within this is treated as the device having gone away.
const CAPTURE_TIMEOUT: Duration = Duration::from_secs(2);

pub struct V4lCapture {
    config: CameraConfig,
    stride: usize,
    /// `None` between losing the device and reopening it. Field order in the tuple matters:
    /// the stream unmaps its buffers before the device closes.
    open: Option<(Stream<'static>, Device)>,
}

fn fourcc_text(f: FourCC) -> String {
    f.str().map(str::to_owned).unwrap_or_else(|_| format!("{:?}", f.repr))
}

fn open_error(device: &str, e: &io::Error) -> Error {
    let reason = match e.raw_os_error() {
        Some(2) => "no such device (is the camera plugged in? `edge-depth cameras` lists devices)"
            .to_owned(),
        Some(13) => format!("permission denied ({e}); add the user to the `video` group"),
        Some(16) => "device is busy: another program is capturing from it".to_owned(),
        _ => format!("cannot open: {e}"),
    };
    Error::bad_source(device, reason)
}

/// An ioctl error during set-up; EBUSY (another program streaming) gets a message of its own.
fn setup_error(device: &str, what: &str, e: &io::Error) -> Error {
    if e.raw_os_error() == Some(16) {
        return Error::bad_source(
            device,
            format!("device is busy: another program is capturing from it ({what})"),
        );
    }
    Error::bad_source(device, format!("{what}: {e}"))
}

/// Sizes and rates the device offers for one format, as `WxH @ r1, r2 fps` lines.
fn sizes_for(dev: &Device, fourcc: FourCC) -> Vec<String> {
    let Ok(sizes) = dev.enum_framesizes(fourcc) else { return Vec::new() };
    let mut out = Vec::new();
    for size in sizes {
        match size.size {
            FrameSizeEnum::Discrete(d) => {
                let rates: Vec<String> = dev
                    .enum_frameintervals(fourcc, d.width, d.height)
                    .unwrap_or_default()
                    .into_iter()
                    .filter_map(|i| match i.interval {
                        FrameIntervalEnum::Discrete(f) if f.numerator > 0 => {
                            Some(format!("{:.4}", f.denominator as f64 / f.numerator as f64))
                        }
                        FrameIntervalEnum::Stepwise(s)
                            if s.min.numerator > 0 && s.max.numerator > 0 =>
                        {
                            Some(format!(
                                "{:.1}-{:.1}",
                                s.max.denominator as f64 / s.max.numerator as f64,
                                s.min.denominator as f64 / s.min.numerator as f64
                            ))
                        }
                        _ => None,
                    })
                    .map(|r| r.trim_end_matches('0').trim_end_matches('.').to_owned())
                    .collect();
                out.push(if rates.is_empty() {
                    format!("{}x{}", d.width, d.height)
                } else {
                    format!("{}x{} @ {} fps", d.width, d.height, rates.join(", "))
                });
            }
            FrameSizeEnum::Stepwise(s) => out.push(format!(
                "{}x{} to {}x{} (steps {}x{})",
                s.min_width, s.min_height, s.max_width, s.max_height, s.step_width, s.step_height
            )),
        }
    }
    out
}

pub(super) fn describe_device(path: &str) -> DeviceInfo {
    let mut info = DeviceInfo {
        path: path.into(),
        card: String::new(),
        driver: String::new(),
        formats: Vec::new(),
    };
    let dev = match Device::with_path(path) {
        Ok(d) => d,
        Err(e) => {
            info.driver = open_error(path, &e).to_string();
            return info;
        }
    };
    if let Ok(caps) = dev.query_caps() {
        info.card = caps.card;
        info.driver = caps.driver;
    }
    for desc in dev.enum_formats().unwrap_or_default() {
        info.formats.push(FormatInfo {
            fourcc: fourcc_text(desc.fourcc),
            description: desc.description.clone(),
            supported: PixelFormat::from_fourcc(desc.fourcc.repr).is_some(),
            sizes: sizes_for(&dev, desc.fourcc),
        });
    }
    info
}

impl V4lCapture {
    /// Opens and configures the device. Errors name the device and say what it offers instead
    /// when it cannot do the requested format or size.
    pub fn open(config: &CameraConfig) -> Result<Self> {
        let dev = Device::with_path(&config.device).map_err(|e| open_error(&config.device, &e))?;
        let name = &config.device;
        let caps = dev
            .query_caps()
            .map_err(|e| Error::bad_source(name, format!("not a V4L2 device ({e})")))?;
        if !caps.capabilities.contains(v4l::capability::Flags::VIDEO_CAPTURE) {
            return Err(Error::bad_source(
                name,
                format!("{} ({}) is not a video capture node", caps.card, caps.driver),
            ));
        }
        let formats = dev
            .enum_formats()
            .map_err(|e| Error::bad_source(name, format!("cannot list formats: {e}")))?;
        let want = FourCC::new(&config.format.fourcc());
        let offered: Vec<String> = formats.iter().map(|d| fourcc_text(d.fourcc)).collect();
        if !formats.iter().any(|d| d.fourcc == want) {
            return Err(Error::bad_source(
                name,
                format!(
                    "cannot capture {} (offers {}); pick one with --format",
                    config.format,
                    if offered.is_empty() { "no formats".to_owned() } else { offered.join(", ") }
                ),
            ));
        }
        let got = dev
            .set_format(&Format::new(config.width, config.height, want))
            .map_err(|e| setup_error(name, &format!("setting format {}", config.format), &e))?;
        if got.fourcc != want || (got.width, got.height) != (config.width, config.height) {
            return Err(Error::bad_source(
                name,
                format!(
                    "cannot capture {} at {}x{} (the driver chose {} {}x{}); sizes for {}: {}",
                    config.format,
                    config.width,
                    config.height,
                    fourcc_text(got.fourcc),
                    got.width,
                    got.height,
                    config.format,
                    sizes_for(&dev, want).join("; ")
                ),
            ));
        }
        if config.fps > 0 {
            // Drivers round to the nearest rate they support; the live loop measures the real one.
            let _ =
                Capture::set_params(&dev, &v4l::video::capture::Parameters::with_fps(config.fps));
        }
        let mut stream = Stream::with_buffers(&dev, Type::VideoCapture, BUFFERS)
            .map_err(|e| setup_error(name, "starting mmap streaming", &e))?;
        stream.set_timeout(CAPTURE_TIMEOUT);
        let stride = (got.stride as usize).max(config.format.min_stride(config.width));
        Ok(V4lCapture { config: config.clone(), stride, open: Some((stream, dev)) })
    }
}

impl RawCapture for V4lCapture {
    fn capture(&mut self) -> io::Result<RawFrame> {
        let Some((stream, _)) = self.open.as_mut() else {
            return Err(io::Error::from_raw_os_error(19));
        };
        let (buf, meta) = CaptureStream::next(stream)?;
        let used = (meta.bytesused as usize).min(buf.len());
        // For raw formats some drivers report 0 bytes used; the whole buffer is the frame then.
        let used =
            if used == 0 && self.config.format != PixelFormat::Mjpeg { buf.len() } else { used };
        Ok(RawFrame {
            format: self.config.format,
            width: self.config.width,
            height: self.config.height,
            stride: self.stride,
            data: buf[..used].to_vec(),
        })
    }

    fn reopen(&mut self) -> io::Result<()> {
        // Close first: a driver refuses a second streaming open of the same node (EBUSY).
        self.open = None;
        let fresh = V4lCapture::open(&self.config)
            .map_err(|e| io::Error::new(io::ErrorKind::NotFound, e.to_string()))?;
        *self = fresh;
        Ok(())
    }

    fn describe(&self) -> String {
        format!(
            "{} ({} {}x{})",
            self.config.device, self.config.format, self.config.width, self.config.height
        )
    }
}
