//! `torchscript`: a VLA exported with `torch.jit.script` or `torch.jit.trace`,
//! run by libtorch on CPU.
//!
//! The model file `policy.pt` comes with `policy.json`, its contract:
//!
//! ```json
//! {"format": "vlaps-torchscript-v1",
//!  "cameras": [{"name": "agentview", "height": 64, "width": 64}],
//!  "state": [{"name": "eef_pos", "dim": 3}, {"name": "gripper_qpos", "dim": 2}],
//!  "chunk_len": 4, "action_dim": 7,
//!  "action_normalization": {"scheme": "bounds", "low": [..], "high": [..]},
//!  "stochastic": false}
//! ```
//!
//! and `forward(images: List[Tensor], state: Tensor, instruction: List[str])`
//! with one `uint8 [B, 3, H, W]` tensor per camera in the listed order, the
//! listed state vectors concatenated as `float32 [B, S]`, and one instruction per
//! row; it returns `float32 [B, chunk_len, action_dim]` actions in the normalized
//! space (or a dict holding them under `"actions"`), which the plugin maps back
//! to the world's action space with `action_normalization`.
//!
//! With `"value": true` in the contract the module also has
//! `value(images, state, instruction)` on the same inputs, returning `float32 [B]`
//! in [0, 1]: the chance that the task succeeds from each observation, which
//! `search.leaf_value = "model"` or `"mixed"` values leaves with.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::Deserialize;
use sha2::{Digest, Sha256};
use tch::{CModule, IValue, Kind, Tensor};
use vlaps_plugin_api::{
    anyhow, export_plugin, parse_plugin_config, Normalization, Observation, PluginContext, Vla, VlaSpec,
};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The TorchScript file; its contract `<name>.json` sits beside it.
    pub model: PathBuf,
    /// libtorch intra-op threads.
    #[serde(default = "default_threads")]
    pub threads: i32,
}

fn default_threads() -> i32 {
    1
}

#[derive(Debug, Clone, Deserialize)]
pub struct Camera {
    pub name: String,
    pub height: u32,
    pub width: u32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct StateInput {
    pub name: String,
    pub dim: usize,
}

/// `<model>.json`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Contract {
    pub format: String,
    pub cameras: Vec<Camera>,
    pub state: Vec<StateInput>,
    pub chunk_len: u32,
    pub action_dim: u32,
    pub action_normalization: Option<Normalization>,
    #[serde(default)]
    pub stochastic: bool,
    /// The module has a `value` method.
    #[serde(default)]
    pub value: bool,
    /// Anything the exporter wants to keep (training config, step): not read.
    #[serde(default)]
    pub training: Option<serde_json::Value>,
}

pub const FORMAT: &str = "vlaps-torchscript-v1";

/// libtorch's default generator is process-wide: seeding and running a
/// stochastic model is one critical section, so runs repeat with several workers.
static SEEDED_FORWARD: Mutex<()> = Mutex::new(());

pub struct TorchVla {
    module: CModule,
    contract: Contract,
    model_path: PathBuf,
    /// SHA-256 of the model file and its contract, as hex.
    digest: String,
}

impl TorchVla {
    pub fn load(config: &Config, base_dir: &Path) -> Result<Self, String> {
        let model_path = base_dir.join(&config.model);
        if !model_path.is_file() {
            return Err(format!("model file not found: {}", model_path.display()));
        }
        let contract_path = model_path.with_extension("json");
        let text = std::fs::read_to_string(&contract_path)
            .map_err(|e| format!("{}: cannot read the model's contract: {e}", contract_path.display()))?;
        let contract: Contract =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", contract_path.display()))?;
        if contract.format != FORMAT {
            return Err(format!("{}: format \"{}\", expected \"{FORMAT}\"", contract_path.display(), contract.format));
        }
        if let Some(normalization) = &contract.action_normalization {
            normalization
                .check(contract.action_dim as usize)
                .map_err(|e| format!("{}: action_normalization: {e}", contract_path.display()))?;
        }
        tch::set_num_threads(config.threads.max(1));
        let module = CModule::load(&model_path).map_err(|e| {
            format!("{}: not a loadable TorchScript model: {}", model_path.display(), first_line(&e.to_string()))
        })?;
        let digest = digest_of(&[
            &std::fs::read(&model_path).map_err(|e| format!("{}: {e}", model_path.display()))?,
            text.as_bytes(),
        ]);
        let mut vla = TorchVla { module, contract, model_path, digest };
        vla.probe()?;
        Ok(vla)
    }

    /// One forward on a zero batch, to check inputs and output shape at start-up.
    fn probe(&mut self) -> Result<(), String> {
        let (images, state) = self.zero_inputs();
        let state_dim = state.size()[1];
        let out = self.forward(images, state, vec![String::new(); 2]).map_err(|e| {
            format!(
                "{}: the model rejected a probe batch shaped by its contract \
                 (images {:?}, state [B, {state_dim}], instruction List[str]): {e}",
                self.model_path.display(),
                self.contract
                    .cameras
                    .iter()
                    .map(|c| format!("u8 [B, 3, {}, {}]", c.height, c.width))
                    .collect::<Vec<_>>()
            )
        })?;
        let expected = [2, self.contract.chunk_len as i64, self.contract.action_dim as i64];
        if out.size() != expected {
            return Err(format!(
                "{}: the model returns shape {:?} for a batch of 2, its contract says {:?}",
                self.model_path.display(),
                out.size(),
                expected
            ));
        }
        if self.contract.value {
            let (images, state) = self.zero_inputs();
            let values = self
                .value(images, state, vec![String::new(); 2])
                .map_err(|e| format!("{}: the contract says \"value\": true, but {e}", self.model_path.display()))?;
            if values.size() != [2] {
                return Err(format!(
                    "{}: the model's value returns shape {:?} for a batch of 2, expected [2]",
                    self.model_path.display(),
                    values.size()
                ));
            }
        }
        Ok(())
    }

    fn zero_inputs(&self) -> (Vec<Tensor>, Tensor) {
        let images = self
            .contract
            .cameras
            .iter()
            .map(|c| Tensor::zeros([2, 3, c.height as i64, c.width as i64], (Kind::Uint8, tch::Device::Cpu)))
            .collect();
        let state_dim: usize = self.contract.state.iter().map(|s| s.dim).sum();
        (images, Tensor::zeros([2, state_dim as i64], (Kind::Float, tch::Device::Cpu)))
    }

    /// One call of the module's `method` on the contract's inputs.
    fn call(
        &mut self,
        method: &str,
        images: Vec<Tensor>,
        state: Tensor,
        instructions: Vec<String>,
    ) -> Result<IValue, String> {
        let inputs = [IValue::TensorList(images), IValue::Tensor(state), IValue::StringList(instructions)];
        // The graph executor's optimizations depend on the shapes of earlier calls (the
        // probe's batch of 2, the search's batches), and an optimized graph may round
        // differently on some CPUs: off, a call's result depends on its inputs alone, as
        // tools/serve computes it. The switch is per thread, so it is set on every call.
        tch::jit::set_graph_executor_optimize(false);
        tch::no_grad(|| self.module.method_is(method, &inputs)).map_err(|e| first_line(&e.to_string()))
    }

    fn forward(&mut self, images: Vec<Tensor>, state: Tensor, instructions: Vec<String>) -> Result<Tensor, String> {
        match self.call("forward", images, state, instructions)? {
            IValue::Tensor(t) => Ok(t),
            IValue::GenericDict(entries) => entries
                .into_iter()
                .find_map(|(k, v)| match (k, v) {
                    (IValue::String(k), IValue::Tensor(t)) if k == "actions" => Some(t),
                    _ => None,
                })
                .ok_or_else(|| "the model returned a dict without an \"actions\" tensor".to_string()),
            other => Err(format!("the model returned {other:?}, expected a tensor or a dict with \"actions\"")),
        }
    }

    fn value(&mut self, images: Vec<Tensor>, state: Tensor, instructions: Vec<String>) -> Result<Tensor, String> {
        match self.call("value", images, state, instructions)? {
            IValue::Tensor(t) => Ok(t),
            other => Err(format!("its value method returned {other:?}, expected a tensor")),
        }
    }

    /// V(s) for `batch`, one call of the module's `value` for all of it.
    fn run_value(&mut self, batch: &[Observation], instruction: &str) -> Result<Vec<f32>, String> {
        if !self.contract.value {
            return Err("the model's contract declares no value (\"value\": true)".into());
        }
        let batch: Vec<&Observation> = batch.iter().collect();
        let (images, state) = self.inputs(&batch)?;
        let output = self.value(images, state, vec![instruction.to_string(); batch.len()])?;
        if output.size() != [batch.len() as i64] {
            return Err(format!("the model's value returned shape {:?}, expected [{}]", output.size(), batch.len()));
        }
        Vec::<f32>::try_from(output.to_kind(Kind::Float)).map_err(|e| format!("reading the model's value: {e}"))
    }

    fn inputs(&self, batch: &[&Observation]) -> Result<(Vec<Tensor>, Tensor), String> {
        let mut images = Vec::new();
        for camera in &self.contract.cameras {
            let mut pixels = Vec::with_capacity(batch.len() * camera.height as usize * camera.width as usize * 3);
            for observation in batch {
                let image = observation.image(&camera.name).ok_or_else(|| {
                    format!("the model reads camera '{}', which the observation does not have", camera.name)
                })?;
                if (image.height, image.width) != (camera.height, camera.width) {
                    return Err(format!(
                        "camera '{}' is {}x{}, the model expects {}x{}",
                        camera.name, image.height, image.width, camera.height, camera.width
                    ));
                }
                pixels.extend_from_slice(&image.pixels);
            }
            let hwc =
                Tensor::from_slice(&pixels).view([batch.len() as i64, camera.height as i64, camera.width as i64, 3]);
            images.push(hwc.permute([0, 3, 1, 2]).contiguous());
        }
        let mut state = Vec::new();
        for observation in batch {
            for input in &self.contract.state {
                let v = observation.vector(&input.name).ok_or_else(|| {
                    format!("the model reads the state vector '{}', which the observation does not have", input.name)
                })?;
                if v.len() != input.dim {
                    return Err(format!(
                        "state vector '{}' has {} values, the model expects {}",
                        input.name,
                        v.len(),
                        input.dim
                    ));
                }
                state.extend_from_slice(v);
            }
        }
        let state_dim: usize = self.contract.state.iter().map(|s| s.dim).sum();
        Ok((images, Tensor::from_slice(&state).view([batch.len() as i64, state_dim as i64])))
    }

    /// Chunks for `batch`, in the world's action space, one forward for all of it.
    fn run(&mut self, batch: &[&Observation], instruction: &str, seed: u64) -> Result<Vec<f32>, String> {
        let (images, state) = self.inputs(batch)?;
        let output = if self.contract.stochastic {
            let _guard = SEEDED_FORWARD.lock().unwrap_or_else(|e| e.into_inner());
            tch::manual_seed(seed as i64);
            self.forward(images, state, vec![instruction.to_string(); batch.len()])?
        } else {
            self.forward(images, state, vec![instruction.to_string(); batch.len()])?
        };
        let expected = [batch.len() as i64, self.contract.chunk_len as i64, self.contract.action_dim as i64];
        if output.size() != expected {
            return Err(format!("the model returned shape {:?}, expected {expected:?}", output.size()));
        }
        let flat: Vec<f32> = Vec::<f32>::try_from(output.to_kind(Kind::Float).flatten(0, -1))
            .map_err(|e| format!("reading the model's output: {e}"))?;
        Ok(match &self.contract.action_normalization {
            Some(n) => n.denormalize(&flat, self.contract.action_dim as usize),
            None => flat,
        })
    }
}

/// SHA-256 over `parts`, each preceded by its length so that no two splits collide.
fn digest_of(parts: &[&[u8]]) -> String {
    let mut hasher = Sha256::new();
    for part in parts {
        hasher.update((part.len() as u64).to_le_bytes());
        hasher.update(part);
    }
    hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn first_line(text: &str) -> String {
    text.lines().find(|l| !l.trim().is_empty()).unwrap_or(text).trim().to_string()
}

impl Vla for TorchVla {
    fn spec(&self) -> vlaps_plugin_api::Result<VlaSpec> {
        Ok(VlaSpec {
            chunk_len: self.contract.chunk_len,
            action_dim: self.contract.action_dim,
            images: self.contract.cameras.iter().map(|c| c.name.clone()).collect(),
            deterministic: !self.contract.stochastic,
            digest: self.digest.clone(),
            value: self.contract.value,
        })
    }

    fn predict(
        &mut self,
        observations: &[Observation],
        instruction: &str,
        seed: u64,
    ) -> vlaps_plugin_api::Result<Vec<f32>> {
        let batch: Vec<&Observation> = observations.iter().collect();
        self.run(&batch, instruction, seed).map_err(|e| anyhow!("{}: {e}", self.model_path.display()))
    }

    fn values(&mut self, observations: &[Observation], instruction: &str) -> vlaps_plugin_api::Result<Vec<f32>> {
        self.run_value(observations, instruction).map_err(|e| anyhow!("{}: {e}", self.model_path.display()))
    }
}

fn create(context: &PluginContext) -> vlaps_plugin_api::Result<TorchVla> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    TorchVla::load(&config, &context.base_dir).map_err(|e| anyhow!(e))
}

export_plugin!(Vla, create);
