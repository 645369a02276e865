//! What an episode's result depends on, and nothing else: its identity. The
//! identity's hash, the fingerprint, names the episode's files, lets a resume
//! keep what is finished, and lets identical episodes of different variants run
//! once.
//!
//! Every settings field is named below, so a field added to `SearchSettings`,
//! `EpisodeSettings`, `PluginSpec` or `LibrarySpec` does not compile until it
//! is placed in the identity or left out with the reason why. A field that
//! enters must keep earlier runs' fingerprints: it enters only when its value
//! is not the one every earlier run had (see `search` and `episode`).

use std::collections::HashMap;

use anyhow::{bail, Result};
use serde_json::{json, Value};
use vlaps_config::{limits, ExperimentConfig, InitStates, LibrarySpec, PluginSpec};
use vlaps_search::{BudgetSpent, EpisodeSettings, LeafValue, Mode, ProposalSampling, SearchSettings};

use crate::prepare::Prepared;
use crate::results::EpisodeRecord;

/// The identity's layout. Version 1 is the layout the fingerprints had when
/// they hashed the settings' serde form; it is not itself hashed, so that every
/// committed run resumes. A later layout enters the hash as `"version"`.
pub const IDENTITY_VERSION: u32 = 1;

/// One episode to run: which variant, mode, task, initial state and seed.
#[derive(Debug, Clone)]
pub struct Planned {
    pub variant: usize,
    pub mode: Mode,
    pub task_index: u32,
    pub task: String,
    pub init_state: u32,
    pub seed: u64,
    /// The position of its initial state and seed in its task's rounds
    /// (`experiment.order = "rounds"`).
    pub round: usize,
    pub key: String,
    pub fingerprint: String,
}

/// The episodes of all variants, in a fixed order; refused before anything is
/// built when there would be more than [`limits::MAX_PLANNED_EPISODES`].
pub fn plan(prepared: &[Prepared]) -> Result<Vec<Planned>> {
    let count = prepared.iter().try_fold(0usize, |total, p| {
        let c = &p.config;
        let mut init_states = p.tasks.iter().map(|(_, task)| match &c.init_states {
            InitStates::All => task.num_init_states as usize,
            InitStates::List(list) => list.len(),
        });
        let per_mode = init_states.try_fold(0usize, |sum, n| sum.checked_add(n.checked_mul(c.seeds.len())?))?;
        total.checked_add(per_mode.checked_mul(c.modes.len())?)
    });
    match count {
        Some(n) if n <= limits::MAX_PLANNED_EPISODES => {}
        _ => bail!(
            "the experiment plans {} episodes (variants x modes x tasks x initial states x seeds), at most {} are allowed",
            count.map_or("more than 2^64".into(), |n| n.to_string()),
            limits::MAX_PLANNED_EPISODES
        ),
    }
    let mut planned = Vec::new();
    for (v, p) in prepared.iter().enumerate() {
        let c = &p.config;
        for &mode in &c.modes {
            let depends_on = variant_identity(p, mode);
            for (task_index, task) in &p.tasks {
                for (i, init_state) in p.init_states(task).into_iter().enumerate() {
                    for (j, &seed) in c.seeds.iter().enumerate() {
                        let episode = json!({
                            "mode": mode.name(), "task": task.name.as_str(), "task_digest": task.digest.as_str(),
                            "init": init_state, "seed": seed,
                        });
                        planned.push(Planned {
                            variant: v,
                            mode,
                            task_index: *task_index,
                            task: task.name.to_string(),
                            init_state,
                            seed,
                            round: i * c.seeds.len() + j,
                            key: episode_key(&p.name, mode, &task.name, init_state, seed),
                            fingerprint: fingerprint(&json!({"identity": episode, "config": depends_on}).to_string()),
                        });
                    }
                }
            }
        }
    }
    Ok(planned)
}

/// An episode's key in records and demonstrations: variant, mode, task, initial state, seed.
pub fn episode_key(variant: &str, mode: Mode, task: &str, init_state: u32, seed: u64) -> String {
    format!("{variant}|{}|{task}|{init_state}|{seed}", mode.name())
}

/// The records of planned episodes whose fingerprint is not the plan's for
/// their key: results of another experiment. Records of unplanned keys are
/// left out (another shard's, or a narrowed plan's).
pub fn foreign<'r>(planned: &[Planned], records: &'r [EpisodeRecord]) -> Vec<&'r EpisodeRecord> {
    let fingerprints: HashMap<&str, &str> = planned.iter().map(|p| (p.key.as_str(), p.fingerprint.as_str())).collect();
    records.iter().filter(|r| fingerprints.get(r.key.as_str()).is_some_and(|f| *f != r.fingerprint)).collect()
}

/// The whole experiment's fingerprint, shard or not: merge checks that shards
/// share it, and a resume that the directory's run.json holds it.
pub fn experiment_fingerprint(planned: &[Planned]) -> String {
    fingerprint(&planned.iter().map(|p| p.fingerprint.as_str()).collect::<Vec<_>>().join(","))
}

/// A stable 64-bit FNV-1a hash as hex, for fingerprints that must not change
/// between builds (std's hasher may).
pub fn fingerprint(text: &str) -> String {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for byte in text.bytes() {
        hash ^= byte as u64;
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{hash:016x}")
}

/// What a variant's episodes of `mode` depend on. A VLA-only episode ignores
/// the search's settings and parts, so sweep variants that differ only there
/// share it.
fn variant_identity(p: &Prepared, mode: Mode) -> Value {
    let c: &ExperimentConfig = &p.config;
    let mut shared = json!({
        "world": plugin(&c.world),
        "vla": c.vla.as_ref().map(plugin),
        "episode": episode(&c.episode),
        "chunk_steps": c.search.steps_per_edge,
        "versions": [&p.world.record.version, &p.vla.record.version],
    });
    if let (Some(spec), Some(real)) = (&c.real_world, &p.real_world) {
        shared["real_world"] = json!({"spec": plugin(spec), "version": &real.record.version});
    }
    match mode {
        Mode::VlaOnly => shared,
        Mode::Vlaps => json!({
            "shared": shared,
            "search": search(&c.search),
            "library": c.library.as_ref().map(library),
            "distance": c.distance.as_ref().map(plugin),
            "selection": c.selection.as_ref().map(plugin),
            "versions": p.plugin_records().iter().map(|r| r.version.clone()).collect::<Vec<_>>(),
        }),
    }
}

fn search(s: &SearchSettings) -> Value {
    let SearchSettings {
        iterations,
        candidates,
        max_depth,
        max_rollout_steps,
        steps_per_edge,
        expansions_per_iteration,
        alpha_beta,
        alpha_psi,
        epsilon,
        prior_epsilon,
        include_vla_chunk,
        proposal,
        proposal_sampling,
        prior,
        rollout,
        leaf_value,
        gamma,
        stop_on_success,
        temperature,
        decision_time,
        parallel_leaves,
        virtual_loss,
        threads: _, // how fast the search finds, never what
        reuse_tree,
        verify,
    } = s;
    let mut identity = json!({
        "iterations": iterations, "candidates": candidates, "max_depth": max_depth,
        "max_rollout_steps": max_rollout_steps, "chunk_steps": steps_per_edge,
        "expansions_per_iteration": expansions_per_iteration, "alpha_beta": alpha_beta, "alpha_psi": alpha_psi,
        "epsilon": epsilon, "prior_epsilon": prior_epsilon, "include_vla_chunk": include_vla_chunk,
        "proposal": proposal, "prior": prior, "rollout": rollout, "gamma": gamma,
        "stop_on_success": stop_on_success, "temperature": temperature, "decision_time": decision_time,
        "parallel_leaves": parallel_leaves, "virtual_loss": virtual_loss, "reuse_tree": reuse_tree,
        // Version 1 held the thread count, always as 1.
        "threads": 1,
    });
    // Added after the first runs: present only where they change something.
    if *proposal_sampling != ProposalSampling::Mixture {
        identity["proposal_sampling"] = json!(proposal_sampling);
    }
    if let Some(verify) = verify {
        identity["verify"] = json!(verify);
    }
    if *leaf_value != LeafValue::Rollout {
        identity["leaf_value"] = json!(leaf_value);
    }
    identity
}

fn episode(e: &EpisodeSettings) -> Value {
    let EpisodeSettings {
        max_steps,
        wait_steps,
        wait_action,
        replan_steps,
        time_limit,
        max_sim_steps,
        on_budget_spent,
        vla_cache,
        dump_trees: _,   // which trees are kept, not what the search does
        video_camera: _, // what is filmed; the real world steps one action at a time then, to the same outcome
    } = e;
    let mut identity = json!({
        "max_steps": max_steps, "wait_steps": wait_steps, "wait_action": wait_action,
        "replan_steps": replan_steps, "time_limit": time_limit,
    });
    // Added after the first runs: present only where they change something.
    if let Some(steps) = max_sim_steps {
        identity["max_sim_steps"] = json!(steps);
    }
    if *on_budget_spent != BudgetSpent::Fail {
        identity["on_budget_spent"] = json!(on_budget_spent);
    }
    // The cache changes the count of forward passes only; switched off, the
    // counts differ, so such an episode is not the same record.
    if !vla_cache {
        identity["vla_cache"] = json!(false);
    }
    identity
}

fn plugin(spec: &PluginSpec) -> Value {
    let PluginSpec {
        plugin,
        config,
        base_dir,
        timeout: _, // when a call is given up on, not what it returns
    } = spec;
    json!({"plugin": plugin, "config": config, "base_dir": base_dir})
}

fn library(spec: &LibrarySpec) -> Value {
    let LibrarySpec { path, stats } = spec;
    json!({"path": path, "stats": stats})
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::time::Duration;

    // Version 1's layout, as the settings' serde form wrote it before the
    // identity was explicit: every committed run's fingerprints rest on it.
    #[test]
    fn search_settings_enter_as_version_1_wrote_them() {
        assert_eq!(
            search(&SearchSettings { threads: 4, ..Default::default() }).to_string(),
            r#"{"alpha_beta":10.0,"alpha_psi":5.0,"candidates":10,"chunk_steps":4,"decision_time":null,"epsilon":0.1,"expansions_per_iteration":1,"gamma":1.0,"include_vla_chunk":true,"iterations":300,"max_depth":100,"max_rollout_steps":300,"parallel_leaves":1,"prior":"softmax","prior_epsilon":0.1,"proposal":"softmax","reuse_tree":true,"rollout":"vla","stop_on_success":true,"temperature":0.0,"threads":1,"virtual_loss":1}"#
        );
        let later_keys = SearchSettings {
            proposal_sampling: ProposalSampling::Reference,
            decision_time: Some(Duration::from_millis(1500)),
            verify: Some(vlaps_search::VerifySettings {
                copies: 3,
                min_successes: 2,
                perturbation: Default::default(),
            }),
            ..Default::default()
        };
        assert_eq!(
            search(&later_keys).to_string(),
            r#"{"alpha_beta":10.0,"alpha_psi":5.0,"candidates":10,"chunk_steps":4,"decision_time":{"nanos":500000000,"secs":1},"epsilon":0.1,"expansions_per_iteration":1,"gamma":1.0,"include_vla_chunk":true,"iterations":300,"max_depth":100,"max_rollout_steps":300,"parallel_leaves":1,"prior":"softmax","prior_epsilon":0.1,"proposal":"softmax","proposal_sampling":"reference","reuse_tree":true,"rollout":"vla","stop_on_success":true,"temperature":0.0,"threads":1,"verify":{"copies":3,"damping":0.0,"friction":0.0,"mass":0.0,"min_successes":2,"qpos":0.0,"qvel":0.0},"virtual_loss":1}"#
        );
    }

    #[test]
    fn episode_settings_enter_as_version_1_wrote_them() {
        let unrecorded = EpisodeSettings {
            dump_trees: vlaps_search::TreeDumps::All,
            video_camera: Some("agentview".into()),
            ..Default::default()
        };
        assert_eq!(
            episode(&unrecorded).to_string(),
            r#"{"max_steps":null,"replan_steps":null,"time_limit":{"nanos":0,"secs":600},"wait_action":null,"wait_steps":null}"#
        );
        let later_keys = EpisodeSettings {
            max_steps: Some(3),
            wait_action: Some(vec![0.5, 1.0]),
            max_sim_steps: Some(7),
            on_budget_spent: BudgetSpent::FollowPolicy,
            vla_cache: false,
            ..Default::default()
        };
        assert_eq!(
            episode(&later_keys).to_string(),
            r#"{"max_sim_steps":7,"max_steps":3,"on_budget_spent":"follow_policy","replan_steps":null,"time_limit":{"nanos":0,"secs":600},"vla_cache":false,"wait_action":[0.5,1.0],"wait_steps":null}"#
        );
    }

    #[test]
    fn a_plugin_enters_without_its_timeout() {
        let spec = PluginSpec {
            plugin: "mujoco".into(),
            config: toml::from_str("a = 1\nb = [\"x\"]").unwrap(),
            base_dir: "configs".into(),
            timeout: Some(Duration::from_secs(3)),
        };
        assert_eq!(plugin(&spec).to_string(), r#"{"base_dir":"configs","config":{"a":1,"b":["x"]},"plugin":"mujoco"}"#);
    }

    #[test]
    fn fingerprint_is_stable() {
        assert_eq!(fingerprint(""), "cbf29ce484222325");
        assert_eq!(fingerprint("a"), "af63dc4c8601ec8c");
    }
}
