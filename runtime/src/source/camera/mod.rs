//! Camera capture: raw buffers from a device (V4L2) or a recording, decoded into [`Frame`]s.
//!
//! [`RawCapture`] is the device side: it hands out buffers exactly as the hardware fills them
//! (YUYV, NV12 with driver stride, MJPEG). [`CameraSource`] turns any of them into a
//! [`FrameSource`], so the live loop never knows whether it is fed by `/dev/video0` or by the
//! [`RecordedCapture`] the tests replay. Device errors that mean "gone" (ENODEV, EIO, ...)
//! become [`Error::DeviceLost`], which the live loop answers by reconnecting with backoff; a
//! buffer that does not decode is one bad frame, skipped and counted.

mod convert;
mod recorded;
#[cfg(all(feature = "camera", target_os = "linux"))]
mod v4l_device;

use std::io;
use std::time::Instant;

pub use convert::{
    decode_jpeg, encode_jpeg, encode_nv12, encode_yuyv, nv12_to_rgb, to_rgb, yuyv_to_rgb,
    PixelFormat, RawFrame,
};
pub use recorded::{Outage, RecordedCapture};
#[cfg(all(feature = "camera", target_os = "linux"))]
pub use v4l_device::V4lCapture;

use super::FrameSource;
use crate::{Error, Frame, Result};

/// What `--camera` asks the device for.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    pub device: String,
    pub format: PixelFormat,
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            device: "/dev/video0".into(),
            format: PixelFormat::Mjpeg,
            width: 640,
            height: 480,
            fps: 30,
        }
    }
}

/// A source of raw capture buffers.
pub trait RawCapture {
    /// Blocks until the next buffer. An `io::Error` whose kind [`is_device_gone`] means the
    /// device went away; any other error is about this one buffer.
    fn capture(&mut self) -> io::Result<RawFrame>;

    /// Closes and opens the device again with the same settings, after it went away.
    fn reopen(&mut self) -> io::Result<()>;

    fn describe(&self) -> String;
}

/// Whether a capture error means the device is gone (unplugged, reset, driver error) rather
/// than one bad buffer: ENODEV, EIO, ENXIO, ESHUTDOWN, or a buffer that never came.
pub fn is_device_gone(e: &io::Error) -> bool {
    const ENXIO: i32 = 6;
    const EIO: i32 = 5;
    const ENODEV: i32 = 19;
    const ESHUTDOWN: i32 = 108;
    matches!(e.raw_os_error(), Some(EIO | ENXIO | ENODEV | ESHUTDOWN))
        || matches!(
            e.kind(),
            io::ErrorKind::NotFound | io::ErrorKind::TimedOut | io::ErrorKind::BrokenPipe
        )
}

/// Frames from a [`RawCapture`], named `frame_%06d` in capture order.
pub struct CameraSource<C> {
    capture: C,
    next_index: usize,
    /// When the last buffer arrived; the live loop measures latency from here.
    pub last_capture: Option<Instant>,
}

impl<C: RawCapture> CameraSource<C> {
    pub fn new(capture: C) -> Self {
        CameraSource { capture, next_index: 0, last_capture: None }
    }

    pub fn capture_mut(&mut self) -> &mut C {
        &mut self.capture
    }
}

impl<C: RawCapture> FrameSource for CameraSource<C> {
    fn next_frame(&mut self) -> Option<Result<Frame>> {
        let device = self.capture.describe();
        let raw = match self.capture.capture() {
            Ok(raw) => raw,
            Err(e) if is_device_gone(&e) => {
                return Some(Err(Error::DeviceLost { device, reason: e.to_string() }))
            }
            // A recording that has played out ends the stream like the end of a file.
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return None,
            Err(e) => return Some(Err(Error::bad_frame(device, format!("capture failed: {e}")))),
        };
        self.last_capture = Some(Instant::now());
        let index = self.next_index;
        self.next_index += 1;
        let name = format!("frame_{index:06}");
        Some(match to_rgb(&raw) {
            Ok(rgb) => Ok(Frame { index, name, rgb }),
            Err(reason) => Err(Error::bad_frame(format!("{device} {name}"), reason)),
        })
    }

    fn describe(&self) -> String {
        self.capture.describe()
    }

    fn reconnect(&mut self) -> Result<()> {
        self.capture.reopen().map_err(|e| Error::DeviceLost {
            device: self.capture.describe(),
            reason: e.to_string(),
        })
    }
}

/// One capture device, as `edge-depth cameras` lists it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DeviceInfo {
    pub path: String,
    pub card: String,
    pub driver: String,
    pub formats: Vec<FormatInfo>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct FormatInfo {
    /// FourCC, e.g. `MJPG`.
    pub fourcc: String,
    pub description: String,
    /// Whether edge-depth can decode it.
    pub supported: bool,
    /// `WxH` with its frame rates, e.g. `640x480 @ 30, 15 fps`.
    pub sizes: Vec<String>,
}

/// The `/dev/video*` nodes present, sorted.
pub fn video_device_paths() -> Vec<String> {
    let mut paths: Vec<String> = std::fs::read_dir("/dev")
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| {
                    n.strip_prefix("video").is_some_and(|rest| {
                        !rest.is_empty() && rest.chars().all(|c| c.is_ascii_digit())
                    })
                })
                .map(|n| format!("/dev/{n}"))
                .collect()
        })
        .unwrap_or_default();
    paths.sort_by_key(|p| p.trim_start_matches("/dev/video").parse::<u32>().unwrap_or(u32::MAX));
    paths
}

/// Lists capture devices with their formats, sizes and rates. Nodes that cannot be queried
/// (metadata nodes, devices in use) are listed with the reason in `driver`.
pub fn list_devices() -> Result<Vec<DeviceInfo>> {
    #[cfg(all(feature = "camera", target_os = "linux"))]
    {
        Ok(video_device_paths().iter().map(|p| v4l_device::describe_device(p)).collect())
    }
    #[cfg(not(all(feature = "camera", target_os = "linux")))]
    {
        Err(Error::bad_source(
            "cameras",
            "this build of edge-depth has no camera support (Linux with the `camera` feature)",
        ))
    }
}

/// Opens `config.device` for capture, negotiating format, size and rate.
pub fn open_camera(config: &CameraConfig) -> Result<Box<dyn FrameSource + Send>> {
    #[cfg(all(feature = "camera", target_os = "linux"))]
    {
        Ok(Box::new(CameraSource::new(V4lCapture::open(config)?)))
    }
    #[cfg(not(all(feature = "camera", target_os = "linux")))]
    {
        Err(Error::bad_source(
            &config.device,
            "this build of edge-depth has no camera support (Linux with the `camera` feature)",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unplug_errors_are_told_from_bad_buffers() {
        for errno in [5, 6, 19, 108] {
            assert!(is_device_gone(&io::Error::from_raw_os_error(errno)), "errno {errno}");
        }
        assert!(is_device_gone(&io::ErrorKind::TimedOut.into()));
        assert!(!is_device_gone(&io::Error::from_raw_os_error(22)), "EINVAL is one bad request");
        assert!(!is_device_gone(&io::ErrorKind::InvalidData.into()));
    }

    #[test]
    fn video_nodes_are_found_by_name() {
        // Whatever this machine has, every listed path is a /dev/videoN node.
        for p in video_device_paths() {
            let n = p.strip_prefix("/dev/video").expect("a /dev/video path");
            assert!(n.parse::<u32>().is_ok(), "{p}");
        }
    }
}
