//! `toy-vla` — a TEST FIXTURE standing in for a learned policy in tests and the
//! toy experiment. It reads `agent_pos` and `goal_pos`, heads straight for the
//! goal and adds Gaussian noise to every action, so near hazards it often fails
//! alone: the kind of slip VLAPS is meant to catch.

use serde::Deserialize;
use vlaps_plugin_api::rng::Rng;
use vlaps_plugin_api::{
    ensure, export_plugin, parse_plugin_config, Context, Observation, PluginContext, Result, Vla, VlaSpec,
};
use vlaps_plugin_test_support::Fault;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default = "default_chunk_len")]
    pub chunk_len: u32,
    /// Standard deviation of the noise added to each action dimension.
    #[serde(default = "default_noise")]
    pub noise: f64,
    /// Cameras to request (their pixels are not used); exercises the image path.
    #[serde(default)]
    pub images: Vec<String>,
    /// Fault injection for tests: emit NaN actions.
    #[serde(default)]
    pub emit_nan: bool,
    /// Fault injection for tests: `predict` panics, or never returns, on call
    /// `at` (from 0) of one episode, which toy-world names in its observations.
    pub panic_at_call: Option<Fault>,
    pub hang_at_call: Option<Fault>,
    /// Models a VLA served on a GPU: every `predict` sleeps `per_call_ms` plus
    /// `per_item_ms` per observation of the batch (e.g. 30 ms + 1 ms per item).
    pub latency: Option<Latency>,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Latency {
    pub per_call_ms: f64,
    #[serde(default)]
    pub per_item_ms: f64,
}

/// What toy-world calls the vector that names its episode.
const EPISODE_VECTOR_PREFIX: &str = "episode:";

fn default_chunk_len() -> u32 {
    4
}
fn default_noise() -> f64 {
    0.6
}

pub struct ToyVla {
    config: Config,
    /// The episode of the last call (task, initial state) and the calls made in it.
    episode: Option<(String, u32)>,
    calls_in_episode: u32,
}

impl ToyVla {
    pub fn new(config: Config) -> Result<Self> {
        ensure!(config.chunk_len > 0, "chunk_len must be at least 1");
        if let Some(l) = config.latency {
            let valid = |ms: f64| ms.is_finite() && ms >= 0.0;
            ensure!(
                valid(l.per_call_ms) && valid(l.per_item_ms),
                "latency: milliseconds must be finite and >= 0, found {l:?}"
            );
        }
        Ok(ToyVla { config, episode: None, calls_in_episode: 0 })
    }

    fn chunk(&self, observation: &Observation, rng: &mut Rng, out: &mut Vec<f32>) -> Result<()> {
        let vector = |name: &str| {
            observation.vector(name).filter(|v| v.len() == 2).with_context(|| {
                format!("toy-vla needs the 2-D observation vector '{name}', which the world did not provide")
            })
        };
        let (position, goal) = (vector("agent_pos")?, vector("goal_pos")?);
        let to_goal = [goal[0] - position[0], goal[1] - position[1]];
        let norm = (to_goal[0].powi(2) + to_goal[1].powi(2)).sqrt().max(1e-6);
        for _ in 0..self.config.chunk_len {
            for component in to_goal {
                let noise = rng.normal() * self.config.noise;
                let action = (component / norm) as f64 + noise;
                out.push(if self.config.emit_nan { f32::NAN } else { action.clamp(-1.0, 1.0) as f32 });
            }
        }
        Ok(())
    }

    /// Counts calls per episode and fires the injected faults.
    fn inject_faults(&mut self, observations: &[Observation]) {
        let episode = observations.first().and_then(|o| {
            let v = o.vectors.iter().find(|v| v.name.starts_with(EPISODE_VECTOR_PREFIX))?;
            Some((v.name[EPISODE_VECTOR_PREFIX.len()..].to_string(), *v.values.first()? as u32))
        });
        if episode != self.episode {
            self.episode = episode;
            self.calls_in_episode = 0;
        }
        let call = self.calls_in_episode;
        self.calls_in_episode += 1;
        let strikes = |fault: &Option<Fault>| {
            self.episode.as_ref().is_some_and(|(task, init_state)| Fault::strikes(fault, task, *init_state, call))
        };
        if strikes(&self.config.panic_at_call) {
            panic!("injected panic at call {call} of {:?}", self.episode);
        }
        if strikes(&self.config.hang_at_call) {
            loop {
                std::thread::sleep(std::time::Duration::from_secs(3600));
            }
        }
    }
}

impl Vla for ToyVla {
    fn spec(&self) -> Result<VlaSpec> {
        Ok(VlaSpec {
            chunk_len: self.config.chunk_len,
            action_dim: 2,
            images: self.config.images.clone(),
            // Injected faults count calls, which a cache would change.
            deterministic: self.config.noise == 0.0
                && self.config.panic_at_call.is_none()
                && self.config.hang_at_call.is_none(),
            digest: String::new(),
            value: false,
        })
    }

    fn predict(&mut self, observations: &[Observation], _instruction: &str, seed: u64) -> Result<Vec<f32>> {
        self.inject_faults(observations);
        if let Some(l) = self.config.latency {
            let ms = l.per_call_ms + l.per_item_ms * observations.len() as f64;
            std::thread::sleep(std::time::Duration::from_secs_f64(ms / 1e3));
        }
        let mut rng = Rng::new(seed);
        let mut out = Vec::with_capacity(observations.len() * self.config.chunk_len as usize * 2);
        for observation in observations {
            self.chunk(observation, &mut rng, &mut out)?;
        }
        Ok(out)
    }
}

fn create(context: &PluginContext) -> Result<ToyVla> {
    ToyVla::new(parse_plugin_config(&context.config_toml)?)
}

export_plugin!(Vla, create);

#[cfg(test)]
mod tests {
    use super::*;
    use vlaps_plugin_api::NamedVector;

    fn observation(position: [f32; 2], goal: [f32; 2]) -> Observation {
        Observation {
            images: Vec::new(),
            vectors: vec![
                NamedVector { name: "agent_pos".into(), values: position.to_vec() },
                NamedVector { name: "goal_pos".into(), values: goal.to_vec() },
            ],
        }
    }

    fn vla(config: &str) -> ToyVla {
        ToyVla::new(parse_plugin_config(config).unwrap()).unwrap()
    }

    #[test]
    fn heads_for_the_goal_and_is_reproducible() {
        let mut exact = vla("noise = 0.0");
        let batch = [observation([0.0, 0.0], [1.0, 0.0]), observation([0.0, 0.0], [0.0, -1.0])];
        let out = exact.predict(&batch, "", 1).unwrap();
        assert_eq!(out.len(), 2 * 4 * 2);
        assert_eq!(&out[..2], &[1.0, 0.0]);
        assert_eq!(&out[8..10], &[0.0, -1.0]);

        let mut noisy = vla("");
        let a = noisy.predict(&batch, "", 5).unwrap();
        let b = noisy.predict(&batch, "", 5).unwrap();
        let c = noisy.predict(&batch, "", 6).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn latency_leaves_the_chunks_alone_and_is_checked() {
        let batch = vec![observation([0.0, 0.0], [1.0, 0.0]); 4];
        let served = vla("latency = { per_call_ms = 1, per_item_ms = 0.5 }").predict(&batch, "", 3).unwrap();
        assert_eq!(served, vla("").predict(&batch, "", 3).unwrap());
        let err =
            ToyVla::new(parse_plugin_config("latency = { per_call_ms = -1 }").unwrap()).err().unwrap().to_string();
        assert!(err.contains("latency"), "{err}");
    }

    #[test]
    fn missing_vectors_are_an_error() {
        let err = vla("").predict(&[Observation::default()], "", 1).unwrap_err().to_string();
        assert!(err.contains("agent_pos"), "{err}");
    }

    #[test]
    fn an_injected_panic_strikes_on_its_call_of_its_episode() {
        let mut v = vla("panic_at_call = { task = \"pit\", init_state = 1, at = 2 }");
        let in_episode = |task: &str, init: f32| {
            let mut o = observation([0.0, 0.0], [1.0, 0.0]);
            o.vectors.push(NamedVector { name: format!("episode:{task}"), values: vec![init] });
            o
        };
        let (other, target) = (in_episode("pit", 0.0), in_episode("pit", 1.0));
        for _ in 0..5 {
            v.predict(std::slice::from_ref(&other), "", 0).unwrap();
        }
        v.predict(std::slice::from_ref(&target), "", 0).unwrap();
        v.predict(std::slice::from_ref(&target), "", 0).unwrap();
        let panic =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| v.predict(std::slice::from_ref(&target), "", 0)));
        assert!(panic.is_err(), "call 2 of pit#1 panics");
    }
}
