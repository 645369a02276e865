//! `experiment.videos` and `replay --video` on the toy world (its "top"
//! camera, 32x32 in configs/toy.toml): what ffprobe reads back, and that filming changes no outcome.

mod common;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::{host, records, scratch, toy_config};

fn toy_run(name: &str, sets: &[&str]) -> (common::Output, PathBuf) {
    let out = scratch(name).join("run");
    let defaults = ["experiment.init_states=\"0..4\"", "search.iterations=10", "experiment.save_actions=true"];
    let sets: Vec<&str> = defaults.into_iter().chain(sets.iter().copied()).collect();
    (common::toy_run(&out, &[], &sets), out)
}

/// (codec, width, height, frames) as ffprobe decodes them.
fn probe(video: &Path) -> (String, u64, u64, u64) {
    let output = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-count_frames",
            "-select_streams",
            "v:0",
            "-show_entries",
            "stream=codec_name,width,height,nb_read_frames",
            "-of",
            "json",
        ])
        .arg(video)
        .output()
        .expect("ffprobe (tools/setup report)");
    assert!(output.status.success(), "{}: {}", video.display(), String::from_utf8_lossy(&output.stderr));
    let json: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let s = &json["streams"][0];
    let number = |v: &serde_json::Value| v.as_u64().or_else(|| v.as_str().and_then(|t| t.parse().ok())).unwrap();
    (
        s["codec_name"].as_str().unwrap().to_string(),
        number(&s["width"]),
        number(&s["height"]),
        number(&s["nb_read_frames"]),
    )
}

fn without(mut records: Vec<serde_json::Value>, key: &str) -> Vec<serde_json::Value> {
    for r in &mut records {
        r.as_object_mut().unwrap().remove(key);
    }
    records
}

#[test]
fn every_filmed_episode_is_a_decodable_video_of_its_steps_and_filming_changes_nothing() {
    let (plain, plain_out) = toy_run("videos-none", &[]);
    assert_eq!(plain.code, 0, "{}", plain.stderr);
    let (filmed, out) = toy_run("videos-all", &["experiment.videos=\"all\""]);
    assert_eq!(filmed.code, 0, "{}", filmed.stderr);
    let episodes = records(&out);
    for record in &episodes {
        let file = record["video_file"].as_str().expect("every episode is filmed");
        // One frame after the wait steps, one after every executed action.
        let steps = record["steps"].as_u64().unwrap();
        assert_eq!(probe(&out.join(file)), ("h264".to_string(), 32, 32, steps + 1), "{}", record["key"]);
    }
    assert_eq!(without(episodes, "video_file"), records(&plain_out), "filming changed an outcome");
    assert_eq!(
        std::fs::read_dir(plain_out.join("actions")).unwrap().count(),
        std::fs::read_dir(out.join("actions")).unwrap().count()
    );

    // The report embeds them.
    let report = out.parent().unwrap().join("report");
    let output = host(&["report", out.to_str().unwrap(), "--out", report.to_str().unwrap()]);
    assert_eq!(output.code, 0, "{}", output.stderr);
    let page = std::fs::read_to_string(report.join("index.html")).unwrap();
    assert!(page.contains("<h2>Episode videos</h2>") && page.contains("src=\"data:video/mp4;base64,"));
}

#[test]
fn failures_only_films_the_failed_episodes() {
    // The noisy toy VLA alone fails some episodes.
    let (run, out) = toy_run("videos-failures", &["experiment.videos=\"failures\""]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let episodes = records(&out);
    assert!(episodes.iter().any(|r| r["success"] == false), "the test needs failures");
    for record in &episodes {
        assert_eq!(record["video_file"].is_string(), record["success"] == false, "{}", record["key"]);
    }
}

#[test]
fn a_replay_films_one_frame_per_step_and_bad_cameras_are_named() {
    let (run, out) = toy_run("videos-replay", &["experiment.modes=[\"vlaps\"]"]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    // A success: the replay of a failure stops where the world fails.
    let record = records(&out).into_iter().find(|r| r["success"] == true).expect("VLAPS solves a toy episode");
    let actions = out.join(record["actions_file"].as_str().unwrap());
    let video = out.join("replay.mp4");
    let config = toy_config();
    let task = record["task"].as_str().unwrap();
    let trace = out.join("trace.jsonl");
    let args = [
        "replay",
        "--config",
        &config,
        "--actions",
        actions.to_str().unwrap(),
        "--out",
        trace.to_str().unwrap(),
        "--task",
        task,
    ];
    let replay = host(&[&args[..], &["--video", video.to_str().unwrap()]].concat());
    assert_eq!(replay.code, 0, "{}", replay.stderr);
    let steps = vlaps_npy::read(&actions).unwrap().shape[0] as u64;
    assert_eq!(probe(&video).3, steps + 1);

    let bad =
        host(&[&args[..], &["--video", video.to_str().unwrap(), "--set", "experiment.video_camera=\"side\""]].concat());
    assert_eq!(bad.code, 2);
    assert!(
        bad.stderr.contains("--video") && bad.stderr.contains("\"side\"") && bad.stderr.contains("top"),
        "{}",
        bad.stderr
    );
    let (bad_run, _) = toy_run("videos-bad-camera", &["experiment.videos=\"all\"", "experiment.video_camera=\"side\""]);
    assert_eq!(bad_run.code, 2);
    assert!(
        bad_run.stderr.contains("experiment.video_camera = \"side\"") && bad_run.stderr.contains("top"),
        "{}",
        bad_run.stderr
    );
}
