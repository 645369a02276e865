//! A property test over generated configs: whatever the TOML holds, loading it
//! never panics, and every rejection names the file and a key.

use std::path::Path;

use vlaps_search::rng::Rng;

/// Every section and its keys, plus misspellings that must be reported.
const SECTIONS: &[(&str, &[&str])] = &[
    (
        "experiment",
        &[
            "name",
            "modes",
            "seeds",
            "tasks",
            "init_states",
            "workers",
            "order",
            "out",
            "save_actions",
            "videos",
            "video_camera",
            "video_fps",
            "on_episode_error",
            "wokers",
        ],
    ),
    ("world", &["plugin", "config", "timeout_s", "plugn"]),
    ("real_world", &["plugin", "config", "timeout_s"]),
    ("vla", &["plugin", "config", "timeout_s"]),
    ("distance", &["plugin", "config"]),
    ("selection", &["plugin", "config", "timeout"]),
    ("library", &["path", "stats", "pth"]),
    (
        "search",
        &[
            "iterations",
            "candidates",
            "max_depth",
            "max_rollout_steps",
            "chunk_steps",
            "expansions_per_iteration",
            "alpha_beta",
            "alpha_psi",
            "epsilon",
            "prior_epsilon",
            "include_vla_chunk",
            "proposal",
            "prior",
            "rollout",
            "gamma",
            "stop_on_success",
            "temperature",
            "decision_time_s",
            "itrations",
            "verify",
            "dump_trees",
        ],
    ),
    (
        "episode",
        &[
            "max_steps",
            "wait_steps",
            "wait_action",
            "replan_steps",
            "time_limit_s",
            "max_sim_steps",
            "on_budget_spent",
            "max_step",
        ],
    ),
    ("sweep", &["\"search.iterations\"", "\"episode.max_steps\"", "\"experiment.seeds\""]),
    ("serach", &["iterations"]),
];

fn value(rng: &mut Rng, depth: u32) -> String {
    let words = [
        "vlaps",
        "vla_only",
        "toy-world",
        "euclidean",
        "all",
        "0..5",
        "softmax",
        "uniform",
        "stop",
        "continue",
        "x/y.so",
        "",
    ];
    match rng.below(if depth > 1 { 9 } else { 11 }) {
        0 => (rng.below(2000) as i64 - 1000).to_string(),
        1 => format!("{}", rng.next_f64() * 40.0 - 20.0),
        2 => ["nan", "inf", "-inf", "0.0", "1e300"][rng.below(5)].to_string(),
        3 => ["true", "false"][rng.below(2)].to_string(),
        4..=6 => format!("\"{}\"", words[rng.below(words.len())]),
        7 => "0".into(),
        8 => "1".into(),
        9 => format!("[{}]", (0..rng.below(4)).map(|_| value(rng, depth + 1)).collect::<Vec<_>>().join(", ")),
        _ => format!("{{ a = {} }}", value(rng, depth + 1)),
    }
}

/// A config of random sections, keys and values, and the keys it used.
fn generate(rng: &mut Rng) -> (String, Vec<String>) {
    let mut text = String::new();
    let mut keys = Vec::new();
    for _ in 0..1 + rng.below(6) {
        let (section, section_keys) = SECTIONS[rng.below(SECTIONS.len())];
        text.push_str(&format!("[{section}]\n"));
        keys.push(section.to_string());
        for _ in 0..rng.below(4) {
            let key = section_keys[rng.below(section_keys.len())];
            keys.push(key.trim_matches('"').to_string());
            text.push_str(&format!("{key} = {}\n", value(rng, 0)));
        }
    }
    (text, keys)
}

#[test]
fn generated_configs_never_panic_and_every_rejection_names_file_and_key() {
    let dir = std::env::temp_dir().join(format!("vlaps-config-generated-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Half the cases extend a valid base, so that merging is exercised and some pass.
    std::fs::write(
        dir.join("base.toml"),
        "[experiment]\nmodes = [\"vla_only\"]\n[world]\nplugin = \"toy-world\"\n[vla]\nplugin = \"toy-vla\"\n",
    )
    .unwrap();
    let mut rng = Rng::new(2026);
    let (mut accepted, mut rejected) = (0, 0);
    for case in 0..3000 {
        let (mut text, keys) = generate(&mut rng);
        if rng.below(2) == 0 {
            text = format!("extends = \"base.toml\"\n{text}");
        }
        let path = dir.join(format!("case-{}.toml", case % 7));
        std::fs::write(&path, &text).unwrap();
        // Half the cases also carry an override, generated the same way.
        let overrides: Vec<String> = if rng.below(2) == 0 {
            let (section, section_keys) = SECTIONS[rng.below(SECTIONS.len() - 2)];
            vec![format!("{section}.{}={}", section_keys[rng.below(section_keys.len())], value(&mut rng, 1))]
        } else {
            Vec::new()
        };
        let loaded = std::panic::catch_unwind(|| vlaps_config::load(Path::new(&path), &overrides));
        let Ok(result) = loaded else { panic!("loading panicked on:\n{text}\noverrides {overrides:?}") };
        match result {
            Ok(_) => accepted += 1,
            Err(e) => {
                rejected += 1;
                let shown = e.to_string();
                assert!(shown.starts_with(&path.display().to_string()), "no file in {shown:?} for:\n{text}");
                let named = keys.iter().chain(overrides.iter()).any(|k| {
                    let key = k.split('=').next().unwrap_or(k);
                    key.split('.').any(|part| !part.is_empty() && shown.contains(part))
                });
                // Sections a config must have are named even when the config leaves them out.
                let required = ["[world]", "[library]", "[distance]", "[selection]"].iter().any(|s| shown.contains(s));
                assert!(named || required, "{shown:?} names no key of:\n{text}\noverrides {overrides:?}");
            }
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
    // The generator must reach both sides for the property to mean anything.
    assert!(accepted > 30 && rejected > 1000, "accepted {accepted}, rejected {rejected}");
}
