//! Per-dimension action normalization: the chunk library's space and a
//! policy's output space both map to the world's actions through one.

use serde::{Deserialize, Serialize};

/// Per-dimension normalization of actions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "scheme", rename_all = "snake_case", deny_unknown_fields)]
pub enum Normalization {
    /// Chunks are already in the action space.
    Identity,
    /// `[low, high]` maps to `[-1, 1]` (the paper uses the 1st and 99th percentiles).
    Bounds {
        /// Per action dimension.
        low: Vec<f64>,
        /// Per action dimension.
        high: Vec<f64>,
    },
    /// `(x - mean) / std`.
    ZScore {
        /// Per action dimension.
        mean: Vec<f64>,
        /// Per action dimension.
        std: Vec<f64>,
    },
}

impl Normalization {
    /// Checks that the stats have one finite value per action dimension each,
    /// so that `normalize` and `denormalize` never index past them.
    pub fn check(&self, action_dim: usize) -> Result<(), String> {
        let (names, columns) = match self {
            Normalization::Identity => return Ok(()),
            Normalization::Bounds { low, high } => (["low", "high"], [low, high]),
            Normalization::ZScore { mean, std } => (["mean", "std"], [mean, std]),
        };
        for (name, values) in names.iter().zip(columns) {
            if values.len() != action_dim {
                return Err(format!(
                    "normalization `{name}` has {} values but actions have {action_dim} dimensions",
                    values.len()
                ));
            }
            if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
                return Err(format!("normalization `{name}` holds a non-finite value ({bad})"));
            }
        }
        Ok(())
    }

    /// Offset and scale per dimension such that `normalized = (x - offset) / scale`.
    fn affine(&self, dim: usize) -> (f64, f64) {
        match self {
            Normalization::Identity => (0.0, 1.0),
            Normalization::Bounds { low, high } => {
                let half_width = ((high[dim] - low[dim]) / 2.0).max(1e-12);
                ((high[dim] + low[dim]) / 2.0, half_width)
            }
            Normalization::ZScore { mean, std } => (mean[dim], std[dim].max(1e-12)),
        }
    }

    /// From the action space into the normalized one; `chunk` is row-major with `action_dim` columns.
    pub fn normalize(&self, chunk: &[f32], action_dim: usize) -> Vec<f32> {
        chunk
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let (offset, scale) = self.affine(i % action_dim);
                ((x as f64 - offset) / scale) as f32
            })
            .collect()
    }

    /// From the normalized space back into the action space.
    pub fn denormalize(&self, chunk: &[f32], action_dim: usize) -> Vec<f32> {
        chunk
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let (offset, scale) = self.affine(i % action_dim);
                (x as f64 * scale + offset) as f32
            })
            .collect()
    }
}
