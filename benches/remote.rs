//! Round-trip time per call of the `remote` plugin to tools/serve on loopback,
//! beside the in-process torchscript plugin running the same model:
//! state-only observations (the quickstart's policy) and two 224x224 images
//! (tools/serve/examples/openpi_libero.py exported to TorchScript), at batch 1,
//! 8 and 32; one request per batch (the batch extension) or one per
//! observation over 1 and 4 connections.
//!
//!     cargo bench --bench remote
//!
//! Both plugins are loaded from their libraries, as `vlaps-host` loads them.
//! Needs the torch venv (tools/setup). Medians over repeated calls.

#[path = "../tests/common/policy_server.rs"]
mod policy_server;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use abi_stable::std_types::{RSlice, RStr};
use policy_server::{python, Server};
use vlaps_plugin_api::abi::{AbiContext, AbiObservation, AbiVlaBox, PluginInstance, VlapsPluginRef};
use vlaps_plugin_api::{Image, NamedVector, Observation};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A built-in VLA plugin's library beside the host binary, created with `config_toml`.
fn load_vla(plugin: &str, config_toml: &str) -> AbiVlaBox {
    let library = Path::new(env!("CARGO_BIN_EXE_vlaps-host")).with_file_name(format!("libvlaps_plugin_{plugin}.so"));
    let header =
        abi_stable::library::lib_header_from_path(&library).unwrap_or_else(|e| panic!("{}: {e}", library.display()));
    let module = header.init_root_module::<VlapsPluginRef>().unwrap();
    let context = AbiContext { config_toml: config_toml.into(), base_dir: "/".into() };
    match module.create()(vlaps_plugin_api::PluginKind::Vla, &context).into_result() {
        Ok(PluginInstance::Vla(vla)) => vla,
        Ok(_) => panic!("{plugin} is not a VLA plugin"),
        Err(e) => panic!("{plugin}: {e}"),
    }
}

struct Model {
    name: &'static str,
    path: PathBuf,
    cameras: Vec<String>,
    vectors: Vec<(String, usize)>,
    chunk_len: u32,
}

impl Model {
    fn load(name: &'static str, path: PathBuf) -> Model {
        let contract: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path.with_extension("json")).unwrap()).unwrap();
        let names = |key: &str| {
            contract[key]
                .as_array()
                .unwrap()
                .iter()
                .map(|c| c["name"].as_str().unwrap().to_string())
                .collect::<Vec<_>>()
        };
        let dims = contract["state"].as_array().unwrap().iter().map(|s| s["dim"].as_u64().unwrap() as usize);
        Model {
            name,
            cameras: names("cameras"),
            vectors: names("state").into_iter().zip(dims).collect(),
            chunk_len: contract["chunk_len"].as_u64().unwrap() as u32,
            path,
        }
    }

    fn observation(&self, i: usize) -> Observation {
        Observation {
            images: self
                .cameras
                .iter()
                .map(|c| Image {
                    name: c.clone(),
                    height: 224,
                    width: 224,
                    pixels: (0..224 * 224 * 3).map(|p| ((p * 31 + i * 7) % 256) as u8).collect(),
                })
                .collect(),
            vectors: self
                .vectors
                .iter()
                .map(|(n, d)| NamedVector { name: n.clone(), values: (0..*d).map(|k| 0.01 * (i + k) as f32).collect() })
                .collect(),
        }
    }

    fn remote_config(&self, url: &str, connections: usize, batch: bool) -> String {
        let images: Vec<String> =
            self.cameras.iter().map(|c| format!("{{ key = \"observation/images/{c}\", camera = \"{c}\" }}")).collect();
        let vectors: Vec<String> = self.vectors.iter().map(|(n, _)| format!("\"{n}\"")).collect();
        format!(
            "url = \"{url}\"\nconnections = {connections}\nbatch = {batch}\nchunk_len = {}\naction_dim = 7\n\
             images = [{}]\nstate = [{{ key = \"observation/state\", vectors = [{}] }}]\n",
            self.chunk_len,
            images.join(", "),
            vectors.join(", ")
        )
    }
}

/// Median milliseconds per `predict` of `batch` observations.
fn time(vla: &mut AbiVlaBox, observations: &[Observation], calls: usize) -> f64 {
    let batch: Vec<AbiObservation> = observations.iter().map(AbiObservation::from).collect();
    let mut call = || {
        let instruction = RStr::from_str("pick up the alphabet soup and place it in the basket");
        vla.predict(RSlice::from_slice(&batch), instruction, 0).into_result().unwrap();
    };
    for _ in 0..5 {
        call();
    }
    let mut samples: Vec<f64> = (0..calls)
        .map(|_| {
            let start = Instant::now();
            call();
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

fn main() {
    let scratch = repo().join("target/bench-remote");
    std::fs::create_dir_all(&scratch).unwrap();
    let exported = scratch.join("two-camera");
    let status = Command::new(python())
        .arg(repo().join("tools/serve/examples/openpi_libero.py"))
        .arg("--export")
        .arg(&exported)
        .status()
        .unwrap();
    assert!(status.success());
    let models = [
        Model::load("state only (14 floats)", repo().join("configs/libero/policy/step_1200/policy.pt")),
        Model::load("two 224x224 images + 8 floats", exported.join("policy.pt")),
    ];
    println!(
        "{:<32} {:>5}  {:>11}  {:>14}  {:>14}  {:>14}  {:>10}",
        "observation", "batch", "in process", "remote batched", "remote 1 conn", "remote 4 conn", "overhead"
    );
    for model in &models {
        let model_path = model.path.display().to_string();
        let server =
            Server::start("tools/serve/serve.py", &["--torchscript", &model_path, "--batch-max", "32"], &scratch);
        let mut local = load_vla("torchscript", &format!("model = \"{}\"", model.path.display()));
        let remote = |connections: usize, batch: bool| {
            load_vla("remote", &model.remote_config(&server.url(), connections, batch))
        };
        let (mut batched, mut single, mut pooled) = (remote(1, true), remote(1, false), remote(4, false));
        for batch in [1usize, 8, 32] {
            let observations: Vec<Observation> = (0..batch).map(|i| model.observation(i)).collect();
            let calls = if model.cameras.is_empty() { 300 } else { 60 } / batch.min(8);
            let in_process = time(&mut local, &observations, calls);
            let through_batch = time(&mut batched, &observations, calls);
            let one = time(&mut single, &observations, calls);
            let four = time(&mut pooled, &observations, calls);
            println!(
                "{:<32} {batch:>5}  {in_process:>8.3} ms  {through_batch:>11.3} ms  {one:>11.3} ms  {four:>11.3} ms  {:>7.3} ms",
                model.name,
                through_batch - in_process
            );
        }
    }
    println!("overhead: remote batched minus in process, per call; medians; one run on this machine");
}
