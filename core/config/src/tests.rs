use std::path::PathBuf;

use super::*;
use vlaps_search::LeafValue;

struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("vlaps-config-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Dir(dir)
    }

    fn file(&self, name: &str, text: &str) -> PathBuf {
        let path = self.0.join(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, text).unwrap();
        path
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

const MINIMAL: &str = r#"
[world]
plugin = "toy-world"
[vla]
plugin = "toy-vla"
[distance]
plugin = "euclidean"
[selection]
plugin = "puct-prior"
[library]
path = "lib.npy"
"#;

#[test]
fn defaults_are_the_papers() {
    let dir = Dir::new("defaults");
    let path = dir.file("exp.toml", MINIMAL);
    let experiment = load(&path, &[]).unwrap();
    assert_eq!(experiment.variants.len(), 1);
    let config = &experiment.variants[0].config;
    assert_eq!(config.search, SearchSettings::default());
    assert_eq!(config.search.iterations, 300);
    assert_eq!(config.search.candidates, 10);
    assert_eq!(config.search.alpha_beta, 10.0);
    assert_eq!(config.search.alpha_psi, 5.0);
    assert_eq!(config.episode.time_limit, Some(std::time::Duration::from_secs(600)));
    assert_eq!(config.modes, vec![Mode::Vlaps, Mode::VlaOnly]);
    assert_eq!(config.name, "exp");
    assert_eq!(config.library.as_ref().unwrap().path, dir.0.join("lib.npy"));
}

#[test]
fn malformed_toml_names_file_and_line() {
    let dir = Dir::new("syntax");
    let path = dir.file("bad.toml", "[search]\niterations = = 3\n");
    let err = load(&path, &[]).unwrap_err();
    assert_eq!(err.kind, ErrorKind::Syntax);
    let text = err.to_string();
    assert!(text.contains("bad.toml") && text.contains("line 2"), "{text}");
}

#[test]
fn unknown_key_names_file_line_and_expected_keys() {
    let dir = Dir::new("unknown");
    let path = dir.file("exp.toml", &format!("{MINIMAL}[search]\niterations = 5\nalpha_bta = 3.0\n"));
    let err = load(&path, &[]).unwrap_err();
    assert_eq!(err.kind, ErrorKind::Schema);
    let text = err.to_string();
    assert!(text.contains("exp.toml"), "{text}");
    assert!(text.contains("line 14"), "{text}");
    assert!(text.contains("unknown field `alpha_bta`") && text.contains("alpha_beta"), "{text}");
}

#[test]
fn wrong_type_is_a_schema_error() {
    let dir = Dir::new("type");
    let path = dir.file("exp.toml", &format!("{MINIMAL}[search]\niterations = \"many\"\n"));
    let err = load(&path, &[]).unwrap_err();
    assert_eq!(err.kind, ErrorKind::Schema);
    assert!(err.to_string().contains("line 13") && err.to_string().contains("expected u32"), "{err}");
}

#[test]
fn semantic_errors_are_all_reported() {
    let dir = Dir::new("invalid");
    let path = dir.file(
        "exp.toml",
        &format!(
            "{MINIMAL}[search]\nepsilon = 1.5\ncandidates = 0\nproposal = \"greedy\"\n[experiment]\nmodes = [\"fast\"]\norder = \"random\"\n\
             [episode]\nmax_sim_steps = 0\non_budget_spent = \"continue\"\n"
        ),
    );
    let err = load(&path, &[]).unwrap_err();
    assert_eq!(err.kind, ErrorKind::Invalid);
    let text = err.to_string();
    for needle in [
        "search.epsilon must be in [0, 1], found 1.5",
        "search.candidates must be at least 1",
        "episode.max_sim_steps must be at least 1",
        "episode.on_budget_spent must be one of \"fail\", \"follow_policy\", found \"continue\"",
        "experiment.order must be one of \"variants\", \"rounds\", found \"random\"",
        "\"greedy\"",
        "\"fast\"",
    ] {
        assert!(text.contains(needle), "missing {needle:?} in {text}");
    }
}

#[test]
fn missing_sections_are_named() {
    let dir = Dir::new("missing");
    let path = dir.file("exp.toml", "[world]\nplugin = \"toy-world\"\n");
    let text = load(&path, &[]).unwrap_err().to_string();
    assert!(text.contains("[library] needs `path`"), "{text}");
    // A world alone is a valid config (for `replay`); running episodes asks for the VLA.
    let path = dir.file("world.toml", "[experiment]\nmodes = [\"vla_only\"]\n[world]\nplugin = \"w\"\n");
    assert!(load(&path, &[]).unwrap().variants[0].config.vla.is_none());
    // vla_only needs no library, distance or selection.
    let path =
        dir.file("only.toml", "[experiment]\nmodes = [\"vla_only\"]\n[world]\nplugin = \"w\"\n[vla]\nplugin = \"v\"\n");
    assert!(load(&path, &[]).is_ok());
}

#[test]
fn extends_layers_and_paths_stay_relative_to_their_file() {
    let dir = Dir::new("extends");
    dir.file(
        "base/base.toml",
        &format!("{MINIMAL}[search]\niterations = 7\ncandidates = 4\n[world.config]\ntasks = [\"pit\"]\n"),
    );
    let path = dir
        .file("exp.toml", "extends = \"base/base.toml\"\n[search]\niterations = 9\n[world.config]\ninit_states = 3\n");
    let config = load(&path, &[]).unwrap().variants.remove(0).config;
    assert_eq!(config.search.iterations, 9);
    assert_eq!(config.search.candidates, 4);
    assert_eq!(config.library.unwrap().path, dir.0.join("base").join("lib.npy"));
    assert_eq!(config.world.config.get("tasks").unwrap().as_array().unwrap().len(), 1);
    assert_eq!(config.world.config.get("init_states").unwrap().as_integer(), Some(3));
    // The world section was last set by exp.toml; the vla section only by the base.
    assert_eq!(config.world.base_dir, dir.0);
    assert_eq!(config.vla.as_ref().unwrap().base_dir, dir.0.join("base"));
}

#[test]
fn extends_cycle_is_reported() {
    let dir = Dir::new("cycle");
    dir.file("a.toml", "extends = \"b.toml\"\n");
    let path = dir.file("b.toml", "extends = \"a.toml\"\n");
    let err = load(&path, &[]).unwrap_err();
    assert!(err.message.contains("cycle"), "{err}");
}

#[test]
fn set_overrides_and_rejects_unknown_keys() {
    let dir = Dir::new("set");
    let path = dir.file("exp.toml", MINIMAL);
    let overrides = ["search.iterations=42".to_string(), "distance.plugin=dtw".into(), "vla.config.noise=0.1".into()];
    let config = load(&path, &overrides).unwrap().variants.remove(0).config;
    assert_eq!(config.search.iterations, 42);
    assert_eq!(config.distance.unwrap().plugin, "dtw");
    assert_eq!(config.vla.as_ref().unwrap().config.get("noise").unwrap().as_float(), Some(0.1));

    let err = load(&path, &["search.iterashuns=3".to_string()]).unwrap_err();
    assert!(err.message.contains("iterashuns"), "{err}");
    let err = load(&path, &["search".to_string()]).unwrap_err();
    assert!(err.message.contains("key=value"), "{err}");
}

#[test]
fn sweep_expands_a_grid_of_named_variants() {
    let dir = Dir::new("sweep");
    let path = dir.file(
        "exp.toml",
        &format!("{MINIMAL}[sweep]\n\"distance.plugin\" = [\"euclidean\", \"dtw\"]\n\"search.candidates\" = [5, 10]\n"),
    );
    let experiment = load(&path, &[]).unwrap();
    let names: Vec<&str> = experiment.variants.iter().map(|v| v.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "distance.plugin=euclidean, search.candidates=5",
            "distance.plugin=euclidean, search.candidates=10",
            "distance.plugin=dtw, search.candidates=5",
            "distance.plugin=dtw, search.candidates=10",
        ]
    );
    let last = &experiment.variants[3].config;
    assert_eq!(last.distance.as_ref().unwrap().plugin, "dtw");
    assert_eq!(last.search.candidates, 10);
    assert!(experiment.variants[3].resolved.get("sweep").is_none());

    // The same sweep from the command line, its keys quoted as TOML quotes them.
    let sets = [
        "sweep.\"distance.plugin\"=[\"euclidean\", \"dtw\"]".to_string(),
        "sweep.\"search.candidates\"=[5, 10]".into(),
    ];
    let from_sets = load(&dir.file("plain.toml", MINIMAL), &sets).unwrap();
    assert_eq!(from_sets.variants.iter().map(|v| v.name.as_str()).collect::<Vec<_>>(), names);
    for bad in ["sweep.\"search.candidates=[5]", "sweep..x=[5]", "sweep.\"a\"b=[5]"] {
        let err = load(&path, &[bad.to_string()]).unwrap_err();
        assert!(err.message.contains("not a dotted key"), "{bad}: {err}");
    }

    let path = dir.file("bad.toml", &format!("{MINIMAL}[sweep]\n\"search.candidates\" = [5, 0]\n"));
    let err = load(&path, &[]).unwrap_err();
    assert!(err.message.contains("in variant [search.candidates=0]"), "{err}");
    let path = dir.file("empty.toml", &format!("{MINIMAL}[sweep]\n\"search.candidates\" = []\n"));
    assert!(load(&path, &[]).unwrap_err().message.contains("non-empty list"));
}

#[test]
fn variant_names_split_back_into_their_parts() {
    let dir = Dir::new("variant-parts");
    let path = dir.file(
        "exp.toml",
        &format!(
            "{MINIMAL}[ablations]\nk5 = {{ \"search.candidates\" = 5 }}\n\
             [sweep]\n\"experiment.init_states\" = [[0, 1], [2]]\n\"search.iterations\" = [10]\n"
        ),
    );
    let experiment = load(&path, &[]).unwrap();
    let last = &experiment.variants[3].name;
    assert_eq!(last, "ablation=k5, experiment.init_states=[2], search.iterations=10");
    assert_eq!(
        variant_parts(&experiment.variants[0].name),
        [(ABLATION, "base"), ("experiment.init_states", "[0, 1]"), ("search.iterations", "10")]
    );
    let parts: Vec<(String, String)> =
        variant_parts(last).into_iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    assert_eq!(&variant_name(&parts), last);
    assert!(variant_parts("").is_empty());
}

#[test]
fn ablations_run_the_base_and_each_change_beside_it_times_the_sweep() {
    let dir = Dir::new("ablations");
    let path = dir.file(
        "exp.toml",
        &format!(
            "{MINIMAL}[ablations]\nk5 = {{ \"search.candidates\" = 5 }}\n\
             dtw = {{ \"distance.plugin\" = \"dtw\", \"search.alpha_beta\" = 5.0 }}\n\
             [sweep]\n\"search.iterations\" = [10, 20]\n"
        ),
    );
    let experiment = load(&path, &[]).unwrap();
    let names: Vec<&str> = experiment.variants.iter().map(|v| v.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "ablation=base, search.iterations=10",
            "ablation=base, search.iterations=20",
            "ablation=k5, search.iterations=10",
            "ablation=k5, search.iterations=20",
            "ablation=dtw, search.iterations=10",
            "ablation=dtw, search.iterations=20",
        ]
    );
    let base = &experiment.variants[0].config;
    let k5 = &experiment.variants[2].config;
    let dtw = &experiment.variants[5].config;
    // Each ablation changes its own keys and nothing else.
    assert_eq!(dtw.distance.as_ref().unwrap().plugin, "dtw");
    assert_eq!(
        (dtw.search.alpha_beta, dtw.search.candidates, dtw.search.iterations),
        (5.0, base.search.candidates, 20)
    );
    assert_eq!((k5.search.candidates, k5.search.alpha_beta), (5, base.search.alpha_beta));
    assert_eq!(k5.distance, base.distance);
    assert!(experiment.variants[4].resolved.get("ablations").is_none());

    // From the command line too; a mistyped key inside an ablation names it.
    let plain = dir.file("plain.toml", MINIMAL);
    let one = load(&plain, &["ablations.k5={ \"search.candidates\" = 5 }".into()]).unwrap();
    assert_eq!(one.variants.iter().map(|v| v.name.as_str()).collect::<Vec<_>>(), ["ablation=base", "ablation=k5"]);
    let err = load(&plain, &["ablations.k0={ \"search.candidates\" = 0 }".into()]).unwrap_err();
    assert!(err.message.contains("in variant [ablation=k0]"), "{err}");
    let err = load(&plain, &["ablations.typo={ \"search.candidatez\" = 5 }".into()]).unwrap_err();
    assert!(err.message.contains("candidatez"), "{err}");
    for (bad, expected) in [
        ("ablations.k5=5", "must be a table of dotted keys"),
        ("ablations.base={ \"search.candidates\" = 5 }", "runs as `base`"),
        ("ablations.empty={}", "runs as `base`"),
        ("ablations.s={ \"sweep.x\" = [1] }", "cannot be changed by an ablation"),
    ] {
        let err = load(&plain, &[bad.to_string()]).unwrap_err();
        assert!(err.message.contains(expected), "{bad}: {err}");
    }
    let err = load(&path, &["ablations.more={ \"search.iterations\" = 5 }".into()]).unwrap_err();
    assert!(err.message.contains("which [sweep] also sets"), "{err}");
}

#[test]
fn init_state_forms() {
    let dir = Dir::new("init");
    let path = dir.file("exp.toml", &format!("{MINIMAL}[experiment]\ninit_states = \"2..5\"\n"));
    assert_eq!(load(&path, &[]).unwrap().variants[0].config.init_states, InitStates::List(vec![2, 3, 4]));
    let path = dir.file("bad.toml", &format!("{MINIMAL}[experiment]\ninit_states = \"five\"\n"));
    assert!(load(&path, &[]).unwrap_err().message.contains("range like"));
}

#[test]
fn naming_another_plugin_drops_the_old_plugins_config() {
    let dir = Dir::new("replace");
    dir.file("base.toml", &format!("{MINIMAL}[distance.config]\nband = 2\n[vla.config]\nnoise = 0.5\n"));
    let path = dir
        .file("exp.toml", "extends = \"base.toml\"\n[vla]\nplugin = \"torchscript\"\n[vla.config]\nmodel = \"m.pt\"\n");
    let config = load(&path, &["distance.plugin=dtw".into()]).unwrap().variants.remove(0).config;
    assert_eq!(config.vla.as_ref().unwrap().config.len(), 1, "{:?}", config.vla.as_ref().unwrap().config);
    assert!(config.vla.as_ref().unwrap().config.contains_key("model"));
    assert!(config.distance.unwrap().config.is_empty());
    // The same plugin keeps its config.
    let config = load(&path, &["vla.plugin=torchscript".into()]).unwrap().variants.remove(0).config;
    assert!(config.vla.as_ref().unwrap().config.contains_key("model"));
}

#[test]
fn swept_paths_are_named_by_what_tells_them_apart() {
    let values: Vec<toml::Value> =
        ["/a/step_1/policy.pt", "/a/step_2/policy.pt"].iter().map(|s| toml::Value::String(s.to_string())).collect();
    assert_eq!(layers::display_names(&values), ["step_1/policy.pt", "step_2/policy.pt"]);
    let values: Vec<toml::Value> =
        ["/x/lib.npy", "/x/other.npy"].iter().map(|s| toml::Value::String(s.to_string())).collect();
    assert_eq!(layers::display_names(&values), ["lib.npy", "other.npy"]);
    assert_eq!(layers::display_names(&[toml::Value::Integer(5), toml::Value::Integer(10)]), ["5", "10"]);
}

/// The experiments the README and docs tell users to run: a renamed or
/// removed key would otherwise surface only when someone runs them.
#[test]
fn every_shipped_config_validates() {
    let configs = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&configs)
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.extension().is_some_and(|ext| ext == "toml"))
        .collect();
    paths.sort();
    assert!(paths.len() >= 20, "found only {} configs in {}", paths.len(), configs.display());
    for path in &paths {
        let experiment = load(path, &[]).unwrap_or_else(|e| panic!("{e}"));
        assert!(!experiment.variants.is_empty(), "{}: no variants", path.display());
    }
}

#[test]
fn repeated_values_and_names_that_leave_runs_are_refused() {
    let dir = Dir::new("repeats");
    let path = dir.file("exp.toml", MINIMAL);
    let refused = |sets: &[&str], expected: &str| {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        let text = load(&path, &sets).unwrap_err().to_string();
        assert!(text.contains(expected), "{sets:?}: {text}");
    };
    refused(
        &["experiment.seeds=[0, 1, 0]"],
        "experiment.seeds must not repeat a value, found 0 twice (at positions 0 and 2)",
    );
    refused(&["experiment.init_states=[0, 0, 1]"], "experiment.init_states must not repeat a value, found 0 twice");
    refused(&["sweep.\"search.iterations\"=[5, 5]"], "sweep.\"search.iterations\" holds 5 twice");
    for name in ["../../x", "/tmp/x", "..", "a/b"] {
        refused(&[&format!("experiment.name=\"{name}\"")], "experiment.name must be a plain name");
    }
    refused(&["extends=\"other.toml\""], "`extends` is read from the config file before any --set");
    assert!(load(&path, &["experiment.seeds=[0, 1]".to_string(), "experiment.name=\"ok-name\"".to_string()]).is_ok());
}

#[test]
fn isolation_defaults_to_processes_and_its_keys_need_it() {
    let dir = Dir::new("isolation");
    let path = dir.file("exp.toml", MINIMAL);
    let config = load(&path, &[]).unwrap().variants.remove(0).config;
    assert_eq!((config.isolation, config.retry_crashed, config.worker_memory_mb), (Isolation::Process, false, None));
    let threads = ["experiment.isolation=\"thread\"".to_string()];
    assert_eq!(load(&path, &threads).unwrap().variants[0].config.isolation, Isolation::Thread);
    let err = load(
        &path,
        &[threads[0].clone(), "experiment.worker_memory_mb=512".into(), "experiment.retry_crashed=true".into()],
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("experiment.worker_memory_mb must be set with isolation = \"process\""), "{err}");
    assert!(err.contains("experiment.retry_crashed must be set with isolation = \"process\""), "{err}");
    let err = load(&path, &["experiment.worker_memory_mb=8".into()]).unwrap_err().to_string();
    assert!(err.contains("experiment.worker_memory_mb must be at least 64, found 8"), "{err}");
}

#[test]
fn leaf_values_and_the_mixed_keys_that_only_they_read() {
    let dir = Dir::new("leaf-value");
    let path = dir.file("exp.toml", MINIMAL);
    let leaf = |sets: &[&str]| {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        load(&path, &sets).map(|mut c| c.variants.remove(0).config.search.leaf_value)
    };
    assert_eq!(leaf(&[]).unwrap(), LeafValue::Rollout);
    assert_eq!(leaf(&["search.leaf_value=\"model\""]).unwrap(), LeafValue::Model);
    assert_eq!(leaf(&["search.leaf_value=\"mixed\""]).unwrap(), LeafValue::Mixed { rollout_steps: 60, weight: 1.0 });
    assert_eq!(
        leaf(&["search.leaf_value=\"mixed\"", "search.mixed_rollout_steps=20", "search.mixed_weight=0.5"]).unwrap(),
        LeafValue::Mixed { rollout_steps: 20, weight: 0.5 }
    );
    let err = |sets: &[&str]| leaf(sets).unwrap_err().to_string();
    let e = err(&["search.leaf_value=\"learned\""]);
    assert!(e.contains("search.leaf_value must be one of \"rollout\", \"model\", \"mixed\", found \"learned\""), "{e}");
    let e = err(&["search.mixed_weight=0.5"]);
    assert!(e.contains("search.mixed_weight is read only with search.leaf_value = \"mixed\""), "{e}");
    let e = err(&["search.leaf_value=\"mixed\"", "search.mixed_weight=2", "search.mixed_rollout_steps=0"]);
    assert!(e.contains("search.mixed_weight must be in [0, 1], found 2"), "{e}");
    assert!(e.contains("search.mixed_rollout_steps must be at least 1, found 0"), "{e}");
    let e = err(&["search.leaf_value=\"mixed\"", "search.rollout=\"none\""]);
    assert!(e.contains("cuts a rollout, but search.rollout is \"none\""), "{e}");
}
