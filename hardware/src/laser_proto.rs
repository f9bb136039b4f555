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
    },
    /// PWM off.
    Stop,
    /// Query the state.
    Status,
}

impl Request {
    /// The request's bytes (one compact JSON object, no newline).
    pub fn encode(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("plain data serialises")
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
        }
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
        if matches!(request, Request::Status) {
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
        let s = |r: Request| String::from_utf8(r.encode()).unwrap();
        assert_eq!(
            s(Request::Start { duty_cycle: 0.0 }),
            r#"{"action":"start","duty_cycle":0.0}"#
        );
        assert_eq!(
            s(Request::SetPwm {
                duty_cycle: 42.5,
                frequency: 100.0
            }),
            r#"{"action":"set_pwm","duty_cycle":42.5,"frequency":100.0}"#
        );
        assert_eq!(s(Request::Stop), r#"{"action":"stop"}"#);
        assert_eq!(s(Request::Status), r#"{"action":"status"}"#);
        // The Pi's own examples use integers; they parse too.
        assert_eq!(
            Request::decode(br#"{"action":"start","duty_cycle":0}"#).unwrap(),
            Request::Start { duty_cycle: 0.0 }
        );
        assert!(Request::decode(br#"{"action":"fire"}"#).is_err());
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
