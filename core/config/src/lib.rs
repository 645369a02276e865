//! The experiment config of `vlaps-host`, parsed in two stages (as Arti's
//! `tor_config` does): each TOML file into plain optional values ([`raw`]),
//! checked for shape with file and line; then the layers (`extends`), the
//! `--set` overrides and each `[sweep]` variant are merged and validated into an
//! [`ExperimentConfig`] the rest of the program uses.

pub(crate) mod layers;
pub mod raw;
mod validate;

use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Duration;

use vlaps_search::{EpisodeSettings, Mode, SearchSettings};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// The file cannot be read.
    Io,
    /// Not valid TOML.
    Syntax,
    /// Valid TOML, not as expected: an unknown key or a value of the wrong type.
    Schema,
    /// As expected, but semantically wrong: a value out of range, a missing section.
    Invalid,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    pub path: PathBuf,
    pub kind: ErrorKind,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.message)
    }
}

impl std::error::Error for ConfigError {}

/// A plugin reference and the table handed to it.
#[derive(Debug, Clone, PartialEq)]
pub struct PluginSpec {
    /// A built-in name (`euclidean`) or an absolute path to a plugin library.
    pub plugin: String,
    pub config: toml::Table,
    /// Directory of the config file that set this section; the plugin resolves
    /// relative paths in its table against it.
    pub base_dir: PathBuf,
    /// How long one call may take (`timeout_s`, default [`DEFAULT_PLUGIN_TIMEOUT`]);
    /// it does not change results.
    pub timeout: Option<Duration>,
}

/// `timeout_s` when a plugin section does not set it: long enough for any single
/// step, render or batched forward pass, short enough to notice a hang.
pub const DEFAULT_PLUGIN_TIMEOUT: Duration = Duration::from_secs(600);

/// Bounds checked before anything is read whole or expanded, so that a typo
/// (or a hostile file) ends in an error instead of exhausting memory.
pub mod limits {
    /// A config file, `extends` layers included one by one.
    pub const MAX_CONFIG_BYTES: u64 = 1 << 20;
    /// Entries of `experiment.seeds`, `experiment.init_states` or `experiment.tasks`,
    /// a range such as `"0..50"` included.
    pub const MAX_LIST_LEN: usize = 100_000;
    /// Variants of a `[sweep]` grid (the product of its lists' lengths).
    pub const MAX_VARIANTS: usize = 10_000;
    /// `episode.wait_steps` (LIBERO waits 10).
    pub const MAX_WAIT_STEPS: u32 = 100_000;
    /// Episodes of one run's plan, all variants and modes together.
    pub const MAX_PLANNED_EPISODES: usize = 1_000_000;
}

/// At most `max_chars` characters of `text` for an error message, with control
/// characters escaped, so that a binary or huge file cannot flood a terminal.
pub fn excerpt(text: &str, max_chars: usize) -> String {
    let mut short = String::new();
    for c in text.chars().take(max_chars) {
        match c.is_control() {
            true => short.extend(c.escape_default()),
            false => short.push(c),
        }
    }
    if text.chars().nth(max_chars).is_some() {
        short.push_str("...");
    }
    short
}

/// What a run does when an episode fails with a plugin error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnEpisodeError {
    /// Stop: episodes after the failed one (in run order) are not kept.
    Stop,
    /// Record the episode with its error and go on.
    Continue,
}

/// The order a run plays its episodes in (`experiment.order`). It changes no
/// result, only which episodes a run stopped early already holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum RunOrder {
    /// Variant by variant, then mode, task, initial state and seed.
    #[default]
    Variants,
    /// In rounds, one per initial state and seed: every variant, mode and
    /// task at the first before any at the second, so that a long run
    /// stopped at any point has the same initial states in every cell.
    Rounds,
}

/// Where a run's workers play their episodes (`experiment.isolation`). It
/// changes no result, only what a crashing plugin can take down.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Isolation {
    /// Threads of the host: a plugin that aborts or segfaults ends the run
    /// (finished episodes are kept), a hung call's thread is abandoned.
    Thread,
    /// One child process per worker, supervised by the host: an abort, a
    /// segfault, an out-of-memory kill or a hang ends only that episode, and
    /// a hung process is killed. The default: it costs a worker's start once
    /// (benches/isolation.rs), nothing per episode to speak of.
    #[default]
    Process,
}

/// Which executed episodes `experiment.videos` films.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Videos {
    None,
    Failures,
    All,
}

impl Videos {
    pub fn wants(self, success: bool) -> bool {
        match self {
            Videos::None => false,
            Videos::Failures => !success,
            Videos::All => true,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct LibrarySpec {
    pub path: PathBuf,
    pub stats: Option<PathBuf>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InitStates {
    /// Every initial state each task offers.
    All,
    List(Vec<u32>),
}

/// A validated experiment: everything one run of one variant needs.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentConfig {
    pub name: String,
    pub modes: Vec<Mode>,
    pub seeds: Vec<u64>,
    /// Task names to run; `None` runs every task the world offers.
    pub tasks: Option<Vec<String>>,
    pub init_states: InitStates,
    pub workers: usize,
    pub order: RunOrder,
    pub out: Option<PathBuf>,
    /// Write each episode's executed actions to `<out>/actions/` (for building libraries).
    pub save_actions: bool,
    /// Film executed episodes to `<out>/videos/` (MP4, H.264, through ffmpeg).
    pub videos: Videos,
    /// The camera filmed; `None`: the real world's first camera.
    pub video_camera: Option<String>,
    pub video_fps: u32,
    pub on_episode_error: OnEpisodeError,
    /// Where the workers run their episodes.
    pub isolation: Isolation,
    /// With process isolation: an episode whose worker process crashed or
    /// hung is run once more, in a fresh process, before its error counts.
    pub retry_crashed: bool,
    /// With process isolation: each worker process's address space limit
    /// (RLIMIT_AS), in MiB.
    pub worker_memory_mb: Option<u64>,
    /// The search world; also the world episodes execute in unless `real_world` is given.
    pub world: PluginSpec,
    /// The world episodes execute in (LIBERO's own env, a robot): at every
    /// decision its state is handed to `world`, where the search runs.
    pub real_world: Option<PluginSpec>,
    /// Needed to run episodes; `vlaps-host replay` uses the world alone.
    pub vla: Option<PluginSpec>,
    /// Needed by mode `vlaps` only.
    pub distance: Option<PluginSpec>,
    pub selection: Option<PluginSpec>,
    pub library: Option<LibrarySpec>,
    pub search: SearchSettings,
    pub episode: EpisodeSettings,
    /// Dotted keys given with `--set`, so that an error about a path can say
    /// where the path came from and what it was relative to.
    pub set_on_command_line: Vec<String>,
}

impl ExperimentConfig {
    /// Where `key` came from, for error messages: "" when from a config file.
    pub fn origin(&self, key: &str) -> String {
        if !self.set_on_command_line.iter().any(|k| k == key) {
            return String::new();
        }
        if is_cwd_relative_key(key) {
            format!(" ({key} was given with --set: a relative path there is relative to the current directory)")
        } else {
            format!(" ({key} was given with --set)")
        }
    }

    /// The note for a plugin's error when part of its table came from `--set`.
    pub fn plugin_table_origin(&self, section: &str, base_dir: &Path) -> String {
        let prefix = format!("{section}.config.");
        let keys: Vec<&str> =
            self.set_on_command_line.iter().filter(|k| k.starts_with(&prefix)).map(String::as_str).collect();
        if keys.is_empty() {
            return String::new();
        }
        format!(
            " ({} given with --set; relative paths in [{section}.config] are relative to {}, the directory of the config file that sets [{section}])",
            keys.join(", "),
            base_dir.display()
        )
    }
}

/// `--set` keys whose relative paths are taken against the current directory.
fn is_cwd_relative_key(key: &str) -> bool {
    matches!(key, "library.path" | "library.stats") || key.ends_with(".plugin")
}

/// One point of the `[sweep]` grid (the whole experiment when there is no sweep).
#[derive(Debug, Clone, PartialEq)]
pub struct Variant {
    /// `key=value, ...`; empty without a sweep.
    pub name: String,
    pub config: ExperimentConfig,
    /// The merged TOML this variant was validated from, as recorded with results.
    pub resolved: toml::Table,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Experiment {
    pub source: PathBuf,
    pub variants: Vec<Variant>,
}

/// The part of a variant's name that names its `[ablations]` entry.
pub const ABLATION: &str = "ablation";

/// A variant's name: its ablation, then each swept key with its value as
/// shown, as `key=value` parts joined by `, `.
pub fn variant_name(parts: &[(String, String)]) -> String {
    parts.iter().map(|(key, value)| format!("{key}={value}")).collect::<Vec<_>>().join(", ")
}

/// The `(key, value)` parts of a name `variant_name` wrote. A part starts
/// where `, ` is followed by a key and `=`, so list values keep their commas.
pub fn variant_parts(name: &str) -> Vec<(&str, &str)> {
    let is_key = |text: &str| {
        text.split_once('=').is_some_and(|(key, _)| {
            !key.is_empty() && key.chars().all(|c| c.is_alphanumeric() || matches!(c, '_' | '-' | '.' | '"'))
        })
    };
    let mut starts = vec![0];
    starts.extend(name.match_indices(", ").map(|(at, _)| at + 2).filter(|&at| is_key(&name[at..])));
    let ends = starts.iter().skip(1).map(|&at| at - 2).chain([name.len()]);
    starts.iter().zip(ends).filter_map(|(&from, to)| name[from..to].split_once('=')).collect()
}

/// Loads `path` with its `extends` chain, applies `overrides` (`key=value`,
/// TOML values; bare words are strings), expands `[ablations]` and `[sweep]` and
/// validates each variant.
pub fn load(path: &Path, overrides: &[String]) -> Result<Experiment, ConfigError> {
    let invalid = |message| ConfigError { path: path.to_path_buf(), kind: ErrorKind::Invalid, message };
    let mut layered = layers::load_layers(path)?;
    let cwd = std::env::current_dir().unwrap_or_else(|_| PathBuf::from("."));
    for assignment in overrides {
        let (key, value) = layers::parse_override(assignment).map_err(invalid)?;
        layers::assign(&mut layered, &key, value, &cwd).map_err(invalid)?;
    }
    let ablations = layers::ablation_list(&mut layered.table).map_err(invalid)?;
    let grid = layers::sweep_grid(&mut layered.table).map_err(invalid)?;
    if let Some((name, key)) = ablations.iter().find_map(|(name, changes)| {
        changes.iter().find(|(k, _)| grid[0].iter().any(|(swept, _, _)| swept == k)).map(|(k, _)| (name, k))
    }) {
        return Err(invalid(format!(
            "ablations.{name} sets `{key}`, which [sweep] also sets: keep each key in one of them"
        )));
    }
    let top_dir = layers::parent_dir(path);
    let mut variants = Vec::with_capacity(ablations.len() * grid.len());
    for ((ablation, changes), assignments) in ablations.iter().flat_map(|a| grid.iter().map(move |g| (a, g))) {
        let mut variant = layered.clone();
        let mut names: Vec<(String, String)> =
            (!ablation.is_empty()).then(|| (ABLATION.to_string(), ablation.clone())).into_iter().collect();
        for (key, value) in changes {
            layers::assign(&mut variant, key, value.clone(), &top_dir)
                .map_err(|message| invalid(format!("ablations.{ablation}: {message}")))?;
        }
        for (key, value, shown) in assignments {
            names.push((key.clone(), shown.clone()));
            layers::assign(&mut variant, key, value.clone(), &top_dir)
                .map_err(|message| invalid(format!("sweep: {message}")))?;
        }
        let name = variant_name(&names);
        let mut config = validate::validate(&variant, path).map_err(|mut e| {
            if !name.is_empty() {
                e.message = format!("in variant [{name}]: {}", e.message);
            }
            e
        })?;
        config.set_on_command_line =
            overrides.iter().filter_map(|o| o.split_once('=')).map(|(k, _)| k.trim().to_string()).collect();
        variants.push(Variant { name, config, resolved: variant.table });
    }
    Ok(Experiment { source: path.to_path_buf(), variants })
}

#[cfg(test)]
mod tests;
