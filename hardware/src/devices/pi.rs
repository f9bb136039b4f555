//! The laser Pi's client: the daemon's held connection with pipelined replies and
//! authenticated requests, or one connection per request for a plain Pi.

use super::{resolve, Laser};
use crate::error::{HwError, Result};
use crate::laser_proto::{Reply, Request, MAX_REPLY};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

/// The laser Pi client.
///
/// Two modes, told apart by the Pi's `status` reply ([`Reply::daemon_info`]):
/// - **daemon** (this project's `rats-laserd`): one connection held for the session; the
///   executor sends keepalives on it through every exposure, so the daemon's deadman ends
///   the emission if this process dies, hangs or loses the network. With a key
///   ([`PiLaser::with_key`]) `start`, `set_pwm` and `ack` carry the daemon's proof over
///   the connection's nonce ([`crate::laser_auth`]).
/// - **degraded** (a Pi that knows only the four SPEC actions): one connection per
///   request, as the reference client does; only this process's watchdog guards the
///   exposure.
///
/// Requests on the held connection are pipelined: a keepalive is written without waiting
/// for its reply ([`Laser::keepalive_send`], read later by [`Laser::keepalive_poll`]), and
/// a request sent behind it goes out at once, its reply read after the keepalive's. Every
/// reply is awaited within `timeout` as a whole (a Pi that trickles bytes times out as one
/// that is silent does). After any error on the held connection it is dropped (a late
/// reply must never answer the next request); dropping it while the laser is on is itself
/// a stop for the daemon.
pub struct PiLaser {
    addr: SocketAddr,
    timeout: Duration,
    conn: Option<Held>,
    daemon: Option<crate::laser_proto::DaemonInfo>,
    key: Option<crate::laser_auth::Key>,
}

const PI: &str = "laser (Pi)";

/// A connection to the Pi with the replies it still owes, in order.
struct Held {
    s: TcpStream,
    a: String,
    buf: Vec<u8>,
    nonce: Option<String>,
    owed: std::collections::VecDeque<(Request, Instant)>,
}

impl Held {
    fn connect(addr: SocketAddr, timeout: Duration) -> Result<Held> {
        let a = addr.to_string();
        let s = TcpStream::connect_timeout(&addr, timeout).map_err(|e| HwError::io(PI, &a, e))?;
        s.set_write_timeout(Some(timeout)).map_err(|e| HwError::io(PI, &a, e))?;
        s.set_nodelay(true).ok();
        Ok(Held {
            s,
            a,
            buf: Vec::new(),
            nonce: None,
            owed: Default::default(),
        })
    }

    fn send(&mut self, r: &Request, bytes: &[u8]) -> Result<()> {
        self.s.write_all(bytes).map_err(|e| HwError::io(PI, &self.a, e))?;
        self.owed.push_back((r.clone(), Instant::now()));
        Ok(())
    }

    /// One whole JSON value from the front of the buffer, if one is there; an error
    /// when the bytes can never become one.
    fn take_value(&mut self, r: &Request, t0: Instant) -> Result<Option<Vec<u8>>> {
        let start = self
            .buf
            .iter()
            .position(|b| !b.is_ascii_whitespace())
            .unwrap_or(self.buf.len());
        self.buf.drain(..start);
        if self.buf.is_empty() {
            return Ok(None);
        }
        let mut it = serde_json::Deserializer::from_slice(&self.buf).into_iter::<serde_json::Value>();
        match it.next() {
            Some(Ok(_)) => {
                let n = it.byte_offset();
                Ok(Some(self.buf.drain(..n).collect()))
            }
            Some(Err(e)) if e.is_eof() && self.buf.len() < MAX_REPLY => Ok(None),
            Some(Err(e)) if e.is_eof() => Err(incomplete_or_timeout(r, &self.buf, t0)),
            // Not JSON at all: the reply decoder names it.
            _ => Ok(Some(std::mem::take(&mut self.buf))),
        }
    }

    /// The next owed reply, waiting until `timeout` after its request was sent; with
    /// `wait` false, `None` at once when it has not fully arrived.
    fn reply(&mut self, timeout: Duration, wait: bool) -> Result<Option<(Request, Reply)>> {
        let (r, sent) = self.owed.front().cloned().ok_or_else(|| HwError::Protocol {
            device: PI,
            message: "no reply is owed".into(),
        })?;
        let mut chunk = [0u8; MAX_REPLY];
        loop {
            if let Some(bytes) = self.take_value(&r, sent)? {
                self.owed.pop_front();
                let rep = Reply::decode(&bytes, &r)?;
                if let Some(n) = &rep.nonce {
                    self.nonce = Some(n.clone());
                }
                return Ok(Some((r, rep)));
            }
            let left = timeout.saturating_sub(sent.elapsed());
            if left.is_zero() {
                return Err(incomplete_or_timeout(&r, &self.buf, sent));
            }
            let io = |e| HwError::io(PI, &self.a, e);
            if wait {
                self.s.set_read_timeout(Some(left)).map_err(io)?;
            } else {
                self.s.set_nonblocking(true).map_err(io)?;
            }
            let got = self.s.read(&mut chunk);
            if !wait {
                self.s.set_nonblocking(false).map_err(|e| HwError::io(PI, &self.a, e))?;
            }
            match got {
                Ok(0) if self.buf.is_empty() => {
                    return Err(HwError::Protocol {
                        device: PI,
                        message: format!("connection closed with no reply to `{}`", r.action()),
                    })
                }
                Ok(0) => return Err(incomplete_or_timeout(&r, &self.buf, sent)),
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                    if !wait {
                        return Ok(None);
                    }
                    return Err(incomplete_or_timeout(&r, &self.buf, sent));
                }
                Err(e) => return Err(HwError::io(PI, &self.a, e)),
            }
        }
    }
}

impl PiLaser {
    /// A client for the Pi at `host:port` with a per-request timeout.
    pub fn new(host: &str, port: u16, timeout: Duration) -> Result<Self> {
        Ok(PiLaser {
            addr: resolve(PI, host, port)?,
            timeout,
            conn: None,
            daemon: None,
            key: None,
        })
    }

    /// Proves `start`, `set_pwm` and `ack` with `key` (rig.toml `laser.key`).
    pub fn with_key(mut self, key: Option<crate::laser_auth::Key>) -> Self {
        self.key = key;
        self
    }

    /// A function that stops the laser on fresh connections and confirms with `status`
    /// that it is off (error paths and the watchdog; independent of this client's
    /// connection).
    pub fn stopper(&self) -> impl Fn() -> Result<()> + Send + Sync + 'static {
        let (addr, timeout) = (self.addr, self.timeout);
        move || {
            one_shot(addr, timeout, &Request::Stop)?;
            let st = one_shot(addr, timeout, &Request::Status)?;
            if st.emitting() {
                return Err(HwError::Device {
                    device: PI,
                    message: format!("still emitting after `stop`: {st:?}"),
                });
            }
            Ok(())
        }
    }

    /// Sends `r` on the held connection (pipelined behind any owed keepalive) and reads
    /// the replies up to its own.
    fn on_held(&mut self, r: &Request) -> Result<Reply> {
        if self.conn.is_none() {
            self.conn = Some(Held::connect(self.addr, self.timeout)?);
        }
        let authed = self.key.is_some() && r.needs_auth();
        if authed && self.conn.as_ref().is_some_and(|c| c.nonce.is_none()) {
            self.on_held(&Request::Status)?;
        }
        let bytes = match (&self.key, authed) {
            (Some(key), true) => {
                let c = self.conn.as_ref().expect("connected above");
                let nonce = c.nonce.as_deref().ok_or_else(|| HwError::Protocol {
                    device: PI,
                    message: "the laser daemon's status reply carried no nonce: cannot authenticate".into(),
                })?;
                r.encode_authenticated(key, nonce)?
            }
            _ => r.encode()?,
        };
        let c = self.conn.as_mut().expect("connected above");
        c.send(r, &bytes)?;
        loop {
            let (req, rep) = c.reply(self.timeout, true)?.expect("a waited reply");
            if c.owed.is_empty() {
                return Ok(rep);
            }
            let _ = req; // an owed keepalive's reply: its news is in the reply to `r`
        }
    }
}

fn one_shot(addr: SocketAddr, timeout: Duration, r: &Request) -> Result<Reply> {
    let bytes = r.encode()?;
    let mut c = Held::connect(addr, timeout)?;
    c.send(r, &bytes)?;
    Ok(c.reply(timeout, true)?.expect("a waited reply").1)
}

impl Laser for PiLaser {
    fn request(&mut self, r: &Request) -> Result<Reply> {
        let reply = if self.daemon.is_none() {
            one_shot(self.addr, self.timeout, r)
        } else {
            // Start, stop and status may go again on a fresh connection when the held
            // one was closed while idle; set_pwm and keepalive never (a keepalive on
            // another connection would not be the owner's).
            let retry = matches!(r, Request::Start { .. } | Request::Stop | Request::Status);
            let mut out = None;
            for attempt in 0..2 {
                match self.on_held(r) {
                    Ok(rep) => {
                        out = Some(Ok(rep));
                        break;
                    }
                    Err(e) => {
                        self.conn = None;
                        let transport = matches!(e, HwError::Transport { .. })
                            || matches!(&e, HwError::Protocol { message, .. } if message.contains("connection closed"));
                        out = Some(Err(e));
                        if !(retry && transport && attempt == 0) {
                            break;
                        }
                    }
                }
            }
            out.expect("one attempt at least")
        };
        if let (Ok(rep), Request::Status) = (&reply, r) {
            let info = rep.daemon_info();
            if info.is_none() {
                self.conn = None;
            }
            self.daemon = info;
        }
        reply
    }

    fn keepalive_send(&mut self) -> Result<()> {
        let bytes = Request::Keepalive.encode()?;
        let c = self.conn.as_mut().ok_or_else(|| HwError::Device {
            device: PI,
            message: "keepalive with no connection held to the laser daemon".into(),
        })?;
        let r = c.send(&Request::Keepalive, &bytes);
        if r.is_err() {
            self.conn = None;
        }
        r
    }

    fn keepalive_poll(&mut self) -> Result<Option<Reply>> {
        let Some(c) = self.conn.as_mut() else { return Ok(None) };
        if c.owed.is_empty() {
            return Ok(None);
        }
        match c.reply(self.timeout, false) {
            Ok(got) => Ok(got.map(|(_, rep)| rep)),
            Err(e) => {
                self.conn = None;
                Err(e)
            }
        }
    }

    fn keepalive_owed(&self) -> bool {
        self.conn.as_ref().is_some_and(|c| !c.owed.is_empty())
    }

    fn daemon(&self) -> Option<crate::laser_proto::DaemonInfo> {
        self.daemon.clone()
    }

    fn has_key(&self) -> bool {
        self.key.is_some()
    }
}

/// The error for a reply not complete when the timeout ran out: a protocol error when
/// some bytes came (a malformed or trickling reply), a timeout when none did.
fn incomplete_or_timeout(r: &Request, buf: &[u8], t0: Instant) -> HwError {
    if buf.is_empty() {
        HwError::Timeout {
            device: PI,
            what: format!("the reply to `{}` (got \"\")", r.action()),
            after_s: t0.elapsed().as_secs_f64(),
        }
    } else {
        HwError::Protocol {
            device: PI,
            message: format!(
                "reply to `{}` is not a valid reply object (incomplete after {:.3} s): {:?}",
                r.action(),
                t0.elapsed().as_secs_f64(),
                String::from_utf8_lossy(buf)
            ),
        }
    }
}
