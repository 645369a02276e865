//! The child's failures, with a fixture child (tests/servers/misbehaving_world.py)
//! on the torch venv's Python, which `tools/setup` makes with openpi-client.

use super::*;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn fixture_config(mode: &str, timeout_s: f64) -> Config {
    Config {
        libero: Selection::One(mode.into()),
        objects: Vec::new(),
        goal: false,
        image_size: 0,
        seed: 0,
        python: Some(repo().join(".deps/torch-venv/bin/python")),
        server: Some(repo().join("tests/servers/misbehaving_world.py")),
        timeout_s,
    }
}

fn fixture(mode: &str, timeout_s: f64) -> Result<LiberoEnv, String> {
    LiberoEnv::new(fixture_config(mode, timeout_s), &repo())
}

fn error(result: vlaps_plugin_api::Result<StepOutcome>) -> String {
    format!("{:#}", result.expect_err("the step should fail"))
}

#[test]
fn a_well_child_steps_saves_restores_and_forks() {
    let mut world = fixture("well", 30.0).unwrap();
    assert_eq!(world.info().unwrap().tasks[0].name, "corridor");
    assert!(world.step(&[1.0, 0.0]).unwrap_err().to_string().contains("before the first reset"));
    world.reset(0, 0).unwrap();
    let saved = world.save_state().unwrap();
    world.step(&[1.0, 0.0, 1.0, 0.0]).unwrap();
    let moved = world.observe(&[]).unwrap().vector("agent_pos").unwrap().to_vec();
    assert!((moved[0] - 0.16).abs() < 1e-6, "{moved:?}");
    let mut fork = world.fork().unwrap();
    assert_eq!(fork.observe(&[]).unwrap().vector("agent_pos").unwrap(), moved.as_slice());
    world.restore_state(&saved).unwrap();
    assert!((world.observe(&[]).unwrap().vector("agent_pos").unwrap()[0] - 0.1).abs() < 1e-6);
    assert!(world.step(&[f32::NAN, 0.0]).unwrap_err().to_string().contains("not finite"));
}

#[test]
fn a_dying_child_is_named_with_its_status_and_stderr_and_the_next_reset_starts_another() {
    let mut world = fixture("die", 30.0).unwrap();
    world.reset(0, 1).unwrap();
    let message = error(world.step(&[1.0, 0.0]));
    assert!(message.contains("LIBERO's env (child process"), "{message}");
    assert!(message.contains("exit status: 3") && message.contains("dying on purpose"), "{message}");
    // The episode is lost; the world is not.
    assert!(world.step(&[1.0, 0.0]).unwrap_err().to_string().contains("before the first reset"));
    world.reset(0, 0).unwrap();
    assert_eq!(world.step(&[1.0, 0.0]).unwrap().steps_executed, 1);
}

#[test]
fn a_hanging_child_is_stopped_after_timeout_s() {
    // Long enough for a Python child to start on a loaded machine (its `hello` has the same bound).
    let mut world = fixture("hang", 3.0).unwrap();
    world.reset(0, 1).unwrap();
    let message = error(world.step(&[1.0, 0.0]));
    assert!(message.contains("did not answer `step` within 3 s (timeout_s) and was stopped"), "{message}");
    world.reset(0, 2).unwrap();
    assert!(world.step(&[1.0, 0.0]).is_ok());
}

#[test]
fn a_python_error_gives_its_last_line_and_the_traceback() {
    let mut world = fixture("raise", 30.0).unwrap();
    world.reset(0, 1).unwrap();
    let message = error(world.step(&[1.0, 0.0]));
    assert!(message.starts_with("LIBERO's env failed in `step`: ValueError: a deliberate error in step"), "{message}");
    assert!(message.contains("Traceback"), "{message}");
    // A Python error leaves the child running: the episode can go on.
    world.reset(0, 0).unwrap();
    assert!(world.step(&[1.0, 0.0]).is_ok());
}

#[test]
fn bad_paths_and_timeouts_are_named() {
    let mut config = Config { python: Some("no/such/python".into()), server: None, ..fixture_config("well", 5.0) };
    let message = LiberoEnv::new(config.clone(), &repo()).err().unwrap();
    assert!(message.contains("python = ") && message.contains("no/such/python: no such file"), "{message}");
    config.python = None;
    config.timeout_s = 0.0;
    assert!(LiberoEnv::new(config, &repo()).err().unwrap().contains("timeout_s = 0"));
}
