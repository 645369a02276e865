//! Plain data that crosses the plugin boundary.

use abi_stable::{
    std_types::{ROption, RString, RVec},
    StableAbi,
};

#[repr(u8)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub enum PluginKind {
    WorldModel,
    Vla,
    Distance,
    Selection,
}

impl PluginKind {
    pub fn describe(self) -> &'static str {
        match self {
            PluginKind::WorldModel => "world-model",
            PluginKind::Vla => "VLA",
            PluginKind::Distance => "distance",
            PluginKind::Selection => "selection-rule",
        }
    }
}

/// Given to a plugin's `create`.
#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct PluginContext {
    /// The plugin's own table from the experiment config, as TOML text.
    pub config_toml: RString,
    /// The directory of the experiment config; relative paths in the table are relative to it.
    pub base_dir: RString,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq)]
pub struct TaskInfo {
    pub name: RString,
    pub instruction: RString,
    pub num_init_states: u32,
    /// How the task's benchmark runs an episode; the experiment's `[episode]` overrides each.
    pub defaults: EpisodeDefaults,
    /// A digest of what the task is made of (scene, initial states, goal), recorded
    /// with results so that a changed task is not mistaken for the old one; may be empty.
    pub digest: RString,
}

/// A benchmark's episode conventions, e.g. LIBERO's per-suite step limits and
/// its 10 settling steps of `[0, 0, 0, 0, 0, 0, -1]`.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Default, PartialEq)]
pub struct EpisodeDefaults {
    pub max_steps: ROption<u32>,
    pub wait_steps: ROption<u32>,
    pub wait_action: ROption<RVec<f32>>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq)]
pub struct WorldInfo {
    pub action_dim: u32,
    pub tasks: RVec<TaskInfo>,
}

/// The result of stepping a world through some actions.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// Sum of rewards over the executed actions (undiscounted).
    pub reward: f64,
    /// The task's goal holds after the last executed action.
    pub success: bool,
    /// The episode cannot continue (success, failure, or the world's own limit).
    pub terminal: bool,
    /// How many actions ran before the chunk ran out or the episode ended.
    pub steps_executed: u32,
    /// Why the world failed (for example an unstable simulation), if it did.
    pub failure: ROption<RString>,
}

/// An RGB image, `height x width x 3`, row-major.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq)]
pub struct Image {
    pub name: RString,
    pub height: u32,
    pub width: u32,
    pub pixels: RVec<u8>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq)]
pub struct NamedVector {
    pub name: RString,
    pub values: RVec<f32>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq, Default)]
pub struct Observation {
    pub images: RVec<Image>,
    pub vectors: RVec<NamedVector>,
}

impl Observation {
    pub fn vector(&self, name: &str) -> Option<&[f32]> {
        self.vectors.iter().find(|v| v.name == name).map(|v| v.values.as_slice())
    }

    pub fn image(&self, name: &str) -> Option<&Image> {
        self.images.iter().find(|i| i.name == name)
    }
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq)]
pub struct VlaSpec {
    pub chunk_len: u32,
    pub action_dim: u32,
    /// Camera names the policy reads; the world renders only these.
    pub images: RVec<RString>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkShape {
    pub steps: u32,
    pub action_dim: u32,
}

impl ChunkShape {
    pub fn len(self) -> usize {
        self.steps as usize * self.action_dim as usize
    }

    pub fn is_empty(self) -> bool {
        self.len() == 0
    }
}

/// What a selection rule sees of one expanded child.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq)]
pub struct ChildStats {
    /// The prior psi of the child's candidate chunk.
    pub prior: f64,
    pub visits: u32,
    /// Sum of returns backed up through this child, measured from the parent.
    pub value_sum: f64,
}

impl ChildStats {
    /// The PUCT exploration term `prior * sqrt(N) / (1 + n)` for `N` parent visits.
    pub fn exploration(&self, parent_visits: u32) -> f64 {
        self.prior * (parent_visits as f64).sqrt() / (1.0 + self.visits as f64)
    }

    pub fn mean_value(&self) -> f64 {
        if self.visits == 0 {
            0.0
        } else {
            self.value_sum / self.visits as f64
        }
    }
}

impl StepOutcome {
    /// The goal was reached on the last of `steps_executed` actions (reward 1).
    pub fn succeeded(steps_executed: u32) -> Self {
        StepOutcome { reward: 1.0, success: true, terminal: true, steps_executed, failure: ROption::RNone }
    }

    /// The actions ran out with the episode still going.
    pub fn ongoing(steps_executed: u32) -> Self {
        StepOutcome { reward: 0.0, success: false, terminal: false, steps_executed, failure: ROption::RNone }
    }

    pub fn failed(reason: impl Into<String>, steps_executed: u32) -> Self {
        StepOutcome {
            reward: 0.0,
            success: false,
            terminal: true,
            steps_executed,
            failure: ROption::RSome(RString::from(reason.into())),
        }
    }
}

/// The index of the highest score, the first one on ties: what a selection rule returns.
pub fn argmax(scores: impl Iterator<Item = f64>) -> u32 {
    let mut best = (0u32, f64::NEG_INFINITY);
    for (i, score) in scores.enumerate() {
        if score > best.1 {
            best = (i as u32, score);
        }
    }
    best.0
}

/// A named running total reported by a plugin.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq)]
pub struct Counter {
    pub name: RString,
    pub value: u64,
}
