//! `--shard I/N` and `merge`: a run split into shards and merged is the run
//! done whole, timings aside; merge refuses what does not belong together.

mod common;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::{host, records, repo, scratch, summary, toy_config};

const SETS: [&str; 4] = [
    "experiment.init_states=\"0..5\"",
    "search.iterations=15",
    "experiment.save_actions=true",
    "search.dump_trees=\"first\"",
];

fn run(out: &Path) -> common::Output {
    common::toy_run(out, &[], &SETS)
}

fn shard(out: &Path, i: usize, n: usize, sets: &[&str]) -> PathBuf {
    let sets: Vec<&str> = SETS.iter().chain(sets).copied().collect();
    let output = common::toy_run(out, &["--shard", &format!("{i}/{n}")], &sets);
    assert_eq!(output.code, 0, "{}", output.stderr);
    out.join(format!("shard-{i}-of-{n}"))
}

/// Summary numbers without the wall-clock ones.
fn untimed(mut value: serde_json::Value) -> serde_json::Value {
    if let Some(map) = value.as_object_mut() {
        map.retain(|k, _| !(k.contains("runtime") || k.contains("time") || k.contains("profile")));
        for v in map.values_mut() {
            *v = untimed(v.take());
        }
    }
    value
}

fn merge(args: &[&Path]) -> common::Output {
    let mut all = vec!["merge".to_string()];
    all.extend(args.iter().map(|p| p.display().to_string()));
    host(&all.iter().map(String::as_str).collect::<Vec<_>>())
}

#[test]
fn three_shards_merged_are_the_run_done_whole() {
    let dir = scratch("shards-equal");
    let whole = dir.join("whole");
    let output = run(&whole);
    assert_eq!(output.code, 0, "{}", output.stderr);

    let sharded = dir.join("sharded");
    let shards: Vec<PathBuf> = (0..3).map(|i| shard(&sharded, i, 3, &[])).collect();
    // Balanced: every shard has VLAPS episodes and about a third of the plan.
    let counts: Vec<usize> = shards.iter().map(|s| records(s).len()).collect();
    assert_eq!(counts.iter().sum::<usize>(), records(&whole).len());
    assert!(counts.iter().all(|&c| c.abs_diff(records(&whole).len() / 3) <= 1), "{counts:?}");
    assert!(shards.iter().all(|s| records(s).iter().any(|r| r["mode"] == "vlaps")));

    let merged = dir.join("merged");
    let output = merge(&[&merged, &shards[2], &shards[0], &shards[1]]);
    assert_eq!(output.code, 0, "{}", output.stderr);
    assert_eq!(records(&merged), records(&whole));
    assert_eq!(untimed(summary(&merged)), untimed(summary(&whole)));
    // The same table, timing columns aside: the same rows with the same success column.
    let rows = |d: &Path| -> Vec<String> {
        std::fs::read_to_string(d.join("table.txt"))
            .unwrap()
            .lines()
            .take(4)
            .map(|l| l.split("  ").filter(|c| !c.is_empty()).take(4).collect::<Vec<_>>().join("|"))
            .collect()
    };
    assert_eq!(rows(&merged), rows(&whole));
    let info = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("run.json")).unwrap()).unwrap()
    };
    for key in ["experiment_fingerprint", "variants", "git_revision", "plugin_api_version"] {
        assert_eq!(info(&merged)[key], info(&whole)[key], "{key}");
    }
    assert!(info(&merged).get("shard").is_none());
    // Every episode's files, byte for byte.
    for r in records(&whole) {
        for file in
            r["tree_files"].as_array().into_iter().flatten().chain([&r["actions_file"]]).filter_map(|f| f.as_str())
        {
            assert_eq!(std::fs::read(merged.join(file)).unwrap(), std::fs::read(whole.join(file)).unwrap(), "{file}");
        }
    }
    // A merged run is a run: the same command resumes it with nothing left to do.
    let again = run(&merged);
    assert_eq!(again.code, 0, "{}", again.stderr);
    assert_eq!(records(&merged), records(&whole));
}

#[test]
fn merge_refuses_other_experiments_missing_shards_and_missing_episodes() {
    let dir = scratch("shards-refused");
    let out = dir.join("run");
    let shards: Vec<PathBuf> = (0..3).map(|i| shard(&out, i, 3, &[])).collect();
    let other = shard(&dir.join("other"), 2, 3, &["search.iterations=16"]);

    let mixed = merge(&[&dir.join("m1"), &shards[0], &shards[1], &other]);
    assert_eq!(mixed.code, 2);
    assert!(
        mixed.stderr.contains("different experiments") && mixed.stderr.contains(other.to_str().unwrap()),
        "{}",
        mixed.stderr
    );

    let short = merge(&[&dir.join("m2"), &shards[0], &shards[2]]);
    assert_eq!(short.code, 2);
    assert!(short.stderr.contains("shards 1 of 3 are missing"), "{}", short.stderr);

    let twice = merge(&[&dir.join("m3"), &shards[0], &shards[1], &shards[1]]);
    assert_eq!(twice.code, 2);
    assert!(twice.stderr.contains("are both shard 1 of 3"), "{}", twice.stderr);

    let whole = dir.join("whole");
    assert_eq!(run(&whole).code, 0);
    let not_a_shard = merge(&[&dir.join("m4"), &whole]);
    assert_eq!(not_a_shard.code, 2);
    assert!(not_a_shard.stderr.contains("is a whole run, not a shard"), "{}", not_a_shard.stderr);

    // An episode lost from a shard (a task killed before it wrote it) is named.
    let episodes = shards[1].join("episodes.jsonl");
    let text = std::fs::read_to_string(&episodes).unwrap();
    let (kept, lost) = text.trim_end().rsplit_once('\n').unwrap();
    std::fs::write(&episodes, format!("{kept}\n")).unwrap();
    let lost_key = serde_json::from_str::<serde_json::Value>(lost).unwrap()["key"].as_str().unwrap().to_string();
    let incomplete = merge(&[&dir.join("m5"), &shards[0], &shards[1], &shards[2]]);
    assert_eq!(incomplete.code, 2);
    assert!(
        incomplete.stderr.contains("1 planned episodes have no result yet") && incomplete.stderr.contains(&lost_key),
        "{}",
        incomplete.stderr
    );
    // Rerunning the shard resumes it: it runs the lost episode alone, and the merge goes through.
    shard(&out, 1, 3, &[]);
    let complete = merge(&[&dir.join("m6"), &shards[0], &shards[1], &shards[2]]);
    assert_eq!(complete.code, 0, "{}", complete.stderr);
}

#[test]
fn a_slurm_array_task_runs_its_shard() {
    let dir = scratch("shards-slurm-env");
    let mut command = Command::new(env!("CARGO_BIN_EXE_vlaps-host"));
    command.args(["--config", &toy_config(), "--out", dir.to_str().unwrap(), "--quiet"]);
    for set in SETS {
        command.args(["--set", set]);
    }
    let output = command
        .env("SLURM_ARRAY_TASK_ID", "1")
        .env("SLURM_ARRAY_TASK_COUNT", "4")
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("shard-1-of-4/run.json")).unwrap()).unwrap();
    assert_eq!((info["shard"]["index"].as_u64(), info["shard"]["count"].as_u64()), (Some(1), Some(4)));
}
