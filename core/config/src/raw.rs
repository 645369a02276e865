//! Stage one: the TOML file as plain optional values, checked only for shape.
//! Every struct denies unknown keys, so a misspelt key is reported with its line.

use serde::Deserialize;

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawConfig {
    /// A config this one is layered over, relative to this file.
    pub extends: Option<String>,
    pub experiment: Option<RawExperiment>,
    pub world: Option<RawPlugin>,
    /// The world episodes execute in, when it is not the search world `[world]`.
    pub real_world: Option<RawPlugin>,
    pub vla: Option<RawPlugin>,
    pub distance: Option<RawPlugin>,
    pub selection: Option<RawPlugin>,
    pub library: Option<RawLibrary>,
    pub search: Option<RawSearch>,
    pub episode: Option<RawEpisode>,
    /// Dotted key -> list of values; the grid of their combinations is run.
    pub sweep: Option<toml::Table>,
    /// Name -> dotted key -> value: one-at-a-time changes, each run beside the base.
    pub ablations: Option<toml::Table>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawExperiment {
    pub name: Option<String>,
    pub modes: Option<Vec<String>>,
    pub seeds: Option<Vec<u64>>,
    pub tasks: Option<Vec<String>>,
    pub init_states: Option<RawInitStates>,
    pub workers: Option<usize>,
    pub order: Option<String>,
    pub out: Option<String>,
    pub save_actions: Option<bool>,
    pub videos: Option<String>,
    pub video_camera: Option<String>,
    pub video_fps: Option<u32>,
    pub on_episode_error: Option<String>,
    pub isolation: Option<String>,
    pub retry_crashed: Option<bool>,
    pub worker_memory_mb: Option<u64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum RawInitStates {
    List(Vec<u32>),
    /// `"all"` or a range `"0..20"`.
    Text(String),
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPlugin {
    /// A built-in plugin name, or a path to a plugin library.
    pub plugin: Option<String>,
    /// The plugin's own settings, handed to it as they are.
    pub config: Option<toml::Table>,
    /// Seconds one call into the plugin may take before it is abandoned.
    pub timeout_s: Option<f64>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawLibrary {
    pub path: Option<String>,
    pub stats: Option<String>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSearch {
    pub iterations: Option<u32>,
    pub candidates: Option<usize>,
    pub max_depth: Option<u32>,
    pub max_rollout_steps: Option<u32>,
    pub chunk_steps: Option<u32>,
    pub expansions_per_iteration: Option<u32>,
    pub alpha_beta: Option<f64>,
    pub alpha_psi: Option<f64>,
    pub epsilon: Option<f64>,
    pub prior_epsilon: Option<f64>,
    pub include_vla_chunk: Option<bool>,
    pub proposal: Option<String>,
    pub proposal_sampling: Option<String>,
    pub prior: Option<String>,
    pub rollout: Option<String>,
    pub leaf_value: Option<String>,
    pub mixed_rollout_steps: Option<u32>,
    pub mixed_weight: Option<f64>,
    pub gamma: Option<f64>,
    pub stop_on_success: Option<bool>,
    pub temperature: Option<f64>,
    pub decision_time_s: Option<f64>,
    pub parallel_leaves: Option<u32>,
    pub virtual_loss: Option<u32>,
    pub threads: Option<u32>,
    pub reuse_tree: Option<bool>,
    pub verify: Option<RawVerify>,
    pub dump_trees: Option<String>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawVerify {
    pub copies: Option<u32>,
    pub min_successes: Option<u32>,
    pub qpos: Option<f64>,
    pub qvel: Option<f64>,
    pub friction: Option<f64>,
    pub mass: Option<f64>,
    pub damping: Option<f64>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawEpisode {
    pub max_steps: Option<u32>,
    pub wait_steps: Option<u32>,
    pub wait_action: Option<Vec<f32>>,
    pub replan_steps: Option<u32>,
    pub time_limit_s: Option<f64>,
    pub max_sim_steps: Option<u64>,
    pub on_budget_spent: Option<String>,
    pub vla_cache: Option<bool>,
}
