//! LIBERO tasks from the bundles `tools/libero/export.py` writes: each task
//! folder holds a `task.toml` (a `[[tasks]]` entry) beside its scene and
//! initial states; `world.toml` at the root gives the robot's controller and
//! cameras for all of them.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::config::{Config, ControllerConfig, ObservationConfig, TaskConfig};

pub const DIR_VARIABLE: &str = "VLAPS_LIBERO_DIR";

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct BundleWorld {
    controller: ControllerConfig,
    #[serde(default)]
    observation: ObservationConfig,
}

fn read_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
}

fn locate(config: &Config, base_dir: &Path) -> Result<PathBuf, String> {
    let export_hint = "export them with tools/libero/setup (see the README's LIBERO section)";
    let named = match (&config.libero_dir, std::env::var_os(DIR_VARIABLE)) {
        (Some(dir), _) => Some(("libero_dir".to_string(), base_dir.join(dir))),
        (None, Some(dir)) => Some((format!("${DIR_VARIABLE}"), PathBuf::from(dir))),
        (None, None) => None,
    };
    if let Some((source, dir)) = named {
        return match dir.join("world.toml").is_file() {
            true => Ok(dir),
            false => Err(format!(
                "{source} = {}: no exported LIBERO bundles there (world.toml missing); {export_hint}",
                dir.display()
            )),
        };
    }
    base_dir.ancestors().map(|d| d.join(".deps/libero")).find(|d| d.join("world.toml").is_file()).ok_or_else(|| {
        format!(
            "no LIBERO bundles in .deps/libero above {} (nor libero_dir, nor ${DIR_VARIABLE}); {export_hint}",
            base_dir.display()
        )
    })
}

/// The exported task folders a pattern names, in index order.
fn task_dirs(root: &Path, pattern: &str) -> Result<Vec<PathBuf>, String> {
    let (suite, index) = pattern.split_once('/').ok_or_else(|| {
        format!("libero = \"{pattern}\": expected \"suite/index\" or \"suite/*\", e.g. \"libero_object/0\"")
    })?;
    let suite_dir = root.join(suite);
    let mut exported: Vec<(u32, PathBuf)> = std::fs::read_dir(&suite_dir)
        .map_err(|_| {
            let suites: Vec<String> = std::fs::read_dir(root)
                .into_iter()
                .flatten()
                .flatten()
                .filter(|e| e.path().is_dir() && e.file_name() != "assets")
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            format!(
                "libero = \"{pattern}\": suite '{suite}' is not exported in {} (exported: {})",
                root.display(),
                suites.join(", ")
            )
        })?
        .flatten()
        .filter_map(|e| Some((e.file_name().to_str()?.parse().ok()?, e.path())))
        .filter(|(_, p): &(u32, PathBuf)| p.join("task.toml").is_file())
        .collect();
    exported.sort();
    if index == "*" {
        return Ok(exported.into_iter().map(|(_, p)| p).collect());
    }
    let wanted: u32 =
        index.parse().map_err(|_| format!("libero = \"{pattern}\": '{index}' is neither a task index nor *"))?;
    match exported.into_iter().find(|(i, _)| *i == wanted) {
        Some((_, path)) => Ok(vec![path]),
        None => {
            Err(format!("libero = \"{pattern}\": task {wanted} of {suite} is not exported in {}", suite_dir.display()))
        }
    }
}

/// Appends the selected LIBERO tasks to `config.tasks` (with paths made absolute)
/// and fills the controller and observation defaults from the bundle.
pub fn expand(config: &mut Config, base_dir: &Path) -> Result<(), String> {
    let Some(selection) = config.libero.clone() else {
        return Ok(());
    };
    let root = locate(config, base_dir)?;
    let world: BundleWorld = read_toml(&root.join("world.toml"))?;
    for pattern in selection.patterns() {
        for dir in task_dirs(&root, pattern)? {
            let mut task: TaskConfig = read_toml(&dir.join("task.toml"))?;
            task.scene = dir.join(&task.scene);
            task.init_states = task.init_states.map(|p| dir.join(p));
            if config.tasks.iter().all(|t| t.name != task.name) {
                config.tasks.push(task);
            }
        }
    }
    config.controller.get_or_insert(world.controller);
    let observation = &mut config.observation;
    if observation.cameras.is_empty() {
        observation.cameras = world.observation.cameras;
    }
    if observation.hidden_geom_groups.is_none() {
        observation.hidden_geom_groups = world.observation.hidden_geom_groups;
    }
    // A LIBERO policy was trained on observations taken by robosuite's clock.
    observation.robosuite_sampling.get_or_insert(true);
    Ok(())
}
