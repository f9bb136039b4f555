//! The URScript lines the executor sends to the controller's script port (30002/30003),
//! and their parser for the simulated controller.
//!
//! Motion choice: one `movel(p[...], a, v)` per shot, target computed here and checked by
//! this crate's IK before it is sent. Shots are stop-and-fire: the arm must be still
//! within tolerance before the laser opens, so no continuous trajectory is needed, and a
//! controller-generated linear move keeps the beam tip on a straight line over the tissue
//! with the controller's own speed, acceleration and safety limits. A servoj loop fed
//! through RTDE input registers would need our own 500 Hz trajectory generator and a
//! real-time stream whose every hiccup is a fault — more to go wrong for no gain here.
//! `stopl(a)` stops a move.

use crate::error::{HwError, Result};

/// A script command.
#[derive(Clone, Debug, PartialEq)]
pub enum Script {
    /// `movel(p[x, y, z, rx, ry, rz], a=A, v=V)`: pose in metres and rotation vector.
    Movel {
        /// Target TCP pose.
        pose: [f64; 6],
        /// Tool acceleration (m/s²).
        a: f64,
        /// Tool speed (m/s).
        v: f64,
    },
    /// `movej([q1..q6], a=A, v=V)`: joints (rad), joint accel (rad/s²), speed (rad/s).
    Movej {
        /// Target joints.
        q: [f64; 6],
        /// Joint acceleration.
        a: f64,
        /// Joint speed.
        v: f64,
    },
    /// `stopl(A)`: decelerate to a stop.
    Stopl(f64),
}

fn fmt6(v: &[f64; 6]) -> String {
    v.iter().map(|x| format!("{x:.9}")).collect::<Vec<_>>().join(", ")
}

impl Script {
    /// The script line, newline included. Non-finite numbers are refused.
    pub fn encode(&self) -> Result<String> {
        let nums: Vec<f64> = match self {
            Script::Movel { pose, a, v } => pose.iter().chain([a, v]).copied().collect(),
            Script::Movej { q, a, v } => q.iter().chain([a, v]).copied().collect(),
            Script::Stopl(a) => vec![*a],
        };
        if nums.iter().any(|x| !x.is_finite()) {
            return Err(HwError::Refused(format!("non-finite number in {self:?}")));
        }
        Ok(match self {
            Script::Movel { pose, a, v } => format!("movel(p[{}], a={a}, v={v})\n", fmt6(pose)),
            Script::Movej { q, a, v } => format!("movej([{}], a={a}, v={v})\n", fmt6(q)),
            Script::Stopl(a) => format!("stopl({a})\n"),
        })
    }

    /// Parses one line (the simulated controller's side).
    pub fn decode(line: &str) -> Result<Self> {
        let bad = |why: &str| HwError::Protocol {
            device: "robot (URScript)",
            message: format!("{why}: {line:?}"),
        };
        let l = line.trim();
        let (name, rest) = l.split_once('(').ok_or_else(|| bad("not a call"))?;
        let args = rest.strip_suffix(')').ok_or_else(|| bad("missing ')'"))?;
        let nums = |s: &str| -> Result<Vec<f64>> {
            s.split(',')
                .map(|t| t.trim().parse::<f64>().map_err(|_| bad("bad number")))
                .collect()
        };
        let kw = |s: &str, k: &str| -> Result<f64> {
            s.split(',')
                .find_map(|t| t.trim().strip_prefix(k).map(str::to_string))
                .ok_or_else(|| bad("missing keyword"))?
                .trim()
                .parse()
                .map_err(|_| bad("bad keyword value"))
        };
        let vec6 = |s: &str, open: &str| -> Result<([f64; 6], String)> {
            let s = s.trim().strip_prefix(open).ok_or_else(|| bad("expected a vector"))?;
            let (v, tail) = s.split_once(']').ok_or_else(|| bad("unclosed vector"))?;
            let v = nums(v)?;
            let v: [f64; 6] = v.try_into().map_err(|_| bad("expected 6 numbers"))?;
            Ok((v, tail.to_string()))
        };
        match name.trim() {
            "movel" => {
                let (pose, tail) = vec6(args, "p[")?;
                Ok(Script::Movel {
                    pose,
                    a: kw(&tail, "a=")?,
                    v: kw(&tail, "v=")?,
                })
            }
            "movej" => {
                let (q, tail) = vec6(args, "[")?;
                Ok(Script::Movej {
                    q,
                    a: kw(&tail, "a=")?,
                    v: kw(&tail, "v=")?,
                })
            }
            "stopl" | "stopj" => Ok(Script::Stopl(
                nums(args)?.first().copied().ok_or_else(|| bad("no argument"))?,
            )),
            _ => Err(bad("unsupported command")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn script_lines_round_trip() {
        let cases = [
            Script::Movel {
                pose: [0.1, -0.4, 0.3, 3.0, 0.0, -0.001],
                a: 0.2,
                v: 0.05,
            },
            Script::Movej {
                q: [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
                a: 1.0,
                v: 0.5,
            },
            Script::Stopl(1.5),
        ];
        for c in cases {
            let line = c.encode().unwrap();
            assert!(line.ends_with(")\n"));
            let back = Script::decode(&line).unwrap();
            assert_eq!(back.encode().unwrap(), line);
        }
        assert!(Script::Movel {
            pose: [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0],
            a: 1.0,
            v: 1.0
        }
        .encode()
        .is_err());
        assert!(Script::decode("popup(\"hi\")").is_err());
    }
}
