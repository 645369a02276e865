//! `vlaps-host record --format lerobot`: a LeRobotDataset (v3) written by
//! LeRobot's own writer, loaded back by LeRobot's own loader and compared
//! frame by frame with the HDF5 of the same recording. The round trip needs
//! `tools/setup lerobot` (#[ignore]d; CI runs it after that setup); refusing a
//! missing or wrong Python does not.

mod common;
#[path = "common/policy_server.rs"]
mod policy_server;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{repo, scratch, toy_config};
use policy_server::Server;

/// `vlaps-host record --format lerobot` on two toy episodes, with
/// VLAPS_LEROBOT_PYTHON set to `python` where given.
fn record_lerobot(out: &Path, python: Option<&str>) -> (i32, String) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_vlaps-host"));
    command.current_dir(repo()).args(["record", "--config", &toy_config(), "--format", "lerobot", "--quiet"]);
    command.arg("--out").arg(out).args(["--set", "experiment.init_states=[0, 1]"]);
    if let Some(python) = python {
        command.env("VLAPS_LEROBOT_PYTHON", python);
    }
    let output = command.output().unwrap();
    (output.status.code().unwrap_or(-1), String::from_utf8_lossy(&output.stderr).into_owned())
}

#[test]
fn a_missing_python_is_refused_before_anything_is_recorded() {
    let dir = scratch("lerobot-no-python");
    let out = dir.join("dataset");
    let (code, stderr) = record_lerobot(&out, Some("/no/such/python"));
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("/no/such/python") && stderr.contains("VLAPS_LEROBOT_PYTHON"), "{stderr}");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0, "nothing written");
}

#[test]
fn a_python_without_lerobot_is_refused_with_how_to_install_it() {
    let dir = scratch("lerobot-wrong-python");
    let (code, stderr) = record_lerobot(&dir.join("dataset"), Some("python3"));
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("cannot import lerobot") && stderr.contains("tools/setup lerobot"), "{stderr}");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0, "nothing written");
}

#[test]
fn an_existing_dataset_folder_is_not_overwritten() {
    let dir = scratch("lerobot-exists");
    let out = dir.join("dataset");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep.txt"), "mine").unwrap();
    let (code, stderr) = record_lerobot(&out, Some("/no/such/python"));
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("already exists"), "{stderr}");
    assert_eq!(std::fs::read_to_string(out.join("keep.txt")).unwrap(), "mine");
}

/// Runs `program args` in the repository, failing with its output.
fn run(program: &Path, args: &[&str], what: &str) -> String {
    let output = Command::new(program).args(args).current_dir(repo()).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    assert!(output.status.success(), "{what}:\n{text}");
    text
}

fn lerobot_python() -> PathBuf {
    repo().join(".deps/lerobot-venv/bin/python")
}

/// The exported LIBERO-Object task 0 with both cameras at 64x64 (small videos).
const CAMERAS: [&str; 4] = [
    "--cameras",
    "agentview,robot0_eye_in_hand",
    "--set",
    "world.config.observation.cameras={ agentview = [64, 64], robot0_eye_in_hand = [64, 64] }",
];

#[test]
#[ignore = "needs tools/setup lerobot and the exported libero_object/0 (CI runs it)"]
fn a_recorded_dataset_loads_in_lerobot_trains_a_policy_and_the_served_policy_answers_as_lerobot_does() {
    let dir = scratch("lerobot-round-trip");
    let host = PathBuf::from(env!("CARGO_BIN_EXE_vlaps-host"));
    let expert = repo().join("configs/libero-expert.toml").display().to_string();
    let (hdf5, dataset) = (dir.join("demos.hdf5"), dir.join("dataset"));
    let path = |p: &Path| p.display().to_string();
    // The same config and seeds twice: as HDF5, and as a LeRobotDataset.
    for (out, format) in [(&hdf5, "hdf5"), (&dataset, "lerobot")] {
        let mut args = vec!["record", "--config", &expert, "--format", format, "--quiet"];
        let out = path(out);
        args.extend([
            "--out",
            &out,
            "--set",
            "world.config.libero=\"libero_object/0\"",
            "--set",
            "experiment.init_states=[0, 1]",
        ]);
        args.extend(CAMERAS);
        run(&host, &args, &format!("record --format {format}"));
    }
    assert!(!dir.join("dataset.vlaps.hdf5").exists(), "the staged HDF5 is removed once converted");
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dataset.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(
        (&info["codebase_version"], &info["fps"], &info["robot_type"]),
        (&"v3.0".into(), &20.into(), &"panda".into())
    );
    for key in ["action", "observation.state", "observation.images.image", "observation.images.image2"] {
        assert!(info["features"].get(key).is_some(), "{key} in {info}");
    }
    let python = lerobot_python();
    run(
        &python,
        &["tools/lerobot/check_dataset.py", &path(&dataset), &path(&hdf5)],
        "LeRobot's loader against the HDF5",
    );

    // A tiny ACT policy trained on it by LeRobot's own trainer (no pretrained backbone: no download).
    let train = dir.join("train");
    run(
        &python,
        &[
            "-m",
            "lerobot.scripts.lerobot_train",
            "--dataset.repo_id=vlaps/dataset",
            &format!("--dataset.root={}", path(&dataset)),
            "--dataset.video_backend=pyav",
            "--policy.type=act",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null",
            "--policy.chunk_size=8",
            "--policy.n_action_steps=8",
            "--policy.dim_model=64",
            "--policy.dim_feedforward=128",
            "--steps=2",
            "--batch_size=2",
            "--num_workers=0",
            "--eval_freq=0",
            "--save_freq=2",
            "--wandb.enable=false",
            &format!("--output_dir={}", path(&train)),
        ],
        "lerobot-train",
    );
    let checkpoint = train.join("checkpoints/last/pretrained_model");
    assert!(checkpoint.join("config.json").is_file(), "{} holds a checkpoint", checkpoint.display());

    // Served by tools/serve, called by the remote plugin on the same task.
    let policy_arg = format!("path={}", path(&checkpoint));
    let server = Server::start_with(
        &python,
        "tools/serve/serve.py",
        &["--policy", "tools/serve/examples/lerobot_policy.py:make", "--arg", &policy_arg],
        &dir,
    );
    let served = dir.join("served.hdf5");
    let config = repo().join("configs/libero-lerobot.toml").display().to_string();
    let url = format!("vla.config.url=\"{}\"", server.url());
    let mut args = vec!["record", "--config", &config, "--all", "--quiet", "--set", &url];
    let served_path = path(&served);
    args.extend(["--out", &served_path, "--set", "experiment.init_states=[0]", "--set", "episode.max_steps=16"]);
    args.extend(CAMERAS);
    let recorded = Command::new(&host).args(&args).current_dir(repo()).output().unwrap();
    drop(server);
    assert!(recorded.status.success(), "record through remote:\n{}", String::from_utf8_lossy(&recorded.stderr));

    // Its executed chunks equal LeRobot's own answer on the same observations.
    let checked = run(
        &python,
        &[
            "tools/serve/examples/lerobot_policy.py",
            "--check",
            &served_path,
            "--arg",
            &format!("path={}", path(&checkpoint)),
            "--chunk-len",
            "4",
        ],
        "served chunks against LeRobot's own",
    );
    assert!(checked.contains("4 chunks equal"), "{checked}");
}
