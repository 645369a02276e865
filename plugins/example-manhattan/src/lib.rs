//! An example third-party plugin: the L1 distance between flattened chunks,
//! with an optional weight per action dimension.
//!
//! Build it with `cargo build --release -p vlaps-plugin-example-manhattan` and
//! use it with `[distance] plugin = "example-manhattan"` (or the path to the `.so`).

use serde::Deserialize;
use vlaps_plugin_api::{ensure, export_plugin, parse_plugin_config, ChunkDistance, ChunkShape, PluginContext, Result};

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

impl ChunkDistance for Manhattan {
    fn distances(&self, query: &[f32], chunks: &[f32], shape: ChunkShape) -> Result<Vec<f64>> {
        let a = shape.action_dim as usize;
        if let Some(w) = &self.weights {
            ensure!(w.len() == a, "weights has {} values but actions have {a}", w.len());
        }
        let weight = |i: usize| self.weights.as_ref().map_or(1.0, |w| w[i % a]);
        let l1 = |chunk: &[f32]| {
            query.iter().zip(chunk).enumerate().map(|(i, (x, y))| weight(i) * (x - y).abs() as f64).sum()
        };
        Ok(chunks.chunks_exact(shape.len()).map(l1).collect())
    }
}

/// Called by the host once per worker; errors are shown to the user with the section name.
fn create(context: &PluginContext) -> Result<Manhattan> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    if let Some(w) = &config.weights {
        ensure!(w.iter().all(|x| x.is_finite() && *x >= 0.0), "weights must be finite and >= 0, found {w:?}");
    }
    Ok(Manhattan { weights: config.weights })
}

export_plugin!(ChunkDistance, create);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighted_l1() {
        let m = Manhattan { weights: Some(vec![1.0, 10.0]) };
        let shape = ChunkShape { chunk_len: 1, action_dim: 2 };
        assert_eq!(m.distances(&[0.0, 0.0], &[1.0, -1.0, 0.5, 0.0], shape).unwrap(), vec![11.0, 0.5]);
        assert!(m.distances(&[0.0], &[1.0], ChunkShape { chunk_len: 1, action_dim: 1 }).is_err());
    }
}
