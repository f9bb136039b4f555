//! The UR dashboard server (TCP 29999): one ASCII request line, one reply line, in
//! order on one connection, after a greeting line (`Connected: Universal Robots Dashboard
//! Server`). The replies this client reads (e-Series, PolyScope 5.6+):
//! - `is in remote control` → `true` / `false`: scripts from the network run only in
//!   remote control;
//! - `safetystatus` → `Safetystatus: NORMAL` (or `PROTECTIVE_STOP`, `SAFEGUARD_STOP`, …);
//! - `robotmode` → `Robotmode: RUNNING` (or `IDLE`, `POWER_OFF`, …);
//! - `programState` → `STOPPED <name>` / `PLAYING <name>` / `PAUSED <name>`.
//!
//! The parsers are pure (a line in, a value out); [`DashboardClient`] is the transport.

use crate::error::{HwError, Result};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

const DEV: &str = "robot (dashboard)";
/// The greeting the server sends on connect.
pub const GREETING: &str = "Connected: Universal Robots Dashboard Server";
/// Longest reply line accepted (bytes).
pub const MAX_LINE: usize = 4096;

/// What the dashboard says about the controller.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DashboardStatus {
    /// `is in remote control`.
    pub remote_control: bool,
    /// `robotmode`'s mode (`RUNNING`, `IDLE`, …).
    pub robot_mode: String,
    /// `safetystatus`'s status (`NORMAL`, `PROTECTIVE_STOP`, …).
    pub safety_status: String,
    /// `programState`'s state and program (`STOPPED <unnamed>`).
    pub program_state: String,
}

fn proto(m: String) -> HwError {
    HwError::Protocol {
        device: DEV,
        message: m,
    }
}

/// The value after `prefix` in a reply line (`Robotmode: RUNNING` → `RUNNING`).
pub fn parse_field<'a>(line: &'a str, prefix: &str, what: &str) -> Result<&'a str> {
    line.trim_end()
        .strip_prefix(prefix)
        .map(str::trim)
        .filter(|v| !v.is_empty() && v.chars().all(|c| c.is_ascii_uppercase() || c == '_'))
        .ok_or_else(|| proto(format!("`{what}`: expected `{prefix}<MODE>`, got {line:?}")))
}

/// `is in remote control`'s reply.
pub fn parse_bool(line: &str, what: &str) -> Result<bool> {
    match line.trim_end().to_ascii_lowercase().as_str() {
        "true" => Ok(true),
        "false" => Ok(false),
        _ => Err(proto(format!("`{what}`: expected `true` or `false`, got {line:?}"))),
    }
}

impl DashboardStatus {
    /// Whether the controller will run the scripts this client sends; the reason when not.
    pub fn ready(&self) -> std::result::Result<(), String> {
        if !self.remote_control {
            return Err("the controller is in local control: switch it to remote control on the teach pendant (scripts from the network are ignored)".into());
        }
        if self.safety_status != "NORMAL" {
            return Err(format!("safety status is {} (not NORMAL)", self.safety_status));
        }
        if self.robot_mode != "RUNNING" {
            return Err(format!(
                "robot mode is {} (power on and release the brakes)",
                self.robot_mode
            ));
        }
        if self.program_state.starts_with("PLAYING") {
            return Err(format!(
                "a program is running on the controller ({})",
                self.program_state
            ));
        }
        Ok(())
    }
}

/// A dashboard connection.
pub struct DashboardClient {
    s: TcpStream,
    addr: String,
    timeout: Duration,
    buf: Vec<u8>,
}

impl DashboardClient {
    /// Connects and reads the greeting within `timeout`.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self> {
        let a = addr.to_string();
        let s = TcpStream::connect_timeout(&addr, timeout).map_err(|e| HwError::io(DEV, &a, e))?;
        s.set_write_timeout(Some(timeout))
            .map_err(|e| HwError::io(DEV, &a, e))?;
        let mut c = DashboardClient {
            s,
            addr: a,
            timeout,
            buf: Vec::new(),
        };
        let g = c.line()?;
        if !g.starts_with("Connected: Universal Robots Dashboard Server") {
            return Err(proto(format!("unexpected greeting {g:?}")));
        }
        Ok(c)
    }

    /// One reply line within the timeout (as a whole: a trickling server times out).
    fn line(&mut self) -> Result<String> {
        let t0 = Instant::now();
        let mut chunk = [0u8; 512];
        loop {
            if let Some(i) = self.buf.iter().position(|b| *b == b'\n') {
                let l: Vec<u8> = self.buf.drain(..=i).collect();
                return String::from_utf8(l[..i].to_vec())
                    .map(|s| s.trim_end_matches('\r').to_string())
                    .map_err(|_| proto("reply is not UTF-8".into()));
            }
            if self.buf.len() > MAX_LINE {
                return Err(proto(format!("reply line over {MAX_LINE} bytes")));
            }
            let left = self.timeout.saturating_sub(t0.elapsed());
            if left.is_zero() {
                return Err(HwError::Timeout {
                    device: DEV,
                    what: "a reply line".into(),
                    after_s: t0.elapsed().as_secs_f64(),
                });
            }
            self.s
                .set_read_timeout(Some(left))
                .map_err(|e| HwError::io(DEV, &self.addr, e))?;
            match self.s.read(&mut chunk) {
                Ok(0) => return Err(proto("connection closed".into())),
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                Err(e) => return Err(HwError::io(DEV, &self.addr, e)),
            }
        }
    }

    /// Sends one command line and returns its reply line.
    pub fn query(&mut self, cmd: &str) -> Result<String> {
        self.s
            .write_all(format!("{cmd}\n").as_bytes())
            .map_err(|e| HwError::io(DEV, &self.addr, e))?;
        self.line()
    }

    /// Remote control, robot mode, safety status and program state.
    pub fn status(&mut self) -> Result<DashboardStatus> {
        let remote = self.query("is in remote control")?;
        let mode = self.query("robotmode")?;
        let safety = self.query("safetystatus")?;
        let program = self.query("programState")?;
        Ok(DashboardStatus {
            remote_control: parse_bool(&remote, "is in remote control")?,
            robot_mode: parse_field(&mode, "Robotmode:", "robotmode")?.to_string(),
            safety_status: parse_field(&safety, "Safetystatus:", "safetystatus")?.to_string(),
            program_state: program.trim().to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replies_parse_as_the_controller_writes_them() {
        assert_eq!(
            parse_field("Robotmode: RUNNING\n", "Robotmode:", "robotmode").unwrap(),
            "RUNNING"
        );
        assert_eq!(
            parse_field("Safetystatus: PROTECTIVE_STOP", "Safetystatus:", "safetystatus").unwrap(),
            "PROTECTIVE_STOP"
        );
        assert!(parse_field("could not understand: 'robotmode'", "Robotmode:", "robotmode").is_err());
        assert!(parse_bool("true", "x").unwrap());
        assert!(!parse_bool("False", "x").unwrap());
        assert!(parse_bool("yes", "x").is_err());
    }

    #[test]
    fn only_a_normal_running_remote_idle_controller_is_ready() {
        let ok = DashboardStatus {
            remote_control: true,
            robot_mode: "RUNNING".into(),
            safety_status: "NORMAL".into(),
            program_state: "STOPPED <unnamed>".into(),
        };
        assert!(ok.ready().is_ok());
        for (s, want) in [
            (
                DashboardStatus {
                    remote_control: false,
                    ..ok.clone()
                },
                "remote control",
            ),
            (
                DashboardStatus {
                    safety_status: "PROTECTIVE_STOP".into(),
                    ..ok.clone()
                },
                "PROTECTIVE_STOP",
            ),
            (
                DashboardStatus {
                    robot_mode: "POWER_OFF".into(),
                    ..ok.clone()
                },
                "POWER_OFF",
            ),
            (
                DashboardStatus {
                    program_state: "PLAYING x.urp".into(),
                    ..ok.clone()
                },
                "program",
            ),
        ] {
            assert!(s.ready().unwrap_err().contains(want), "{s:?}");
        }
    }
}
