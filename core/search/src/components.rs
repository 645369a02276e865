//! Thin checked wrappers around the plugin objects the search drives: they
//! turn plugin errors into [`SearchError`], validate what comes back, and count
//! the work done.

use std::collections::BTreeMap;
use std::fmt;
use std::time::{Duration, Instant};

use vlaps_plugin_api::{ChunkShape, EpisodeDefaults, Observation, StepOutcome, Vla, WorldModel};

#[derive(Debug, Clone, PartialEq)]
pub enum SearchError {
    World(String),
    Vla(String),
    Selection(String),
    Distance(String),
    /// The parts handed to the search do not fit together.
    Setup(String),
}

impl fmt::Display for SearchError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SearchError::World(m) => write!(f, "world model: {m}"),
            SearchError::Vla(m) => write!(f, "VLA: {m}"),
            SearchError::Selection(m) => write!(f, "selection rule: {m}"),
            SearchError::Distance(m) => write!(f, "distance: {m}"),
            SearchError::Setup(m) => write!(f, "setup: {m}"),
        }
    }
}

impl std::error::Error for SearchError {}

/// A world model plus a count of the actions it simulated.
pub struct Sim<'a> {
    world: &'a mut dyn WorldModel,
    pub action_dim: usize,
    pub steps: u64,
    /// Wall time inside `step`, and inside `observe` (rendering included).
    pub step_time: Duration,
    pub observe_time: Duration,
}

impl<'a> Sim<'a> {
    pub fn new(world: &'a mut dyn WorldModel) -> Result<Self, SearchError> {
        let action_dim = world.info().map_err(world_error)?.action_dim as usize;
        Ok(Sim { world, action_dim, steps: 0, step_time: Duration::ZERO, observe_time: Duration::ZERO })
    }

    pub fn step(&mut self, actions: &[f32]) -> Result<StepOutcome, SearchError> {
        let start = Instant::now();
        let outcome = self.world.step(actions).map_err(world_error);
        self.step_time += start.elapsed();
        let outcome = outcome?;
        self.steps += outcome.steps_executed as u64;
        Ok(outcome)
    }

    pub fn save(&self) -> Result<Vec<u8>, SearchError> {
        self.world.save_state().map_err(world_error)
    }

    pub fn restore(&mut self, state: &[u8]) -> Result<(), SearchError> {
        self.world.restore_state(state).map_err(world_error)
    }

    pub fn observe(&mut self, images: &[String]) -> Result<Observation, SearchError> {
        let start = Instant::now();
        let observation = self.world.observe(images).map_err(world_error);
        self.observe_time += start.elapsed();
        observation
    }

    pub fn instruction(&self) -> Result<String, SearchError> {
        self.world.instruction().map_err(world_error)
    }

    pub fn task_defaults(&self, task: u32) -> Result<EpisodeDefaults, SearchError> {
        let info = self.world.info().map_err(world_error)?;
        info.tasks.get(task as usize).map(|t| t.defaults.clone()).ok_or_else(|| {
            SearchError::World(format!("task index {task} out of range ({} tasks)", info.tasks.len()))
        })
    }
}

pub(crate) fn world_error(error: anyhow::Error) -> SearchError {
    SearchError::World(format!("{error:#}"))
}

fn vla_error(error: anyhow::Error) -> SearchError {
    SearchError::Vla(format!("{error:#}"))
}

/// A VLA whose every chunk is checked for shape and finiteness.
pub struct Policy<'a> {
    vla: &'a mut dyn Vla,
    pub shape: ChunkShape,
    pub images: Vec<String>,
    pub calls: u64,
    /// Wall time inside `predict`.
    pub predict_time: Duration,
    /// How many calls had each batch size.
    pub batch_sizes: BTreeMap<usize, u64>,
    /// Summed over rollouts: how long each one's observation waited for the
    /// rest of its batch before the query went out.
    pub batch_wait: Duration,
}

impl<'a> Policy<'a> {
    pub fn new(vla: &'a mut dyn Vla) -> Result<Self, SearchError> {
        let spec = vla.spec().map_err(vla_error)?;
        let shape = ChunkShape { steps: spec.chunk_len, action_dim: spec.action_dim };
        Ok(Policy { vla, shape, images: spec.images, calls: 0, predict_time: Duration::ZERO, batch_sizes: BTreeMap::new(), batch_wait: Duration::ZERO })
    }

    /// The plugin's running totals (cache hits and the like).
    pub fn counters(&self) -> Result<BTreeMap<String, u64>, SearchError> {
        Ok(self.vla.counters().map_err(vla_error)?.into_iter().map(|c| (c.name, c.value)).collect())
    }

    /// One chunk per observation, in the world's action space.
    pub fn chunks(
        &mut self,
        observations: &[Observation],
        instruction: &str,
        seed: u64,
    ) -> Result<Vec<Vec<f32>>, SearchError> {
        self.calls += 1;
        *self.batch_sizes.entry(observations.len()).or_insert(0) += 1;
        let start = Instant::now();
        let flat = self.vla.predict(observations, instruction, seed).map_err(vla_error);
        self.predict_time += start.elapsed();
        let flat = flat?;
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
