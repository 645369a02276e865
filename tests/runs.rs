//! End-to-end runs of `vlaps-host` on the toy fixtures.

mod common;

use common::{host, records, repo, run, run_info, scratch, summary, toy_config};

#[test]
fn toy_experiment_vlaps_beats_vla_only_by_30_points() {
    let out = scratch("toy-default");
    let result = run(&toy_config(), &out, &[], &[]);
    assert_eq!(result.code, 0, "{}", result.stderr);
    let summary = summary(&out);
    let vlaps = &summary["modes"]["vlaps"];
    let vla_only = &summary["modes"]["vla_only"];
    assert_eq!(vlaps["episodes"], 40);
    assert_eq!(vla_only["episodes"], 40);
    let gain = vlaps["success_rate"].as_f64().unwrap() - vla_only["success_rate"].as_f64().unwrap();
    assert!(gain >= 0.30, "VLAPS gains only {:.0} points:\n{}", gain * 100.0, result.stdout);
    // The table is printed, and run.json records what the results depend on.
    assert!(result.stdout.contains("vla_only") && result.stdout.contains("vlaps"), "{}", result.stdout);
    let info = run_info(&out);
    assert!(info["git_revision"].as_str().unwrap().len() >= 7);
    let plugins = info["variants"][0]["plugins"].as_array().unwrap();
    let names: Vec<&str> = plugins.iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        ["vlaps-plugin-toy-world", "vlaps-plugin-toy-vla", "vlaps-plugin-euclidean", "vlaps-plugin-puct-prior"]
    );
    assert!(plugins.iter().all(|p| p["version"] == "0.1.0"));
    assert_eq!(info["variants"][0]["seeds"], serde_json::json!([0]));
    assert_eq!(info["variants"][0]["config"]["search"]["iterations"], 100);
    let tasks: Vec<&str> =
        info["variants"][0]["tasks"].as_array().unwrap().iter().map(|t| t["name"].as_str().unwrap()).collect();
    assert_eq!(tasks, ["corridor", "pit"], "run.json lists the tasks with their digests and defaults");
    // Each record carries the per-episode measurements.
    let first = &records(&out)[0];
    for key in
        ["mode", "task", "init_state", "seed", "success", "steps", "vla_calls", "sim_steps", "nodes", "max_depth"]
    {
        assert!(first.get(key).is_some(), "record lacks {key}: {first}");
    }
    // The limits it ran under: the config's max_steps; the toy tasks have no wait steps.
    assert_eq!(first["limits"], serde_json::json!({ "max_steps": 80, "wait_steps": 0, "wait_action": [0.0, 0.0] }));
}

#[test]
fn same_config_and_seed_give_the_same_results_whatever_the_workers() {
    let small = |out: &std::path::Path, set: &str| {
        let result = run(&toy_config(), out, &[], &["experiment.init_states=\"0..6\"", "search.iterations=40", set]);
        assert_eq!(result.code, 0, "{}", result.stderr);
        records(out)
    };
    let ra = small(&scratch("determinism-a"), "experiment.workers=1");
    assert_eq!(ra.len(), 24);
    assert_eq!(ra, small(&scratch("determinism-b"), "experiment.workers=2"));
    // Another seed changes the episodes.
    let rc = small(&scratch("determinism-c"), "experiment.seeds=[1]");
    let steps = |r: &[serde_json::Value]| r.iter().map(|x| x["steps"].as_u64().unwrap()).collect::<Vec<_>>();
    assert_ne!(steps(&ra), steps(&rc));
}

#[test]
fn an_interrupted_run_resumes_without_losing_or_repeating_episodes() {
    let small = |out: &std::path::Path, iterations: &str| {
        run(&toy_config(), out, &[], &["experiment.init_states=\"0..5\"", &format!("search.iterations={iterations}")])
    };
    let full = scratch("resume-full");
    assert_eq!(small(&full, "40").code, 0);
    let expected = records(&full);
    assert_eq!(expected.len(), 20);

    // Keep the first 7 lines and a torn eighth, as a killed run leaves them.
    let cut = scratch("resume-cut");
    std::fs::copy(full.join("run.json"), cut.join("run.json")).unwrap();
    let text = std::fs::read_to_string(full.join("episodes.jsonl")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let torn = format!("{}\n{}", lines[..7].join("\n"), &lines[7][..lines[7].len() / 2]);
    std::fs::write(cut.join("episodes.jsonl"), torn).unwrap();
    let resumed = small(&cut, "40");
    assert_eq!(resumed.code, 0, "{}", resumed.stderr);
    assert!(resumed.stderr.contains("resuming: 7 of 20"), "{}", resumed.stderr);
    assert_eq!(records(&cut), expected);
    // Every record names the build that wrote it (run.json keeps the first run's).
    let build = run_info(&full)["git_revision"].clone();
    assert!(build.as_str().is_some_and(|b| !b.is_empty()), "{build}");
    assert!(expected.iter().all(|r| r["git_revision"] == build), "{:?}", expected[0]);

    // A different experiment in the same directory is refused, not mixed in.
    let refused = small(&cut, "41");
    assert_ne!(refused.code, 0);
    assert!(refused.stderr.contains("different experiment"), "{}", refused.stderr);
    // Also when run.json is gone: the records themselves say whose they are.
    std::fs::remove_file(cut.join("run.json")).unwrap();
    let refused = small(&cut, "41");
    assert_eq!(refused.code, 2, "{}", refused.stderr);
    // (the 10 VLAPS episodes: the search settings do not enter a VLA-only episode)
    assert!(refused.stderr.contains("10 of its records belong to another experiment"), "{}", refused.stderr);
    // And when it cannot be read: an unreadable run.json is not a missing one.
    std::fs::write(cut.join("run.json"), "{ torn").unwrap();
    let refused = small(&cut, "40");
    assert_eq!(refused.code, 2, "{}", refused.stderr);
    assert!(refused.stderr.contains("run.json is not valid JSON"), "{}", refused.stderr);
}

#[test]
fn rounds_play_every_cell_at_an_initial_state_before_the_next_and_change_no_result() {
    let small = |out: &std::path::Path, order: &str| {
        let sets = [
            "experiment.init_states=\"0..3\"",
            "search.iterations=20",
            "experiment.workers=1",
            "sweep.\"search.candidates\"=[5, 10]",
            order,
        ];
        let result = run(&toy_config(), out, &[], &sets);
        assert_eq!(result.code, 0, "{}", result.stderr);
    };
    let line_order = |out: &std::path::Path| -> Vec<u64> {
        let text = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
        text.lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["init_state"].as_u64().unwrap())
            .collect()
    };
    let by_variant = scratch("order-variants");
    small(&by_variant, "experiment.order=\"variants\"");
    let in_rounds = scratch("order-rounds");
    small(&in_rounds, "experiment.order=\"rounds\"");
    // Per round: both tasks alone (one episode, shared by the two variants) and with VLAPS in each variant.
    let rounds: Vec<u64> = (0..3).flat_map(|i| [i; 8]).collect();
    assert_eq!(line_order(&in_rounds), rounds);
    assert_ne!(line_order(&by_variant), rounds);
    let expected = records(&by_variant);
    assert_eq!(records(&in_rounds), expected, "fingerprints included: the order is no part of the experiment");

    // A run stopped in one order resumes in the other.
    let cut = scratch("order-switched");
    std::fs::copy(by_variant.join("run.json"), cut.join("run.json")).unwrap();
    let text = std::fs::read_to_string(by_variant.join("episodes.jsonl")).unwrap();
    std::fs::write(cut.join("episodes.jsonl"), text.lines().take(5).collect::<Vec<_>>().join("\n") + "\n").unwrap();
    small(&cut, "experiment.order=\"rounds\"");
    assert_eq!(records(&cut), expected);
}

#[test]
fn a_sweep_runs_every_variant_and_tabulates_them() {
    let out = scratch("sweep");
    let config = out.join("sweep.toml");
    std::fs::write(
        &config,
        format!(
            "extends = \"{}\"\n[experiment]\ninit_states = \"0..4\"\n[search]\niterations = 30\n\
             [sweep]\n\"distance.plugin\" = [\"euclidean\", \"dtw\"]\n\"selection.plugin\" = [\"puct-prior\", \"puct-value\"]\n",
            repo().join("configs/toy.toml").display()
        ),
    )
    .unwrap();
    let result = run(config.to_str().unwrap(), &out.join("run"), &[], &[]);
    assert_eq!(result.code, 0, "{}", result.stderr);
    let summary = summary(&out.join("run"));
    let variants = summary["variants"].as_object().unwrap();
    assert_eq!(variants.len(), 4);
    for name in
        ["distance.plugin=euclidean, selection.plugin=puct-prior", "distance.plugin=dtw, selection.plugin=puct-value"]
    {
        assert_eq!(variants[name]["modes"]["vlaps"]["episodes"], 8, "{name}");
        assert_eq!(variants[name]["modes"]["vla_only"]["episodes"], 8, "{name}");
        assert!(result.stdout.contains(name), "{}", result.stdout);
    }
    // VLA-only does not depend on the swept keys: it ran once and was reused.
    let records = records(&out.join("run"));
    let reused = records.iter().filter(|r| r["mode"] == "vla_only" && r["reused"] == true).count();
    assert_eq!(reused, 3 * 8);
    assert_eq!(summary["modes"]["vlaps"]["episodes"], 32);
}

#[test]
fn an_unstable_simulation_fails_the_episode_and_the_run_goes_on() {
    let out = scratch("unstable");
    let result = run(&toy_config(), &out, &[], &["experiment.init_states=[0, 1]", "world.config.unstable_at_step=6"]);
    assert_eq!(result.code, 0, "{}", result.stderr);
    let records = records(&out);
    assert_eq!(records.len(), 8);
    for r in &records {
        assert_eq!(r["success"], false);
        assert!(r["failure"].as_str().unwrap().contains("unstable"), "{r}");
    }
}

#[test]
fn check_validates_without_running() {
    let result = host(&["check", "--config", &toy_config()]);
    assert_eq!(result.code, 0, "{}", result.stderr);
    assert!(result.stdout.contains("ok: 1 variant(s), 80 episodes"), "{}", result.stdout);
    assert!(result.stdout.contains("world-model vlaps-plugin-toy-world 0.1.0"), "{}", result.stdout);
}

#[test]
fn check_on_a_run_directory_says_what_a_resume_would_run_and_changes_nothing() {
    let out = scratch("check-progress");
    let done = run(&toy_config(), &out, &["--quiet"], &["experiment.init_states=[0, 1]"]);
    assert_eq!(done.code, 0, "{}", done.stderr);
    let successes = |mode: &str| records(&out).iter().filter(|r| r["mode"] == mode && r["success"] == true).count();
    let (alone, vlaps) = (successes("vla_only"), successes("vlaps"));
    // A line being written by a run that is still going: check must leave it.
    let path = out.join("episodes.jsonl");
    let mut text = std::fs::read_to_string(&path).unwrap();
    text.push_str("{\"key\": \"half a rec");
    std::fs::write(&path, &text).unwrap();

    let out_arg = out.to_str().unwrap();
    let sets = ["--set", "experiment.init_states=[0, 1, 2]"];
    let result = host(&[&["check", "--config", &toy_config(), "--out", out_arg][..], &sets].concat());
    assert_eq!(result.code, 0, "{}", result.stderr);
    assert!(result.stdout.contains("8 of 12 planned episodes finished"), "{}", result.stdout);
    assert!(result.stdout.contains("resumes with the other 4"), "{}", result.stdout);
    // Per mode: variant, mode, finished of planned, success so far, ...
    let row = |mode: &str| -> Vec<String> {
        let line = result.stdout.lines().find(|l| l.split_whitespace().nth(1) == Some(mode)).unwrap_or_default();
        line.split_whitespace().map(String::from).collect()
    };
    for (mode, solved) in [("vla_only", alone), ("vlaps", vlaps)] {
        let expected = ["-", mode, "4/6", &format!("{:.1}%", 25.0 * solved as f64), &format!("({solved}/4)")];
        assert!(row(mode).starts_with(&expected.map(String::from)), "{mode}: {}", result.stdout);
    }
    assert_eq!(std::fs::read_to_string(&path).unwrap(), text, "check changed episodes.jsonl");
    assert!(!result.stdout.contains("In rounds"), "{}", result.stdout);
    // Played in rounds, the first two initial states are complete in every cell.
    let sets = [&sets[..], &["--set", "experiment.order=\"rounds\""]].concat();
    let result = host(&[&["check", "--config", &toy_config(), "--out", out_arg][..], &sets].concat());
    assert!(result.stdout.contains("In rounds: 2 of 3 complete"), "{}", result.stdout);

    // Nothing run yet: no progress to report.
    let empty = scratch("check-no-progress");
    let result = host(&["check", "--config", &toy_config(), "--out", empty.to_str().unwrap()]);
    assert_eq!(result.code, 0, "{}", result.stderr);
    assert!(!result.stdout.contains("planned episodes finished"), "{}", result.stdout);
}

#[test]
fn the_example_plugin_loads_as_a_third_party_distance() {
    let out = scratch("example-plugin");
    let result = run(
        &toy_config(),
        &out,
        &[],
        &[
            "distance.plugin=example-manhattan",
            "distance.config.weights=[1.0, 2.0]",
            "experiment.init_states=[0, 1]",
            "experiment.modes=[\"vlaps\"]",
        ],
    );
    assert_eq!(result.code, 0, "{}", result.stderr);
    let info = run_info(&out);
    assert_eq!(info["variants"][0]["plugins"][2]["name"], "vlaps-plugin-example-manhattan");
    assert_eq!(summary(&out)["modes"]["vlaps"]["episodes"], 4);
}

#[test]
fn the_mujoco_world_and_scripted_policy_run_as_loaded_plugins() {
    let out = scratch("mujoco-scripted");
    let config = repo().join("configs/panda-scripted.toml").display().to_string();
    let result =
        run(&config, &out, &[], &["experiment.init_states=[0, 1]", "search.iterations=5", "episode.max_steps=40"]);
    assert_eq!(result.code, 0, "{}", result.stderr);
    let records = records(&out);
    assert_eq!(records.len(), 4);
    assert!(records.iter().all(|r| r["steps"].as_u64().unwrap() > 0));
    let vlaps = records.iter().find(|r| r["mode"] == "vlaps").unwrap();
    assert!(vlaps["sim_steps"].as_u64().unwrap() > 40, "{vlaps}");
    let info = run_info(&out);
    assert_eq!(info["variants"][0]["plugins"][0]["name"], "vlaps-plugin-mujoco");
}

#[test]
fn a_library_built_from_recorded_successes_drives_vlaps() {
    use vlaps_library::chunks::Source;
    use vlaps_library::cluster::{Method, Metric, Scheme, Settings};

    let dir = scratch("library-from-runs");
    let record = dir.join("record");
    let result = run(
        &toy_config(),
        &record,
        &[],
        &[
            "experiment.modes=[\"vla_only\"]",
            "experiment.save_actions=true",
            "vla.config.noise=0.3",
            "experiment.init_states=\"0..10\"",
        ],
    );
    assert_eq!(result.code, 0, "{}", result.stderr);
    let recorded = records(&record);
    let success = recorded.iter().find(|r| r["success"] == true).expect("some successes to learn from");
    let actions = vlaps_npy::read(&record.join(success["actions_file"].as_str().unwrap())).unwrap();
    assert_eq!(actions.shape, vec![success["steps"].as_u64().unwrap() as usize, 2]);

    let library = dir.join("library.npy");
    let report = vlaps_library::build(&vlaps_library::BuildRequest {
        sources: vec![Source::Episodes { dir: record.clone(), include_failures: false }],
        chunk_len: 4,
        stride: 1,
        synthetic_dim: 2,
        scheme: Scheme::Percentile,
        settings: Settings {
            k: 24,
            metric: Metric::Euclidean,
            method: Method::FasterPam,
            sample: 8000,
            repeats: 1,
            max_iter: 100,
            seed: 0,
        },
        out: library.clone(),
    })
    .unwrap();
    assert!(report.clustering.mean_loss < report.clustering.random_mean_loss);

    let out = dir.join("vlaps");
    let result = run(
        &toy_config(),
        &out,
        &[],
        &[&format!("library.path={}", library.display()), "experiment.init_states=\"10..16\""],
    );
    assert_eq!(result.code, 0, "{}", result.stderr);
    let info = run_info(&out);
    assert_eq!(info["variants"][0]["library"]["chunks"], 24);
    assert_eq!(info["variants"][0]["library"]["normalization"]["scheme"], "bounds");
    let summary = summary(&out);
    assert!(
        summary["modes"]["vlaps"]["success_rate"].as_f64().unwrap()
            > summary["modes"]["vla_only"]["success_rate"].as_f64().unwrap(),
        "{summary}"
    );
}

#[test]
fn the_panda_experiment_runs_the_trained_torchscript_policy() {
    let out = scratch("panda-torchscript");
    let config = repo().join("configs/panda.toml").display().to_string();
    let result =
        run(&config, &out, &[], &["experiment.init_states=[0]", "search.iterations=4", "episode.max_steps=24"]);
    assert_eq!(result.code, 0, "{}", result.stderr);
    let info = run_info(&out);
    assert_eq!(info["variants"][0]["plugins"][1]["name"], "vlaps-plugin-torchscript");
    let summary = summary(&out);
    // The host's cache answers the observations the search sees again (the root's,
    // for one): the VLA computes fewer chunks than it is asked for.
    let vlaps = &summary["modes"]["vlaps"];
    let (asked, computed) = (vlaps["mean_vla_chunks"].as_f64().unwrap(), vlaps["mean_vla_computed"].as_f64().unwrap());
    assert!(computed > 0.0 && computed < asked, "{summary}");
    // What it computed is what reached it, in batches (one episode: means are totals).
    let batches = vlaps["mean_profile"]["vla_batch_sizes"].as_array().unwrap();
    assert_eq!(
        computed,
        batches.iter().map(|b| b[0].as_u64().unwrap() * b[1].as_u64().unwrap()).sum::<u64>() as f64,
        "{summary}"
    );
}

#[test]
fn replay_steps_the_world_alone_and_reports_every_step() {
    let dir = scratch("replay");
    let actions = dir.join("right.npy");
    let rows = 12;
    let values: Vec<f64> = (0..rows).flat_map(|_| [1.0, 0.0]).collect();
    vlaps_npy::write(&actions, &[rows, 2], &values, vlaps_npy::Dtype::F32).unwrap();
    let trace = |name: &str| {
        let out = dir.join(name);
        let args = ["replay", "--config", &toy_config(), "--task", "corridor", "--init-state", "3"];
        let result =
            host(&[&args[..], &["--actions", actions.to_str().unwrap(), "--out", out.to_str().unwrap()]].concat());
        assert_eq!(result.code, 0, "{}", result.stderr);
        assert!(result.stdout.contains(&format!("{rows} steps")), "{}", result.stdout);
        std::fs::read_to_string(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .collect::<Vec<_>>()
    };
    let lines = trace("a.jsonl");
    assert_eq!(lines.len(), rows + 1, "the reset state, then one line per action");
    let x = |line: &serde_json::Value| line["vectors"]["agent_pos"][0].as_f64().unwrap();
    assert!(lines.windows(2).all(|w| x(&w[1]) >= x(&w[0])), "pushing right never moves left");
    assert!(x(&lines[rows]) > x(&lines[0]), "the point moved");
    assert!(lines.iter().enumerate().all(|(i, l)| l["step"] == i), "steps are numbered from the reset");
    // Same actions, same trace (timings aside).
    let again = trace("b.jsonl");
    let strip = |l: &serde_json::Value| (l["vectors"].clone(), l["success"].clone());
    assert!(lines.iter().zip(&again).all(|(a, b)| strip(a) == strip(b)));

    let wrong = dir.join("wrong.npy");
    vlaps_npy::write(&wrong, &[2, 3], &[0.0; 6], vlaps_npy::Dtype::F32).unwrap();
    let out = dir.join("c.jsonl");
    let result = host(&[
        "replay",
        "--config",
        &toy_config(),
        "--actions",
        wrong.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(result.code, 2, "bad input");
    assert!(result.stderr.contains("wrong.npy") && result.stderr.contains("shape (T, 2)"), "{}", result.stderr);
    let result = host(&[
        "replay",
        "--config",
        &toy_config(),
        "--actions",
        actions.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--init-state",
        "999",
    ]);
    assert_eq!(result.code, 2, "{}", result.stderr);
    assert!(result.stderr.contains("--init-state 999"), "{}", result.stderr);

    // Rendered images are written per step when asked for.
    let images = dir.join("images");
    let args = [
        "replay",
        "--config",
        &toy_config(),
        "--task",
        "corridor",
        "--cameras",
        "top",
        "--images",
        images.to_str().unwrap(),
    ];
    let result = host(&[&args[..], &["--actions", actions.to_str().unwrap(), "--out", out.to_str().unwrap()]].concat());
    assert_eq!(result.code, 0, "{}", result.stderr);
    let first = vlaps_npy::read(&images.join("0_top.npy")).unwrap();
    assert_eq!(first.shape, [32, 32, 3]);
    assert!(images.join(format!("{rows}_top.npy")).is_file());
}

#[test]
fn a_closed_stderr_does_not_stop_the_run() {
    // As `vlaps-host ... 2>&1 >/dev/null | head -c1` leaves it: the progress
    // lines meet a closed pipe, and a panic there would kill a worker the
    // supervisor still waits for.
    let out = scratch("closed-stderr");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_vlaps-host"))
        .args(["--config", &toy_config(), "--out", out.to_str().unwrap(), "--set", "experiment.init_states=\"0..3\""])
        .current_dir(repo())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stderr.take());
    let started = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > std::time::Duration::from_secs(120) {
            child.kill().unwrap();
            panic!("the run hung with a closed stderr");
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    assert!(status.success(), "{status}");
    assert_eq!(records(&out).len(), 12);
}

#[test]
fn a_terminal_gets_a_bar_with_successes_rate_and_eta_and_a_pipe_gets_a_line_per_episode() {
    // `script` gives the run a pseudo-terminal and copies what it drew to stdout.
    let out = scratch("progress-bar");
    let command = format!(
        "{} --config {} --out {} --set 'experiment.init_states=\"0..3\"'",
        env!("CARGO_BIN_EXE_vlaps-host"),
        toy_config(),
        out.display()
    );
    let terminal = std::process::Command::new("script")
        .args(["-qec", &command, "/dev/null"])
        .current_dir(repo())
        .output()
        .expect("script (util-linux) runs");
    assert!(terminal.status.success(), "{}", String::from_utf8_lossy(&terminal.stderr));
    let drawn = String::from_utf8_lossy(&terminal.stdout);
    assert!(drawn.contains("12/12 episodes"), "{drawn}");
    assert!(drawn.contains("vla_only ") && drawn.contains("vlaps "), "successes per mode: {drawn}");
    assert!(drawn.contains("episodes/h") && drawn.contains("ETA"), "{drawn}");
    assert!(!drawn.contains("[1/12]"), "no line per episode on a terminal: {drawn}");

    let piped = run(&toy_config(), &scratch("progress-lines"), &[], &["experiment.init_states=\"0..3\""]);
    assert_eq!(piped.code, 0, "{}", piped.stderr);
    assert_eq!(
        piped.stderr.lines().filter(|l| l.starts_with('[') && l.contains("/12]")).count(),
        12,
        "{}",
        piped.stderr
    );
    assert!(!piped.stderr.contains("ETA"), "{}", piped.stderr);
}
