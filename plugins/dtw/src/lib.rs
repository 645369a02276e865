//! `dtw`: dynamic time warping between chunks along their time axis, with the
//! Euclidean distance between actions as the step cost. A Sakoe-Chiba band
//! (`band = w`) allows only alignments with `|i - j| <= w`.

use abi_stable::sabi_trait::TD_Opaque;
use abi_stable::std_types::{RSlice, RVec};
use serde::Deserialize;
use vlaps_plugin_api::{
    export_plugin, parse_plugin_config, ChunkDistance, ChunkDistance_TO, ChunkShape, PluginContext,
    PluginInstance, PluginKind,
};

/// DTW cost between two chunks of `steps x action_dim` (row-major).
pub fn dtw(a: &[f32], b: &[f32], action_dim: usize, band: Option<usize>) -> f64 {
    let n = a.len() / action_dim;
    let m = b.len() / action_dim;
    let step_cost = |i: usize, j: usize| {
        let (x, y) = (&a[i * action_dim..(i + 1) * action_dim], &b[j * action_dim..(j + 1) * action_dim]);
        x.iter().zip(y).map(|(p, q)| (*p as f64 - *q as f64).powi(2)).sum::<f64>().sqrt()
    };
    // cost[i][j] = best alignment of a[..=i] with b[..=j]; one rolling row.
    let mut previous = vec![f64::INFINITY; m];
    let mut current = vec![f64::INFINITY; m];
    for i in 0..n {
        current.fill(f64::INFINITY);
        for j in 0..m {
            if band.is_some_and(|w| i.abs_diff(j) > w) {
                continue;
            }
            let best_before = match (i, j) {
                (0, 0) => 0.0,
                (0, _) => current[j - 1],
                (_, 0) => previous[j],
                _ => previous[j].min(current[j - 1]).min(previous[j - 1]),
            };
            current[j] = step_cost(i, j) + best_before;
        }
        std::mem::swap(&mut previous, &mut current);
    }
    previous[m - 1]
}

pub struct Dtw {
    band: Option<usize>,
}

impl ChunkDistance for Dtw {
    fn distances(&self, query: RSlice<'_, f32>, chunks: RSlice<'_, f32>, shape: ChunkShape) -> RVec<f64> {
        let a = shape.action_dim as usize;
        chunks.chunks_exact(shape.len()).map(|chunk| dtw(&query, chunk, a, self.band)).collect()
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// Sakoe-Chiba band half-width in steps; none means unconstrained.
    band: Option<usize>,
}

fn create(context: &PluginContext) -> Result<PluginInstance, String> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    Ok(PluginInstance::Distance(ChunkDistance_TO::from_value(Dtw { band: config.band }, TD_Opaque)))
}

export_plugin!(PluginKind::Distance, create);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_and_time_shifted_chunks() {
        let a = [0.0f32, 1.0, 2.0, 3.0];
        assert_eq!(dtw(&a, &a, 1, None), 0.0);
        // b is a shifted by one step: DTW aligns 0-0,0-1(cost 1)? Hand computation:
        // b = [0, 0, 1, 2]; best path (0,0)(0,1)(1,2)(2,3)(3,3) costs 0+0+0+0+1 = 1.
        let b = [0.0f32, 0.0, 1.0, 2.0];
        assert_eq!(dtw(&a, &b, 1, None), 1.0);
        // Flattened Euclidean would give sqrt(0+1+1+1) = 1.73: DTW forgives the shift.
    }

    #[test]
    fn band_forbids_far_alignments() {
        let a = [0.0f32, 0.0, 5.0, 5.0];
        let b = [0.0f32, 5.0, 5.0, 5.0];
        // Unconstrained, a's second 0 waits on b's first: (0,0)(1,0)(2,1)(3,2)(3,3) costs 0.
        assert_eq!(dtw(&a, &b, 1, None), 0.0);
        // Band 0 is the diagonal only: the per-step sum 0 + 5 + 0 + 0.
        assert_eq!(dtw(&a, &b, 1, Some(0)), 5.0);
        assert_eq!(dtw(&a, &b, 1, Some(1)), 0.0);
    }

    #[test]
    fn multi_dimensional_step_cost() {
        let a = [0.0f32, 0.0];
        let b = [3.0f32, 4.0];
        assert_eq!(dtw(&a, &b, 2, None), 5.0);
    }
}
