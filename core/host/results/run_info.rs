//! run.json: what a run's results depend on, written when it starts, and the
//! checks a resume makes against it.

use std::collections::HashSet;
use std::path::Path;

use anyhow::{anyhow, bail, Result};
use serde::Serialize;
use serde_json::json;

use crate::plugins::PluginRecord;
use crate::prepare::Prepared;
use crate::shard::ShardInfo;

#[derive(Serialize)]
pub struct RunInfo<'a> {
    vlaps_host_version: &'static str,
    plugin_api_version: &'static str,
    git_revision: &'static str,
    config_path: &'a Path,
    command_line: Vec<String>,
    started_unix_s: u64,
    /// Hash of every planned episode's fingerprint; a resume must match it.
    experiment_fingerprint: String,
    /// The layout of the episodes' identities that the fingerprints hash.
    identity_version: u32,
    variants: Vec<serde_json::Value>,
    /// A shard's place in the experiment (`--shard`); `merge` reads it.
    #[serde(skip_serializing_if = "Option::is_none")]
    shard: Option<ShardInfo>,
}

/// run.json for a run of `prepared` starting now.
pub fn describe_run<'a>(
    prepared: &[Prepared],
    config_path: &'a Path,
    experiment_fingerprint: &str,
    shard: Option<ShardInfo>,
) -> RunInfo<'a> {
    let variants = prepared
        .iter()
        .map(|p| {
            json!({
                "name": p.name,
                "config": p.resolved,
                "plugins": p.plugin_records(),
                "vla_digest": p.vla_digest,
                "library": p.library.as_ref().map(|l| json!({
                    "path": l.source, "sha256": p.library_sha256, "chunks": l.len(), "steps": l.shape.chunk_len, "action_dim": l.shape.action_dim,
                    "normalization": l.normalization,
                })),
                "seeds": p.config.seeds,
                "tasks": p.tasks.iter().map(|(_, t)| json!({
                    "name": t.name.as_str(), "init_states": t.num_init_states, "digest": t.digest.as_str(),
                    "defaults": {
                        "max_steps": t.defaults.max_steps,
                        "wait_steps": t.defaults.wait_steps,
                        "wait_action": t.defaults.wait_action,
                    },
                })).collect::<Vec<_>>(),
            })
        })
        .collect();
    RunInfo {
        vlaps_host_version: env!("CARGO_PKG_VERSION"),
        plugin_api_version: vlaps_plugin_api::API_VERSION,
        git_revision: env!("VLAPS_GIT_REVISION"),
        config_path,
        command_line: std::env::args().collect(),
        started_unix_s: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        experiment_fingerprint: experiment_fingerprint.to_string(),
        identity_version: crate::identity::IDENTITY_VERSION,
        variants,
        shard,
    }
}

/// Whether a directory whose run.json is `earlier` may be resumed by a run of
/// `prepared`: the same experiment, plugins and inputs.
pub fn check_resumable(
    prepared: &[Prepared],
    earlier: &serde_json::Value,
    experiment_fingerprint: &str,
    out_dir: &Path,
    allow_changed_plugins: bool,
) -> Result<()> {
    if earlier["experiment_fingerprint"] != experiment_fingerprint {
        return Err(anyhow!(
            "{} holds results of a different experiment (config, seeds or plugin versions changed); \
             use another --out directory or remove it",
            out_dir.display()
        ));
    }
    check_plugins_unchanged(prepared, earlier, out_dir, allow_changed_plugins)?;
    check_inputs_unchanged(prepared, earlier, out_dir)
}

/// Refuses to resume with a plugin library whose content changed since the run
/// started: results of the old and the new build would be mixed.
fn check_plugins_unchanged(
    prepared: &[Prepared],
    earlier: &serde_json::Value,
    out_dir: &Path,
    allow_changed_plugins: bool,
) -> Result<()> {
    let recorded: Vec<PluginRecord> = earlier["variants"]
        .as_array()
        .into_iter()
        .flatten()
        .flat_map(|v| v["plugins"].as_array().cloned().unwrap_or_default())
        .filter_map(|p| serde_json::from_value(p).ok())
        .collect();
    // Variants usually share their plugins: each library is checked and warned about once.
    let mut checked = HashSet::new();
    for now in prepared.iter().flat_map(Prepared::plugin_records) {
        if !checked.insert((now.section.clone(), now.path.clone())) {
            continue;
        }
        let before = recorded.iter().find(|r| r.section == now.section && r.name == now.name);
        let Some(before) = before.filter(|r| r.sha256 != now.sha256) else { continue };
        if allow_changed_plugins {
            eprintln!("warning: resuming with a changed {} (--allow-changed-plugins)", now.describe());
            continue;
        }
        bail!(
            "{}: {} changed since this run started (SHA-256 {} now, {} in run.json), so old and new results would be mixed; \
             use another --out directory, or pass --allow-changed-plugins to resume anyway",
            out_dir.display(),
            now.describe(),
            short(&now.sha256),
            short(&before.sha256)
        );
    }
    Ok(())
}

/// Refuses to resume with another VLA model or chunk library under the same
/// names: unlike a rebuilt plugin, changed weights or prototypes change results,
/// so no flag overrides it. A run.json that predates these records has nothing
/// to compare.
fn check_inputs_unchanged(prepared: &[Prepared], earlier: &serde_json::Value, out_dir: &Path) -> Result<()> {
    let earlier_variants = earlier["variants"].as_array().map_or(&[][..], Vec::as_slice);
    for p in prepared {
        let Some(before) = earlier_variants.iter().find(|v| v["name"].as_str() == Some(p.name.as_str())) else {
            continue;
        };
        let library = p.library.as_ref().map(|l| format!("the chunk library {}", l.source.display()));
        let inputs = [
            (format!("the model of [vla] ({})", p.vla.record.name), Some(p.vla_digest.as_str()), &before["vla_digest"]),
            (library.unwrap_or_default(), p.library_sha256.as_deref(), &before["library"]["sha256"]),
        ];
        for (what, now, recorded) in inputs {
            let (Some(now), Some(recorded)) = (now, recorded.as_str()) else { continue };
            if !recorded.is_empty() && now != recorded {
                bail!(
                    "{}: {what} changed since this run started (digest {} now, {} in run.json), so old and new results \
                     would be mixed; use another --out directory",
                    out_dir.display(),
                    short(now),
                    short(recorded)
                );
            }
        }
    }
    Ok(())
}

fn short(hash: &str) -> &str {
    &hash[..hash.len().min(12)]
}
