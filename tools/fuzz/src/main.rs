//! `vlaps-fuzz`: feeds mutated inputs to the decoders that read what comes
//! from outside the host, for a bounded time, on stable Rust (cargo-fuzz needs
//! nightly). A target passes when no input makes its decoder panic or ask for
//! an allocation far beyond the input's size; either failure names the
//! target, the seed and the case, and writes the input to
//! `target/fuzz-failures/` (a panic) so that `--seed S --case N` reproduces it.
//!
//!     vlaps-fuzz [--seconds 20] [--seed 1] [--target wire|npy|config]...
//!
//! Inputs are the corpus (valid frames, arrays and the shipped configs) with
//! bytes flipped, inserted, deleted, duplicated and cut, and with tokens of
//! the format spliced in.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use vlaps_plugin_api::rng::Rng;
use vlaps_wire::{Array, Dtype, Field};

/// The largest single allocation a decoder may ask for while fuzzing: far
/// beyond any input here (at most 256 KiB), far below a machine's memory.
const MAX_ALLOCATION: usize = 64 << 20;

/// Aborts, naming the case, on an allocation over [`MAX_ALLOCATION`] while a
/// case runs.
struct Guard;

static IN_CASE: AtomicBool = AtomicBool::new(false);
static LARGEST: AtomicUsize = AtomicUsize::new(0);
/// The case running, for the abort's message (which cannot allocate to find it).
static CASE: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Guard {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        check(new_size);
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

fn check(size: usize) {
    if IN_CASE.load(Ordering::Relaxed) {
        LARGEST.fetch_max(size, Ordering::Relaxed);
        if size > MAX_ALLOCATION {
            // No allocation may happen here: the message is formatted on the stack.
            let mut buffer = [0u8; 160];
            let mut message = &mut buffer[..];
            let _ = write!(
                message,
                "\nvlaps-fuzz: case {} asked for {size} bytes at once (at most {MAX_ALLOCATION}); rerun it with --case\n",
                CASE.load(Ordering::Relaxed)
            );
            let written = 160 - message.len();
            // SAFETY: write(2) on stderr from a buffer that outlives the call.
            unsafe { libc_write(2, buffer.as_ptr(), written) };
            std::process::abort();
        }
    }
}

extern "C" {
    #[link_name = "write"]
    fn libc_write(fd: i32, buf: *const u8, count: usize) -> isize;
}

#[global_allocator]
static GLOBAL: Guard = Guard;

/// One decoder under test.
struct Target {
    name: &'static str,
    corpus: Vec<Vec<u8>>,
    /// Fragments of the format to splice into inputs.
    tokens: &'static [&'static [u8]],
    run: fn(&[u8]),
}

fn targets(scratch: &Path) -> Vec<Target> {
    let frame = vlaps_wire::encode_request(&[
        ("observation/state".into(), Field::Array(Array::floats(Dtype::F32, vec![2, 4], &[0.5; 8]))),
        ("prompt".into(), Field::Text("put the bowl on the plate".into())),
        ("batch".into(), Field::Texts(vec!["a".into(), "b".into()])),
        ("seed".into(), Field::Int(7)),
        ("meta".into(), Field::Map(vec![("ok".into(), Field::Bool(true))])),
    ]);
    let mut framed = Vec::new();
    vlaps_wire::write_frame(&mut framed, &frame).expect("writing to a Vec");
    let npy = vec![
        vlaps_npy::encode(&[3, 4, 2], &[0.25; 24], vlaps_npy::Dtype::F32),
        vlaps_npy::encode(&[5], &[1.0; 5], vlaps_npy::Dtype::F64),
    ];
    let configs = std::fs::read_dir(repo().join("configs"))
        .map(|dir| {
            dir.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "toml"))
                .filter_map(|p| std::fs::read(p).ok())
                .collect()
        })
        .unwrap_or_default();
    CONFIG_FILE.set(scratch.join("fuzz.toml")).expect("set once");
    vec![
        Target {
            name: "wire",
            corpus: vec![frame, framed],
            tokens: &[
                b"\xdd\xff\xff\xff\xff",
                b"\xdf\xff\xff\xff\xff",
                b"\xc6\xff\xff\xff\xff",
                b"\xff\xff\xff\x3f",
                b"__ndarray__",
                b"shape",
                b"<f4",
                b"\xcf\xff\xff\xff\xff\xff\xff\xff\xff",
            ],
            run: |input| {
                if let Ok(Some(frame)) = vlaps_wire::read_frame(&mut &input[..]) {
                    let _ = vlaps_wire::decode(&frame);
                }
                if let Ok(value) = vlaps_wire::decode(input) {
                    let _ = vlaps_wire::summarize(&value);
                    for (_, entry) in value.as_map().into_iter().flatten() {
                        let _ = vlaps_wire::decode_array(entry);
                    }
                }
            },
        },
        Target {
            name: "npy",
            corpus: npy,
            tokens: &[
                b"'shape': (4611686018427387968, 4, 2)",
                b"'descr': '<f8'",
                b"'fortran_order': True",
                b"\x93NUMPY\x02\x00",
                b"\xff\xff\xff\xff",
                b"(0,)",
            ],
            run: |input| {
                let _ = vlaps_npy::parse(input);
            },
        },
        Target {
            name: "config",
            corpus: configs,
            tokens: &[
                b"[sweep]\n\"search.iterations\" = [1, 2]\n",
                b"init_states = \"0..4000000000\"\n",
                b"extends = \"toy.toml\"\n",
                b"extends = \"/dev/zero\"\n",
                b"[[",
                b"\"\"\"",
                b"= { a = [",
                b"\n[experiment]\nseeds = [0, 0]\n",
                b"wait_steps = 4000000000\n",
                b"1e999",
            ],
            run: |input| {
                let path = CONFIG_FILE.get().expect("set at start");
                std::fs::write(path, input).expect("the scratch file is writable");
                let _ = vlaps_config::load(path, &[]);
                // The same text's first line as a --set over the file.
                if let Some(line) = std::str::from_utf8(input).ok().and_then(|t| t.lines().next()) {
                    let _ = vlaps_config::load(path, &[line.to_string()]);
                }
            },
        },
    ]
}

static CONFIG_FILE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// One mutated input: a corpus entry with one to eight edits.
fn mutate(target: &Target, rng: &mut Rng) -> Vec<u8> {
    let mut input = target.corpus[rng.below(target.corpus.len())].clone();
    for _ in 0..1 + rng.below(8) {
        let at = rng.below(input.len() + 1);
        match rng.below(6) {
            0 if !input.is_empty() => {
                let last = input.len() - 1;
                input[at.min(last)] ^= 1 << rng.below(8);
            }
            1 => input.insert(at, rng.next_u64() as u8),
            2 if at < input.len() => drop(input.drain(at..(at + 1 + rng.below(16)).min(input.len()))),
            3 => input.truncate(at),
            4 => {
                let token = target.tokens[rng.below(target.tokens.len())];
                input.splice(at..at, token.iter().copied());
            }
            _ => {
                let end = (at + rng.below(64)).min(input.len());
                let piece = input[at..end].to_vec();
                input.splice(at..at, piece);
            }
        }
    }
    input.truncate(256 << 10);
    input
}

struct Options {
    seconds: f64,
    seed: u64,
    targets: Vec<String>,
    case: Option<u64>,
}

fn options() -> Result<Options, String> {
    let mut options = Options { seconds: 20.0, seed: 1, targets: Vec::new(), case: None };
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        let mut value = |name: &str| args.next().ok_or(format!("{name} needs a value"));
        match arg.as_str() {
            "--seconds" => options.seconds = value("--seconds")?.parse().map_err(|_| "--seconds: a number")?,
            "--seed" => options.seed = value("--seed")?.parse().map_err(|_| "--seed: an integer")?,
            "--case" => options.case = Some(value("--case")?.parse().map_err(|_| "--case: an integer")?),
            "--target" => options.targets.push(value("--target")?),
            other => return Err(format!("unexpected argument `{other}`; usage: vlaps-fuzz [--seconds S] [--seed N] [--target wire|npy|config]... [--case N]")),
        }
    }
    Ok(options)
}

fn main() -> std::process::ExitCode {
    let options = match options() {
        Ok(options) => options,
        Err(e) => {
            eprintln!("error: {e}");
            return std::process::ExitCode::from(2);
        }
    };
    let scratch = repo().join("target/fuzz-scratch");
    std::fs::create_dir_all(&scratch).expect("target/ is writable");
    // Panics are caught and reported per case; the default hook would print each.
    std::panic::set_hook(Box::new(|_| {}));
    let mut failed = false;
    for target in targets(&scratch) {
        if !options.targets.is_empty() && !options.targets.iter().any(|t| t == target.name) {
            continue;
        }
        let mut rng = Rng::derive(options.seed, target.name.len() as u64);
        let deadline = Instant::now() + Duration::from_secs_f64(options.seconds);
        let (mut cases, started) = (0u64, Instant::now());
        LARGEST.store(0, Ordering::Relaxed);
        while options.case.map_or(Instant::now() < deadline, |last| cases <= last) {
            let input = mutate(&target, &mut rng);
            if options.case.is_some_and(|last| cases < last) {
                cases += 1;
                continue;
            }
            CASE.store(cases, Ordering::Relaxed);
            IN_CASE.store(true, Ordering::Relaxed);
            let outcome = std::panic::catch_unwind(|| (target.run)(&input));
            IN_CASE.store(false, Ordering::Relaxed);
            if outcome.is_err() {
                let dir = repo().join("target/fuzz-failures");
                let _ = std::fs::create_dir_all(&dir);
                let file = dir.join(format!("{}-seed{}-case{cases}.bin", target.name, options.seed));
                let _ = std::fs::write(&file, &input);
                eprintln!(
                    "\n{}: case {cases} (--seed {} --case {cases}) panicked; its input is {}",
                    target.name,
                    options.seed,
                    file.display()
                );
                failed = true;
                break;
            }
            cases += 1;
        }
        eprintln!(
            "{}: {cases} cases in {:.1} s, no panic, largest allocation {} bytes",
            target.name,
            started.elapsed().as_secs_f64(),
            LARGEST.load(Ordering::Relaxed)
        );
    }
    if failed {
        std::process::ExitCode::FAILURE
    } else {
        std::process::ExitCode::SUCCESS
    }
}
