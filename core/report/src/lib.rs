//! `vlaps-report`: one self-contained HTML page (figures inline, nothing
//! fetched when it is opened) from one or more vlaps-host run directories,
//! with the figures also written as SVG files beside it.
//!
//! Rates and means come from the summary the host computes from a run's
//! `episodes.jsonl` (what it writes as `summary.json`); distributions and
//! per-task counts from the episodes themselves.

mod figures;
mod runs;
pub mod stats;

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use base64::Engine as _;
use serde_json::Value;

pub use runs::{DumpedTree, Group, Run, Summarize};
use stats::{five_numbers, wilson};

/// What `write` wrote.
#[derive(Debug)]
pub struct Written {
    pub page: PathBuf,
    pub figures: Vec<PathBuf>,
}

/// Writes `out/index.html` and `out/<figure>.svg` for `runs`.
pub fn write(runs: &[Run], out: &Path) -> Result<Written> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create the report directory", out.display()))?;
    let groups: Vec<Group<'_>> = runs.iter().flat_map(Run::groups).collect();
    let mut figures: Vec<(&str, &str, String)> = vec![
        ("success", "Success rate", figures::success_rates(&groups)?),
        ("runtime", "Runtime per success", figures::runtimes(&groups)?),
        ("work", "VLA and simulator work", figures::work(&groups)?),
    ];
    let optional = [
        ("effort", "Success against search effort", figures::effort(&groups)?),
        ("sweep", "Against the runs or variants", figures::sweep(&groups)?),
    ];
    for (name, title, figure) in optional {
        match figure {
            Some(svg) => figures.push((name, title, svg)),
            // A report written here before may have had one.
            None => match std::fs::remove_file(out.join(format!("{name}.svg"))) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(e).with_context(|| format!("{}: cannot remove the old {name} figure", out.display()))
                }
                _ => {}
            },
        }
    }
    let mut files = Vec::new();
    for (name, _, svg) in &figures {
        let path = out.join(format!("{name}.svg"));
        std::fs::write(&path, svg).with_context(|| format!("{}: cannot write it", path.display()))?;
        files.push(path);
    }
    let mut trees = Vec::new();
    for run in runs {
        trees.extend(run.trees()?);
    }
    let videos = videos(runs)?;
    let page = out.join("index.html");
    std::fs::write(&page, html(runs, &groups, &figures, videos.as_deref(), &trees))
        .with_context(|| format!("{}: cannot write it", page.display()))?;
    Ok(Written { page, figures: files })
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn percent(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

fn seconds(x: Option<f64>) -> String {
    x.map_or("-".into(), |s| format!("{s:.2}"))
}

fn table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut t = String::from("<table>\n<tr>");
    for h in header {
        let _ = write!(t, "<th>{}</th>", escape(h));
    }
    t.push_str("</tr>\n");
    for row in rows {
        t.push_str("<tr>");
        for cell in row {
            let _ = write!(t, "<td>{}</td>", escape(cell));
        }
        t.push_str("</tr>\n");
    }
    t.push_str("</table>\n");
    t
}

fn provenance(runs: &[Run]) -> String {
    let rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            let text = |v: &Value| v.as_str().unwrap_or("-").to_string();
            let plugins: BTreeSet<String> = r.info["variants"]
                .as_array()
                .into_iter()
                .flatten()
                .flat_map(|v| v["plugins"].as_array().into_iter().flatten())
                .map(|p| {
                    format!(
                        "{} {} ({})",
                        text(&p["name"]),
                        text(&p["version"]),
                        &text(&p["sha256"])[..12.min(text(&p["sha256"]).len())]
                    )
                })
                .collect();
            vec![
                r.label.clone(),
                r.dir.display().to_string(),
                text(&r.info["git_revision"]),
                format!(
                    "vlaps-host {}, plugin API {}",
                    text(&r.info["vlaps_host_version"]),
                    text(&r.info["plugin_api_version"])
                ),
                text(&r.info["experiment_fingerprint"]),
                plugins.into_iter().collect::<Vec<_>>().join("; "),
            ]
        })
        .collect();
    table(
        &["run", "directory", "git revision", "versions", "experiment fingerprint", "plugins (version, SHA-256)"],
        &rows,
    )
}

fn results(groups: &[Group<'_>]) -> String {
    let rows: Vec<Vec<String>> = groups
        .iter()
        .map(|g| {
            let (successes, n) = (g.count("successes"), g.count("episodes"));
            let interval =
                wilson(successes, n).map_or("-".into(), |(l, h)| format!("[{}, {}]", percent(l), percent(h)));
            let median = five_numbers(&g.success_runtimes()).map(|f| f[2]);
            vec![
                g.name(),
                g.mode.to_string(),
                n.to_string(),
                format!("{} ({successes}/{n})", percent(g.mean("success_rate").unwrap_or(0.0))),
                interval,
                seconds(g.mean("mean_runtime_s_success")),
                seconds(median),
                format!("{:.1}", g.mean("mean_steps").unwrap_or(0.0)),
                format!(
                    "{:.1} ({:.1})",
                    g.mean("mean_vla_chunks").unwrap_or(0.0),
                    g.mean("mean_vla_computed").unwrap_or(0.0)
                ),
                format!("{:.0}", g.episode_means("sim_steps").unwrap_or(0.0)),
            ]
        })
        .collect();
    table(
        &[
            "run / variant",
            "mode",
            "N",
            "success",
            "95% Wilson interval",
            "mean runtime per success (s)",
            "median (s)",
            "steps",
            "VLA chunks (computed)",
            "simulated steps",
        ],
        &rows,
    )
}

fn per_task(groups: &[Group<'_>]) -> String {
    let counts: Vec<_> = groups.iter().map(Group::per_task).collect();
    let tasks: BTreeSet<&String> = counts.iter().flat_map(|c| c.keys()).collect();
    let header: Vec<String> = std::iter::once("task".to_string())
        .chain(groups.iter().zip(figures::slot_labels(groups)).map(|(g, label)| format!("{label} {}", g.mode)))
        .collect();
    let rows: Vec<Vec<String>> = tasks
        .iter()
        .map(|task| {
            std::iter::once(task.to_string())
                .chain(counts.iter().map(|c| c.get(*task).map_or("-".into(), |(s, n)| format!("{s}/{n}"))))
                .collect()
        })
        .collect();
    table(&header.iter().map(String::as_str).collect::<Vec<_>>(), &rows)
}

fn time_profile(groups: &[Group<'_>]) -> Option<String> {
    const PARTS: [(&str, &str); 6] = [
        ("world_s", "world"),
        ("world_step_s", "(step"),
        ("observe_s", "observe)"),
        ("vla_s", "VLA"),
        ("vla_wait_s", "VLA wait"),
        ("search_core_s", "search core"),
    ];
    let with_profile: Vec<&Group<'_>> = groups.iter().filter(|g| g.summary["mean_profile"].is_object()).collect();
    if with_profile.is_empty() {
        return None;
    }
    let rows: Vec<Vec<String>> = with_profile
        .iter()
        .map(|g| {
            [g.name(), g.mode.to_string()]
                .into_iter()
                .chain(PARTS.iter().map(|(key, _)| seconds(g.summary["mean_profile"][key].as_f64())))
                .collect()
        })
        .collect();
    let header: Vec<&str> = ["run / variant", "mode"].into_iter().chain(PARTS.iter().map(|(_, name)| *name)).collect();
    Some(table(&header, &rows))
}

const STYLE: &str = "body{font-family:sans-serif;margin:2em;max-width:1500px;color:#222}\
table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}\
th{background:#f2f2f2}td:first-child,th:first-child{text-align:left}figure{margin:1em 0}\
figcaption{font-size:90%;color:#555}.note{color:#555;font-size:90%}\
#tree-view ul{list-style:none;padding-left:1.4em;margin:0}#tree-view>ul{padding-left:0}\
.tree-node{font-family:monospace;font-size:85%;white-space:nowrap;line-height:1.7}\
.tree-toggle{width:1.8em;margin-right:4px;font-family:monospace}.tree-toggle:disabled{visibility:hidden}.tree-label{padding:1px 4px;cursor:pointer;border:2px solid transparent}\
.on-executed .tree-label{border-color:#1f5fbf}.on-solution .tree-label{border-color:#1a9a3a;font-weight:bold}\
.videos{display:flex;flex-wrap:wrap;gap:1em}.videos video{width:256px}#tree-details{background:#f7f7f7;padding:6px;font-size:85%;max-height:16em;overflow:auto}";

/// Videos embedded in the page, failed episodes' first.
const MAX_VIDEOS: usize = 8;

fn videos(runs: &[Run]) -> Result<Option<String>> {
    let filmed: Vec<(&Run, &Value)> = runs
        .iter()
        .flat_map(|r| r.episodes.iter().map(move |e| (r, e)))
        .filter(|(_, e)| e["video_file"].is_string())
        .collect();
    if filmed.is_empty() {
        return Ok(None);
    }
    let mut chosen: Vec<&(&Run, &Value)> = filmed
        .iter()
        .filter(|(_, e)| e["success"] != true)
        .chain(filmed.iter().filter(|(_, e)| e["success"] == true))
        .collect();
    chosen.truncate(MAX_VIDEOS);
    let mut html = format!(
        "<h2>Episode videos</h2>\n<p class=\"note\">{} of the {} filmed episodes (experiment.videos), failures first; \
         each is the executed episode, one frame per control step.</p>\n<div class=\"videos\">\n",
        chosen.len(),
        filmed.len()
    );
    for (run, episode) in chosen {
        let file = episode["video_file"].as_str().expect("filtered on it");
        let path = run.dir.join(file);
        let bytes =
            std::fs::read(&path).with_context(|| format!("{}: cannot read the episode's video", path.display()))?;
        let outcome = if episode["success"] == true {
            "success".to_string()
        } else {
            episode["failure"].as_str().unwrap_or("failure").to_string()
        };
        let _ = writeln!(
            html,
            "<figure><video controls muted loop preload=\"metadata\" src=\"data:video/mp4;base64,{}\"></video>\
             <figcaption>{} {}: {}, {} steps ({file})</figcaption></figure>",
            base64::engine::general_purpose::STANDARD.encode(&bytes),
            escape(&run.label),
            escape(episode["key"].as_str().unwrap_or("?")),
            escape(&outcome),
            episode["steps"]
        );
    }
    html.push_str("</div>\n");
    Ok(Some(html))
}

/// Trees embedded in the page, failed episodes' first: each can be megabytes.
const MAX_TREES: usize = 12;

const VIEWER: &str = include_str!("tree.js");

fn tree_viewer(trees: &[DumpedTree]) -> String {
    let mut chosen: Vec<&DumpedTree> =
        trees.iter().filter(|t| !t.episode_success).chain(trees.iter().filter(|t| t.episode_success)).collect();
    chosen.truncate(MAX_TREES);
    let mut html = format!(
        "<h2>Search trees</h2>\n<p class=\"note\">{} of the {} dumped trees (search.dump_trees), those of failed episodes first; \
         the others are in the runs' trees/ directories. The executed path is outlined in blue, a solution in green; \
         children are ordered by visits.</p>\n<div id=\"tree-viewer\">\n<p><select id=\"tree-pick\"></select> colour by \
         <select id=\"tree-colour\"><option value=\"visits\">visits</option><option value=\"value\">mean value</option></select> \
         <button id=\"tree-expand\">open one level more</button> <button id=\"tree-collapse\">back to the paths</button></p>\n\
         <div id=\"tree-view\"></div>\n<pre id=\"tree-details\"></pre>\n</div>\n",
        chosen.len(),
        trees.len()
    );
    for tree in chosen {
        // `</` would end the script element early.
        let json = tree.dump.to_string().replace("</", "<\\/");
        let _ = writeln!(html, "<script type=\"application/json\" class=\"tree-data\">{json}</script>");
    }
    let _ = writeln!(html, "<script>\n{VIEWER}</script>");
    html
}

fn html(
    runs: &[Run],
    groups: &[Group<'_>],
    figures: &[(&str, &str, String)],
    videos: Option<&str>,
    trees: &[DumpedTree],
) -> String {
    let mut page = format!("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>vlaps report</title>\n<style>{STYLE}</style>\n</head>\n<body>\n");
    let names: Vec<&str> = runs.iter().map(|r| r.label.as_str()).collect();
    let _ = writeln!(page, "<h1>vlaps report: {}</h1>", escape(&names.join(", ")));
    page.push_str(
        "<p class=\"note\">N is the number of episodes with a result (tasks x initial states x seeds); rates and \
         means are the runs' summaries (summary.json); intervals are 95% Wilson score intervals.</p>\n<h2>Results</h2>\n",
    );
    page.push_str(&results(groups));
    for (name, title, svg) in figures {
        let svg = svg.trim_start_matches(|c| c != '<');
        let svg = svg.strip_prefix("<?xml").map_or(svg, |rest| rest.split_once("?>").map_or(rest, |(_, s)| s));
        let _ = write!(
            page,
            "<figure id=\"{name}\">\n{svg}\n<figcaption>{} ({name}.svg)</figcaption>\n</figure>\n",
            escape(title)
        );
    }
    page.push_str("<h2>Per task</h2>\n");
    page.push_str(&per_task(groups));
    if let Some(profile) = time_profile(groups) {
        page.push_str("<h2>Where the time of a mean episode went (s)</h2>\n");
        page.push_str(&profile);
    }
    if let Some(videos) = videos {
        page.push_str(videos);
    }
    if !trees.is_empty() {
        page.push_str(&tree_viewer(trees));
    }
    page.push_str("<h2>Provenance</h2>\n");
    page.push_str(&provenance(runs));
    page.push_str("</body>\n</html>\n");
    page
}
