//! The exposure: the laser on, the arm watched on every sample the controller sends, on
//! the controller's clock, and keepalives that never hold the watch.

use super::{check_running, Executor, POLL};
use crate::error::{HwError, Result};
use crate::laser_proto::DaemonInfo;
use crate::rtde::RobotState;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// RTDE periods without a newer sample after which an exposure is stopped.
pub const STALE_PERIODS: u32 = 3;

impl Executor<'_> {
    /// Watches the arm from `set_pwm` until `exposure` has passed since `t0`: every
    /// sample newer than `from_ts` (controller time; it arrived at `from_at`) must show
    /// the arm still and the robot running; [`STALE_PERIODS`] RTDE periods after the
    /// arrival of the last sample with no newer one is an error. With the daemon, keepalives go out on the held connection four per deadman
    /// interval, written without waiting; their replies are read as they come. Returns
    /// the keepalives sent.
    pub(super) fn watch_exposure(
        &mut self,
        label: &str,
        settled: &RobotState,
        (from_ts, from_at): (f64, Instant),
        exposure: Duration,
        daemon: Option<&DaemonInfo>,
        t0: Instant,
    ) -> Result<usize> {
        let hz = self.rig.robot.rtde_frequency_hz;
        let stale = Duration::from_secs_f64(STALE_PERIODS as f64 / hz);
        let every = daemon.map(|d| Duration::from_secs_f64(d.deadman_s / 4.0).max(Duration::from_millis(5)));
        // The window runs from the arrival of the last sample checked (before set_pwm).
        let (mut last_ts, mut fresh_at) = (from_ts, from_at);
        let mut last_keepalive = Instant::now();
        let mut keepalives = 0usize;
        if let Some(stall) = self.opts.stall_during_exposure.take() {
            std::thread::sleep(stall); // no check-in, no keepalive: the watchdogs must act
        }
        while t0.elapsed() < exposure {
            self.kick();
            self.check_cancel()?;
            if self.tripped.load(Ordering::SeqCst) {
                break;
            }
            let wait = POLL
                .min(exposure.saturating_sub(t0.elapsed()))
                .min(stale.saturating_sub(fresh_at.elapsed()))
                .max(Duration::from_micros(100));
            let new = self.dev.arm.states_after(last_ts, wait)?;
            for (s, at) in &new {
                check_running(s)?;
                self.still_at(settled, s, label)?;
                (last_ts, fresh_at) = (s.timestamp_s, *at);
            }
            if new.is_empty() && fresh_at.elapsed() > stale {
                return Err(HwError::Timeout {
                    device: "robot (RTDE)",
                    what: format!(
                        "{label}: an RTDE sample newer than controller time {last_ts:.4} s while the laser was on \
                         (limit {STALE_PERIODS} periods at robot.rtde_frequency_hz = {hz} Hz)"
                    ),
                    after_s: fresh_at.elapsed().as_secs_f64(),
                });
            }
            if let Some(every) = every {
                if let Some(r) = self.dev.laser.keepalive_poll()? {
                    if !r.emitting() {
                        return Err(HwError::Device {
                            device: "laser (Pi daemon)",
                            message: format!(
                                "{label}: the daemon switched the laser off {:.3} s into the exposure: {}",
                                t0.elapsed().as_secs_f64(),
                                r.off_reason.as_deref().unwrap_or("(no reason given)")
                            ),
                        });
                    }
                }
                if !self.dev.laser.keepalive_owed() && last_keepalive.elapsed() >= every {
                    last_keepalive = Instant::now();
                    keepalives += 1;
                    self.dev.laser.keepalive_send()?;
                }
            }
        }
        Ok(keepalives)
    }
}
