//! Zero-cost in-process fixtures for the search core's own tests and benchmarks.
//! They are not plugins and stand in for nothing real.

use vlaps_plugin_api::{
    argmax, ChildStats, ChunkDistance, ChunkShape, NamedVector, Observation, Result, SelectionRule, StepOutcome,
    TaskInfo, Vla, VlaSpec, WorldInfo, WorldModel,
};

/// A 1-D world: each action adds its first component to the position; reaching
/// `goal` (from below) is a success with reward 1. `goal = None` never succeeds.
#[derive(Debug, Clone)]
pub struct LineWorld {
    pub position: f64,
    pub goal: Option<f64>,
    pub action_dim: u32,
}

impl LineWorld {
    pub fn new(goal: Option<f64>, action_dim: u32) -> Self {
        LineWorld { position: 0.0, goal, action_dim }
    }
}

impl WorldModel for LineWorld {
    fn info(&self) -> Result<WorldInfo> {
        let task =
            TaskInfo { name: "line".into(), instruction: "go right".into(), num_init_states: 1, ..Default::default() };
        Ok(WorldInfo { action_dim: self.action_dim, tasks: vec![task], cameras: Vec::new() })
    }
    fn reset(&mut self, _task: u32, _init_state: u32) -> Result<()> {
        self.position = 0.0;
        Ok(())
    }
    fn save_state(&self) -> Result<Vec<u8>> {
        Ok(self.position.to_le_bytes().to_vec())
    }
    fn restore_state(&mut self, state: &[u8]) -> Result<()> {
        self.position = f64::from_le_bytes(state.try_into()?);
        Ok(())
    }
    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
        let mut executed = 0;
        for action in actions.chunks_exact(self.action_dim as usize) {
            self.position += action[0] as f64;
            executed += 1;
            if self.goal.is_some_and(|g| self.position >= g) {
                return Ok(StepOutcome::succeeded(executed));
            }
        }
        Ok(StepOutcome::ongoing(executed))
    }
    fn observe(&mut self, _images: &[String]) -> Result<Observation> {
        let position = NamedVector { name: "position".into(), values: vec![self.position as f32] };
        Ok(Observation { images: Vec::new(), vectors: vec![position] })
    }
    fn instruction(&self) -> Result<String> {
        Ok("go right".into())
    }
    fn fork(&self) -> Result<Box<dyn WorldModel>> {
        Ok(Box::new(self.clone()))
    }
}

/// Always proposes the same chunk; with `value`, values an observation by it.
pub struct ConstantVla {
    pub chunk: Vec<f32>,
    pub shape: ChunkShape,
    pub value: Option<fn(&Observation) -> f32>,
}

impl Vla for ConstantVla {
    fn spec(&self) -> Result<VlaSpec> {
        Ok(VlaSpec {
            chunk_len: self.shape.chunk_len,
            action_dim: self.shape.action_dim,
            images: Vec::new(),
            deterministic: true,
            digest: String::new(),
            value: self.value.is_some(),
        })
    }
    fn predict(&mut self, observations: &[Observation], _: &str, _: u64) -> Result<Vec<f32>> {
        Ok(self.chunk.iter().copied().cycle().take(self.chunk.len() * observations.len()).collect())
    }
    fn values(&mut self, observations: &[Observation], _: &str) -> Result<Vec<f32>> {
        let value = self.value.ok_or_else(|| vlaps_plugin_api::anyhow!("no value"))?;
        Ok(observations.iter().map(value).collect())
    }
}

/// The flattened Euclidean distance, in process.
pub struct L2;

impl ChunkDistance for L2 {
    fn distances(&self, query: &[f32], chunks: &[f32], shape: ChunkShape) -> Result<Vec<f64>> {
        Ok(chunks.chunks_exact(shape.len()).map(|c| vlaps_distances::euclidean(query, c)).collect())
    }
}

/// PUCT with Q = 0.
pub struct Puct;

impl SelectionRule for Puct {
    fn select(&self, children: &[ChildStats], parent_visits: u32) -> Result<usize> {
        Ok(argmax(children, children.iter().map(|c| c.exploration(parent_visits))))
    }
}
