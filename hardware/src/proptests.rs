//! Property tests of the pure codecs and parsers: RTDE packets and recipes, laser requests
//! and replies, Lumedica lines, URScript lines, plan files and MCAP session logs.
//! Arbitrary bytes and mutated valid encodings (bytes flipped, cut, extended, spliced) must
//! give `Ok` or a typed error — never a panic — and what is accepted must hold what the
//! codec promises.
//!
//! Case counts are set here (CI runs them as they are); `PROPTEST_CASES` overrides them all.
//! The mutation strategy ([`mutated`]) is `rats-testkit`'s, shared with `rats-engine`.

use crate::error::HwError;
use crate::laser_proto::{Reply, Request};
use crate::lumedica_proto::{self, Command, Event, LineBuffer};
use crate::mcap_read;
use crate::plan::Plan;
use crate::rig_config::RigConfig;
use crate::rtde::{self, Codec, Packet, Recipe, Side};
use crate::urscript::Script;
use proptest::prelude::*;
use proptest::sample::Index;
use rats_engine::model::shot::Shot;
use rats_testkit::{config, mutated};
use std::sync::OnceLock;

/// Strings of `alphabet`'s characters, `len` long (proptest's regex strategies are not
/// built: its `regex-syntax` feature is off to keep the build short).
fn text(alphabet: &'static str, len: std::ops::Range<usize>) -> impl Strategy<Value = String> {
    prop::collection::vec(prop::sample::select(alphabet.chars().collect::<Vec<_>>()), len)
        .prop_map(|c| c.into_iter().collect())
}

/// Bytes cut into chunks at arbitrary points (how a socket delivers them).
fn chunks(b: &[u8], cuts: &[Index]) -> Vec<Vec<u8>> {
    let mut at: Vec<usize> = cuts.iter().map(|c| c.index(b.len() + 1)).collect();
    at.push(0);
    at.push(b.len());
    at.sort_unstable();
    at.windows(2).map(|w| b[w[0]..w[1]].to_vec()).collect()
}

// ---------------------------------------------------------------- RTDE

fn name() -> impl Strategy<Value = String> {
    prop::sample::select(vec!["timestamp", "actual_q", "robot_mode", "x", "safety_status", "ñ"]).prop_map(String::from)
}

fn packet() -> impl Strategy<Value = (Packet, Side)> {
    use Side::*;
    prop_oneof![
        any::<u16>().prop_map(|v| (Packet::RequestProtocolVersion(v), Client)),
        any::<bool>().prop_map(|v| (Packet::ProtocolVersionReply(v), Controller)),
        Just((Packet::GetControllerVersion, Client)),
        any::<[u32; 4]>().prop_map(|v| (Packet::ControllerVersion(v), Controller)),
        (
            any::<f64>().prop_filter("not NaN", |f| !f.is_nan()),
            prop::collection::vec(name(), 0..8)
        )
            .prop_map(|(frequency_hz, names)| (Packet::SetupOutputs { frequency_hz, names }, Client)),
        (any::<u8>(), prop::collection::vec(name(), 0..8))
            .prop_map(|(recipe, types)| (Packet::OutputsReply { recipe, types }, Controller)),
        prop::collection::vec(name(), 0..8).prop_map(|n| (Packet::SetupInputs(n), Client)),
        Just((Packet::Start, Client)),
        any::<bool>().prop_map(|v| (Packet::StartReply(v), Controller)),
        Just((Packet::Pause, Client)),
        (any::<u8>(), prop::collection::vec(any::<u8>(), 0..200))
            .prop_map(|(recipe, payload)| (Packet::Data { recipe, payload }, Controller)),
        (text("abcxyz é", 0..40), text("abc", 0..10), any::<u8>())
            .prop_map(|(message, source, level)| (Packet::Text { message, source, level }, Controller)),
    ]
}

/// Feeds `chunks` to a codec and takes packets until it wants more or fails; returns the
/// packets and whether it failed. Never loops: each packet consumes its bytes.
fn drain(chunks: &[Vec<u8>], side: Side) -> (Vec<Packet>, bool) {
    let mut c = Codec::default();
    let mut out = Vec::new();
    for ch in chunks {
        c.push(ch);
        loop {
            match c.next_packet(side) {
                Ok(Some(p)) => out.push(p),
                Ok(None) => break,
                Err(HwError::Protocol { .. }) => return (out, true),
                Err(e) => panic!("RTDE codec gave a non-protocol error: {e}"),
            }
        }
    }
    (out, false)
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn rtde_packets_round_trip_through_any_chunking(
        pkts in prop::collection::vec(packet(), 1..6),
        cuts in prop::collection::vec(any::<Index>(), 0..8),
    ) {
        // The codec frames one side's stream; split it per side.
        for side in [Side::Client, Side::Controller] {
            let mine: Vec<&Packet> = pkts.iter().filter(|(_, s)| *s == side).map(|(p, _)| p).collect();
            let bytes: Vec<u8> = mine.iter().flat_map(|p| p.encode()).collect();
            let (got, failed) = drain(&chunks(&bytes, &cuts), side);
            prop_assert!(!failed);
            // Names round-trip as the wire's comma list (empty names vanish).
            prop_assert_eq!(got.len(), mine.len());
            for (g, p) in got.iter().zip(&mine) {
                prop_assert_eq!(g.type_byte(), p.type_byte());
                if !matches!(p, Packet::SetupOutputs { .. } | Packet::OutputsReply { .. } | Packet::SetupInputs(_)) {
                    prop_assert_eq!(g, *p);
                }
            }
        }
    }

    #[test]
    fn rtde_arbitrary_bytes_are_packets_or_a_protocol_error(
        b in prop::collection::vec(any::<u8>(), 0..600),
        cuts in prop::collection::vec(any::<Index>(), 0..8),
        controller in any::<bool>(),
    ) {
        let side = if controller { Side::Controller } else { Side::Client };
        let (got, _) = drain(&chunks(&b, &cuts), side);
        prop_assert!(got.len() <= b.len() / 3);
    }

    #[test]
    fn rtde_mutated_streams_are_packets_or_a_protocol_error(
        b in prop::collection::vec(packet(), 1..5)
            .prop_map(|p| p.iter().flat_map(|(p, _)| p.encode()).collect::<Vec<u8>>())
            .prop_flat_map(mutated),
        controller in any::<bool>(),
    ) {
        let side = if controller { Side::Controller } else { Side::Client };
        drain(&[b], side);
    }

    #[test]
    fn rtde_decode_of_any_type_and_payload_is_ok_or_an_error(
        kind in any::<u8>(),
        payload in prop::collection::vec(any::<u8>(), 0..300),
        controller in any::<bool>(),
    ) {
        let side = if controller { Side::Controller } else { Side::Client };
        let _ = Packet::decode(kind, &payload, side);
    }

    #[test]
    fn rtde_recipe_unpack_is_exact_or_an_error(
        types in prop::collection::vec(
            prop::sample::select(vec!["DOUBLE", "VECTOR6D", "VECTOR3D", "INT32", "UINT32", "UINT64", "UINT8", "BOOL", "NOT_FOUND", ""]),
            0..8,
        ),
        payload in prop::collection::vec(any::<u8>(), 0..200),
    ) {
        let r = Recipe { id: 1, types: types.iter().map(|t| t.to_string()).collect() };
        if let Ok(v) = r.unpack(&payload) {
            prop_assert_eq!(v.len(), types.len());
            let need: usize = types.iter().map(|t| rtde::type_size(t).unwrap_or(usize::MAX)).sum();
            prop_assert_eq!(need, payload.len());
            prop_assert_eq!(Recipe::pack(&v), payload);
        }
    }

    /// A mutated `rig.toml` parses or gives an error naming the file, and what parses
    /// stays within the volume ceiling.
    #[test]
    fn rig_toml_mutated_is_ok_or_an_error(
        b in Just(toml::to_string(&RigConfig::default()).expect("serialises").into_bytes()).prop_flat_map(mutated)
    ) {
        let text = String::from_utf8_lossy(&b);
        match RigConfig::from_toml(&text, "rig.toml") {
            Ok(r) => prop_assert!(
                (r.oct.a_scans * r.oct.b_scans * r.oct.depth_px) as u64 <= rats_engine::input::MAX_VOLUME_VOXELS
            ),
            Err(e) => prop_assert!(e.to_string().contains("rig.toml"), "{}", e),
        }
    }
}

/// Equal within 2 ulp (see `laser_requests_round_trip`).
fn close(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= 2.0 * f64::EPSILON * a.abs().max(b.abs())
}

// ---------------------------------------------------------------- laser Pi

fn request() -> impl Strategy<Value = Request> {
    let finite = -1e6..1e6f64;
    prop_oneof![
        finite.clone().prop_map(|duty_cycle| Request::Start { duty_cycle }),
        (finite.clone(), finite).prop_map(|(duty_cycle, frequency)| Request::pwm(duty_cycle, frequency)),
        Just(Request::Stop),
        Just(Request::Status),
        Just(Request::Keepalive),
    ]
}

fn reply() -> impl Strategy<Value = Reply> {
    (
        prop::sample::select(vec!["ok", "error", "maybe"]),
        prop::option::of(text("ab \"\\", 0..20)),
        prop::option::of(any::<bool>()),
        prop::option::of(-1e3..1e3f64),
        prop::option::of(0.0..1e4f64),
    )
        .prop_map(|(status, message, running, duty_cycle, frequency)| Reply {
            status: status.to_string(),
            message,
            running,
            duty_cycle,
            frequency,
            ..Reply::ok()
        })
}

fn check_reply(bytes: &[u8], req: &Request) -> Result<(), TestCaseError> {
    match Reply::decode(bytes, req) {
        Ok(r) => {
            prop_assert_eq!(r.status.as_str(), "ok");
            if matches!(req, Request::Status | Request::Keepalive) {
                prop_assert!(r.running.is_some() && r.duty_cycle.is_some_and(f64::is_finite));
            }
        }
        Err(HwError::Protocol { .. } | HwError::Device { .. }) => {}
        Err(e) => prop_assert!(false, "unexpected error kind: {e}"),
    }
    Ok(())
}

proptest! {
    #![proptest_config(config(256))]

    /// Round trip to the last bit but one: serde_json (without its `float_roundtrip`
    /// feature) may parse a printed f64 one ulp off.
    #[test]
    fn laser_requests_round_trip(r in request()) {
        let back = Request::decode(&r.encode().unwrap()).unwrap();
        let nums = |r: &Request| match *r {
            Request::Start { duty_cycle } => vec![duty_cycle],
            Request::SetPwm { duty_cycle, frequency, .. } => vec![duty_cycle, frequency],
            Request::Stop | Request::Status | Request::Keepalive | Request::Ack => vec![],
        };
        prop_assert_eq!(back.action(), r.action());
        for (a, b) in nums(&back).iter().zip(nums(&r)) {
            prop_assert!(close(*a, b), "{} vs {}", a, b);
        }
    }

    #[test]
    fn laser_arbitrary_request_bytes_are_ok_or_an_error(b in prop::collection::vec(any::<u8>(), 0..200)) {
        let _ = Request::decode(&b);
    }

    #[test]
    fn laser_replies_are_checked_whatever_the_bytes(
        b in prop::collection::vec(any::<u8>(), 0..200),
        req in request(),
    ) {
        check_reply(&b, &req)?;
    }

    #[test]
    fn laser_mutated_replies_are_checked(
        b in reply().prop_flat_map(|r| mutated(r.encode())),
        req in request(),
    ) {
        check_reply(&b, &req)?;
    }
}

// ---------------------------------------------------------------- Lumedica, URScript

fn command() -> impl Strategy<Value = Command> {
    prop_oneof![
        Just(Command::StartCaptureVolume),
        Just(Command::SaveQueueImages),
        (text("Az09_", 1..2), text("Az09_.-", 0..20)).prop_map(|(a, b)| Command::SetSampleName(a + &b)),
        (-1.0..=1.0f64, -1.0..=1.0f64).prop_map(|(x, y)| Command::SetScanOffsets(x, y)),
    ]
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn lumedica_commands_round_trip(c in command()) {
        let line = c.encode().unwrap();
        let text = std::str::from_utf8(&line).unwrap();
        prop_assert_eq!(Command::decode(text.trim_end_matches('\n')).unwrap(), c);
    }

    /// Any bytes in any chunking: lines within the limit, never a panic; decoded sample
    /// names are always safe folder names.
    #[test]
    fn lumedica_line_buffer_and_parsers_take_any_bytes(
        b in prop_oneof![
            prop::collection::vec(any::<u8>(), 0..9000),
            prop::collection::vec(command(), 1..5).prop_map(|c| c.iter().flat_map(|c| c.encode().unwrap()).collect::<Vec<u8>>()).prop_flat_map(mutated),
        ],
        cuts in prop::collection::vec(any::<Index>(), 0..8),
    ) {
        let mut lb = LineBuffer::default();
        for ch in chunks(&b, &cuts) {
            lb.push(&ch);
            loop {
                match lb.next_line() {
                    Ok(Some(l)) => {
                        prop_assert!(l.len() <= lumedica_proto::MAX_LINE);
                        if let Ok(Command::SetSampleName(n)) = Command::decode(&l) {
                            prop_assert!(lumedica_proto::valid_sample_name(&n), "{n:?}");
                        }
                        let _ = Event::decode(&l);
                        let _ = Script::decode(&l);
                    }
                    Ok(None) => break,
                    Err(HwError::Protocol { .. }) => {}
                    Err(e) => prop_assert!(false, "unexpected error kind: {e}"),
                }
            }
        }
    }

    #[test]
    fn urscript_mutated_lines_are_ok_or_an_error(
        b in (prop::array::uniform6(-1e3..1e3f64), 0.01..10.0f64)
            .prop_map(|(pose, v)| Script::Movel { pose, a: v, v }.encode().unwrap().into_bytes())
            .prop_flat_map(mutated),
    ) {
        if let Ok(Script::Movel { pose, .. }) = Script::decode(&String::from_utf8_lossy(&b)) {
            prop_assert_eq!(pose.len(), 6);
        }
    }
}

// ---------------------------------------------------------------- plan files

fn plan() -> impl Strategy<Value = Plan> {
    prop::collection::vec(
        (-4.0..4.0f64, -4.0..4.0f64, -0.12..0.12f64, 0.0..100.0f64).prop_map(|(x, y, t, d)| Shot {
            x_mm: x,
            y_mm: y,
            z_mm: 0.0,
            tilt_x_rad: t,
            tilt_y_rad: -t,
            duty_pct: d,
        }),
        0..6,
    )
    .prop_map(|shots| Plan::new(Some("tiny".into()), Some(1), Some([-5.0, -5.0, 5.0, 5.0]), shots))
}

fn plan_text() -> impl Strategy<Value = Vec<u8>> {
    plan().prop_map(|p| serde_json::to_vec(&p).expect("plain data"))
}

fn check_plan(b: &[u8]) -> Result<(), TestCaseError> {
    match Plan::from_json(&String::from_utf8_lossy(b), "p.json") {
        Ok(p) => {
            // Whatever parses has passed validation: finite, in range.
            prop_assert!(p.validate("p.json").is_ok());
            prop_assert!(p.shots.len() <= crate::plan::MAX_PLAN_SHOTS);
        }
        Err(HwError::InvalidFile { path, .. }) => prop_assert_eq!(path, "p.json"),
        Err(e) => prop_assert!(false, "unexpected error kind: {e}"),
    }
    Ok(())
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn plans_round_trip(p in plan()) {
        let back = Plan::from_json(&serde_json::to_string(&p).unwrap(), "p.json").unwrap();
        prop_assert_eq!(back.shots.len(), p.shots.len());
        for (a, b) in back.shots.iter().zip(&p.shots) {
            for (x, y) in [(a.x_mm, b.x_mm), (a.y_mm, b.y_mm), (a.tilt_x_rad, b.tilt_x_rad), (a.duty_pct, b.duty_pct)] {
                prop_assert!(close(x, y), "{} vs {}", x, y);
            }
        }
    }

    #[test]
    fn plan_mutated_text_is_ok_or_an_error_naming_the_file(b in plan_text().prop_flat_map(mutated)) {
        check_plan(&b)?;
    }

    #[test]
    fn plan_arbitrary_text_is_ok_or_an_error_naming_the_file(b in prop::collection::vec(any::<u8>(), 0..300)) {
        check_plan(&b)?;
    }
}

// ---------------------------------------------------------------- MCAP session logs

/// A real finished session log (written once by the crate's writer, as the executor does):
/// plan, fired and done shots over three flushed chunks, metrics.
fn real_log() -> &'static [u8] {
    static LOG: OnceLock<Vec<u8>> = OnceLock::new();
    LOG.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("s.mcap");
        let mut l = crate::log::SessionLog::create(&p).expect("create");
        l.write("/plan", &serde_json::json!({"shots": [1, 2, 3]}))
            .expect("write");
        for i in 0..3 {
            l.write("/shot", &serde_json::json!({"index": i, "phase": "fire"}))
                .expect("write");
            l.write("/shot", &serde_json::json!({"index": i, "phase": "done"}))
                .expect("write");
            l.flush().expect("flush");
        }
        l.write("/metrics", &serde_json::json!({"iou": 0.5})).expect("write");
        l.finish().expect("finish");
        std::fs::read(&p).expect("read")
    })
}

fn walk_all(b: &[u8]) -> Result<mcap_read::Walk, String> {
    let mut n = 0usize;
    let w = mcap_read::walk(b, b.len() as u64, &mut |_| {
        n += 1;
        Ok(())
    })?;
    assert_eq!(n, w.messages);
    if let Some(d) = &w.damage {
        assert!(
            d.offset <= b.len() as u64,
            "damage at {} in {} bytes",
            d.offset,
            b.len()
        );
    }
    Ok(w)
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn mcap_walk_of_arbitrary_bytes_after_the_magic_never_panics(
        rest in prop::collection::vec(any::<u8>(), 0..400),
        magic in any::<bool>(),
    ) {
        let b = if magic { [mcap_read::MAGIC.as_slice(), &rest].concat() } else { rest };
        prop_assert!(walk_all(&b).is_ok());
    }

    /// A damaged real log reads up to the damage, which lies inside the file.
    #[test]
    fn mcap_walk_of_a_mutated_real_log_reads_up_to_the_damage(b in mutated(real_log().to_vec())) {
        let whole = walk_all(real_log()).unwrap();
        prop_assert!(whole.damage.is_none() && whole.data_end && whole.messages == 8);
        let w = walk_all(&b).unwrap();
        if w.damage.is_none() && w.data_end && b.len() == real_log().len() {
            // Undamaged as far as the walk can tell: a flip in a skipped record or a CRC.
            prop_assert!(w.messages <= whole.messages);
        }
    }

    #[test]
    fn mcap_walk_of_a_cut_real_log_keeps_what_came_before(cut in any::<Index>()) {
        let full = real_log();
        let k = cut.index(full.len() + 1);
        let w = walk_all(&full[..k]).unwrap();
        let whole = walk_all(full).unwrap();
        prop_assert!(w.messages <= whole.messages);
        if let Some(d) = &w.damage {
            prop_assert!(d.offset < k as u64 || k < 8);
        }
    }
}

proptest! {
    #![proptest_config(config(64))]

    /// Through the file reader: `Ok` (a summary can be written) or an error naming it.
    #[test]
    fn read_log_of_a_mutated_real_log_is_ok_or_an_error_naming_it(b in mutated(real_log().to_vec())) {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("m.mcap");
        std::fs::write(&p, &b).expect("write");
        match crate::log::summary(&p) {
            Ok(s) => prop_assert!(s.contains("m.mcap")),
            Err(e) => prop_assert!(e.to_string().contains("m.mcap"), "{}", e),
        }
    }
}
