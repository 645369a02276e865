//! `dtw`: dynamic time warping between chunks along their time axis, with the
//! Euclidean distance between actions as the step cost. A Sakoe-Chiba band
//! (`band = w`) allows only alignments with `|i - j| <= w`.

use serde::Deserialize;
use vlaps_distances::dtw;
use vlaps_plugin_api::{export_plugin, parse_plugin_config, ChunkDistance, ChunkShape, PluginContext, Result};

pub struct Dtw {
    band: Option<usize>,
}

impl ChunkDistance for Dtw {
    fn distances(&self, query: &[f32], chunks: &[f32], shape: ChunkShape) -> Result<Vec<f64>> {
        let a = shape.action_dim as usize;
        Ok(chunks.chunks_exact(shape.len()).map(|chunk| dtw(query, chunk, a, self.band)).collect())
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// Sakoe-Chiba band half-width in steps; none means unconstrained.
    band: Option<usize>,
}

fn create(context: &PluginContext) -> Result<Dtw> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    Ok(Dtw { band: config.band })
}

export_plugin!(ChunkDistance, create);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn band_from_config_reaches_the_distance() {
        let context = PluginContext { config_toml: "band = 0\n".into(), ..Default::default() };
        let d = create(&context).unwrap();
        let shape = ChunkShape { chunk_len: 4, action_dim: 1 };
        let query = [0.0f32, 0.0, 5.0, 5.0];
        let chunks = [0.0f32, 5.0, 5.0, 5.0];
        // Band 0 is the diagonal only; unconstrained the distance would be 0.
        assert_eq!(d.distances(&query, &chunks, shape).unwrap(), vec![5.0]);
        let context = PluginContext { config_toml: "window = 2\n".into(), ..Default::default() };
        assert!(create(&context).err().unwrap().to_string().contains("window"));
    }
}
