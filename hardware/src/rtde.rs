//! UR RTDE protocol version 2 (TCP 30004), pure: bytes in, messages out.
//!
//! A packet is `u16 size` (big-endian, header included) · `u8 type` · payload. Types
//! (SPEC §10): `V` request protocol version, `v` controller version, `O` setup outputs,
//! `I` setup inputs, `S` start, `P` pause, `U` data package, `M` text message. All numbers
//! are big-endian. [`Codec`] frames a byte stream; [`Packet::encode`] and
//! [`Packet::decode`] convert one packet; [`Recipe`] packs and unpacks data packages.

use crate::error::{HwError, Result};

/// RTDE protocol version this client speaks.
pub const PROTOCOL_VERSION: u16 = 2;

/// Robot mode `RUNNING` (RTDE `robot_mode`).
pub const ROBOT_MODE_RUNNING: i32 = 7;
/// Safety status `NORMAL` (RTDE `safety_status`).
pub const SAFETY_NORMAL: i32 = 1;
/// Safety status `PROTECTIVE_STOP`.
pub const SAFETY_PROTECTIVE_STOP: i32 = 3;

/// `runtime_state` PLAYING: the controller is running a program (our script).
pub const RUNTIME_PLAYING: u32 = 2;

/// The variables this client subscribes to, in recipe order.
pub const OUTPUTS: [&str; 7] = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "robot_mode",
    "safety_status",
    "tcp_offset",
    "runtime_state",
];

/// One RTDE field value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// `DOUBLE`.
    Double(f64),
    /// `VECTOR6D`.
    Vector6(
        /// The six values.
        [f64; 6],
    ),
    /// `INT32`.
    Int32(i32),
    /// `UINT32`.
    Uint32(u32),
    /// `UINT8` / `BOOL`.
    Uint8(u8),
}

/// The RTDE type names this codec knows, with their sizes.
pub fn type_size(name: &str) -> Option<usize> {
    Some(match name {
        "DOUBLE" => 8,
        "VECTOR6D" => 48,
        "VECTOR3D" => 24,
        "INT32" | "UINT32" => 4,
        "VECTOR6INT32" | "VECTOR6UINT32" => 24,
        "UINT64" => 8,
        "UINT8" | "BOOL" => 1,
        _ => return None,
    })
}

/// One RTDE packet.
#[derive(Clone, Debug, PartialEq)]
pub enum Packet {
    /// `V` from the client: the protocol version it wants.
    RequestProtocolVersion(u16),
    /// `V` from the controller: accepted?
    ProtocolVersionReply(bool),
    /// `v` from the client (empty).
    GetControllerVersion,
    /// `v` from the controller: major, minor, bugfix, build.
    ControllerVersion([u32; 4]),
    /// `O` from the client: frequency (Hz) and variable names.
    SetupOutputs {
        /// Update frequency (Hz).
        frequency_hz: f64,
        /// Variable names.
        names: Vec<String>,
    },
    /// `O` from the controller: recipe id and type names (`NOT_FOUND` for unknown names).
    OutputsReply {
        /// Recipe id (0 on failure).
        recipe: u8,
        /// Type names, in request order.
        types: Vec<String>,
    },
    /// `I` from the client: input variable names.
    SetupInputs(Vec<String>),
    /// `I` from the controller: recipe id and types (`IN_USE` / `NOT_FOUND` on failure).
    InputsReply {
        /// Recipe id.
        recipe: u8,
        /// Type names.
        types: Vec<String>,
    },
    /// `S` from the client.
    Start,
    /// `S` from the controller.
    StartReply(bool),
    /// `P` from the client.
    Pause,
    /// `P` from the controller.
    PauseReply(bool),
    /// `U`: recipe id and packed fields.
    Data {
        /// Recipe id.
        recipe: u8,
        /// Packed big-endian fields.
        payload: Vec<u8>,
    },
    /// `M`: a text message (v2 layout: message, source, warning level).
    Text {
        /// The message.
        message: String,
        /// Its source.
        source: String,
        /// 0 exception, 1 error, 2 warning, 3 info.
        level: u8,
    },
}

/// Which side sent a packet: replies and requests share type bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// Sent by the client.
    Client,
    /// Sent by the controller.
    Controller,
}

fn protocol(msg: impl Into<String>) -> HwError {
    HwError::Protocol {
        device: "robot (RTDE)",
        message: msg.into(),
    }
}

impl Packet {
    /// The packet's type byte.
    pub fn type_byte(&self) -> u8 {
        match self {
            Packet::RequestProtocolVersion(_) | Packet::ProtocolVersionReply(_) => b'V',
            Packet::GetControllerVersion | Packet::ControllerVersion(_) => b'v',
            Packet::SetupOutputs { .. } | Packet::OutputsReply { .. } => b'O',
            Packet::SetupInputs(_) | Packet::InputsReply { .. } => b'I',
            Packet::Start | Packet::StartReply(_) => b'S',
            Packet::Pause | Packet::PauseReply(_) => b'P',
            Packet::Data { .. } => b'U',
            Packet::Text { .. } => b'M',
        }
    }

    /// The whole packet, header included.
    pub fn encode(&self) -> Vec<u8> {
        let mut p = Vec::new();
        match self {
            Packet::RequestProtocolVersion(v) => p.extend_from_slice(&v.to_be_bytes()),
            Packet::ProtocolVersionReply(ok) | Packet::StartReply(ok) | Packet::PauseReply(ok) => p.push(*ok as u8),
            Packet::GetControllerVersion | Packet::Start | Packet::Pause => {}
            Packet::ControllerVersion(v) => v.iter().for_each(|x| p.extend_from_slice(&x.to_be_bytes())),
            Packet::SetupOutputs { frequency_hz, names } => {
                p.extend_from_slice(&frequency_hz.to_be_bytes());
                p.extend_from_slice(names.join(",").as_bytes());
            }
            Packet::SetupInputs(names) => p.extend_from_slice(names.join(",").as_bytes()),
            Packet::OutputsReply { recipe, types } | Packet::InputsReply { recipe, types } => {
                p.push(*recipe);
                p.extend_from_slice(types.join(",").as_bytes());
            }
            Packet::Data { recipe, payload } => {
                p.push(*recipe);
                p.extend_from_slice(payload);
            }
            Packet::Text { message, source, level } => {
                p.push(message.len().min(255) as u8);
                p.extend_from_slice(&message.as_bytes()[..message.len().min(255)]);
                p.push(source.len().min(255) as u8);
                p.extend_from_slice(&source.as_bytes()[..source.len().min(255)]);
                p.push(*level);
            }
        }
        let size = (p.len() + 3) as u16;
        let mut out = Vec::with_capacity(p.len() + 3);
        out.extend_from_slice(&size.to_be_bytes());
        out.push(self.type_byte());
        out.extend_from_slice(&p);
        out
    }

    /// Decodes one packet's type byte and payload, as sent by `from`.
    pub fn decode(kind: u8, payload: &[u8], from: Side) -> Result<Packet> {
        let need = |n: usize| {
            if payload.len() < n {
                Err(protocol(format!(
                    "packet '{}' has {} payload bytes, needs {n}",
                    kind as char,
                    payload.len()
                )))
            } else {
                Ok(())
            }
        };
        let text = |b: &[u8]| {
            String::from_utf8(b.to_vec()).map_err(|_| protocol(format!("packet '{}': text is not UTF-8", kind as char)))
        };
        let list = |b: &[u8]| -> Result<Vec<String>> {
            Ok(text(b)?
                .split(',')
                .filter(|s| !s.is_empty())
                .map(str::to_string)
                .collect())
        };
        use Side::*;
        Ok(match (kind, from) {
            (b'V', Client) => {
                need(2)?;
                Packet::RequestProtocolVersion(u16::from_be_bytes([payload[0], payload[1]]))
            }
            (b'V', Controller) => {
                need(1)?;
                Packet::ProtocolVersionReply(payload[0] != 0)
            }
            (b'v', Client) => Packet::GetControllerVersion,
            (b'v', Controller) => {
                need(16)?;
                Packet::ControllerVersion(std::array::from_fn(|i| {
                    u32::from_be_bytes(payload[4 * i..4 * i + 4].try_into().expect("4 bytes"))
                }))
            }
            (b'O', Client) => {
                need(8)?;
                Packet::SetupOutputs {
                    frequency_hz: f64::from_be_bytes(payload[..8].try_into().expect("8 bytes")),
                    names: list(&payload[8..])?,
                }
            }
            (b'O', Controller) => {
                need(1)?;
                Packet::OutputsReply {
                    recipe: payload[0],
                    types: list(&payload[1..])?,
                }
            }
            (b'I', Client) => Packet::SetupInputs(list(payload)?),
            (b'I', Controller) => {
                need(1)?;
                Packet::InputsReply {
                    recipe: payload[0],
                    types: list(&payload[1..])?,
                }
            }
            (b'S', Client) => Packet::Start,
            (b'S', Controller) => {
                need(1)?;
                Packet::StartReply(payload[0] != 0)
            }
            (b'P', Client) => Packet::Pause,
            (b'P', Controller) => {
                need(1)?;
                Packet::PauseReply(payload[0] != 0)
            }
            (b'U', _) => {
                need(1)?;
                Packet::Data {
                    recipe: payload[0],
                    payload: payload[1..].to_vec(),
                }
            }
            (b'M', _) => {
                need(1)?;
                let n = payload[0] as usize;
                need(1 + n + 1)?;
                let message = text(&payload[1..1 + n])?;
                let m = payload[1 + n] as usize;
                need(1 + n + 1 + m + 1)?;
                Packet::Text {
                    message,
                    source: text(&payload[2 + n..2 + n + m])?,
                    level: payload[2 + n + m],
                }
            }
            (k, _) => return Err(protocol(format!("unknown packet type byte 0x{k:02x}"))),
        })
    }
}

/// Frames a byte stream into packets.
#[derive(Default)]
pub struct Codec {
    buf: Vec<u8>,
}

impl Codec {
    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// The next whole packet, if one has arrived.
    pub fn next_packet(&mut self, from: Side) -> Result<Option<Packet>> {
        if self.buf.len() < 3 {
            return Ok(None);
        }
        let size = u16::from_be_bytes([self.buf[0], self.buf[1]]) as usize;
        if size < 3 {
            return Err(protocol(format!("packet size {size} is below the 3-byte header")));
        }
        if self.buf.len() < size {
            return Ok(None);
        }
        let kind = self.buf[2];
        let pkt = Packet::decode(kind, &self.buf[3..size], from);
        self.buf.drain(..size);
        pkt.map(Some)
    }
}

/// A data-package layout: type names in order.
#[derive(Clone, Debug, PartialEq)]
pub struct Recipe {
    /// Recipe id.
    pub id: u8,
    /// Type names.
    pub types: Vec<String>,
}

impl Recipe {
    /// Unpacks a data payload.
    pub fn unpack(&self, payload: &[u8]) -> Result<Vec<Value>> {
        let mut at = 0;
        let mut out = Vec::with_capacity(self.types.len());
        for t in &self.types {
            let n = type_size(t).ok_or_else(|| protocol(format!("recipe {}: unknown type {t}", self.id)))?;
            let b = payload.get(at..at + n).ok_or_else(|| {
                protocol(format!(
                    "data package for recipe {} is {} bytes, too short for its types {:?}",
                    self.id,
                    payload.len(),
                    self.types
                ))
            })?;
            let f = |k: usize| f64::from_be_bytes(b[8 * k..8 * k + 8].try_into().expect("8 bytes"));
            out.push(match t.as_str() {
                "DOUBLE" => Value::Double(f(0)),
                "VECTOR6D" => Value::Vector6(std::array::from_fn(f)),
                "INT32" => Value::Int32(i32::from_be_bytes(b.try_into().expect("4 bytes"))),
                "UINT32" => Value::Uint32(u32::from_be_bytes(b.try_into().expect("4 bytes"))),
                "UINT8" | "BOOL" => Value::Uint8(b[0]),
                other => return Err(protocol(format!("recipe {}: type {other} not supported", self.id))),
            });
            at += n;
        }
        if at != payload.len() {
            return Err(protocol(format!(
                "data package for recipe {} has {} bytes, its types need {at}",
                self.id,
                payload.len()
            )));
        }
        Ok(out)
    }

    /// Packs values (the simulated controller's side).
    pub fn pack(values: &[Value]) -> Vec<u8> {
        let mut p = Vec::new();
        for v in values {
            match v {
                Value::Double(x) => p.extend_from_slice(&x.to_be_bytes()),
                Value::Vector6(a) => a.iter().for_each(|x| p.extend_from_slice(&x.to_be_bytes())),
                Value::Int32(x) => p.extend_from_slice(&x.to_be_bytes()),
                Value::Uint32(x) => p.extend_from_slice(&x.to_be_bytes()),
                Value::Uint8(x) => p.push(*x),
            }
        }
        p
    }
}

/// What the executor reads from the robot every cycle.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct RobotState {
    /// Controller time (s).
    pub timestamp_s: f64,
    /// `actual_TCP_pose`: x, y, z (m) and rotation vector (rad), base frame.
    pub tcp_pose: [f64; 6],
    /// `actual_q` (rad).
    pub q: [f64; 6],
    /// `robot_mode` (7 = running).
    pub robot_mode: i32,
    /// `safety_status` (1 = normal, 3 = protective stop).
    pub safety_status: i32,
    /// `tcp_offset`: the controller's active tool offset, flange → TCP, as a UR pose (m,
    /// rotation vector). `actual_TCP_pose` and `movel` targets are the TCP, not the flange.
    pub tcp_offset: [f64; 6],
    /// `runtime_state` (2 = playing a program).
    pub runtime_state: u32,
}

impl RobotState {
    /// Reads the [`OUTPUTS`] recipe's values.
    pub fn from_values(v: &[Value]) -> Result<Self> {
        match v {
            [Value::Double(t), Value::Vector6(p), Value::Vector6(q), Value::Int32(m), Value::Int32(s), Value::Vector6(o), Value::Uint32(r)] => {
                Ok(RobotState {
                    timestamp_s: *t,
                    tcp_pose: *p,
                    q: *q,
                    robot_mode: *m,
                    safety_status: *s,
                    tcp_offset: *o,
                    runtime_state: *r,
                })
            }
            other => Err(protocol(format!(
                "data package does not match the output recipe: {other:?}"
            ))),
        }
    }

    /// The values in [`OUTPUTS`] order.
    pub fn to_values(&self) -> Vec<Value> {
        vec![
            Value::Double(self.timestamp_s),
            Value::Vector6(self.tcp_pose),
            Value::Vector6(self.q),
            Value::Int32(self.robot_mode),
            Value::Int32(self.safety_status),
            Value::Vector6(self.tcp_offset),
            Value::Uint32(self.runtime_state),
        ]
    }

    /// The types of [`OUTPUTS`].
    pub fn types() -> Vec<String> {
        ["DOUBLE", "VECTOR6D", "VECTOR6D", "INT32", "INT32", "VECTOR6D", "UINT32"]
            .map(String::from)
            .to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_request_bytes_are_as_documented() {
        assert_eq!(Packet::RequestProtocolVersion(2).encode(), vec![0, 5, b'V', 0, 2]);
        let mut c = Codec::default();
        c.push(&[0, 4, b'V']);
        assert_eq!(c.next_packet(Side::Controller).unwrap(), None, "partial packet");
        c.push(&[1]);
        assert_eq!(
            c.next_packet(Side::Controller).unwrap(),
            Some(Packet::ProtocolVersionReply(true))
        );
    }

    #[test]
    fn every_packet_round_trips_through_the_codec() {
        let pkts = [
            (Packet::RequestProtocolVersion(2), Side::Client),
            (Packet::ControllerVersion([5, 11, 2, 1234]), Side::Controller),
            (
                Packet::SetupOutputs {
                    frequency_hz: 125.0,
                    names: OUTPUTS.map(String::from).to_vec(),
                },
                Side::Client,
            ),
            (
                Packet::OutputsReply {
                    recipe: 1,
                    types: RobotState::types(),
                },
                Side::Controller,
            ),
            (Packet::Start, Side::Client),
            (Packet::StartReply(true), Side::Controller),
            (Packet::Pause, Side::Client),
            (
                Packet::Text {
                    message: "hello".into(),
                    source: "rats".into(),
                    level: 3,
                },
                Side::Controller,
            ),
        ];
        let mut c = Codec::default();
        for (p, _) in &pkts {
            c.push(&p.encode());
        }
        for (p, side) in &pkts {
            assert_eq!(c.next_packet(*side).unwrap().as_ref(), Some(p));
        }
    }

    #[test]
    fn data_package_unpacks_into_a_robot_state() {
        let s = RobotState {
            timestamp_s: 12.5,
            tcp_pose: [0.1, -0.2, 0.3, 3.0, 0.0, 0.01],
            q: [0.0, -1.5, 1.5, -1.5, -1.57, 0.0],
            robot_mode: 7,
            safety_status: 1,
            tcp_offset: [0.0, 0.0, 0.15, 0.0, 0.0, 0.0],
            runtime_state: 1,
        };
        let r = Recipe {
            id: 1,
            types: RobotState::types(),
        };
        let payload = Recipe::pack(&s.to_values());
        assert_eq!(payload.len(), 8 + 48 + 48 + 4 + 4 + 48 + 4);
        assert_eq!(RobotState::from_values(&r.unpack(&payload).unwrap()).unwrap(), s);
        let e = r.unpack(&payload[..20]).unwrap_err().to_string();
        assert!(e.contains("too short"), "{e}");
    }

    #[test]
    fn garbage_is_a_protocol_error_not_a_panic() {
        let mut c = Codec::default();
        c.push(&[0, 1, b'U']);
        assert!(c.next_packet(Side::Controller).is_err());
        let mut c = Codec::default();
        c.push(&[0, 3, b'Z']);
        assert!(c
            .next_packet(Side::Controller)
            .unwrap_err()
            .to_string()
            .contains("0x5a"));
        assert!(Packet::decode(b'M', &[10, b'a'], Side::Controller).is_err());
    }
}
