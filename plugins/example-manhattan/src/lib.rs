//! An example third-party plugin: the L1 distance between flattened chunks,
//! with an optional weight per action dimension.
//!
//! Build it with `cargo build --release -p vlaps-plugin-example-manhattan` and
//! use it with `[distance] plugin = "example-manhattan"` (or the path to the `.so`).

use abi_stable::sabi_trait::TD_Opaque;
use abi_stable::std_types::{RSlice, RVec};
use serde::Deserialize;
use vlaps_plugin_api::{
    export_plugin, parse_plugin_config, ChunkDistance, ChunkDistance_TO, ChunkShape, PluginContext,
    PluginInstance, PluginKind,
};

/// The plugin's own table, `[distance.config]`. Unknown keys are refused.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// One weight per action dimension; all ones when absent.
    weights: Option<Vec<f64>>,
}

pub struct Manhattan {
    weights: Option<Vec<f64>>,
}

impl Manhattan {
    fn distance(&self, a: &[f32], b: &[f32], action_dim: usize) -> f64 {
        a.iter()
            .zip(b)
            .enumerate()
            .map(|(i, (x, y))| {
                let w = self.weights.as_ref().map_or(1.0, |w| w[i % action_dim]);
                w * (*x as f64 - *y as f64).abs()
            })
            .sum()
    }
}

impl ChunkDistance for Manhattan {
    fn distances(&self, query: RSlice<'_, f32>, chunks: RSlice<'_, f32>, shape: ChunkShape) -> RVec<f64> {
        let action_dim = shape.action_dim as usize;
        chunks.chunks_exact(shape.len()).map(|chunk| self.distance(&query, chunk, action_dim)).collect()
    }
}

/// Called by the host once per worker; errors are shown to the user with the section name.
fn create(context: &PluginContext) -> Result<PluginInstance, String> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    if let Some(w) = &config.weights {
        if w.iter().any(|x| !x.is_finite() || *x < 0.0) {
            return Err(format!("weights must be finite and >= 0, found {w:?}"));
        }
    }
    let plugin = Manhattan { weights: config.weights };
    Ok(PluginInstance::Distance(ChunkDistance_TO::from_value(plugin, TD_Opaque)))
}

export_plugin!(PluginKind::Distance, create);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighted_l1() {
        let m = Manhattan { weights: Some(vec![1.0, 10.0]) };
        let shape = ChunkShape { steps: 1, action_dim: 2 };
        let d = m.distances(RSlice::from_slice(&[0.0, 0.0]), RSlice::from_slice(&[1.0, -1.0, 0.5, 0.0]), shape);
        assert_eq!(d.as_slice(), &[11.0, 0.5]);
    }
}
