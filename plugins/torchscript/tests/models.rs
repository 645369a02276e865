//! The plugin on small TorchScript models made by tools/train/make_fixtures.py
//! (run with the venv tools/setup installs).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use vlaps_plugin_api::{parse_plugin_config, Image, NamedVector, Observation, Vla};
use vlaps_plugin_torchscript::{Config, TorchVla};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn fixtures() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("torchscript-fixtures");
        let python = repo().join(".deps/torch-venv/bin/python");
        let status = std::process::Command::new(&python)
            .arg(repo().join("tools/train/make_fixtures.py"))
            .arg(&dir)
            .status()
            .unwrap_or_else(|e| panic!("{}: {e} (run tools/setup)", python.display()));
        assert!(status.success(), "make_fixtures.py failed");
        dir
    })
}

fn load(name: &str, extra: &str) -> Result<TorchVla, String> {
    let config: Config = parse_plugin_config(&format!("model = \"{name}.pt\"\n{extra}")).unwrap();
    TorchVla::load(&config, fixtures())
}

fn observation(brightness: u8, eef: [f32; 3]) -> Observation {
    Observation {
        images: vec![Image { name: "agentview".into(), height: 8, width: 8, pixels: vec![brightness; 8 * 8 * 3] }],
        vectors: vec![NamedVector { name: "eef_pos".into(), values: eef.to_vec() }],
    }
}

fn predict(vla: &mut TorchVla, batch: &[Observation], instruction: &str) -> Vec<f32> {
    vla.predict(batch, instruction, 0).unwrap()
}

#[test]
fn a_batch_equals_single_predictions() {
    let mut vla = load("good", "").unwrap();
    let spec = vla.spec().unwrap();
    assert_eq!((spec.chunk_len, spec.action_dim), (4, 7));
    assert_eq!(spec.images, vec!["agentview".to_string()]);
    let batch = [observation(10, [0.1, 0.2, 0.3]), observation(200, [-0.5, 0.0, 0.9]), observation(90, [0.0; 3])];
    let together = predict(&mut vla, &batch, "pick up the cube");
    assert_eq!(together.len(), 3 * 28);
    for (i, o) in batch.iter().enumerate() {
        let alone = predict(&mut vla, std::slice::from_ref(o), "pick up the cube");
        for (a, b) in alone.iter().zip(&together[i * 28..(i + 1) * 28]) {
            assert!((a - b).abs() < 1e-5, "row {i}: {a} vs {b}");
        }
    }
    // Outputs in [-1, 1] are de-normalized to the contract's [-2, 2].
    assert!(together.iter().all(|x| x.abs() <= 2.0));
    assert!(together.iter().any(|x| x.abs() > 1.0 || x.abs() < 1.0));
    // The instruction reaches the model.
    let other = predict(&mut vla, &batch[..1], "pick");
    assert_ne!(other.as_slice(), &together[..28]);
}

#[test]
fn the_contract_says_whether_the_host_may_cache() {
    assert!(load("good", "").unwrap().spec().unwrap().deterministic);
    assert!(!load("stochastic", "").unwrap().spec().unwrap().deterministic);
}

#[test]
fn a_dict_output_with_actions_is_accepted() {
    let mut vla = load("dict", "").unwrap();
    assert_eq!(predict(&mut vla, &[observation(1, [0.0; 3])], "go").len(), 28);
}

#[test]
fn contract_breaches_are_clear_errors() {
    let err = |name: &str| load(name, "").err().unwrap();
    let e = err("missing");
    assert!(e.contains("model file not found") && e.contains("missing.pt"), "{e}");
    let e = err("corrupt");
    assert!(e.contains("corrupt.pt") && e.contains("not a loadable TorchScript model"), "{e}");
    let e = err("wrong_shape");
    assert!(e.contains("returns shape [2, 3, 7]") && e.contains("[2, 4, 7]"), "{e}");
    let e = err("wrong_inputs");
    assert!(e.contains("rejected a probe batch") && e.contains("u8 [B, 3, 8, 8]"), "{e}");
    // Observations that do not fit the contract.
    let mut vla = load("good", "").unwrap();
    let mut small = observation(1, [0.0; 3]);
    small.images[0].height = 4;
    let e = vla.predict(&[small], "", 0).unwrap_err().to_string();
    assert!(e.contains("4x8") && e.contains("8x8"), "{e}");
    let mut blind = observation(1, [0.0; 3]);
    blind.images = Vec::new();
    let e = vla.predict(&[blind], "", 0).unwrap_err().to_string();
    assert!(e.contains("camera 'agentview'"), "{e}");
}

#[test]
fn nan_outputs_come_back_for_the_host_to_refuse() {
    let mut vla = load("nan", "").unwrap();
    assert!(predict(&mut vla, &[observation(1, [0.0; 3])], "go").iter().all(|x| x.is_nan()));
}

#[test]
fn a_value_output_is_one_number_in_0_1_per_observation_batched_or_not() {
    assert!(!load("good", "").unwrap().spec().unwrap().value, "no value unless the contract says so");
    let e = load("good", "").unwrap().values(&[observation(1, [0.0; 3])], "go").unwrap_err().to_string();
    assert!(e.contains("declares no value"), "{e}");
    let mut vla = load("valued", "").unwrap();
    assert!(vla.spec().unwrap().value);
    let batch = [observation(10, [0.1, 0.2, 0.3]), observation(200, [-0.5, 0.0, 0.9]), observation(90, [3.0; 3])];
    let together = vla.values(&batch, "go").unwrap();
    assert_eq!(together.len(), 3);
    assert!(together.iter().all(|v| (0.0..=1.0).contains(v)), "{together:?}");
    assert!(together.windows(2).any(|w| w[0] != w[1]), "the value depends on the observation: {together:?}");
    for (i, o) in batch.iter().enumerate() {
        let alone = vla.values(std::slice::from_ref(o), "go").unwrap();
        assert!((alone[0] - together[i]).abs() < 1e-6, "row {i}: {} vs {}", alone[0], together[i]);
    }
    // The chunks are the same model's as without a value.
    assert_eq!(vla.predict(&batch, "go", 0).unwrap().len(), 3 * 28);
}

#[test]
fn a_declared_value_that_breaks_the_contract_is_refused_at_load() {
    let e = load("value_wrong_shape", "").err().unwrap();
    assert!(e.contains("value returns shape [2, 1]") && e.contains("expected [2]"), "{e}");
    let e = load("value_missing", "").err().unwrap();
    assert!(e.contains("\"value\": true") && e.contains("value"), "{e}");
}
