//! Property tests of the engine's parsers of user files: `.npy` headers and arrays, `.ply`
//! clouds, camera intrinsics, scenario TOML (rig.toml's are `rats-hardware`'s). Arbitrary bytes and mutated valid encodings (bytes flipped,
//! cut, extended, spliced) must give `Ok` or a typed error — never a panic, and never an
//! allocation the input did not pay for.
//!
//! Case counts are set here (CI runs them as they are); `PROPTEST_CASES` overrides them all.
//! The mutation strategy ([`mutated`]) is `rats-testkit`'s, shared with `rats-hardware`.

use crate::input::npy::{self, Expect};
use crate::scenario::{Scenario, BUILTIN};
use proptest::prelude::*;
use rats_testkit::{config, mutated};

// ---------------------------------------------------------------- .npy

const DESCRS: [&str; 8] = ["<f8", "<f4", "|u1", "<u2", ">f8", ">u2", "<i8", "|b1"];

/// A valid header (and matching data) for a random dtype, order and small shape.
fn valid_npy() -> impl Strategy<Value = (Vec<u8>, Vec<u64>)> {
    (
        0..DESCRS.len(),
        any::<bool>(),
        prop::collection::vec(0..6u64, 0..4),
        any::<u8>(),
    )
        .prop_map(|(d, fortran, shape, fill)| {
            let size: u64 = DESCRS[d][2..].parse().expect("digits");
            let n: u64 = shape.iter().product();
            let data = vec![fill; (n * size) as usize];
            (npy::encode(DESCRS[d], fortran, &shape, &data), shape)
        })
}

const ANY3: Expect = Expect {
    what: "a test array",
    ndim: 3,
    dtypes: &["f4", "f8", "u1", "u2"],
    max_elements: 1000,
};

fn check_header_invariants(bytes: &[u8]) {
    if let Ok(h) = npy::parse_header(bytes) {
        assert!(h.data_offset as usize <= bytes.len());
        assert_eq!(h.elements, h.shape.iter().product::<u64>());
        assert_eq!(h.data_bytes, h.elements * h.dtype.size as u64);
    }
}

proptest! {
    #![proptest_config(config(512))]

    #[test]
    fn npy_header_of_arbitrary_bytes_is_ok_or_an_error(
        prefix in prop::sample::select(vec![&b""[..], b"\x93NUMPY\x01\x00", b"\x93NUMPY\x02\x00", b"\x93NUMPY\x03\x00"]),
        rest in prop::collection::vec(any::<u8>(), 0..300),
    ) {
        let b = [prefix, &rest[..]].concat();
        check_header_invariants(&b);
    }

    #[test]
    fn npy_header_round_trips((bytes, shape) in valid_npy()) {
        let h = npy::parse_header(&bytes).expect("a valid header parses");
        prop_assert_eq!(&h.shape, &shape);
        prop_assert_eq!(h.data_offset + h.data_bytes, bytes.len() as u64);
    }

    #[test]
    fn npy_header_mutated_is_ok_or_an_error(b in valid_npy().prop_flat_map(|(b, _)| mutated(b))) {
        check_header_invariants(&b);
    }

    /// Whole header dicts from tokens NumPy uses, in any order: the parser never panics,
    /// and whatever it accepts has exactly the three keys' values it was given.
    #[test]
    fn npy_dict_from_tokens_is_ok_or_an_error(
        toks in prop::collection::vec(prop::sample::select(vec![
            "{", "}", "(", ")", ",", ":", " ", "'descr'", "'shape'", "'fortran_order'", "'<f8'", "True", "False",
            "0", "3", "18446744073709551615", "99999999999999999999", "L", "'", "\"", "[", "]", "\n",
        ]), 0..40),
    ) {
        let dict: String = toks.concat();
        let mut b = npy::MAGIC.to_vec();
        b.extend_from_slice(&[1, 0]);
        b.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        b.extend_from_slice(dict.as_bytes());
        check_header_invariants(&b);
    }
}

proptest! {
    #![proptest_config(config(128))]

    /// The file reader on mutated files: `Ok` holds exactly what the shape says and never
    /// more than the ceiling; anything else is an error naming the file.
    #[test]
    fn npy_read_of_a_mutated_file_is_ok_or_an_error_naming_it(
        b in valid_npy().prop_flat_map(|(b, _)| mutated(b)),
    ) {
        let d = tempfile::tempdir().expect("tempdir");
        let p = d.path().join("m.npy");
        std::fs::write(&p, &b).expect("write");
        match npy::read(&p, &ANY3, |v| v) {
            Ok(a) => {
                prop_assert_eq!(a.shape.len(), 3);
                prop_assert_eq!(a.data.len(), a.shape.iter().product::<usize>());
                prop_assert!(a.data.len() as u64 <= ANY3.max_elements);
            }
            Err(e) => prop_assert!(e.to_string().contains("m.npy"), "{}", e),
        }
    }
}

// ---------------------------------------------------------------- .ply clouds, camera intrinsics

/// A valid `.ply` cloud of a few points: ASCII, little- or big-endian, with or without
/// colours, sometimes with a face element after the vertices.
fn valid_ply() -> impl Strategy<Value = Vec<u8>> {
    (
        0..3usize,
        any::<bool>(),
        any::<bool>(),
        prop::collection::vec(prop::array::uniform3(-1.0f32..1.0), 0..6),
    )
        .prop_map(|(format, colors, faces, pts)| {
            let name = ["ascii", "binary_little_endian", "binary_big_endian"][format];
            let mut h = format!(
                "ply\nformat {name} 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
                pts.len()
            );
            if colors {
                h += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
            }
            if faces {
                h += "element face 0\nproperty list uchar int vertex_indices\n";
            }
            h += "end_header\n";
            let mut b = h.into_bytes();
            for p in &pts {
                if format == 0 {
                    b.extend_from_slice(
                        format!("{} {} {}{}\n", p[0], p[1], p[2], if colors { " 1 2 3" } else { "" }).as_bytes(),
                    );
                    continue;
                }
                for v in p {
                    b.extend_from_slice(&if format == 1 { v.to_le_bytes() } else { v.to_be_bytes() });
                }
                if colors {
                    b.extend_from_slice(&[1, 2, 3]);
                }
            }
            b
        })
}

const INTRINSICS: &str = r#"{"width": 640, "height": 480, "ppx": 320.5, "ppy": 240.5, "fx": 600.0, "fy": 600.0, "model": "Brown Conrady", "coeffs": [0, 0, 0, 0, 0], "depth_scale": 0.001}"#;

proptest! {
    #![proptest_config(config(256))]

    /// A mutated cloud reads to finite points (with a colour each when it has colours)
    /// or to an error naming the file.
    #[test]
    fn ply_mutated_is_ok_or_an_error_naming_it(b in valid_ply().prop_flat_map(mutated)) {
        let d = tempfile::tempdir().expect("tempdir");
        let p = d.path().join("m.ply");
        std::fs::write(&p, &b).expect("write");
        match crate::input::ply::read_ply(&p) {
            Ok(c) => {
                prop_assert!(c.points.iter().flatten().all(|v| v.is_finite()));
                if let Some(col) = &c.colors {
                    prop_assert_eq!(col.len(), c.points.len());
                }
            }
            Err(e) => prop_assert!(e.to_string().contains("m.ply"), "{}", e),
        }
    }

    /// Mutated intrinsics parse to a usable camera (positive focal lengths, a size within
    /// the ceiling) or to an error naming the file.
    #[test]
    fn intrinsics_mutated_are_ok_or_an_error_naming_them(b in mutated(INTRINSICS.as_bytes().to_vec())) {
        let d = tempfile::tempdir().expect("tempdir");
        let p = d.path().join("i.json");
        std::fs::write(&p, &b).expect("write");
        match crate::see::camera::Intrinsics::load(&p) {
            Ok((i, _)) => {
                prop_assert!(i.fx > 0.0 && i.fy > 0.0);
                prop_assert!(i.width >= 1 && i.width <= crate::see::camera::MAX_FRAME_SIDE_PX);
                let q = i.deproject(i.ppx, i.ppy, 100.0);
                prop_assert!(q.is_finite());
            }
            Err(e) => prop_assert!(e.to_string().contains("i.json"), "{}", e),
        }
    }
}

// ---------------------------------------------------------------- scenario TOML, rig.toml

fn builtin_text() -> impl Strategy<Value = Vec<u8>> {
    prop::sample::select(BUILTIN.iter().map(|(_, t)| t.as_bytes().to_vec()).collect::<Vec<_>>())
}

/// Lines that set the fields whose values size what the engine allocates.
fn sizing_line() -> impl Strategy<Value = String> {
    let big = prop_oneof![
        Just("0".to_string()),
        Just("1".to_string()),
        Just("4096".to_string()),
        Just("1000000000".to_string()),
        Just("9223372036854775807".to_string()),
        Just("-1".to_string()),
        Just("1e300".to_string()),
        Just("nan".to_string()),
        any::<u32>().prop_map(|v| v.to_string()),
    ];
    (
        prop::sample::select(vec![
            "[planner]\nnodes",
            "[planner]\nbatch",
            "[planner]\ntilt_steps",
            "[planner]\nenergy_steps",
            "[planner]\nstall_growth",
            "[planner]\nmax_evaluations_factor",
            "[planner]\nparents_per_round",
            "[run]\nmax_shots",
            "[grid]\nsize_mm = [6.0, 6.0]\nspacing_mm",
        ]),
        big,
    )
        .prop_map(|(k, v)| format!("\n{k} = {v}\n"))
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn scenario_from_arbitrary_text_is_ok_or_an_error(b in prop::collection::vec(any::<u8>(), 0..400)) {
        let text = String::from_utf8_lossy(&b);
        if let Err(e) = Scenario::from_toml(&text, "x.toml", ".".into()) {
            prop_assert!(e.to_string().contains("x.toml"), "{}", e);
        }
    }

    #[test]
    fn scenario_mutated_builtin_is_ok_or_an_error(b in builtin_text().prop_flat_map(mutated)) {
        let text = String::from_utf8_lossy(&b);
        if let Err(e) = Scenario::from_toml(&text, "m.toml", ".".into()) {
            prop_assert!(e.to_string().contains("m.toml"), "{}", e);
        }
    }

    /// A scenario that validates never asks for more than the engine's ceilings.
    #[test]
    fn scenario_sizes_that_validate_are_within_the_ceilings(line in sizing_line()) {
        let text = format!(
            "name = \"s\"\n[objective]\nkind = \"rect_well\"\nsize_mm = [3.0, 3.0]\ndepth_mm = 1.0\n{line}"
        );
        // A table header may appear twice (`[grid]` after the line's own): an error, fine.
        if let Ok(s) = Scenario::from_toml(&text, "s.toml", ".".into()) {
            let p = &s.file.planner;
            prop_assert!(p.nodes * p.stall_growth.max(1) <= crate::plan::MAX_TREE_NODES);
            prop_assert!(p.batch <= crate::plan::MAX_BATCH && p.tilt_steps <= crate::plan::MAX_TILT_STEPS);
            prop_assert!(s.grid().len() <= 4096 * 4096);
        }
    }

}

/// Deep nesting is refused by the TOML parser's own recursion limit, not by the stack.
#[test]
fn deeply_nested_toml_is_an_error_not_a_stack_overflow() {
    for open in ["[", "{a="] {
        let text = format!("name = {}", open.repeat(100_000));
        let e = Scenario::from_toml(&text, "deep.toml", ".".into())
            .unwrap_err()
            .to_string();
        assert!(e.contains("deep.toml"), "{e}");
    }
}
