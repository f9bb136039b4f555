//! The laser Pi's JSON-over-TCP protocol (SPEC §10), pure.
//!
//! One JSON object per request; the reply is one JSON object of at most
//! [`MAX_REPLY`] bytes. Requests: `{"action":"start","duty_cycle":0}`,
//! `{"action":"set_pwm","duty_cycle":DC,"frequency":F}`, `{"action":"stop"}`,
//! `{"action":"status"}`.
//!
//! The SPEC does not fix the reply's fields. This client requires an object and reads:
//! `"status"` (`"ok"` or `"error"`, required), `"message"` (on errors), and for
//! `status` requests `"running"` (bool) and `"duty_cycle"` (number), from which it decides
//! whether the laser is emitting. Any other shape is a protocol error: a Pi that lies
//! must not be taken at its word.
//!
//! Extensions of this project's laser daemon ([`crate::laserd`], protocol
//! [`DAEMON_PROTOCOL`]); a Pi that knows only the four SPEC actions is never sent them:
//! - its `status` reply also carries `"daemon"` (the protocol name), `"deadman_s"`,
//!   `"max_on_s"`, `"duty_max_pct"` and `"off_reason"` (why the daemon last switched the
//!   output off on its own). The client detects the daemon from that reply.
//! - `set_pwm` may carry `"max_on_s"`: the daemon switches the output off that long after
//!   the emission started, whatever the client does.
//! - `{"action":"keepalive"}`: any request is a sign of life for the daemon's deadman;
//!   this one changes nothing and is answered like `status`.
//! - `{"action":"ack"}`: the owner of a cut-off emission has read its `off_reason`; the
//!   daemon keeps reporting it until then (a `start` does not clear it).
//! - every reply carries `"nonce"`, and status replies `"auth"` (`"hmac-sha256"` when the
//!   daemon has a key, `"none"` when not): with a key, `start`, `set_pwm` and `ack` carry
//!   `"auth"`, the proof of [`crate::laser_auth`].

use crate::error::{HwError, Result};
use serde::{Deserialize, Serialize};

/// Largest reply the Pi sends (bytes).
pub const MAX_REPLY: usize = 1024;
const DEV: &str = "laser (Pi)";

/// A request to the Pi.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "action", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    /// Arm the PWM output at a duty cycle (the executor always sends 0).
    Start {
        /// Duty cycle (%).
        duty_cycle: f64,
    },
    /// Set the PWM duty cycle and frequency: the laser emits when duty > 0.
    SetPwm {
        /// Duty cycle (%).
        duty_cycle: f64,
        /// PWM frequency (Hz).
        frequency: f64,
        /// The daemon's on-time limit for this emission (s); sent to the daemon only.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        max_on_s: Option<f64>,
    },
    /// PWM off.
    Stop,
    /// Query the state.
    Status,
    /// A sign of life for the daemon's deadman (daemon only); answered like `status`.
    Keepalive,
    /// The daemon's last cut-off has been read: clear `off_reason` (daemon only).
    Ack,
}

/// The protocol name the laser daemon announces in its `status` replies.
pub const DAEMON_PROTOCOL: &str = "rats-laserd/2";

impl Request {
    /// A request with duty 0 at `frequency`, for tests and the `start` of a shot.
    pub fn pwm(duty_cycle: f64, frequency: f64) -> Self {
        Request::SetPwm {
            duty_cycle,
            frequency,
            max_on_s: None,
        }
    }

    /// The request's bytes (one compact JSON object, no newline). A non-finite number is
    /// refused: serde_json would send it as `null`, which a Pi may read as anything.
    pub fn encode(&self) -> Result<Vec<u8>> {
        let nums: Vec<f64> = match *self {
            Request::Start { duty_cycle } => vec![duty_cycle],
            Request::SetPwm {
                duty_cycle,
                frequency,
                max_on_s,
            } => [duty_cycle, frequency].into_iter().chain(max_on_s).collect(),
            Request::Stop | Request::Status | Request::Keepalive | Request::Ack => vec![],
        };
        if let Some(v) = nums.iter().find(|v| !v.is_finite()) {
            return Err(HwError::Refused(format!(
                "laser request `{}` holds a non-finite number ({v}): not sent",
                self.action()
            )));
        }
        Ok(serde_json::to_vec(self).expect("plain data serialises"))
    }

    /// The request's bytes with the daemon's proof (`"auth"`) under `key` and the
    /// connection's `nonce` ([`crate::laser_auth`]).
    pub fn encode_authenticated(&self, key: &crate::laser_auth::Key, nonce: &str) -> Result<Vec<u8>> {
        let mut v: serde_json::Value = serde_json::from_slice(&self.encode()?).expect("our own JSON");
        let tag = key.mac(nonce, &v);
        v["auth"] = serde_json::Value::String(tag);
        Ok(serde_json::to_vec(&v).expect("plain data serialises"))
    }

    /// Whether the daemon asks a key holder to prove this request.
    pub fn needs_auth(&self) -> bool {
        matches!(self, Request::Start { .. } | Request::SetPwm { .. } | Request::Ack)
    }

    /// Parses a request (the simulated Pi's side).
    pub fn decode(bytes: &[u8]) -> Result<Self> {
        serde_json::from_slice(bytes).map_err(|e| HwError::Protocol {
            device: DEV,
            message: format!("bad request {:?}: {e}", String::from_utf8_lossy(bytes)),
        })
    }

    /// The action name.
    pub fn action(&self) -> &'static str {
        match self {
            Request::Start { .. } => "start",
            Request::SetPwm { .. } => "set_pwm",
            Request::Stop => "stop",
            Request::Status => "status",
            Request::Keepalive => "keepalive",
            Request::Ack => "ack",
        }
    }
}

/// The Pi's reply.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reply {
    /// `"ok"` or `"error"`.
    pub status: String,
    /// Error text.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// Whether the PWM output is active (status replies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub running: Option<bool>,
    /// Current duty cycle (%) (status replies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duty_cycle: Option<f64>,
    /// Current frequency (Hz) (status replies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frequency: Option<f64>,
    /// The daemon's protocol ([`DAEMON_PROTOCOL`]); absent from a plain Pi.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub daemon: Option<String>,
    /// The daemon's deadman interval (s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deadman_s: Option<f64>,
    /// The daemon's longest emission (s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_on_s: Option<f64>,
    /// The daemon's duty ceiling (%).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duty_max_pct: Option<f64>,
    /// Why the daemon last switched the output off on its own (deadman, on-time limit,
    /// owner connection closed, an output that failed to switch off), until its owner
    /// sends `ack`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub off_reason: Option<String>,
    /// The connection's nonce for the next authenticated request (daemon only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nonce: Option<String>,
    /// What the daemon requires of `start`/`set_pwm`/`ack`: `"hmac-sha256"` or `"none"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub auth: Option<String>,
}

/// What the laser daemon announced about itself in a `status` reply.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DaemonInfo {
    /// Protocol name.
    pub protocol: String,
    /// Deadman interval (s): the client must send a request at least this often while
    /// the laser is on.
    pub deadman_s: f64,
    /// Longest emission the daemon allows (s).
    pub max_on_s: f64,
    /// Duty ceiling (%).
    pub duty_max_pct: f64,
    /// Whether `start`/`set_pwm`/`ack` must carry a proof under the shared key.
    pub auth_required: bool,
}

impl Reply {
    /// A plain `{"status":"ok"}`.
    pub fn ok() -> Self {
        Reply {
            status: "ok".into(),
            message: None,
            running: None,
            duty_cycle: None,
            frequency: None,
            daemon: None,
            deadman_s: None,
            max_on_s: None,
            duty_max_pct: None,
            off_reason: None,
            nonce: None,
            auth: None,
        }
    }

    /// An error reply.
    pub fn error(message: impl Into<String>) -> Self {
        Reply {
            status: "error".into(),
            message: Some(message.into()),
            ..Reply::ok()
        }
    }

    /// The daemon's self-description, when this is a status reply from the daemon with
    /// every field present and sane; `None` from a plain Pi.
    pub fn daemon_info(&self) -> Option<DaemonInfo> {
        let p = self.daemon.as_deref()?;
        let (d, m, c) = (self.deadman_s?, self.max_on_s?, self.duty_max_pct?);
        (p == DAEMON_PROTOCOL && d.is_finite() && d > 0.0 && m.is_finite() && m > 0.0 && (0.0..=100.0).contains(&c))
            .then(|| DaemonInfo {
                protocol: p.to_string(),
                deadman_s: d,
                max_on_s: m,
                duty_max_pct: c,
                auth_required: self.auth.as_deref() == Some("hmac-sha256"),
            })
    }

    /// The reply's bytes.
    pub fn encode(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("plain data serialises")
    }

    /// Parses and checks a reply to `request`: a JSON object with `"status":"ok"`;
    /// status replies must say `running` and `duty_cycle`.
    pub fn decode(bytes: &[u8], request: &Request) -> Result<Self> {
        let shown = String::from_utf8_lossy(bytes);
        let r: Reply = serde_json::from_slice(bytes).map_err(|e| HwError::Protocol {
            device: DEV,
            message: format!(
                "reply to `{}` is not a valid reply object ({e}): {shown:?}",
                request.action()
            ),
        })?;
        match r.status.as_str() {
            "ok" => {}
            "error" => {
                return Err(HwError::Device {
                    device: DEV,
                    message: format!(
                        "refused `{}`: {}",
                        request.action(),
                        r.message.as_deref().unwrap_or("(no message)")
                    ),
                })
            }
            other => {
                return Err(HwError::Protocol {
                    device: DEV,
                    message: format!("reply to `{}` has status {other:?}: {shown:?}", request.action()),
                })
            }
        }
        if matches!(request, Request::Status | Request::Keepalive | Request::Ack) {
            match (r.running, r.duty_cycle) {
                (Some(_), Some(d)) if d.is_finite() => {}
                _ => {
                    return Err(HwError::Protocol {
                        device: DEV,
                        message: format!("status reply lacks `running`/`duty_cycle`: {shown:?}"),
                    })
                }
            }
        }
        Ok(r)
    }

    /// For a status reply: is the laser emitting?
    pub fn emitting(&self) -> bool {
        self.running.unwrap_or(true) && self.duty_cycle.unwrap_or(1.0) > 0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_are_the_documented_json() {
        let s = |r: Request| String::from_utf8(r.encode().unwrap()).unwrap();
        assert_eq!(
            s(Request::Start { duty_cycle: 0.0 }),
            r#"{"action":"start","duty_cycle":0.0}"#
        );
        assert_eq!(
            s(Request::pwm(42.5, 100.0)),
            r#"{"action":"set_pwm","duty_cycle":42.5,"frequency":100.0}"#
        );
        assert_eq!(
            s(Request::SetPwm {
                duty_cycle: 42.5,
                frequency: 100.0,
                max_on_s: Some(1.6)
            }),
            r#"{"action":"set_pwm","duty_cycle":42.5,"frequency":100.0,"max_on_s":1.6}"#
        );
        assert_eq!(s(Request::Keepalive), r#"{"action":"keepalive"}"#);
        assert_eq!(s(Request::Stop), r#"{"action":"stop"}"#);
        assert_eq!(s(Request::Status), r#"{"action":"status"}"#);
        // The Pi's own examples use integers; they parse too.
        assert_eq!(
            Request::decode(br#"{"action":"start","duty_cycle":0}"#).unwrap(),
            Request::Start { duty_cycle: 0.0 }
        );
        assert!(Request::decode(br#"{"action":"fire"}"#).is_err());
    }

    /// serde_json writes NaN as `null`: a duty cycle of NaN would reach the Pi as `null`.
    #[test]
    fn a_non_finite_number_is_never_sent() {
        for r in [
            Request::pwm(f64::NAN, 100.0),
            Request::pwm(50.0, f64::INFINITY),
            Request::Start { duty_cycle: f64::NAN },
            Request::SetPwm {
                duty_cycle: 50.0,
                frequency: 100.0,
                max_on_s: Some(f64::NAN),
            },
        ] {
            let e = r.encode().unwrap_err().to_string();
            assert!(e.contains("non-finite") && e.contains(r.action()), "{e}");
        }
    }

    #[test]
    fn the_daemon_is_told_from_a_plain_pi_by_its_status_reply() {
        let st = Request::Status;
        let plain = Reply::decode(br#"{"status":"ok","running":false,"duty_cycle":0}"#, &st).unwrap();
        assert_eq!(plain.daemon_info(), None);
        let d = Reply::decode(
            br#"{"status":"ok","running":false,"duty_cycle":0,"daemon":"rats-laserd/2","deadman_s":0.25,"max_on_s":2,"duty_max_pct":100}"#,
            &st,
        )
        .unwrap();
        assert_eq!(d.daemon_info().unwrap().deadman_s, 0.25);
        // Another protocol, or a missing field: not the daemon.
        let other = Reply::decode(
            br#"{"status":"ok","running":false,"duty_cycle":0,"daemon":"x/9","deadman_s":0.25,"max_on_s":2,"duty_max_pct":100}"#,
            &st,
        )
        .unwrap();
        assert_eq!(other.daemon_info(), None);
    }

    #[test]
    fn replies_are_checked_not_trusted() {
        let st = Request::Status;
        let r = Reply::decode(br#"{"status":"ok","running":false,"duty_cycle":0}"#, &st).unwrap();
        assert!(!r.emitting());
        let r = Reply::decode(br#"{"status":"ok","running":true,"duty_cycle":40}"#, &st).unwrap();
        assert!(r.emitting());
        for bad in [
            &b"garbage"[..],
            br#"{"status":"ok"}"#,
            br#"[1,2]"#,
            br#"{"status":"maybe"}"#,
            b"",
        ] {
            let e = Reply::decode(bad, &st).unwrap_err();
            assert!(matches!(e, HwError::Protocol { .. }), "{e}");
        }
        let e = Reply::decode(br#"{"status":"error","message":"interlock open"}"#, &Request::Stop).unwrap_err();
        assert!(e.to_string().contains("interlock open"), "{e}");
    }
}
