//! One output folder, one writer. [`OutputDir::claim`] creates the folder, takes an advisory
//! lock on `DIR/.edge-depth.lock` (flock: the kernel releases it when the process dies, so a
//! killed run never leaves the folder locked) and removes the temporaries a killed run left
//! there. A second run into the same folder gets an error naming the folder and the first run's
//! process id instead of mixing its files into the first run's.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use crate::atomic::{file_kind, remove_stale_temps};
use crate::{Error, Result};

/// The lock file's name inside an output folder; removed when the run ends.
pub const LOCK_FILE: &str = ".edge-depth.lock";

/// An output folder this process alone writes into, for as long as the value lives.
#[derive(Debug)]
pub struct OutputDir {
    dir: PathBuf,
    lock: File,
    lock_path: PathBuf,
    /// Temporaries of a killed run removed when the folder was claimed.
    pub stale_temps_removed: usize,
}

/// Creates `dir` (and its parents) unless it exists; the error says what is in the way.
pub fn create_folder(dir: &Path) -> Result<()> {
    match std::fs::metadata(dir) {
        Ok(meta) if meta.is_dir() => Ok(()),
        Ok(meta) => Err(Error::io(
            dir,
            std::io::Error::other(format!(
                "output path exists and is {}, not a folder",
                file_kind(&meta)
            )),
        )),
        Err(_) => std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e)),
    }
}

impl OutputDir {
    pub fn claim(dir: &Path) -> Result<OutputDir> {
        create_folder(dir)?;
        let lock_path = dir.join(LOCK_FILE);
        // A finishing run removes its lock file: a file opened just before that removal is
        // locked but no longer the one at `lock_path`, so open and lock again.
        for _ in 0..16 {
            let mut lock = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&lock_path)
                .map_err(|e| Error::io(&lock_path, e))?;
            match lock.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    let mut holder = String::new();
                    let _ = lock.read_to_string(&mut holder);
                    let holder = holder.trim();
                    let who = if holder.is_empty() {
                        "another edge-depth run".to_string()
                    } else {
                        format!("another edge-depth run (pid {holder})")
                    };
                    return Err(Error::io(
                        dir,
                        std::io::Error::other(format!("{who} is writing into this folder (lock {LOCK_FILE}); wait for it or choose another output folder")),
                    ));
                }
                Err(std::fs::TryLockError::Error(e)) => return Err(Error::io(&lock_path, e)),
            }
            if !same_file(&lock, &lock_path) {
                continue;
            }
            lock.set_len(0)
                .and_then(|_| lock.rewind())
                .and_then(|_| writeln!(lock, "{}", std::process::id()))
                .map_err(|e| Error::io(&lock_path, e))?;
            let stale_temps_removed = remove_stale_temps(dir)?;
            return Ok(OutputDir { dir: dir.to_path_buf(), lock, lock_path, stale_temps_removed });
        }
        Err(Error::io(
            &lock_path,
            std::io::Error::other("the lock file keeps being replaced by another process"),
        ))
    }

    pub fn path(&self) -> &Path {
        &self.dir
    }
}

#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_: &File, path: &Path) -> bool {
    path.exists()
}

impl Drop for OutputDir {
    fn drop(&mut self) {
        // Removed while still locked, so no other run can have locked this file meanwhile.
        let _ = std::fs::remove_file(&self.lock_path);
        let _ = self.lock.unlock();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Row 9: two writers into one folder each got half of it.
    #[test]
    fn row_09_second_claim_is_refused_until_the_first_ends() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let first = OutputDir::claim(&out).unwrap();
        assert!(out.join(LOCK_FILE).exists());
        let err = OutputDir::claim(&out).unwrap_err().to_string();
        assert!(
            err.contains(&out.display().to_string())
                && err.contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(first);
        assert!(!out.join(LOCK_FILE).exists(), "the lock file goes with the run");
        let again = OutputDir::claim(&out).unwrap();
        assert_eq!(again.path(), out);
    }

    #[test]
    fn row_20_a_file_in_the_way_is_named_once() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("afile");
        std::fs::write(&file, b"x").unwrap();
        let err = OutputDir::claim(&file).unwrap_err().to_string();
        assert_eq!(
            err,
            format!("{}: output path exists and is a regular file, not a folder", file.display())
        );
    }

    #[test]
    fn a_lock_left_by_a_killed_run_does_not_block() {
        let dir = tempfile::tempdir().unwrap();
        // What SIGKILL leaves: the file, with nobody holding the lock.
        std::fs::write(dir.path().join(LOCK_FILE), b"99999999\n").unwrap();
        std::fs::write(dir.path().join(".edge-depth-99999999-3.tmp"), b"half").unwrap();
        let claimed = OutputDir::claim(dir.path()).unwrap();
        assert_eq!(claimed.stale_temps_removed, 1);
    }
}
