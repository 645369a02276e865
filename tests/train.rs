//! `tools/train/train.py --init`: fine-tuning an exported checkpoint on new
//! demonstrations (VLAPS's, mixed with the original ones), with provenance.

mod common;

use std::path::Path;
use std::process::Command;

use common::{host, repo, scratch, toy_config};
use sha2::{Digest, Sha256};

fn python() -> std::path::PathBuf {
    repo().join(".deps/torch-venv/bin/python")
}

fn train(args: &[&str]) {
    let output = Command::new(python()).arg("tools/train/train.py").args(args).current_dir(repo()).output().unwrap();
    assert!(output.status.success(), "train.py {args:?}:\n{}", String::from_utf8_lossy(&output.stderr));
}

fn record(out: &Path, extra: &[&str]) {
    let (config, out) = (toy_config(), out.display().to_string());
    let mut args = vec!["record", "--config", &config, "--out", &out, "--quiet"];
    args.extend_from_slice(extra);
    let output = host(&args);
    assert_eq!(output.code, 0, "{}", output.stderr);
}

#[test]
fn a_fine_tuned_checkpoint_starts_from_its_parent_and_names_its_parent_and_demonstrations() {
    let dir = scratch("train-init");
    let (original, searched) = (dir.join("original.hdf5"), dir.join("vlaps.hdf5"));
    record(&original, &["--set", "experiment.init_states=\"0..6\"", "--set", "vla.config.noise=0.0"]);
    record(&searched, &["--mode", "vlaps", "--set", "experiment.init_states=\"6..12\""]);
    let flags = ["--cameras", "", "--state", "agent_pos,goal_pos", "--chunk-len", "2"];
    let (parent, child) = (dir.join("parent"), dir.join("child"));
    let path = |p: &Path| p.display().to_string();
    train(&[&["--demos", &path(&original), "--out", &path(&parent), "--steps", "30"][..], &flags].concat());
    // One step at learning rate 0: the child is its parent, trained on both files.
    let child_args = ["--demos", &path(&searched), &path(&original), "--init", &path(&parent.join("step_30"))];
    train(&[&child_args[..], &["--out", &path(&child), "--steps", "1", "--lr", "0"], &flags].concat());

    let same = Command::new(python())
        .args([
            "-c",
            "import sys, torch; a, b = (torch.jit.load(p) for p in sys.argv[1:3]); s = torch.randn(7, 4); \
                print(torch.equal(a([], s, ['reach the goal'] * 7), b([], s, ['reach the goal'] * 7)))",
        ])
        .arg(parent.join("step_30/policy.pt"))
        .arg(child.join("step_1/policy.pt"))
        .output()
        .unwrap();
    assert_eq!(String::from_utf8_lossy(&same.stdout).trim(), "True", "{}", String::from_utf8_lossy(&same.stderr));

    let contract: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(child.join("step_1/policy.json")).unwrap()).unwrap();
    let training = &contract["training"];
    let parent_sha = format!("{:x}", Sha256::digest(std::fs::read(parent.join("step_30/policy.pt")).unwrap()));
    assert_eq!(training["init"]["sha256"], parent_sha.as_str(), "{training}");
    assert_eq!(training["init"]["training"]["step"], 30, "the parent's own provenance goes with it");
    let demos: Vec<&str> = training["demos"].as_array().unwrap().iter().map(|d| d["path"].as_str().unwrap()).collect();
    assert_eq!(demos, [path(&searched), path(&original)]);
    assert_eq!(training["git_revision"].as_str().unwrap().len(), 40, "{training}");

    // A checkpoint that reads other inputs is refused by name.
    let wrong = Command::new(python())
        .arg("tools/train/train.py")
        .args([
            "--demos",
            &path(&original),
            "--out",
            &path(&dir.join("wrong")),
            "--init",
            &path(&parent.join("step_30")),
        ])
        .args(["--cameras", "", "--state", "agent_pos", "--chunk-len", "2", "--steps", "1"])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(!wrong.status.success());
    assert!(String::from_utf8_lossy(&wrong.stderr).contains("it reads cameras [], state ['agent_pos', 'goal_pos']"));
}

#[test]
fn the_distillation_loop_teaches_each_round_from_its_own_searches_on_held_out_free_states() {
    let dir = scratch("train-distill");
    let demos = dir.join("original.hdf5");
    record(&demos, &["--set", "experiment.init_states=\"0..10\"", "--set", "vla.config.noise=0.0"]);
    let start = dir.join("start");
    let path = |p: &Path| p.display().to_string();
    train(&[
        "--demos",
        &path(&demos),
        "--out",
        &path(&start),
        "--steps",
        "40",
        "--cameras",
        "",
        "--state",
        "agent_pos,goal_pos",
        "--chunk-len",
        "4",
    ]);
    // The toy experiment with the trained TorchScript policy (the loop names its checkpoint).
    let config = dir.join("distill-toy.toml");
    std::fs::write(
        &config,
        format!("extends = \"{}\"\n[vla]\nplugin = \"torchscript\"\n[vla.config]\nmodel = \"none\"\n", toy_config()),
    )
    .unwrap();
    let out = dir.join("distill");
    let distill = || {
        Command::new(repo().join("tools/libero/distill"))
            .args(["toy", "1"])
            .env("DISTILL_CONFIG", &config)
            .env("DISTILL_START", start.join("step_40"))
            .env("DISTILL_OUT", &out)
            .env("DISTILL_TRAIN_STATES", "10..16")
            .env("DISTILL_EVAL_STATES", "0..4")
            .env("DISTILL_ORIGINAL", &demos)
            .env("DISTILL_STEPS", "20")
            .env("VLAPS_BIN", Path::new(env!("CARGO_BIN_EXE_vlaps-host")).parent().unwrap())
            .output()
            .unwrap()
    };
    let loop_ = distill();
    assert!(loop_.status.success(), "{}", String::from_utf8_lossy(&loop_.stderr));

    // Round 1 was fine-tuned from round 0 on round 0's searches and the original demonstrations.
    let contract: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("round_1/policy.json")).unwrap()).unwrap();
    let round_0 = format!("{:x}", Sha256::digest(std::fs::read(out.join("round_0/policy.pt")).unwrap()));
    assert_eq!(contract["training"]["init"]["sha256"], round_0.as_str());
    let taught: Vec<&str> =
        contract["training"]["demos"].as_array().unwrap().iter().map(|d| d["path"].as_str().unwrap()).collect();
    assert_eq!(taught, [path(&out.join("round_0/searched.hdf5")), path(&demos)]);
    // The searches that teach and the evaluations never share an initial state.
    let played = |run: &str| -> String {
        let info = common::run_info(&out.join(run));
        info["variants"][0]["config"]["experiment"]["init_states"].as_str().unwrap().to_string()
    };
    assert_eq!(played("round_0/search"), "10..16");
    assert_eq!((played("round_0/eval"), played("round_1/eval")), ("0..4".into(), "0..4".into()));
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert_eq!(table.lines().count(), 4, "a header, its rule and rounds 0 and 1:\n{table}");
    // The same command again finds every step done.
    let again = distill();
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
    assert!(!String::from_utf8_lossy(&again.stdout).contains("fine-tuning"), "a finished round ran again");
}
