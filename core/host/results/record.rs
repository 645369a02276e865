//! One line of episodes.jsonl: an episode's identity and outcome.

use serde::{Deserialize, Serialize};
use vlaps_search::EpisodeOutcome;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Identifies the episode within the experiment: variant, mode, task, init state, seed.
    pub key: String,
    /// Hash of everything the outcome depends on; equal fingerprints are run once.
    pub fingerprint: String,
    pub variant: String,
    pub mode: String,
    pub task: String,
    pub init_state: u32,
    pub seed: u64,
    /// Copied from an identical episode of another variant instead of run again.
    #[serde(default)]
    pub reused: bool,
    /// The executed actions, `(steps, action_dim)` `.npy`, relative to the output directory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actions_file: Option<String>,
    /// The decisions' trees (`search.dump_trees`), one JSON file each, relative to the output directory.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tree_files: Vec<String>,
    /// The executed episode's video (`experiment.videos`), relative to the output directory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video_file: Option<String>,
    /// The plugin error that ended the episode (`experiment.on_episode_error =
    /// "continue"`); such an episode is no result: rates leave it out and a
    /// resumed run tries it again.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The git revision of the host that wrote the record: run.json keeps the
    /// first run's, and a resume may be another build's
    /// (`--allow-changed-plugins`). Empty in records from before the field.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub git_revision: String,
    #[serde(flatten)]
    pub outcome: EpisodeOutcome,
}

#[cfg(test)]
impl EpisodeRecord {
    /// A record of task "t", initial state 0, seed 0, for tests.
    pub fn for_test(key: &str, variant: &str, mode: &str, outcome: EpisodeOutcome) -> Self {
        EpisodeRecord {
            key: key.into(),
            fingerprint: String::new(),
            variant: variant.into(),
            mode: mode.into(),
            task: "t".into(),
            init_state: 0,
            seed: 0,
            reused: false,
            actions_file: None,
            tree_files: Vec::new(),
            video_file: None,
            error: None,
            git_revision: String::new(),
            outcome,
        }
    }
}
