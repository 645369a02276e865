//! summary.json and table.txt: success rates and costs per variant and mode.

use std::collections::BTreeMap;

use serde::Serialize;
use vlaps_search::TimeProfile;

use super::EpisodeRecord;

#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ModeSummary {
    /// Episodes with a result (errored ones excluded).
    pub episodes: usize,
    /// Episodes that ended with a plugin error instead of a result.
    #[serde(skip_serializing_if = "is_zero")]
    pub errors: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Mean wall time of the successful episodes (the paper's runtime column).
    pub mean_runtime_s_success: Option<f64>,
    pub mean_steps: f64,
    pub mean_vla_calls: f64,
    /// Mean chunks asked of the VLA, and of those the ones it computed
    /// (cache misses: its real forward work).
    pub mean_vla_chunks: f64,
    pub mean_vla_computed: f64,
    pub mean_search_time_s: f64,
    /// Mean seconds per episode by where they went (see `TimeProfile`); batch
    /// sizes summed over episodes.
    pub mean_profile: TimeProfile,
    /// Sums of the VLA plugin's own counters over the episodes.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub vla_counters: BTreeMap<String, u64>,
    /// With a `[real_world]`: the search world's verdicts beside the real world's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelSummary>,
}

/// How the search world's verdicts on the executed plans held in the real world.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ModelSummary {
    /// Episodes the search world counted as successes, and their share.
    pub successes: usize,
    pub success_rate: f64,
    /// Of those, the ones that succeeded in the real world too.
    pub transferred: usize,
    /// `transferred / successes`: the transfer rate.
    pub transfer_rate: Option<f64>,
    /// Episodes whose real outcome the model did not predict (either way).
    pub disagreements: usize,
}

#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Summary {
    /// Per mode, over every variant.
    pub modes: BTreeMap<String, ModeSummary>,
    /// Per sweep variant, per mode (absent without a sweep).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub variants: BTreeMap<String, VariantSummary>,
}

#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct VariantSummary {
    pub modes: BTreeMap<String, ModeSummary>,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn summarize_mode<'a>(records: impl Iterator<Item = &'a EpisodeRecord>) -> ModeSummary {
    let (errored, records): (Vec<&EpisodeRecord>, Vec<&EpisodeRecord>) = records.partition(|r| r.error.is_some());
    let n = records.len();
    let successes: Vec<&&EpisodeRecord> = records.iter().filter(|r| r.outcome.success).collect();
    let mean = |f: &dyn Fn(&EpisodeRecord) -> f64| {
        if n == 0 {
            0.0
        } else {
            records.iter().map(|r| f(r)).sum::<f64>() / n as f64
        }
    };
    ModeSummary {
        episodes: n,
        errors: errored.len(),
        successes: successes.len(),
        success_rate: if n == 0 { 0.0 } else { successes.len() as f64 / n as f64 },
        mean_runtime_s_success: (!successes.is_empty())
            .then(|| successes.iter().map(|r| r.outcome.wall_time_s).sum::<f64>() / successes.len() as f64),
        mean_steps: mean(&|r| r.outcome.steps as f64),
        mean_vla_calls: mean(&|r| r.outcome.vla_calls as f64),
        mean_vla_chunks: mean(&|r| r.outcome.vla_chunks as f64),
        mean_vla_computed: mean(&|r| (r.outcome.vla_chunks - r.outcome.vla_cache_hits) as f64),
        mean_search_time_s: mean(&|r| r.outcome.search_time_s),
        mean_profile: TimeProfile {
            world_s: mean(&|r| r.outcome.profile.world_s),
            world_step_s: mean(&|r| r.outcome.profile.world_step_s),
            observe_s: mean(&|r| r.outcome.profile.observe_s),
            vla_s: mean(&|r| r.outcome.profile.vla_s),
            vla_wait_s: mean(&|r| r.outcome.profile.vla_wait_s),
            search_core_s: mean(&|r| r.outcome.profile.search_core_s),
            vla_batch_sizes: records
                .iter()
                .fold(BTreeMap::new(), |mut sums, r| {
                    for (size, calls) in &r.outcome.profile.vla_batch_sizes {
                        *sums.entry(*size).or_insert(0) += calls;
                    }
                    sums
                })
                .into_iter()
                .collect(),
        },
        vla_counters: records.iter().fold(BTreeMap::new(), |mut sums, r| {
            for (name, value) in &r.outcome.vla_counters {
                *sums.entry(name.clone()).or_insert(0) += value;
            }
            sums
        }),
        model: summarize_model(&records),
    }
}

fn summarize_model(records: &[&EpisodeRecord]) -> Option<ModelSummary> {
    let verdicts: Vec<(bool, bool)> =
        records.iter().filter_map(|r| r.outcome.model_success.map(|m| (m, r.outcome.success))).collect();
    if verdicts.is_empty() {
        return None;
    }
    let successes = verdicts.iter().filter(|(model, _)| *model).count();
    let transferred = verdicts.iter().filter(|(model, real)| *model && *real).count();
    Some(ModelSummary {
        successes,
        success_rate: successes as f64 / verdicts.len() as f64,
        transferred,
        transfer_rate: (successes > 0).then(|| transferred as f64 / successes as f64),
        disagreements: verdicts.iter().filter(|(model, real)| model != real).count(),
    })
}

fn by_mode(records: &[&EpisodeRecord]) -> BTreeMap<String, ModeSummary> {
    let mut modes: Vec<&str> = records.iter().map(|r| r.mode.as_str()).collect();
    modes.sort();
    modes.dedup();
    modes
        .into_iter()
        .map(|m| (m.to_string(), summarize_mode(records.iter().copied().filter(|r| r.mode == m))))
        .collect()
}

pub fn summarize(records: &[EpisodeRecord], swept: bool) -> Summary {
    let all: Vec<&EpisodeRecord> = records.iter().collect();
    let mut summary = Summary { modes: by_mode(&all), variants: BTreeMap::new() };
    if swept {
        let mut names: Vec<&str> = records.iter().map(|r| r.variant.as_str()).collect();
        names.dedup();
        names.sort();
        names.dedup();
        for name in names {
            let of_variant: Vec<&EpisodeRecord> = all.iter().copied().filter(|r| r.variant == name).collect();
            summary.variants.insert(name.to_string(), VariantSummary { modes: by_mode(&of_variant) });
        }
    }
    summary
}

/// The summary as text: a table in the shape of the paper's Table I, then
/// where the time of a mean episode went.
pub fn table(summary: &Summary) -> String {
    let blocks = blocks_of(summary);
    let header = |cells: &[&str]| cells.iter().map(|c| c.to_string()).collect::<Vec<_>>();
    let mut results = vec![header(&[
        "variant",
        "mode",
        "episodes",
        "success",
        "runtime (s, successes)",
        "VLA chunks (computed)",
        "VLA batch",
    ])];
    let mut times = vec![header(&["variant", "mode", "wall", "world", "(step", "observe)", "VLA", "VLA wait", "core"])];
    for (variant, modes) in &blocks {
        // VLA-only first, as the paper lists the baseline before VLAPS.
        let mut ordered: Vec<(&String, &ModeSummary)> = modes.iter().collect();
        ordered.sort_by_key(|(m, _)| *m != "vla_only");
        for (mode, s) in ordered {
            let p = &s.mean_profile;
            results.push(vec![
                variant.to_string(),
                mode.clone(),
                if s.errors == 0 { s.episodes.to_string() } else { format!("{} (+{} errors)", s.episodes, s.errors) },
                format!("{:.1}% ({}/{})", 100.0 * s.success_rate, s.successes, s.episodes),
                s.mean_runtime_s_success.map_or("-".into(), |t| format!("{t:.2}")),
                format!("{:.1} ({:.1})", s.mean_vla_chunks, s.mean_vla_computed),
                mean_batch(&p.vla_batch_sizes).map_or("-".into(), |b| format!("{b:.1}")),
            ]);
            let wall = p.world_s + p.vla_s + p.search_core_s;
            let cells = [wall, p.world_s, p.world_step_s, p.observe_s, p.vla_s, p.vla_wait_s, p.search_core_s];
            times.push(
                [variant.to_string(), mode.clone()].into_iter().chain(cells.iter().map(|t| seconds(*t))).collect(),
            );
        }
    }
    let mut text = format!(
        "{}\nTime per episode (means; step and observe are thread time over all world copies):\n{}",
        render(&results),
        render(&times)
    );
    let mut models = vec![header(&[
        "variant",
        "mode",
        "real world",
        "search world",
        "transfer (model successes that held)",
        "disagreements",
    ])];
    for (variant, modes) in &blocks {
        for (mode, s) in modes.iter() {
            if let Some(m) = &s.model {
                models.push(vec![
                    variant.to_string(),
                    mode.clone(),
                    format!("{:.1}% ({}/{})", 100.0 * s.success_rate, s.successes, s.episodes),
                    format!("{:.1}% ({}/{})", 100.0 * m.success_rate, m.successes, s.episodes),
                    m.transfer_rate
                        .map_or("-".into(), |t| format!("{:.1}% ({}/{})", 100.0 * t, m.transferred, m.successes)),
                    m.disagreements.to_string(),
                ]);
            }
        }
    }
    if models.len() > 1 {
        text.push_str(&format!(
            "\nThe real world against the search world's verdicts on the same executed actions:\n{}",
            render(&models)
        ));
    }
    text
}

fn blocks_of(summary: &Summary) -> Vec<(&str, &BTreeMap<String, ModeSummary>)> {
    if summary.variants.is_empty() {
        vec![("-", &summary.modes)]
    } else {
        summary.variants.iter().map(|(name, v)| (name.as_str(), &v.modes)).collect()
    }
}

/// A duration with its unit, 3 or 4 digits: "12.34 s", "5.2 ms", "310 us".
pub fn seconds(t: f64) -> String {
    if t >= 1.0 {
        format!("{t:.2} s")
    } else if t >= 1e-3 {
        format!("{:.1} ms", t * 1e3)
    } else {
        format!("{:.0} us", t * 1e6)
    }
}

/// Items per VLA call, over calls.
fn mean_batch(sizes: &[(usize, u64)]) -> Option<f64> {
    let calls: u64 = sizes.iter().map(|(_, c)| c).sum();
    (calls > 0).then(|| sizes.iter().map(|(s, c)| (*s as u64 * c) as f64).sum::<f64>() / calls as f64)
}

/// Left-aligned columns under a dashed rule.
pub fn render(rows: &[Vec<String>]) -> String {
    let widths: Vec<usize> =
        (0..rows[0].len()).map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0)).collect();
    let mut out = String::new();
    for (i, row) in rows.iter().enumerate() {
        let cells: Vec<String> = row.iter().zip(&widths).map(|(cell, w)| format!("{cell:<w$}")).collect();
        out.push_str(cells.join("  ").trim_end());
        out.push('\n');
        if i == 0 {
            out.push_str(&widths.iter().map(|w| "-".repeat(*w)).collect::<Vec<_>>().join("  "));
            out.push('\n');
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use vlaps_search::EpisodeOutcome;

    use super::*;

    fn record(variant: &str, mode: &str, success: bool, wall: f64) -> EpisodeRecord {
        let outcome = EpisodeOutcome {
            success,
            wall_time_s: wall,
            vla_calls: 4,
            profile: TimeProfile {
                world_s: wall / 2.0,
                world_step_s: wall / 2.0,
                observe_s: 0.0,
                vla_s: wall / 4.0,
                search_core_s: wall / 4.0,
                vla_batch_sizes: vec![(1, 3), (4, 1)],
                ..Default::default()
            },
            ..Default::default()
        };
        EpisodeRecord::for_test("", variant, mode, outcome)
    }

    #[test]
    fn success_rate_and_runtime_over_successes_only() {
        let records = [
            record("", "vlaps", true, 2.0),
            record("", "vlaps", true, 4.0),
            record("", "vlaps", false, 100.0),
            record("", "vla_only", false, 1.0),
        ];
        let summary = summarize(&records, false);
        let vlaps = &summary.modes["vlaps"];
        assert_eq!((vlaps.episodes, vlaps.successes), (3, 2));
        assert!((vlaps.success_rate - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(vlaps.mean_runtime_s_success, Some(3.0));
        assert_eq!(summary.modes["vla_only"].mean_runtime_s_success, None);
        assert!(summary.variants.is_empty());
        let text = table(&summary);
        assert!(text.contains("66.7% (2/3)") && text.contains("3.00"), "{text}");
        assert!(text.find("vla_only").unwrap() < text.find("vlaps").unwrap());
        // 12 calls of 21 items in all; a mean episode of (2 + 4 + 100) / 3 s, half of it in the world.
        assert!(text.lines().any(|l| l.starts_with("-        vlaps") && l.ends_with("1.8")), "{text}");
        let times = text.lines().find(|l| l.starts_with("-") && l.contains("35.33")).expect("a time row for vlaps");
        assert_eq!(
            times.split_whitespace().collect::<Vec<_>>()[2..8],
            ["35.33", "s", "17.67", "s", "17.67", "s"],
            "{text}"
        );
        assert_eq!(vlaps.mean_profile.vla_batch_sizes, vec![(1, 9), (4, 3)]);
        assert!((vlaps.mean_profile.world_step_s - (1.0 + 2.0 + 50.0) / 3.0).abs() < 1e-12);
    }

    #[test]
    fn errored_episodes_are_counted_apart_from_results() {
        let mut errored = record("", "vlaps", false, 1.0);
        errored.error = Some("plugin panicked".into());
        let summary = summarize(&[record("", "vlaps", true, 2.0), errored], false);
        let vlaps = &summary.modes["vlaps"];
        assert_eq!((vlaps.episodes, vlaps.successes, vlaps.errors), (1, 1, 1));
        assert_eq!(vlaps.success_rate, 1.0);
        assert!(table(&summary).contains("1 errors"), "{}", table(&summary));
    }

    #[test]
    fn sweeps_get_one_block_per_variant() {
        let records = [record("a=1", "vlaps", true, 1.0), record("a=2", "vlaps", false, 1.0)];
        let summary = summarize(&records, true);
        assert_eq!(summary.variants.len(), 2);
        assert_eq!(summary.variants["a=1"].modes["vlaps"].successes, 1);
        assert_eq!(summary.modes["vlaps"].episodes, 2);
    }
}
