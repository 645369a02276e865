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
