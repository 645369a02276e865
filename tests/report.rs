//! `vlaps-host report` on real runs of the toy experiment: the page holds the
//! figures and the numbers of the runs' own summaries.

mod common;
use std::path::{Path, PathBuf};

use common::{host, scratch, summary};

fn toy_run(name: &str, sets: &[&str]) -> PathBuf {
    let out = scratch(name).join("run");
    let sets: Vec<&str> =
        ["experiment.init_states=\"0..6\"", "search.iterations=20"].into_iter().chain(sets.iter().copied()).collect();
    let output = common::toy_run(&out, &[], &sets);
    assert_eq!(output.code, 0, "{}", output.stderr);
    out
}

fn report(runs: &[&Path], out: &Path) -> String {
    let mut args = vec!["report".to_string()];
    args.extend(runs.iter().map(|r| r.display().to_string()));
    args.extend(["--out".to_string(), out.display().to_string()]);
    let output = host(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(output.code, 0, "{}", output.stderr);
    std::fs::read_to_string(out.join("index.html")).unwrap()
}

/// The texts of an SVG figure (captions, tick labels, legend).
fn svg_texts(svg: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(svg).unwrap();
    text.split("</text>").filter_map(|t| t.rsplit_once('>')).map(|(_, label)| label.trim().to_string()).collect()
}

/// The results row of `mode` as the page shows it, from summary.json's numbers.
fn expected_cells(mode: &serde_json::Value) -> Vec<String> {
    let (successes, n) = (mode["successes"].as_u64().unwrap(), mode["episodes"].as_u64().unwrap());
    vec![
        format!("<td>{n}</td>"),
        format!("{:.1}% ({successes}/{n})", 100.0 * mode["success_rate"].as_f64().unwrap()),
        format!(
            "{:.1} ({:.1})",
            mode["mean_vla_chunks"].as_f64().unwrap(),
            mode["mean_vla_computed"].as_f64().unwrap()
        ),
    ]
}

#[test]
fn a_report_of_one_run_shows_its_summary_and_figures() {
    let run = toy_run("report-one", &[]);
    let out = run.parent().unwrap().join("report");
    let page = report(&[&run], &out);
    for figure in ["success", "runtime", "work", "effort"] {
        let svg = std::fs::read_to_string(out.join(format!("{figure}.svg"))).unwrap();
        assert!(svg.contains("<svg") && svg.contains("</svg>"), "{figure}.svg");
        assert!(page.contains(&format!("<figure id=\"{figure}\">")), "{figure} is not on the page");
    }
    // Two modes, told apart by the legend.
    let labels = svg_texts(&out.join("success.svg"));
    assert!(labels.contains(&"vla_only".to_string()) && labels.contains(&"vlaps".to_string()), "{labels:?}");
    // One run: nothing to sweep over.
    assert!(!out.join("sweep.svg").exists());
    let labels = svg_texts(&out.join("effort.svg"));
    assert!(labels.contains(&"vla_only".to_string()) && labels.contains(&"vlaps".to_string()), "{labels:?}");
    assert!(labels.contains(&"episode.max_sim_steps (log scale)".to_string()), "{labels:?}");
    let summary = summary(&run);
    for mode in ["vla_only", "vlaps"] {
        for cell in expected_cells(&summary["modes"][mode]) {
            assert!(page.contains(&cell), "{mode}: `{cell}` is not on the page");
        }
    }
    // Self-contained: nothing is fetched when the page is opened.
    for remote in ["src=\"http", "href=\"http", "<script src", "<link"] {
        assert!(!page.contains(remote), "the page refers to `{remote}`");
    }
    // Provenance: the git revision and every plugin's version.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert!(page.contains(info["git_revision"].as_str().unwrap()));
    assert!(page.contains("vlaps-plugin-toy-world"));
    // Per task: the toy experiment's two tasks.
    assert!(page.contains("<td>corridor</td>") && page.contains("<td>pit</td>"));
}

#[test]
fn runs_side_by_side_and_a_sweep_are_drawn_against_each_other() {
    let weak = toy_run("report-weak", &["search.iterations=5"]);
    let strong = toy_run("report-strong", &[]);
    let out = weak.parent().unwrap().join("report");
    let page = report(&[&weak, &strong], &out);
    assert!(out.join("sweep.svg").exists());
    for run in [&weak, &strong] {
        for cell in expected_cells(&summary(run)["modes"]["vlaps"]) {
            assert!(page.contains(&cell), "`{cell}` is not on the page");
        }
    }
    // A sweep inside one run: one group per variant.
    let swept = toy_run("report-sweep", &["sweep.\"search.iterations\"=[5, 20]"]);
    let out = swept.parent().unwrap().join("report");
    let page = report(&[&swept], &out);
    let variants = summary(&swept)["variants"].as_object().unwrap().clone();
    assert_eq!(variants.len(), 2);
    for (name, v) in &variants {
        assert!(page.contains(&format!("run / {name}")), "variant {name} is not on the page");
        for cell in expected_cells(&v["modes"]["vlaps"]) {
            assert!(page.contains(&cell), "{name}: `{cell}` is not on the page");
        }
    }
    assert!(out.join("sweep.svg").exists());
    // In the sweep's order, not the names' (which would put 20 before 5).
    let at = |name: &str| page.find(&format!("run / search.iterations={name}")).unwrap();
    assert!(at("5") < at("20"));
    // The figures label each variant by its value alone: one key varies.
    let labels = svg_texts(&out.join("success.svg"));
    assert!(labels.contains(&"20".to_string()) && labels.contains(&"5".to_string()), "{labels:?}");
    assert!(!labels.iter().any(|l| l.contains("search.iterations")), "{labels:?}");
}

#[test]
fn ablations_are_labelled_by_name_and_drawn_as_categories() {
    let run = toy_run(
        "report-ablations",
        &[
            "ablations.k2={ \"search.candidates\" = 2 }",
            "experiment.modes=[\"vlaps\"]",
            "sweep.\"search.iterations\"=[20]",
        ],
    );
    let out = run.parent().unwrap().join("report");
    // A sweep figure left by an earlier report in the same place.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("sweep.svg"), "<svg></svg>").unwrap();
    let page = report(&[&run], &out);
    assert!(page.contains("run / ablation=k2, search.iterations=20"));
    // The part every variant shares (the one sweep point) is left off the labels.
    let labels = svg_texts(&out.join("success.svg"));
    assert!(labels.contains(&"base".to_string()) && labels.contains(&"k2".to_string()), "{labels:?}");
    assert!(!labels.iter().any(|l| l.contains("ablation=") || l.contains("search.iterations")), "{labels:?}");
    // One mode: no legend to cover the bars.
    assert!(!labels.contains(&"vlaps".to_string()), "{labels:?}");
    // No line joins base to k2: ablations have no order.
    assert!(!out.join("sweep.svg").exists());
    assert!(!page.contains("sweep.svg"));
}

#[test]
fn a_directory_that_is_no_run_is_a_clear_error() {
    let dir = scratch("report-not-a-run");
    let output = host(&["report", dir.to_str().unwrap()]);
    assert_eq!(output.code, 2);
    assert!(output.stderr.contains(dir.to_str().unwrap()) && output.stderr.contains("run.json"), "{}", output.stderr);
    let output = host(&["report"]);
    assert_eq!(output.code, 2);
    assert!(output.stderr.contains("at least one run directory"), "{}", output.stderr);
}

#[test]
fn dumped_trees_are_what_the_run_executed_and_the_page_embeds_them() {
    let run = toy_run(
        "report-trees",
        &["search.dump_trees=\"first\"", "experiment.save_actions=true", "experiment.modes=[\"vlaps\"]"],
    );
    let records = common::records(&run);
    let mut dumped = 0;
    for record in &records {
        let files = record["tree_files"].as_array().expect("every VLAPS episode dumps its first decision");
        assert_eq!(files.len(), 1);
        let dump: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join(files[0].as_str().unwrap())).unwrap()).unwrap();
        assert_eq!(
            (&dump["episode"], dump["decision"].as_u64(), dump["step"].as_u64()),
            (&record["key"], Some(0), Some(0))
        );
        // The tree as the search core defines it, and no larger than the episode's trees.
        let tree: vlaps_search::TreeDump = serde_json::from_value(dump["tree"].clone()).unwrap();
        assert!(tree.nodes.len() as u64 <= record["nodes"].as_u64().unwrap());
        // The first decision's executed path (the solution, or the chosen root
        // chunk) is how the episode's saved actions begin.
        let path = tree.solution.as_ref().or(tree.executed.as_ref()).expect("a decision executes something");
        let planned: Vec<f64> =
            path[1..].iter().flat_map(|&id| tree.nodes[id].edge_actions.iter().map(|&x| x as f64)).collect();
        let executed = vlaps_npy::read(&run.join(record["actions_file"].as_str().unwrap())).unwrap().data;
        let n = planned.len().min(executed.len());
        assert!(n > 0);
        assert_eq!(planned[..n], executed[..n], "{}", record["key"]);
        if tree.solution.is_some() {
            assert!(tree.nodes[*path.last().unwrap()].success);
        }
        dumped += 1;
    }
    assert!(dumped >= 6);
    let out = run.parent().unwrap().join("report");
    let page = report(&[&run], &out);
    assert!(page.contains("<div id=\"tree-viewer\">"));
    // Every tree fits under the page's limit here, each as parseable JSON.
    let embedded: Vec<serde_json::Value> = page
        .split("<script type=\"application/json\" class=\"tree-data\">")
        .skip(1)
        .map(|s| serde_json::from_str(s.split("</script>").next().unwrap()).unwrap())
        .collect();
    assert_eq!(embedded.len(), dumped.min(12));
    // Failed episodes first, each part in episode order, whichever worker finished first.
    let mut expected: Vec<&serde_json::Value> = records.iter().collect();
    expected.sort_by_key(|r| (r["success"] == true, r["task"].to_string(), r["init_state"].as_u64()));
    let expected: Vec<&serde_json::Value> = expected.iter().take(12).map(|r| &r["key"]).collect();
    assert_eq!(embedded.iter().map(|d| &d["episode"]).collect::<Vec<_>>(), expected);
}

#[test]
fn a_run_without_search_has_no_effort_figure() {
    let run = toy_run("report-alone", &["experiment.modes=[\"vla_only\"]"]);
    let out = run.parent().unwrap().join("report");
    // One left by an earlier report in the same place.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("effort.svg"), "<svg></svg>").unwrap();
    let page = report(&[&run], &out);
    assert!(!out.join("effort.svg").exists());
    assert!(!page.contains("effort.svg"));
}

#[test]
fn a_run_whose_policy_finished_spent_budgets_has_no_effort_figure() {
    let budget = |on_spent: &str| {
        let set = format!("episode.on_budget_spent=\"{on_spent}\"");
        let run = toy_run(&format!("report-budget-{on_spent}"), &["episode.max_sim_steps=60", &set]);
        let out = run.parent().unwrap().join("report");
        report(&[&run], &out);
        out.join("effort.svg").exists()
    };
    // Whatever those searches simulated, the policy may have finished the episode.
    assert!(!budget("follow_policy"));
    // A budget that fails the episode leaves the success under smaller ones as it was.
    assert!(budget("fail"));
}
