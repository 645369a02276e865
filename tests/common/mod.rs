//! Helpers for driving the real `vlaps-host` binary with the built-in plugins.
#![allow(dead_code)] // each test file uses its own subset

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub struct Output {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

pub fn host(args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_vlaps-host"))
        .args(args)
        .current_dir(repo())
        .output()
        .expect("vlaps-host runs");
    let output = Output {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    };
    // Plugins may panic (the fault-injection tests make them); the host and the
    // search core (core/) must not, and no panic may reach the ffi boundary.
    assert!(!output.stderr.contains("panicked at core/"), "vlaps-host panicked:\n{}", output.stderr);
    assert!(
        !output.stderr.contains("across the ffi boundary"),
        "a panic crossed the plugin boundary:\n{}",
        output.stderr
    );
    output
}

/// A fresh directory under the target dir, removed first if it exists.
pub fn scratch(name: &str) -> PathBuf {
    let dir = repo().join("target").join("test-scratch").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn toy_config() -> String {
    repo().join("configs/toy.toml").display().to_string()
}

/// `vlaps-host --config CONFIG --out OUT ARGS... --set SET...`.
pub fn run(config: &str, out: &Path, args: &[&str], sets: &[&str]) -> Output {
    let out = out.to_str().unwrap();
    let mut all = vec!["--config", config, "--out", out];
    all.extend(args);
    for set in sets {
        all.extend(["--set", set]);
    }
    host(&all)
}

/// `vlaps-host --config configs/toy.toml --out OUT --quiet ARGS... --set SET...`.
pub fn toy_run(out: &Path, args: &[&str], sets: &[&str]) -> Output {
    run(&toy_config(), out, &[&["--quiet"], args].concat(), sets)
}

/// The run's run.json: what its results depend on.
pub fn run_info(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap()
}

/// Episode records without the wall-clock fields (times and the time profile), sorted by key.
pub fn records(out: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let mut records: Vec<serde_json::Value> = text
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let map = v.as_object_mut().unwrap();
            map.remove("wall_time_s");
            map.remove("search_time_s");
            map.remove("profile");
            v
        })
        .collect();
    records.sort_by_key(|r| r["key"].as_str().unwrap().to_string());
    records
}

pub fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}
