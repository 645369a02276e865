//! `remote`: a VLA served over openpi's websocket policy-server protocol, so
//! that any policy behind an unmodified openpi server (`scripts/serve_policy.py`)
//! or behind `tools/serve` can be searched with.
//!
//! The wire (openpi's `websocket_policy_server.py` and `msgpack_numpy.py`):
//! binary websocket frames of msgpack; the server's metadata map first, then
//! one request map per response map; numpy arrays as maps with bin keys; a
//! text frame is the server's traceback. Which camera and which vectors go
//! under which request key is the config's [`request::Layout`].
//!
//! A server whose metadata holds `"vlaps_batch": {"max": N}` takes a batch of
//! up to N observations per request (arrays with a leading batch dimension, a
//! list of prompts, and `"vlaps_batch": B`) and answers actions of shape
//! (B, T, A): see docs/serving.md.

pub mod image;
pub mod pool;
pub mod request;

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Duration;

use serde::Deserialize;
use vlaps_plugin_api::{
    anyhow, bail, ensure, export_plugin, parse_plugin_config, Counter, Normalization, Observation, PluginContext,
    Result, Vla, VlaSpec,
};

use crate::pool::{Pool, Settings};
use crate::request::{ImageInput, Layout, StateInput};
use vlaps_wire::Value;
use vlaps_wire::{self as wire, Field};

/// `[vla.config]` of `plugin = "remote"`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The server, or a list of replicas: `ws://host:port`, or `wss://host:port` (TLS).
    #[serde(default = "default_url")]
    pub url: Urls,
    /// Connections per worker, assigned to the URLs in turn; a batch of
    /// observations is spread over them.
    #[serde(default = "one")]
    pub connections: usize,
    /// Sent as `Authorization: Api-Key <key>`.
    pub api_key: Option<String>,
    /// For wss://: the PEM certificates of a private CA, trusted instead of
    /// Mozilla's public roots (relative to the config file).
    pub ca_file: Option<PathBuf>,
    /// Seconds to wait for one response.
    #[serde(default = "default_timeout")]
    pub timeout_s: f64,
    #[serde(default = "default_connect_timeout")]
    pub connect_timeout_s: f64,
    /// Reconnections after a refused, broken or timed-out connection before the call fails.
    #[serde(default = "default_retries")]
    pub retries: u32,
    /// Seconds before the first retry, doubled before each next one.
    #[serde(default = "default_backoff")]
    pub backoff_s: f64,
    /// The largest frame or message accepted from the server (default 64 MiB):
    /// a frame header claiming more is an error, not an allocation.
    #[serde(default = "default_max_message_bytes")]
    pub max_message_bytes: usize,
    /// Rows of the returned actions that make the chunk (the first ones).
    pub chunk_len: u32,
    /// Floats per action for the world.
    pub action_dim: u32,
    /// Which returned action dimensions to keep, in order (default: the first `action_dim`).
    pub action_dims: Option<Vec<usize>>,
    /// How to map returned actions to the world's, if the server returns normalized ones.
    pub action_normalization: Option<Normalization>,
    /// The server samples (openpi's diffusion and flow policies do): the host
    /// then never caches its chunks.
    #[serde(default)]
    pub stochastic: bool,
    /// Also send the host's per-query seed under this key (an int), for servers that read one.
    pub seed_key: Option<String>,
    /// The request key of the instruction (openpi: `"prompt"`); `""` leaves it out.
    #[serde(default = "default_prompt")]
    pub prompt: String,
    /// Use the batch extension when the server advertises it.
    #[serde(default = "yes")]
    pub batch: bool,
    #[serde(default)]
    pub images: Vec<ImageInput>,
    #[serde(default)]
    pub state: Vec<StateInput>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum Urls {
    One(String),
    Replicas(Vec<String>),
}

fn default_url() -> Urls {
    Urls::One("ws://127.0.0.1:8000".into())
}
fn one() -> usize {
    1
}
fn yes() -> bool {
    true
}
fn default_timeout() -> f64 {
    60.0
}
fn default_connect_timeout() -> f64 {
    10.0
}
fn default_retries() -> u32 {
    3
}
fn default_backoff() -> f64 {
    0.5
}
fn default_max_message_bytes() -> usize {
    64 << 20
}
fn default_prompt() -> String {
    "prompt".into()
}

pub struct RemoteVla {
    config: Config,
    layout: Layout,
    dims: Vec<usize>,
    pool: Pool,
    /// Observations per request, from the server's `vlaps_batch`; `None`: one.
    batch_max: Option<usize>,
}

impl RemoteVla {
    /// Connects to the servers; `base_dir` is where `ca_file` is relative to.
    pub fn connect(config: Config, base_dir: &Path) -> Result<RemoteVla> {
        let urls = match &config.url {
            Urls::One(url) => vec![url.clone()],
            Urls::Replicas(urls) => urls.clone(),
        };
        ensure!(!urls.is_empty(), "url: give at least one server URL");
        ensure!(config.connections >= 1, "connections must be at least 1, found {}", config.connections);
        ensure!(config.chunk_len >= 1 && config.action_dim >= 1, "chunk_len and action_dim must be at least 1");
        let seconds = |name: &str, s: f64| {
            ensure!(s.is_finite() && s >= 0.0, "{name} must be a finite number of seconds >= 0, found {s}");
            Ok(Duration::from_secs_f64(s))
        };
        let tls = match urls.iter().any(|u| u.starts_with("wss://")) {
            true => Some(
                pool::tls_config(config.ca_file.as_ref().map(|f| base_dir.join(f)).as_deref())
                    .map_err(|e| anyhow!(e))?,
            ),
            false => None,
        };
        let settings = Settings {
            api_key: config.api_key.clone(),
            tls,
            timeout: seconds("timeout_s", config.timeout_s)?.max(Duration::from_millis(1)),
            connect_timeout: seconds("connect_timeout_s", config.connect_timeout_s)?.max(Duration::from_millis(1)),
            retries: config.retries,
            backoff: seconds("backoff_s", config.backoff_s)?,
            max_message_bytes: config.max_message_bytes,
        };
        ensure!(config.max_message_bytes >= 1 << 10, "max_message_bytes must be at least 1024");
        let dims = config.action_dims.clone().unwrap_or_else(|| (0..config.action_dim as usize).collect());
        ensure!(
            dims.len() == config.action_dim as usize,
            "action_dims lists {} dimensions, action_dim is {}",
            dims.len(),
            config.action_dim
        );
        if let Some(n) = &config.action_normalization {
            n.check(config.action_dim as usize).map_err(|e| anyhow!("action_normalization: {e}"))?;
        }
        let prompt = Some(config.prompt.clone()).filter(|p| !p.is_empty());
        let layout = Layout::new(config.images.clone(), config.state.clone(), prompt).map_err(|e| anyhow!(e))?;
        let pool = Pool::open(&urls, config.connections, settings).map_err(|e| anyhow!(e))?;
        let advertised =
            wire::entry(&pool.metadata, "vlaps_batch").and_then(|b| wire::entry(b, "max")).and_then(Value::as_u64);
        let batch_max = advertised.filter(|&m| config.batch && m > 1).map(|m| m as usize);
        Ok(RemoteVla { config, layout, dims, pool, batch_max })
    }

    fn requests(
        &self,
        observations: &[Observation],
        instruction: &str,
        seed: u64,
    ) -> Result<(Vec<Vec<u8>>, Vec<String>), String> {
        let groups: Vec<&[Observation]> = match self.batch_max {
            Some(max) => observations.chunks(max).collect(),
            None => observations.chunks(1).collect(),
        };
        let (mut requests, mut descriptions) = (Vec::new(), Vec::new());
        for group in groups {
            let members: Vec<&Observation> = group.iter().collect();
            let mut fields = self.layout.request(&members, instruction, self.batch_max.is_some())?;
            if self.batch_max.is_some() {
                fields.push(("vlaps_batch".into(), Field::Int(group.len() as i64)));
            }
            if let Some(key) = &self.config.seed_key {
                fields.push((key.clone(), Field::Int(seed as i64)));
            }
            descriptions.push(describe(&fields, group.len(), self.batch_max.is_some()));
            requests.push(wire::encode_request(&fields));
        }
        Ok((requests, descriptions))
    }

    /// The chunks in one response, in the world's action space.
    fn chunks(&self, response: &Value, observations: usize, batched: bool) -> Result<Vec<f32>, String> {
        let actions = wire::entry(response, "actions")
            .ok_or_else(|| format!("the response has no \"actions\" ({})", wire::summarize(response)))?;
        let actions = wire::decode_array(actions).map_err(|e| format!("\"actions\": {e}"))?;
        let wrong_shape = || {
            let max_dim = self.dims.iter().max().expect("action_dim >= 1");
            let wanted = match batched {
                true => format!("({observations}, T >= {}, A > {max_dim})", self.config.chunk_len),
                false => format!("(T >= {}, A > {max_dim})", self.config.chunk_len),
            };
            format!("\"actions\" has shape {:?}, expected {wanted}", actions.shape)
        };
        let (rows, width) = match (batched, actions.shape.as_slice()) {
            (true, &[b, t, a]) if b == observations => (t, a),
            (false, &[t, a]) => (t, a),
            _ => return Err(wrong_shape()),
        };
        if rows < self.config.chunk_len as usize || self.dims.iter().any(|&d| d >= width) {
            return Err(wrong_shape());
        }
        let mut chunk = Vec::with_capacity(observations * self.config.chunk_len as usize * self.dims.len());
        for b in 0..observations {
            for t in 0..self.config.chunk_len as usize {
                for &d in &self.dims {
                    let value = actions.values[(b * rows + t) * width + d];
                    if !value.is_finite() {
                        return Err(format!("\"actions\" holds a non-finite value ({value}) at observation {b}, step {t}, dimension {d}"));
                    }
                    chunk.push(value as f32);
                }
            }
        }
        Ok(match &self.config.action_normalization {
            Some(n) => n.denormalize(&chunk, self.dims.len()),
            None => chunk,
        })
    }
}

/// "1 observation: observation/image uint8 [224, 224, 3], ..., prompt \"...\"".
fn describe(fields: &[(String, Field)], observations: usize, batched: bool) -> String {
    let entries: Vec<String> = fields
        .iter()
        .map(|(key, field)| match field {
            Field::Array(a) => format!("{key} {}", a.describe()),
            Field::Text(t) => format!("{key} \"{t}\""),
            Field::Texts(ts) => format!("{key} [{} str]", ts.len()),
            Field::Int(i) => format!("{key} {i}"),
            Field::Bool(b) => format!("{key} {b}"),
            Field::Map(entries) => format!("{key} {{{} entries}}", entries.len()),
        })
        .collect();
    let what = match (batched, observations) {
        (false, _) => "a request of 1 observation".to_string(),
        (true, n) => format!("a batched request of {n} observation{}", if n == 1 { "" } else { "s" }),
    };
    format!("{what} ({})", entries.join(", "))
}

impl Vla for RemoteVla {
    fn spec(&self) -> Result<VlaSpec> {
        Ok(VlaSpec {
            chunk_len: self.config.chunk_len,
            action_dim: self.config.action_dim,
            images: self.layout.cameras(),
            deterministic: !self.config.stochastic,
            // The served weights are not visible through the protocol.
            digest: String::new(),
            value: false,
        })
    }

    fn counters(&self) -> Result<Vec<Counter>> {
        let counter = |name: &str, value: u64| Counter { name: name.into(), value };
        Ok(vec![
            counter("requests", self.pool.requests.load(Ordering::Relaxed)),
            counter("reconnections", self.pool.reconnections.load(Ordering::Relaxed)),
        ])
    }

    fn predict(&mut self, observations: &[Observation], instruction: &str, seed: u64) -> Result<Vec<f32>> {
        let (requests, descriptions) = self.requests(observations, instruction, seed).map_err(|e| anyhow!(e))?;
        let responses = self.pool.call(&requests, &|i| descriptions[i].clone()).map_err(|e| anyhow!(e))?;
        let per_request = self.batch_max.unwrap_or(1);
        let mut out = Vec::new();
        for (i, (url, response)) in responses.iter().enumerate() {
            let members = per_request.min(observations.len() - i * per_request);
            match self.chunks(response, members, self.batch_max.is_some()) {
                Ok(chunk) => out.extend(chunk),
                Err(e) => bail!("{url}: {e}; sent {}", descriptions[i]),
            }
        }
        Ok(out)
    }
}

fn create(context: &PluginContext) -> Result<RemoteVla> {
    RemoteVla::connect(parse_plugin_config(&context.config_toml)?, &context.base_dir)
}

export_plugin!(Vla, create);
