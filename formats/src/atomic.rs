//! Atomic file writes: write into a temporary file beside the target, then rename over it, so a
//! crash or an error never leaves a half-written output and never destroys the previous one.
//!
//! Outputs never replace what they must not: [`write_atomic_with`] refuses a target that is a
//! device node, a FIFO, a socket or a folder (a rename would swap `/dev/null` for a regular
//! file), and [`Protected`] refuses an output that resolves to an input or a model. Temporaries
//! carry the writer's process id (`.edge-depth-<pid>-<n>.tmp`), so a later run can tell the ones a
//! killed run left behind ([`remove_stale_temps`]) from the ones a live writer is filling.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::{Error, Result};

/// Every temporary file name starts with this and ends with [`TEMP_SUFFIX`].
pub const TEMP_PREFIX: &str = ".edge-depth-";
pub const TEMP_SUFFIX: &str = ".tmp";

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Runs `fill` on a temporary file in `path`'s folder and renames it to `path` only if `fill`
/// succeeded. On failure the temporary file is removed and any existing `path` is untouched.
/// The file gets the mode a plain `create` would (0666 less the umask).
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut std::io::BufWriter<&mut std::fs::File>) -> std::io::Result<()>,
) -> Result<()> {
    refuse_special(path)?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let (mut file, tmp) = create_temp(dir)?;
    {
        let mut w = std::io::BufWriter::new(&mut file);
        fill(&mut w).map_err(|e| Error::io(path, e))?;
        w.flush().map_err(|e| Error::io(path, e))?;
    }
    file.sync_all().map_err(|e| Error::io(path, e))?;
    drop(file);
    std::fs::rename(&tmp.0, path).map_err(|e| Error::io(path, e))?;
    tmp.keep();
    Ok(())
}

/// Refuses to write over anything but a regular file (or nothing): the error names the path and
/// what it is.
pub fn refuse_special(path: &Path) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(meta) if !meta.is_file() => Err(Error::io(
            path,
            std::io::Error::other(format!(
                "is {}, not a regular file; refusing to replace it with an output",
                file_kind(&meta)
            )),
        )),
        _ => Ok(()),
    }
}

/// "a folder", "a character device", ... for messages.
pub fn file_kind(meta: &std::fs::Metadata) -> &'static str {
    let t = meta.file_type();
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_fifo() {
            return "a FIFO (named pipe)";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    if t.is_dir() {
        "a folder"
    } else if t.is_file() {
        "a regular file"
    } else {
        "not a regular file"
    }
}

/// A temporary file that is removed when dropped, unless [`TempPath::keep`] was called.
struct TempPath(PathBuf);

impl TempPath {
    fn keep(self) {
        std::mem::forget(self);
    }
}

impl Drop for TempPath {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn create_temp(dir: &Path) -> Result<(std::fs::File, TempPath)> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let pid = std::process::id();
    loop {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let path = dir.join(format!("{TEMP_PREFIX}{pid}-{n}{TEMP_SUFFIX}"));
        // create_new: a name another process (with a recycled pid) holds is never shared.
        match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(f) => return Ok((f, TempPath(path))),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(Error::io(dir, e)),
        }
    }
}

/// Whether the process that created temporary file `name` is gone. Names without a process id
/// (older versions) count as stale; so does everything where processes cannot be looked up.
fn temp_is_stale(name: &str) -> bool {
    let Some(rest) = name.strip_prefix(TEMP_PREFIX).and_then(|r| r.strip_suffix(TEMP_SUFFIX))
    else {
        return false;
    };
    let Some(pid) = rest.split_once('-').and_then(|(pid, _)| pid.parse::<u32>().ok()) else {
        return true;
    };
    if pid == std::process::id() {
        return false;
    }
    let proc = Path::new("/proc");
    !proc.join("self").exists() || !proc.join(pid.to_string()).exists()
}

/// Removes the temporaries a killed run (SIGKILL, power loss) left in `dir`; returns how many.
pub fn remove_stale_temps(dir: &Path) -> Result<usize> {
    let mut removed = 0;
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if temp_is_stale(name) && entry.file_type().is_ok_and(|t| t.is_file()) {
            std::fs::remove_file(entry.path()).map_err(|e| Error::io(entry.path(), e))?;
            removed += 1;
        }
    }
    Ok(removed)
}

/// Paths no output may replace (inputs, models), compared after resolving symlinks and `..`.
#[derive(Debug, Clone, Default)]
pub struct Protected {
    /// (canonical path, what it is and as given), e.g. ("/data/a.png", "input data/a.png").
    paths: Vec<(PathBuf, String)>,
}

/// `path` with its folder resolved; the last component is kept (it may not exist yet).
fn resolve(path: &Path) -> Option<PathBuf> {
    if let Ok(p) = path.canonicalize() {
        return Some(p);
    }
    let name = path.file_name()?;
    let parent = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    Some(parent.canonicalize().ok()?.join(name))
}

impl Protected {
    /// Protects `path` (described as `what` in errors: "input", "model"). Paths that do not
    /// exist protect nothing.
    pub fn add(&mut self, what: &str, path: &Path) {
        if std::fs::symlink_metadata(path).is_err() {
            return;
        }
        let label = format!("{what} {}", path.display());
        if let Ok(p) = path.canonicalize() {
            self.paths.push((p, label.clone()));
        }
        // The directory entry itself too: replacing a symlink to an input loses the input's name.
        if let Some(entry) = resolve_entry(path) {
            self.paths.push((entry, label));
        }
    }

    pub fn with(mut self, what: &str, path: &Path) -> Self {
        self.add(what, path);
        self
    }

    /// An error naming both paths when writing `output` would replace a protected one.
    pub fn check(&self, output: &Path) -> Result<()> {
        let Some(out) = resolve(output) else { return Ok(()) };
        let entry = resolve_entry(output);
        for (p, label) in &self.paths {
            if *p == out || entry.as_ref() == Some(p) {
                return Err(Error::io(
                    output,
                    std::io::Error::other(format!("is the {label}; refusing to overwrite it")),
                ));
            }
        }
        Ok(())
    }
}

/// The canonical folder joined with the unresolved last component: the directory entry a rename
/// to `path` replaces.
fn resolve_entry(path: &Path) -> Option<PathBuf> {
    let name = path.file_name()?;
    let parent = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    Some(parent.canonicalize().ok()?.join(name))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn failed_write_keeps_previous_file_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        write_atomic(&target, b"first").unwrap();
        let err = write_atomic_with(&target, |w| {
            w.write_all(b"partial")?;
            Err(std::io::Error::other("disk on fire"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("out.bin"), "{err}");
        assert_eq!(std::fs::read(&target).unwrap(), b"first");
        assert_eq!(names(dir.path()), ["out.bin"], "temporary file left behind");
    }

    /// Row 12: outputs were 0600 whatever the umask (the temporary file's mode).
    #[cfg(unix)]
    #[test]
    fn row_12_output_mode_follows_the_umask() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        write_atomic(&target, b"x").unwrap();
        // What a plain create gets under this process's umask.
        let plain = dir.path().join("plain.bin");
        std::fs::write(&plain, b"x").unwrap();
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&target), mode(&plain));
        assert_ne!(mode(&target), 0o600, "test environments use umask 022 or 002");
    }

    /// Row 8: a rename over a device node or FIFO replaced it with a regular file.
    #[cfg(unix)]
    #[test]
    fn row_08_devices_fifos_and_folders_are_not_replaced() {
        use std::os::unix::fs::FileTypeExt;
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("pipe");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        let mut targets = vec![(fifo.clone(), "FIFO"), (dir.path().to_path_buf(), "folder")];
        // A null device of our own (root can make one); the real /dev/null is never put at risk.
        let dev = dir.path().join("nulldev");
        let have_dev = std::process::Command::new("mknod")
            .arg(&dev)
            .args(["c", "1", "3"])
            .status()
            .is_ok_and(|s| s.success());
        if have_dev {
            targets.push((dev.clone(), "character device"));
        }
        for (target, kind) in &targets {
            let err = write_atomic(target, b"x").unwrap_err().to_string();
            assert!(err.contains(&target.display().to_string()) && err.contains(kind), "{err}");
        }
        assert!(std::fs::metadata(&fifo).unwrap().file_type().is_fifo());
        if have_dev {
            assert!(std::fs::metadata(&dev).unwrap().file_type().is_char_device());
        }
        let left: Vec<String> =
            names(dir.path()).into_iter().filter(|n| n.ends_with(TEMP_SUFFIX)).collect();
        assert!(left.is_empty(), "{left:?}");
    }

    /// Row 13: temporaries of a killed writer stay until the next run into the folder removes them.
    #[test]
    fn row_13_stale_temps_are_removed_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        // A pid above the kernel's pid_max (4194304) never runs.
        std::fs::write(d.join(".edge-depth-99999999-0.tmp"), b"half").unwrap();
        std::fs::write(d.join(".edge-depth-a1B2c3.tmp"), b"older version").unwrap();
        std::fs::write(
            d.join(format!(".edge-depth-{}-7.tmp", std::process::id())),
            b"ours, in flight",
        )
        .unwrap();
        std::fs::write(d.join("keep.png"), b"result").unwrap();
        assert_eq!(remove_stale_temps(d).unwrap(), 2);
        assert_eq!(
            names(d),
            [format!(".edge-depth-{}-7.tmp", std::process::id()), "keep.png".into()]
        );
    }

    #[test]
    fn protected_paths_resolve_symlinks_and_dot_dot() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir(d.join("sub")).unwrap();
        std::fs::write(d.join("model.onnx"), b"m").unwrap();
        let guard = Protected::default()
            .with("model", &d.join("model.onnx"))
            .with("input", &d.join("missing.png"));
        let err = guard.check(&d.join("sub/../model.onnx")).unwrap_err().to_string();
        assert!(err.contains("model") && err.contains("model.onnx"), "{err}");
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(d.join("model.onnx"), d.join("link.onnx")).unwrap();
            assert!(guard.check(&d.join("link.onnx")).is_err());
        }
        guard.check(&d.join("other.onnx")).unwrap();
        guard.check(&d.join("missing.png")).unwrap();
    }
}
