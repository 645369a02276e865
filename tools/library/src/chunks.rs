//! Where chunks come from: recorded episodes, arrays of actions or of chunks.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use vlaps_search::rng::Rng;

/// Chunks of `steps x action_dim` actions, row-major, in the world's action space.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunks {
    pub steps: usize,
    pub action_dim: usize,
    pub data: Vec<f32>,
}

impl Chunks {
    pub fn len(&self) -> usize {
        self.data.len() / (self.steps * self.action_dim)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn chunk(&self, i: usize) -> &[f32] {
        let n = self.steps * self.action_dim;
        &self.data[i * n..(i + 1) * n]
    }

    fn push_windows(&mut self, actions: &[f32], stride: usize) {
        let (a, h) = (self.action_dim, self.steps);
        let t = actions.len() / a;
        let mut start = 0;
        while start + h <= t {
            self.data.extend_from_slice(&actions[start * a..(start + h) * a]);
            start += stride;
        }
    }
}

/// A source given on the command line.
#[derive(Debug, Clone)]
pub enum Source {
    /// A `vlaps-host` output directory run with `experiment.save_actions = true`.
    Episodes { dir: PathBuf, include_failures: bool },
    /// `.npy` of shape (T, A): one episode's actions; or (N, H, A): chunks as they are.
    Array(PathBuf),
    /// Random-walk chunks around a few hundred centres, for benchmarks.
    Synthetic { count: usize, seed: u64 },
    /// A first library for a world with no demonstrations yet: `count` chunks
    /// inside the action box, half of them one action held, half a straight
    /// line between two actions (what a smooth policy's short chunk looks like).
    Bounds { low: Vec<f32>, high: Vec<f32>, count: usize, seed: u64 },
}

/// Reads every source into chunks of `steps` actions, cutting episodes into
/// windows every `stride` actions.
pub fn collect(sources: &[Source], steps: usize, stride: usize, synthetic_dim: usize) -> Result<Chunks> {
    let mut chunks: Option<Chunks> = None;
    let mut add = |actions: &[f32], action_dim: usize, windows: bool, origin: &str| -> Result<()> {
        let set = chunks.get_or_insert_with(|| Chunks { steps, action_dim, data: Vec::new() });
        if set.action_dim != action_dim {
            bail!("{origin}: actions have {action_dim} dimensions, earlier sources had {}", set.action_dim);
        }
        if windows {
            set.push_windows(actions, stride);
        } else {
            set.data.extend_from_slice(actions);
        }
        Ok(())
    };
    for source in sources {
        match source {
            Source::Episodes { dir, include_failures } => {
                let files = episode_action_files(dir, *include_failures)?;
                if files.is_empty() {
                    bail!(
                        "{}: no {}episodes with saved actions (run vlaps-host with experiment.save_actions = true)",
                        dir.display(),
                        if *include_failures { "" } else { "successful " }
                    );
                }
                for file in files {
                    let (actions, dim) = read_actions(&file)?;
                    add(&actions, dim, true, &file.display().to_string())?;
                }
            }
            Source::Array(path) => {
                let array = vlaps_npy::read(path)?;
                let values: Vec<f32> = array.data.iter().map(|&x| x as f32).collect();
                match array.shape[..] {
                    [_, a] => add(&values, a, true, &path.display().to_string())?,
                    [_, h, a] if h == steps => add(&values, a, false, &path.display().to_string())?,
                    [_, h, _] => bail!("{}: chunks of {h} steps, but --chunk-len is {steps}", path.display()),
                    _ => bail!(
                        "{}: expected (T, A) actions or (N, H, A) chunks, found shape {:?}",
                        path.display(),
                        array.shape
                    ),
                }
            }
            Source::Synthetic { count, seed } => {
                add(&synthetic(*count, steps, synthetic_dim, *seed), synthetic_dim, false, "synthetic")?
            }
            Source::Bounds { low, high, count, seed } => {
                add(&within_bounds(low, high, *count, steps, *seed), low.len(), false, "--bounds")?
            }
        }
    }
    let chunks = chunks.context("no chunk sources given")?;
    if chunks.is_empty() {
        bail!("the sources hold no complete chunk of {steps} actions");
    }
    Ok(chunks)
}

fn read_actions(path: &Path) -> Result<(Vec<f32>, usize)> {
    let array = vlaps_npy::read(path)?;
    let [_, a] = array.shape[..] else {
        bail!("{}: saved actions must have shape (T, A), found {:?}", path.display(), array.shape);
    };
    Ok((array.data.iter().map(|&x| x as f32).collect(), a))
}

/// The action files named by a run's `episodes.jsonl`.
fn episode_action_files(dir: &Path, include_failures: bool) -> Result<Vec<PathBuf>> {
    let path = dir.join("episodes.jsonl");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut files = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let record: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{} line {}", path.display(), i + 1))?;
        let success = record["success"].as_bool().unwrap_or(false);
        if let (Some(file), true) = (record["actions_file"].as_str(), success || include_failures) {
            files.push(dir.join(file));
        }
    }
    files.sort();
    files.dedup();
    Ok(files)
}

fn synthetic(count: usize, steps: usize, action_dim: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    let centres: Vec<f32> = (0..300 * action_dim).map(|_| (rng.next_f64() * 2.0 - 1.0) as f32).collect();
    let mut data = Vec::with_capacity(count * steps * action_dim);
    for _ in 0..count {
        let c = rng.below(300);
        for t in 0..steps {
            for d in 0..action_dim {
                let drift = (rng.next_f64() - 0.5) as f32 * 0.2 * (t + 1) as f32;
                data.push(centres[c * action_dim + d] + drift);
            }
        }
    }
    data
}

fn within_bounds(low: &[f32], high: &[f32], count: usize, steps: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    let mut point = || -> Vec<f32> { low.iter().zip(high).map(|(l, h)| l + (h - l) * rng.next_f64() as f32).collect() };
    let mut data = Vec::with_capacity(count * steps * low.len());
    for i in 0..count {
        let start = point();
        let end = if i % 2 == 0 { start.clone() } else { point() };
        for t in 0..steps {
            let along = if steps > 1 { t as f32 / (steps - 1) as f32 } else { 0.0 };
            data.extend(start.iter().zip(&end).map(|(s, e)| s + (e - s) * along));
        }
    }
    data
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_chunks_stay_inside_the_box_and_include_held_and_moving_ones() {
        let (low, high) = (vec![-1.0, 0.0], vec![1.0, 0.5]);
        let source = Source::Bounds { low: low.clone(), high: high.clone(), count: 200, seed: 3 };
        let chunks = collect(&[source], 4, 1, 7).unwrap();
        assert_eq!((chunks.len(), chunks.action_dim), (200, 2));
        for i in 0..chunks.len() {
            let c = chunks.chunk(i);
            for (j, x) in c.iter().enumerate() {
                assert!(low[j % 2] <= *x && *x <= high[j % 2], "chunk {i}: {c:?}");
            }
            let held = c[..2] == c[6..];
            assert_eq!(held, i % 2 == 0, "chunk {i}: {c:?}");
        }
    }

    #[test]
    fn episodes_are_cut_into_windows() {
        let mut chunks = Chunks { steps: 2, action_dim: 1, data: Vec::new() };
        chunks.push_windows(&[1.0, 2.0, 3.0, 4.0, 5.0], 1);
        assert_eq!(chunks.data, vec![1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0, 5.0]);
        let mut chunks = Chunks { steps: 2, action_dim: 1, data: Vec::new() };
        chunks.push_windows(&[1.0, 2.0, 3.0, 4.0, 5.0], 2);
        assert_eq!(chunks.len(), 2);
    }
}
