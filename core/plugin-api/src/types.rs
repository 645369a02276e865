//! The plain data plugins and the host exchange. Only their `abi` mirrors cross
//! the library boundary; plugin code never sees those.

use std::path::PathBuf;

use abi_stable::StableAbi;

/// Which of the four traits a plugin implements.
#[repr(u8)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub enum PluginKind {
    /// Implements [`crate::WorldModel`].
    WorldModel,
    /// Implements [`crate::Vla`].
    Vla,
    /// Implements [`crate::ChunkDistance`].
    ChunkDistance,
    /// Implements [`crate::SelectionRule`].
    SelectionRule,
}

impl PluginKind {
    /// The word used in messages ("world-model", "VLA", ...).
    pub fn describe(self) -> &'static str {
        match self {
            PluginKind::WorldModel => "world-model",
            PluginKind::Vla => "VLA",
            PluginKind::ChunkDistance => "distance",
            PluginKind::SelectionRule => "selection-rule",
        }
    }
}

/// What a plugin's `create` is given.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PluginContext {
    /// The plugin's own table (`[world.config]`, ...) as TOML text; parse it
    /// with [`crate::parse_plugin_config`].
    pub config_toml: String,
    /// The directory of the config file that set this plugin's section (under
    /// `extends`, the file the section comes from): resolve relative paths of
    /// the table against it.
    pub base_dir: PathBuf,
}

/// What a world model simulates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WorldInfo {
    /// Floats per action; `step` takes a multiple of this many.
    pub action_dim: u32,
    /// The tasks `reset` accepts, by index.
    pub tasks: Vec<TaskInfo>,
    /// The cameras `observe` can render. The host refuses a VLA that reads any other.
    pub cameras: Vec<CameraInfo>,
}

/// One camera a world can render.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CameraInfo {
    /// What [`VlaSpec::images`] and `observe` call it.
    pub name: String,
    /// Rows of the images `observe` returns for it.
    pub height: u32,
    /// Columns of those images.
    pub width: u32,
}

/// One task of a world.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TaskInfo {
    /// Unique within the world; what `experiment.tasks` names.
    pub name: String,
    /// The language instruction given to the VLA.
    pub instruction: String,
    /// `reset` accepts initial states `0..num_init_states`.
    pub num_init_states: u32,
    /// How the task's benchmark runs an episode; the experiment's `[episode]` overrides each.
    pub defaults: EpisodeDefaults,
    /// A digest of what the task is made of (scene, initial states, goal), recorded
    /// with results so that a changed task is not mistaken for the old one; may be empty.
    pub digest: String,
}

/// A benchmark's episode conventions, e.g. LIBERO's per-suite step limits and
/// its 10 settling steps of `[0, 0, 0, 0, 0, 0, -1]`. `None` leaves the host's default.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeDefaults {
    /// Control steps an episode may take after the wait steps.
    pub max_steps: Option<u32>,
    /// Actions of `wait_action` applied after `reset`, before the VLA acts.
    pub wait_steps: Option<u32>,
    /// `action_dim` floats.
    pub wait_action: Option<Vec<f32>>,
}

/// The result of stepping a world through some actions.
#[derive(Debug, Clone, Default, PartialEq)]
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
    pub failure: Option<String>,
}

impl StepOutcome {
    /// The goal was reached on the last of `steps_executed` actions (reward 1).
    pub fn succeeded(steps_executed: u32) -> Self {
        StepOutcome { reward: 1.0, success: true, terminal: true, steps_executed, failure: None }
    }

    /// The actions ran out with the episode still going.
    pub fn ongoing(steps_executed: u32) -> Self {
        StepOutcome { reward: 0.0, success: false, terminal: false, steps_executed, failure: None }
    }

    /// The episode ended without success, for `reason`.
    pub fn failed(reason: impl Into<String>, steps_executed: u32) -> Self {
        StepOutcome { reward: 0.0, success: false, terminal: true, steps_executed, failure: Some(reason.into()) }
    }
}

/// An RGB image.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Image {
    /// The camera's name, as in [`CameraInfo::name`].
    pub name: String,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `height x width x 3` bytes, row-major, top row first.
    pub pixels: Vec<u8>,
}

impl Image {
    /// Whether `pixels` holds exactly `height x width x 3` bytes (checked:
    /// a plugin's sizes may be anything).
    pub fn is_whole(&self) -> bool {
        let expected = (self.height as usize).checked_mul(self.width as usize).and_then(|n| n.checked_mul(3));
        expected == Some(self.pixels.len())
    }
}

/// A named float vector of an observation (`eef_pos`, `gripper_qpos`, ...).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NamedVector {
    /// Unique within an observation.
    pub name: String,
    /// Its values, in the world's units.
    pub values: Vec<f32>,
}

/// What a VLA sees at one state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observation {
    /// Only the cameras the VLA asked for ([`VlaSpec::images`]).
    pub images: Vec<Image>,
    /// Every state vector the world offers.
    pub vectors: Vec<NamedVector>,
}

impl Observation {
    /// The values of the vector called `name`.
    pub fn vector(&self, name: &str) -> Option<&[f32]> {
        self.vectors.iter().find(|v| v.name == name).map(|v| v.values.as_slice())
    }

    /// The image of camera `name`.
    pub fn image(&self, name: &str) -> Option<&Image> {
        self.images.iter().find(|i| i.name == name)
    }
}

/// What a VLA produces and reads.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VlaSpec {
    /// Actions per chunk.
    pub chunk_len: u32,
    /// Floats per action; must equal the world's.
    pub action_dim: u32,
    /// Camera names the policy reads; the world renders only these.
    pub images: Vec<String>,
    /// The chunks depend on the observations and the instruction alone, never
    /// on the seed or on earlier calls: the host may then answer a repeated
    /// observation from its cache (`episode.vla_cache`). Leave it false if unsure.
    pub deterministic: bool,
    /// A digest of what the policy computes with (its weights, its
    /// normalization), recorded with results so that a retrained model is not
    /// mistaken for the old one; may be empty.
    pub digest: String,
    /// It also estimates values ([`crate::Vla::values`]), which
    /// `search.leaf_value = "model"` and `"mixed"` need.
    pub value: bool,
}

/// The shape of one action chunk: `chunk_len` actions of `action_dim` floats.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkShape {
    /// Actions per chunk (H).
    pub chunk_len: u32,
    /// Floats per action (A).
    pub action_dim: u32,
}

impl ChunkShape {
    /// Floats per chunk.
    pub fn len(self) -> usize {
        self.chunk_len as usize * self.action_dim as usize
    }

    /// Whether a chunk holds no floats.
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
    /// Times a simulation passed through the child, counting the virtual
    /// visits of leaves still pending in a batch (`search.virtual_loss`).
    pub visits: u32,
    /// Sum of the returns backed up through this child, each measured from
    /// the parent: the child's edge reward plus the discounted rest of the
    /// path and its leaf's rollout value. Virtual visits add 0.
    pub value_sum: f64,
}

impl ChildStats {
    /// The PUCT exploration term `prior * sqrt(N) / (1 + n)` for `N` parent visits.
    pub fn exploration(&self, parent_visits: u32) -> f64 {
        self.prior * (parent_visits as f64).sqrt() / (1.0 + self.visits as f64)
    }

    /// `value_sum / visits`, 0 before the first visit.
    pub fn mean_value(&self) -> f64 {
        if self.visits == 0 {
            0.0
        } else {
            self.value_sum / self.visits as f64
        }
    }
}

/// The child with the highest score: what a selection rule returns. Exact ties
/// go to the higher prior, then to the lower index (as the reference code does).
pub fn argmax(children: &[ChildStats], scores: impl IntoIterator<Item = f64>) -> usize {
    let mut best: Option<(usize, f64)> = None;
    for (i, score) in scores.into_iter().enumerate() {
        let better = match best {
            None => true,
            Some((b, best_score)) => {
                score > best_score || (score == best_score && children[i].prior > children[b].prior)
            }
        };
        if better {
            best = Some((i, score));
        }
    }
    best.map_or(0, |(i, _)| i)
}

/// A world's state as named arrays of f64, in a form another implementation
/// of the same scene can import: how a real world hands its state to the
/// search world at every decision. The names are the world's; MuJoCo worlds
/// use the ones in docs/plugins.md ("qpos", "qvel", "controller/gripper", ...).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PortableState {
    /// Unique names, in the world's order.
    pub fields: Vec<StateField>,
}

/// One array of a [`PortableState`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StateField {
    /// E.g. `qpos`.
    pub name: String,
    /// Its values.
    pub values: Vec<f64>,
}

impl PortableState {
    /// The values of the field called `name`.
    pub fn get(&self, name: &str) -> Option<&[f64]> {
        self.fields.iter().find(|f| f.name == name).map(|f| f.values.as_slice())
    }

    /// The values of `name`, which must hold `len` numbers.
    pub fn expect(&self, name: &str, len: usize) -> crate::Result<&[f64]> {
        let values = self.get(name).ok_or_else(|| anyhow::anyhow!("the state has no field '{name}'"))?;
        anyhow::ensure!(
            values.len() == len,
            "state field '{name}' holds {} values, this world expects {len}",
            values.len()
        );
        Ok(values)
    }

    /// Adds (or replaces) the field `name`.
    pub fn set(&mut self, name: &str, values: Vec<f64>) {
        match self.fields.iter_mut().find(|f| f.name == name) {
            Some(field) => field.values = values,
            None => self.fields.push(StateField { name: name.into(), values }),
        }
    }
}

/// Random changes a world copy applies to its state and physics, for
/// searching under uncertainty (`search.verify`). Zero changes nothing.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Perturbation {
    /// Standard deviation of Gaussian noise added to each joint position
    /// (m or rad; quaternions are left alone).
    pub qpos: f64,
    /// Standard deviation of Gaussian noise added to each joint velocity.
    pub qvel: f64,
    /// Relative half-widths: each friction coefficient, mass (with its
    /// inertia) and joint damping is scaled by a factor drawn from
    /// `[1 - x, 1 + x]`, independently per geom, body and joint.
    pub friction: f64,
    /// See `friction`.
    pub mass: f64,
    /// See `friction`.
    pub damping: f64,
}

impl Perturbation {
    /// Whether it changes the physics parameters (not only the state).
    pub fn touches_physics(&self) -> bool {
        self.friction != 0.0 || self.mass != 0.0 || self.damping != 0.0
    }
}

/// A named running total reported by a VLA (cache hits, forward passes).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Counter {
    /// E.g. `forward_calls`.
    pub name: String,
    /// The total so far.
    pub value: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_image_is_whole_only_with_exactly_its_bytes_whatever_sizes_it_claims() {
        let image = |height, width, bytes| Image { name: "c".into(), height, width, pixels: vec![0; bytes] };
        assert!(image(2, 3, 18).is_whole());
        assert!(!image(2, 3, 17).is_whole());
        // u32::MAX^2 * 3 overflows 64 bits: no wrap-around may pass for a small size.
        assert!(!image(u32::MAX, u32::MAX, 0).is_whole());
        assert!(!image(1 << 31, 1 << 31, 0).is_whole());
    }
}
