//! The PWM output the daemon drives: the Pi's hardware PWM, or a memory for tests.

use std::sync::{Arc, Mutex};

/// The PWM output that gates the laser.
pub trait PwmOutput: Send {
    /// Drives the output at `duty_pct` (%) and `frequency_hz`.
    fn set(&mut self, duty_pct: f64, frequency_hz: f64) -> std::io::Result<()>;
    /// Output off (duty 0). Called often; must be idempotent.
    fn off(&mut self) -> std::io::Result<()>;
    /// What it is, for the log.
    fn describe(&self) -> String;
    /// A file that switches the output off when "0" is written to it (the sysfs
    /// `enable` of a hardware PWM channel): what the binary's fatal-signal handler writes,
    /// with nothing but `write(2)`, when the process cannot go through this trait.
    fn emergency_off_file(&self) -> Option<std::path::PathBuf> {
        None
    }
}

/// An output that only remembers what it was told (tests, and `rats-laserd --sim`).
#[derive(Clone, Default)]
pub struct MemoryOutput {
    /// The current `(duty %, frequency Hz)`.
    pub state: Arc<Mutex<(f64, f64)>>,
}

impl PwmOutput for MemoryOutput {
    fn set(&mut self, duty_pct: f64, frequency_hz: f64) -> std::io::Result<()> {
        *self.state.lock().unwrap_or_else(|p| p.into_inner()) = (duty_pct, frequency_hz);
        Ok(())
    }
    fn off(&mut self) -> std::io::Result<()> {
        self.state.lock().unwrap_or_else(|p| p.into_inner()).0 = 0.0;
        Ok(())
    }
    fn describe(&self) -> String {
        "simulated output (memory)".into()
    }
}

/// The Raspberry Pi's hardware PWM through `rppal` (feature `gpio`, Linux only).
#[cfg(all(feature = "gpio", target_os = "linux"))]
pub mod gpio {
    use super::PwmOutput;
    use rppal::pwm::{Channel, Polarity, Pwm};

    /// A hardware PWM channel (`Pwm0` = GPIO 18, `Pwm1` = GPIO 19 with the usual overlay).
    pub struct HardwarePwm {
        pwm: Pwm,
        channel: u8,
    }

    impl HardwarePwm {
        /// Opens the channel with the output disabled.
        pub fn open(channel: u8) -> std::io::Result<Self> {
            let ch = match channel {
                0 => Channel::Pwm0,
                1 => Channel::Pwm1,
                c => return Err(std::io::Error::other(format!("PWM channel {c}: must be 0 or 1"))),
            };
            let pwm = Pwm::with_frequency(ch, 100.0, 0.0, Polarity::Normal, false).map_err(std::io::Error::other)?;
            Ok(HardwarePwm { pwm, channel })
        }
    }

    impl PwmOutput for HardwarePwm {
        fn set(&mut self, duty_pct: f64, frequency_hz: f64) -> std::io::Result<()> {
            self.pwm
                .set_frequency(frequency_hz, duty_pct / 100.0)
                .and_then(|_| self.pwm.enable())
                .map_err(std::io::Error::other)
        }
        fn off(&mut self) -> std::io::Result<()> {
            // Duty 0 first (the output low even if disabling fails), then disable.
            let a = self.pwm.set_duty_cycle(0.0);
            let b = self.pwm.disable();
            a.and(b).map_err(std::io::Error::other)
        }
        fn describe(&self) -> String {
            format!("Raspberry Pi hardware PWM channel {}", self.channel)
        }
        fn emergency_off_file(&self) -> Option<std::path::PathBuf> {
            // rppal's sysfs channel (the Pi's PWM is pwmchip0 with the usual overlay).
            Some(format!("/sys/class/pwm/pwmchip0/pwm{}/enable", self.channel).into())
        }
    }
}
