//! Turning a validated variant into loaded plugins, a library and a list of
//! episodes, checking everything that can be checked before the first step.

use std::sync::Arc;

use anyhow::{bail, Context, Result};
use vlaps_config::{limits, ExperimentConfig, InitStates, RunOrder, Variant, Videos};
use vlaps_plugin_api::{
    ChunkDistance, ChunkShape, PluginKind, SelectionRule, TaskInfo, Vla, VlaSpec, WorldInfo, WorldModel,
};
use vlaps_search::{ChunkLibrary, Mode};

use crate::boundary::CallWatch;
use crate::plugins::{self, LoadedPlugin, PluginRecord};
use crate::video;

/// One variant, ready to run.
pub struct Prepared {
    pub name: String,
    pub config: ExperimentConfig,
    pub resolved: toml::Table,
    /// The search world (and the real one without `real_world`).
    pub world: LoadedPlugin,
    pub real_world: Option<LoadedPlugin>,
    pub vla: LoadedPlugin,
    pub distance: Option<LoadedPlugin>,
    pub selection: Option<LoadedPlugin>,
    pub library: Option<ChunkLibrary>,
    /// SHA-256 of the library's file, with `library`: recorded, and compared on resume.
    pub library_sha256: Option<String>,
    /// What the VLA says its weights are (`VlaSpec::digest`, may be empty): the same.
    pub vla_digest: String,
    /// Selected tasks with their index in the task list of the world episodes
    /// execute in (`real_world`, else `world`).
    pub tasks: Vec<(u32, TaskInfo)>,
    /// With `real_world`: each selected task's index in the search world's list.
    pub search_tasks: Vec<u32>,
    pub chunk_shape: ChunkShape,
}

impl Prepared {
    pub fn plugin_records(&self) -> Vec<PluginRecord> {
        [Some(&self.world), self.real_world.as_ref(), Some(&self.vla), self.distance.as_ref(), self.selection.as_ref()]
            .into_iter()
            .flatten()
            .map(|p| p.record.clone())
            .collect()
    }

    /// The initial states to run for a task.
    pub fn init_states(&self, task: &TaskInfo) -> Vec<u32> {
        match &self.config.init_states {
            InitStates::All => (0..task.num_init_states).collect(),
            InitStates::List(list) => list.clone(),
        }
    }

    /// One worker's plugin objects, their calls reported to `watch`.
    pub fn instances(&self, watch: &Arc<CallWatch>) -> Result<Instances> {
        Ok(Instances {
            world: self.world.world(watch)?,
            real_world: self.real_world.as_ref().map(|w| w.world(watch)).transpose()?,
            vla: self.vla.vla(watch)?,
            distance: self.distance.as_ref().map(|d| d.distance(watch)).transpose()?,
            selection: self.selection.as_ref().map(|s| s.selection(watch)).transpose()?,
        })
    }
}

/// One worker's plugin objects for one variant.
pub struct Instances {
    pub world: Box<dyn WorldModel>,
    pub real_world: Option<Box<dyn WorldModel>>,
    pub vla: Box<dyn Vla>,
    pub distance: Option<Box<dyn ChunkDistance>>,
    pub selection: Option<Box<dyn SelectionRule>>,
}

pub fn prepare(variant: &Variant) -> Result<Prepared> {
    let config = &variant.config;
    let in_variant = |e: anyhow::Error| {
        if variant.name.is_empty() {
            e
        } else {
            e.context(format!("in variant [{}]", variant.name))
        }
    };
    prepare_inner(variant, config).map_err(in_variant)
}

fn prepare_inner(variant: &Variant, config: &ExperimentConfig) -> Result<Prepared> {
    let load = |section: &str, spec: &vlaps_config::PluginSpec, kind| {
        plugins::load(section, spec, kind)
            .map_err(|e| anyhow::anyhow!("{e:#}{}", config.origin(&format!("{section}.plugin"))))
    };
    let world = load("world", &config.world, PluginKind::WorldModel)?;
    let real_world = config.real_world.as_ref().map(|s| load("real_world", s, PluginKind::WorldModel)).transpose()?;
    let vla_spec = config
        .vla
        .as_ref()
        .context("[vla] needs `plugin = \"<built-in name or path>\"` (only `replay` runs without a VLA)")?;
    let vla = load("vla", vla_spec, PluginKind::Vla)?;
    let distance = config.distance.as_ref().map(|s| load("distance", s, PluginKind::ChunkDistance)).transpose()?;
    let selection = config.selection.as_ref().map(|s| load("selection", s, PluginKind::SelectionRule)).transpose()?;

    let mut prepared = Prepared {
        name: variant.name.clone(),
        config: config.clone(),
        resolved: variant.resolved.clone(),
        world,
        real_world,
        vla,
        distance,
        selection,
        library: None,
        library_sha256: None,
        vla_digest: String::new(),
        tasks: Vec::new(),
        search_tasks: Vec::new(),
        chunk_shape: ChunkShape { chunk_len: 0, action_dim: 0 },
    };
    // One instance of each, to check that they start and fit together.
    let instances = prepared.instances(&Arc::new(CallWatch::default())).map_err(|e| with_table_origin(config, e))?;
    let search_info = instances.world.info()?;
    // Episodes execute in the real world: its tasks, limits and cameras count.
    let (info, executing) = match &instances.real_world {
        Some(real) => (real.info()?, prepared.real_world.as_ref().expect("instances follow the plugins")),
        None => (search_info.clone(), &prepared.world),
    };
    let spec = instances.vla.spec()?;
    prepared.chunk_shape = ChunkShape { chunk_len: spec.chunk_len, action_dim: spec.action_dim };
    prepared.vla_digest = spec.digest.clone();
    check_fit(&prepared, &spec, &info, executing, &search_info)?;
    if config.videos != Videos::None {
        prepared.config.episode.video_camera = Some(video_camera(config, &info, executing)?);
    }
    if config.search.steps_per_edge > spec.chunk_len {
        bail!(
            "search.chunk_steps = {} is longer than the VLA's chunks ({} steps)",
            config.search.steps_per_edge,
            spec.chunk_len
        );
    }
    if config.modes.contains(&Mode::Vlaps) && config.search.leaf_value.needs_values() && !spec.value {
        bail!(
            "search.leaf_value = \"{}\" values leaves with the VLA's value output, but the VLA ({}) has none \
             (its spec says value = false; for torchscript, a model with a `value` method and \"value\": true in its contract)",
            config.search.leaf_value.name(),
            prepared.vla.record.name
        );
    }
    if config.modes.contains(&Mode::Vlaps) {
        let (library, sha256) = load_library(config, prepared.chunk_shape)?;
        (prepared.library, prepared.library_sha256) = (Some(library), Some(sha256));
    }
    (prepared.tasks, prepared.search_tasks) =
        select_tasks(config, &info, prepared.real_world.is_some().then_some(&search_info))?;
    check_tasks(&prepared, info.action_dim as usize)?;
    Ok(prepared)
}

/// The VLA's actions and cameras fit the world episodes execute in, and the
/// search world when it is another.
fn check_fit(
    prepared: &Prepared,
    spec: &VlaSpec,
    info: &WorldInfo,
    executing: &LoadedPlugin,
    search_info: &WorldInfo,
) -> Result<()> {
    let worlds =
        [(info, executing)].into_iter().chain(prepared.real_world.is_some().then_some((search_info, &prepared.world)));
    for (world_info, world) in worlds {
        if spec.action_dim != world_info.action_dim {
            bail!(
                "the VLA ({}) produces {}-D actions but the world model ({}) takes {}-D actions",
                prepared.vla.record.name,
                spec.action_dim,
                world.record.name,
                world_info.action_dim
            );
        }
        if let Some(missing) = spec.images.iter().find(|c| !world_info.cameras.iter().any(|w| &w.name == *c)) {
            let offered: Vec<&str> = world_info.cameras.iter().map(|c| c.name.as_str()).collect();
            bail!(
                "the VLA ({}) reads camera '{missing}', which the world model ({}) does not render (it offers: {})",
                prepared.vla.record.name,
                world.record.name,
                if offered.is_empty() { "no cameras".to_string() } else { offered.join(", ") }
            );
        }
    }
    Ok(())
}

/// The camera `experiment.videos` films.
fn video_camera(config: &ExperimentConfig, info: &WorldInfo, executing: &LoadedPlugin) -> Result<String> {
    let camera = match &config.video_camera {
            Some(name) if info.cameras.iter().any(|c| &c.name == name) => name.clone(),
            Some(name) => bail!(
                "experiment.video_camera = \"{name}\": the world episodes execute in ({}) renders no such camera (it offers: {})",
                executing.record.name,
                info.cameras.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")
            ),
            None => info.cameras.first().map(|c| c.name.clone()).with_context(|| {
                format!("experiment.videos: the world episodes execute in ({}) renders no camera to film", executing.record.name)
            })?,
        };
    video::check_encoder().context("experiment.videos")?;
    video::check_encoder().context("experiment.videos")?;
    Ok(camera)
}

/// The chunk library and its SHA-256.
fn load_library(config: &ExperimentConfig, shape: ChunkShape) -> Result<(ChunkLibrary, String)> {
    let spec = config.library.as_ref().expect("validation requires a library for vlaps");
    let library = ChunkLibrary::load(&spec.path, spec.stats.as_deref())
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("[library]{}{}", config.origin("library.path"), config.origin("library.stats")))?;
    library.check_matches(shape).map_err(anyhow::Error::msg).context("[library]")?;
    let sha256 = plugins::sha256_of(&spec.path).context("[library]")?;
    Ok((library, sha256))
}

/// Tasks with their index in a world's task list.
type IndexedTasks = Vec<(u32, TaskInfo)>;

/// The tasks to run, by index in the world episodes execute in, and with a
/// separate search world, each one's index there.
fn select_tasks(
    config: &ExperimentConfig,
    info: &WorldInfo,
    search_info: Option<&WorldInfo>,
) -> Result<(IndexedTasks, Vec<u32>)> {
    let tasks: IndexedTasks = match &config.tasks {
        None => info.tasks.iter().cloned().enumerate().map(|(i, t)| (i as u32, t)).collect(),
        Some(names) => names
            .iter()
            .map(|name| {
                let i = find_task(info, name).context("experiment.tasks")?;
                Ok((i as u32, info.tasks[i].clone()))
            })
            .collect::<Result<_>>()?,
    };
    if tasks.is_empty() {
        bail!("the world model offers no tasks to run");
    }
    let Some(search_info) = search_info else { return Ok((tasks, Vec::new())) };
    let search_tasks = tasks
        .iter()
        .map(|(_, task)| {
            let i = find_task(search_info, &task.name)
                .context("[real_world]: the search world [world] must have every task it runs")?;
            let theirs = &search_info.tasks[i];
            if theirs.num_init_states != task.num_init_states {
                bail!(
                    "task \"{}\" has {} initial states in [real_world] but {} in [world]: they must be the same task",
                    task.name,
                    task.num_init_states,
                    theirs.num_init_states
                );
            }
            Ok(i as u32)
        })
        .collect::<Result<_>>()?;
    Ok((tasks, search_tasks))
}

/// Each task's episode limits and initial states make sense.
fn check_tasks(prepared: &Prepared, action_dim: usize) -> Result<()> {
    let config = &prepared.config;
    for (_, task) in &prepared.tasks {
        let limits = config.episode.limits(&task.defaults, action_dim);
        let whose = match config.episode.wait_action {
            Some(_) => "episode.wait_action".to_string(),
            None => format!("task \"{}\"'s wait action", task.name),
        };
        if limits.wait_action.len() != action_dim {
            bail!("{whose} has {} values but actions have {}", limits.wait_action.len(), action_dim);
        }
        if let Some(bad) = limits.wait_action.iter().find(|x| !x.is_finite()) {
            bail!("{whose} holds {bad}: the wait steps need finite actions");
        }
        if limits.wait_steps > limits::MAX_WAIT_STEPS {
            bail!(
                "task \"{}\" waits {} steps, at most {} are allowed",
                task.name,
                limits.wait_steps,
                limits::MAX_WAIT_STEPS
            );
        }
        if limits.max_steps == 0 {
            bail!("task \"{}\": max_steps is 0; set episode.max_steps", task.name);
        }
        if let Some(bad) = prepared.init_states(task).into_iter().find(|&i| i >= task.num_init_states) {
            bail!(
                "experiment.init_states: task \"{}\" has {} initial states, so {bad} is out of range",
                task.name,
                task.num_init_states
            );
        }
    }
    Ok(())
}

/// A plugin's refusal of its table, with a note on the keys of that table given with `--set`.
fn with_table_origin(config: &ExperimentConfig, error: anyhow::Error) -> anyhow::Error {
    let text = format!("{error:#}");
    let sections = [
        Some(("world", &config.world)),
        config.vla.as_ref().map(|v| ("vla", v)),
        config.distance.as_ref().map(|d| ("distance", d)),
        config.selection.as_ref().map(|s| ("selection", s)),
    ];
    let notes: String = sections
        .into_iter()
        .flatten()
        .filter(|(section, _)| text.starts_with(&format!("[{section}]")))
        .map(|(section, spec)| config.plugin_table_origin(section, &spec.base_dir))
        .collect();
    anyhow::anyhow!("{text}{notes}")
}

/// The index of the world's task called `name`; the error lists the tasks it has.
pub fn find_task(info: &WorldInfo, name: &str) -> Result<usize> {
    info.tasks.iter().position(|t| t.name == name).with_context(|| {
        let known: Vec<&str> = info.tasks.iter().map(|t| t.name.as_str()).collect();
        format!("the world has no task \"{name}\" (it has: {})", known.join(", "))
    })
}

/// The order a run plays its episodes in: rounds if any variant asks for them.
pub fn order(prepared: &[Prepared]) -> RunOrder {
    match prepared.iter().any(|p| p.config.order == RunOrder::Rounds) {
        true => RunOrder::Rounds,
        false => RunOrder::Variants,
    }
}

/// The episodes a run plays at once: the most any variant asks for.
pub fn workers(prepared: &[Prepared]) -> usize {
    prepared.iter().map(|p| p.config.workers).max().unwrap_or(1)
}
