//! The receding-horizon loop on the "real" world: search (or ask the VLA),
//! execute, repeat until success or the step limit.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use vlaps_plugin_api::{ChunkDistance, EpisodeDefaults, Image, SelectionRule, StepOutcome, Vla, WorldModel};

use crate::components::{world_error, Policy, SearchError, Sim};
use crate::library::ChunkLibrary;
use crate::rng::Rng;
use crate::search::{search, DecisionBudget, SearchParts};
use crate::settings::SearchSettings;
use crate::tree::{Tree, TreeDump};
use crate::worlds::Worlds;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Tree search with the world model.
    Vlaps,
    /// The VLA alone, as usually deployed.
    VlaOnly,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Vlaps => "vlaps",
            Mode::VlaOnly => "vla_only",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSettings {
    /// Control steps after the wait steps. `None`, like the two below: the task's
    /// own default (LIBERO's per-suite limits), else `DEFAULT_MAX_STEPS`.
    pub max_steps: Option<u32>,
    /// Actions of `wait_action` applied first, to let objects settle (LIBERO uses 10).
    pub wait_steps: Option<u32>,
    /// Defaults to all zeros.
    pub wait_action: Option<Vec<f32>>,
    /// Execute at most this many actions of a plan before searching again.
    pub replan_steps: Option<u32>,
    /// Wall-clock limit per episode (the paper: 600 s per task).
    pub time_limit: Option<Duration>,
    /// Actions the search worlds may simulate per episode: a budget like the
    /// time limit that is the same on every machine.
    pub max_sim_steps: Option<u64>,
    /// What a `vlaps` episode does once the time limit or the simulated-step
    /// budget is spent.
    pub on_budget_spent: BudgetSpent,
    /// Answer repeated observations of a deterministic VLA from a cache kept
    /// for the episode: it changes no action, only the count of forward passes.
    pub vla_cache: bool,
    /// Which decisions' trees the outcome keeps; it changes no result.
    pub dump_trees: TreeDumps,
    /// The camera whose frames the outcome keeps, one after the settling and
    /// one after every executed action (`experiment.videos`). The real world
    /// then steps one action at a time, which changes no outcome.
    pub video_camera: Option<String>,
}

/// `episode.on_budget_spent`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BudgetSpent {
    /// The episode fails, as the paper's 600 s end an attempt.
    #[default]
    Fail,
    /// The search stops and the VLA alone acts for the rest of the episode,
    /// as a deployed robot would: the budget bounds the search, not the task.
    FollowPolicy,
}

/// `search.dump_trees`: which decisions of an episode keep their tree.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TreeDumps {
    #[default]
    None,
    First,
    All,
}

impl TreeDumps {
    fn wants(self, decision: u32) -> bool {
        match self {
            TreeDumps::None => false,
            TreeDumps::First => decision == 0,
            TreeDumps::All => true,
        }
    }
}

/// One decision's tree, as `search.dump_trees` keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionTree {
    /// The decision's index in the episode, from 0.
    pub decision: u32,
    /// Control steps executed before it.
    pub step: u32,
    pub tree: TreeDump,
}

pub const DEFAULT_MAX_STEPS: u32 = 300;

const TIME_LIMIT: &str = "episode time limit reached";
const SIM_STEP_BUDGET: &str = "simulated-step budget spent";

impl Default for EpisodeSettings {
    fn default() -> Self {
        EpisodeSettings {
            max_steps: None,
            wait_steps: None,
            wait_action: None,
            replan_steps: None,
            time_limit: Some(Duration::from_secs(600)),
            max_sim_steps: None,
            on_budget_spent: BudgetSpent::Fail,
            vla_cache: true,
            dump_trees: TreeDumps::None,
            video_camera: None,
        }
    }
}

/// What an episode of one task runs under: the experiment's settings where it
/// gives them, else the task's defaults.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLimits {
    pub max_steps: u32,
    pub wait_steps: u32,
    pub wait_action: Vec<f32>,
}

impl EpisodeSettings {
    pub fn limits(&self, task: &EpisodeDefaults, action_dim: usize) -> EpisodeLimits {
        EpisodeLimits {
            max_steps: self.max_steps.or(task.max_steps).unwrap_or(DEFAULT_MAX_STEPS),
            wait_steps: self.wait_steps.or(task.wait_steps).unwrap_or(0),
            wait_action: self.wait_action.clone().or(task.wait_action.clone()).unwrap_or_else(|| vec![0.0; action_dim]),
        }
    }
}

/// The plugins an episode runs on. The search runs in forks of `model`, or of
/// `real` without one, made after the reset, so the real world is only ever
/// stepped by executed plans.
pub struct EpisodeParts<'a> {
    /// The world the episode executes in: its outcome is the episode's.
    pub real: &'a mut dyn WorldModel,
    /// A search world apart from the real one (`[real_world]` experiments):
    /// given the real world's state at every decision, and asked what each
    /// executed segment would do, for the model's own verdict.
    pub model: Option<ModelWorld<'a>>,
    pub vla: &'a mut dyn Vla,
    /// The search's parts, needed in mode `vlaps` only.
    pub distance: Option<&'a dyn ChunkDistance>,
    pub selection: Option<&'a dyn SelectionRule>,
    pub library: Option<&'a ChunkLibrary>,
}

/// The search world of an episode whose real world is another.
pub struct ModelWorld<'a> {
    pub world: &'a mut dyn WorldModel,
    /// The episode's task, by its index in this world's task list.
    pub task: u32,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub success: bool,
    /// With a separate search world: whether, stepping each executed segment
    /// from the real world's state, it reached the goal (the model's verdict
    /// on the executed plan, beside the real world's `success`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_success: Option<bool>,
    /// Executed segments whose outcome (goal reached or not) the search
    /// world predicted otherwise than the real world had it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub model_disagreements: u32,
    /// Control steps executed on the real world (wait steps excluded).
    pub steps: u32,
    pub wall_time_s: f64,
    pub search_time_s: f64,
    pub decisions: u32,
    /// Decisions whose search found a simulated success.
    pub solved_decisions: u32,
    /// VLA queries (a batch counts once), chunks they asked for, and how many
    /// of those the episode's cache answered: the VLA computed the rest.
    pub vla_calls: u64,
    #[serde(default)]
    pub vla_chunks: u64,
    #[serde(default)]
    pub vla_cache_hits: u64,
    /// With `search.leaf_value = "model"` or `"mixed"`: value queries the VLA
    /// answered (a batch counts once; one the cache answered whole does not).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub value_calls: u64,
    /// Actions simulated in the search world.
    pub sim_steps: u64,
    pub nodes: u64,
    pub max_depth: u32,
    /// Search iterations over all decisions.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub iterations: u64,
    /// With `search.reuse_tree`: root visits carried over between decisions,
    /// and decisions whose carried tree was rebuilt because its root state
    /// was not the real world's.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub reused_visits: u64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub reuse_rejected: u32,
    /// With `search.verify`: simulated successes checked on perturbed copies,
    /// those refused, and the actions those checks simulated.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub plans_verified: u32,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub plans_refused: u32,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub verify_steps: u64,
    /// With `on_budget_spent = "follow_policy"`: the control step from which
    /// the VLA alone acted, the search's budget spent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_from_step: Option<u32>,
    /// Why the episode ended without success: "step limit", "episode time limit
    /// reached", or what the world reported.
    pub failure: Option<String>,
    /// The step limit and wait steps the episode ran under (the task's defaults
    /// unless `[episode]` set them).
    #[serde(default)]
    pub limits: EpisodeLimits,
    /// Where the wall time went.
    #[serde(default)]
    pub profile: TimeProfile,
    /// How much the VLA plugin's own counters (reconnections, ...) grew.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub vla_counters: BTreeMap<String, u64>,
    /// Every action executed on the real world after the wait steps, row-major.
    #[serde(skip)]
    pub actions: Vec<f32>,
    /// The trees `search.dump_trees` asked for.
    #[serde(skip)]
    pub trees: Vec<DecisionTree>,
    /// The real world's frames from `video_camera`.
    #[serde(skip)]
    pub frames: Vec<Image>,
}

/// An episode's wall time by where it was spent, in seconds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TimeProfile {
    /// Waiting for world work: the real world's calls and the search copies' batches.
    pub world_s: f64,
    /// Inside the worlds' `step`, summed over the real world and every search
    /// copy: thread time, above `world_s` when copies run concurrently.
    pub world_step_s: f64,
    /// Inside the worlds' `observe` (rendering included), summed the same way.
    pub observe_s: f64,
    /// Inside the VLA's `predict`.
    pub vla_s: f64,
    /// Summed over rollouts: how long each observation waited for the rest of
    /// its batch before the VLA query went out.
    #[serde(default)]
    pub vla_wait_s: f64,
    /// Everything else: the tree, sampling, distances, selection, bookkeeping.
    pub search_core_s: f64,
    /// `(batch size, VLA calls with that size)`, by size.
    #[serde(default)]
    pub vla_batch_sizes: Vec<(usize, u64)>,
}

impl TimeProfile {
    /// `real` is the real world and, with a separate search world, that world too.
    fn of(wall_s: f64, real: &[&Sim<'_>], search: Option<&Worlds<'_>>, policy: &Policy<'_>) -> Self {
        let step_time: Duration = real.iter().map(|s| s.step_time).sum();
        let observe_time: Duration = real.iter().map(|s| s.observe_time).sum();
        let real_s = (step_time + observe_time).as_secs_f64();
        let world_s = real_s + search.map_or(0.0, |w| w.wall_time.as_secs_f64());
        let vla_s = policy.predict_time.as_secs_f64();
        TimeProfile {
            world_s,
            world_step_s: (step_time + search.map_or(Duration::ZERO, Worlds::step_time)).as_secs_f64(),
            observe_s: (observe_time + search.map_or(Duration::ZERO, Worlds::observe_time)).as_secs_f64(),
            vla_s,
            vla_wait_s: policy.batch_wait.as_secs_f64(),
            search_core_s: (wall_s - world_s - vla_s).max(0.0),
            vla_batch_sizes: policy.batch_sizes.iter().map(|(&size, &calls)| (size, calls)).collect(),
        }
    }
}

pub fn run_episode(
    mode: Mode,
    parts: EpisodeParts<'_>,
    search_settings: &SearchSettings,
    settings: &EpisodeSettings,
    task: u32,
    init_state: u32,
    seed: u64,
) -> Result<EpisodeOutcome, SearchError> {
    let start = Instant::now();
    parts.real.reset(task, init_state).map_err(world_error)?;
    let mut model = match parts.model {
        Some(m) => {
            m.world.reset(m.task, init_state).map_err(world_error)?;
            Some(Sim::new(m.world)?)
        }
        None => None,
    };
    // The search's world copies, forked once the worlds are reset.
    let copies = if mode == Mode::Vlaps { search_settings.threads.max(1) } else { 0 };
    let fork = |_| match &model {
        Some(m) => m.fork(),
        None => parts.real.fork().map_err(world_error),
    };
    let mut forks = (0..copies).map(fork).collect::<Result<Vec<_>, _>>()?;
    let real = Sim::new(parts.real)?;
    let policy = Policy::new(parts.vla, settings.vla_cache)?;
    let worlds = match copies {
        0 => None,
        _ => Some(Worlds::new(
            forks.iter_mut().map(|f| f.as_mut() as &mut dyn WorldModel).collect(),
            policy.images.clone(),
        )?),
    };
    let search = match mode {
        Mode::Vlaps => {
            Some(SearchTools { distance: parts.distance, selection: parts.selection, library: parts.library })
        }
        Mode::VlaOnly => None,
    };
    let counters_before = policy.counters()?;
    let instruction = real.instruction()?;
    let mut episode = Episode {
        start,
        real,
        result: EpisodeOutcome { model_success: model.is_some().then_some(false), ..Default::default() },
        model: model.take(),
        policy,
        worlds,
        search,
        search_settings,
        settings,
        rng: Rng::new(seed),
        instruction,
        budget: Budget { deadline: settings.time_limit.map(|t| start + t), max_sim_steps: settings.max_sim_steps },
        carried: None,
        counters_before,
        ended_waiting: false,
    };
    episode.wait(task)?;
    if episode.ended() {
        return Ok(episode.finish_during_wait());
    }
    while episode.result.steps < episode.result.limits.max_steps {
        if episode.budget_ends_it() {
            break;
        }
        let plan = episode.decide()?;
        if episode.execute(plan)? {
            break;
        }
    }
    episode.finish()
}

/// What a `vlaps` episode searches with.
struct SearchTools<'a> {
    distance: Option<&'a dyn ChunkDistance>,
    selection: Option<&'a dyn SelectionRule>,
    library: Option<&'a ChunkLibrary>,
}

/// One episode under way: each decision is `decide` then `execute`.
struct Episode<'a, 's> {
    start: Instant,
    real: Sim<'a>,
    /// The search world, when it is not the real one.
    model: Option<Sim<'a>>,
    policy: Policy<'a>,
    /// The search's world copies (mode `vlaps`).
    worlds: Option<Worlds<'a>>,
    /// `None` in mode `vla_only`, and once a spent budget hands the episode to the policy.
    search: Option<SearchTools<'a>>,
    search_settings: &'s SearchSettings,
    settings: &'s EpisodeSettings,
    rng: Rng,
    instruction: String,
    budget: Budget,
    /// The subtree under the executed chunk, for the next decision (`reuse_tree`).
    carried: Option<Tree>,
    counters_before: BTreeMap<String, u64>,
    result: EpisodeOutcome,
    /// The wait steps ended the episode.
    ended_waiting: bool,
}

impl<'a, 's> Episode<'a, 's> {
    /// The task's wait steps, and the video's first frame after them.
    fn wait(&mut self, task: u32) -> Result<(), SearchError> {
        let limits = self.settings.limits(&self.real.task_defaults(task)?, self.real.action_dim);
        self.result.limits = limits.clone();
        let waited = wait_steps(&mut self.real, &limits)?;
        if let Some(camera) = &self.settings.video_camera {
            self.result.frames.push(frame(&mut self.real, camera)?);
        }
        if let Some(outcome) = waited {
            self.result.failure = outcome.failure;
            self.result.success = outcome.success;
            self.ended_waiting = true;
        }
        Ok(())
    }

    fn ended(&self) -> bool {
        self.ended_waiting
    }

    /// Whether the time limit or the simulated-step budget ends the episode
    /// now; with `follow_policy` a spent budget ends only the search.
    fn budget_ends_it(&mut self) -> bool {
        let follow_policy = self.settings.on_budget_spent == BudgetSpent::FollowPolicy;
        // The policy alone has no budget to stop it.
        let Some(spent) = self.budget.spent(&self.worlds, false).filter(|_| self.search.is_some() || !follow_policy)
        else {
            return false;
        };
        if !follow_policy {
            self.result.failure = Some(spent.into());
            return true;
        }
        self.search = None;
        self.result.policy_from_step = Some(self.result.steps);
        false
    }

    /// The actions to execute next: the search's plan, or the VLA's chunk.
    fn decide(&mut self) -> Result<Vec<f32>, SearchError> {
        let mut plan = match self.search.is_some() {
            true => self.search()?,
            false => self.policy_chunk()?,
        };
        self.result.decisions += 1;
        let limits = &self.result.limits;
        let mut limit = (limits.max_steps - self.result.steps) as usize;
        if let Some(replan) = self.settings.replan_steps {
            limit = limit.min(replan as usize);
        }
        plan.truncate(limit * self.real.action_dim);
        Ok(plan)
    }

    fn policy_chunk(&mut self) -> Result<Vec<f32>, SearchError> {
        let observation = self.real.observe(&self.policy.images)?;
        let chunk = self.policy.chunks(&[observation], &self.instruction, self.rng.next_u64())?.remove(0);
        Ok(chunk[..(self.search_settings.steps_per_edge as usize * self.real.action_dim).min(chunk.len())].to_vec())
    }

    /// One VLAPS decision from the real world's current state.
    fn search(&mut self) -> Result<Vec<f32>, SearchError> {
        let tools = self.search.as_ref().expect("searching");
        let (Some(distance), Some(selection), Some(library), Some(worlds)) =
            (tools.distance, tools.selection, tools.library, self.worlds.as_mut())
        else {
            return Err(SearchError::Setup("mode vlaps needs a distance, a selection rule and a library".into()));
        };
        let root = match self.model.as_mut() {
            Some(model) => {
                let root = sync(&mut self.real, model)?;
                if let Some(tree) = self.carried.as_mut() {
                    tree.reanchor(root.clone());
                }
                root
            }
            None => self.real.save()?,
        };
        let result = &mut self.result;
        let sim_steps_left = self.settings.max_sim_steps.map(|m| m.saturating_sub(worlds.steps()));
        let parts = SearchParts { worlds, policy: &mut self.policy, distance, selection, library };
        let dump = self.settings.dump_trees.wants(result.decisions);
        let steps_left = Some(result.limits.max_steps - result.steps);
        let budget = DecisionBudget { deadline: self.budget.deadline, steps_left, sim_steps_left };
        let decision = search(parts, self.search_settings, root, self.carried.take(), &mut self.rng, budget, dump)?;
        self.carried = decision.carry;
        if let Some(tree) = decision.tree {
            result.trees.push(DecisionTree { decision: result.decisions, step: result.steps, tree });
        }
        let stats = &decision.stats;
        result.search_time_s += stats.elapsed_s;
        result.reused_visits += stats.reused_visits as u64;
        result.reuse_rejected += stats.reuse_rejected as u32;
        result.solved_decisions += decision.solved as u32;
        result.nodes += stats.nodes as u64;
        result.iterations += stats.iterations as u64;
        result.max_depth = result.max_depth.max(stats.max_depth);
        result.plans_verified += stats.plans_verified;
        result.plans_refused += stats.plans_refused;
        result.verify_steps += stats.verify_steps;
        Ok(decision.actions)
    }

    /// Executes `plan` on the real world (and asks the search world what it
    /// predicts); whether the episode ended.
    fn execute(&mut self, plan: Vec<f32>) -> Result<bool, SearchError> {
        let predicted = match self.model.as_mut() {
            Some(model) => {
                if self.search.is_none() {
                    sync(&mut self.real, model)?;
                }
                Some(model.step(&plan)?)
            }
            None => None,
        };
        let result = &mut self.result;
        let outcome = match &self.settings.video_camera {
            Some(camera) => step_filmed(&mut self.real, &plan, camera, &mut result.frames)?,
            None => self.real.step(&plan)?,
        };
        if let Some(predicted) = predicted {
            if predicted.success {
                result.model_success = Some(true);
            }
            result.model_disagreements += (predicted.success != outcome.success) as u32;
        }
        result.actions.extend_from_slice(&plan[..outcome.steps_executed as usize * self.real.action_dim]);
        result.steps += outcome.steps_executed;
        if outcome.success {
            // A success after the deadline, or found by simulating past the
            // budget, is not one when the budget ends the episode: it ran out first.
            let follow_policy = self.settings.on_budget_spent == BudgetSpent::FollowPolicy;
            match self.budget.spent(&self.worlds, true).filter(|_| !follow_policy) {
                Some(spent) => result.failure = Some(spent.into()),
                None => result.success = true,
            }
            return Ok(true);
        }
        if outcome.terminal {
            result.failure = outcome.failure;
            return Ok(true);
        }
        if outcome.steps_executed == 0 {
            result.failure = Some("the world executed no action of the plan".into());
            return Ok(true);
        }
        Ok(false)
    }

    /// The outcome of an episode that the wait steps ended: nothing was asked of the VLA.
    fn finish_during_wait(mut self) -> EpisodeOutcome {
        self.result.wall_time_s = self.start.elapsed().as_secs_f64();
        self.result.profile =
            TimeProfile::of(self.result.wall_time_s, &[&self.real], self.worlds.as_ref(), &self.policy);
        self.result
    }

    fn finish(mut self) -> Result<EpisodeOutcome, SearchError> {
        let result = &mut self.result;
        if !result.success && result.failure.is_none() {
            result.failure = Some("step limit".into());
        }
        let policy = &self.policy;
        result.vla_calls = policy.calls;
        result.vla_chunks = policy.chunks_requested;
        result.vla_cache_hits = policy.cache_hits;
        result.value_calls = policy.value_calls;
        result.vla_counters = policy
            .counters()?
            .into_iter()
            .map(|(name, value)| {
                let before = self.counters_before.get(&name).copied().unwrap_or(0);
                (name, value.saturating_sub(before))
            })
            .collect();
        result.sim_steps = simulated(&self.worlds);
        result.wall_time_s = self.start.elapsed().as_secs_f64();
        let executing: Vec<&Sim<'_>> = std::iter::once(&self.real).chain(self.model.as_ref()).collect();
        result.profile = TimeProfile::of(result.wall_time_s, &executing, self.worlds.as_ref(), policy);
        Ok(self.result)
    }
}

fn is_zero<T: Default + PartialEq>(value: &T) -> bool {
    *value == T::default()
}

/// One episode of the VLA alone, observed after every action: a demonstration.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// `observations[t]` is what was seen before `actions[t]`.
    pub observations: Vec<vlaps_plugin_api::Observation>,
    /// Row-major `[steps, action_dim]`.
    pub actions: Vec<f32>,
    pub rewards: Vec<f64>,
    pub success: bool,
}

/// DART's noise (Laskey et al., 2017): each executed action is the policy's
/// plus Gaussian noise on `dims`, while the recording keeps the policy's action,
/// so that the demonstrations show how the expert recovers from the states a
/// learner's errors lead to.
#[derive(Debug, Clone, PartialEq)]
pub struct ExecutionNoise {
    pub sigma: f32,
    pub dims: std::ops::Range<usize>,
}

/// What a recording stores and does beyond a `vla_only` episode.
#[derive(Debug, Clone, Default)]
pub struct RecordSettings {
    /// Cameras rendered with every observation, beside the VLA's own.
    pub cameras: Vec<String>,
    pub execution_noise: Option<ExecutionNoise>,
}

/// Where a recording's actions come from.
#[derive(Debug, Clone, Copy)]
pub enum ActionSource<'a> {
    /// The VLA alone, as `run_episode` runs it in mode `vla_only`, with its seed.
    Policy { seed: u64 },
    /// Actions an episode executed (a VLAPS episode's, row-major), replayed
    /// from the same initial state; the VLA only names the cameras it reads.
    Executed(&'a [f32]),
}

/// Plays an episode one action at a time, recording the observation (with the
/// cameras rendered) before each.
#[allow(clippy::too_many_arguments)] // run_episode's arguments and the recording's
pub fn record_episode(
    real: &mut dyn WorldModel,
    vla: &mut dyn Vla,
    search_settings: &SearchSettings,
    settings: &EpisodeSettings,
    record: &RecordSettings,
    task: u32,
    init_state: u32,
    source: ActionSource<'_>,
) -> Result<Recording, SearchError> {
    real.reset(task, init_state).map_err(world_error)?;
    let seed = match source {
        ActionSource::Policy { seed } => seed,
        ActionSource::Executed(_) => 0,
    };
    if let (ActionSource::Executed(_), Some(_)) = (source, &record.execution_noise) {
        return Err(SearchError::Setup("execution noise is for the policy's own episodes, not replayed ones".into()));
    }
    let mut rng = Rng::new(seed);
    // Its own stream, so that the policy's seeds are those of a run without noise.
    let mut noise_rng = Rng::derive(seed, 1);
    let mut real = Sim::new(real)?;
    let mut policy = Policy::new(vla, settings.vla_cache)?;
    let a = real.action_dim;
    let instruction = real.instruction()?;
    let mut images = policy.images.clone();
    for camera in &record.cameras {
        if !images.contains(camera) {
            images.push(camera.clone());
        }
    }
    if let Some(noise) = record.execution_noise.as_ref().filter(|n| n.dims.end > a) {
        return Err(SearchError::Setup(format!(
            "execution noise on dimensions {}..{}: the actions have {a}",
            noise.dims.start, noise.dims.end
        )));
    }
    let limits = settings.limits(&real.task_defaults(task)?, a);
    if wait_steps(&mut real, &limits)?.is_some() {
        return Ok(Recording::default());
    }
    let mut recording = Recording::default();
    let mut plan: Vec<f32> = match source {
        ActionSource::Policy { .. } => Vec::new(),
        ActionSource::Executed(actions) => actions.to_vec(),
    };
    while recording.rewards.len() < limits.max_steps as usize {
        if plan.is_empty() && matches!(source, ActionSource::Executed(_)) {
            break;
        }
        let observation = real.observe(&images)?;
        if plan.is_empty() {
            let chunk = policy.chunks(std::slice::from_ref(&observation), &instruction, rng.next_u64())?.remove(0);
            plan = chunk[..(search_settings.steps_per_edge as usize * a).min(chunk.len())].to_vec();
        }
        let action: Vec<f32> = plan.drain(..a).collect();
        let mut executed = action.clone();
        if let Some(noise) = &record.execution_noise {
            for x in &mut executed[noise.dims.clone()] {
                *x += noise.sigma * noise_rng.normal() as f32;
            }
        }
        let outcome = real.step(&executed)?;
        recording.observations.push(observation);
        recording.actions.extend_from_slice(&action);
        recording.rewards.push(outcome.reward);
        if outcome.success {
            recording.success = true;
            break;
        }
        if outcome.terminal {
            break;
        }
    }
    Ok(recording)
}

/// Gives the search world the real world's state; the search world's saved
/// state of it, the root of a search.
fn sync(real: &mut Sim<'_>, model: &mut Sim<'_>) -> Result<Vec<u8>, SearchError> {
    model.import(&real.export()?)?;
    model.save()
}

/// One frame of `camera` from the world's current state.
fn frame(real: &mut Sim<'_>, camera: &str) -> Result<Image, SearchError> {
    let observation = real.observe(&[camera.to_string()])?;
    observation.images.into_iter().find(|i| i.name == camera).ok_or_else(|| {
        SearchError::World(format!(
            "asked to observe camera \"{camera}\" for the episode's video, it returned no such image"
        ))
    })
}

/// `plan` one action at a time, with a frame after each; the outcome is the
/// one stepping the whole plan at once gives.
fn step_filmed(
    real: &mut Sim<'_>,
    plan: &[f32],
    camera: &str,
    frames: &mut Vec<Image>,
) -> Result<StepOutcome, SearchError> {
    let mut total = StepOutcome { reward: 0.0, success: false, terminal: false, steps_executed: 0, failure: None };
    for action in plan.chunks(real.action_dim) {
        let outcome = real.step(action)?;
        total.reward += outcome.reward;
        total.steps_executed += outcome.steps_executed;
        (total.success, total.terminal, total.failure) = (outcome.success, outcome.terminal, outcome.failure);
        if outcome.steps_executed == 0 {
            break;
        }
        frames.push(frame(real, camera)?);
        if total.terminal {
            break;
        }
    }
    Ok(total)
}

/// Actions the search worlds have simulated in the episode.
fn simulated(worlds: &Option<Worlds>) -> u64 {
    worlds.as_ref().map_or(0, Worlds::steps)
}

/// An episode's search budget: `time_limit` and `max_sim_steps`.
struct Budget {
    deadline: Option<Instant>,
    max_sim_steps: Option<u64>,
}

impl Budget {
    /// Why the budget is spent, if it is: before a decision, when nothing is
    /// left; after a success, when reaching it took more than the budget (the
    /// search checks it between rounds of simulation, so a plan may overrun).
    fn spent(&self, worlds: &Option<Worlds>, after_success: bool) -> Option<&'static str> {
        let simulated = simulated(worlds);
        if self.deadline.is_some_and(|d| Instant::now() >= d) {
            Some(TIME_LIMIT)
        } else if self.max_sim_steps.is_some_and(|m| simulated > m || (simulated == m && !after_success)) {
            Some(SIM_STEP_BUDGET)
        } else {
            None
        }
    }
}

/// The wait steps; the outcome if the episode ended during them.
fn wait_steps(real: &mut Sim<'_>, limits: &EpisodeLimits) -> Result<Option<StepOutcome>, SearchError> {
    if limits.wait_steps == 0 {
        return Ok(None);
    }
    let waits: Vec<f32> = limits
        .wait_action
        .iter()
        .copied()
        .cycle()
        .take(limits.wait_action.len() * limits.wait_steps as usize)
        .collect();
    let outcome = real.step(&waits)?;
    Ok(outcome.terminal.then_some(outcome))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{ConstantVla, LineWorld};
    use vlaps_plugin_api::{ChunkShape, Observation, WorldInfo};

    /// A line world whose every step takes 30 ms of wall time.
    struct SlowWorld(LineWorld);

    impl WorldModel for SlowWorld {
        fn info(&self) -> vlaps_plugin_api::Result<WorldInfo> {
            self.0.info()
        }
        fn reset(&mut self, task: u32, init_state: u32) -> vlaps_plugin_api::Result<()> {
            self.0.reset(task, init_state)
        }
        fn save_state(&self) -> vlaps_plugin_api::Result<Vec<u8>> {
            self.0.save_state()
        }
        fn restore_state(&mut self, state: &[u8]) -> vlaps_plugin_api::Result<()> {
            self.0.restore_state(state)
        }
        fn step(&mut self, actions: &[f32]) -> vlaps_plugin_api::Result<StepOutcome> {
            std::thread::sleep(Duration::from_millis(30));
            self.0.step(actions)
        }
        fn observe(&mut self, images: &[String]) -> vlaps_plugin_api::Result<Observation> {
            self.0.observe(images)
        }
        fn instruction(&self) -> vlaps_plugin_api::Result<String> {
            self.0.instruction()
        }
        fn fork(&self) -> vlaps_plugin_api::Result<Box<dyn WorldModel>> {
            Ok(Box::new(SlowWorld(self.0.clone())))
        }
    }

    fn vla_only(world: &mut dyn WorldModel, settings: &EpisodeSettings) -> EpisodeOutcome {
        let shape = ChunkShape { chunk_len: 2, action_dim: 1 };
        let mut vla = ConstantVla { chunk: vec![0.5, 0.5], shape, value: None };
        let parts =
            EpisodeParts { real: world, model: None, vla: &mut vla, distance: None, selection: None, library: None };
        let search = SearchSettings { steps_per_edge: 2, ..SearchSettings::default() };
        run_episode(Mode::VlaOnly, parts, &search, settings, 0, 0, 1).unwrap()
    }

    #[test]
    fn a_success_after_the_time_limit_counts_as_the_time_limit() {
        let settings = EpisodeSettings { time_limit: Some(Duration::from_millis(10)), ..EpisodeSettings::default() };
        // The goal is reached by the first chunk, whose step ends 30 ms in: past the limit.
        let late = vla_only(&mut SlowWorld(LineWorld::new(Some(0.9), 1)), &settings);
        assert!(!late.success);
        assert_eq!(late.failure.as_deref(), Some("episode time limit reached"));
        let in_time = vla_only(&mut LineWorld::new(Some(0.9), 1), &EpisodeSettings::default());
        assert!(in_time.success && in_time.failure.is_none());
    }

    #[test]
    fn an_episode_that_runs_out_of_steps_says_so() {
        let settings = EpisodeSettings { max_steps: Some(4), ..EpisodeSettings::default() };
        let outcome = vla_only(&mut LineWorld::new(None, 1), &settings);
        assert_eq!((outcome.success, outcome.steps), (false, 4));
        assert_eq!(outcome.failure.as_deref(), Some("step limit"));
    }
    #[test]
    fn limits_take_the_experiment_then_the_task_then_the_defaults() {
        let libero =
            EpisodeDefaults { max_steps: Some(280), wait_steps: Some(10), wait_action: Some(vec![0.0, 0.0, -1.0]) };
        let none = EpisodeSettings::default();
        assert_eq!(
            none.limits(&libero, 3),
            EpisodeLimits { max_steps: 280, wait_steps: 10, wait_action: vec![0.0, 0.0, -1.0] }
        );
        assert_eq!(
            none.limits(&EpisodeDefaults::default(), 2),
            EpisodeLimits { max_steps: DEFAULT_MAX_STEPS, wait_steps: 0, wait_action: vec![0.0, 0.0] }
        );
        let set = EpisodeSettings { max_steps: Some(50), wait_steps: Some(0), ..EpisodeSettings::default() };
        let limits = set.limits(&libero, 3);
        assert_eq!((limits.max_steps, limits.wait_steps), (50, 0), "the experiment's keys win");
        assert_eq!(limits.wait_action, vec![0.0, 0.0, -1.0], "a key it leaves out still comes from the task");
    }
}
