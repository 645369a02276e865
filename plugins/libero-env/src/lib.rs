//! `libero-env`: LIBERO's own environment as a world model.
//!
//! The env runs in a Python child process (the LIBERO venv that
//! `tools/libero/setup` makes, serving `tools/libero/world_server.py`), which
//! the plugin starts, and starts again after the child died. Its states are
//! portable states (`export_state`), so it can be the `[real_world]` of an
//! experiment whose search runs in the `mujoco` world on the exported scenes,
//! or the search world itself, for side-by-side runs. It has LIBERO's task
//! names (`libero_object/0`), instructions, initial states and step limits.

mod child;

use std::cell::{Cell, RefCell};
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;
use vlaps_plugin_api::{
    anyhow, bail, check_actions, export_plugin, parse_plugin_config, CameraInfo, EpisodeDefaults, Image, NamedVector,
    Observation, PluginContext, PortableState, StateField, StepOutcome, TaskInfo, WorldInfo, WorldModel,
};
use vlaps_wire::{self as wire, Array, Dtype, Field, Value};

use child::{Child, Launch};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// LIBERO tasks: `"libero_object/0"`, `"libero_spatial/*"`, or a list of these.
    pub libero: Selection,
    /// Bodies observed as `object_pos/<name>` and `object_quat/<name>`, as the
    /// mujoco world's `observation.objects`.
    #[serde(default)]
    pub objects: Vec<String>,
    /// The goal's poses as the mujoco world's `observation.goal` observes
    /// them: `goal/object_pos`, `goal/object_quat`, `goal/target_pos`,
    /// `goal/target_quat` and `goal/target_inside` (not its boxes, clearance
    /// or support), so that a policy trained on them runs here too.
    #[serde(default)]
    pub goal: bool,
    /// Render `agentview_image` and `robot0_eye_in_hand_image` at this size
    /// (every step then renders, as LIBERO's evaluation does); 0: no cameras.
    #[serde(default)]
    pub image_size: u32,
    /// The seed of the env's reset, which places the fixtures; 0 is what the
    /// exported bundles were made with.
    #[serde(default)]
    pub seed: u64,
    /// Default: `.deps/libero-venv/bin/python` in the config's folder or one above it.
    pub python: Option<PathBuf>,
    /// Default: `tools/libero/world_server.py` of this checkout.
    pub server: Option<PathBuf>,
    /// Seconds to wait for any answer (a reset recompiles the scene: 2-9 s).
    #[serde(default = "default_timeout")]
    pub timeout_s: f64,
}

fn default_timeout() -> f64 {
    120.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum Selection {
    One(String),
    Many(Vec<String>),
}

/// What the plugin needs to start a child again: for forks and after a death.
#[derive(Debug, Clone)]
struct Setup {
    launch: Launch,
    hello: Vec<(String, Field)>,
}

/// The child is behind a `RefCell` because saving a state (`&self` in the
/// trait) is a request to it too.
pub struct LiberoEnv {
    setup: Setup,
    child: RefCell<Option<Child>>,
    info: WorldInfo,
    task: Cell<Option<u32>>,
}

fn locate(base_dir: &Path, given: &Option<PathBuf>, default: &str, what: &str) -> Result<PathBuf, String> {
    if let Some(path) = given {
        let path = base_dir.join(path);
        return match path.exists() {
            true => Ok(path),
            false => Err(format!("{what} = {}: no such file", path.display())),
        };
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    base_dir
        .ancestors()
        .chain(std::iter::once(repo.as_path()))
        .map(|d| d.join(default))
        .find(|p| p.exists())
        .ok_or_else(|| {
            format!(
                "no {default} above {} (set `{what}`); tools/libero/setup makes the LIBERO venv",
                base_dir.display()
            )
        })
}

fn text(value: &Value, key: &str) -> Result<String, String> {
    wire::entry(value, key)
        .and_then(Value::as_str)
        .map(str::to_string)
        .ok_or_else(|| format!("no str \"{key}\" in {}", wire::summarize(value)))
}

fn number(value: &Value, key: &str) -> Result<u64, String> {
    wire::entry(value, key)
        .and_then(Value::as_u64)
        .ok_or_else(|| format!("no integer \"{key}\" in {}", wire::summarize(value)))
}

fn array(value: &Value, key: &str) -> Result<wire::Decoded, String> {
    let entry = wire::entry(value, key).ok_or_else(|| format!("no \"{key}\" in {}", wire::summarize(value)))?;
    wire::decode_array(entry).map_err(|e| format!("\"{key}\": {e}"))
}

/// The arrays of a map (name -> array), in the child's order.
fn arrays(value: &Value) -> Result<Vec<(String, wire::Decoded)>, String> {
    let entries =
        value.as_map().ok_or_else(|| format!("expected a map of arrays, found {}", wire::summarize(value)))?;
    entries
        .iter()
        .map(|(k, v)| {
            let name = k
                .as_str()
                .map(str::to_string)
                .unwrap_or_else(|| String::from_utf8_lossy(k.as_slice().unwrap_or_default()).into_owned());
            wire::decode_array(v).map(|a| (name.clone(), a)).map_err(|e| format!("\"{name}\": {e}"))
        })
        .collect()
}

/// A map of arrays (name -> float64 array) as a portable state.
fn portable(value: &Value) -> Result<PortableState, String> {
    let fields = arrays(value)?;
    Ok(PortableState { fields: fields.into_iter().map(|(name, a)| StateField { name, values: a.values }).collect() })
}

fn state_fields(state: &PortableState) -> Field {
    Field::Map(
        state
            .fields
            .iter()
            .map(|f| (f.name.clone(), Field::Array(Array::floats(Dtype::F64, vec![f.values.len()], &f.values))))
            .collect(),
    )
}

fn parse_info(hello: &Value) -> Result<WorldInfo, String> {
    let tasks = wire::entry(hello, "tasks").and_then(Value::as_array).ok_or("the hello answer has no task list")?;
    let tasks = tasks
        .iter()
        .map(|t| {
            Ok(TaskInfo {
                name: text(t, "name")?,
                instruction: text(t, "instruction")?,
                num_init_states: number(t, "num_init_states")? as u32,
                defaults: EpisodeDefaults {
                    max_steps: Some(number(t, "max_steps")? as u32),
                    wait_steps: Some(number(t, "wait_steps")? as u32),
                    wait_action: Some(array(t, "wait_action")?.values.into_iter().map(|x| x as f32).collect()),
                },
                digest: String::new(),
            })
        })
        .collect::<Result<Vec<_>, String>>()?;
    let cameras =
        wire::entry(hello, "cameras").and_then(Value::as_array).ok_or("the hello answer has no camera list")?;
    let cameras = cameras
        .iter()
        .map(|c| {
            Ok(CameraInfo {
                name: text(c, "name")?,
                height: number(c, "height")? as u32,
                width: number(c, "width")? as u32,
            })
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok(WorldInfo { action_dim: number(hello, "action_dim")? as u32, tasks, cameras })
}

/// A new child, greeted with the plugin's config; its answer to `hello`.
fn greeted(setup: &Setup) -> Result<(Child, Value), String> {
    let mut child = Child::start(&setup.launch)?;
    let hello = child.call("hello", setup.hello.clone())?;
    Ok((child, hello))
}

impl LiberoEnv {
    pub fn new(config: Config, base_dir: &Path) -> Result<Self, String> {
        if !(config.timeout_s.is_finite() && config.timeout_s > 0.0) {
            return Err(format!("timeout_s = {}: expected a positive number of seconds", config.timeout_s));
        }
        let launch = Launch {
            python: locate(base_dir, &config.python, ".deps/libero-venv/bin/python", "python")?,
            server: locate(base_dir, &config.server, "tools/libero/world_server.py", "server")?,
            timeout: Duration::from_secs_f64(config.timeout_s),
        };
        let patterns = match &config.libero {
            Selection::One(p) => vec![p.clone()],
            Selection::Many(ps) => ps.clone(),
        };
        let settings = vec![
            ("libero".to_string(), Field::Texts(patterns)),
            ("objects".to_string(), Field::Texts(config.objects.clone())),
            ("goal".to_string(), Field::Bool(config.goal)),
            ("image_size".to_string(), Field::Int(config.image_size as i64)),
            ("seed".to_string(), Field::Int(config.seed as i64)),
        ];
        Self::start(Setup { launch, hello: vec![("config".to_string(), Field::Map(settings))] })
    }

    fn start(setup: Setup) -> Result<Self, String> {
        let (child, hello) = greeted(&setup)?;
        let info = parse_info(&hello).map_err(|e| format!("LIBERO's env introduced itself oddly: {e}"))?;
        Ok(LiberoEnv { setup, child: RefCell::new(Some(child)), info, task: Cell::new(None) })
    }

    /// Sends a request to the child, started again (and greeted) if it died.
    /// A child that dies on a request is dropped: the next reset starts another.
    fn call(&self, method: &str, args: Vec<(String, Field)>) -> vlaps_plugin_api::Result<Value> {
        if self.task.get().is_none() && method != "reset" {
            bail!("`{method}` before the first reset");
        }
        let mut slot = self.child.borrow_mut();
        if slot.as_mut().is_none_or(Child::exited) {
            *slot = Some(greeted(&self.setup).map_err(|e| anyhow!(e))?.0);
        }
        let child = slot.as_mut().expect("just started");
        let result = child.call(method, args);
        if result.is_err() && child.exited() {
            *slot = None;
            self.task.set(None);
        }
        result.map_err(|e| anyhow!(e))
    }

    fn export(&self) -> vlaps_plugin_api::Result<PortableState> {
        let answer = self.call("export_state", Vec::new())?;
        portable(&answer).map_err(|e| anyhow!("export_state: {e}"))
    }

    fn import(&self, state: &PortableState) -> vlaps_plugin_api::Result<()> {
        self.call("import_state", vec![("state".into(), state_fields(state))]).map(drop)
    }

    fn task(&self) -> vlaps_plugin_api::Result<u32> {
        self.task.get().ok_or_else(|| anyhow!("no task before the first reset"))
    }
}

/// A saved state: the portable state's fields, packed as one frame.
fn encode_state(task: u32, state: &PortableState) -> Vec<u8> {
    wire::encode_request(&[("task".into(), Field::Int(task as i64)), ("state".into(), state_fields(state))])
}

fn decode_state(bytes: &[u8]) -> Result<(u32, PortableState), String> {
    let value = wire::decode(bytes).map_err(|e| format!("not a state saved by libero-env: {e}"))?;
    let task = number(&value, "task")? as u32;
    Ok((task, portable(wire::entry(&value, "state").ok_or("not a state saved by libero-env")?)?))
}

impl WorldModel for LiberoEnv {
    fn info(&self) -> vlaps_plugin_api::Result<WorldInfo> {
        Ok(self.info.clone())
    }

    fn reset(&mut self, task: u32, init_state: u32) -> vlaps_plugin_api::Result<()> {
        if task as usize >= self.info.tasks.len() {
            bail!("task index {task} out of range ({} tasks)", self.info.tasks.len());
        }
        self.task.set(Some(task));
        let args = vec![("task".into(), Field::Int(task as i64)), ("init_state".into(), Field::Int(init_state as i64))];
        let result = self.call("reset", args).map(drop);
        if result.is_err() {
            self.task.set(None);
        }
        result
    }

    fn save_state(&self) -> vlaps_plugin_api::Result<Vec<u8>> {
        Ok(encode_state(self.task()?, &self.export()?))
    }

    fn restore_state(&mut self, state: &[u8]) -> vlaps_plugin_api::Result<()> {
        let (task, state) = decode_state(state).map_err(|e| anyhow!(e))?;
        if self.task.get() != Some(task) {
            self.reset(task, 0)?;
        }
        self.import(&state)
    }

    fn step(&mut self, actions: &[f32]) -> vlaps_plugin_api::Result<StepOutcome> {
        let dim = self.info.action_dim as usize;
        check_actions(actions, dim)?;
        let values: Vec<f64> = actions.iter().map(|&x| x as f64).collect();
        let actions = Array::floats(Dtype::F32, vec![actions.len() / dim, dim], &values);
        let answer = self.call("step", vec![("actions".into(), Field::Array(actions))])?;
        let flag = |key: &str| wire::entry(&answer, key).and_then(Value::as_bool).unwrap_or(false);
        Ok(StepOutcome {
            reward: wire::entry(&answer, "reward").and_then(Value::as_f64).unwrap_or(0.0),
            success: flag("success"),
            terminal: flag("terminal"),
            steps_executed: number(&answer, "steps_executed").map_err(|e| anyhow!("step: {e}"))? as u32,
            failure: wire::entry(&answer, "failure").and_then(Value::as_str).map(str::to_string),
        })
    }

    fn observe(&mut self, images: &[String]) -> vlaps_plugin_api::Result<Observation> {
        let answer = self.call("observe", vec![("images".into(), Field::Texts(images.to_vec()))])?;
        let part = |key: &str| {
            wire::entry(&answer, key).ok_or_else(|| anyhow!("observe: no \"{key}\" in {}", wire::summarize(&answer)))
        };
        let vectors = arrays(part("vectors")?).map_err(|e| anyhow!("observe: {e}"))?;
        let vectors = vectors
            .into_iter()
            .map(|(name, a)| NamedVector { name, values: a.values.into_iter().map(|x| x as f32).collect() })
            .collect();
        let mut rendered = Vec::new();
        for (name, a) in arrays(part("images")?).map_err(|e| anyhow!("observe: {e}"))? {
            let [height, width, 3] = a.shape[..] else {
                bail!("observe: image '{name}' has shape {:?}, expected (H, W, 3)", a.shape)
            };
            let pixels = a.values.into_iter().map(|x| x as u8).collect();
            rendered.push(Image { name, height: height as u32, width: width as u32, pixels });
        }
        Ok(Observation { images: rendered, vectors })
    }

    fn instruction(&self) -> vlaps_plugin_api::Result<String> {
        Ok(self.info.tasks[self.task()? as usize].instruction.clone())
    }

    /// A new child, reset to the task and given this world's state.
    fn fork(&self) -> vlaps_plugin_api::Result<Box<dyn WorldModel>> {
        let mut copy = LiberoEnv::start(self.setup.clone()).map_err(|e| anyhow!(e))?;
        if let Some(task) = self.task.get() {
            copy.reset(task, 0)?;
            copy.import(&self.export()?)?;
        }
        Ok(Box::new(copy))
    }

    fn export_state(&self) -> vlaps_plugin_api::Result<PortableState> {
        self.export()
    }

    fn import_state(&mut self, state: &PortableState) -> vlaps_plugin_api::Result<()> {
        self.import(state)
    }
}

fn create(context: &PluginContext) -> vlaps_plugin_api::Result<LiberoEnv> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    LiberoEnv::new(config, &context.base_dir).map_err(|e| anyhow!(e))
}

export_plugin!(WorldModel, create);

#[cfg(test)]
mod tests;
