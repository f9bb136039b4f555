//! Request authentication between the rig's PC and the laser daemon.
//!
//! The daemon and the PC share a 32-byte key (64 hex digits: `laser.key` in rig.toml,
//! the key file of `rats-laserd --key-file`). Every reply on a connection carries that
//! connection's current nonce (`"nonce"`, 32 hex digits, fresh from the OS-seeded CSPRNG);
//! a request that can switch the laser on (`start`, `set_pwm`) or clear a cut-off
//! (`ack`) carries `"auth"`: the hex HMAC-SHA256, under the key, of
//!
//! ```text
//! rats-laserd/2 \n <nonce> \n <the request without "auth": compact JSON, keys sorted>
//! ```
//!
//! (Python: `json.dumps(req, sort_keys=True, separators=(",", ":"))`). The nonce changes
//! after every such request, accepted or not, so a request seen on the wire cannot be
//! replayed, on its own connection or another. `stop`, `status` and `keepalive` need no
//! proof: they cannot switch the laser on. The key is never logged; only its fingerprint
//! (the first 8 hex digits of its SHA-256) is.

use hmac::{Hmac, Mac};
use sha2::{Digest, Sha256};

/// The MAC's domain-separation line: the daemon's protocol name
/// ([`crate::laser_proto::DAEMON_PROTOCOL`], checked equal by a test).
pub const DOMAIN: &str = "rats-laserd/2";

/// The shared key.
#[derive(Clone, PartialEq, Eq)]
pub struct Key([u8; 32]);

impl std::fmt::Debug for Key {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Key(fingerprint {})", self.fingerprint())
    }
}

impl Key {
    /// Parses 64 hex digits (surrounding whitespace ignored, as in a key file).
    pub fn from_hex(text: &str) -> Result<Key, String> {
        let t = text.trim();
        let bytes = from_hex(t).filter(|b| b.len() == 32).ok_or_else(|| {
            format!(
                "the laser key must be 64 hex digits (32 bytes); got {} characters{}",
                t.len(),
                if t.chars().all(|c| c.is_ascii_hexdigit()) {
                    ""
                } else {
                    " with non-hex characters"
                }
            )
        })?;
        Ok(Key(bytes.try_into().expect("32 bytes")))
    }

    /// A fresh random key (the simulated rig's; `rats-laserd --new-key`).
    pub fn generate() -> Key {
        Key(rand::random())
    }

    /// The key as 64 hex digits (for rig.toml and the Pi's key file only).
    pub fn to_hex(&self) -> String {
        hex(&self.0)
    }

    /// The first 8 hex digits of the key's SHA-256: what logs and events show.
    pub fn fingerprint(&self) -> String {
        hex(&Sha256::digest(self.0)[..4])
    }

    /// The proof for `request` (without `"auth"`) under `nonce`.
    pub fn mac(&self, nonce: &str, request: &serde_json::Value) -> String {
        let mut m = Hmac::<Sha256>::new_from_slice(&self.0).expect("HMAC takes any key length");
        m.update(message(nonce, request).as_bytes());
        hex(&m.finalize().into_bytes())
    }

    /// Whether `auth` proves `request` under `nonce` (constant-time comparison).
    pub fn verify(&self, nonce: &str, request: &serde_json::Value, auth: &str) -> bool {
        let Some(tag) = from_hex(auth) else { return false };
        let mut m = Hmac::<Sha256>::new_from_slice(&self.0).expect("HMAC takes any key length");
        m.update(message(nonce, request).as_bytes());
        m.verify_slice(&tag).is_ok()
    }
}

/// A fresh nonce: 16 random bytes as hex.
pub fn nonce() -> String {
    hex(&rand::random::<[u8; 16]>())
}

fn message(nonce: &str, request: &serde_json::Value) -> String {
    format!("{DOMAIN}\n{nonce}\n{}", canonical(request))
}

/// Compact JSON with every object's keys sorted (whatever map order serde_json keeps).
pub fn canonical(v: &serde_json::Value) -> String {
    use serde_json::Value;
    match v {
        Value::Object(m) => {
            let mut keys: Vec<&String> = m.keys().collect();
            keys.sort();
            let parts: Vec<String> = keys
                .into_iter()
                .map(|k| format!("{}:{}", Value::String(k.clone()), canonical(&m[k])))
                .collect();
            format!("{{{}}}", parts.join(","))
        }
        Value::Array(a) => format!("[{}]", a.iter().map(canonical).collect::<Vec<_>>().join(",")),
        other => other.to_string(),
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn from_hex(t: &str) -> Option<Vec<u8>> {
    if !t.len().is_multiple_of(2) || !t.is_ascii() {
        return None;
    }
    (0..t.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&t[i..i + 2], 16).ok())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn the_mac_is_hmac_sha256_of_the_documented_message() {
        let k = Key::from_hex(&"0f".repeat(32)).unwrap();
        let req = json!({"frequency": 100, "action": "set_pwm", "duty_cycle": 40.0});
        // Keys sorted, compact, numbers as sent.
        assert_eq!(
            canonical(&req),
            r#"{"action":"set_pwm","duty_cycle":40.0,"frequency":100}"#
        );
        let tag = k.mac("00ff", &req);
        assert_eq!(tag.len(), 64);
        assert!(k.verify("00ff", &req, &tag));
        assert!(!k.verify("00fe", &req, &tag), "another nonce");
        assert!(
            !k.verify(
                "00ff",
                &json!({"action": "set_pwm", "duty_cycle": 41.0, "frequency": 100}),
                &tag
            ),
            "another request"
        );
        assert!(!Key::generate().verify("00ff", &req, &tag), "another key");
        assert!(!k.verify("00ff", &req, "zz"), "not hex");
    }

    #[test]
    fn the_domain_is_the_daemons_protocol_name() {
        assert_eq!(DOMAIN, crate::laser_proto::DAEMON_PROTOCOL);
    }

    #[test]
    fn keys_are_64_hex_digits_and_never_shown() {
        assert!(Key::from_hex(" \n").unwrap_err().contains("64 hex digits"));
        assert!(Key::from_hex(&"g".repeat(64)).unwrap_err().contains("non-hex"));
        let k = Key::from_hex(&format!("{}\n", "ab".repeat(32))).unwrap();
        assert_eq!(k.to_hex(), "ab".repeat(32));
        let shown = format!("{k:?}");
        assert!(!shown.contains("abab") && shown.contains(&k.fingerprint()), "{shown}");
        assert_ne!(nonce(), nonce());
    }
}
