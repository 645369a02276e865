//! Zero-cost in-process fixtures for the search core's own tests and benchmarks.
//! They are not plugins and stand in for nothing real.

use vlaps_plugin_api::abi_stable::sabi_trait::TD_Opaque;
use vlaps_plugin_api::abi_stable::std_types::{RResult, RSlice, RStr, RString, RVec};
use vlaps_plugin_api::{
    argmax, ChildStats, ChunkDistance, ChunkDistanceBox, ChunkDistance_TO, ChunkShape, NamedVector, Observation,
    SelectionRule, SelectionRuleBox, SelectionRule_TO, StepOutcome, TaskInfo, Vla, VlaBox, VlaSpec, Vla_TO,
    WorldInfo, WorldModel, WorldModelBox, WorldModel_TO,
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
    pub fn boxed(goal: Option<f64>, action_dim: u32) -> WorldModelBox {
        WorldModel_TO::from_value(LineWorld { position: 0.0, goal, action_dim }, TD_Opaque)
    }
}

impl WorldModel for LineWorld {
    fn info(&self) -> WorldInfo {
        let task = TaskInfo { name: "line".into(), instruction: "go right".into(), num_init_states: 1, defaults: Default::default(), digest: "".into() };
        WorldInfo { action_dim: self.action_dim, tasks: vec![task].into() }
    }
    fn reset(&mut self, _task: u32, _init_state: u32) -> RResult<(), RString> {
        self.position = 0.0;
        RResult::ROk(())
    }
    fn save_state(&self) -> RResult<RVec<u8>, RString> {
        RResult::ROk(self.position.to_le_bytes().to_vec().into())
    }
    fn restore_state(&mut self, state: RSlice<'_, u8>) -> RResult<(), RString> {
        self.position = f64::from_le_bytes(state.as_slice().try_into().expect("8 bytes"));
        RResult::ROk(())
    }
    fn step(&mut self, actions: RSlice<'_, f32>) -> RResult<StepOutcome, RString> {
        let mut executed = 0;
        for action in actions.chunks_exact(self.action_dim as usize) {
            self.position += action[0] as f64;
            executed += 1;
            if self.goal.is_some_and(|g| self.position >= g) {
                return RResult::ROk(StepOutcome::succeeded(executed));
            }
        }
        RResult::ROk(StepOutcome::ongoing(executed))
    }
    fn observe(&mut self, _images: RSlice<'_, RString>) -> RResult<Observation, RString> {
        let position = NamedVector { name: "position".into(), values: vec![self.position as f32].into() };
        RResult::ROk(Observation { images: RVec::new(), vectors: vec![position].into() })
    }
    fn instruction(&self) -> RString {
        "go right".into()
    }
    fn fork(&self) -> RResult<WorldModelBox, RString> {
        RResult::ROk(WorldModel_TO::from_value(self.clone(), TD_Opaque))
    }
}

/// Always proposes the same chunk.
pub struct ConstantVla {
    pub chunk: Vec<f32>,
    pub shape: ChunkShape,
}

impl ConstantVla {
    pub fn boxed(chunk: Vec<f32>, shape: ChunkShape) -> VlaBox {
        Vla_TO::from_value(ConstantVla { chunk, shape }, TD_Opaque)
    }
}

impl Vla for ConstantVla {
    fn spec(&self) -> VlaSpec {
        VlaSpec { chunk_len: self.shape.steps, action_dim: self.shape.action_dim, images: RVec::new() }
    }
    fn predict(&mut self, observations: RSlice<'_, Observation>, _: RStr<'_>, _: u64) -> RResult<RVec<f32>, RString> {
        RResult::ROk(self.chunk.iter().copied().cycle().take(self.chunk.len() * observations.len()).collect())
    }
}

/// The flattened Euclidean distance, in process.
pub struct L2;

impl ChunkDistance for L2 {
    fn distances(&self, query: RSlice<'_, f32>, chunks: RSlice<'_, f32>, shape: ChunkShape) -> RVec<f64> {
        chunks.chunks_exact(shape.len()).map(|c| vlaps_distances::euclidean(&query, c)).collect()
    }
}

pub fn l2() -> ChunkDistanceBox {
    ChunkDistance_TO::from_value(L2, TD_Opaque)
}

/// PUCT with Q = 0.
pub struct Puct;

impl SelectionRule for Puct {
    fn select(&self, children: RSlice<'_, ChildStats>, parent_visits: u32) -> u32 {
        argmax(children.iter().map(|c| c.exploration(parent_visits)))
    }
}

pub fn puct() -> SelectionRuleBox {
    SelectionRule_TO::from_value(Puct, TD_Opaque)
}
