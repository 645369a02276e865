//! Normalization and K-medoids clustering of chunks.
//!
//! A full dissimilarity matrix of N chunks needs N^2/2 floats (20 GB for 100k),
//! so for large N the medoids are found as CLARA does (Kaufman & Rousseeuw):
//! FasterPAM (or the alternating method) on random subsets of `sample` chunks,
//! then every chunk is assigned to its nearest medoid in batches, and the subset
//! whose medoids give the lowest loss over all chunks wins. Memory is
//! `sample^2 / 2` floats plus the chunks; time is dominated by the N x K assignment.

use std::time::Instant;

use anyhow::{bail, Result};
use kmedoids::arrayadapter::LowerTriangle;
use serde::{Deserialize, Serialize};
use vlaps_search::rng::Rng;
use vlaps_search::Normalization;

use crate::chunks::Chunks;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    Euclidean,
    Dtw { band: Option<usize> },
}

impl Metric {
    pub fn distance(&self, a: &[f32], b: &[f32], action_dim: usize) -> f64 {
        match *self {
            Metric::Euclidean => vlaps_distances::euclidean(a, b),
            Metric::Dtw { band } => vlaps_distances::dtw(a, b, action_dim, band),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Scheme {
    /// 1st and 99th percentile of each action dimension to [-1, 1] (the paper's).
    Percentile,
    ZScore,
    /// Chunks are clustered in the action space as they are.
    None,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    FasterPam,
    /// Alternating (Voronoi iteration) k-medoids.
    Alternating,
}

/// numpy's default (linear) percentile of sorted values.
fn percentile(sorted: &[f32], q: f64) -> f64 {
    let position = q / 100.0 * (sorted.len() - 1) as f64;
    let (low, high) = (position.floor() as usize, position.ceil() as usize);
    let t = position - low as f64;
    sorted[low] as f64 * (1.0 - t) + sorted[high] as f64 * t
}

/// Per-dimension statistics of every action in `chunks`. A dimension that never
/// varies gets a unit scale, so it neither divides by zero nor dominates distances.
pub fn fit_normalization(chunks: &Chunks, scheme: Scheme) -> Normalization {
    let a = chunks.action_dim;
    let column = |d: usize| -> Vec<f32> { chunks.data.iter().skip(d).step_by(a).copied().collect() };
    match scheme {
        Scheme::None => Normalization::Identity,
        Scheme::Percentile => {
            let (mut low, mut high) = (Vec::new(), Vec::new());
            for d in 0..a {
                let mut values = column(d);
                values.sort_by(f32::total_cmp);
                let (l, h) = (percentile(&values, 1.0), percentile(&values, 99.0));
                let (l, h) = if h - l < 1e-6 { ((l + h) / 2.0 - 1.0, (l + h) / 2.0 + 1.0) } else { (l, h) };
                low.push(l);
                high.push(h);
            }
            Normalization::Bounds { low, high }
        }
        Scheme::ZScore => {
            let (mut mean, mut std) = (Vec::new(), Vec::new());
            for d in 0..a {
                let values = column(d);
                let m = values.iter().map(|&x| x as f64).sum::<f64>() / values.len() as f64;
                let v = values.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / values.len() as f64;
                mean.push(m);
                std.push(if v.sqrt() < 1e-6 { 1.0 } else { v.sqrt() });
            }
            Normalization::ZScore { mean, std }
        }
    }
}

pub fn normalize(chunks: &Chunks, normalization: &Normalization) -> Chunks {
    Chunks { data: normalization.normalize(&chunks.data, chunks.action_dim), ..chunks.clone() }
}

#[derive(Debug, Clone, Serialize)]
pub struct Settings {
    pub k: usize,
    pub metric: Metric,
    pub method: Method,
    /// Chunks per CLARA subset; all of them when there are fewer.
    pub sample: usize,
    pub repeats: usize,
    pub max_iter: usize,
    pub seed: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Clustering {
    /// Indices of the medoid chunks.
    pub medoids: Vec<usize>,
    /// Mean distance from each chunk to its nearest medoid.
    pub mean_loss: f64,
    /// The same for K chunks drawn at random: the baseline the medoids should beat.
    pub random_mean_loss: f64,
    pub subset_size: usize,
    pub subsets: usize,
    pub seconds: f64,
}

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Runs `f(i)` for every `i in 0..n` on all cores, in contiguous blocks.
fn parallel_map<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let block = n.div_ceil(threads()).max(1);
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..n)
            .step_by(block)
            .map(|start| {
                let f = &f;
                scope.spawn(move || (start..(start + block).min(n)).map(f).collect::<Vec<T>>())
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().expect("worker panicked")).collect()
    })
}

/// Mean distance of every chunk of `data` to its nearest prototype.
pub fn mean_nearest_distance(data: &Chunks, prototypes: &[&[f32]], metric: Metric) -> f64 {
    let nearest = parallel_map(data.len(), |i| {
        prototypes.iter().map(|p| metric.distance(data.chunk(i), p, data.action_dim)).fold(f64::INFINITY, f64::min)
    });
    nearest.iter().sum::<f64>() / data.len() as f64
}

/// Mean distance of every chunk to its nearest medoid (chunks given by index).
pub fn mean_loss(chunks: &Chunks, medoids: &[usize], metric: Metric) -> f64 {
    let prototypes: Vec<&[f32]> = medoids.iter().map(|&m| chunks.chunk(m)).collect();
    mean_nearest_distance(chunks, &prototypes, metric)
}

fn distinct_sample(n: usize, count: usize, rng: &mut Rng) -> Vec<usize> {
    let mut indices: Vec<usize> = (0..n).collect();
    for i in 0..count.min(n) {
        let j = i + rng.below(n - i);
        indices.swap(i, j);
    }
    indices.truncate(count.min(n));
    indices
}

/// k-medoids++ seeding, as sklearn-extra's `init="k-medoids++"`: the first
/// medoid at random, each next one the best of `2 + ln k` candidates drawn with
/// probability proportional to the squared distance to the nearest medoid so far.
fn kmedoids_plus_plus(matrix: &LowerTriangle<f32>, k: usize, rng: &mut Rng) -> Vec<usize> {
    use kmedoids::arrayadapter::ArrayAdapter;
    let n = matrix.len();
    let squared = |i: usize, j: usize| (matrix.get(i, j) as f64).powi(2);
    let mut medoids = vec![rng.below(n)];
    let mut nearest: Vec<f64> = (0..n).map(|i| squared(i, medoids[0])).collect();
    let trials = 2 + (k as f64).ln() as usize;
    while medoids.len() < k {
        let total: f64 = nearest.iter().sum();
        let mut best: Option<(f64, usize, Vec<f64>)> = None;
        for _ in 0..trials {
            let candidate =
                if total > 0.0 { vlaps_search::sampling::sample_index(&nearest, rng) } else { rng.below(n) };
            let updated: Vec<f64> = nearest.iter().enumerate().map(|(i, &d)| d.min(squared(i, candidate))).collect();
            let potential: f64 = updated.iter().sum();
            if best.as_ref().is_none_or(|(b, _, _)| potential < *b) {
                best = Some((potential, candidate, updated));
            }
        }
        let (_, chosen, updated) = best.expect("at least two trials");
        if medoids.contains(&chosen) {
            // Only when every remaining point coincides with a medoid: take any other.
            let other = (0..n).find(|i| !medoids.contains(i)).expect("k <= n");
            medoids.push(other);
        } else {
            medoids.push(chosen);
            nearest = updated;
        }
    }
    medoids
}

pub fn cluster(chunks: &Chunks, settings: &Settings) -> Result<Clustering> {
    let start = Instant::now();
    let (n, k) = (chunks.len(), settings.k);
    if k == 0 || k > n {
        bail!("k = {k} prototypes cannot be chosen from {n} chunks");
    }
    let subset_size = settings.sample.min(n);
    if subset_size <= k {
        bail!("--sample {} must exceed k = {k} (and there are {n} chunks)", settings.sample);
    }
    let subsets = if subset_size == n { 1 } else { settings.repeats.max(1) };
    let mut rng = Rng::new(settings.seed);
    let mut best: Option<(f64, Vec<usize>)> = None;
    for _ in 0..subsets {
        let subset = distinct_sample(n, subset_size, &mut rng);
        let rows = parallel_map(subset_size, |i| {
            (0..i)
                .map(|j| {
                    settings.metric.distance(chunks.chunk(subset[i]), chunks.chunk(subset[j]), chunks.action_dim) as f32
                })
                .collect::<Vec<f32>>()
        });
        let matrix = LowerTriangle { n: subset_size, data: rows.concat() };
        let medoids = match settings.method {
            Method::FasterPam => {
                let mut medoids = distinct_sample(subset_size, k, &mut rng);
                let _: (f64, _, _, _) = kmedoids::fasterpam(&matrix, &mut medoids, settings.max_iter);
                medoids
            }
            Method::Alternating => {
                // From random medoids the alternating step stalls in worse optima
                // (a loss of 1913 against sklearn-extra's 1832 on the reference's library).
                let mut medoids = kmedoids_plus_plus(&matrix, k, &mut rng);
                let _: (f64, _, _) = kmedoids::alternating(&matrix, &mut medoids, settings.max_iter);
                medoids
            }
        };
        let medoids: Vec<usize> = medoids.iter().map(|&m| subset[m]).collect();
        let loss = if subsets == 1 { f64::NAN } else { mean_loss(chunks, &medoids, settings.metric) };
        if best.as_ref().is_none_or(|(b, _)| loss < *b || b.is_nan()) {
            best = Some((loss, medoids));
        }
    }
    let (_, medoids) = best.expect("at least one subset");
    let mean = mean_loss(chunks, &medoids, settings.metric);
    let random = distinct_sample(n, k, &mut Rng::derive(settings.seed, 1));
    Ok(Clustering {
        random_mean_loss: mean_loss(chunks, &random, settings.metric),
        mean_loss: mean,
        medoids,
        subset_size,
        subsets,
        seconds: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs() -> Chunks {
        // Three tight groups of 1-step, 2-D chunks.
        let mut data = Vec::new();
        for (cx, cy) in [(0.0f32, 0.0f32), (5.0, 5.0), (-5.0, 5.0)] {
            for i in 0..20 {
                let e = i as f32 * 0.01;
                data.extend_from_slice(&[cx + e, cy - e]);
            }
        }
        Chunks { steps: 1, action_dim: 2, data }
    }

    #[test]
    fn kmedoids_plus_plus_seeds_one_medoid_per_group() {
        let chunks = blobs();
        let n = chunks.len();
        let rows: Vec<f32> = (0..n)
            .flat_map(|i| (0..i).map(move |j| (i, j)))
            .map(|(i, j)| Metric::Euclidean.distance(chunks.chunk(i), chunks.chunk(j), chunks.action_dim) as f32)
            .collect();
        let matrix = LowerTriangle { n, data: rows };
        for seed in 0..5 {
            let mut groups: Vec<usize> =
                kmedoids_plus_plus(&matrix, 3, &mut Rng::new(seed)).iter().map(|m| m / 20).collect();
            groups.sort();
            assert_eq!(groups, vec![0, 1, 2], "seed {seed}");
        }
    }

    #[test]
    fn medoids_find_the_groups_and_beat_random_chunks() {
        let chunks = blobs();
        for method in [Method::FasterPam, Method::Alternating] {
            let settings =
                Settings { k: 3, metric: Metric::Euclidean, method, sample: 1000, repeats: 1, max_iter: 100, seed: 3 };
            let result = cluster(&chunks, &settings).unwrap();
            let mut groups: Vec<usize> = result.medoids.iter().map(|m| m / 20).collect();
            groups.sort();
            assert_eq!(groups, vec![0, 1, 2], "{method:?}: {:?}", result.medoids);
            assert!(result.mean_loss < 0.2, "{}", result.mean_loss);
            assert!(result.mean_loss <= result.random_mean_loss);
        }
    }

    #[test]
    fn clara_subsets_still_find_the_groups() {
        let chunks = blobs();
        let settings = Settings {
            k: 3,
            metric: Metric::Euclidean,
            method: Method::FasterPam,
            sample: 15,
            repeats: 5,
            max_iter: 100,
            seed: 1,
        };
        let result = cluster(&chunks, &settings).unwrap();
        assert_eq!((result.subset_size, result.subsets), (15, 5));
        assert!(result.mean_loss < 0.3, "{}", result.mean_loss);
        let err = cluster(&chunks, &Settings { k: 100, ..settings.clone() }).unwrap_err().to_string();
        assert!(err.contains("k = 100"), "{err}");
    }

    #[test]
    fn percentile_bounds_match_numpy_and_constant_dims_get_unit_scale() {
        let values: Vec<f32> = (0..101).map(|i| i as f32).collect();
        let data: Vec<f32> = values.iter().flat_map(|&v| [v, 7.0]).collect();
        let chunks = Chunks { steps: 1, action_dim: 2, data };
        let Normalization::Bounds { low, high } = fit_normalization(&chunks, Scheme::Percentile) else { panic!() };
        // numpy.percentile(arange(101), [1, 99]) == [1, 99]
        assert_eq!((low[0], high[0]), (1.0, 99.0));
        assert_eq!((low[1], high[1]), (6.0, 8.0));
    }
}
