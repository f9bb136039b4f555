//! Test-only helpers the workspace's crates share: the proptest configuration and the
//! mutation strategy the parser and codec property tests of `rats-engine` and
//! `rats-hardware` feed their decoders with (valid encodings with bytes flipped, cut,
//! extended, spliced or smeared).

use proptest::prelude::*;
use proptest::sample::Index;

/// `cases`, or `PROPTEST_CASES` when it is set.
pub fn config(cases: u32) -> ProptestConfig {
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(cases);
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// One edit of a byte string.
#[derive(Clone, Debug)]
pub enum Edit {
    /// XOR the byte at the index with a non-zero mask.
    Flip(Index, u8),
    /// Keep only the first bytes (the index picks how many).
    Truncate(Index),
    /// Append bytes.
    Extend(Vec<u8>),
    /// Insert bytes at the index.
    Insert(Index, Vec<u8>),
    /// Overwrite with one byte value from the index on (a run of 0xFF, 0x00, …).
    Smear(Index, u8, u8),
}

pub fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        4 => (any::<Index>(), 1..=255u8).prop_map(|(i, m)| Edit::Flip(i, m)),
        2 => any::<Index>().prop_map(Edit::Truncate),
        1 => prop::collection::vec(any::<u8>(), 1..64).prop_map(Edit::Extend),
        1 => (any::<Index>(), prop::collection::vec(any::<u8>(), 1..16)).prop_map(|(i, b)| Edit::Insert(i, b)),
        1 => (any::<Index>(), any::<u8>(), 1..32u8).prop_map(|(i, v, n)| Edit::Smear(i, v, n)),
    ]
}

pub fn apply(mut b: Vec<u8>, edits: &[Edit]) -> Vec<u8> {
    for e in edits {
        match e {
            Edit::Flip(i, m) if !b.is_empty() => {
                let k = i.index(b.len());
                b[k] ^= m;
            }
            Edit::Truncate(i) => b.truncate(i.index(b.len() + 1)),
            Edit::Extend(x) => b.extend_from_slice(x),
            Edit::Insert(i, x) => {
                let k = i.index(b.len() + 1);
                b.splice(k..k, x.iter().copied());
            }
            Edit::Smear(i, v, n) if !b.is_empty() => {
                let k = i.index(b.len());
                let end = (k + *n as usize).min(b.len());
                b[k..end].fill(*v);
            }
            _ => {}
        }
    }
    b
}

/// `valid` with 1 to 6 edits.
pub fn mutated(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(edit(), 1..6).prop_map(move |e| apply(valid.clone(), &e))
}
