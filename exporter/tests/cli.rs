//! The `dynamind-export` binary: exit codes, messages and the closing table.

use dynamind_exporter::fixture::{random_run, tiny_spec};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dynamind-export"))
}

#[test]
fn exports_and_prints_the_closing_table() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    random_run(&run, &tiny_spec(), 1).unwrap();
    let out = tmp.path().join("bundle");
    let o = bin()
        .args([
            "--run",
            run.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--latency-runs",
            "2",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for g in ["frame", "reason", "act"] {
        assert!(
            stdout
                .lines()
                .any(|l| l.starts_with(g) && l.contains("KB") && l.contains("µs")),
            "{stdout}"
        );
    }
    assert!(out.join("manifest.json").is_file());
}

#[test]
fn a_missing_run_directory_exits_non_zero_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("nope");
    let o = bin()
        .args([
            "--run",
            run.to_str().unwrap(),
            "--out",
            tmp.path().join("b").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("nope/spec.json"), "{err}");
}

#[test]
fn bad_flags_are_refused() {
    let o = bin()
        .args(["--run", "r", "--out", "o", "--precision", "fp16"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("fp16"));
    let o = bin()
        .args(["--run", "r", "--out", "o", "--int8-max-abs-error", "-1"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let o = bin()
        .args([
            "--run",
            "r",
            "--out",
            "o",
            "--int8-min-gripper-agreement",
            "2",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("gripper"));
}
