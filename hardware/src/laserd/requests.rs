//! What each request does to the daemon's state.

use super::{secs, Emission, Inner, State, FREQ_MAX_HZ};
use crate::laser_proto::{Reply, Request};
use std::time::Instant;

impl Inner {
    /// Applies `r` from connection `id` (its nonce `nonce`) with the state locked.
    pub(super) fn apply_locked(
        &self,
        st: &mut State,
        id: u64,
        r: &Request,
        raw: &serde_json::Value,
        restricted: bool,
        nonce: &str,
    ) -> Reply {
        let refuse = |why: String| {
            self.event("refused", format!("{} from connection {id}: {why}", r.action()));
            Reply::error(why)
        };
        if restricted && !matches!(r, Request::Stop | Request::Status) {
            return refuse("connection limit reached: this connection may only send stop or status".into());
        }
        let is_cut_owner = st.cutoff.as_ref().is_some_and(|c| c.owner == Some(id));
        if r.needs_auth() && !(matches!(r, Request::Ack) && is_cut_owner) {
            if let Some(key) = &self.cfg.key {
                let proved = raw.get("auth").and_then(|a| a.as_str()).is_some_and(|tag| {
                    let mut bare = raw.clone();
                    if let Some(m) = bare.as_object_mut() {
                        m.remove("auth");
                    }
                    key.verify(nonce, &bare, tag)
                });
                if !proved {
                    return refuse(format!(
                        "not authenticated: `{}` must carry \"auth\", the HMAC-SHA256 of this connection's nonce and the request under the rig's laser key (rig.toml laser.key)",
                        r.action()
                    ));
                }
            }
        }
        match *r {
            Request::Start { duty_cycle } => {
                if duty_cycle != 0.0 {
                    return refuse(format!(
                        "start arms at duty 0 only (got {duty_cycle}); set_pwm sets the duty"
                    ));
                }
                if st.emission.is_some() {
                    return refuse("start while emitting: send stop first".into());
                }
                if let Some(p) = &st.off_pending {
                    return refuse(format!("the output has not switched off: {p}"));
                }
                if let Some(other) = st.armed_by.filter(|a| *a != id && !self.cfg.allow_one_shot_clients) {
                    return refuse(format!("the output is armed by connection {other}"));
                }
                if let Err(e) = st.out.off() {
                    return refuse(format!("output error: {e}"));
                }
                st.armed_by = Some(id);
                st.duty = 0.0;
                Reply::ok()
            }
            Request::SetPwm {
                duty_cycle,
                frequency,
                max_on_s,
            } => {
                let Some(armer) = st.armed_by else {
                    return refuse("set_pwm before start".into());
                };
                if armer != id && !self.cfg.allow_one_shot_clients {
                    return refuse(format!(
                        "the output was armed by connection {armer}: set_pwm must come on the connection that sent start"
                    ));
                }
                if !(duty_cycle.is_finite() && (0.0..=self.cfg.duty_max_pct).contains(&duty_cycle)) {
                    return refuse(format!(
                        "duty_cycle {duty_cycle} outside [0, {}] (the daemon's duty ceiling)",
                        self.cfg.duty_max_pct
                    ));
                }
                if !(frequency.is_finite() && frequency > 0.0 && frequency <= FREQ_MAX_HZ) {
                    return refuse(format!("frequency {frequency} outside (0, {FREQ_MAX_HZ}] Hz"));
                }
                let cap = self.cfg.max_on_s;
                let limit = match max_on_s {
                    None => cap,
                    Some(m) if m.is_finite() && m > 0.0 && m <= cap => m,
                    Some(m) => {
                        return refuse(format!(
                            "max_on_s {m} outside (0, {cap}] s (the daemon's longest emission)"
                        ))
                    }
                };
                if let Some(owner) = st.emission.as_ref().map(|e| e.owner).filter(|o| *o != id) {
                    return refuse(format!("the emission belongs to connection {owner}"));
                }
                if duty_cycle == 0.0 {
                    if let Err(e) = self.off(st, "stop", None) {
                        return Reply::error(e);
                    }
                    st.armed_by = Some(id);
                    st.freq = frequency;
                    return Reply::ok();
                }
                if st.emission.is_none() {
                    if let Some(off_for) = st.last_off.map(|t| t.elapsed().as_secs_f64()) {
                        if off_for < self.cfg.min_off_s {
                            return refuse(format!(
                                "off for {off_for:.4} s since the last emission; the minimum off time is {} s",
                                self.cfg.min_off_s
                            ));
                        }
                    }
                }
                if let Err(e) = st.out.set(duty_cycle, frequency) {
                    let _ = self.off(st, "off", Some(format!("output error on set_pwm: {e}")));
                    return Reply::error(format!("output error: {e}"));
                }
                let now = Instant::now();
                let (since, until) = match &st.emission {
                    // The clock runs from the emission's start: no extension by re-sending.
                    Some(e) => (e.since, e.until.min(e.since + secs(limit))),
                    None => (now, now + secs(limit)),
                };
                st.emission = Some(Emission {
                    owner: id,
                    since,
                    until,
                });
                st.duty = duty_cycle;
                st.freq = frequency;
                self.event(
                    "on",
                    format!("duty {duty_cycle} % at {frequency} Hz for at most {limit} s, owner connection {id}"),
                );
                Reply::ok()
            }
            Request::Stop => {
                let was = st.emission.as_ref().map(|e| e.since.elapsed().as_secs_f64());
                let off = self.off(st, "stop", None);
                if let Some(s) = was {
                    self.event("stop", format!("stop from connection {id} after {s:.4} s on"));
                }
                match off {
                    Ok(()) => Reply::ok(),
                    Err(e) => Reply::error(format!("{e}: the laser may still be on; the daemon retries every tick")),
                }
            }
            Request::Ack => {
                if let Some(c) = st.cutoff.take() {
                    self.event("ack", format!("connection {id} acknowledged: {}", c.reason));
                }
                self.status(st)
            }
            Request::Status | Request::Keepalive => self.status(st),
        }
    }
}
