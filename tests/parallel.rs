//! The batched search through the real host and plugins: what it finds depends
//! on `parallel_leaves` and the seed only, one leaf per batch is the sequential
//! search, batches reach the VLA as batches, and trees carry over between decisions.

mod common;
use common::{records, repo, scratch, toy_config};

fn run(name: &str, config: &str, sets: &[&str]) -> Vec<serde_json::Value> {
    let out = scratch(name);
    let result = common::run(config, &out, &["--quiet"], sets);
    assert_eq!(result.code, 0, "{}", result.stderr);
    records(&out)
}

fn without_fingerprints(mut records: Vec<serde_json::Value>) -> Vec<serde_json::Value> {
    for r in &mut records {
        r.as_object_mut().unwrap().remove("fingerprint");
    }
    records
}

/// The torchscript plugin's own cache counters of the golden files, in the
/// host's words: its cache replaced the plugin's (on one episode per worker,
/// as the golden runs had, the two count alike).
fn with_host_cache_counts(mut records: Vec<serde_json::Value>) -> Vec<serde_json::Value> {
    for r in &mut records {
        let r = r.as_object_mut().unwrap();
        let Some(counters) = r.remove("vla_counters") else { continue };
        let (hits, misses) = (counters["cache_hits"].as_u64().unwrap(), counters["cache_misses"].as_u64().unwrap());
        assert_eq!(counters["forward_calls"], misses, "one observation per forward in the sequential search");
        r.insert("vla_chunks".into(), (hits + misses).into());
        r.insert("vla_cache_hits".into(), hits.into());
    }
    records
}

/// Asserts that `now` has the records of `golden` (a file in tests/data written
/// by the sequential search, without fingerprints and wall-clock fields),
/// fields added since aside. Both were written the commit before batches
/// existed; the toy's VLAPS records were written again when every node got its
/// own random streams (which changed the library chunks its nodes draw).
fn assert_same_as_before(now: Vec<serde_json::Value>, golden: &str) {
    let golden: Vec<serde_json::Value> = std::fs::read_to_string(repo().join("tests/data").join(golden))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let golden = with_host_cache_counts(golden);
    let now = without_fingerprints(now);
    assert_eq!(now.len(), golden.len());
    for (now, before) in now.iter().zip(&golden) {
        let before = before.as_object().unwrap();
        let now: serde_json::Map<_, _> = now
            .as_object()
            .unwrap()
            .iter()
            .filter(|(k, _)| before.contains_key(*k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        assert_eq!(&now, before);
    }
}

#[test]
fn one_leaf_per_batch_reproduces_the_sequential_search() {
    // Written with `vlaps-host --config configs/toy.toml`.
    assert_same_as_before(
        run("sequential-b1", &toy_config(), &["search.parallel_leaves=1", "search.reuse_tree=false"]),
        "toy-sequential.jsonl",
    );
}

/// Needs the exported LIBERO task (`tools/libero/setup libero_object/0`); CI
/// runs it after the export: `cargo test --release --test parallel -- --ignored`.
#[test]
#[ignore]
fn one_leaf_per_batch_reproduces_the_sequential_search_on_the_quickstart() {
    // Written with the sets below (two initial states, 20 iterations, VLAPS only).
    let config = repo().join("configs/quickstart.toml").display().to_string();
    let sets = [
        "experiment.init_states=[0, 2]",
        "search.iterations=20",
        "experiment.modes=[\"vlaps\"]",
        "episode.time_limit_s=inf",
        "search.parallel_leaves=1",
        "search.reuse_tree=false",
    ];
    assert_same_as_before(run("sequential-quickstart", &config, &sets), "quickstart-sequential.jsonl");
}

#[test]
fn the_thread_count_changes_nothing_but_the_time() {
    let toy = toy_config();
    let sets = ["search.parallel_leaves=4", "experiment.init_states=\"0..8\""];
    let one = run("threads-toy-1", &toy, &[&sets[..], &["search.threads=1"]].concat());
    let two = run("threads-toy-2", &toy, &[&sets[..], &["search.threads=2"]].concat());
    assert_eq!(one.len(), 32);
    assert_eq!(one, two, "fingerprints included: threads are not part of an experiment's identity");

    // Real physics: world copies on two threads, rollouts moving between copies.
    let panda = repo().join("configs/panda-scripted.toml").display().to_string();
    let sets = [
        "experiment.init_states=[0]",
        "experiment.modes=[\"vlaps\"]",
        "search.iterations=12",
        "episode.max_steps=24",
        "search.parallel_leaves=3",
    ];
    let one = run("threads-mujoco-1", &panda, &[&sets[..], &["search.threads=1"]].concat());
    let two = run("threads-mujoco-2", &panda, &[&sets[..], &["search.threads=2"]].concat());
    assert!(one[0]["sim_steps"].as_u64().unwrap() > 100, "{}", one[0]);
    assert_eq!(one, two);
}

#[test]
fn a_batch_of_leaves_reaches_the_vla_as_one_query() {
    let out = scratch("batch-sizes");
    let config = toy_config();
    let sets = ["search.parallel_leaves=4", "experiment.modes=[\"vlaps\"]"];
    assert_eq!(common::run(&config, &out, &["--quiet"], &sets).code, 0);
    let text = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let mut sizes = std::collections::BTreeMap::new();
    for line in text.lines() {
        let record: serde_json::Value = serde_json::from_str(line).unwrap();
        for pair in record["profile"]["vla_batch_sizes"].as_array().unwrap() {
            *sizes.entry(pair[0].as_u64().unwrap()).or_insert(0) += pair[1].as_u64().unwrap();
        }
    }
    assert!(sizes.keys().all(|&size| (1..=4).contains(&size)), "{sizes:?}");
    assert!(sizes.get(&4).copied().unwrap_or(0) > 0, "full batches of 4: {sizes:?}");
}

#[test]
fn a_reused_tree_carries_its_visits_and_a_mismatched_one_is_rebuilt() {
    let toy = toy_config();
    let off =
        run("reuse-off", &toy, &["search.reuse_tree=false", "experiment.modes=[\"vlaps\"]", "search.iterations=5"]);
    assert!(off.iter().all(|r| r.get("reused_visits").is_none() && r.get("reuse_rejected").is_none()));
    // Few iterations, so that some decisions find no solution and execute a root chunk.
    let reused = run("reuse-on", &toy, &["experiment.modes=[\"vlaps\"]", "search.iterations=5"]);
    let carried: u64 = reused.iter().map(|r| r["reused_visits"].as_u64().unwrap_or(0)).sum();
    assert!(carried > 0, "no visits carried over");
    assert!(
        reused.iter().all(|r| r.get("reuse_rejected").is_none()),
        "the toy world is deterministic: every carried root matches"
    );

    // Executing one action of each two-action chunk leaves the real world
    // short of the carried root's state, so every carried tree is rebuilt.
    let short =
        run("reuse-short", &toy, &["experiment.modes=[\"vlaps\"]", "search.iterations=5", "episode.replan_steps=1"]);
    let rejected: u64 = short.iter().map(|r| r["reuse_rejected"].as_u64().unwrap_or(0)).sum();
    assert!(rejected > 0);
    assert!(short.iter().all(|r| r.get("reused_visits").is_none()));
}

/// The toy's VLAPS episodes that the budget tests run, with `extra` settings.
fn budgeted(name: &str, extra: &[String]) -> Vec<serde_json::Value> {
    let sets = ["experiment.modes=[\"vlaps\"]", "search.parallel_leaves=4", "experiment.init_states=\"0..8\""];
    let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
    run(name, &toy_config(), &[&sets[..], &extra].concat())
}

/// Those episodes without a budget, and the simulated steps of each, sorted.
fn unbudgeted(name: &str) -> (Vec<serde_json::Value>, Vec<u64>) {
    let free = without_fingerprints(budgeted(name, &[]));
    let mut spent: Vec<u64> = free.iter().map(|r| r["sim_steps"].as_u64().unwrap()).collect();
    spent.sort();
    (free, spent)
}

#[test]
fn a_simulated_step_budget_cuts_the_same_episodes_at_the_same_point_on_any_thread_count() {
    let (free, spent) = unbudgeted("budget-free");
    let with_budget = |name: &str, budget: u64, threads: u32| {
        budgeted(name, &[format!("episode.max_sim_steps={budget}"), format!("search.threads={threads}")])
    };
    let median = spent[spent.len() / 2];
    let one = with_budget("budget-1", median, 1);
    assert_eq!(one, with_budget("budget-2", median, 2), "the budget is counted where no thread can reorder it");

    for (quartile, budget) in [1, 2, 3].map(|q| (q, spent[q * spent.len() / 4])) {
        let capped = without_fingerprints(match quartile {
            2 => one.clone(),
            _ => with_budget(&format!("budget-q{quartile}"), budget, 1),
        });
        let mut cut = 0;
        for (capped, free) in capped.iter().zip(&free) {
            let (steps, free_steps) = (capped["sim_steps"].as_u64().unwrap(), free["sim_steps"].as_u64().unwrap());
            // What lets a table read any budget's success off one run made without it.
            let within = free_steps <= budget;
            assert_eq!(capped["success"], free["success"].as_bool().unwrap() && within, "{capped}\n{free}");
            if free_steps < budget {
                assert_eq!(capped, free, "an episode that never reaches the budget is unchanged");
            } else if capped["failure"] == "simulated-step budget spent" {
                // The search stops within the round that spent it: at most one
                // chunk (4 actions) for each of the batch's 4 leaves past the budget.
                assert!((budget..budget + 16).contains(&steps), "{steps} against {budget}: {capped}");
                cut += 1;
            }
        }
        assert!(cut > 0, "a quarter of the episodes or more simulated over {budget} steps without it: {capped:?}");
    }
}

#[test]
fn with_follow_policy_a_spent_budget_hands_the_episode_to_the_policy_where_it_would_have_failed() {
    let (free, spent) = unbudgeted("handover-free");
    let budget = spent[spent.len() / 4];
    let with = |name: &str, on_spent: &str| {
        let extra = [format!("episode.max_sim_steps={budget}"), format!("episode.on_budget_spent=\"{on_spent}\"")];
        without_fingerprints(budgeted(name, &extra))
    };
    let (failing, following) = (with("handover-fail", "fail"), with("handover-follow", "follow_policy"));
    let mut handed_over = 0;
    for ((fail, follow), free) in failing.iter().zip(&following).zip(&free) {
        if fail["failure"] != "simulated-step budget spent" {
            // The budget cut nothing: the two settings ran the same episode.
            assert_eq!(fail, follow);
            assert!(follow.get("policy_from_step").is_none(), "{follow}");
            continue;
        }
        // The same search up to the step where one failed, then no more of it.
        for searched in ["sim_steps", "nodes", "iterations", "solved_decisions"] {
            assert_eq!(follow[searched], fail[searched], "{searched}: {follow}\n{fail}");
        }
        assert_ne!(follow["failure"], "simulated-step budget spent");
        assert!(free["sim_steps"].as_u64().unwrap() >= budget);
        match follow.get("policy_from_step") {
            // Its plan reached the goal by simulating past the budget, a
            // success that only "fail" refuses.
            None => assert!(follow["success"] == true && follow["steps"] == fail["steps"], "{follow}\n{fail}"),
            // It went on with the policy alone from where the other failed.
            Some(step) => {
                assert_eq!(step, &fail["steps"], "{follow}\n{fail}");
                assert!(follow["steps"].as_u64() > fail["steps"].as_u64(), "{follow}");
                handed_over += 1;
            }
        }
    }
    assert!(handed_over > 0, "no episode went on with the policy after {budget} simulated steps");

    // The policy alone has no search to stop: a spent time limit fails its
    // episodes, or leaves them as they run without one.
    let (toy, alone) = (toy_config(), ["experiment.modes=[\"vla_only\"]", "experiment.init_states=\"0..4\""]);
    let unlimited =
        without_fingerprints(run("alone-free", &toy, &[&alone[..], &["episode.time_limit_s=inf"]].concat()));
    let timed = |name: &str, on_spent: &str| {
        let extra = format!("episode.on_budget_spent=\"{on_spent}\"");
        without_fingerprints(run(name, &toy, &[&alone[..], &["episode.time_limit_s=1e-9", &extra]].concat()))
    };
    assert!(timed("alone-fail", "fail").iter().all(|r| r["failure"] == "episode time limit reached"));
    let followed = timed("alone-follow", "follow_policy");
    let outcomes = |records: &[serde_json::Value]| -> Vec<_> {
        records.iter().map(|r| (r["success"].clone(), r["steps"].clone(), r["failure"].clone())).collect()
    };
    assert_eq!(outcomes(&followed), outcomes(&unlimited));
}
