//! Where results go. Like ripgrep's `Sink`, the pipeline pushes each result into a trait object
//! and does not care whether it lands in files, in an evaluator's accumulator or nowhere (for
//! benchmarks), so new outputs need no change to the loop that runs the model.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::atomic::Protected;
use crate::outdir::OutputDir;
use crate::postprocess::{save_png16, save_rgb_png, DepthMap};
use crate::{Error, Frame, Result};

/// Receives one depth map per successfully processed frame.
pub trait FrameSink {
    /// Handles the result for `frame`. An error stops the run (a full disk should not be
    /// reported once per frame), so sinks return errors only for problems that will repeat.
    fn write(&mut self, frame: &Frame, depth: &DepthMap) -> Result<()>;

    /// Called once after the last frame, to flush or write summaries.
    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}

impl<S: FrameSink + ?Sized> FrameSink for &mut S {
    fn write(&mut self, frame: &Frame, depth: &DepthMap) -> Result<()> {
        (**self).write(frame, depth)
    }
    fn finish(&mut self) -> Result<()> {
        (**self).finish()
    }
}

impl<S: FrameSink + ?Sized> FrameSink for Box<S> {
    fn write(&mut self, frame: &Frame, depth: &DepthMap) -> Result<()> {
        (**self).write(frame, depth)
    }
    fn finish(&mut self) -> Result<()> {
        (**self).finish()
    }
}

/// Writes `DIR/<name>.png` (KITTI 16-bit depth: metres x 256) and `DIR/<name>_color.png` (magma
/// preview of inverse depth) for every frame, each file atomically.
///
/// By default maps are written at the resolution the model produced (its input size), which is
/// what evaluation code usually resizes itself. With [`DepthDirSink::resize_to_source`] the
/// inverse depth is first resized bilinearly to the frame's own size, so outputs overlay the
/// input images pixel for pixel.
#[derive(Debug)]
pub struct DepthDirSink {
    dir: PathBuf,
    resize_to_source: bool,
    written: usize,
    /// This run's claim on the folder: no second writer while the sink lives.
    claim: OutputDir,
    protected: Protected,
    /// Output file names written in this run, with the frame that wrote each: a second frame
    /// with the same output name would replace the first one's map.
    outputs: HashMap<String, String>,
}

impl DepthDirSink {
    /// Creates `dir` (and its parents) if needed and claims it ([`OutputDir`]): a second run
    /// into the same folder is refused while this sink lives.
    pub fn new(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let claim = OutputDir::claim(dir)?;
        Ok(DepthDirSink {
            dir: dir.to_path_buf(),
            resize_to_source: false,
            written: 0,
            claim,
            protected: Protected::default(),
            outputs: HashMap::new(),
        })
    }

    /// Resize depth maps to each frame's size before writing (default: model resolution).
    pub fn resize_to_source(mut self, yes: bool) -> Self {
        self.resize_to_source = yes;
        self
    }

    /// Paths no output may replace (the inputs, the model): a frame whose output would is an
    /// error naming both.
    pub fn protect(mut self, protected: Protected) -> Self {
        self.protected = protected;
        self
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Temporaries of a killed earlier run that claiming the folder removed.
    pub fn stale_temps_removed(&self) -> usize {
        self.claim.stale_temps_removed
    }

    /// Frames written so far.
    pub fn written(&self) -> usize {
        self.written
    }

    /// The two output paths for a frame name: (depth PNG, colour preview).
    pub fn paths_for(&self, name: &str) -> (PathBuf, PathBuf) {
        (self.dir.join(format!("{name}.png")), self.dir.join(format!("{name}_color.png")))
    }

    /// Before a run over image files: an error when two of them would write the same output
    /// (`a.jpg` and `a.png`; `b.jpg` and `b_color.jpg`) or one would replace a protected path.
    pub fn check_inputs(&self, files: &[PathBuf]) -> Result<()> {
        let mut owners: HashMap<PathBuf, &Path> = HashMap::new();
        for file in files {
            let stem =
                file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let (depth, color) = self.paths_for(&stem);
            for out in [depth, color] {
                self.protected.check(&out)?;
                if let Some(first) = owners.insert(out.clone(), file) {
                    return Err(Error::bad_source(
                        file.display().to_string(),
                        format!(
                            "{} and {} would both write {}; rename one of them",
                            first.display(),
                            file.display(),
                            out.display()
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Whether a frame name can be an output file name: nothing that leaves the folder or is empty.
fn usable_name(name: &str) -> bool {
    // A backslash is an ordinary character in Unix file names (`we"ird\q.jpg`).
    let separators: &[char] = if cfg!(windows) { &['/', '\\'] } else { &['/'] };
    !(name.is_empty()
        || name.contains(separators)
        || name.contains('\0')
        || name == "."
        || name == "..")
}

impl FrameSink for DepthDirSink {
    fn write(&mut self, frame: &Frame, depth: &DepthMap) -> Result<()> {
        // Names come from file stems or frame numbers; refuse anything that would write outside
        // the folder or produce a hidden/empty file name.
        let name = frame.name.as_str();
        if !usable_name(name) {
            return Err(Error::bad_frame(
                name,
                format!(
                    "frame {} has a name that cannot be used as an output file name",
                    frame.index
                ),
            ));
        }
        depth.check()?;
        let resized;
        let map = if self.resize_to_source {
            let (w, h) = (frame.rgb.width() as usize, frame.rgb.height() as usize);
            resized = depth.resized(w, h)?;
            &resized
        } else {
            depth
        };
        let (depth_path, color_path) = self.paths_for(name);
        for out in [&depth_path, &color_path] {
            self.protected.check(out)?;
            let key = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if let Some(first) = self.outputs.get(&key).filter(|first| **first != frame.name) {
                return Err(Error::bad_frame(name, format!("{} was already written for frame {first} in this run; refusing to replace it", out.display())));
            }
        }
        save_png16(&depth_path, &map.to_kitti_png16())?;
        save_rgb_png(&color_path, &map.colorize())?;
        for out in [&depth_path, &color_path] {
            let key = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            self.outputs.insert(key, frame.name.clone());
        }
        self.written += 1;
        Ok(())
    }
}

/// Discards results; counts them. For benchmarks, where writing PNGs would be measured too.
#[derive(Debug, Default)]
pub struct NullSink {
    pub frames: usize,
}

impl FrameSink for NullSink {
    fn write(&mut self, _frame: &Frame, _depth: &DepthMap) -> Result<()> {
        self.frames += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::RgbImage;

    fn frame(name: &str, w: u32, h: u32) -> Frame {
        Frame { index: 3, name: name.into(), rgb: RgbImage::new(w, h) }
    }

    fn map() -> DepthMap {
        // Inverse depth 1, 0.5, 0.25, 0.125 -> depth 1, 2, 4, 8 m.
        DepthMap::new(2, 2, vec![1.0, 0.5, 0.25, 0.125]).unwrap()
    }

    #[test]
    fn sink_writes_depth_and_color_at_model_resolution() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out").join("nested");
        let mut sink = DepthDirSink::new(&out).unwrap();
        sink.write(&frame("0000000005", 8, 6), &map()).unwrap();
        sink.finish().unwrap();
        assert_eq!(sink.written(), 1);
        drop(sink);
        let depth = image::open(out.join("0000000005.png")).unwrap().into_luma16();
        assert_eq!(depth.dimensions(), (2, 2));
        assert_eq!(depth.as_raw(), &[256, 512, 1024, 2048]);
        let color = image::open(out.join("0000000005_color.png")).unwrap().into_rgb8();
        assert_eq!(color, map().colorize());
        let mut names: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["0000000005.png", "0000000005_color.png"], "no temporary files left");
    }

    #[test]
    fn sink_resize_to_source() {
        let dir = tempfile::tempdir().unwrap();
        let mut sink = DepthDirSink::new(dir.path()).unwrap().resize_to_source(true);
        // Through the blanket impls: a generic consumer taking `&mut S`, then `Box<dyn>`.
        fn push(mut sink: impl FrameSink, frame: &Frame, depth: &DepthMap) -> Result<()> {
            sink.write(frame, depth)?;
            sink.finish()
        }
        push(&mut sink, &frame("f", 4, 4), &map()).unwrap();
        assert_eq!(sink.written(), 1);
        let depth = image::open(dir.path().join("f.png")).unwrap().into_luma16();
        assert_eq!(depth.dimensions(), (4, 4));
        // Top-left stays inverse 1 (1 m); the first row interpolates inverse 1 -> 0.5 at
        // 0, 0.25, 0.75, 1: inverse 1, 0.875, 0.625, 0.5 -> depth 256/0.875 = 292.57 -> 293 ...
        assert_eq!(&depth.as_raw()[..4], &[256, 293, 410, 512]);
        let color = image::open(dir.path().join("f_color.png")).unwrap().into_rgb8();
        assert_eq!(color.dimensions(), (4, 4));

        let boxed: Box<dyn FrameSink> = Box::new(NullSink::default());
        push(boxed, &frame("g", 1, 1), &map()).unwrap();
    }

    #[test]
    fn sink_errors_name_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("occupied");
        std::fs::write(&file, "x").unwrap();
        let err = DepthDirSink::new(&file).unwrap_err();
        assert!(err.to_string().contains("occupied"), "{err}");
        let err = DepthDirSink::new(file.join("below")).unwrap_err();
        assert!(err.to_string().contains("below"), "{err}");

        let mut sink = DepthDirSink::new(dir.path().join("ok")).unwrap();
        let err = sink.write(&frame("../escape", 2, 2), &map()).unwrap_err();
        assert!(err.to_string().contains("../escape"), "{err}");
        let bad = DepthMap { width: 3, height: 3, inverse: vec![0.0; 2] };
        let err = sink.write(&frame("x", 2, 2), &bad).unwrap_err();
        assert!(err.to_string().contains("3x3"), "{err}");
        assert_eq!(sink.written(), 0);
    }
}
