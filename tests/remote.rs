//! The `remote` VLA plugin against real policy servers: tools/serve (serving
//! the shipped TorchScript policies and a Python model) and a minimal server
//! built on openpi-client's codec with openpi's framing. Needs the torch venv
//! with openpi-client (tools/setup).

mod common;
#[path = "common/policy_server.rs"]
mod policy_server;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::{records, repo, run_info, scratch, summary, toy_config};
use policy_server::{python, Server};

fn run(name: &str, config: &str, sets: &[String]) -> (common::Output, PathBuf) {
    let out = scratch(name);
    let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
    (common::run(config, &out, &["--quiet"], &sets), out)
}

/// Records without what depends on the plugins' identity (fingerprints and
/// the action files named after them, the plugins' own counters).
fn comparable(out: &Path) -> Vec<serde_json::Value> {
    let mut records = records(out);
    for r in &mut records {
        let r = r.as_object_mut().unwrap();
        for key in ["fingerprint", "actions_file", "vla_counters"] {
            r.remove(key);
        }
    }
    records
}

/// Every saved action file of a run, by episode key.
fn actions(out: &Path) -> Vec<(String, Vec<u8>)> {
    records(out)
        .iter()
        .map(|r| {
            (
                r["key"].as_str().unwrap().to_string(),
                std::fs::read(out.join(r["actions_file"].as_str().unwrap())).unwrap(),
            )
        })
        .collect()
}

/// Runs `config` in process and through `remote` (the `remote_sets` on top)
/// and asserts the same episodes, action for action.
fn assert_same_episodes(name: &str, config: &str, sets: &[&str], remote_sets: &[String]) {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).chain(["experiment.save_actions=true".into()]).collect();
    let (local, local_out) = run(&format!("{name}-local"), config, &sets);
    assert_eq!(local.code, 0, "{}", local.stderr);
    let (remote, remote_out) = run(&format!("{name}-remote"), config, &[&sets[..], remote_sets].concat());
    assert_eq!(remote.code, 0, "{}", remote.stderr);
    let info = run_info(&remote_out);
    assert_eq!(info["variants"][0]["plugins"][1]["name"], "vlaps-plugin-remote");
    assert_eq!(comparable(&local_out), comparable(&remote_out));
    assert_eq!(actions(&local_out), actions(&remote_out));
    assert!(summary(&remote_out)["modes"]["vlaps"]["mean_vla_computed"].as_f64().unwrap() > 0.0);
}

/// The remote plugin's table for tools/serve's TorchScript layout.
fn remote_table(url: &str, vectors: &[&str]) -> Vec<String> {
    let vectors: Vec<String> = vectors.iter().map(|v| format!("\"{v}\"")).collect();
    vec![
        "vla.plugin=\"remote\"".into(),
        format!(
            "vla.config={{ url = \"{url}\", chunk_len = 4, action_dim = 7, state = [{{ key = \"observation/state\", vectors = [{}] }}] }}",
            vectors.join(", ")
        ),
    ]
}

#[test]
fn a_torchscript_policy_served_by_tools_serve_gives_the_same_episodes_as_in_process() {
    // The Panda experiment's policy reads two cameras and five state vectors.
    let dir = scratch("serve-panda");
    let server = Server::start(
        "tools/serve/serve.py",
        &["--torchscript", "configs/panda/policy/step_500/policy.pt", "--batch-max", "8"],
        &dir,
    );
    let mut table = remote_table(
        &server.url(),
        &["eef_pos", "eef_axis_angle", "gripper_qpos", "object_pos/cube", "object_pos/plate"],
    );
    table[1] = table[1].replace(
        "state = [",
        "images = [{ key = \"observation/images/agentview\", camera = \"agentview\" }, \
         { key = \"observation/images/robot0_eye_in_hand\", camera = \"robot0_eye_in_hand\" }], state = [",
    );
    let config = repo().join("configs/panda.toml").display().to_string();
    // Four leaves per batch: the batch extension carries batches of several observations.
    let sets = [
        "experiment.init_states=[0, 1]",
        "search.iterations=6",
        "episode.max_steps=24",
        "search.parallel_leaves=4",
        "episode.time_limit_s=inf",
    ];
    assert_same_episodes("serve-panda", &config, &sets, &table);
}

/// Needs the exported LIBERO task (`tools/libero/setup libero_object/0`); CI
/// runs it after the export: `cargo test --release --test remote -- --ignored`.
#[test]
#[ignore]
fn the_quickstart_through_remote_gives_the_same_episodes_as_in_process() {
    let dir = scratch("serve-quickstart");
    let server = Server::start(
        "tools/serve/serve.py",
        &["--torchscript", "configs/libero/policy/step_1200/policy.pt", "--batch-max", "64"],
        &dir,
    );
    let quickstart = repo().join("configs/quickstart.toml").display().to_string();
    let sets = ["experiment.init_states=[0, 2]", "search.iterations=10", "episode.time_limit_s=inf"];
    // configs/quickstart-remote.toml is the quickstart with this plugin table.
    let remote = repo().join("configs/quickstart-remote.toml").display().to_string();
    let (shipped, shipped_out) = run(
        "serve-quickstart-shipped",
        &remote,
        &[
            sets.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
            vec![format!("vla.config.url=\"{}\"", server.url()), "experiment.save_actions=true".into()],
        ]
        .concat(),
    );
    assert_eq!(shipped.code, 0, "{}", shipped.stderr);
    let (local, local_out) = run(
        "serve-quickstart-local",
        &quickstart,
        &[sets.iter().map(|s| s.to_string()).collect::<Vec<_>>(), vec!["experiment.save_actions=true".into()]].concat(),
    );
    assert_eq!(local.code, 0, "{}", local.stderr);
    let strip = |out: &Path| -> Vec<serde_json::Value> {
        comparable(out)
            .into_iter()
            .map(|mut r| {
                r.as_object_mut().unwrap().remove("variant");
                r
            })
            .collect()
    };
    assert_eq!(strip(&local_out), strip(&shipped_out));
    assert_eq!(actions(&local_out), actions(&shipped_out));
}

#[test]
fn the_remote_plugin_talks_to_a_minimal_openpi_server() {
    // The toy world's noise-free policy, in process (toy-vla) and served by a
    // server made of openpi-client's msgpack_numpy and openpi's framing.
    let dir = scratch("openpi-minimal");
    let server = Server::start("tests/servers/openpi_minimal.py", &[], &dir);
    let table = vec![
        "vla.plugin=\"remote\"".to_string(),
        format!(
            "vla.config={{ url = \"{}\", chunk_len = 4, action_dim = 2, prompt = \"\", \
             state = [{{ key = \"agent_pos\", vectors = [\"agent_pos\"] }}, {{ key = \"goal_pos\", vectors = [\"goal_pos\"] }}] }}",
            server.url()
        ),
    ];
    let sets =
        ["vla.config.noise=0.0", "experiment.init_states=\"0..3\"", "search.iterations=20", "experiment.workers=1"];
    assert_same_episodes("openpi-minimal", &toy_config(), &sets, &table);
}

#[test]
fn openpis_own_client_talks_to_tools_serve() {
    let dir = scratch("openpi-client");
    let torchscript = Server::start(
        "tools/serve/serve.py",
        &["--torchscript", "configs/panda/policy/step_500/policy.pt", "--batch-max", "4"],
        &dir,
    );
    let python_model =
        Server::start("tools/serve/serve.py", &["--policy", "tools/serve/examples/openpi_libero.py:make"], &dir);
    let output = Command::new(python())
        .arg(repo().join("tests/servers/check_openpi_client.py"))
        .args([torchscript.port.to_string(), python_model.port.to_string()])
        .arg(repo().join("configs/panda/policy/step_500/policy.pt"))
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn images_are_preprocessed_byte_for_byte_as_openpis_image_tools_do() {
    use vlaps_plugin_remote::image::Rgb;
    let dir = scratch("image-tools");
    // Shrinking (LIBERO's 256 to 224), padding a wide and a tall image, enlarging.
    let cases =
        [(256, 256, 224, 224), (480, 640, 224, 224), (300, 120, 224, 224), (64, 48, 224, 224), (37, 100, 50, 80)];
    let mut state = 12345u64;
    let mut lines = Vec::new();
    let mut expected = Vec::new();
    for (i, &(h, w, out_h, out_w)) in cases.iter().enumerate() {
        let pixels: Vec<u8> = (0..h * w * 3)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (state >> 56) as u8
            })
            .collect();
        std::fs::write(dir.join(format!("{i}.raw")), &pixels).unwrap();
        lines.push(format!("{i} {h} {w} {out_h} {out_w}"));
        expected.push(Rgb { height: h, width: w, pixels }.rotate_180().resize_with_pad(out_h, out_w).pixels);
    }
    let script = format!(
        "import numpy as np, sys\nfrom openpi_client import image_tools\nd = sys.argv[1]\n\
         for line in {lines:?}:\n    i, h, w, oh, ow = map(int, line.split())\n    \
         img = np.fromfile(f'{{d}}/{{i}}.raw', dtype=np.uint8).reshape(h, w, 3)\n    \
         out = image_tools.convert_to_uint8(image_tools.resize_with_pad(np.ascontiguousarray(img[::-1, ::-1]), oh, ow))\n    \
         out.tofile(f'{{d}}/{{i}}.openpi')\n"
    );
    let status = Command::new(python()).args(["-c", &script]).arg(&dir).status().unwrap();
    assert!(status.success());
    for (i, ours) in expected.iter().enumerate() {
        let theirs = std::fs::read(dir.join(format!("{i}.openpi"))).unwrap();
        let differing = ours.iter().zip(&theirs).filter(|(a, b)| a != b).count();
        assert_eq!((ours.len(), differing), (theirs.len(), 0), "case {:?}", cases[i]);
    }
}

/// Runs the toy experiment's VLA-only episodes against a server that starts
/// misbehaving after `after` requests, and checks the run's end; its stderr
/// and episodes.jsonl.
fn misbehaving(mode: &str, after: u32, extra: &str, needles: &[&str]) -> (String, String) {
    let dir = scratch(&format!("misbehaving-{mode}"));
    let server =
        Server::start("tests/servers/openpi_minimal.py", &["--mode", mode, "--after", &after.to_string()], &dir);
    let table = vec![
        "vla.plugin=\"remote\"".to_string(),
        format!(
            "vla.config={{ url = \"{}\", chunk_len = 4, action_dim = 2, prompt = \"\", retries = 1, backoff_s = 0.05{extra}, \
             state = [{{ key = \"agent_pos\", vectors = [\"agent_pos\"] }}, {{ key = \"goal_pos\", vectors = [\"goal_pos\"] }}] }}",
            server.url()
        ),
    ];
    let sets = [
        &[
            "experiment.modes=[\"vla_only\"]".to_string(),
            "experiment.init_states=\"0..10\"".into(),
            "experiment.workers=1".into(),
        ][..],
        &table,
    ]
    .concat();
    let (output, out) = run(&format!("misbehaving-{mode}-run"), &toy_config(), &sets);
    assert_ne!(output.code, 0, "{mode}: the run must fail:\n{}", output.stderr);
    for needle in [
        &[server.url().as_str(), "sent a request of 1 observation (agent_pos float32 [2], goal_pos float32 [2])"][..],
        needles,
    ]
    .concat()
    {
        assert!(output.stderr.contains(needle), "{mode}: no '{needle}' in:\n{}", output.stderr);
    }
    let kept = records(&out);
    assert!(
        !kept.is_empty() && kept.len() < 20,
        "{mode}: the episodes finished before the failure are kept: {}",
        kept.len()
    );
    (output.stderr, std::fs::read_to_string(out.join("episodes.jsonl")).unwrap_or_default())
}

#[test]
fn a_misbehaving_server_is_a_clear_error_and_the_finished_episodes_are_kept() {
    misbehaving("traceback", 30, "", &["the server reported an error", "RuntimeError: injected failure in the policy"]);
    misbehaving("wrong-shape", 30, "", &["\"actions\" has shape [4, 1], expected (T >= 4, A > 1)"]);
    misbehaving("nan", 30, "", &["\"actions\" holds a non-finite value (NaN) at observation 0, step 0, dimension 0"]);
    misbehaving("no-actions", 30, "", &["the response has no \"actions\" (a map with keys [\"action\"])"]);
    misbehaving("hang", 30, ", timeout_s = 0.5", &["no answer within timeout_s = 0.5 (after 2 attempts)"]);
    // timeout_s bounds the response, not each read: pings do not hold a call.
    misbehaving("ping", 30, ", timeout_s = 0.5", &["no answer within timeout_s = 0.5 (after 2 attempts)"]);
    misbehaving("exit", 30, "", &["cannot connect", "(after 2 attempts)"]);
    // A whole frame dripped one byte every 0.2 s is no answer within 0.5 s either.
    misbehaving("drip", 30, ", timeout_s = 0.5", &["no answer within timeout_s = 0.5 (after 2 attempts)"]);
    // Shapes whose product overflows, one of them wrapping around to the data's size.
    misbehaving("huge-shape", 30, "", &["shape [4, 4611686018427387906] is too large to be held (32 bytes of data)"]);
    misbehaving(
        "wrapping-shape",
        30,
        "",
        &["shape [4611686018427387908, 2] is too large to be held (32 bytes of data)"],
    );
}

/// `check` against the server fixture in `mode` fails at start-up (exit 2) with `needle`.
fn refused_at_start_up(mode: &str, extra: &str, needle: &str) {
    let dir = scratch(&format!("misbehaving-{mode}"));
    let server = Server::start("tests/servers/openpi_minimal.py", &["--mode", mode], &dir);
    let vla = format!(
        "vla.config={{ url = \"{}\", chunk_len = 4, action_dim = 2, prompt = \"\", retries = 0{extra}, \
         state = [{{ key = \"agent_pos\", vectors = [\"agent_pos\"] }}] }}",
        server.url()
    );
    let out = common::host(&["check", "--config", &toy_config(), "--set", "vla.plugin=\"remote\"", "--set", &vla]);
    assert_eq!(out.code, 2, "{mode}: {}", out.stderr);
    assert!(out.stderr.contains(needle), "{mode}: no '{needle}' in:\n{}", out.stderr);
}

#[test]
fn a_server_that_never_completes_its_handshake_is_refused_within_timeout_s() {
    // The server would hold the metadata for an hour: the deadline ends the wait.
    refused_at_start_up("slow-handshake", ", timeout_s = 0.5", "no answer within timeout_s = 0.5");
}

#[test]
fn a_frame_header_claiming_2_to_the_62_bytes_is_an_error_not_an_allocation() {
    misbehaving("huge-frame", 30, "", &["larger than max_message_bytes = 67108864", "too long"]);
    misbehaving("huge-frame", 30, ", max_message_bytes = 4096", &["larger than max_message_bytes = 4096"]);
}

#[test]
fn a_huge_traceback_is_cut_to_its_end_without_escapes_and_metadata_must_be_a_map() {
    let (stderr, records) = misbehaving("huge-traceback", 30, "", &["bytes cut]", "the end"]);
    assert!(!stderr.contains('\u{1b}'), "terminal escapes are dropped");
    assert!(stderr.len() < 64 << 10, "{} bytes of stderr", stderr.len());
    assert!(records.len() < 1 << 20, "{} bytes of episodes.jsonl", records.len());

    refused_at_start_up("list-metadata", "", "the server's metadata frame is a list, expected a map");
}

#[test]
fn a_server_that_is_not_there_is_refused_at_start_up() {
    // A port nothing listens on: bind one, then free it.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let url = format!("ws://127.0.0.1:{port}");
    let table = [
        "vla.plugin=\"remote\"".to_string(),
        format!("vla.config={{ url = \"{url}\", chunk_len = 4, action_dim = 2, retries = 2, backoff_s = 0.01 }}"),
    ];
    let (output, _) = run("remote-refused", &toy_config(), &table);
    assert_eq!(output.code, 2, "{}", output.stderr);
    for needle in [url.as_str(), "cannot connect", "(after 3 attempts)", "[vla]"] {
        assert!(output.stderr.contains(needle), "no '{needle}' in:\n{}", output.stderr);
    }
}

#[test]
fn wss_is_refused_without_the_private_ca_and_accepted_with_it() {
    let dir = scratch("remote-tls");
    // A CA, and the server's certificate for 127.0.0.1 signed by it.
    let ca_key = rcgen::KeyPair::generate().unwrap();
    let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    let ca = ca_params.self_signed(&ca_key).unwrap();
    let server_key = rcgen::KeyPair::generate().unwrap();
    let server_params = rcgen::CertificateParams::new(vec!["127.0.0.1".to_string()]).unwrap();
    let issuer = rcgen::Issuer::new(ca_params, ca_key);
    let server_cert = server_params.signed_by(&server_key, &issuer).unwrap();
    let (ca_file, cert_file, key_file) = (dir.join("ca.pem"), dir.join("server.pem"), dir.join("server-key.pem"));
    std::fs::write(&ca_file, ca.pem()).unwrap();
    std::fs::write(&cert_file, server_cert.pem()).unwrap();
    std::fs::write(&key_file, server_key.serialize_pem()).unwrap();
    let tls = [cert_file.to_str().unwrap(), key_file.to_str().unwrap()];
    let server = Server::start("tests/servers/openpi_minimal.py", &[&["--tls"][..], &tls].concat(), &dir);
    let url = format!("wss://127.0.0.1:{}", server.port);
    let vla = |extra: &str| {
        format!(
            "vla.config={{ url = \"{url}\", chunk_len = 4, action_dim = 2, prompt = \"\", retries = 0{extra}, \
             state = [{{ key = \"agent_pos\", vectors = [\"agent_pos\"] }}, {{ key = \"goal_pos\", vectors = [\"goal_pos\"] }}] }}"
        )
    };
    let check = |table: String| {
        common::host(&["check", "--config", &toy_config(), "--set", "vla.plugin=\"remote\"", "--set", &table])
    };
    // Mozilla's roots do not vouch for a private CA: refused at start-up, not retried.
    let refused = check(vla(""));
    assert_eq!(refused.code, 2, "{}", refused.stderr);
    assert!(
        refused.stderr.contains("the TLS handshake failed") && refused.stderr.contains("ca_file"),
        "{}",
        refused.stderr
    );
    let missing = check(vla(", ca_file = \"no-such-ca.pem\""));
    assert!(
        missing.code == 2 && missing.stderr.contains("ca_file") && missing.stderr.contains("no-such-ca.pem"),
        "{}",
        missing.stderr
    );
    // With the CA, the same episodes as in process.
    let with_ca = vla(&format!(", ca_file = \"{}\"", ca_file.display()));
    let sets =
        ["vla.config.noise=0.0", "experiment.init_states=\"0..2\"", "search.iterations=20", "experiment.workers=1"];
    assert_same_episodes("remote-tls", &toy_config(), &sets, &["vla.plugin=\"remote\"".to_string(), with_ca]);
}
