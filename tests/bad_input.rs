//! Bad input never takes `rats` down: huge or damaged files end with exit 2 and a message
//! naming the file and what is wrong with it.

use crate::util::*;
use std::path::{Path, PathBuf};

/// A version-1.0 `.npy` header for `dict`, padded to 128 bytes, then `data_len` bytes.
fn npy_claiming(dict: &str, data_len: usize) -> Vec<u8> {
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend_from_slice(&118u16.to_le_bytes());
    b.extend_from_slice(dict.as_bytes());
    b.resize(127, b' ');
    b.push(b'\n');
    b.resize(128 + data_len, 0x3f);
    b
}

/// Runs `rats` and checks it failed cleanly: exit code 2 (not an abort, not a panic's 101)
/// and a message naming `file` and every `want`.
fn fails_cleanly(args: &[&str], file: &str, want: &[&str]) -> String {
    let o = rats(args);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {e}");
    assert!(e.contains(file), "{args:?}: the message does not name {file}: {e}");
    for w in want {
        assert!(e.contains(w), "{args:?}: the message lacks {w:?}: {e}");
    }
    assert!(!e.contains("panicked") && !e.contains("memory allocation"), "{e}");
    e
}

#[test]
fn fit_on_a_cloud_npy_whose_header_claims_a_trillion_points_is_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cloud.npy");
    let b = npy_claiming(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (100000000000, 3), }",
        100,
    );
    assert_eq!(b.len(), 228);
    std::fs::write(&p, b).unwrap();
    fails_cleanly(
        &["fit", p.to_str().unwrap(), "--energy-j", "5"],
        "cloud.npy",
        &["(100000000000, 3)", "f8", "2.4 TB", "the file holds 228 bytes"],
    );
}

#[test]
fn scan_extract_on_a_volume_npy_whose_header_claims_a_petabyte_is_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("vol.npy");
    std::fs::write(
        &p,
        npy_claiming(
            "{'descr': '|u1', 'fortran_order': False, 'shape': (100000, 100000, 100000), }",
            100,
        ),
    )
    .unwrap();
    let out = dir.path().join("out");
    fails_cleanly(
        &["scan", "extract", p.to_str().unwrap(), "--out", out.to_str().unwrap()],
        "vol.npy",
        &[
            "(100000, 100000, 100000)",
            "u1",
            "1.0 PB",
            "the file holds 228 bytes",
            "ceiling",
        ],
    );
    // The same header on a sparse file that does hold 1 PB? Too big to fake; one that
    // holds what it claims but is over the ceiling: 1024³ voxels.
    let p = dir.path().join("big.npy");
    let head = npy_claiming(
        "{'descr': '|u1', 'fortran_order': False, 'shape': (1024, 1024, 1024), }",
        0,
    );
    let f = std::fs::File::create(&p).unwrap();
    f.set_len(head.len() as u64 + (1 << 30)).unwrap();
    drop(f);
    let mut f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
    std::io::Write::write_all(&mut f, &head).unwrap();
    drop(f);
    fails_cleanly(
        &["scan", "extract", p.to_str().unwrap(), "--out", out.to_str().unwrap()],
        "big.npy",
        &["1073741824 values", "ceiling of 536870912"],
    );
}

/// The MCAP magic and 200 bytes of 0xFF: the file that made mcap 0.26's reader panic.
fn damaged_mcap(dir: &Path) -> PathBuf {
    let p = dir.join("bad.mcap");
    let mut b = b"\x89MCAP0\r\n".to_vec();
    b.extend_from_slice(&[0xFF; 200]);
    std::fs::write(&p, b).unwrap();
    p
}

#[test]
fn log_summary_and_resume_on_a_damaged_mcap_are_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let p = damaged_mcap(dir.path());
    fails_cleanly(
        &["log", "summary", p.to_str().unwrap()],
        "bad.mcap",
        &["damaged from byte 8", "opcode 0xff"],
    );
    fails_cleanly(
        &["execute", "--resume", p.to_str().unwrap(), "--rig", "sim"],
        "bad.mcap",
        &["damaged from byte 8"],
    );
}

#[test]
fn other_huge_inputs_are_exit_2_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let sparse = |name: &str, len: u64| {
        let p = dir.path().join(name);
        std::fs::File::create(&p).unwrap().set_len(len).unwrap();
        p
    };
    // A 2 GB crater CSV, a 5 GB scenario TOML, a 3 GB plan file (sparse: nothing is read).
    let csv = sparse("huge.csv", 2_000_000_000);
    fails_cleanly(
        &["fit", csv.to_str().unwrap(), "--energy-j", "5"],
        "huge.csv",
        &["2.0 GB", "ceiling"],
    );
    let toml = sparse("huge.toml", 5_000_000_000);
    fails_cleanly(&["plan", toml.to_str().unwrap()], "huge.toml", &["5.0 GB", "scenario"]);
    let plan = sparse("huge.json", 3_000_000_000);
    fails_cleanly(
        &["execute", plan.to_str().unwrap(), "--rig", "sim", "--dry-run"],
        "huge.json",
        &["3.0 GB", "plan"],
    );
    // Small files that ask for huge sizes: a tree of 10^12 nodes, a 4096³ simulated OCT.
    let sc = scenario(dir.path(), &SMALL.replace("nodes = 1200", "nodes = 1000000000000"));
    fails_cleanly(
        &["plan", sc.to_str().unwrap()],
        "scenario.toml",
        &["planner.nodes", "1000000000000"],
    );
    let rig = dir.path().join("rig.toml");
    std::fs::write(&rig, "[oct]\na_scans = 4096\nb_scans = 4096\ndepth_px = 4096\n").unwrap();
    fails_cleanly(
        &["calibrate", "spacing", "--x", "250:3.5", "--rig", rig.to_str().unwrap()],
        "rig.toml",
        &["68719476736 voxels"],
    );
    // A B-scan folder whose TIFF header claims 100000 × 100000 pixels.
    let bs = dir.path().join("bscans");
    std::fs::create_dir_all(&bs).unwrap();
    let mut t = b"II*\0".to_vec();
    t.extend_from_slice(&8u32.to_le_bytes());
    let entries: [(u16, u16, u32); 8] = [
        (256, 4, 100_000),
        (257, 4, 100_000),
        (258, 3, 8),
        (259, 3, 1),
        (262, 3, 1),
        (273, 4, 110),
        (278, 4, 100_000),
        (279, 4, u32::MAX),
    ];
    t.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    for (tag, ty, v) in entries {
        t.extend_from_slice(&tag.to_le_bytes());
        t.extend_from_slice(&ty.to_le_bytes());
        t.extend_from_slice(&1u32.to_le_bytes());
        t.extend_from_slice(&v.to_le_bytes());
    }
    t.extend_from_slice(&[0; 4 + 16]);
    std::fs::write(bs.join("b_0001.tif"), t).unwrap();
    fails_cleanly(
        &[
            "scan",
            "extract",
            bs.to_str().unwrap(),
            "--out",
            dir.path().join("o").to_str().unwrap(),
        ],
        "b_0001.tif",
        &["100000 × 100000", "16384"],
    );
}

#[test]
fn an_unknown_planner_preset_is_exit_2_naming_the_field_and_the_known_ones() {
    fails_cleanly(
        &["run", "square_well", "--preset", "fastest", "--backend", "cpu"],
        "square_well",
        &["planner.preset", "fastest", "default", "reference"],
    );
    fails_cleanly(&["table3", "--seeds", "0"], "--seeds 0", &["[1, 1000]"]);
}
