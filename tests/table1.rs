//! tools/libero/table1.py, the script that writes Table I and its findings, on
//! small runs written here: what it counts, pairs and concludes.

mod common;
use std::path::Path;
use std::process::Command;

use common::{repo, scratch};

/// One finished episode: (task, initial state, success, simulated steps).
type Episode = (u32, u32, bool, u64);

/// A run directory holding `variants` (name, mode, episodes) as the host writes them.
fn run_dir(name: &str, variants: &[(&str, &str, &[Episode])]) -> std::path::PathBuf {
    let records = variants.iter().flat_map(|&(variant, mode, episodes)| {
        episodes.iter().map(move |&(task, init_state, success, sim_steps)| {
            record(variant, mode, (task, init_state, 0), success, sim_steps)
        })
    });
    write_run(name, records.collect())
}

/// One episode's line of episodes.jsonl: `at` is (task, initial state, seed).
fn record(variant: &str, mode: &str, at: (u32, u32, u32), success: bool, sim_steps: u64) -> serde_json::Value {
    serde_json::json!({
        "variant": variant, "mode": mode, "task": format!("libero_object/{}", at.0),
        "init_state": at.1, "seed": at.2, "success": success,
        "wall_time_s": 2.0, "sim_steps": sim_steps, "vla_chunks": sim_steps / 4,
    })
}

/// A run directory of `records`, with the variants in their order of appearance.
fn write_run(name: &str, records: Vec<serde_json::Value>) -> std::path::PathBuf {
    let dir = scratch(name);
    let mut names: Vec<&str> = records.iter().map(|r| r["variant"].as_str().unwrap()).collect();
    names.dedup();
    let info =
        serde_json::json!({ "variants": names.iter().map(|n| serde_json::json!({ "name": n })).collect::<Vec<_>>() });
    std::fs::write(dir.join("run.json"), info.to_string()).unwrap();
    let lines: Vec<String> = records.iter().map(|r| r.to_string()).collect();
    std::fs::write(dir.join("episodes.jsonl"), lines.join("\n") + "\n").unwrap();
    dir
}

fn table1(args: &[&Path]) -> String {
    let output =
        Command::new("python3").arg(repo().join("tools/libero/table1.py")).args(args).output().expect("python3 runs");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    String::from_utf8(output.stdout).unwrap()
}

/// Four episodes of one task, the first `wins` of them successful.
fn four(wins: usize, sim_steps: u64) -> Vec<Episode> {
    (0..4).map(|i| (0, i, (i as usize) < wins, sim_steps)).collect()
}

/// A checkpoint sweep: per (step, the policy alone, VLAPS) its two cells.
fn sweep_dir(name: &str, checkpoints: &[(u32, &[Episode], &[Episode])]) -> std::path::PathBuf {
    let variants: Vec<String> =
        checkpoints.iter().map(|c| format!("vla.config.model=step_{}/policy.pt", c.0)).collect();
    let cells: Vec<(&str, &str, &[Episode])> = checkpoints
        .iter()
        .zip(&variants)
        .flat_map(|(&(_, alone, vlaps), v)| [(v.as_str(), "vla_only", alone), (v.as_str(), "vlaps", vlaps)])
        .collect();
    run_dir(name, &cells)
}

#[test]
fn a_checkpoint_still_running_is_read_on_the_episodes_both_modes_finished() {
    // The policy alone solved initial state 0 only; VLAPS has finished 2 and 3 so far.
    let vlaps: Vec<Episode> = four(4, 500).into_iter().filter(|e| e.1 >= 2).collect();
    let run = sweep_dir("table1-running", &[(100, &four(1, 0), &vlaps), (200, &four(3, 0), &four(4, 300))]);
    let text = table1(&[&run]);
    assert!(text.contains("| step 100 | 0% (0/2) | 100% (2/2) | +100 | 2 / 0 of 2 (p = 0.500) |"), "{text}");
    assert!(text.contains("| step 200 | 75% (3/4) | 100% (4/4) |"), "{text}");
    assert!(text.contains("Still running: step 100 read on the episodes both modes have finished."), "{text}");
}

#[test]
fn success_under_a_budget_counts_the_successes_that_simulated_no_more() {
    let vlaps: Vec<Episode> =
        vec![(0, 0, true, 5_000), (0, 1, true, 20_000), (0, 2, true, 200_000), (0, 3, false, 400_000)];
    let run = sweep_dir("table1-budgets", &[(100, &four(1, 0), &vlaps)]);
    let text = table1(&[&run]);
    assert!(text.contains("| checkpoint | 10,000 | 30,000 | 100,000 | 300,000 | no budget |"), "{text}");
    assert!(text.contains("| step 100 | 25% (1/4) | 50% (2/4) | 50% (2/4) | 75% (3/4) | 75% (3/4) |"), "{text}");
}

#[test]
fn the_table_states_each_finding_as_held_or_not() {
    let (weak_alone, weak_vlaps, strong_alone, strong_vlaps) = (four(1, 0), four(3, 900), four(3, 0), four(4, 300));
    let run = sweep_dir("table1-findings", &[(200, &strong_alone, &strong_vlaps), (100, &weak_alone, &weak_vlaps)]);
    let text = table1(&[&run]);
    // Checkpoints in training order, with N and the paired episodes: the sign
    // test's p for 2 gained, 0 lost is 2 * (1/2)^2.
    let weak = text.find("| step 100 | 25% (1/4) | 75% (3/4) | +50 | 2 / 0 of 4 (p = 0.500) |").expect(&text);
    let strong = text.find("| step 200 | 75% (3/4) | 100% (4/4) | +25 | 1 / 0 of 4 (p = 1.000) |").expect(&text);
    assert!(weak < strong, "{text}");
    assert!(!text.contains("Still running"), "every cell has the same episodes: {text}");
    assert!(
        text.contains("Search improves every checkpoint: held (gains +50, +25 points; 0 of 2 at p < 0.05"),
        "{text}"
    );
    assert!(text.contains("The gain is largest for the weakest policy: held"), "{text}");
    assert!(
        text.contains("Search work falls as the policy improves: held (simulated steps per VLAPS episode 900"),
        "{text}"
    );

    // A checkpoint where search loses: the first finding no longer holds.
    let worse = four(0, 300);
    let run = sweep_dir("table1-findings-worse", &[(100, &weak_alone, &weak_vlaps), (200, &strong_alone, &worse)]);
    assert!(table1(&[&run]).contains("Search improves every checkpoint: did not hold (gains +50, -75 points;"));
}

#[test]
fn ablations_pair_every_episode_with_base() {
    let base: Vec<Episode> = vec![(0, 0, true, 100), (0, 1, false, 500), (1, 0, true, 100), (1, 1, false, 500)];
    // Solves both of base's failures and loses one of its successes.
    let changed: Vec<Episode> = vec![(0, 0, false, 500), (0, 1, true, 200), (1, 0, true, 50), (1, 1, true, 200)];
    let run = run_dir(
        "table1-ablations",
        &[
            ("ablation=base, vla.config.model=policy.pt", "vlaps", &base),
            ("ablation=k5, vla.config.model=policy.pt", "vlaps", &changed),
        ],
    );
    let text = table1(&[&run]);
    assert!(text.contains("| base | 50% (2/4) | - | - |"), "{text}");
    // 2 gained, 1 lost: p = 2 * (C(3,0) + C(3,1)) / 2^3, capped at 1.
    assert!(text.contains("| k5 | 75% (3/4) | +25 | 2 / 1 of 4 (p = 1.000) |"), "{text}");
    // Its cost where both solved (task 1 initial state 0): half of base's.
    assert!(text.contains("| 50 / 100 (1 of 1) |"), "{text}");
    // The episodes they disagree on, as columns; task 1 initial state 0 both solved.
    assert!(text.contains("of the other 1, 1 solved and 0 failed by every ablation"), "{text}");
    assert!(
        text.contains(
            "| ablation | 0/0/0 | 0/1/0 | 1/1/0 |\n|---|---|---|---|\n| base | S | . | . |\n| k5 | . | S | S |"
        ),
        "{text}"
    );

    // Another run of the same episodes, paired with that base.
    let other = run_dir("table1-against", &[("vla.config.model=policy.pt", "vlaps", &changed[1..])]);
    let text = table1(&[&other, Path::new("--against"), &run]);
    assert!(
        text.contains("on the 3 episodes both ran: 100% (3/3) here, 33% (1/3) there; 2 gained, 0 lost (p = 0.500)"),
        "{text}"
    );
}

#[test]
fn the_sign_test_tells_a_consistent_gain_from_chance() {
    // 6 gained, 0 lost: p = 2 / 2^6 = 0.031; 5 of 6 gained and 1 lost: 2 * 7 / 64 = 0.219.
    let alone: Vec<Episode> = (0..8).map(|i| (0, i, false, 0)).collect();
    let six: Vec<Episode> = (0..8).map(|i| (0, i, i < 6, 100)).collect();
    let mut five_one = six.clone();
    five_one[5].2 = false;
    let mut alone_one = alone.clone();
    alone_one[7].2 = true;
    let run = sweep_dir("table1-sign-test", &[(100, &alone, &six), (200, &alone_one, &five_one)]);
    let text = table1(&[&run]);
    assert!(text.contains("| +75 | 6 / 0 of 8 (p = 0.031) |"), "{text}");
    assert!(text.contains("| +50 | 5 / 1 of 8 (p = 0.219) |"), "{text}");
    assert!(text.contains("1 of 2 at p < 0.05 by the sign test"), "{text}");
}

#[test]
fn a_run_over_seeds_lists_the_seeds_that_solved_each_episode() {
    let variant = "vla.config.model=step_250/policy.pt";
    // Task 2 initial state 0 solved by seeds 1 and 3 of three; task 10 after task 5.
    let outcomes = [((2, 0), [true, false, true]), ((10, 1), [false, false, false]), ((5, 1), [true, true, true])];
    let records = outcomes
        .iter()
        .flat_map(|&((task, init), solved)| {
            (1..=3).zip(solved).map(move |(seed, success)| record(variant, "vlaps", (task, init, seed), success, 10))
        })
        .collect();
    let seeds = write_run("table1-seeds", records);
    let text = table1(&[&seeds]);
    let two = text.find("- 2/0: 2 of 3 (seeds 1, 2, 3: S.S)").expect(&text);
    let five = text.find("- 5/1: 3 of 3 (seeds 1, 2, 3: SSS)").expect(&text);
    let ten = text.find("- 10/1: 0 of 3 (seeds 1, 2, 3: ...)").expect(&text);
    assert!(two < five && five < ten, "{text}");
    // Against an ablation run, its base's seed 0 joins the episodes both have.
    let base = "ablation=base, vla.config.model=policy.pt";
    let ablations = write_run(
        "table1-seeds-base",
        vec![
            record(base, "vlaps", (2, 0, 0), false, 10),
            record(base, "vlaps", (5, 1, 0), true, 10),
            record(base, "vlaps", (7, 0, 0), true, 10),
            record("ablation=k5, vla.config.model=policy.pt", "vlaps", (2, 0, 0), true, 10),
        ],
    );
    let text = table1(&[&seeds, Path::new("--against"), &ablations]);
    assert!(text.contains("seed 0 from the base of"), "{text}");
    assert!(text.contains("- 2/0: 2 of 4 (seeds 0, 1, 2, 3: .S.S)"), "{text}");
    assert!(text.contains("- 5/1: 4 of 4 (seeds 0, 1, 2, 3: SSSS)"), "{text}");
    assert!(text.contains("- 10/1: 0 of 3 (seeds 1, 2, 3: ...)"), "{text}");
    assert!(!text.contains("7/0"), "an episode the seeds run lacks is not listed: {text}");
    // One seed per episode: nothing to list.
    let single = table1(&[&sweep_dir("table1-one-seed", &[(100, &four(1, 0), &four(3, 9))])]);
    assert!(!single.contains("Over seeds"), "{single}");
}

#[test]
fn a_run_whose_spent_budgets_hand_over_to_the_policy_counts_the_handovers() {
    let variant = "vla.config.model=step_100/policy.pt";
    let mut records: Vec<serde_json::Value> =
        (0..4).map(|i| record(variant, "vla_only", (0, i, 0), i == 0, 0)).collect();
    // Initial state 0 solved by the search; 1-3 handed over at steps 8, 12, 16, the policy finishing 2.
    for (i, handover) in [(0, None), (1, Some(8)), (2, Some(12)), (3, Some(16))] {
        let mut r = record(variant, "vlaps", (0, i, 0), i != 3, 10_000);
        if let Some(step) = handover {
            r["policy_from_step"] = step.into();
        }
        records.push(r);
    }
    let run = write_run("table1-handover", records);
    let budgeted = |on_spent: &str| {
        let episode = serde_json::json!({ "max_sim_steps": 20_000, "on_budget_spent": on_spent });
        let info = serde_json::json!({ "variants": [{ "name": variant, "config": { "episode": episode } }] });
        std::fs::write(run.join("run.json"), info.to_string()).unwrap();
        table1(&[&run])
    };
    let text = budgeted("follow_policy");
    assert!(text.contains("under a budget of 20,000 simulated actions"), "{text}");
    // Ending the episodes at the budget: initial state 0 alone.
    assert!(text.contains("| step 100 | 25% (1/4) | 75% (3/4) | 75% (3/4) | 12.0 | 67% (2/3) |"), "{text}");
    assert!(!text.contains("no budget |"), "no smaller budget can be read off such a run: {text}");

    // A time limit alone: the handovers all the same.
    let info = serde_json::json!({ "variants": [{ "name": variant, "config": { "episode": { "on_budget_spent": "follow_policy" } } }] });
    std::fs::write(run.join("run.json"), info.to_string()).unwrap();
    let text = table1(&[&run]);
    assert!(text.contains("VLAPS under its time limit alone"), "{text}");
    assert!(text.contains("| step 100 | 25% (1/4) | 75% (3/4) | 75% (3/4) | 12.0 | 67% (2/3) |"), "{text}");

    // A budget that fails the episode: only smaller ones are read off.
    let text = budgeted("fail");
    assert!(text.contains("| checkpoint | 10,000 | 20,000 (the run's) |"), "{text}");
    assert!(text.contains("| step 100 | 75% (3/4) | 75% (3/4) |"), "{text}");
}

#[test]
fn a_directory_that_is_not_a_run_is_named_in_a_usage_error() {
    let run = sweep_dir("table1-not-a-run-ok", &[(250, &four(1, 10), &four(2, 10))]);
    let missing = scratch("table1-not-a-run");
    let output = Command::new("python3")
        .arg(repo().join("tools/libero/table1.py"))
        .args([&run, &missing])
        .output()
        .expect("python3 runs");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains(&format!("{}: no episodes.jsonl there", missing.display())), "{stderr}");
    assert!(!stderr.contains("Traceback"), "{stderr}");
}

#[test]
fn successes_are_counted_per_task_in_task_order() {
    // Task 10 after task 2; task 10's VLAPS cell has finished one of its two.
    let alone: Vec<Episode> = vec![(2, 0, true, 0), (2, 1, false, 0), (10, 0, false, 0), (10, 1, false, 0)];
    let vlaps: Vec<Episode> = vec![(2, 0, true, 90), (2, 1, true, 90), (10, 0, true, 90)];
    let run = sweep_dir("table1-per-task", &[(100, &alone, &vlaps)]);
    let text = table1(&[&run]);
    assert!(text.contains("| checkpoint | mode | 2 | 10 |"), "{text}");
    assert!(text.contains("| step 100 | alone | 1/2 | 0/1 |"), "{text}");
    assert!(text.contains("| step 100 | VLAPS | 2/2 | 1/1 |"), "{text}");
}

#[test]
fn compare_pairs_every_cell_with_the_same_cell_of_another_run() {
    // Here VLAPS solved initial states 0-2 and the other run 1-3; the other
    // run's policy alone has not reached initial state 3 yet.
    let here = sweep_dir("table1-compare-here", &[(100, &four(1, 0), &four(3, 50))]);
    let there_vlaps: Vec<Episode> = four(4, 50).into_iter().map(|(t, i, _, s)| (t, i, i >= 1, s)).collect();
    let there_alone: Vec<Episode> = four(1, 0).into_iter().filter(|e| e.1 < 3).collect();
    let there = sweep_dir("table1-compare-there", &[(100, &there_alone, &there_vlaps)]);
    let text = table1(&[&here, Path::new("--compare"), &there]);
    assert!(text.contains(&format!("Against {}, per cell", there.display())), "{text}");
    assert!(text.contains("| step 100 | alone | 3 | 33% (1/3) | 33% (1/3) | 1 | 0 | 0 |"), "{text}");
    assert!(text.contains("| step 100 | VLAPS | 4 | 75% (3/4) | 75% (3/4) | 2 | 1 | 1 |"), "{text}");
}
