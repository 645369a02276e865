//! Finding, loading and instantiating plugin libraries.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use abi_stable::library::{lib_header_from_path, LibraryError};
use abi_stable::sabi_types::VersionNumber;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use vlaps_config::PluginSpec;
use vlaps_plugin_api::abi::{AbiContext, PluginInstance, VlapsPluginRef};
use vlaps_plugin_api::{ChunkDistance, PluginContext, PluginKind, SelectionRule, Vla, WorldModel, API_VERSION};

use crate::boundary::{Boundary, CallWatch, HostDistance, HostSelection, HostVla, HostWorld};

/// `--verbose`: show abi_stable's whole layout report when a plugin's types differ.
pub static VERBOSE: AtomicBool = AtomicBool::new(false);

/// What is recorded of each plugin with the results.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PluginRecord {
    pub section: String,
    pub kind: String,
    pub name: String,
    pub version: String,
    pub path: PathBuf,
    /// SHA-256 of the library file: a rebuilt plugin is told apart from the one a run started with.
    pub sha256: String,
}

impl PluginRecord {
    /// "plugin NAME VERSION ([section] PATH)", as errors name it.
    pub fn describe(&self) -> String {
        format!("plugin {} {} ([{}] {})", self.name, self.version, self.section, self.path.display())
    }
}

/// A loaded plugin library and the table its instances are created from.
#[derive(Clone)]
pub struct LoadedPlugin {
    module: VlapsPluginRef,
    /// The plugin of the library that the section uses.
    kind: PluginKind,
    context: AbiContext,
    timeout: Option<Duration>,
    pub record: PluginRecord,
}

impl LoadedPlugin {
    fn boundary(&self, watch: &Arc<CallWatch>) -> Boundary {
        Boundary { plugin: Arc::new(self.record.clone()), timeout: self.timeout, watch: watch.clone() }
    }

    pub fn world(&self, watch: &Arc<CallWatch>) -> Result<Box<dyn WorldModel>> {
        match self.instantiate()? {
            PluginInstance::WorldModel(inner) => Ok(Box::new(HostWorld { inner, boundary: self.boundary(watch) })),
            _ => unreachable!("instantiate checks the kind"),
        }
    }

    pub fn vla(&self, watch: &Arc<CallWatch>) -> Result<Box<dyn Vla>> {
        match self.instantiate()? {
            PluginInstance::Vla(inner) => Ok(Box::new(HostVla { inner, boundary: self.boundary(watch) })),
            _ => unreachable!("instantiate checks the kind"),
        }
    }

    pub fn distance(&self, watch: &Arc<CallWatch>) -> Result<Box<dyn ChunkDistance>> {
        match self.instantiate()? {
            PluginInstance::ChunkDistance(inner) => {
                Ok(Box::new(HostDistance { inner, boundary: self.boundary(watch) }))
            }
            _ => unreachable!("instantiate checks the kind"),
        }
    }

    pub fn selection(&self, watch: &Arc<CallWatch>) -> Result<Box<dyn SelectionRule>> {
        match self.instantiate()? {
            PluginInstance::SelectionRule(inner) => {
                Ok(Box::new(HostSelection { inner, boundary: self.boundary(watch) }))
            }
            _ => unreachable!("instantiate checks the kind"),
        }
    }

    /// A fresh instance; each worker thread makes its own.
    fn instantiate(&self) -> Result<PluginInstance> {
        let instance = (self.module.create())(self.kind, &self.context).into_result().map_err(|e| {
            anyhow!("[{}] plugin {} ({}): {e}", self.record.section, self.record.name, self.record.path.display())
        })?;
        let expected = self.kind;
        if instance.kind() != expected {
            bail!(
                "[{}] plugin {} declared kind {} but created a {} instance",
                self.record.section,
                self.record.name,
                expected.describe(),
                instance.kind().describe()
            );
        }
        Ok(instance)
    }
}

/// Where built-in plugins are looked for: `$VLAPS_PLUGIN_DIR` (colon-separated),
/// then the host's own directory and its `deps/` (where `cargo test` leaves them).
pub fn search_dirs() -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> =
        std::env::var_os("VLAPS_PLUGIN_DIR").map(|v| std::env::split_paths(&v).collect()).unwrap_or_default();
    if let Some(exe_dir) = std::env::current_exe().ok().and_then(|p| p.parent().map(Path::to_path_buf)) {
        dirs.push(exe_dir.join("deps"));
        dirs.push(exe_dir);
    }
    dirs
}

pub fn library_file_name(builtin: &str) -> String {
    format!("libvlaps_plugin_{}.so", builtin.replace('-', "_"))
}

fn is_path(plugin: &str) -> bool {
    plugin.contains('/') || plugin.ends_with(".so")
}

/// The library file for a `plugin = "..."` value.
pub fn locate(plugin: &str, section: &str) -> Result<PathBuf> {
    if is_path(plugin) {
        let path = PathBuf::from(plugin);
        if !path.is_file() {
            bail!("[{section}] plugin library not found: {} (no such file)", path.display());
        }
        return Ok(path);
    }
    let file = library_file_name(plugin);
    let dirs = search_dirs();
    if let Some(explicit) = std::env::var_os("VLAPS_PLUGIN_DIR") {
        for dir in std::env::split_paths(&explicit) {
            if dir.join(&file).is_file() {
                return Ok(dir.join(&file));
            }
        }
    }
    // Of the host's directory and deps/, the newer copy: `cargo build` and
    // `cargo test` refresh different ones.
    let newest = dirs
        .iter()
        .map(|d| d.join(&file))
        .filter_map(|p| p.metadata().and_then(|m| m.modified()).ok().map(|t| (t, p)))
        .max_by_key(|(t, _)| *t);
    if let Some((_, path)) = newest {
        return Ok(path);
    }
    let mut known: Vec<String> = dirs
        .iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.strip_prefix("libvlaps_plugin_")?.strip_suffix(".so").map(|s| s.replace('_', "-"))
        })
        .collect();
    known.sort();
    known.dedup();
    let searched: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
    bail!(
        "[{section}] unknown plugin \"{plugin}\": no {file} in {}; built-in plugins found: {}. \
         Give a built-in name or a path to a plugin library (.so).",
        searched.join(", "),
        if known.is_empty() { "none (run `cargo build --workspace`)".into() } else { known.join(", ") }
    )
}

static LOADED: Mutex<Option<HashMap<PathBuf, VlapsPluginRef>>> = Mutex::new(None);

/// Loads a plugin library once per process (abi_stable never unloads them) and
/// checks its interface version, then its layout, against this host's.
pub fn load_module(path: &Path) -> Result<VlapsPluginRef> {
    let key = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    let mut loaded = LOADED.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(module) = loaded.get_or_insert_with(HashMap::new).get(&key) {
        return Ok(*module);
    }
    check_complete_elf(path)?;
    let header = lib_header_from_path(path).map_err(|e| describe_load_error(path, e))?;
    check_interface_version(path, header.version_strings())?;
    let module = header.init_root_module::<VlapsPluginRef>().map_err(|e| describe_load_error(path, e))?;
    loaded.get_or_insert_with(HashMap::new).insert(key, module);
    Ok(module)
}

/// A shared library cut short (a copy or download that stopped, a file being
/// rewritten) would be mapped past its end, and the dynamic loader dies of
/// SIGBUS on the first page that is not there. The ELF headers say how long
/// the file must be: its segments and, at its end, the section header table.
fn check_complete_elf(path: &Path) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    let unreadable = |e: std::io::Error| anyhow!("cannot read plugin library {}: {e}", path.display());
    let mut file = std::fs::File::open(path).map_err(unreadable)?;
    let length = file.metadata().map_err(unreadable)?.len();
    let mut header = [0u8; 64];
    // 64-bit little-endian ELF (what this host runs on); anything else is left to the loader.
    if length < 64 || file.read_exact(&mut header).is_err() || &header[..4] != b"\x7fELF" || header[4..6] != [2, 1] {
        return Ok(());
    }
    let u16_at = |bytes: &[u8], at: usize| u16::from_le_bytes([bytes[at], bytes[at + 1]]) as u64;
    let u64_at = |bytes: &[u8], at: usize| u64::from_le_bytes(bytes[at..at + 8].try_into().expect("8 bytes"));
    let (program_headers, entry_size, entries) = (u64_at(&header, 0x20), u16_at(&header, 0x36), u16_at(&header, 0x38));
    let (section_headers, section_size, sections) =
        (u64_at(&header, 0x28), u16_at(&header, 0x3a), u16_at(&header, 0x3c));
    let table_end = program_headers.saturating_add(entry_size * entries);
    let mut needed = section_headers.saturating_add(section_size * sections).max(table_end);
    if needed <= length && entry_size >= 40 {
        // Each segment's file range (p_offset at 8, p_filesz at 32 of its entry).
        let mut table = vec![0u8; (entry_size * entries) as usize];
        file.seek(SeekFrom::Start(program_headers)).and_then(|_| file.read_exact(&mut table)).map_err(unreadable)?;
        for entry in table.chunks_exact(entry_size as usize) {
            needed = needed.max(u64_at(entry, 8).saturating_add(u64_at(entry, 32)));
        }
    }
    if needed > length {
        bail!(
            "{} is cut short: {length} bytes, and its ELF headers need {needed}; rebuild or copy it again",
            path.display()
        );
    }
    Ok(())
}

/// The rule the README states: the same major version, and for `0.x` the same `x`.
/// Checked before abi_stable's own layout check, whose report of a newer
/// interface runs to thousands of lines.
fn check_interface_version(path: &Path, theirs: abi_stable::sabi_types::VersionStrings) -> Result<()> {
    let ours = VersionNumber::new(<VlapsPluginRef as abi_stable::library::RootModule>::VERSION_STRINGS)
        .expect("the interface crate's own version parses");
    let theirs =
        VersionNumber::new(theirs).map_err(|e| anyhow!("{}: unreadable interface version: {e}", path.display()))?;
    let compatible = theirs.major == ours.major && (ours.major != 0 || theirs.minor == ours.minor);
    if compatible {
        return Ok(());
    }
    let (newer, what_to_do) = if (theirs.major, theirs.minor) > (ours.major, ours.minor) {
        ("a newer", "update vlaps-host, or rebuild the plugin against the host's vlaps-plugin-api")
    } else {
        ("an older", "rebuild the plugin against the host's vlaps-plugin-api")
    };
    bail!(
        "{}: plugin built against vlaps-plugin-api {theirs}, this host has {API_VERSION} ({newer} interface): {what_to_do} {API_VERSION}",
        path.display()
    )
}

fn describe_load_error(path: &Path, error: LibraryError) -> anyhow::Error {
    let path = path.display();
    match error {
        LibraryError::OpenError { err, .. } => anyhow!("cannot load plugin library {path}: {err}"),
        LibraryError::GetSymbolError { .. } => {
            anyhow!("{path} is not a vlaps plugin: it exports no abi_stable root module (use vlaps_plugin_api::export_plugin!)")
        }
        LibraryError::AbiInstability(detail) => {
            let detail = if VERBOSE.load(Ordering::Relaxed) {
                format!("\n\nabi_stable's layout report:\n{detail}")
            } else {
                "\n(run with --verbose for abi_stable's layout report)".into()
            };
            anyhow!(
                "{path}: the plugin's interface types differ from this host's, though both say vlaps-plugin-api {API_VERSION} \
                 (an edited copy of the interface crate?): rebuild the plugin against the host's vlaps-plugin-api.{detail}"
            )
        }
        LibraryError::InvalidAbiHeader(_) => {
            anyhow!("{path} was built with an incompatible abi_stable release: rebuild it against vlaps-plugin-api {API_VERSION}")
        }
        other => anyhow!("cannot load plugin {path}: {other}"),
    }
}

pub fn sha256_of(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect())
}

/// Locates and loads the plugin of `[section]`, which must be of `kind`.
pub fn load(section: &str, spec: &PluginSpec, kind: PluginKind) -> Result<LoadedPlugin> {
    let path = locate(&spec.plugin, section)?;
    let module = load_module(&path).with_context(|| format!("[{section}] plugin = \"{}\"", spec.plugin))?;
    let found = module.kinds();
    if !found.contains(&kind) {
        let found: Vec<&str> = found.iter().map(|k| k.describe()).collect();
        bail!(
            "[{section}] {} is a {} plugin ({}), but [{section}] needs a {} plugin",
            path.display(),
            found.join(" and "),
            module.name(),
            kind.describe()
        );
    }
    let config_toml = toml::to_string(&spec.config).context("re-encoding a plugin table as TOML")?;
    let context = PluginContext { config_toml, base_dir: spec.base_dir.clone() };
    Ok(LoadedPlugin {
        module,
        kind,
        context: AbiContext::from(&context),
        timeout: spec.timeout,
        record: PluginRecord {
            section: section.to_string(),
            kind: kind.describe().to_string(),
            name: module.name().to_string(),
            version: module.version().to_string(),
            sha256: sha256_of(&path)?,
            path,
        },
    })
}
