//! `dynamind-train fit` and `eval` end to end on a small sim data set and a small spec: the run
//! directory holds every file of CONTRACTS §2–§3 with the right names and shapes, resume works,
//! and bad input fails with a message naming what was wrong.

use dynamind_sim::camera::Camera;
use dynamind_sim::dataset::{Split, record};
use dynamind_sim::tasks::TaskFamily;
use dynamind_trainer::model::tiny_spec;
use dynamind_trainer::train::TrainConfig;
use std::path::Path;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dynamind-train"))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{cmd:?} failed: {err}");
    String::from_utf8_lossy(&out.stdout).to_string() + &err
}

fn small_config(dir: &Path) -> std::path::PathBuf {
    let mut spec = tiny_spec();
    spec.joints = 3;
    let mut cfg = TrainConfig::new(spec, 4, 0);
    cfg.batch = 2;
    cfg.segment_frames = 8;
    cfg.checkpoint_every = 2;
    let p = dir.join("cfg.json");
    std::fs::write(&p, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
    p
}

#[test]
fn fit_writes_the_contract_files_and_eval_reports() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let cfg = dynamind_sim::default_config();
    record(
        &data,
        &cfg,
        &[TaskFamily::Reach, TaskFamily::Push],
        4,
        3,
        Camera::new(32, 32),
        Split::Train,
    )
    .unwrap();
    let conf = small_config(tmp.path());
    let run = tmp.path().join("run");
    let fit = |steps: &str, resume: bool| {
        let mut c = bin();
        c.args(["fit", "--data"]).arg(&data).arg("--out").arg(&run);
        c.args(["--steps", steps, "--seed", "0", "--config"])
            .arg(&conf);
        if resume {
            c.arg("--resume");
        }
        c
    };
    run_ok(&mut fit("4", false));
    for f in [
        "model.safetensors",
        "spec.json",
        "config.json",
        "golden.safetensors",
        "losses.csv",
        "losses.png",
    ] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    let csv = std::fs::read_to_string(run.join("losses.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5, "header + one row per step:\n{csv}");

    // Golden file: CONTRACTS §3 names and shapes (D = 16, K = 4, L = 4, A = 4, 32×32).
    let bytes = std::fs::read(run.join("golden.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    assert_eq!(meta["episodes"], "2");
    assert!(meta["ep0.instruction"].contains("reach") || meta["ep0.instruction"].contains("touch"));
    assert!(meta["spec"].contains("\"embed_dim\":16"));
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let shape = |n: &str| {
        st.tensor(n)
            .unwrap_or_else(|_| panic!("{n} missing"))
            .shape()
            .to_vec()
    };
    let t = shape("ep0.frame.image")[0];
    assert_eq!(shape("ep0.frame.image"), vec![t, 3, 32, 32]);
    assert_eq!(
        st.tensor("ep0.frame.image").unwrap().dtype(),
        safetensors::Dtype::U8
    );
    assert_eq!(shape("ep0.frame.embedding"), vec![t, 16]);
    assert_eq!(shape("ep0.frame.score"), vec![t, 1]);
    assert_eq!(shape("ep0.act.frames"), vec![t, 4, 16]);
    assert_eq!(shape("ep0.act.actions"), vec![t, 4, 4]);
    assert_eq!(shape("ep0.act.mask"), vec![t, 4]);
    assert_eq!(shape("ep0.act.action"), vec![t, 4]);
    assert_eq!(shape("ep0.act.goal"), vec![t, 16]);
    // One reason call at t = 0 and one per closed window of C = 2.
    let r = shape("ep0.reason.next_dynamics")[0];
    assert_eq!(r, 1 + t / 2);
    assert_eq!(shape("ep0.reason.dynamics"), vec![r, 4, 16]);
    assert_eq!(shape("ep0.reason.dynamics_mask"), vec![r, 4]);
    assert_eq!(
        shape("ep1.reason.instruction"),
        vec![shape("ep1.reason.instruction")[0], 16]
    );

    // `golden` rewrites the same file from the saved weights.
    std::fs::remove_file(run.join("golden.safetensors")).unwrap();
    run_ok(
        bin()
            .args(["golden", "--run"])
            .arg(&run)
            .arg("--data")
            .arg(&data),
    );
    let again = std::fs::read(run.join("golden.safetensors")).unwrap();
    let (_, meta2) = safetensors::SafeTensors::read_metadata(&again).unwrap();
    assert_eq!(meta2.metadata().clone().unwrap(), meta);
    let st2 = safetensors::SafeTensors::deserialize(&again).unwrap();
    assert_eq!(st2.len(), st.len());
    for (name, view) in st.tensors() {
        let v2 = st2.tensor(&name).unwrap();
        assert!(
            v2.data() == view.data() && v2.shape() == view.shape(),
            "{name} differs"
        );
    }

    // Extending the run continues from the checkpoint.
    run_ok(&mut fit("6", true));
    let csv = std::fs::read_to_string(run.join("losses.csv")).unwrap();
    assert_eq!(csv.lines().count(), 7, "{csv}");
    // A second fit into the same directory without --resume is refused.
    let out = fit("4", false).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--resume"));

    let text = run_ok(
        bin()
            .args(["eval", "--episodes", "2", "--families", "reach"])
            .arg("--run")
            .arg(&run),
    );
    assert!(text.contains("| reach |"), "{text}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
    assert_eq!(report["families"][0]["episodes"], 2);
    assert!(run.join("eval.md").is_file());

    // DAgger data from the run: the policy leads 2 ticks of every episode, the expert finishes.
    let dagger = tmp.path().join("dagger");
    let text = run_ok(
        bin()
            .args([
                "dagger",
                "--episodes",
                "2",
                "--seed",
                "3",
                "--families",
                "reach",
            ])
            .args(["--lead-prob", "1", "--lead-ticks", "2,2", "--run"])
            .arg(&run)
            .arg("--out")
            .arg(&dagger),
    );
    assert!(
        text.contains("recorded 2 episodes (2 started by the policy"),
        "{text}"
    );
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dagger.join("index.json")).unwrap()).unwrap();
    for ep in index["episodes"].as_array().unwrap() {
        assert_eq!(ep["detour_ticks"], 2, "{ep}");
        assert_eq!(ep["success"], true, "{ep}");
    }
    for (flag, value, want) in [
        (
            "--lead-ticks",
            "6",
            "--lead-prob/--lead-ticks: ticks [6]: give two numbers",
        ),
        (
            "--lead-prob",
            "2",
            "--lead-prob/--lead-ticks: detour probability 2",
        ),
    ] {
        let out = bin()
            .args([
                "dagger",
                "--episodes",
                "1",
                "--seed",
                "3",
                flag,
                value,
                "--run",
            ])
            .arg(&run)
            .arg("--out")
            .arg(&dagger)
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{flag} {value}: {err}");
    }

    // Classic DAgger: the policy drives whole episodes and the expert labels every tick; `fit`
    // trains on the demonstrations and the relabelled rollouts together.
    let relabelled = tmp.path().join("relabelled");
    let dagger_args = [
        "dagger",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--families",
        "reach",
    ];
    let text = run_ok(
        bin()
            .args(dagger_args)
            .args(["--lead-prob", "1", "--relabel", "--run"])
            .arg(&run)
            .arg("--out")
            .arg(&relabelled),
    );
    assert!(
        text.contains("recorded 2 episodes (2 started by the policy"),
        "{text}"
    );
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(relabelled.join("index.json")).unwrap())
            .unwrap();
    for ep in index["episodes"].as_array().unwrap() {
        assert!(
            ep["relabelled"] == true && ep.get("detour_ticks").is_none(),
            "{ep}"
        );
    }
    let both = tmp.path().join("both");
    let text = run_ok(
        bin()
            .args(["fit", "--data"])
            .arg(format!("{},{}", data.display(), relabelled.display()))
            .arg("--out")
            .arg(&both)
            .args(["--steps", "2", "--seed", "0", "--config"])
            .arg(&conf),
    );
    assert!(text.contains("data: 6 episodes"), "{text}");
    for (args, want) in [
        (
            &["--relabel", "--lead-ticks", "2,2"][..],
            "--lead-ticks: a relabelled episode",
        ),
        (&["--expert-prob", "0.5"][..], "--relabel"),
        (
            &["--relabel", "--expert-prob", "2"][..],
            "expert probability 2",
        ),
        (&["--stop-after-holds", "5"][..], "--relabel"),
        (&["--move-while-opening"][..], "--relabel"),
        (&["--lenient-events"][..], "--relabel"),
        (
            &["--relabel", "--stop-after-holds", "0"][..],
            "--stop-after-holds",
        ),
    ] {
        let out = bin()
            .args(dagger_args)
            .args(args)
            .arg("--run")
            .arg(&run)
            .arg("--out")
            .arg(tmp.path().join("refused"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(want),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn bad_input_is_refused_with_a_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let out = bin()
        .args(["fit", "--data"])
        .arg(tmp.path().join("nope"))
        .arg("--out")
        .arg(tmp.path().join("r"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("nope"),
        "names the directory"
    );

    let conf = tmp.path().join("bad.json");
    std::fs::write(&conf, "{\"spec\": 3}").unwrap();
    let out = bin()
        .args(["fit", "--data", "x", "--out"])
        .arg(tmp.path().join("r"))
        .arg("--config")
        .arg(&conf)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("bad.json"));

    // Sharing a pre-training needs one: refused before anything is read or written.
    let out = bin()
        .args(["fit", "--data", "x", "--out"])
        .arg(tmp.path().join("r"))
        .args([
            "--encoder-pretrain-steps",
            "0",
            "--pretrained-from",
            "elsewhere",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--pretrained-from") && err.contains("no encoder pre-training"),
        "{err}"
    );
    assert!(!tmp.path().join("r").exists());
    let out = bin()
        .args(["fit", "--data", "x", "--out"])
        .arg(tmp.path().join("r"))
        .arg("--pretrained-on-other-data")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--pretrained-from"),
        "{err}"
    );

    // A chunk of no actions: refused by the spec's check, naming the field, before any data.
    let out = bin()
        .args(["fit", "--data", "x", "--out"])
        .arg(tmp.path().join("r"))
        .args(["--action-chunk", "0"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("action_chunk") && err.contains("1 to 64"),
        "{err}"
    );
    assert!(!tmp.path().join("r").exists());

    let out = bin()
        .args(["eval", "--run"])
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("spec.json"));

    let out = bin()
        .args(["eval", "--families", "juggle", "--run", "x"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}
