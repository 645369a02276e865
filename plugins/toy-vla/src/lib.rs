//! `toy-vla` — a TEST FIXTURE standing in for a learned policy in tests and the
//! toy experiment. It reads `agent_pos` and `goal_pos`, heads straight for the
//! goal and adds Gaussian noise to every action, so near hazards it often fails
//! alone: the kind of slip VLAPS is meant to catch.

use abi_stable::sabi_trait::TD_Opaque;
use abi_stable::std_types::{RResult, RSlice, RStr, RString, RVec};
use serde::Deserialize;
use vlaps_plugin_api::{
    export_plugin, parse_plugin_config, Observation, PluginContext, PluginInstance, PluginKind, Vla, VlaSpec,
    Vla_TO,
};
use vlaps_search::rng::Rng;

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
}

fn default_chunk_len() -> u32 {
    4
}
fn default_noise() -> f64 {
    0.6
}

pub struct ToyVla {
    config: Config,
}

impl ToyVla {
    fn chunk(&self, observation: &Observation, rng: &mut Rng, out: &mut Vec<f32>) -> Result<(), String> {
        let vector = |name: &str| {
            observation.vector(name).filter(|v| v.len() == 2).ok_or_else(|| {
                format!("toy-vla needs the 2-D observation vector '{name}', which the world did not provide")
            })
        };
        let (position, goal) = (vector("agent_pos")?, vector("goal_pos")?);
        let to_goal = [goal[0] - position[0], goal[1] - position[1]];
        let norm = (to_goal[0].powi(2) + to_goal[1].powi(2)).sqrt().max(1e-6);
        for _ in 0..self.config.chunk_len {
            for axis in 0..2 {
                let noise = gaussian(rng) * self.config.noise;
                let action = (to_goal[axis] / norm) as f64 + noise;
                out.push(if self.config.emit_nan { f32::NAN } else { action.clamp(-1.0, 1.0) as f32 });
            }
        }
        Ok(())
    }
}

/// A standard normal sample (Box-Muller).
fn gaussian(rng: &mut Rng) -> f64 {
    (-2.0 * rng.next_f64().ln()).sqrt() * (std::f64::consts::TAU * rng.next_f64()).cos()
}

impl Vla for ToyVla {
    fn spec(&self) -> VlaSpec {
        VlaSpec {
            chunk_len: self.config.chunk_len,
            action_dim: 2,
            images: self.config.images.iter().map(|s| RString::from(s.as_str())).collect(),
        }
    }

    fn predict(
        &mut self,
        observations: RSlice<'_, Observation>,
        _instruction: RStr<'_>,
        seed: u64,
    ) -> RResult<RVec<f32>, RString> {
        let mut rng = Rng::new(seed);
        let mut out = Vec::with_capacity(observations.len() * self.config.chunk_len as usize * 2);
        for observation in observations.iter() {
            if let Err(e) = self.chunk(observation, &mut rng, &mut out) {
                return RResult::RErr(e.into());
            }
        }
        RResult::ROk(out.into())
    }
}

fn create(context: &PluginContext) -> Result<PluginInstance, String> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    if config.chunk_len == 0 {
        return Err("chunk_len must be at least 1".into());
    }
    Ok(PluginInstance::Vla(Vla_TO::from_value(ToyVla { config }, TD_Opaque)))
}

export_plugin!(PluginKind::Vla, create);

#[cfg(test)]
mod tests {
    use super::*;
    use vlaps_plugin_api::NamedVector;

    fn observation(position: [f32; 2], goal: [f32; 2]) -> Observation {
        Observation {
            images: RVec::new(),
            vectors: vec![
                NamedVector { name: "agent_pos".into(), values: position.to_vec().into() },
                NamedVector { name: "goal_pos".into(), values: goal.to_vec().into() },
            ]
            .into(),
        }
    }

    #[test]
    fn heads_for_the_goal_and_is_reproducible() {
        let mut vla = ToyVla { config: parse_plugin_config("noise = 0.0").unwrap() };
        let batch = [observation([0.0, 0.0], [1.0, 0.0]), observation([0.0, 0.0], [0.0, -1.0])];
        let out = vla.predict(RSlice::from_slice(&batch), RStr::from_str(""), 1).unwrap();
        assert_eq!(out.len(), 2 * 4 * 2);
        assert_eq!(&out[..2], &[1.0, 0.0]);
        assert_eq!(&out[8..10], &[0.0, -1.0]);

        let mut noisy = ToyVla { config: parse_plugin_config("").unwrap() };
        let a = noisy.predict(RSlice::from_slice(&batch), RStr::from_str(""), 5).unwrap();
        let b = noisy.predict(RSlice::from_slice(&batch), RStr::from_str(""), 5).unwrap();
        let c = noisy.predict(RSlice::from_slice(&batch), RStr::from_str(""), 6).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn missing_vectors_are_an_error() {
        let mut vla = ToyVla { config: parse_plugin_config("").unwrap() };
        let err = vla.predict(RSlice::from_slice(&[Observation::default()]), RStr::from_str(""), 1).unwrap_err();
        assert!(err.contains("agent_pos"), "{err}");
    }
}
