//! The search world and its forks: batches of world jobs run concurrently, one
//! thread per world copy, with results in job order so that nothing a search
//! computes depends on the number of threads.

use std::time::{Duration, Instant};

use vlaps_plugin_api::{Observation, Perturbation, StepOutcome, WorldModel};

use crate::components::{world_error, SearchError, Sim};

/// One unit of world work: restore a state, apply actions, save the state, and
/// observe if the episode goes on.
#[derive(Debug, Clone)]
pub struct WorldJob {
    /// Which line of play this job continues (a tree node's id). A world that
    /// ran the same line last is already in `state` and skips the restore.
    pub line: usize,
    pub state: Vec<u8>,
    pub actions: Vec<f32>,
    pub observe: Observe,
}

/// Whether a job observes after stepping; never once the step ended the episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Observe {
    Never,
    /// Whenever the episode goes on (a new tree node: the VLA is asked there).
    Always,
    /// If the step executed fewer than this many actions: a rollout that has
    /// steps left after it asks the VLA for its next chunk.
    Below(u32),
    /// If the step executed this many actions: a rollout cut there is valued.
    Reaching(u32),
}

#[derive(Debug, Clone)]
pub struct WorldResult {
    pub outcome: StepOutcome,
    /// The state after the step.
    pub state: Vec<u8>,
    pub observation: Option<Observation>,
    /// When the job finished, for the time its observation waited on the batch.
    pub finished: Instant,
}

/// The search's world copies. Job `i` of a batch runs on copy `slot % copies`
/// where `slot` is given by the caller, so a line of play that keeps its slot
/// keeps its world and never needs a restore.
pub struct Worlds<'a> {
    sims: Vec<Sim<'a>>,
    /// The line of play each copy holds (its last job's), if any.
    holding: Vec<Option<usize>>,
    images: Vec<String>,
    /// Wall time the search waited for world work.
    pub wall_time: Duration,
}

impl<'a> Worlds<'a> {
    /// `copies` must hold at least one world, all in the same task; `images`
    /// are the cameras observations render.
    pub fn new(copies: Vec<&'a mut dyn WorldModel>, images: Vec<String>) -> Result<Self, SearchError> {
        if copies.is_empty() {
            return Err(SearchError::Setup("a search needs at least one world copy".into()));
        }
        let sims = copies.into_iter().map(Sim::new).collect::<Result<Vec<_>, _>>()?;
        let holding = vec![None; sims.len()];
        Ok(Worlds { sims, holding, images, wall_time: Duration::ZERO })
    }

    pub fn action_dim(&self) -> usize {
        self.sims[0].action_dim
    }

    /// Actions simulated, over all copies.
    pub fn steps(&self) -> u64 {
        self.sims.iter().map(|s| s.steps).sum()
    }

    /// Thread time inside `step` and inside `observe`, over all copies.
    pub fn step_time(&self) -> Duration {
        self.sims.iter().map(|s| s.step_time).sum()
    }

    pub fn observe_time(&self) -> Duration {
        self.sims.iter().map(|s| s.observe_time).sum()
    }

    pub fn instruction(&self) -> Result<String, SearchError> {
        self.sims[0].instruction()
    }

    /// Forgets which line of play each copy holds: line ids are node ids, which
    /// a new tree numbers afresh.
    pub fn forget(&mut self) {
        self.holding.iter_mut().for_each(|h| *h = None);
    }

    /// The observation at `state`, on the first copy.
    pub fn observe_at(&mut self, state: &[u8]) -> Result<Observation, SearchError> {
        let start = Instant::now();
        self.holding[0] = None;
        let sim = &mut self.sims[0];
        let observation = sim.restore(state).and_then(|()| sim.observe(&self.images));
        self.wall_time += start.elapsed();
        observation
    }

    /// Replays `actions` from `state` on one fresh fork per seed, each
    /// perturbed with its seed, the forks spread over the copies' threads;
    /// the outcomes in seed order. Forks, so the copies' physics stay unperturbed.
    pub fn replay_perturbed(
        &mut self,
        state: &[u8],
        actions: &[f32],
        perturbation: &Perturbation,
        seeds: &[u64],
    ) -> Result<Vec<StepOutcome>, SearchError> {
        let start = Instant::now();
        let mut forks = Vec::with_capacity(seeds.len());
        for i in 0..seeds.len() {
            forks.push(self.sims[i % self.sims.len()].fork()?);
        }
        let check = |fork: &mut Box<dyn WorldModel>, seed: u64| -> Result<StepOutcome, SearchError> {
            fork.restore_state(state)
                .and_then(|()| fork.perturb(perturbation, seed))
                .and_then(|()| fork.step(actions))
                .map_err(world_error)
        };
        let copies = self.sims.len().min(seeds.len()).max(1);
        let mut lanes: Vec<Vec<(usize, &mut Box<dyn WorldModel>)>> = (0..copies).map(|_| Vec::new()).collect();
        for (i, fork) in forks.iter_mut().enumerate() {
            lanes[i % copies].push((i, fork));
        }
        let outcomes = in_lanes(lanes, |lane| lane.into_iter().map(|(i, fork)| (i, check(fork, seeds[i]))).collect());
        self.wall_time += start.elapsed();
        outcomes.into_iter().collect()
    }

    /// Runs `jobs` (each with its slot) and returns their results in job order.
    /// The first error in job order is returned, whichever thread met it first.
    pub fn run(&mut self, jobs: Vec<(usize, WorldJob)>) -> Result<Vec<WorldResult>, SearchError> {
        let start = Instant::now();
        let copies = self.sims.len();
        let mut queues: Vec<Vec<(usize, WorldJob)>> = vec![Vec::new(); copies];
        for (order, (slot, job)) in jobs.into_iter().enumerate() {
            queues[slot % copies].push((order, job));
        }
        let images = &self.images;
        let lanes = self.sims.iter_mut().zip(self.holding.iter_mut()).zip(queues).filter(|(_, q)| !q.is_empty());
        let results = in_lanes(lanes.collect(), |((sim, holding), queue)| run_queue(sim, holding, queue, images));
        self.wall_time += start.elapsed();
        results.into_iter().collect()
    }
}

/// Runs each lane's items on a thread of its own (the first on the calling
/// thread; a single lane runs without threads) and returns every item's result
/// by its order number, so that nothing depends on which thread finished first.
fn in_lanes<L: Send, R: Send>(lanes: Vec<L>, run: impl Fn(L) -> Vec<(usize, R)> + Sync) -> Vec<R> {
    let mut results = Vec::new();
    let run = &run;
    let mut lanes = lanes.into_iter();
    let own = lanes.next();
    std::thread::scope(|scope| {
        let handles: Vec<_> = lanes.map(|lane| scope.spawn(move || run(lane))).collect();
        if let Some(lane) = own {
            results.extend(run(lane));
        }
        for handle in handles {
            // A panic in a world thread is re-raised here, in the episode's own thread.
            results.extend(handle.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)));
        }
    });
    results.sort_by_key(|(order, _)| *order);
    results.into_iter().map(|(_, result)| result).collect()
}

/// One copy's jobs, in order; after an error the rest are skipped.
fn run_queue(
    sim: &mut Sim<'_>,
    holding: &mut Option<usize>,
    queue: Vec<(usize, WorldJob)>,
    images: &[String],
) -> Vec<(usize, Result<WorldResult, SearchError>)> {
    let mut results = Vec::with_capacity(queue.len());
    for (order, job) in queue {
        let result = run_job(sim, holding, job, images);
        let failed = result.is_err();
        results.push((order, result));
        if failed {
            *holding = None;
            break;
        }
    }
    results
}

fn run_job(
    sim: &mut Sim<'_>,
    holding: &mut Option<usize>,
    job: WorldJob,
    images: &[String],
) -> Result<WorldResult, SearchError> {
    if *holding != Some(job.line) {
        sim.restore(&job.state)?;
    }
    *holding = Some(job.line);
    let outcome = sim.step(&job.actions)?;
    let state = sim.save()?;
    let ongoing = !outcome.success && !outcome.terminal;
    let wanted = match job.observe {
        Observe::Never => false,
        Observe::Always => true,
        Observe::Below(limit) => outcome.steps_executed < limit,
        Observe::Reaching(limit) => outcome.steps_executed >= limit,
    };
    let observation = if ongoing && wanted { Some(sim.observe(images)?) } else { None };
    Ok(WorldResult { outcome, state, observation, finished: Instant::now() })
}
