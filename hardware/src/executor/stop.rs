//! Stopping: the laser first, then the arm, on every error; the watchdog that outlives
//! the executor while the laser is not known to be off.

use super::Executor;
use crate::error::{HwError, Result};
use serde_json::json;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

impl Executor<'_> {
    /// Stops the laser first (on fresh connections, confirmed by `status`, three tries),
    /// then the arm; logs both. When every laser stop failed, the laser may still be on:
    /// the watchdog keeps retrying (`laser_on` stays set) and the error says so — the
    /// session must not end as an ordinary error.
    pub fn safe_stop(&mut self, why: &str) -> Result<()> {
        // One laser stop, then the arm at once, then the laser's retries: a Pi that does
        // not answer must not keep the arm moving for the retries' timeouts.
        let mut laser = Err(HwError::Interrupted("not tried".into()));
        let mut tries = 0;
        if !self.opts.dry_run {
            tries += 1;
            laser = (self.dev.laser_stop)();
        }
        let arm = if self.opts.dry_run {
            Ok(String::new())
        } else {
            self.dev.arm.stop()
        };
        if !self.opts.dry_run {
            while laser.is_err() && tries < 3 {
                std::thread::sleep(Duration::from_millis(20));
                tries += 1;
                laser = (self.dev.laser_stop)();
            }
            if laser.is_ok() {
                self.laser_on.store(false, Ordering::SeqCst);
            } else {
                // Not known to be off: keep the watchdog retrying.
                self.laser_on.store(true, Ordering::SeqCst);
                self.kick_stale();
            }
        }
        let _ = self.log.write(
            "/event",
            &json!({"kind": "stop", "why": why, "laser_stop": laser.as_ref().map(|_| "ok".to_string()).unwrap_or_else(|e| e.to_string()),
                    "laser_stop_tries": tries,
                    "arm_stop": arm.as_ref().map(|_| "ok".to_string()).unwrap_or_else(|e| e.to_string())}),
        );
        let _ = self.log.sync();
        match laser {
            Ok(()) => Ok(()),
            Err(_) if self.opts.dry_run => Ok(()),
            Err(e) => {
                let msg = format!(
                    "LASER STATE UNKNOWN: `stop` failed {tries} times ({e}) after: {why}{}",
                    if self.dev.laser.daemon().is_some() {
                        "; the laser daemon's deadman switches it off once this process lets go of its connection"
                    } else {
                        "; degraded mode (no laser daemon): switch the laser off at the Pi"
                    }
                );
                let _ = self
                    .log
                    .write("/event", &json!({"kind": "laser_stop_failed", "message": msg}));
                let _ = self.log.sync();
                Err(HwError::Device {
                    device: "laser (Pi)",
                    message: msg,
                })
            }
        }
    }

    /// Makes the heartbeat stale at once, so the watchdog retries the stop now.
    fn kick_stale(&self) {
        if let Ok(mut t) = self.heartbeat.lock() {
            *t = Instant::now()
                .checked_sub(Duration::from_secs(3600))
                .unwrap_or_else(Instant::now);
        }
    }
}

impl Drop for Executor<'_> {
    /// A laser not known to be off is stopped once more; when that fails too, the
    /// watchdog thread outlives the executor and retries until the stop is confirmed.
    fn drop(&mut self) {
        if self.laser_on.load(Ordering::SeqCst) && (self.dev.laser_stop)().is_ok() {
            self.laser_on.store(false, Ordering::SeqCst);
        }
        self.kick_stale();
        self.wd_quit.store(true, Ordering::SeqCst);
    }
}

/// Runs `body` and, on any error, stops the laser first, then the arm, logs the error,
/// and returns it.
pub fn guarded<T>(ex: &mut Executor, body: impl FnOnce(&mut Executor) -> Result<T>) -> Result<T> {
    let r = body(ex);
    if let Err(e) = &r {
        let stop = ex.safe_stop(&e.to_string());
        let _ = ex.event(json!({"kind": "error", "message": e.to_string()}));
        // A failed laser stop outranks the error that led to it.
        stop?;
    }
    r
}
