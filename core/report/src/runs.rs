//! What a report reads from a run directory: `run.json` (provenance) and
//! `episodes.jsonl` (the summary, distributions and per-task counts).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::Value;

pub struct Run {
    pub dir: PathBuf,
    /// How figures and tables name the run: its directory's name.
    pub label: String,
    pub info: Value,
    pub summary: Value,
    /// Episodes with a result (errored ones are counted apart, as the summary does).
    pub episodes: Vec<Value>,
}

/// A decision's tree that a run dumped (`search.dump_trees`), as its file holds it.
pub struct DumpedTree {
    /// The dump itself: episode key, decision, step and the tree.
    pub dump: Value,
    /// Whether its episode succeeded.
    pub episode_success: bool,
}

/// One bar of the report: a mode of a variant of a run.
pub struct Group<'a> {
    pub run: &'a Run,
    /// The sweep variant, `None` for a run without a sweep.
    pub variant: Option<&'a str>,
    pub mode: &'a str,
    /// The run's `ModeSummary` of this variant and mode.
    pub summary: &'a Value,
}

impl Group<'_> {
    /// "run / variant" (or the run alone), then the mode.
    pub fn name(&self) -> String {
        match self.variant {
            Some(v) => format!("{} / {v}", self.run.label),
            None => self.run.label.clone(),
        }
    }

    pub fn count(&self, key: &str) -> usize {
        self.summary[key].as_u64().unwrap_or(0) as usize
    }

    pub fn mean(&self, key: &str) -> Option<f64> {
        self.summary[key].as_f64()
    }

    /// This group's episodes with a result.
    pub fn episodes(&self) -> impl Iterator<Item = &Value> {
        self.run
            .episodes
            .iter()
            .filter(move |e| e["mode"] == self.mode && self.variant.is_none_or(|v| e["variant"].as_str() == Some(v)))
    }

    /// Whether the policy went on alone once the budget was spent
    /// (`episode.on_budget_spent = "follow_policy"`), as run.json records the
    /// variant's config: no smaller budget's success can be read off such episodes.
    pub fn policy_finished_spent_budgets(&self) -> bool {
        let variants = self.run.info["variants"].as_array().into_iter().flatten();
        variants
            .filter(|v| self.variant.is_none_or(|name| v["name"] == name))
            .any(|v| v["config"]["episode"]["on_budget_spent"] == "follow_policy")
    }

    /// Wall times of the successful episodes (the runtime per success).
    pub fn success_runtimes(&self) -> Vec<f64> {
        self.episodes().filter(|e| e["success"] == true).filter_map(|e| e["wall_time_s"].as_f64()).collect()
    }

    pub fn episode_means(&self, key: &str) -> Option<f64> {
        let values: Vec<f64> = self.episodes().filter_map(|e| e[key].as_f64()).collect();
        (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
    }

    /// Successes and episodes per task.
    pub fn per_task(&self) -> BTreeMap<String, (usize, usize)> {
        let mut tasks = BTreeMap::new();
        for e in self.episodes() {
            let entry = tasks.entry(e["task"].as_str().unwrap_or("?").to_string()).or_insert((0, 0));
            entry.0 += (e["success"] == true) as usize;
            entry.1 += 1;
        }
        tasks
    }
}

fn last_components(dir: &Path, n: usize) -> String {
    let full = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    let names: Vec<String> =
        full.components().rev().take(n).map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
    names.into_iter().rev().collect::<Vec<_>>().join("/")
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read it", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not valid JSON", path.display()))
}

/// Computes a run's summary from its episodes (all of them, errored ones
/// included) and whether it swept: the host's own summary, so that a report of
/// a finished run shows its `summary.json` and one of a run still going its
/// episodes so far.
pub type Summarize<'a> = &'a dyn Fn(&[Value], bool) -> Result<Value>;

impl Run {
    pub fn load(dir: &Path, summarize: Summarize<'_>) -> Result<Run> {
        if !dir.join("run.json").exists() {
            bail!("{}: no run.json: not a vlaps-host run directory", dir.display());
        }
        let info = read_json(&dir.join("run.json"))?;
        let path = dir.join("episodes.jsonl");
        let text = std::fs::read_to_string(&path).with_context(|| format!("{}: cannot read it", path.display()))?;
        let mut all = Vec::new();
        for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            all.push(
                serde_json::from_str::<Value>(line)
                    .with_context(|| format!("{} line {}: not an episode record", path.display(), i + 1))?,
            );
        }
        // As the host decides it: several variants, or one named by a sweep.
        let variants = info["variants"].as_array().map_or(&[][..], Vec::as_slice);
        let swept =
            variants.len() > 1 || variants.first().is_some_and(|v| v["name"].as_str().is_some_and(|n| !n.is_empty()));
        let summary = summarize(&all, swept).with_context(|| format!("{}: its episodes", path.display()))?;
        let episodes = all.into_iter().filter(|e| e.get("error").is_none_or(Value::is_null)).collect();
        let label = last_components(dir, 1);
        Ok(Run { dir: dir.to_path_buf(), label, info, summary, episodes })
    }

    /// Every run of `dirs`, named by as many trailing path components as it
    /// takes to tell them apart (`a/run` and `b/run`).
    pub fn load_all(dirs: &[PathBuf], summarize: Summarize<'_>) -> Result<Vec<Run>> {
        let mut runs = dirs.iter().map(|d| Run::load(d, summarize)).collect::<Result<Vec<_>>>()?;
        for depth in 2..=8 {
            let labels: Vec<&String> = runs.iter().map(|r| &r.label).collect();
            if labels.iter().enumerate().all(|(i, l)| !labels[..i].contains(l)) {
                break;
            }
            for run in &mut runs {
                run.label = last_components(&run.dir, depth);
            }
        }
        Ok(runs)
    }

    /// The trees its episodes dumped, in episode order.
    pub fn trees(&self) -> Result<Vec<DumpedTree>> {
        // In episode order, not completion order, so the same run gives the same page.
        let mut episodes: Vec<&Value> = self.episodes.iter().collect();
        episodes.sort_by_key(|e| {
            (e["variant"].to_string(), e["mode"].to_string(), e["task"].to_string(), e["init_state"].as_u64())
        });
        let mut trees = Vec::new();
        for episode in episodes {
            for file in episode["tree_files"].as_array().into_iter().flatten().filter_map(Value::as_str) {
                trees.push(DumpedTree {
                    dump: read_json(&self.dir.join(file))?,
                    episode_success: episode["success"] == true,
                });
            }
        }
        Ok(trees)
    }

    /// Its groups: per variant when the run swept, in the sweep's order (a
    /// checkpoint sweep stays in training order), else per mode; VLA-only
    /// first, as the paper lists the baseline first.
    pub fn groups(&self) -> Vec<Group<'_>> {
        let Some(variants) = self.summary["variants"].as_object() else {
            return self.of_modes(None, &self.summary["modes"]);
        };
        let swept: Vec<&str> =
            self.info["variants"].as_array().into_iter().flatten().filter_map(|v| v["name"].as_str()).collect();
        let mut names: Vec<&String> = variants.keys().collect();
        names.sort_by_key(|n| swept.iter().position(|s| s == n).unwrap_or(usize::MAX));
        names.into_iter().flat_map(|name| self.of_modes(Some(name), &variants[name]["modes"])).collect()
    }

    fn of_modes<'a>(&'a self, variant: Option<&'a str>, modes: &'a Value) -> Vec<Group<'a>> {
        let mut modes: Vec<(&String, &Value)> = modes.as_object().map(|m| m.iter().collect()).unwrap_or_default();
        modes.sort_by_key(|(m, _)| (m.as_str() != "vla_only", m.as_str()));
        modes.into_iter().map(|(mode, summary)| Group { run: self, variant, mode, summary }).collect()
    }
}
