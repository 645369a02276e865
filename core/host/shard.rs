//! Shards of a run for a cluster's job array (`--shard I/N`), and `merge`,
//! which puts the shards' results together as one machine would have written
//! them.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::identity::Planned;
use crate::results::{summarize, EpisodeRecord, OutputDir, Summary};

/// Shard `index` (from 0) of `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// `I/N` with 0 <= I < N.
    pub fn parse(text: &str) -> Result<Shard> {
        let (i, n) = text.split_once('/').with_context(|| format!("--shard {text}: expected I/N, e.g. 0/8"))?;
        let parse =
            |s: &str| s.trim().parse::<usize>().with_context(|| format!("--shard {text}: `{s}` is not a number"));
        let shard = Shard { index: parse(i)?, count: parse(n)? };
        if shard.count == 0 || shard.index >= shard.count {
            bail!("--shard {text}: I must be in 0..N (shards are numbered from 0, as Slurm's array tasks are with --array=0-{})", shard.count.max(1) - 1);
        }
        Ok(shard)
    }

    /// A Slurm array task's shard, from `SLURM_ARRAY_TASK_ID` and `SLURM_ARRAY_TASK_COUNT`.
    pub fn from_slurm(get: impl Fn(&str) -> Option<String>) -> Result<Option<Shard>> {
        match (get("SLURM_ARRAY_TASK_ID"), get("SLURM_ARRAY_TASK_COUNT")) {
            (Some(id), Some(count)) => Shard::parse(&format!("{id}/{count}"))
                .map(Some)
                .context("from SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT"),
            _ => Ok(None),
        }
    }

    /// Where the shard writes, inside the run's output directory.
    pub fn dir(self, out: &Path) -> PathBuf {
        out.join(format!("shard-{}-of-{}", self.index, self.count))
    }

    /// This shard's episodes of `planned` (with their positions in the whole
    /// plan), balanced by expected cost: VLAPS episodes (the expensive ones)
    /// first, then dealt out in turn, so that every shard gets its share of
    /// each mode and consecutive tasks and initial states go to different shards.
    pub fn select(self, planned: &[Planned]) -> Vec<(usize, Planned)> {
        let mut by_cost: Vec<usize> = (0..planned.len()).collect();
        by_cost.sort_by_key(|&i| (planned[i].mode != vlaps_search::Mode::Vlaps, i));
        let mut mine: Vec<usize> = by_cost
            .into_iter()
            .enumerate()
            .filter(|(turn, _)| turn % self.count == self.index)
            .map(|(_, i)| i)
            .collect();
        mine.sort_unstable();
        mine.into_iter().map(|i| (i, planned[i].clone())).collect()
    }
}

/// What a shard's run.json says about the shard.
#[derive(Debug, Serialize, Deserialize)]
pub struct ShardInfo {
    #[serde(flatten)]
    pub shard: Shard,
    /// Its episodes: the position in the whole plan and the key.
    pub planned: Vec<(usize, String)>,
}

struct ShardRun {
    dir: OutputDir,
    info: serde_json::Value,
    shard: ShardInfo,
    records: Vec<EpisodeRecord>,
}

fn read_shard(dir: &Path) -> Result<ShardRun> {
    let dir = OutputDir::new(dir);
    let path = dir.file("run.json");
    let info = dir
        .run_info()?
        .with_context(|| format!("{}: no such file (not a shard's output directory?)", path.display()))?;
    let shard: ShardInfo = serde_json::from_value(info["shard"].clone()).map_err(|_| {
        anyhow!(
            "{}: no shard in it: {} is a whole run, not a shard (run with --shard I/N)",
            path.display(),
            dir.path().display()
        )
    })?;
    let records = dir.read_finished()?;
    Ok(ShardRun { dir, info, shard, records })
}

/// What `merge` wrote.
pub struct Merged {
    pub episodes: usize,
    pub summary: Summary,
}

/// Merges `dirs`, every shard of one experiment, into `out`: `episodes.jsonl`
/// in plan order, `summary.json`, `table.txt` and `run.json` as a run on one
/// machine writes them, and the episodes' action, tree and video files.
pub fn merge(out: &Path, dirs: &[PathBuf]) -> Result<Merged> {
    if dirs.is_empty() {
        bail!("merge needs the shards' directories");
    }
    let shards = dirs.iter().map(|d| read_shard(d)).collect::<Result<Vec<_>>>()?;
    check_complete_set(&shards)?;
    let records = records_in_plan_order(&shards)?;
    let first = &shards[0];

    let out = OutputDir::new(out);
    out.create()?;
    out.check_no_links()?;
    if out.episodes_path().exists() {
        bail!("{} already holds a run: merge into a new directory", out.path().display());
    }
    for (s, r) in &records {
        out.copy_files_of(r, &s.dir)?;
    }
    out.write_episodes(records.iter().map(|(_, r)| *r))?;
    let mut info = first.info.clone();
    let map = info.as_object_mut().expect("run.json is an object");
    map.remove("shard");
    map.insert(
        "merged_from".into(),
        serde_json::json!(shards.iter().map(|s| s.dir.path().display().to_string()).collect::<Vec<_>>()),
    );
    out.write_run_info(&info)?;
    let variants = first.info["variants"].as_array().map_or(0, Vec::len);
    let swept = variants > 1 || first.info["variants"][0]["name"].as_str().is_some_and(|n| !n.is_empty());
    let merged: Vec<EpisodeRecord> = records.iter().map(|(_, r)| (*r).clone()).collect();
    let summary = summarize(&merged, swept);
    out.write_summary(&summary)?;
    Ok(Merged { episodes: merged.len(), summary })
}

/// Every shard of one experiment, each once.
fn check_complete_set(shards: &[ShardRun]) -> Result<()> {
    let first = &shards[0];
    for s in &shards[1..] {
        if s.info["experiment_fingerprint"] != first.info["experiment_fingerprint"] {
            bail!(
                "{} and {} are shards of different experiments (experiment fingerprints {} and {}): \
                 the config, seeds or plugin versions differ",
                first.dir.path().display(),
                s.dir.path().display(),
                first.info["experiment_fingerprint"],
                s.info["experiment_fingerprint"]
            );
        }
        if s.shard.shard.count != first.shard.shard.count {
            bail!(
                "{} is one of {} shards, {} one of {}",
                first.dir.path().display(),
                first.shard.shard.count,
                s.dir.path().display(),
                s.shard.shard.count
            );
        }
    }
    let count = first.shard.shard.count;
    let mut seen: BTreeMap<usize, &OutputDir> = BTreeMap::new();
    for s in shards {
        if let Some(other) = seen.insert(s.shard.shard.index, &s.dir) {
            bail!(
                "{} and {} are both shard {} of {count}",
                other.path().display(),
                s.dir.path().display(),
                s.shard.shard.index
            );
        }
    }
    let missing_shards: Vec<String> = (0..count).filter(|i| !seen.contains_key(i)).map(|i| i.to_string()).collect();
    if !missing_shards.is_empty() {
        bail!("shards {} of {count} are missing: merge needs every shard", missing_shards.join(", "));
    }

    Ok(())
}

/// Every planned episode once, with a result, in the plan's order.
fn records_in_plan_order(shards: &[ShardRun]) -> Result<Vec<(&ShardRun, &EpisodeRecord)>> {
    // Every planned episode once, with a result.
    let mut position: HashMap<&str, usize> = HashMap::new();
    let mut owner: HashMap<&str, &OutputDir> = HashMap::new();
    for s in shards {
        for (at, key) in &s.shard.planned {
            if let Some(other) = owner.insert(key, &s.dir) {
                bail!(
                    "episode {key} is planned in two shards, {} and {}",
                    other.path().display(),
                    s.dir.path().display()
                );
            }
            position.insert(key, *at);
        }
    }
    let mut records: Vec<(&ShardRun, &EpisodeRecord)> = Vec::new();
    let mut missing = Vec::new();
    for s in shards {
        let finished: HashMap<&str, &EpisodeRecord> =
            s.records.iter().filter(|r| r.error.is_none()).map(|r| (r.key.as_str(), r)).collect();
        if let Some(stray) = s.records.iter().find(|r| !s.shard.planned.iter().any(|(_, k)| *k == r.key)) {
            bail!("{}: episode {} is not one of this shard's", s.dir.path().display(), stray.key);
        }
        for (_, key) in &s.shard.planned {
            match finished.get(key.as_str()) {
                Some(r) => records.push((s, r)),
                None => missing.push(format!("{key} ({})", s.dir.path().display())),
            }
        }
    }
    if !missing.is_empty() {
        let shown: Vec<&String> = missing.iter().take(10).collect();
        bail!(
            "{} planned episodes have no result yet (rerun their shards, which resume): {}{}",
            missing.len(),
            shown.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
            if missing.len() > shown.len() { ", ..." } else { "" }
        );
    }
    records.sort_by_key(|(_, r)| position[r.key.as_str()]);
    Ok(records)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_are_parsed_from_the_flag_and_from_slurm() {
        assert_eq!(Shard::parse("2/5").unwrap(), Shard { index: 2, count: 5 });
        for bad in ["5/5", "1/0", "a/3", "3"] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
        let env = |id: Option<&'static str>| {
            move |name: &str| match name {
                "SLURM_ARRAY_TASK_ID" => id.map(String::from),
                "SLURM_ARRAY_TASK_COUNT" => Some("4".to_string()),
                _ => None,
            }
        };
        assert_eq!(Shard::from_slurm(env(Some("3"))).unwrap(), Some(Shard { index: 3, count: 4 }));
        assert_eq!(Shard::from_slurm(env(None)).unwrap(), None);
        assert!(Shard::from_slurm(env(Some("4"))).is_err());
    }
}
