//! `vlaps-host check --probe`: the plugin contract probe through the host, on
//! the toy world as shipped and with an inexact restore.

mod common;
use common::{host, toy_config};

#[test]
fn the_probe_passes_a_world_that_restores_exactly() {
    let config = toy_config();
    let out = host(&["check", "--probe", "--config", &config]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert!(out.stdout.contains("probe: [world] vlaps-plugin-toy-world: 200 random steps"), "{}", out.stdout);
    assert!(out.stdout.contains("byte for byte") && out.stdout.contains("forks are independent"), "{}", out.stdout);
    assert!(out.stdout.contains("probe: [vla] vlaps-plugin-toy-vla: chunks of 4 x 2"), "{}", out.stdout);
}

#[test]
fn the_probe_names_restore_state_and_the_first_step_of_an_inexact_restore() {
    let config = toy_config();
    let out = host(&["check", "--probe", "--config", &config, "--set", "world.config.lossy_restore=true"]);
    assert_eq!(out.code, 1, "a broken contract is a plugin's failure: {}", out.stderr);
    assert!(out.stderr.contains("[world] plugin vlaps-plugin-toy-world"), "{}", out.stderr);
    assert!(out.stderr.contains("restore_state broke the contract at probe step 0"), "{}", out.stderr);
    // Without --probe the same config checks fine: nothing else looks at restores.
    let plain = host(&["check", "--config", &config, "--set", "world.config.lossy_restore=true"]);
    assert_eq!(plain.code, 0, "{}", plain.stderr);
}

/// plugins/example-maze exports a world, a VLA and a selection rule from one
/// library; configs/maze.toml names it in all three sections.
#[test]
fn one_library_serves_three_sections_and_the_probe_names_its_lossy_restore() {
    let config = common::repo().join("configs/maze.toml").display().to_string();
    let out = host(&["check", "--probe", "--config", &config]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    for kind in ["VLA", "selection-rule", "world-model"] {
        assert!(out.stdout.contains(&format!("{kind} vlaps-plugin-example-maze 0.1.0")), "{}", out.stdout);
    }
    let lossy = host(&["check", "--probe", "--config", &config, "--set", "world.config.lossy_restore=true"]);
    assert_eq!(lossy.code, 1, "{}", lossy.stderr);
    assert!(lossy.stderr.contains("restore_state broke the contract at probe step 0"), "{}", lossy.stderr);
    // A section that needs a kind the library does not make is told which it makes.
    let wrong = host(&["check", "--config", &config, "--set", "distance.plugin=\"example-maze\""]);
    assert_eq!(wrong.code, 2, "{}", wrong.stderr);
    assert!(
        wrong.stderr.contains("is a world-model and VLA and selection-rule plugin")
            && wrong.stderr.contains("[distance] needs a distance plugin"),
        "{}",
        wrong.stderr
    );
}
