//! The `dynamind-sim` binary end to end: record determinism, render, expert-eval and flag errors.

use std::path::Path;
use std::process::{Command, Output};

fn sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dynamind-sim"))
        .args(args)
        .output()
        .expect("run dynamind-sim")
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn record_twice_with_one_seed_gives_identical_files_and_render_draws_them() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    for d in [&a, &b] {
        let out = sim(&[
            "record",
            "--tasks",
            "push,composite",
            "--episodes",
            "3",
            "--seed",
            "9",
            "--out",
            d.path().to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(String::from_utf8_lossy(&out.stdout).contains("recorded 3 episodes (3 successful"));
    }
    let (fa, fb) = (files(a.path()), files(b.path()));
    assert_eq!(fa.len(), 4, "index + 3 episodes");
    assert!(fa == fb, "same seed must give byte-identical files");
    let ep = a.path().join("ep_00001.safetensors");
    for name in ["strip.png", "anim.gif"] {
        let pic = a.path().join(name);
        let out = sim(&[
            "render",
            "--episode",
            ep.to_str().unwrap(),
            "--out",
            pic.to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(std::fs::metadata(&pic).unwrap().len() > 1000);
    }
}

#[test]
fn expert_eval_reports_every_family() {
    let out = sim(&["expert-eval", "--episodes", "20", "--seed", "5"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    for fam in [
        "reach",
        "pick_place_bin",
        "pick_place_zone",
        "push",
        "composite",
    ] {
        assert!(
            text.lines().any(|l| l.starts_with(fam) && l.contains("%")),
            "{fam} missing in {text}"
        );
    }
}

#[test]
fn bad_flags_and_inputs_fail_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let bad_cfg = dir.path().join("arm.toml");
    std::fs::write(&bad_cfg, "[can]\ninterface = \"vcan0\"\n").unwrap();
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not a file").unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["record", "--tasks", "fly", "--episodes", "1", "--out", d],
            "unknown task family \"fly\"",
        ),
        (
            vec!["record", "--episodes", "0", "--out", d],
            "--episodes must be at least 1",
        ),
        (
            vec!["record", "--episodes", "1", "--height", "4", "--out", d],
            "--height 4 is out of range",
        ),
        (
            vec!["record", "--episodes", "1", "--split", "test", "--out", d],
            "--split \"test\"",
        ),
        (
            vec![
                "record",
                "--episodes",
                "1",
                "--detour-prob",
                "2",
                "--out",
                d,
            ],
            "--detour-prob/--detour-ticks: detour probability 2 is not in 0..1",
        ),
        (
            vec![
                "record",
                "--episodes",
                "1",
                "--detour-prob",
                "0.5",
                "--detour-ticks",
                "6,2",
                "--out",
                d,
            ],
            "detour ticks 6..2",
        ),
        (
            vec![
                "record",
                "--episodes",
                "1",
                "--detour-ticks",
                "6",
                "--out",
                d,
            ],
            "--detour-prob/--detour-ticks: ticks [6]: give two numbers",
        ),
        (
            vec![
                "record",
                "--episodes",
                "1",
                "--out",
                d,
                "--config",
                bad_cfg.to_str().unwrap(),
            ],
            "arm.toml",
        ),
        (
            vec![
                "render",
                "--episode",
                junk.to_str().unwrap(),
                "--out",
                "x.png",
            ],
            "not a safetensors file",
        ),
        (
            vec![
                "firmware",
                "--iface",
                "nosuchcan9",
                "--config",
                "../firmware-config/examples/arm.toml",
            ],
            "cannot open CAN interface \"nosuchcan9\"",
        ),
        (
            vec![
                "firmware",
                "--iface",
                "vcan0",
                "--config",
                "../firmware-config/examples/arm.toml",
                "--task",
                "push/red",
            ],
            "needs a zone",
        ),
        (
            vec!["expert-eval", "--min-success", "2"],
            "--min-success 2 is out of range",
        ),
    ];
    for (args, want) in cases {
        let out = sim(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(err.contains(want), "{args:?}: expected {want:?} in {err:?}");
    }
}
