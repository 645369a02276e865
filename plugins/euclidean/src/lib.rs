//! `euclidean`: `rho(u, v) = ||u_flat - v_flat||_2`, the paper's distance.

use abi_stable::std_types::{RSlice, RVec};
use abi_stable::sabi_trait::TD_Opaque;
use serde::Deserialize;
use vlaps_distances::euclidean;
use vlaps_plugin_api::{
    export_plugin, parse_plugin_config, ChunkDistance, ChunkDistance_TO, ChunkShape, PluginContext,
    PluginInstance, PluginKind,
};

pub struct Euclidean;

impl ChunkDistance for Euclidean {
    fn distances(&self, query: RSlice<'_, f32>, chunks: RSlice<'_, f32>, shape: ChunkShape) -> RVec<f64> {
        chunks.chunks_exact(shape.len()).map(|chunk| euclidean(&query, chunk)).collect()
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {}

fn create(context: &PluginContext) -> Result<PluginInstance, String> {
    let _: Config = parse_plugin_config(&context.config_toml)?;
    Ok(PluginInstance::Distance(ChunkDistance_TO::from_value(Euclidean, TD_Opaque)))
}

export_plugin!(PluginKind::Distance, create);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_to_many_chunks() {
        let shape = ChunkShape { steps: 2, action_dim: 2 };
        let query = [0.0f32, 0.0, 0.0, 0.0];
        let chunks = [3.0f32, 4.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0];
        let d = Euclidean.distances(RSlice::from_slice(&query), RSlice::from_slice(&chunks), shape);
        assert_eq!(d.as_slice(), &[5.0, 2.0]);
    }

    #[test]
    fn refuses_unknown_keys() {
        let context = PluginContext { config_toml: "band = 2\n".into(), base_dir: ".".into() };
        let err = create(&context).err().unwrap();
        assert!(err.contains("band"), "{err}");
    }
}
