use serde::de::DeserializeOwned;

/// Parses a plugin's config table (TOML text from [`crate::PluginContext`]).
///
/// Use `#[serde(deny_unknown_fields)]` on `T` so a misspelt key is an error; the
/// message names the key and what was expected, and the host adds the file and table.
pub fn parse_plugin_config<T: DeserializeOwned>(toml_text: &str) -> crate::Result<T> {
    toml::from_str(toml_text).map_err(|e| anyhow::anyhow!("{}", e.message().trim()))
}
