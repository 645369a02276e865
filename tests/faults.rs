//! A host that survives its plugins: faults injected into the toy fixtures, each
//! aimed at one episode (vla_only, corridor, initial state 3: the 4th of the
//! plan), so that each test knows which episodes must be kept.

mod common;

use std::collections::BTreeSet;
use std::path::Path;

use common::{repo, run_info, scratch, toy_config, toy_run, Output};

/// The toy experiment cut to six VLA-only episodes of one task.
const SIX_EPISODES: [&str; 3] =
    ["experiment.modes=[\"vla_only\"]", "experiment.tasks=[\"corridor\"]", "experiment.init_states=\"0..6\""];

/// The six episodes with the `extra` settings.
fn run(out: &Path, extra: &[&str]) -> Output {
    toy_run(out, &[], &[&SIX_EPISODES[..], extra].concat())
}

/// The initial states of the episodes in `episodes.jsonl`, and of those with an error.
fn kept(out: &Path) -> (BTreeSet<u64>, BTreeSet<u64>) {
    let text = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap_or_default();
    let records: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let all = records.iter().map(|r| r["init_state"].as_u64().unwrap()).collect();
    let errored =
        records.iter().filter(|r| r["error"].is_string()).map(|r| r["init_state"].as_u64().unwrap()).collect();
    (all, errored)
}

const TARGET: &str = "{ task = \"corridor\", init_state = 3, at = 2 }";
const EPISODE: &str = "episode vla_only task \"corridor\" init state 3 seed 0";

fn assert_names(output: &Output, needles: &[&str]) {
    for needle in needles {
        assert!(output.stderr.contains(needle), "missing {needle:?} in:\n{}", output.stderr);
    }
}

#[test]
fn a_panic_in_a_world_stops_the_run_the_same_way_every_time() {
    let mut kept_sets = Vec::new();
    for attempt in 0..3 {
        let out = scratch(&format!("faults-panic-{attempt}"));
        let result = run(&out, &["experiment.workers=2", &format!("world.config.panic_at_step={TARGET}")]);
        assert_eq!(result.code, 1, "{}", result.stderr);
        assert_names(
            &result,
            &[
                EPISODE,
                "plugin vlaps-plugin-toy-world",
                "method `step`",
                "panicked: injected panic at step 2",
                // Initial state 3 of the six planned, none finished before.
                "the run stopped at episode 4 of the 6 it had left to run (vla_only corridor#3 seed 0)",
                "the same command resumes it",
            ],
        );
        assert!(!out.join("summary.json").exists(), "a stopped run writes no summary");
        kept_sets.push(kept(&out).0);
    }
    // Every episode before the failed one is kept, none after it, whatever the timing.
    assert_eq!(kept_sets, vec![BTreeSet::from([0, 1, 2]); 3]);
}

#[test]
fn a_panic_in_a_vla_is_recorded_and_the_run_goes_on_with_continue() {
    let out = scratch("faults-vla-continue");
    let fault = [
        "experiment.on_episode_error=\"continue\"",
        "experiment.workers=2",
        "vla.config.panic_at_call={ task = \"corridor\", init_state = 3, at = 1 }",
    ];
    let result = run(&out, &fault);
    assert_eq!(result.code, 1, "{}", result.stderr);
    assert_names(&result, &["1 episodes ended with a plugin error"]);
    assert_eq!(kept(&out), (BTreeSet::from([0, 1, 2, 3, 4, 5]), BTreeSet::from([3])));
    let records = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let failed: serde_json::Value = records
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .find(|r| r["error"].is_string())
        .unwrap();
    let error = failed["error"].as_str().unwrap();
    for needle in [EPISODE, "plugin vlaps-plugin-toy-vla", "method `predict`", "panicked: injected panic at call 1"] {
        assert!(error.contains(needle), "missing {needle:?} in {error}");
    }
    let summary = common::summary(&out);
    assert_eq!(summary["modes"]["vla_only"]["episodes"], 5, "{summary}");
    assert_eq!(summary["modes"]["vla_only"]["errors"], 1, "{summary}");
    // A resumed run tries the errored episode again (here it fails the same way).
    let again = run(&out, &fault);
    assert_eq!(again.code, 1);
    let lines = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap().lines().count();
    assert_eq!(lines, 7, "only the errored episode ran again");
}

#[test]
fn with_thread_isolation_a_plugin_that_aborts_the_process_loses_no_finished_episode() {
    let out = scratch("faults-abort");
    let sets =
        ["experiment.isolation=\"thread\"", "experiment.workers=1", &format!("world.config.abort_at_step={TARGET}")];
    let result = run(&out, &sets);
    assert!(![0, 1, 2].contains(&result.code), "the abort ends the process by signal: {}", result.code);
    assert_names(&result, &["injected abort at step 2 of task corridor initial state 3"]);
    assert_eq!(kept(&out).0, BTreeSet::from([0, 1, 2]));
}

#[test]
fn with_thread_isolation_a_hung_plugin_is_abandoned_after_its_timeout() {
    let out = scratch("faults-hang-world");
    let hang = ["experiment.workers=2", "world.timeout_s=1", &format!("world.config.hang_at_step={TARGET}")];
    let result = run(&out, &[&["experiment.isolation=\"thread\""][..], &hang].concat());
    assert_eq!(result.code, 1, "{}", result.stderr);
    assert_names(
        &result,
        &[EPISODE, "plugin vlaps-plugin-toy-world", "method `step`", "no answer within 1 s ([world] timeout_s)"],
    );
    assert_eq!(kept(&out).0, BTreeSet::from([0, 1, 2]));

    // With continue, the hung episode is recorded and a new worker takes its place.
    let out = scratch("faults-hang-vla");
    let hang = [
        "experiment.isolation=\"thread\"",
        "experiment.workers=1",
        "experiment.on_episode_error=\"continue\"",
        "vla.timeout_s=1",
        "vla.config.hang_at_call={ task = \"corridor\", init_state = 3, at = 0 }",
    ];
    let result = run(&out, &hang);
    assert_eq!(result.code, 1, "{}", result.stderr);
    assert_eq!(kept(&out), (BTreeSet::from([0, 1, 2, 3, 4, 5]), BTreeSet::from([3])));
    assert!(std::fs::read_to_string(out.join("episodes.jsonl"))
        .unwrap()
        .contains("method `predict`: no answer within 1 s"));
}

#[test]
fn resuming_with_a_changed_plugin_library_is_refused() {
    let out = scratch("faults-changed-plugin");
    let library = out.join("libmy_vla.so");
    // Built by this test run's profile, beside the host binary.
    let profile = Path::new(env!("CARGO_BIN_EXE_vlaps-host")).parent().unwrap().to_path_buf();
    let built = ["libvlaps_plugin_toy_vla.so", "deps/libvlaps_plugin_toy_vla.so"]
        .iter()
        .map(|p| profile.join(p))
        .filter(|p| p.exists())
        .max_by_key(|p| p.metadata().unwrap().modified().unwrap())
        .expect("toy-vla is built");
    std::fs::copy(built, &library).unwrap();
    let plugin = format!("vla.plugin={}", library.display());
    let first = run(&out.join("run"), &[&plugin]);
    assert_eq!(first.code, 0, "{}", first.stderr);
    let run_json = run_info(&out.join("run"));
    let sha = run_json["variants"][0]["plugins"][1]["sha256"].as_str().unwrap().to_string();
    assert_eq!(sha.len(), 64);

    // The same version, rebuilt with other bytes.
    let mut bytes = std::fs::read(&library).unwrap();
    bytes.extend_from_slice(b"rebuilt");
    std::fs::write(&library, bytes).unwrap();
    let refused = run(&out.join("run"), &[&plugin]);
    assert_eq!(refused.code, 2, "{}", refused.stderr);
    assert_names(
        &refused,
        &["plugin vlaps-plugin-toy-vla", "changed since this run started", &sha[..12], "--allow-changed-plugins"],
    );
    let allowed = common::run(
        &toy_config(),
        &out.join("run"),
        &["--allow-changed-plugins"],
        &[&SIX_EPISODES[..], &[&plugin]].concat(),
    );
    assert_eq!(allowed.code, 0, "{}", allowed.stderr);
    assert_names(&allowed, &["warning: resuming with a changed plugin vlaps-plugin-toy-vla", "resuming: 6 of 6"]);
}

#[test]
fn resuming_with_a_changed_chunk_library_is_refused() {
    let out = scratch("faults-changed-library");
    let library = out.join("library.npy");
    std::fs::copy(repo().join("configs/toy/library.npy"), &library).unwrap();
    let sets = [
        "experiment.modes=[\"vlaps\"]".to_string(),
        "experiment.tasks=[\"corridor\"]".into(),
        "experiment.init_states=[0]".into(),
        format!("library.path=\"{}\"", library.display()),
    ];
    let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
    let first = toy_run(&out.join("run"), &[], &sets);
    assert_eq!(first.code, 0, "{}", first.stderr);
    let run_json = run_info(&out.join("run"));
    let sha = run_json["variants"][0]["library"]["sha256"].as_str().unwrap().to_string();
    assert_eq!(sha.len(), 64);

    // One prototype moved by a low mantissa bit: still a valid library.
    let mut bytes = std::fs::read(&library).unwrap();
    let at = bytes.len() - 4;
    bytes[at] ^= 1;
    std::fs::write(&library, bytes).unwrap();
    let refused = toy_run(&out.join("run"), &["--allow-changed-plugins"], &sets);
    assert_eq!(refused.code, 2, "{}", refused.stderr);
    assert_names(
        &refused,
        &["the chunk library", "library.npy", "changed since this run started", &sha[..12], "another --out"],
    );
}

#[test]
fn resuming_with_a_changed_vla_model_is_refused() {
    let out = scratch("faults-changed-model");
    let trained = repo().join("configs/panda/policy/step_500");
    for file in ["policy.pt", "policy.json"] {
        std::fs::copy(trained.join(file), out.join(file)).unwrap();
    }
    let config = repo().join("configs/panda.toml").display().to_string();
    let model = format!("vla.config.model=\"{}\"", out.join("policy.pt").display());
    let sets = ["experiment.modes=[\"vla_only\"]", "experiment.init_states=[0]", "episode.max_steps=8", &model];
    let run_model = || common::run(&config, &out.join("run"), &["--quiet"], &sets);
    let first = run_model();
    assert_eq!(first.code, 0, "{}", first.stderr);
    let run_json = run_info(&out.join("run"));
    let digest = run_json["variants"][0]["vla_digest"].as_str().unwrap().to_string();
    assert_eq!(digest.len(), 64);

    // The same weights under another contract (here only its formatting).
    let contract = out.join("policy.json");
    let text = std::fs::read_to_string(&contract).unwrap();
    std::fs::write(&contract, text + "\n").unwrap();
    let refused = run_model();
    assert_eq!(refused.code, 2, "{}", refused.stderr);
    assert_names(
        &refused,
        &["the model of [vla] (vlaps-plugin-torchscript)", "changed since this run started", &digest[..12]],
    );
}

/// Starts the experiment `config` with `sets` and returns once `episodes`
/// of it have been written.
fn started(config: &str, out: &Path, sets: &[&str], episodes: usize) -> std::process::Child {
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_vlaps-host"));
    command.args(["--config", config, "--out", out.to_str().unwrap(), "--quiet"]);
    for set in sets {
        command.args(["--set", set]);
    }
    let child = command.current_dir(repo()).stderr(std::process::Stdio::piped()).spawn().unwrap();
    let written = out.join("episodes.jsonl");
    let start = std::time::Instant::now();
    while std::fs::read_to_string(&written).map_or(true, |t| t.lines().count() < episodes) {
        assert!(start.elapsed().as_secs() < 60, "{episodes} episodes did not finish within 60 s");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child
}

/// Twenty VLA-only episodes one at a time, each long enough to act on mid-run.
const SLOW_VLA_ONLY: [&str; 4] = [
    "experiment.workers=1",
    "experiment.modes=[\"vla_only\"]",
    "experiment.init_states=\"0..20\"",
    // About 0.5 s an episode, 40 of them: the run outlasts a second host's
    // and a check's start on a loaded machine.
    "vla.config.latency={ per_call_ms = 80.0 }",
];

/// Runs the toy experiment with `sets`, sends `signal` once `episodes` have
/// been written, and returns what the host did then.
fn signalled_after(config: &str, out: &Path, sets: &[&str], episodes: usize, signal: &str) -> std::process::Output {
    let child = started(config, out, sets, episodes);
    assert!(std::process::Command::new("kill").args([signal, &child.id().to_string()]).status().unwrap().success());
    child.wait_with_output().unwrap()
}

#[test]
fn episodes_finished_after_their_file_was_replaced_land_in_the_new_file() {
    // What `git stash` or `git checkout` of committed results does to a
    // running experiment's episodes.jsonl: the same lines, in a new file.
    let out = scratch("faults-replaced");
    let sets = SLOW_VLA_ONLY;
    let child = started(&toy_config(), &out, &sets, 2);
    let (path, copy) = (out.join("episodes.jsonl"), out.join("episodes.jsonl.copy"));
    std::fs::copy(&path, &copy).unwrap();
    std::fs::rename(&copy, &path).unwrap();
    let output = child.wait_with_output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let lines = std::fs::read_to_string(&path).unwrap().lines().count();
    let planned = common::summary(&out)["modes"]["vla_only"]["episodes"].as_u64().unwrap() as usize;
    assert_eq!(lines, planned, "episodes written after the file was replaced were lost");
}

#[test]
fn a_second_host_on_a_running_output_directory_is_refused() {
    let out = scratch("faults-second-host");
    let sets = SLOW_VLA_ONLY;
    let first = started(&toy_config(), &out, &sets, 1);
    let holder = format!("pid {}", first.id());
    let second = common::run(&toy_config(), &out, &["--quiet"], &sets);
    assert_eq!(second.code, 2, "{}", second.stderr);
    let refusal = format!("{} is in use by another vlaps-host ({holder} on ", out.display());
    assert_names(&second, &[&refusal, "); wait for it to end, or stop it and run this command again to resume"]);
    let (config, out_arg) = (toy_config(), out.display().to_string());
    let mut check_args = vec!["check", "--config", &config, "--out", &out_arg];
    sets.iter().for_each(|set| check_args.extend(["--set", set]));
    let check = common::host(&check_args);
    assert!(check.stdout.contains(&format!("a host is running on it now ({holder}")), "{}", check.stdout);

    let output = first.wait_with_output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let lines = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap().lines().count();
    let planned = common::summary(&out)["modes"]["vla_only"]["episodes"].as_u64().unwrap() as usize;
    assert_eq!(lines, planned, "the refused host wrote episodes");
    // The lock goes with its process: the directory is free again.
    let again = common::run(&toy_config(), &out, &["--quiet"], &sets);
    assert_eq!(again.code, 0, "{}", again.stderr);
}

#[test]
fn an_interrupted_run_of_native_plugins_exits_130_while_a_worker_is_inside_them() {
    // libtorch and MuJoCo: a normal exit would run their C++ static
    // destructors while the other worker is still stepping or predicting.
    let out = scratch("faults-interrupt-native");
    let config = repo().join("configs/panda.toml").display().to_string();
    let sets =
        ["experiment.isolation=\"thread\"", "experiment.modes=[\"vla_only\"]", "experiment.init_states=\"0..50\""];
    let output = signalled_after(&config, &out, &sets, 2, "-TERM");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("finished episodes are kept"), "{stderr}");
}

#[test]
fn an_interrupted_run_exits_130_and_keeps_its_episodes() {
    let out = scratch("faults-interrupt");
    // The VLA hangs in the 6th episode, so the run is surely still going when interrupted.
    let sets = [
        "experiment.workers=1",
        "experiment.modes=[\"vla_only\"]",
        "experiment.tasks=[\"corridor\"]",
        "vla.config.hang_at_call={ task = \"corridor\", init_state = 5, at = 0 }",
    ];
    let output = signalled_after(&toy_config(), &out, &sets, 5, "-INT");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(130), "{stderr}");
    assert!(
        stderr.contains("interrupted: 5 finished episodes are kept")
            && stderr.contains("the same command resumes the run"),
        "{stderr}"
    );
    assert_eq!(kept(&out).0, BTreeSet::from([0, 1, 2, 3, 4]));
}

#[test]
fn a_run_terminated_between_episodes_is_interrupted_not_finished() {
    // As Slurm stops a task it requeues: SIGTERM while every call returns in
    // time. The worker stops after its episode, maybe before the supervisor
    // looks; either way the run is incomplete, so it must say so (exit 130)
    // and write no summary.
    let out = scratch("faults-terminate");
    let sets = [
        "experiment.workers=1",
        "experiment.modes=[\"vla_only\"]",
        "experiment.init_states=\"0..20\"",
        "vla.config.latency={ per_call_ms = 15.0 }",
    ];
    let output = signalled_after(&toy_config(), &out, &sets, 3, "-TERM");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(130), "{stderr}");
    assert!(!out.join("summary.json").exists(), "an interrupted run wrote a summary as if it were complete");
    let (kept, _) = kept(&out);
    assert!(kept.len() >= 3 && kept.len() < 40, "{kept:?}");
}

/// The six episodes in worker processes (the default isolation), going on after errors.
const ISOLATED: [&str; 2] = ["experiment.on_episode_error=\"continue\"", "experiment.workers=2"];

/// Checks that the error recorded for the faulted episode names every needle.
fn assert_recorded_error_names(out: &Path, needles: &[&str]) {
    let error = recorded_error(out);
    for needle in needles {
        assert!(error.contains(needle), "missing {needle:?} in {error}");
    }
}

/// The error recorded for the faulted episode, after checking that all six
/// episodes are kept and only it has an error.
fn recorded_error(out: &Path) -> String {
    assert_eq!(kept(out), (BTreeSet::from([0, 1, 2, 3, 4, 5]), BTreeSet::from([3])));
    let text = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    text.lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .find_map(|r| r["error"].as_str().map(str::to_string))
        .unwrap()
}

#[test]
fn with_process_isolation_an_abort_or_a_segfault_ends_only_its_episode() {
    for (fault, signal, said) in [
        ("abort_at_step", "died of signal 6 (SIGABRT", "injected abort at step 2"),
        ("segfault_at_step", "died of signal 11 (SIGSEGV", "injected segmentation fault at step 2"),
    ] {
        let out = scratch(&format!("faults-isolated-{fault}"));
        let result = run(&out, &[&ISOLATED[..], &[&format!("world.config.{fault}={TARGET}")]].concat());
        assert_eq!(result.code, 1, "{}", result.stderr);
        assert_names(&result, &["1 episodes ended with a plugin error"]);
        assert_recorded_error_names(&out, &[EPISODE, "the worker process (pid ", signal, "its last words: ", said]);
    }
    // Under "stop" the crash stops the run as a plugin error does: exit 1, not the signal.
    let out = scratch("faults-isolated-stop");
    let result = run(&out, &[&format!("world.config.abort_at_step={TARGET}")]);
    assert_eq!(result.code, 1, "{}", result.stderr);
    assert_names(&result, &["SIGABRT", "the run stopped at episode 4 of the 6"]);
    assert_eq!(kept(&out).0, BTreeSet::from([0, 1, 2]));
}

#[test]
fn with_process_isolation_a_hung_worker_is_killed_and_the_run_goes_on() {
    let out = scratch("faults-isolated-hang");
    let result =
        run(&out, &[&ISOLATED[..], &["world.timeout_s=1", &format!("world.config.hang_at_step={TARGET}")]].concat());
    assert_eq!(result.code, 1, "{}", result.stderr);
    assert_recorded_error_names(
        &out,
        &[EPISODE, "method `step`", "no answer within 1 s ([world] timeout_s)", "was killed"],
    );
}

#[test]
fn a_worker_over_its_memory_limit_ends_only_its_episode() {
    let out = scratch("faults-isolated-memory");
    let limit = ["experiment.worker_memory_mb=400", &format!("world.config.fill_memory_at_step={TARGET}")];
    let result = run(&out, &[&ISOLATED[..], &limit].concat());
    assert_eq!(result.code, 1, "{}", result.stderr);
    assert_recorded_error_names(&out, &[EPISODE, "SIGABRT", "memory allocation of"]);
}

#[test]
fn retry_crashed_runs_a_crashed_episode_once_more_in_a_fresh_worker() {
    let out = scratch("faults-isolated-retry");
    let retry = ["experiment.retry_crashed=true", &format!("world.config.abort_at_step={TARGET}")];
    let result = run(&out, &[&ISOLATED[..], &retry].concat());
    assert_eq!(result.code, 1, "{}", result.stderr);
    // The fault strikes every time: the second try aborts as the first did.
    assert_eq!(result.stderr.matches("injected abort at step 2").count(), 2, "{}", result.stderr);
    assert!(recorded_error(&out).contains("SIGABRT, an abort); its last words: toy-world: injected abort at step 2"));
    assert!(recorded_error(&out).ends_with("(on the second try as on the first)"));
}

#[test]
fn process_isolation_changes_no_record() {
    let threads = scratch("isolation-threads");
    let processes = scratch("isolation-processes");
    assert_eq!(toy_run(&threads, &[], &["experiment.workers=2", "experiment.isolation=\"thread\""]).code, 0);
    let result = toy_run(&processes, &[], &["experiment.workers=2", "experiment.isolation=\"process\""]);
    assert_eq!(result.code, 0, "{}", result.stderr);
    assert_eq!(common::records(&threads), common::records(&processes));
}

/// The processes whose command line names `dir` (the workers of a run into it).
fn processes_naming(dir: &Path) -> Vec<String> {
    let needle = dir.to_str().unwrap();
    std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|entry| std::fs::read(entry.ok()?.path().join("cmdline")).ok())
        .map(|cmdline| String::from_utf8_lossy(&cmdline).replace('\0', " "))
        .filter(|cmdline| cmdline.contains(needle) && cmdline.contains("worker"))
        .collect()
}

#[test]
fn an_interrupted_run_in_worker_processes_exits_130_and_leaves_no_worker_behind() {
    let out = scratch("faults-interrupt-workers");
    let config = repo().join("configs/panda.toml").display().to_string();
    let sets = ["experiment.modes=[\"vla_only\"]", "experiment.init_states=\"0..50\""];
    let output = signalled_after(&config, &out, &sets, 3, "-INT");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("finished episodes are kept"), "{stderr}");
    // The workers die with the host (PR_SET_PDEATHSIG); give the kernel a moment.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    while !processes_naming(&out).is_empty() && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    assert_eq!(processes_naming(&out), Vec::<String>::new());
}
