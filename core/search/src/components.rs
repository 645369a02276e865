//! Thin checked wrappers around the plugin objects the search drives: they
//! turn plugin errors into [`SearchError`], validate what comes back, and count
//! the work done.

use std::collections::BTreeMap;
use std::fmt;

use vlaps_plugin_api::abi_stable::std_types::{RSlice, RStr, RString};
use vlaps_plugin_api::{ChunkShape, EpisodeDefaults, Observation, StepOutcome, VlaBox, WorldModelBox};

#[derive(Debug, Clone, PartialEq)]
pub enum SearchError {
    World(String),
    Vla(String),
    Selection(String),
    /// The parts handed to the search do not fit together.
    Setup(String),
}

impl fmt::Display for SearchError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SearchError::World(m) => write!(f, "world model: {m}"),
            SearchError::Vla(m) => write!(f, "VLA: {m}"),
            SearchError::Selection(m) => write!(f, "selection rule: {m}"),
            SearchError::Setup(m) => write!(f, "setup: {m}"),
        }
    }
}

impl std::error::Error for SearchError {}

/// A world model plus a count of the actions it simulated.
pub struct Sim<'a> {
    world: &'a mut WorldModelBox,
    pub action_dim: usize,
    pub steps: u64,
}

impl<'a> Sim<'a> {
    pub fn new(world: &'a mut WorldModelBox) -> Self {
        let action_dim = world.info().action_dim as usize;
        Sim { world, action_dim, steps: 0 }
    }

    pub fn step(&mut self, actions: &[f32]) -> Result<StepOutcome, SearchError> {
        let outcome = self.world.step(RSlice::from_slice(actions)).into_result().map_err(world_error)?;
        self.steps += outcome.steps_executed as u64;
        Ok(outcome)
    }

    pub fn save(&self) -> Result<Vec<u8>, SearchError> {
        self.world.save_state().into_result().map(|v| v.into_vec()).map_err(world_error)
    }

    pub fn restore(&mut self, state: &[u8]) -> Result<(), SearchError> {
        self.world.restore_state(RSlice::from_slice(state)).into_result().map_err(world_error)
    }

    pub fn observe(&mut self, images: &[RString]) -> Result<Observation, SearchError> {
        self.world.observe(RSlice::from_slice(images)).into_result().map_err(world_error)
    }

    pub fn instruction(&self) -> String {
        self.world.instruction().into_string()
    }

    pub fn task_defaults(&self, task: u32) -> Result<EpisodeDefaults, SearchError> {
        let info = self.world.info();
        info.tasks.get(task as usize).map(|t| t.defaults.clone()).ok_or_else(|| {
            SearchError::World(format!("task index {task} out of range ({} tasks)", info.tasks.len()))
        })
    }
}

fn world_error(message: RString) -> SearchError {
    SearchError::World(message.into_string())
}

/// A VLA whose every chunk is checked for shape and finiteness.
pub struct Policy<'a> {
    vla: &'a mut VlaBox,
    pub shape: ChunkShape,
    pub images: Vec<RString>,
    pub calls: u64,
}

impl<'a> Policy<'a> {
    pub fn new(vla: &'a mut VlaBox) -> Self {
        let spec = vla.spec();
        let shape = ChunkShape { steps: spec.chunk_len, action_dim: spec.action_dim };
        Policy { vla, shape, images: spec.images.into_vec(), calls: 0 }
    }

    /// The plugin's running totals (cache hits and the like).
    pub fn counters(&self) -> BTreeMap<String, u64> {
        self.vla.counters().into_iter().map(|c| (c.name.into_string(), c.value)).collect()
    }

    /// One chunk per observation, in the world's action space.
    pub fn chunks(
        &mut self,
        observations: &[Observation],
        instruction: &str,
        seed: u64,
    ) -> Result<Vec<Vec<f32>>, SearchError> {
        self.calls += 1;
        let flat = self
            .vla
            .predict(RSlice::from_slice(observations), RStr::from_str(instruction), seed)
            .into_result()
            .map_err(|m| SearchError::Vla(m.into_string()))?;
        let len = self.shape.len();
        if flat.len() != observations.len() * len {
            return Err(SearchError::Vla(format!(
                "returned {} values for a batch of {} chunks of {} x {} (expected {})",
                flat.len(),
                observations.len(),
                self.shape.steps,
                self.shape.action_dim,
                observations.len() * len
            )));
        }
        if let Some(i) = flat.iter().position(|x| !x.is_finite()) {
            let a = self.shape.action_dim as usize;
            return Err(SearchError::Vla(format!(
                "returned a non-finite action ({}) in chunk {}, step {}, dimension {}",
                flat[i],
                i / len,
                (i % len) / a,
                i % a
            )));
        }
        Ok(flat.chunks(len).map(<[f32]>::to_vec).collect())
    }
}
