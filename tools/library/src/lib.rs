//! Building action-chunk libraries: collecting chunks, normalizing them,
//! clustering them into K-medoid prototypes, and writing the files `vlaps-host`
//! reads. The `vlaps-library` binary is the command-line front.

pub mod chunks;
pub mod cluster;
pub mod plot;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::json;

use chunks::Source;
use cluster::{Clustering, Scheme, Settings};

pub struct BuildRequest {
    pub sources: Vec<Source>,
    pub chunk_len: usize,
    /// Actions between consecutive windows of an episode.
    pub stride: usize,
    /// Action dimension of synthetic sources.
    pub synthetic_dim: usize,
    pub scheme: Scheme,
    pub settings: Settings,
    /// The library `.npy`; `.norm.json` and `.meta.json` are written beside it.
    pub out: PathBuf,
}

pub struct BuildReport {
    pub chunks: usize,
    pub clustering: Clustering,
    pub peak_memory_mib: Option<f64>,
}

/// Peak resident memory of this process so far, in MiB (Linux's VmHWM).
pub fn peak_memory_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// `lib.npy` -> `lib.<suffix>`.
pub fn sidecar(library: &Path, suffix: &str) -> PathBuf {
    library.with_extension(suffix)
}

/// Collects, normalizes and clusters the chunks, and writes the library, its
/// normalization and its provenance.
pub fn build(request: &BuildRequest) -> Result<BuildReport> {
    let (settings, out, steps) = (&request.settings, &request.out, request.chunk_len);
    let chunks = chunks::collect(&request.sources, steps, request.stride, request.synthetic_dim)?;
    let normalization = cluster::fit_normalization(&chunks, request.scheme);
    let normalized = cluster::normalize(&chunks, &normalization);
    eprintln!(
        "clustering {} chunks of {} x {} into {} prototypes ({:?}, {:?})",
        chunks.len(),
        steps,
        chunks.action_dim,
        settings.k,
        settings.method,
        settings.metric
    );
    if settings.k * 10 > chunks.len() {
        eprintln!(
            "warning: {} prototypes from {} chunks: with more than a tenth of the chunks as prototypes, the library \
             is little more than the chunks themselves; record more episodes, or lower --k (docs/libraries.md)",
            settings.k,
            chunks.len()
        );
    }
    let result = cluster::cluster(&normalized, settings)?;

    let prototypes: Vec<f64> =
        result.medoids.iter().flat_map(|&m| normalized.chunk(m).iter().map(|&x| x as f64)).collect();
    vlaps_npy::write(out, &[settings.k, steps, chunks.action_dim], &prototypes, vlaps_npy::Dtype::F32)?;
    let norm_path = sidecar(out, "norm.json");
    std::fs::write(&norm_path, serde_json::to_string_pretty(&normalization)? + "\n")
        .with_context(|| format!("writing {}", norm_path.display()))?;
    let peak = peak_memory_mib();
    let meta = json!({
        "space": "normalized: execute de-normalized with the .norm.json beside it",
        "chunks": chunks.len(),
        "chunk_len": steps,
        "action_dim": chunks.action_dim,
        "normalization": request.scheme,
        "settings": settings,
        "sources": request.sources.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>(),
        "mean_loss": result.mean_loss,
        "random_mean_loss": result.random_mean_loss,
        "clara_subset_size": result.subset_size,
        "clara_subsets": result.subsets,
        "medoid_indices": result.medoids,
        "seconds": result.seconds,
        "peak_memory_mib": peak,
    });
    let meta_path = sidecar(out, "meta.json");
    std::fs::write(&meta_path, serde_json::to_string_pretty(&meta)? + "\n")
        .with_context(|| format!("writing {}", meta_path.display()))?;
    Ok(BuildReport { chunks: chunks.len(), clustering: result, peak_memory_mib: peak })
}
