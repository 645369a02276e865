//! `vlaps-host record`: demonstrations as robomimic-style HDF5, with DART's
//! execution noise (the executed action is perturbed, the recorded one is not).

mod common;

use std::path::Path;

use common::{host, scratch, toy_config};

/// Records the toy VLA without its own noise on corridor #0 and #1, with `extra` flags.
fn record(out: &Path, extra: &[&str]) -> common::Output {
    let (config, out) = (toy_config(), out.display().to_string());
    let mut args = vec!["record", "--config", &config, "--out", &out, "--all", "--quiet"];
    args.extend_from_slice(extra);
    args.extend([
        "--set",
        "vla.config.noise=0.0",
        "--set",
        "experiment.tasks=[\"corridor\"]",
        "--set",
        "experiment.init_states=[0, 1]",
    ]);
    host(&args)
}

/// (actions, agent_pos) of every demonstration, flattened.
fn demos(path: &Path) -> Vec<(Vec<f32>, Vec<f32>)> {
    let file = hdf5::File::open(path).unwrap();
    let data = file.group("data").unwrap();
    let mut names = data.member_names().unwrap();
    names.sort();
    names
        .iter()
        .map(|name| {
            let demo = data.group(name).unwrap();
            let actions = demo.dataset("actions").unwrap().read_raw::<f32>().unwrap();
            let positions = demo.dataset("obs/agent_pos").unwrap().read_raw::<f32>().unwrap();
            (actions, positions)
        })
        .collect()
}

#[test]
fn execution_noise_perturbs_the_trajectory_but_not_the_recorded_actions() {
    let dir = scratch("record-dart");
    let (clean, noisy) = (dir.join("clean.hdf5"), dir.join("noisy.hdf5"));
    let output = record(&clean, &[]);
    assert_eq!(output.code, 0, "{}", output.stderr);
    let output = record(&noisy, &["--execution-noise", "0.5"]);
    assert_eq!(output.code, 0, "{}", output.stderr);

    let (clean, noisy_demos) = (demos(&clean), demos(&noisy));
    assert_eq!(clean.len(), 2);
    assert_eq!(noisy_demos.len(), 2);
    for ((clean_actions, clean_path), (noisy_actions, noisy_path)) in clean.iter().zip(&noisy_demos) {
        // Same start, then the noise moves the agent elsewhere.
        assert_eq!(clean_path[..2], noisy_path[..2]);
        let n = clean_path.len().min(noisy_path.len());
        assert_ne!(clean_path[..n], noisy_path[..n], "the noise did not change the trajectory");
        // The toy VLA without its own noise heads for the goal at unit speed:
        // every recorded action is a unit vector, noisy execution or not.
        for actions in [clean_actions, noisy_actions] {
            for action in actions.chunks(2) {
                let norm = (action[0].powi(2) + action[1].powi(2)).sqrt();
                assert!((norm - 1.0).abs() < 1e-4, "a recorded action is not the VLA's own: {action:?}");
            }
        }
    }
    let file = hdf5::File::open(&noisy).unwrap();
    let attr: hdf5::types::VarLenUnicode =
        file.group("data").unwrap().attr("execution_noise").unwrap().read_scalar().unwrap();
    assert_eq!(attr.as_str(), "sigma 0.5 on action dimensions 0..2");
}

#[test]
fn noise_on_dimensions_the_actions_lack_is_refused() {
    let dir = scratch("record-dart-dims");
    let output = record(&dir.join("demos.hdf5"), &["--execution-noise", "0.1", "--noise-dims", "0..3"]);
    assert_eq!(output.code, 2, "{}", output.stderr);
    assert!(output.stderr.contains("--noise-dims 0..3") && output.stderr.contains("2 dimensions"), "{}", output.stderr);
    let output = record(&dir.join("demos.hdf5"), &["--noise-dims", "0..1"]);
    assert_eq!(output.code, 2, "{}", output.stderr);
    assert!(output.stderr.contains("--noise-dims needs --execution-noise"), "{}", output.stderr);
    assert!(!Path::new(&dir.join("demos.hdf5")).exists(), "a refused recording wrote a file");
}

#[test]
fn vlaps_demonstrations_are_the_executed_actions_of_the_runs_successes_with_their_provenance() {
    let dir = scratch("record-vlaps");
    let (config, demos_path) = (toy_config(), dir.join("vlaps.hdf5"));
    // A search of one iteration from a noisy policy: it solves most episodes, not all.
    let settings = ["experiment.init_states=\"0..6\"", "vla.config.noise=0.6", "search.iterations=1"];
    let sets: Vec<&str> = settings.iter().flat_map(|s| ["--set", s]).collect();
    let mut args = vec!["record", "--config", &config, "--mode", "vlaps", "--quiet"];
    let out = demos_path.display().to_string();
    args.extend(["--out", &out]);
    args.extend(sets.iter().copied());
    let output = host(&args);
    assert_eq!(output.code, 0, "{}", output.stderr);

    // The same episodes run by `run`, their executed actions saved.
    let run_dir = dir.join("run");
    let run_sets = [&settings[..], &["experiment.modes=[\"vlaps\"]", "experiment.save_actions=true"]].concat();
    let run = common::run(&config, &run_dir, &["--quiet"], &run_sets);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let records = common::records(&run_dir);
    let successes: Vec<&serde_json::Value> = records.iter().filter(|r| r["success"] == true).collect();
    assert!(!successes.is_empty() && successes.len() < records.len(), "the toy should both solve and fail some");

    let file = hdf5::File::open(&demos_path).unwrap();
    let data = file.group("data").unwrap();
    let attr = |group: &hdf5::Group, name: &str| -> String {
        group.attr(name).unwrap().read_scalar::<hdf5::types::VarLenUnicode>().unwrap().as_str().to_string()
    };
    assert_eq!(attr(&data, "mode"), "vlaps");
    assert!(attr(&data, "vla").starts_with("vlaps-plugin-toy-vla "), "{}", attr(&data, "vla"));
    assert!(!attr(&data, "git_revision").is_empty());
    let names = data.member_names().unwrap();
    // Only what worked: one demonstration per successful episode.
    assert_eq!(names.len(), successes.len());
    for name in names {
        let demo = data.group(&name).unwrap();
        let key = attr(&demo, "episode");
        let record =
            successes.iter().find(|r| r["key"] == key.as_str()).unwrap_or_else(|| panic!("{key} is no success"));
        assert_eq!(demo.attr("success").unwrap().read_scalar::<u8>().unwrap(), 1);
        assert_eq!(demo.attr("seed").unwrap().read_scalar::<u64>().unwrap(), record["seed"].as_u64().unwrap());
        let decisions = demo.attr("decisions").unwrap().read_scalar::<u32>().unwrap();
        assert_eq!(decisions as u64, record["decisions"].as_u64().unwrap());
        let executed = vlaps_npy::read(&run_dir.join(record["actions_file"].as_str().unwrap())).unwrap();
        let actions = demo.dataset("actions").unwrap().read_raw::<f32>().unwrap();
        let executed: Vec<f32> = executed.data.iter().map(|&x| x as f32).collect();
        assert_eq!(actions, executed, "{key}: the demonstration is not what the episode executed");
        // One observation before each action.
        let positions = demo.dataset("obs/agent_pos").unwrap().read_raw::<f32>().unwrap();
        assert_eq!(positions.len() / 2, actions.len() / 2);
    }

    // The same demonstrations from the run's saved episodes, without playing them again.
    let replayed_path = dir.join("from-run.hdf5");
    let (replayed_out, run_arg) = (replayed_path.display().to_string(), run_dir.display().to_string());
    let mut args = vec!["record", "--config", &config, "--mode", "vlaps", "--from", &run_arg, "--quiet"];
    args.extend(["--out", &replayed_out]);
    args.extend(sets.iter().copied());
    let output = host(&args);
    assert_eq!(output.code, 0, "{}", output.stderr);
    let by_episode = |path: &Path| -> Vec<(String, Vec<f32>, Vec<f32>)> {
        let file = hdf5::File::open(path).unwrap();
        let data = file.group("data").unwrap();
        let mut demos: Vec<_> = data
            .member_names()
            .unwrap()
            .iter()
            .map(|name| {
                let demo = data.group(name).unwrap();
                let read = |set: &str| demo.dataset(set).unwrap().read_raw::<f32>().unwrap();
                (attr(&demo, "episode"), read("actions"), read("obs/agent_pos"))
            })
            .collect();
        demos.sort_by(|a, b| a.0.cmp(&b.0));
        demos
    };
    assert_eq!(by_episode(&replayed_path), by_episode(&demos_path));
    // A run of another config is refused.
    let mut other = args.clone();
    other.extend(["--set", "search.iterations=2"]);
    let refused = host(&other);
    assert_eq!(refused.code, 1, "{}", refused.stderr);
    assert!(refused.stderr.contains("is another experiment's"), "{}", refused.stderr);
}
