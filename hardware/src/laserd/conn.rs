//! The daemon's connections: who is let in, and the request loop of each.

use super::{Delivery, Inner};
use crate::laser_proto::{Reply, Request, MAX_REPLY};
use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{IpAddr, Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long a connection beyond the limits may wait before its one request.
pub const RESTRICTED_IDLE: Duration = Duration::from_millis(50);

/// Connections open now.
#[derive(Default)]
pub(super) struct Slots {
    general: usize,
    restricted: usize,
    per_peer: HashMap<IpAddr, usize>,
}

/// What a connection may do.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Kind {
    /// Every action.
    General,
    /// Beyond the limits: one `stop` or `status`, then closed.
    Restricted,
}

impl Inner {
    fn slots(&self) -> std::sync::MutexGuard<'_, Slots> {
        self.open.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A slot for a connection from `ip`, or `None` when even the reserved ones are taken.
    fn take_slot(&self, ip: IpAddr) -> Option<Kind> {
        let mut s = self.slots();
        let from_peer = s.per_peer.get(&ip).copied().unwrap_or(0);
        if s.general < self.cfg.max_sessions && from_peer < self.cfg.max_per_peer {
            s.general += 1;
            *s.per_peer.entry(ip).or_default() += 1;
            Some(Kind::General)
        } else if s.restricted < self.cfg.reserved_sessions {
            s.restricted += 1;
            Some(Kind::Restricted)
        } else {
            None
        }
    }

    fn give_slot(&self, ip: IpAddr, kind: Kind) {
        let mut s = self.slots();
        match kind {
            Kind::General => {
                s.general -= 1;
                if let Some(n) = s.per_peer.get_mut(&ip) {
                    *n -= 1;
                    if *n == 0 {
                        s.per_peer.remove(&ip);
                    }
                }
            }
            Kind::Restricted => s.restricted -= 1,
        }
    }
}

/// Accepts connections until the daemon quits.
pub(super) fn accept_loop(inner: &Arc<Inner>, listener: TcpListener) {
    // Blocking: a stop's connection is taken at once; shutdown wakes it with a
    // connection of its own.
    let _ = listener.set_nonblocking(false);
    while !inner.quit.load(Ordering::SeqCst) {
        let (s, peer) = match listener.accept() {
            Ok(x) => x,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(2));
                continue;
            }
        };
        if inner.quit.load(Ordering::SeqCst) {
            return;
        }
        if !inner.cfg.allow.is_empty() && !inner.cfg.allow.contains(&peer.ip()) {
            inner.event("refused", format!("connection from {peer}: not an allowed peer"));
            let _ = s.shutdown(Shutdown::Both);
            continue;
        }
        let Some(kind) = inner.take_slot(peer.ip()) else {
            inner.event(
                "refused",
                format!(
                    "connection from {peer}: all {} connections and {} reserved stop/status slots in use",
                    inner.cfg.max_sessions, inner.cfg.reserved_sessions
                ),
            );
            let _ = s.shutdown(Shutdown::Both);
            continue;
        };
        let id = inner.next_id.fetch_add(1, Ordering::SeqCst);
        inner.opened(id);
        let inner = inner.clone();
        std::thread::spawn(move || {
            let why = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| session(&inner, id, s, peer, kind)))
                .unwrap_or_else(|_| "session thread panicked".into());
            inner.closed(id, &why);
            inner.give_slot(peer.ip(), kind);
        });
    }
}

/// Serves one connection until it closes; returns why it ended.
fn session(inner: &Inner, id: u64, mut s: TcpStream, peer: SocketAddr, kind: Kind) -> String {
    let _ = s.set_nonblocking(false);
    let _ = s.set_nodelay(true);
    let _ = s.set_read_timeout(Some(Duration::from_millis(5)));
    let _ = s.set_write_timeout(Some(Duration::from_secs(1)));
    let restricted = kind == Kind::Restricted;
    // A restricted connection gets one request, sent at once: an idle one cannot hold
    // a reserved slot.
    let idle_limit = if restricted {
        RESTRICTED_IDLE
    } else {
        inner.cfg.idle_timeout
    };
    let mut buf: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 1024];
    let mut first_byte: Option<Instant> = None;
    // The last whole request: bytes that are not one (whitespace) keep nothing alive.
    let mut last = Instant::now();
    loop {
        if inner.quit.load(Ordering::SeqCst) {
            return "daemon shutting down".into();
        }
        // Every whole request in the buffer, in order.
        loop {
            let start = buf.iter().position(|b| !b.is_ascii_whitespace()).unwrap_or(buf.len());
            buf.drain(..start);
            if buf.is_empty() {
                first_byte = None;
                break;
            }
            let mut it = serde_json::Deserializer::from_slice(&buf).into_iter::<serde_json::Value>();
            let raw = match it.next() {
                Some(Ok(v)) => v,
                Some(Err(e)) if e.is_eof() && buf.len() <= MAX_REPLY * 4 => break,
                Some(Err(e)) => {
                    let _ = s.write_all(&Reply::error(format!("bad request from {peer}: {e}")).encode());
                    return format!("bad request: {e}");
                }
                None => break,
            };
            let used = it.byte_offset();
            buf.drain(..used);
            first_byte = (!buf.is_empty()).then(Instant::now);
            let mut bare = raw.clone();
            if let Some(m) = bare.as_object_mut() {
                m.remove("auth");
            }
            let req: Request = match serde_json::from_value(bare) {
                Ok(r) => r,
                Err(e) => {
                    let _ = s.write_all(&Reply::error(format!("bad request from {peer}: {e}")).encode());
                    return format!("bad request: {e}");
                }
            };
            last = Instant::now();
            let delivery = inner.hook.as_ref().map(|h| h(&req)).unwrap_or(Delivery::Send);
            let reply = inner.apply(id, &req, &raw, restricted).encode();
            let bytes = match delivery {
                Delivery::Send => reply,
                Delivery::Silent => continue,
                Delivery::Garbage => b"\x00\x17ok?{".to_vec(),
                Delivery::Trickle => {
                    for b in reply {
                        if inner.quit.load(Ordering::SeqCst) || s.write_all(&[b]).is_err() {
                            return "closed while trickling".into();
                        }
                        std::thread::sleep(Duration::from_millis(50));
                    }
                    continue;
                }
            };
            if let Err(e) = s.write_all(&bytes) {
                return format!("write failed: {e}");
            }
            if restricted {
                return "restricted connection: one request served".into();
            }
        }
        match s.read(&mut chunk) {
            Ok(0) => return "closed by the client".into(),
            Ok(n) => {
                first_byte.get_or_insert_with(Instant::now);
                buf.extend_from_slice(&chunk[..n]);
            }
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                if first_byte.is_some_and(|t| t.elapsed() > inner.cfg.request_deadline) {
                    let _ = s.write_all(&Reply::error("request incomplete at the deadline").encode());
                    return "request incomplete at the deadline".into();
                }
                let owns = inner.lock().emission.as_ref().is_some_and(|e| e.owner == id);
                if !owns && last.elapsed() > idle_limit {
                    return "idle".into();
                }
            }
            Err(e) => return format!("read failed: {e}"),
        }
    }
}
