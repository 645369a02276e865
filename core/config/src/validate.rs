//! Stage two: the merged raw config, checked for meaning and completed with
//! the defaults (the paper's values for the search).

use std::path::{Path, PathBuf};
use std::time::Duration;

use vlaps_plugin_api::Perturbation;
use vlaps_search::{
    BudgetSpent, EpisodeSettings, LeafValue, Mode, Prior, Proposal, ProposalSampling, RolloutPolicy, SearchSettings,
    TreeDumps, VerifySettings,
};

use crate::layers::{parent_dir, Layered};
use crate::raw::{RawConfig, RawInitStates, RawPlugin};
use crate::{excerpt, limits};
use crate::{
    ConfigError, ErrorKind, ExperimentConfig, InitStates, Isolation, LibrarySpec, OnEpisodeError, PluginSpec, RunOrder,
    Videos, DEFAULT_PLUGIN_TIMEOUT,
};

/// Collects every semantic problem, so one run of `check` reports them all.
struct Problems(Vec<String>);

impl Problems {
    fn require(&mut self, ok: bool, key: &str, expected: &str, found: impl std::fmt::Display) {
        if !ok {
            self.0.push(format!("{key} must be {expected}, found {found}"));
        }
    }

    /// A list is short enough and holds no value twice.
    fn require_list<T: Eq + std::hash::Hash + std::fmt::Display>(&mut self, key: &str, values: &[T]) {
        if values.len() > limits::MAX_LIST_LEN {
            self.0.push(format!("{key} must have at most {} entries, found {}", limits::MAX_LIST_LEN, values.len()));
            return;
        }
        let mut first_at = std::collections::HashMap::with_capacity(values.len());
        for (i, v) in values.iter().enumerate() {
            if let Some(first) = first_at.insert(v, i) {
                self.0.push(format!("{key} must not repeat a value, found {v} twice (at positions {first} and {i})"));
                return;
            }
        }
    }
}

pub fn validate(layered: &Layered, source: &Path) -> Result<ExperimentConfig, ConfigError> {
    // Each file was checked with its lines already; what fails here came from
    // merging or an override, so the message names the key by its path.
    let raw: RawConfig = serde_path_to_error::deserialize(toml::Value::Table(layered.table.clone())).map_err(
        |e: serde_path_to_error::Error<toml::de::Error>| ConfigError {
            path: source.to_path_buf(),
            kind: ErrorKind::Schema,
            message: format!("after merging extends and overrides: {}: {}", e.path(), e.inner().message().trim()),
        },
    )?;
    let mut problems = Problems(Vec::new());
    let config = build(raw, layered, source, &mut problems);
    match (config, problems.0.is_empty()) {
        (Some(config), true) => Ok(config),
        _ => Err(ConfigError { path: source.to_path_buf(), kind: ErrorKind::Invalid, message: problems.0.join("; ") }),
    }
}

fn build(raw: RawConfig, layered: &Layered, source: &Path, problems: &mut Problems) -> Option<ExperimentConfig> {
    let experiment = raw.experiment.unwrap_or_default();
    let default_name = source.file_stem().map_or("experiment".into(), |s| s.to_string_lossy().into_owned());

    let modes = modes(experiment.modes, problems);
    problems.require(!modes.is_empty(), "experiment.modes", "a non-empty list", "[]");
    let seeds = experiment.seeds.unwrap_or_else(|| vec![0]);
    problems.require(!seeds.is_empty(), "experiment.seeds", "a non-empty list", "[]");
    // A repeated value would plan the same episodes twice and count them twice.
    problems.require_list("experiment.seeds", &seeds);
    let workers = experiment.workers.unwrap_or(1);
    problems.require(workers >= 1, "experiment.workers", "at least 1", workers);
    let init_states = init_states(experiment.init_states, problems);

    let vlaps = modes.contains(&Mode::Vlaps);
    let plugin = |name: &str, raw: Option<RawPlugin>, problems: &mut Problems, needed: bool| {
        plugin_spec(name, raw, layered, source, problems, needed)
    };
    let world = plugin("world", raw.world, problems, true);
    let real_world = plugin("real_world", raw.real_world, problems, false);
    let vla = plugin("vla", raw.vla, problems, false);
    let distance = plugin("distance", raw.distance, problems, vlaps);
    let selection = plugin("selection", raw.selection, problems, vlaps);
    let library = library(raw.library, vlaps, problems);

    let mut raw_search = raw.search.unwrap_or_default();
    let dump_trees = choice(
        "search.dump_trees",
        raw_search.dump_trees.take(),
        TreeDumps::None,
        &[("none", TreeDumps::None), ("first", TreeDumps::First), ("all", TreeDumps::All)],
        problems,
    );
    let search = search_settings(raw_search, problems);
    let episode = episode_settings(raw.episode.unwrap_or_default(), dump_trees, problems);
    let name = experiment_name(experiment.name.unwrap_or(default_name), problems);
    if let Some(tasks) = &experiment.tasks {
        problems.require_list("experiment.tasks", tasks);
    }
    let isolation = isolation(experiment.isolation, experiment.worker_memory_mb, experiment.retry_crashed, problems);

    Some(ExperimentConfig {
        name,
        modes,
        seeds,
        tasks: experiment.tasks,
        init_states,
        workers,
        order: choice(
            "experiment.order",
            experiment.order,
            RunOrder::Variants,
            &[("variants", RunOrder::Variants), ("rounds", RunOrder::Rounds)],
            problems,
        ),
        out: experiment.out.map(PathBuf::from),
        save_actions: experiment.save_actions.unwrap_or(false),
        videos: choice(
            "experiment.videos",
            experiment.videos,
            Videos::None,
            &[("none", Videos::None), ("failures", Videos::Failures), ("all", Videos::All)],
            problems,
        ),
        video_camera: experiment.video_camera,
        video_fps: video_fps(experiment.video_fps, problems),
        on_episode_error: choice(
            "experiment.on_episode_error",
            experiment.on_episode_error,
            OnEpisodeError::Stop,
            &[("stop", OnEpisodeError::Stop), ("continue", OnEpisodeError::Continue)],
            problems,
        ),
        isolation,
        retry_crashed: experiment.retry_crashed.unwrap_or(false),
        worker_memory_mb: experiment.worker_memory_mb,
        world: world?,
        real_world,
        vla,
        distance,
        selection,
        library,
        search,
        episode,
        set_on_command_line: Vec::new(),
    })
}

/// `experiment.isolation`, and the keys that only process isolation reads.
fn isolation(
    raw: Option<String>,
    worker_memory_mb: Option<u64>,
    retry_crashed: Option<bool>,
    problems: &mut Problems,
) -> Isolation {
    let isolation = choice(
        "experiment.isolation",
        raw,
        Isolation::default(),
        &[("thread", Isolation::Thread), ("process", Isolation::Process)],
        problems,
    );
    let processes = isolation == Isolation::Process;
    if let Some(mb) = worker_memory_mb {
        problems.require(mb >= 64, "experiment.worker_memory_mb", "at least 64", mb);
        problems.require(processes, "experiment.worker_memory_mb", "set with isolation = \"process\"", "it without");
    }
    if retry_crashed == Some(true) {
        problems.require(processes, "experiment.retry_crashed", "set with isolation = \"process\"", "it without");
    }
    isolation
}

fn modes(raw: Option<Vec<String>>, problems: &mut Problems) -> Vec<Mode> {
    raw.unwrap_or_else(|| vec!["vlaps".into(), "vla_only".into()])
        .iter()
        .filter_map(|m| match m.as_str() {
            "vlaps" => Some(Mode::Vlaps),
            "vla_only" => Some(Mode::VlaOnly),
            other => {
                problems
                    .0
                    .push(format!("experiment.modes: unknown mode \"{other}\" (expected \"vlaps\" or \"vla_only\")"));
                None
            }
        })
        .collect()
}

fn init_states(raw: Option<RawInitStates>, problems: &mut Problems) -> InitStates {
    match raw {
        None => InitStates::All,
        Some(RawInitStates::List(list)) => {
            problems.require(!list.is_empty(), "experiment.init_states", "a non-empty list", "[]");
            problems.require_list("experiment.init_states", &list);
            InitStates::List(list)
        }
        Some(RawInitStates::Text(text)) => parse_init_states(&text).unwrap_or_else(|expected| {
            problems.0.push(format!("experiment.init_states must be {expected}, found \"{}\"", excerpt(&text, 80)));
            InitStates::All
        }),
    }
}

/// `[name]`'s plugin; `needed`: a missing one is a problem.
fn plugin_spec(
    name: &str,
    raw: Option<RawPlugin>,
    layered: &Layered,
    source: &Path,
    problems: &mut Problems,
    needed: bool,
) -> Option<PluginSpec> {
    let raw = raw.unwrap_or_default();
    let timeout = seconds(&format!("{name}.timeout_s"), raw.timeout_s, Some(DEFAULT_PLUGIN_TIMEOUT), problems);
    match raw.plugin {
        Some(plugin) => Some(PluginSpec {
            plugin,
            config: raw.config.unwrap_or_default(),
            base_dir: layered.section_dirs.get(name).cloned().unwrap_or_else(|| parent_dir(source)),
            timeout,
        }),
        None => {
            if needed {
                problems.0.push(format!("[{name}] needs `plugin = \"<built-in name or path>\"`"));
            }
            None
        }
    }
}

fn library(raw: Option<crate::raw::RawLibrary>, vlaps: bool, problems: &mut Problems) -> Option<LibrarySpec> {
    match raw.and_then(|l| l.path.map(|path| (path, l.stats))) {
        Some((path, stats)) => Some(LibrarySpec { path: PathBuf::from(path), stats: stats.map(PathBuf::from) }),
        None => {
            if vlaps {
                problems.0.push("[library] needs `path` to the chunk library (.npy) for mode \"vlaps\"".into());
            }
            None
        }
    }
}

/// The default output directory is runs/<name>: a name must not lead out of it.
fn experiment_name(name: String, problems: &mut Problems) -> String {
    let plain = !name.is_empty() && name != "." && name != ".." && !name.contains(['/', '\\']);
    problems.require(
        plain,
        "experiment.name",
        "a plain name (no `/`, `\\`, `.` or `..`: runs/<name> holds the results)",
        format!("\"{name}\""),
    );
    name
}

/// `"all"` or a range `"a..b"`, its length checked before it is expanded; the
/// error says what was expected.
fn parse_init_states(text: &str) -> Result<InitStates, String> {
    let form = "a list of indices, \"all\" or a range like \"0..20\"";
    if text == "all" {
        return Ok(InitStates::All);
    }
    let (start, end) = text.split_once("..").ok_or(form)?;
    let parse = |s: &str| s.trim().parse::<u32>().map_err(|_| form.to_string());
    let (start, end) = (parse(start)?, parse(end)?);
    if start >= end {
        return Err(format!("{form} with its start below its end"));
    }
    if (end - start) as usize > limits::MAX_LIST_LEN {
        return Err(format!("a range of at most {} initial states", limits::MAX_LIST_LEN));
    }
    Ok(InitStates::List((start..end).collect()))
}

fn choice<T: Copy>(key: &str, value: Option<String>, default: T, options: &[(&str, T)], problems: &mut Problems) -> T {
    let Some(value) = value else { return default };
    match options.iter().find(|(name, _)| *name == value) {
        Some((_, v)) => *v,
        None => {
            let names: Vec<String> = options.iter().map(|(n, _)| format!("\"{n}\"")).collect();
            problems.0.push(format!("{key} must be one of {}, found \"{value}\"", names.join(", ")));
            default
        }
    }
}

fn seconds(key: &str, value: Option<f64>, default: Option<Duration>, problems: &mut Problems) -> Option<Duration> {
    match value {
        None => default,
        Some(s) if s.is_infinite() && s > 0.0 => None,
        Some(s) => {
            problems.require(s > 0.0, key, "a positive number of seconds (inf for no limit)", s);
            Duration::try_from_secs_f64(s).ok()
        }
    }
}

fn search_settings(raw: crate::raw::RawSearch, problems: &mut Problems) -> SearchSettings {
    let d = SearchSettings::default();
    let leaf_value = leaf_value(&raw, problems);
    let s = SearchSettings {
        iterations: raw.iterations.unwrap_or(d.iterations),
        candidates: raw.candidates.unwrap_or(d.candidates),
        max_depth: raw.max_depth.unwrap_or(d.max_depth),
        max_rollout_steps: raw.max_rollout_steps.unwrap_or(d.max_rollout_steps),
        steps_per_edge: raw.chunk_steps.unwrap_or(d.steps_per_edge),
        expansions_per_iteration: raw.expansions_per_iteration.unwrap_or(d.expansions_per_iteration),
        alpha_beta: raw.alpha_beta.unwrap_or(d.alpha_beta),
        alpha_psi: raw.alpha_psi.unwrap_or(d.alpha_psi),
        epsilon: raw.epsilon.unwrap_or(d.epsilon),
        prior_epsilon: raw.prior_epsilon.unwrap_or(d.prior_epsilon),
        include_vla_chunk: raw.include_vla_chunk.unwrap_or(d.include_vla_chunk),
        proposal: choice(
            "search.proposal",
            raw.proposal,
            d.proposal,
            &[("softmax", Proposal::Softmax), ("uniform", Proposal::Uniform)],
            problems,
        ),
        proposal_sampling: choice(
            "search.proposal_sampling",
            raw.proposal_sampling,
            d.proposal_sampling,
            &[("mixture", ProposalSampling::Mixture), ("reference", ProposalSampling::Reference)],
            problems,
        ),
        prior: choice(
            "search.prior",
            raw.prior,
            d.prior,
            &[("softmax", Prior::Softmax), ("uniform", Prior::Uniform)],
            problems,
        ),
        rollout: choice(
            "search.rollout",
            raw.rollout,
            d.rollout,
            &[("vla", RolloutPolicy::Vla), ("uniform", RolloutPolicy::Uniform), ("none", RolloutPolicy::None)],
            problems,
        ),
        leaf_value,
        gamma: raw.gamma.unwrap_or(d.gamma),
        stop_on_success: raw.stop_on_success.unwrap_or(d.stop_on_success),
        temperature: raw.temperature.unwrap_or(d.temperature),
        decision_time: seconds("search.decision_time_s", raw.decision_time_s, d.decision_time, problems),
        parallel_leaves: raw.parallel_leaves.unwrap_or(d.parallel_leaves),
        virtual_loss: raw.virtual_loss.unwrap_or(d.virtual_loss),
        threads: raw.threads.unwrap_or(d.threads),
        reuse_tree: raw.reuse_tree.unwrap_or(d.reuse_tree),
        verify: raw.verify.map(|v| verify_settings(v, problems)),
    };
    problems.require(s.candidates >= 1, "search.candidates", "at least 1", s.candidates);
    problems.require(s.steps_per_edge >= 1, "search.chunk_steps", "at least 1", s.steps_per_edge);
    problems.require(
        s.expansions_per_iteration >= 1,
        "search.expansions_per_iteration",
        "at least 1",
        s.expansions_per_iteration,
    );
    problems.require(s.parallel_leaves >= 1, "search.parallel_leaves", "at least 1", s.parallel_leaves);
    problems.require(s.threads >= 1, "search.threads", "at least 1", s.threads);
    for (key, value) in
        [("search.alpha_beta", s.alpha_beta), ("search.alpha_psi", s.alpha_psi), ("search.temperature", s.temperature)]
    {
        problems.require(value.is_finite() && value >= 0.0, key, "a finite number >= 0", value);
    }
    for (key, value) in [("search.epsilon", s.epsilon), ("search.prior_epsilon", s.prior_epsilon)] {
        problems.require((0.0..=1.0).contains(&value), key, "in [0, 1]", value);
    }
    problems.require(s.gamma > 0.0 && s.gamma <= 1.0, "search.gamma", "in (0, 1]", s.gamma);
    if matches!(s.leaf_value, LeafValue::Mixed { .. }) && s.rollout == RolloutPolicy::None {
        problems.0.push("search.leaf_value = \"mixed\" cuts a rollout, but search.rollout is \"none\"".into());
    }
    s
}

/// Mixed values cut a rollout this long by default: a fifth of the paper's 300 steps.
const DEFAULT_MIXED_ROLLOUT_STEPS: u32 = 60;

fn leaf_value(raw: &crate::raw::RawSearch, problems: &mut Problems) -> LeafValue {
    let mixed = LeafValue::Mixed { rollout_steps: DEFAULT_MIXED_ROLLOUT_STEPS, weight: 1.0 };
    let chosen = choice(
        "search.leaf_value",
        raw.leaf_value.clone(),
        LeafValue::Rollout,
        &[("rollout", LeafValue::Rollout), ("model", LeafValue::Model), ("mixed", mixed)],
        problems,
    );
    let LeafValue::Mixed { .. } = chosen else {
        for (key, given) in [
            ("search.mixed_rollout_steps", raw.mixed_rollout_steps.is_some()),
            ("search.mixed_weight", raw.mixed_weight.is_some()),
        ] {
            if given {
                problems.0.push(format!("{key} is read only with search.leaf_value = \"mixed\""));
            }
        }
        return chosen;
    };
    let rollout_steps = raw.mixed_rollout_steps.unwrap_or(DEFAULT_MIXED_ROLLOUT_STEPS);
    let weight = raw.mixed_weight.unwrap_or(1.0);
    problems.require(rollout_steps >= 1, "search.mixed_rollout_steps", "at least 1", rollout_steps);
    problems.require((0.0..=1.0).contains(&weight), "search.mixed_weight", "in [0, 1]", weight);
    LeafValue::Mixed { rollout_steps, weight }
}

fn verify_settings(raw: crate::raw::RawVerify, problems: &mut Problems) -> VerifySettings {
    let copies = raw.copies.unwrap_or(0);
    problems.require(copies >= 1, "search.verify.copies", "at least 1 perturbed copy", copies);
    let min_successes = raw.min_successes.unwrap_or(copies);
    problems.require(
        min_successes <= copies,
        "search.verify.min_successes",
        &format!("at most search.verify.copies ({copies})"),
        min_successes,
    );
    let p = Perturbation {
        qpos: raw.qpos.unwrap_or(0.0),
        qvel: raw.qvel.unwrap_or(0.0),
        friction: raw.friction.unwrap_or(0.0),
        mass: raw.mass.unwrap_or(0.0),
        damping: raw.damping.unwrap_or(0.0),
    };
    for (key, value) in [("qpos", p.qpos), ("qvel", p.qvel)] {
        problems.require(
            value.is_finite() && value >= 0.0,
            &format!("search.verify.{key}"),
            "a standard deviation >= 0",
            value,
        );
    }
    for (key, value) in [("friction", p.friction), ("mass", p.mass), ("damping", p.damping)] {
        problems.require(
            (0.0..1.0).contains(&value),
            &format!("search.verify.{key}"),
            "a relative half-width in [0, 1)",
            value,
        );
    }
    VerifySettings { copies, min_successes, perturbation: p }
}

/// LIBERO's control rate (20 Hz): one frame per executed action plays in real time.
const DEFAULT_VIDEO_FPS: u32 = 20;

fn video_fps(fps: Option<u32>, problems: &mut Problems) -> u32 {
    let fps = fps.unwrap_or(DEFAULT_VIDEO_FPS);
    problems.require((1..=240).contains(&fps), "experiment.video_fps", "a frame rate in 1..=240", fps);
    fps
}

/// `dump_trees` is a search key kept with the episode's settings, as the
/// episode loop decides which decisions dump their tree.
fn episode_settings(raw: crate::raw::RawEpisode, dump_trees: TreeDumps, problems: &mut Problems) -> EpisodeSettings {
    let d = EpisodeSettings::default();
    let e = EpisodeSettings {
        max_steps: raw.max_steps.or(d.max_steps),
        wait_steps: raw.wait_steps.or(d.wait_steps),
        wait_action: raw.wait_action.or(d.wait_action),
        replan_steps: raw.replan_steps.or(d.replan_steps),
        time_limit: seconds("episode.time_limit_s", raw.time_limit_s, d.time_limit, problems),
        max_sim_steps: raw.max_sim_steps.or(d.max_sim_steps),
        on_budget_spent: choice(
            "episode.on_budget_spent",
            raw.on_budget_spent,
            d.on_budget_spent,
            &[("fail", BudgetSpent::Fail), ("follow_policy", BudgetSpent::FollowPolicy)],
            problems,
        ),
        vla_cache: raw.vla_cache.unwrap_or(d.vla_cache),
        dump_trees,
        // The host names the camera once it knows the world's (experiment.videos).
        video_camera: None,
    };
    if let Some(m) = e.max_steps {
        problems.require(m >= 1, "episode.max_steps", "at least 1", m);
    }
    if let Some(w) = e.wait_steps {
        problems.require(
            w <= limits::MAX_WAIT_STEPS,
            "episode.wait_steps",
            &format!("at most {}", limits::MAX_WAIT_STEPS),
            w,
        );
    }
    if let Some(r) = e.replan_steps {
        problems.require(r >= 1, "episode.replan_steps", "at least 1", r);
    }
    if let Some(m) = e.max_sim_steps {
        problems.require(m >= 1, "episode.max_sim_steps", "at least 1", m);
    }
    e
}
