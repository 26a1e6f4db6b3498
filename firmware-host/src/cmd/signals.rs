//! Signals for file runs: SIGINT and SIGTERM end the run after the frame in hand (summary.json
//! marked as stopped, exit 128 + the signal number: 130, 143); a second one ends the process at
//! once. SIGXFSZ (`ulimit -f` reached) is caught so the write fails with a named error instead of
//! killing the process without a word.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use signal_hook::consts::{SIGINT, SIGTERM};

pub struct Stop {
    /// Set by the first SIGINT/SIGTERM; the frame loop polls it.
    pub flag: Arc<AtomicBool>,
    signal: Arc<AtomicUsize>,
}

impl Stop {
    pub fn install() -> Result<Stop> {
        let flag = Arc::new(AtomicBool::new(false));
        let signal = Arc::new(AtomicUsize::new(0));
        for sig in [SIGINT, SIGTERM] {
            // Registered first, so it sees the flag from the previous signal: the second one exits.
            signal_hook::flag::register_conditional_shutdown(sig, 128 + sig, flag.clone())
                .context("installing the signal handlers")?;
            signal_hook::flag::register_usize(sig, signal.clone(), sig as usize)
                .context("installing the signal handlers")?;
            signal_hook::flag::register(sig, flag.clone())
                .context("installing the signal handlers")?;
        }
        Ok(Stop { flag, signal })
    }

    /// "SIGINT" or "SIGTERM" once one arrived.
    pub fn name(&self) -> Option<&'static str> {
        match self.signal.load(Ordering::SeqCst) as i32 {
            SIGINT => Some("SIGINT"),
            SIGTERM => Some("SIGTERM"),
            _ => None,
        }
    }

    /// The shell convention for a process ended by a signal: 128 + its number.
    pub fn exit_code(&self) -> Option<u8> {
        let sig = self.signal.load(Ordering::SeqCst);
        (sig != 0).then(|| (128 + sig) as u8)
    }
}

/// Past `ulimit -f`, a write returns EFBIG ("File too large", named by the writer) instead of
/// the default SIGXFSZ killing the process.
pub fn report_file_size_limit() {
    #[cfg(unix)]
    {
        let _ = signal_hook::flag::register(
            signal_hook::consts::SIGXFSZ,
            Arc::new(AtomicBool::new(false)),
        );
    }
}
