//! Thin checked wrappers around the plugin objects the search drives: they
//! turn plugin errors into [`SearchError`], validate what comes back, and count
//! the work done.

use std::collections::hash_map::DefaultHasher;
use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::hash::{Hash, Hasher};
use std::time::{Duration, Instant};

use vlaps_plugin_api::{ChunkShape, EpisodeDefaults, Observation, PortableState, StepOutcome, Vla, WorldModel};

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

    pub fn fork(&self) -> Result<Box<dyn WorldModel>, SearchError> {
        self.world.fork().map_err(world_error)
    }

    /// Exporting and importing count as stepping: world work on the way to the next step.
    pub fn export(&mut self) -> Result<PortableState, SearchError> {
        let start = Instant::now();
        let state = self.world.export_state().map_err(world_error);
        self.step_time += start.elapsed();
        state
    }

    pub fn import(&mut self, state: &PortableState) -> Result<(), SearchError> {
        let start = Instant::now();
        let imported = self.world.import_state(state).map_err(world_error);
        self.step_time += start.elapsed();
        imported
    }

    pub fn task_defaults(&self, task: u32) -> Result<EpisodeDefaults, SearchError> {
        let info = self.world.info().map_err(world_error)?;
        info.tasks
            .get(task as usize)
            .map(|t| t.defaults.clone())
            .ok_or_else(|| SearchError::World(format!("task index {task} out of range ({} tasks)", info.tasks.len())))
    }
}

pub(crate) fn world_error(error: anyhow::Error) -> SearchError {
    SearchError::World(format!("{error:#}"))
}

fn vla_error(error: anyhow::Error) -> SearchError {
    SearchError::Vla(format!("{error:#}"))
}

/// A VLA whose every chunk is checked for shape and finiteness, with the
/// episode's cache of chunks for observations seen before.
pub struct Policy<'a> {
    vla: &'a mut dyn Vla,
    pub shape: ChunkShape,
    pub images: Vec<String>,
    /// Queries made (a batch counts once), whether or not the cache answered them.
    pub calls: u64,
    /// Chunks asked for, and how many of them the cache answered; the rest
    /// the VLA computed.
    pub chunks_requested: u64,
    pub cache_hits: u64,
    /// Value queries the VLA answered (a batch counts once; those the cache
    /// answered whole are not counted).
    pub value_calls: u64,
    /// `None` when off (`episode.vla_cache = false`) or when the VLA is not deterministic.
    cache: Option<HashMap<u64, Vec<f32>>>,
    /// The same for values, under the same keys.
    value_cache: Option<HashMap<u64, f32>>,
    /// Wall time inside `predict` and `values`.
    pub predict_time: Duration,
    /// How many `predict` calls had each batch size (cache hits not included).
    pub batch_sizes: BTreeMap<usize, u64>,
    /// Summed over rollouts: how long each one's observation waited for the
    /// rest of its batch before the query went out.
    pub batch_wait: Duration,
}

impl<'a> Policy<'a> {
    /// A policy for one episode; `cache` asks for the chunk cache, which only a
    /// VLA that declares itself deterministic gets.
    pub fn new(vla: &'a mut dyn Vla, cache: bool) -> Result<Self, SearchError> {
        let spec = vla.spec().map_err(vla_error)?;
        let shape = ChunkShape { chunk_len: spec.chunk_len, action_dim: spec.action_dim };
        Ok(Policy {
            vla,
            shape,
            images: spec.images,
            calls: 0,
            chunks_requested: 0,
            cache_hits: 0,
            value_calls: 0,
            cache: (cache && spec.deterministic).then(HashMap::new),
            value_cache: (cache && spec.deterministic).then(HashMap::new),
            predict_time: Duration::ZERO,
            batch_sizes: BTreeMap::new(),
            batch_wait: Duration::ZERO,
        })
    }

    /// The plugin's own running totals.
    pub fn counters(&self) -> Result<BTreeMap<String, u64>, SearchError> {
        Ok(self.vla.counters().map_err(vla_error)?.into_iter().map(|c| (c.name, c.value)).collect())
    }

    /// One chunk per observation, in the world's action space: cached chunks
    /// where the cache has them, one `predict` for all the others.
    pub fn chunks(
        &mut self,
        observations: &[Observation],
        instruction: &str,
        seed: u64,
    ) -> Result<Vec<Vec<f32>>, SearchError> {
        self.calls += 1;
        self.chunks_requested += observations.len() as u64;
        let mut cache = self.cache.take();
        let answered =
            through_cache(&mut cache, observations, instruction, |batch| self.predict(batch, instruction, seed));
        self.cache = cache;
        let (chunks, hits) = answered?;
        self.cache_hits += hits as u64;
        Ok(chunks)
    }

    /// V(s) in [0, 1] per observation: cached values where the cache has
    /// them, one `values` call for all the others.
    pub fn values(&mut self, observations: &[Observation], instruction: &str) -> Result<Vec<f64>, SearchError> {
        let mut cache = self.value_cache.take();
        let answered =
            through_cache(&mut cache, observations, instruction, |batch| self.compute_values(batch, instruction));
        self.value_cache = cache;
        Ok(answered?.0.into_iter().map(f64::from).collect())
    }

    fn compute_values(&mut self, batch: &[Observation], instruction: &str) -> Result<Vec<f32>, SearchError> {
        self.value_calls += 1;
        let start = Instant::now();
        let computed = self.vla.values(batch, instruction).map_err(vla_error);
        self.predict_time += start.elapsed();
        let computed = computed?;
        if computed.len() != batch.len() {
            return Err(SearchError::Vla(format!(
                "returned {} values for a batch of {} observations",
                computed.len(),
                batch.len()
            )));
        }
        if let Some(i) = computed.iter().position(|v| !(0.0..=1.0).contains(v)) {
            return Err(SearchError::Vla(format!(
                "returned the value {} for observation {i} of the batch, outside [0, 1]",
                computed[i]
            )));
        }
        Ok(computed)
    }

    fn predict(
        &mut self,
        observations: &[Observation],
        instruction: &str,
        seed: u64,
    ) -> Result<Vec<Vec<f32>>, SearchError> {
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
                self.shape.chunk_len,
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

/// One answer per observation: `cache`'s where it has them (`None`: no
/// cache), one `compute` for all the others, which are then cached. Returns
/// the answers and how many the cache gave. Observations are hashed only
/// when there is a cache.
fn through_cache<T: Clone>(
    cache: &mut Option<HashMap<u64, T>>,
    observations: &[Observation],
    instruction: &str,
    compute: impl FnOnce(&[Observation]) -> Result<Vec<T>, SearchError>,
) -> Result<(Vec<T>, usize), SearchError> {
    let (keys, mut answers): (Vec<u64>, Vec<Option<T>>) = match cache {
        Some(cache) => observations
            .iter()
            .map(|o| {
                let key = cache_key(o, instruction);
                (key, cache.get(&key).cloned())
            })
            .unzip(),
        None => (Vec::new(), vec![None; observations.len()]),
    };
    let missing: Vec<usize> = (0..answers.len()).filter(|&i| answers[i].is_none()).collect();
    let hits = observations.len() - missing.len();
    if !missing.is_empty() {
        let computed = match hits {
            0 => compute(observations)?,
            _ => compute(&missing.iter().map(|&i| observations[i].clone()).collect::<Vec<_>>())?,
        };
        for (&i, answer) in missing.iter().zip(computed) {
            if let Some(cache) = cache {
                cache.insert(keys[i], answer.clone());
            }
            answers[i] = Some(answer);
        }
    }
    Ok((answers.into_iter().map(|a| a.expect("every answer was cached or computed")).collect(), hits))
}

/// A hash of exactly what the VLA is given for one chunk.
fn cache_key(observation: &Observation, instruction: &str) -> u64 {
    let mut hasher = DefaultHasher::new();
    instruction.hash(&mut hasher);
    for image in &observation.images {
        (image.name.as_str(), image.height, image.width, image.pixels.as_slice()).hash(&mut hasher);
    }
    for vector in &observation.vectors {
        vector.name.hash(&mut hasher);
        vector.values.iter().for_each(|x| x.to_bits().hash(&mut hasher));
    }
    hasher.finish()
}

#[cfg(test)]
mod tests {
    use vlaps_plugin_api::{NamedVector, Result, VlaSpec};

    use super::*;

    /// Echoes the first value of vector `x` in every action and counts what it computed.
    struct Echo {
        deterministic: bool,
        computed: Vec<usize>,
    }

    impl Vla for Echo {
        fn spec(&self) -> Result<VlaSpec> {
            Ok(VlaSpec {
                chunk_len: 2,
                action_dim: 1,
                images: Vec::new(),
                deterministic: self.deterministic,
                digest: String::new(),
                value: false,
            })
        }
        fn predict(&mut self, observations: &[Observation], _: &str, _: u64) -> Result<Vec<f32>> {
            self.computed.push(observations.len());
            Ok(observations.iter().flat_map(|o| [o.vector("x").unwrap()[0]; 2]).collect())
        }
    }

    fn at(x: f32) -> Observation {
        Observation { images: Vec::new(), vectors: vec![NamedVector { name: "x".into(), values: vec![x] }] }
    }

    #[test]
    fn a_deterministic_vla_computes_each_observation_once_per_episode() {
        let mut vla = Echo { deterministic: true, computed: Vec::new() };
        let mut policy = Policy::new(&mut vla, true).unwrap();
        assert_eq!(policy.chunks(&[at(1.0), at(2.0)], "go", 0).unwrap(), vec![vec![1.0; 2], vec![2.0; 2]]);
        // Only the new observation reaches the VLA, and answers keep their order.
        assert_eq!(
            policy.chunks(&[at(2.0), at(3.0), at(1.0)], "go", 1).unwrap(),
            vec![vec![2.0; 2], vec![3.0; 2], vec![1.0; 2]]
        );
        // The instruction is part of the key.
        policy.chunks(&[at(1.0)], "stop", 2).unwrap();
        // A fully cached query makes no call.
        policy.chunks(&[at(3.0)], "go", 3).unwrap();
        assert_eq!((policy.calls, policy.chunks_requested, policy.cache_hits), (4, 7, 3));
        assert_eq!(policy.batch_sizes, BTreeMap::from([(1, 2), (2, 1)]));
        drop(policy);
        assert_eq!(vla.computed, vec![2, 1, 1]);
    }

    #[test]
    fn a_stochastic_vla_or_a_cache_turned_off_computes_every_chunk() {
        for (deterministic, cache) in [(false, true), (true, false)] {
            let mut vla = Echo { deterministic, computed: Vec::new() };
            let mut policy = Policy::new(&mut vla, cache).unwrap();
            policy.chunks(&[at(1.0), at(1.0)], "go", 0).unwrap();
            policy.chunks(&[at(1.0)], "go", 1).unwrap();
            assert_eq!(policy.cache_hits, 0);
            drop(policy);
            assert_eq!(vla.computed, vec![2, 1]);
        }
    }
}
