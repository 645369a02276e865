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
    let (demos, start) = toy_policy(&dir);
    let path = |p: &Path| p.display().to_string();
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
            .env("DISTILL_START", &start)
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

/// A toy policy trained for 40 steps on expert demonstrations of initial states 0-9.
fn toy_policy(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let demos = dir.join("original.hdf5");
    record(&demos, &["--set", "experiment.init_states=\"0..10\"", "--set", "vla.config.noise=0.0"]);
    let start = dir.join("start");
    let path = |p: &Path| p.display().to_string();
    train(
        &[
            &["--demos", &path(&demos), "--out", &path(&start), "--steps", "40", "--cameras", ""][..],
            &["--state", "agent_pos,goal_pos", "--chunk-len", "4"],
        ]
        .concat(),
    );
    (demos, start.join("step_40"))
}

#[test]
fn a_value_learned_from_dumped_trees_values_leaves_without_rollouts_and_leaves_the_chunks_alone() {
    let dir = scratch("train-value");
    let (_, policy) = toy_policy(&dir);
    let config = dir.join("toy-torchscript.toml");
    let write_config = |model: &Path| {
        let text = format!(
            "extends = \"{}\"\n[experiment]\nworkers = 1\n[vla]\nplugin = \"torchscript\"\n[vla.config]\nmodel = \"{}\"\n",
            toy_config(),
            model.join("policy.pt").display()
        );
        std::fs::write(&config, text).unwrap();
    };
    let run = |out: &Path, sets: &[&str]| {
        let output = common::run(&config.display().to_string(), out, &["--quiet"], sets);
        assert_eq!(output.code, 0, "{}", output.stderr);
        common::records(out)
    };
    write_config(&policy);
    let searched = dir.join("searched");
    let small = ["search.iterations=20", "experiment.modes=[\"vlaps\"]"];
    run(
        &searched,
        &[
            &small[..],
            &["experiment.init_states=\"10..13\"", "search.dump_trees=\"all\"", "search.stop_on_success=false"],
        ]
        .concat(),
    );

    // And the noisy toy policy's own episodes, failures kept.
    let episodes = dir.join("episodes.hdf5");
    record(&episodes, &["--all", "--set", "experiment.init_states=\"13..16\""]);

    let valued = dir.join("valued");
    let output = Command::new(python())
        .arg("tools/train/train_value.py")
        .args(["--trees", &searched.display().to_string(), "--episodes", &episodes.display().to_string()])
        .args(["--policy", &policy.display().to_string()])
        .args(["--out", &valued.display().to_string(), "--steps", "200"])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let contract: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(valued.join("policy.json")).unwrap()).unwrap();
    assert_eq!(contract["value"], true);
    let parent_sha = format!("{:x}", Sha256::digest(std::fs::read(policy.join("policy.pt")).unwrap()));
    assert_eq!(contract["training"]["policy"]["sha256"], parent_sha.as_str());
    assert_eq!(contract["training"]["value"]["trees"][0], searched.display().to_string().as_str());
    let value = &contract["training"]["value"];
    assert!(value["fit"]["train"]["samples"].as_u64().unwrap() > 50, "{contract}");
    let trees =
        std::fs::read_dir(searched.join("trees")).unwrap().flat_map(|d| std::fs::read_dir(d.unwrap().path()).unwrap());
    assert_eq!(value["files"].as_u64().unwrap() as usize, trees.count() + 1, "every tree file and the episodes");
    assert_eq!(value["episodes"][0]["path"], episodes.display().to_string().as_str());

    // The policy alone acts exactly as before; only the VLA's digest differs.
    let evaluation = ["experiment.init_states=\"0..4\""];
    let alone = |out: &Path| {
        let mut records = run(out, &[&evaluation[..], &["experiment.modes=[\"vla_only\"]"]].concat());
        let acted = ["key", "success", "steps", "decisions", "failure"];
        records.iter_mut().for_each(|r| r.as_object_mut().unwrap().retain(|k, _| acted.contains(&k.as_str())));
        records
    };
    let before = alone(&dir.join("alone-before"));
    write_config(&valued);
    assert_eq!(alone(&dir.join("alone-after")), before);

    // Model leaves: values asked for, and nothing simulated but the tree's
    // edges, one chunk of 4 steps per iteration at most.
    let model = run(&dir.join("model"), &[&small[..], &evaluation, &["search.leaf_value=\"model\""]].concat());
    for r in &model {
        assert!(r["value_calls"].as_u64().unwrap() > 0, "{r}");
        assert!(r["sim_steps"].as_u64().unwrap() <= 4 * r["iterations"].as_u64().unwrap(), "{r}");
    }
    let rollouts = run(&dir.join("rollouts"), &[&small[..], &evaluation].concat());
    assert!(rollouts.iter().all(|r| r.get("value_calls").is_none()));

    // The same search with a policy that has no value is refused before it starts.
    write_config(&policy);
    let output = common::run(
        &config.display().to_string(),
        &dir.join("refused"),
        &["--quiet"],
        &[&small[..], &["search.leaf_value=\"mixed\""]].concat(),
    );
    assert_ne!(output.code, 0);
    assert!(
        output.stderr.contains("search.leaf_value = \"mixed\"") && output.stderr.contains("has none"),
        "{}",
        output.stderr
    );
}
