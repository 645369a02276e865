//! `euclidean`: `rho(u, v) = ||u_flat - v_flat||_2`, the paper's distance.

use serde::Deserialize;
use vlaps_distances::euclidean;
use vlaps_plugin_api::{export_plugin, parse_plugin_config, ChunkDistance, ChunkShape, PluginContext, Result};

pub struct Euclidean;

impl ChunkDistance for Euclidean {
    fn distances(&self, query: &[f32], chunks: &[f32], shape: ChunkShape) -> Result<Vec<f64>> {
        Ok(chunks.chunks_exact(shape.len()).map(|chunk| euclidean(query, chunk)).collect())
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {}

fn create(context: &PluginContext) -> Result<Euclidean> {
    let _: Config = parse_plugin_config(&context.config_toml)?;
    Ok(Euclidean)
}

export_plugin!(ChunkDistance, create);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_to_many_chunks() {
        let shape = ChunkShape { chunk_len: 2, action_dim: 2 };
        let query = [0.0f32, 0.0, 0.0, 0.0];
        let chunks = [3.0f32, 4.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0];
        assert_eq!(Euclidean.distances(&query, &chunks, shape).unwrap(), vec![5.0, 2.0]);
    }

    #[test]
    fn refuses_unknown_keys() {
        let context = PluginContext { config_toml: "band = 2\n".into(), ..Default::default() };
        let err = create(&context).err().unwrap().to_string();
        assert!(err.contains("band"), "{err}");
    }
}
