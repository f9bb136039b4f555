//! The laser daemon's systemd unit (`hardware/systemd/rats-laserd.service`), checked by
//! systemd's own `systemd-analyze verify` (Debian package `systemd`; `.ci/run` installs
//! it) against the built binary, and for the settings the rig's safety rests on.

use std::process::Command;

fn unit() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/rats-laserd.service")).unwrap()
}

#[test]
fn the_unit_passes_systemd_analyze_verify() {
    let dir = tempfile::tempdir().unwrap();
    // The unit names the installed path; verify checks that its commands exist.
    let text = unit().replace("/usr/local/bin/rats-laserd", env!("CARGO_BIN_EXE_rats-laserd"));
    let path = dir.path().join("rats-laserd.service");
    std::fs::write(&path, text).unwrap();
    let o = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .unwrap_or_else(|e| panic!("systemd-analyze cannot be run ({e}): install Debian's systemd package"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "systemd-analyze verify failed:\n{err}");
    // Anything it says about our unit is a warning worth fixing.
    let ours: Vec<&str> = err.lines().filter(|l| l.contains("rats-laserd")).collect();
    assert!(ours.is_empty(), "systemd-analyze verify warns:\n{}", ours.join("\n"));
}

#[test]
fn the_unit_keeps_the_safety_settings() {
    let u = unit();
    let has = |line: &str| u.lines().any(|l| l.trim() == line);
    for line in [
        "Type=notify",
        "WatchdogSec=1s",
        "TimeoutStopSec=2s",
        "ExecStartPre=/usr/local/bin/rats-laserd --output gpio --off",
        "ExecStopPost=/usr/local/bin/rats-laserd --output gpio --off",
        "IPAddressDeny=any",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "LoadCredential=laser-key:/etc/rats-laserd/key",
    ] {
        assert!(has(line), "the unit lacks `{line}`");
    }
    let start = u.lines().find(|l| l.starts_with("ExecStart=")).unwrap();
    for arg in ["--key-file %d/laser-key", "--allow ", "--listen 192.168.1.20:8000"] {
        assert!(start.contains(arg), "ExecStart lacks {arg}: {start}");
    }
    assert!(!start.contains("0.0.0.0"), "{start}");
}
