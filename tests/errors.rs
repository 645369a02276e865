//! Every kind of bad input ends in one clear error and a non-zero exit, never a panic.

mod common;

use std::path::Path;

use common::{host, repo, scratch, toy_config};

fn expect_error(args: &[&str], code: i32, needles: &[&str]) {
    let result = host(args);
    assert_eq!(result.code, code, "exit code for {args:?}\nstdout: {}\nstderr: {}", result.stdout, result.stderr);
    for needle in needles {
        assert!(result.stderr.contains(needle), "{args:?}: missing {needle:?} in:\n{}", result.stderr);
    }
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path.display().to_string()
}

fn with_toy(dir: &Path, name: &str, extra: &str) -> String {
    write(dir, name, &format!("extends = \"{}\"\n{extra}", toy_config()))
}

#[test]
fn config_errors_name_the_file_line_and_key() {
    let dir = scratch("errors-config");
    let bad = write(&dir, "malformed.toml", "[search\niterations = 3\n");
    expect_error(&["--config", &bad], 2, &["malformed.toml", "line 1"]);
    let bad = with_toy(&dir, "unknown.toml", "[search]\nitrations = 3\n");
    expect_error(&["--config", &bad], 2, &["unknown.toml", "line 3", "unknown field `itrations`", "iterations"]);
    let bad = with_toy(&dir, "type.toml", "[episode]\nmax_steps = \"long\"\n");
    expect_error(&["--config", &bad], 2, &["type.toml", "line 3", "invalid type"]);
    let bad = with_toy(&dir, "value.toml", "[search]\nepsilon = -0.5\n");
    expect_error(&["--config", &bad], 2, &["value.toml", "search.epsilon must be in [0, 1], found -0.5"]);
    expect_error(&["--config", "no/such/file.toml"], 2, &["no/such/file.toml", "cannot read config"]);
    expect_error(&["--config", &toy_config(), "--set", "search.alpha=1"], 2, &["unknown field `alpha`"]);
    expect_error(&["--bogus"], 2, &["unexpected argument `--bogus`"]);
    let world_only =
        write(&dir, "world-only.toml", "[experiment]\nmodes = [\"vla_only\"]\n[world]\nplugin = \"toy-world\"\n");
    expect_error(&["--config", &world_only], 2, &["world-only.toml", "[vla] needs `plugin", "only `replay`"]);
    // A plugin's own table is checked by the plugin, and the host names the section.
    expect_error(
        &["--config", &toy_config(), "--set", "world.config.speed=2"],
        2,
        &[
            "[world]",
            "unknown field `speed`",
            "world.config.speed given with --set; relative paths in [world.config] are relative to",
        ],
    );
}

#[test]
fn plugin_errors_name_the_file_and_what_was_expected() {
    let dir = scratch("errors-plugins");
    let config = toy_config();
    expect_error(
        &["--config", &config, "--set", "distance.plugin=manhattan"],
        2,
        &[
            "[distance] unknown plugin \"manhattan\"",
            "libvlaps_plugin_manhattan.so",
            "built-in plugins found:",
            "dtw",
            "euclidean",
        ],
    );
    expect_error(
        &["--config", &config, "--set", "world.plugin=./nowhere/libworld.so"],
        2,
        &["[world] plugin library not found", "nowhere/libworld.so"],
    );
    let junk = write(&dir, "libjunk.so", "not a shared library\n");
    expect_error(
        &["--config", &config, "--set", &format!("vla.plugin={junk}")],
        2,
        &["cannot load plugin library", "libjunk.so"],
    );
    // A real shared library that is not a vlaps plugin.
    let libm = ["/lib/x86_64-linux-gnu/libm.so.6", "/usr/lib/x86_64-linux-gnu/libm.so.6", "/lib64/libm.so.6"]
        .into_iter()
        .find(|p| Path::new(p).exists())
        .expect("libm is installed");
    expect_error(
        &["--config", &config, "--set", &format!("vla.plugin={libm}")],
        2,
        &["[vla] plugin = ", "is not a vlaps plugin", "libm.so.6"],
    );
    expect_error(
        &["--config", &config, "--set", "world.plugin=puct-prior"],
        2,
        &["is a selection-rule plugin", "[world] needs a world-model plugin"],
    );
    // A plugin cut short (a copy that stopped) is refused before the loader
    // maps it (which died of SIGBUS with no message).
    // Where cargo put the built-in plugin: beside the host, or in deps/ when only the tests built it.
    let host_dir = Path::new(env!("CARGO_BIN_EXE_vlaps-host")).parent().unwrap().to_path_buf();
    let whole = [host_dir.join("deps"), host_dir]
        .iter()
        .find_map(|dir| std::fs::read(dir.join("libvlaps_plugin_toy_world.so")).ok())
        .expect("the toy world is built beside the host or in its deps/");
    let cut = dir.join("libcut.so");
    std::fs::write(&cut, &whole[..whole.len() / 2]).unwrap();
    let cut = cut.display().to_string();
    for command in ["check", "run"] {
        expect_error(
            &[command, "--config", &config, "--set", &format!("world.plugin={cut}")],
            2,
            &[
                "[world] plugin = ",
                "libcut.so is cut short",
                &format!("{} bytes, and its ELF headers need", whole.len() / 2),
            ],
        );
    }
}

#[test]
fn run_time_errors_stop_the_run_and_keep_finished_episodes() {
    let out = scratch("errors-nan");
    let config = toy_config();
    expect_error(
        &["--config", &config, "--out", out.to_str().unwrap(), "--set", "vla.config.emit_nan=true"],
        1,
        &[
            "VLA: returned a non-finite action (NaN) in chunk 0, step 0, dimension 0",
            "vlaps-plugin-toy-vla",
            "the same command resumes it",
        ],
    );
    assert!(out.join("episodes.jsonl").exists());
}

#[test]
fn a_vla_reading_a_camera_the_world_lacks_is_refused_by_check() {
    expect_error(
        &["check", "--config", &toy_config(), "--set", "vla.config.images=[\"top\", \"wrist\"]"],
        2,
        &["toy.toml", "the VLA (vlaps-plugin-toy-vla) reads camera 'wrist'", "does not render (it offers: top)"],
    );
}

#[test]
fn library_errors_name_the_file_and_the_shapes() {
    let config = toy_config();
    expect_error(
        &["--config", &config, "--set", "vla.config.chunk_len=8", "--set", "search.chunk_steps=8"],
        2,
        &["library.npy", "library chunks are 4 steps x 2 action dims, but the VLA produces 8 x 2"],
    );
    expect_error(
        &["--config", &config, "--set", "library.path=missing.npy"],
        2,
        &[
            "missing.npy",
            "cannot read",
            "library.path was given with --set: a relative path there is relative to the current directory",
        ],
    );
    expect_error(
        &["--config", &config, "--set", "search.chunk_steps=5"],
        2,
        &["search.chunk_steps = 5 is longer than the VLA's chunks (4 steps)"],
    );
    let dir = scratch("errors-library");
    let not_npy = write(&dir, "lib.npy", "hello");
    expect_error(
        &["--config", &config, "--set", &format!("library.path={not_npy}")],
        2,
        &["lib.npy", "not a .npy file"],
    );
}

/// Builds the example plugin, as a third party would have copied it, against a
/// copy of the interface crate with `version` and `edit` applied to its sources.
fn plugin_built_against(name: &str, version: &str, edit: impl Fn(&str, String) -> String) -> std::path::PathBuf {
    let dir = scratch(&format!("errors-abi-{name}"));
    let api = dir.join("plugin-api");
    std::fs::create_dir_all(api.join("src")).unwrap();
    for entry in std::fs::read_dir(repo().join("core/plugin-api/src")).unwrap() {
        let path = entry.unwrap().path();
        let file = path.file_name().unwrap().to_str().unwrap().to_string();
        std::fs::write(api.join("src").join(&file), edit(&file, std::fs::read_to_string(&path).unwrap())).unwrap();
    }
    std::fs::write(
        api.join("Cargo.toml"),
        format!(
            "[package]\nname = \"vlaps-plugin-api\"\nversion = \"{version}\"\nedition = \"2021\"\n\n[dependencies]\n\
             abi_stable = \"0.11.3\"\nanyhow = \"1\"\nserde = {{ version = \"1\", features = [\"derive\"] }}\ntoml = \"1.2\"\n"
        ),
    )
    .unwrap();
    let plugin = dir.join("plugin");
    std::fs::create_dir_all(plugin.join("src")).unwrap();
    std::fs::write(
        plugin.join("Cargo.toml"),
        format!(
            "[package]\nname = \"{name}-plugin\"\nversion = \"0.0.1\"\nedition = \"2021\"\n\n[lib]\ncrate-type = [\"cdylib\"]\n\n\
             [dependencies]\nserde = {{ version = \"1\", features = [\"derive\"] }}\n\
             vlaps-plugin-api = {{ path = \"../plugin-api\" }}\n\n[workspace]\n"
        ),
    )
    .unwrap();
    let source = std::fs::read_to_string(repo().join("plugins/example-manhattan/src/lib.rs")).unwrap();
    std::fs::write(plugin.join("src/lib.rs"), &source[..source.find("#[cfg(test)]").unwrap()]).unwrap();
    // One target directory for every fixture: abi_stable is built once.
    let target = repo().join("target").join("abi-fixture");
    let build = std::process::Command::new(env!("CARGO"))
        .args(["build", "--offline", "--quiet", "--manifest-path"])
        .arg(plugin.join("Cargo.toml"))
        .env("CARGO_TARGET_DIR", &target)
        .output()
        .unwrap();
    assert!(build.status.success(), "building the {name} fixture failed:\n{}", String::from_utf8_lossy(&build.stderr));
    target.join(format!("debug/lib{name}_plugin.so"))
}

fn expect_short_refusal(library: &Path, needles: &[&str]) {
    let result = host(&["--config", &toy_config(), "--set", &format!("distance.plugin={}", library.display())]);
    assert_eq!(result.code, 2, "{}", result.stderr);
    for needle in needles {
        assert!(result.stderr.contains(needle), "missing {needle:?} in:\n{}", result.stderr);
    }
    let lines = result.stderr.trim_end().lines().count();
    assert!(lines <= 3, "a refusal takes at most 3 lines, this one {lines}:\n{}", result.stderr);
}

#[test]
fn plugins_built_against_another_interface_are_refused_in_a_few_lines() {
    let api = vlaps_plugin_api::API_VERSION;
    let unchanged = |_: &str, text: String| text;
    let older = plugin_built_against("older", "0.0.9", unchanged);
    expect_short_refusal(
        &older,
        &[
            "libolder_plugin.so",
            &format!("vlaps-plugin-api 0.0.9, this host has {api}"),
            "an older interface",
            "rebuild the plugin",
        ],
    );
    let newer = plugin_built_against("newer", "0.9.0", unchanged);
    expect_short_refusal(
        &newer,
        &[
            "libnewer_plugin.so",
            &format!("vlaps-plugin-api 0.9.0, this host has {api}"),
            "a newer interface",
            "update vlaps-host",
        ],
    );
    // The same version number with a changed type: abi_stable's layout check catches it.
    let edited = plugin_built_against("edited", api, |file, text| {
        if file == "abi.rs" {
            text.replacen("pub struct AbiContext {\n", "pub struct AbiContext {\n    pub extra: u64,\n", 1).replace(
                "AbiContext { config_toml: c.config_toml.as_str().into()",
                "AbiContext { extra: 0, config_toml: c.config_toml.as_str().into()",
            )
        } else {
            text
        }
    });
    expect_short_refusal(&edited, &["libedited_plugin.so", "interface types differ", "--verbose"]);
    let verbose =
        host(&["--verbose", "--config", &toy_config(), "--set", &format!("distance.plugin={}", edited.display())]);
    assert!(verbose.stderr.lines().count() > 10, "--verbose shows the layout report:\n{}", verbose.stderr);
}

#[test]
fn a_wait_action_that_is_not_finite_is_refused_before_any_episode() {
    // Stored as `null` in a record, it left a run that could not be read back.
    expect_error(
        &[
            "check",
            "--config",
            &toy_config(),
            "--set",
            "episode.wait_steps=2",
            "--set",
            "episode.wait_action=[nan, 0.0]",
        ],
        2,
        &["episode.wait_action holds NaN: the wait steps need finite actions"],
    );
}

#[test]
fn oversized_ranges_lists_and_grids_are_refused_before_they_are_expanded() {
    let dir = scratch("errors-limits");
    let limit = |key: &str, value: &str, needles: &[&str]| {
        for command in [&[][..], &["check"][..]] {
            let (config, set) = (toy_config(), format!("{key}={value}"));
            let args: Vec<&str> = command.iter().copied().chain(["--config", &config, "--set", &set]).collect();
            expect_error(&args, 2, needles);
        }
    };
    limit("experiment.init_states", "\"0..4000000000\"", &["experiment.init_states must be a range of at most 100000"]);
    limit("episode.wait_steps", "4000000000", &["episode.wait_steps must be at most 100000, found 4000000000"]);
    let long_list = format!("[{}]", (0..100_001).map(|i| i.to_string()).collect::<Vec<_>>().join(","));
    let config = with_toy(&dir, "seeds.toml", &format!("[experiment]\nseeds = {long_list}\n"));
    expect_error(&["--config", &config], 2, &["experiment.seeds must have at most 100000 entries, found 100001"]);
    let grid = with_toy(
        &dir,
        "grid.toml",
        &format!("[sweep]\n\"search.iterations\" = {long_list}\n\"search.candidates\" = [1, 2]\n"),
    );
    expect_error(&["--config", &grid], 2, &["[sweep] must make at most 10000 variants, its lists make 200002"]);
    // Each list is short enough; the plan of all of them together is not.
    let many_seeds = format!("[experiment]\nseeds = {}\n", long_list.replace(",100000]", "]"));
    let config = with_toy(&dir, "plan.toml", &many_seeds);
    expect_error(&["--config", &config], 2, &["plans 8000000 episodes", "at most 1000000 are allowed"]);
}

#[test]
fn config_files_are_read_only_when_regular_short_and_text() {
    let dir = scratch("errors-config-files");
    let refused = |base: &str, needles: &[&str]| {
        let config = write(&dir, "exp.toml", &format!("extends = \"{base}\"\n"));
        let result = host(&["--config", &config]);
        assert_eq!(result.code, 2, "{base}: {}", result.stderr);
        for needle in needles {
            assert!(result.stderr.contains(needle), "{base}: missing {needle:?} in:\n{}", result.stderr);
        }
        result.stderr
    };
    refused("/dev/zero", &["/dev/zero: cannot read config: not a regular file"]);
    let fifo = dir.join("fifo.toml");
    let _ = std::fs::remove_file(&fifo);
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    refused(fifo.to_str().unwrap(), &["fifo.toml: cannot read config: not a regular file"]);
    let stderr = refused("/proc/self/environ", &["not a text file (a NUL byte at byte"]);
    assert!(!stderr.contains("PATH="), "the environment is echoed:\n{stderr}");
    let big = write(&dir, "big.toml", &format!("# {}\n", "x".repeat(1 << 20)));
    refused(&big, &["big.toml: cannot read config: larger than 1048576 bytes"]);
    // A file that is not TOML is quoted by at most a short excerpt of its line.
    let line = format!("secret = {}", "s".repeat(10_000));
    let junk = write(&dir, "junk.toml", &line);
    let stderr = refused(&junk, &["junk.toml: line 1, column 10", "(in `secret = sss"]);
    assert!(stderr.len() < 1_000, "{} bytes of error:\n{stderr}", stderr.len());
}
