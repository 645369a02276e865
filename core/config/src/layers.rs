//! Reading config files, `extends` chains, overrides, ablations and the sweep grid, all on
//! TOML tables. Each file is also checked against the raw schema on its own, so
//! its errors carry its name and line.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use std::io::Read;

use crate::raw::RawConfig;
use crate::{excerpt, limits, ConfigError, ErrorKind};

/// Sections whose tables go to a plugin, with the directory its paths are relative to.
pub const PLUGIN_SECTIONS: [&str; 5] = ["world", "real_world", "vla", "distance", "selection"];

#[derive(Debug, Clone, PartialEq)]
pub struct Layered {
    pub table: toml::Table,
    /// For each plugin section: the directory of the last file that set it.
    pub section_dirs: BTreeMap<String, PathBuf>,
}

pub fn parent_dir(path: &Path) -> PathBuf {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::path::absolute(dir).unwrap_or_else(|_| dir.to_path_buf())
}

pub fn load_layers(path: &Path) -> Result<Layered, ConfigError> {
    load_layer(path, &mut Vec::new())
}

/// A config file's text: a regular file (never a device or a FIFO, which would
/// block or never end) of at most [`limits::MAX_CONFIG_BYTES`], in UTF-8.
fn read_config(path: &Path) -> Result<String, String> {
    let meta = std::fs::metadata(path).map_err(|e| e.to_string())?;
    if !meta.is_file() {
        return Err("not a regular file".into());
    }
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut bytes = Vec::new();
    file.take(limits::MAX_CONFIG_BYTES + 1).read_to_end(&mut bytes).map_err(|e| e.to_string())?;
    if bytes.len() as u64 > limits::MAX_CONFIG_BYTES {
        return Err(format!("larger than {} bytes, the most a config may hold", limits::MAX_CONFIG_BYTES));
    }
    // TOML text holds no NUL; a file that does (/proc/self/environ) is not
    // quoted back at all.
    if let Some(at) = bytes.iter().position(|&b| b == 0) {
        return Err(format!("not a text file (a NUL byte at byte {at})"));
    }
    String::from_utf8(bytes).map_err(|e| format!("not UTF-8 text (byte {})", e.utf8_error().valid_up_to()))
}

/// toml's message with the line and column, quoting at most a short excerpt of
/// the line (toml's own display quotes the whole line, which may be the whole
/// file).
fn toml_error(e: &toml::de::Error, text: &str) -> String {
    let message = excerpt_lines(e.message().trim());
    let Some(span) = e.span() else { return message };
    let before = &text[..span.start.min(text.len())];
    let line_start = before.rfind('\n').map_or(0, |at| at + 1);
    let line = before.matches('\n').count() + 1;
    let column = before[line_start..].chars().count() + 1;
    let line_text = text[line_start..].split('\n').next().unwrap_or("");
    format!("line {line}, column {column}: {message} (in `{}`)", excerpt(line_text.trim_end(), 80))
}

/// Each line of a multi-line message shortened, joined with "; ".
fn excerpt_lines(message: &str) -> String {
    // Room for toml's list of the expected keys; a key itself may be huge.
    message.lines().map(|line| excerpt(line, 600)).collect::<Vec<_>>().join("; ")
}

fn load_layer(path: &Path, chain: &mut Vec<PathBuf>) -> Result<Layered, ConfigError> {
    let error = |kind, message: String| ConfigError { path: path.to_path_buf(), kind, message };
    let text = read_config(path).map_err(|e| error(ErrorKind::Io, format!("cannot read config: {e}")))?;
    let canonical = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    if chain.contains(&canonical) {
        let cycle: Vec<String> = chain.iter().chain([&canonical]).map(|p| p.display().to_string()).collect();
        return Err(error(ErrorKind::Invalid, format!("`extends` forms a cycle: {}", cycle.join(" -> "))));
    }
    chain.push(canonical);

    let mut table: toml::Table =
        text.parse().map_err(|e: toml::de::Error| error(ErrorKind::Syntax, toml_error(&e, &text)))?;
    toml::from_str::<RawConfig>(&text).map_err(|e| error(ErrorKind::Schema, toml_error(&e, &text)))?;

    let dir = parent_dir(path);
    absolutize_paths(&mut table, &dir);
    let mut layered = match table.remove("extends") {
        Some(toml::Value::String(base)) => load_layer(&dir.join(base), chain)?,
        _ => Layered { table: toml::Table::new(), section_dirs: BTreeMap::new() },
    };
    for section in PLUGIN_SECTIONS {
        if table.contains_key(section) {
            layered.section_dirs.insert(section.to_string(), dir.clone());
        }
    }
    for section in PLUGIN_SECTIONS {
        if let Some(plugin) = table.get(section).and_then(|s| s.get("plugin")).cloned() {
            forget_other_plugins_config(&mut layered.table, section, &plugin);
        }
    }
    merge(&mut layered.table, table);
    chain.pop();
    Ok(layered)
}

/// A plugin's table belongs to that plugin: naming another plugin for a section
/// drops the config given for the one it replaces.
fn forget_other_plugins_config(table: &mut toml::Table, section: &str, plugin: &toml::Value) {
    if let Some(toml::Value::Table(current)) = table.get_mut(section) {
        if current.get("plugin").is_some_and(|p| p != plugin) {
            current.remove("config");
        }
    }
}

/// Deep merge: tables merge key by key, anything else in `top` replaces `base`.
fn merge(base: &mut toml::Table, top: toml::Table) {
    for (key, value) in top {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge(b, t),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

/// Keys whose values are file paths, relative to the file that sets them.
fn is_path_key(dotted: &str, value: &str) -> bool {
    match dotted {
        "library.path" | "library.stats" => true,
        // A plugin given as a path rather than a built-in name.
        _ => dotted.ends_with(".plugin") && (value.contains('/') || value.ends_with(".so")),
    }
}

fn absolutize(dotted: &str, value: &mut toml::Value, dir: &Path) {
    if let toml::Value::String(s) = value {
        if is_path_key(dotted, s) && Path::new(s.as_str()).is_relative() {
            *s = dir.join(s.as_str()).display().to_string();
        }
    }
}

fn absolutize_paths(table: &mut toml::Table, dir: &Path) {
    for (section, value) in table.iter_mut() {
        if let toml::Value::Table(inner) = value {
            for (key, value) in inner.iter_mut() {
                absolutize(&format!("{section}.{key}"), value, dir);
            }
        }
    }
}

/// Splits `key=value` and reads the value as TOML (a bare word is a string).
pub fn parse_override(assignment: &str) -> Result<(String, toml::Value), String> {
    let (key, value) = assignment
        .split_once('=')
        .ok_or_else(|| format!("--set {assignment}: expected key=value, e.g. search.iterations=50"))?;
    let key = key.trim().to_string();
    if key_parts(&key).is_none() {
        return Err(format!(
            "--set {assignment}: `{key}` is not a dotted key like search.iterations (quote a part with dots: sweep.\"search.iterations\")"
        ));
    }
    if key == "extends" {
        return Err(format!(
            "--set {assignment}: `extends` is read from the config file before any --set; name the base config in the file"
        ));
    }
    let value = value.trim();
    let parsed = format!("v = {value}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    Ok((key, parsed))
}

/// The parts of a dotted key, TOML's way: `sweep."search.iterations"` is
/// `sweep` and `search.iterations`. `None` for an empty part or an unclosed quote.
fn key_parts(dotted: &str) -> Option<Vec<String>> {
    let mut parts = Vec::new();
    let mut rest = dotted;
    loop {
        let (part, after) = match rest.strip_prefix('"') {
            Some(quoted) => {
                let end = quoted.find('"')?;
                (&quoted[..end], &quoted[end + 1..])
            }
            None => rest.split_at(rest.find('.').unwrap_or(rest.len())),
        };
        if part.is_empty() {
            return None;
        }
        parts.push(part.to_string());
        match after.strip_prefix('.') {
            Some(next) => rest = next,
            None if after.is_empty() => return Some(parts),
            None => return None,
        }
    }
}

/// Sets `dotted` in `table`, creating tables on the way.
fn set_dotted(table: &mut toml::Table, dotted: &str, value: toml::Value) -> Result<(), String> {
    let mut parts =
        key_parts(dotted).ok_or_else(|| format!("`{dotted}` is not a dotted key like search.iterations"))?;
    let last = parts.pop().expect("a key has at least one part");
    let mut current = table;
    let mut walked = String::new();
    for part in parts {
        walked = if walked.is_empty() { part.clone() } else { format!("{walked}.{part}") };
        current = match current.entry(part).or_insert_with(|| toml::Value::Table(toml::Table::new())) {
            toml::Value::Table(t) => t,
            _ => return Err(format!("cannot set `{dotted}`: `{walked}` is not a table")),
        };
    }
    current.insert(last, value);
    Ok(())
}

/// An override or sweep assignment; path values are relative to `dir`.
pub fn assign(layered: &mut Layered, dotted: &str, mut value: toml::Value, dir: &Path) -> Result<(), String> {
    absolutize(dotted, &mut value, dir);
    if let Some(section) = dotted.strip_suffix(".plugin").filter(|s| PLUGIN_SECTIONS.contains(s)) {
        forget_other_plugins_config(&mut layered.table, section, &value);
    }
    set_dotted(&mut layered.table, dotted, value)
}

/// One point of a `[sweep]`: (dotted key, value, the value's display name) per swept key.
pub type SweepCombination = Vec<(String, toml::Value, String)>;

/// An ablation's name and its (dotted key, value) assignments.
pub type Ablation = (String, Vec<(String, toml::Value)>);

/// Removes `[sweep]` and returns every combination of its values, in key order
/// (the last key varies fastest). No sweep gives one empty combination.
pub fn sweep_grid(table: &mut toml::Table) -> Result<Vec<SweepCombination>, String> {
    let Some(toml::Value::Table(sweep)) = table.remove("sweep") else {
        return Ok(vec![Vec::new()]);
    };
    let variants = sweep.values().map(|v| v.as_array().map_or(1, Vec::len)).try_fold(1usize, usize::checked_mul);
    if variants.is_none_or(|n| n > limits::MAX_VARIANTS) {
        return Err(format!(
            "[sweep] must make at most {} variants, its lists make {}",
            limits::MAX_VARIANTS,
            variants.map_or("more than 2^64".into(), |n| n.to_string())
        ));
    }
    let mut grid: Vec<SweepCombination> = vec![Vec::new()];
    for (key, values) in sweep {
        let values = match values {
            toml::Value::Array(values) if !values.is_empty() => values,
            other => return Err(format!("sweep.\"{key}\" must be a non-empty list of values, found {other}")),
        };
        if key == "sweep" || key.starts_with("sweep.") || key == "extends" {
            return Err(format!("sweep.\"{key}\": `{key}` cannot be swept"));
        }
        if let Some(repeated) = values.iter().enumerate().find_map(|(i, v)| values[..i].contains(v).then_some(v)) {
            return Err(format!(
                "sweep.\"{key}\" holds {repeated} twice: each value is one variant, and a repeated one would run its episodes twice"
            ));
        }
        let names = display_names(&values);
        grid = grid
            .into_iter()
            .flat_map(|combination| {
                let (key, names) = (&key, &names);
                values.iter().zip(names).map(move |(v, name)| {
                    let mut next = combination.clone();
                    next.push((key.clone(), v.clone(), name.clone()));
                    next
                })
            })
            .collect();
    }
    Ok(grid)
}

/// Removes `[ablations]` and returns the base config (no assignments) followed
/// by each named ablation's dotted assignments, in the order given. No
/// `[ablations]` gives the base alone, unnamed, so that variants keep their
/// sweep names alone.
pub fn ablation_list(table: &mut toml::Table) -> Result<Vec<Ablation>, String> {
    let Some(toml::Value::Table(ablations)) = table.remove("ablations") else {
        return Ok(vec![(String::new(), Vec::new())]);
    };
    let mut list = vec![("base".to_string(), Vec::new())];
    for (name, changes) in ablations {
        let toml::Value::Table(changes) = changes else {
            return Err(format!(
                "ablations.{name} must be a table of dotted keys, like {{ \"search.candidates\" = 5 }}, found {changes}"
            ));
        };
        if name.is_empty() || name == "base" || changes.is_empty() {
            return Err(format!(
                "ablations.{name}: the base config runs as `base`; name each ablation by what it changes"
            ));
        }
        if let Some(key) =
            changes.keys().find(|k| *k == "extends" || k.starts_with("sweep") || k.starts_with("ablations"))
        {
            return Err(format!("ablations.{name}: `{key}` cannot be changed by an ablation"));
        }
        list.push((name, changes.into_iter().collect()));
    }
    Ok(list)
}

/// How each swept value appears in variant names: strings without quotes, and a
/// path by as many trailing components as tell it apart from the other values of
/// its key (`step_500/policy.pt`, not the whole absolute path).
pub fn display_names(values: &[toml::Value]) -> Vec<String> {
    let full: Vec<String> = values
        .iter()
        .map(|v| match v {
            toml::Value::String(s) => s.clone(),
            other => other.to_string(),
        })
        .collect();
    let max_parts = full.iter().map(|s| s.split('/').count()).max().unwrap_or(1);
    for parts in 1..=max_parts {
        let short: Vec<String> = full
            .iter()
            .map(|s| {
                let pieces: Vec<&str> = s.split('/').collect();
                pieces[pieces.len().saturating_sub(parts)..].join("/")
            })
            .collect();
        let mut unique = short.clone();
        unique.sort();
        unique.dedup();
        if unique.len() == short.len() {
            return short;
        }
    }
    full
}
