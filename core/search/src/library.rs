//! The finite library Phi of action-chunk prototypes.
//!
//! Files hold chunks in the *normalized* space (`N x H x A` `.npy`); the
//! optional stats file beside it (`<name>.norm.json`) maps them back to the
//! world's action space. The search compares chunks in the normalized space and
//! executes them in the action space.

use std::path::{Path, PathBuf};

use vlaps_plugin_api::{ChunkShape, Normalization};

#[derive(Debug, Clone)]
pub struct ChunkLibrary {
    pub shape: ChunkShape,
    pub normalization: Normalization,
    /// Where it was read from, for messages and records.
    pub source: PathBuf,
    normalized: Vec<f32>,
    actions: Vec<f32>,
}

impl ChunkLibrary {
    pub fn new(
        shape: ChunkShape,
        normalized: Vec<f32>,
        normalization: Normalization,
        source: PathBuf,
    ) -> Result<Self, String> {
        let len = shape.len();
        if len == 0 || normalized.is_empty() || !normalized.len().is_multiple_of(len) {
            return Err(format!(
                "{}: a library needs at least one chunk of {} x {} values, found {} values",
                source.display(),
                shape.chunk_len,
                shape.action_dim,
                normalized.len()
            ));
        }
        normalization.check(shape.action_dim as usize).map_err(|e| format!("{}: {e}", source.display()))?;
        if let Some(i) = normalized.iter().position(|x| !x.is_finite()) {
            return Err(format!("{}: value {i} is not finite ({})", source.display(), normalized[i]));
        }
        let actions = normalization.denormalize(&normalized, shape.action_dim as usize);
        Ok(ChunkLibrary { shape, normalization, source, normalized, actions })
    }

    /// Reads `N x H x A` chunks from `.npy`, with the stats file `stats`, or the
    /// `<name>.norm.json` beside it if there is one.
    pub fn load(path: &Path, stats: Option<&Path>) -> Result<Self, String> {
        let array = vlaps_npy::read(path).map_err(|e| e.to_string())?;
        let [n, steps, action_dim] = array.shape[..] else {
            return Err(format!(
                "{}: a chunk library must have shape (N, H, A), found {:?}",
                path.display(),
                array.shape
            ));
        };
        let stats_path = stats.map(Path::to_path_buf).or_else(|| {
            let beside = path.with_extension("norm.json");
            beside.exists().then_some(beside)
        });
        let normalization = match &stats_path {
            None => Normalization::Identity,
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
                serde_json::from_str(&text).map_err(|e| {
                    format!(
                        "{}: {e} (expected {{\"scheme\": \"bounds\", \"low\": [..], \"high\": [..]}} \
                         or {{\"scheme\": \"z_score\", \"mean\": [..], \"std\": [..]}})",
                        p.display()
                    )
                })?
            }
        };
        let shape = ChunkShape { chunk_len: steps as u32, action_dim: action_dim as u32 };
        let data: Vec<f32> = array.data.iter().map(|&x| x as f32).collect();
        debug_assert_eq!(data.len(), n * shape.len());
        Self::new(shape, data, normalization, path.to_path_buf())
    }

    pub fn len(&self) -> usize {
        self.normalized.len() / self.shape.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// All chunks in the normalized space, row-major.
    pub fn normalized(&self) -> &[f32] {
        &self.normalized
    }

    /// Chunk `i` in the world's action space.
    pub fn actions(&self, i: usize) -> &[f32] {
        let len = self.shape.len();
        &self.actions[i * len..(i + 1) * len]
    }

    pub fn normalized_chunk(&self, i: usize) -> &[f32] {
        let len = self.shape.len();
        &self.normalized[i * len..(i + 1) * len]
    }

    /// A library must hold chunks of the VLA's shape.
    pub fn check_matches(&self, vla_shape: ChunkShape) -> Result<(), String> {
        if self.shape != vla_shape {
            return Err(format!(
                "{}: library chunks are {} steps x {} action dims, but the VLA produces {} x {}",
                self.source.display(),
                self.shape.chunk_len,
                self.shape.action_dim,
                vla_shape.chunk_len,
                vla_shape.action_dim
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_round_trip_and_map_to_unit_interval() {
        let n = Normalization::Bounds { low: vec![0.0, -2.0], high: vec![1.0, 2.0] };
        let chunk = [0.0f32, -2.0, 1.0, 2.0, 0.5, 0.0];
        let normalized = n.normalize(&chunk, 2);
        assert_eq!(normalized, vec![-1.0, -1.0, 1.0, 1.0, 0.0, 0.0]);
        assert_eq!(n.denormalize(&normalized, 2), chunk.to_vec());
    }

    #[test]
    fn stats_of_the_wrong_length_are_refused_before_use() {
        let short = Normalization::Bounds { low: vec![0.0, 0.0], high: vec![1.0] };
        assert_eq!(short.check(2).unwrap_err(), "normalization `high` has 1 values but actions have 2 dimensions");
        let wrong_dim = Normalization::ZScore { mean: vec![0.0; 3], std: vec![1.0; 3] };
        assert!(wrong_dim.check(7).unwrap_err().contains("`mean` has 3 values but actions have 7"));
        let nan = Normalization::ZScore { mean: vec![0.0], std: vec![f64::NAN] };
        assert!(nan.check(1).unwrap_err().contains("non-finite"));
        assert!(Normalization::Identity.check(7).is_ok());
        let chunks = vec![0.0f32; 4];
        let shape = ChunkShape { chunk_len: 2, action_dim: 2 };
        let err = ChunkLibrary::new(shape, chunks, short, "lib.npy".into()).unwrap_err();
        assert!(err.starts_with("lib.npy: normalization `high`"), "{err}");
    }

    #[test]
    fn loads_npy_with_stats_beside_it() {
        let dir = std::env::temp_dir().join(format!("vlaps-lib-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("phi.npy");
        vlaps_npy::write(&path, &[2, 1, 2], &[0.0, 1.0, -1.0, 0.5], vlaps_npy::Dtype::F64).unwrap();
        std::fs::write(dir.join("phi.norm.json"), r#"{"scheme": "z_score", "mean": [1, 0], "std": [2, 1]}"#).unwrap();
        let lib = ChunkLibrary::load(&path, None).unwrap();
        assert_eq!(lib.len(), 2);
        assert_eq!(lib.actions(1), &[-1.0, 0.5]);
        assert_eq!(lib.actions(0), &[1.0, 1.0]);
        let err = lib.check_matches(ChunkShape { chunk_len: 4, action_dim: 2 }).unwrap_err();
        assert!(err.contains("phi.npy") && err.contains("1 steps x 2") && err.contains("4 x 2"), "{err}");
        vlaps_npy::write(&path, &[4, 2], &[0.0; 8], vlaps_npy::Dtype::F32).unwrap();
        let err = ChunkLibrary::load(&path, None).unwrap_err();
        assert!(err.contains("(N, H, A)"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
