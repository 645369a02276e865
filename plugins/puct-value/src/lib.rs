//! `puct-value`: value-augmented PUCT, as in the VLAPS reference code:
//! `score_i = Q_i + c * psi_i * sqrt(N) / (1 + n_i)`, with `Q_i` the mean
//! rollout return through child i (0 before its first visit).

use abi_stable::sabi_trait::TD_Opaque;
use abi_stable::std_types::RSlice;
use serde::Deserialize;
use vlaps_plugin_api::{
    argmax, export_plugin, parse_plugin_config, ChildStats, PluginContext, PluginInstance, PluginKind, SelectionRule,
    SelectionRule_TO,
};

pub struct PuctValue {
    pub c: f64,
}

impl SelectionRule for PuctValue {
    fn select(&self, children: RSlice<'_, ChildStats>, parent_visits: u32) -> u32 {
        argmax(children.iter().map(|c| c.mean_value() + self.c * c.exploration(parent_visits)))
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// Weight of the exploration term.
    #[serde(default = "default_c")]
    c: f64,
}

fn default_c() -> f64 {
    1.0
}

fn create(context: &PluginContext) -> Result<PluginInstance, String> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    if !(config.c.is_finite() && config.c >= 0.0) {
        return Err(format!("c must be a finite number >= 0, found {}", config.c));
    }
    Ok(PluginInstance::Selection(SelectionRule_TO::from_value(PuctValue { c: config.c }, TD_Opaque)))
}

export_plugin!(PluginKind::Selection, create);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_can_outweigh_the_prior() {
        let children = [
            ChildStats { prior: 0.8, visits: 2, value_sum: 0.0 },
            ChildStats { prior: 0.2, visits: 2, value_sum: 1.0 },
        ];
        // c = 1, N = 4: 0 + 0.8*2/3 = 0.533 vs 0.5 + 0.2*2/3 = 0.633.
        assert_eq!(PuctValue { c: 1.0 }.select(RSlice::from_slice(&children), 4), 1);
        // c = 10: 5.33 vs 1.83; the prior wins.
        assert_eq!(PuctValue { c: 10.0 }.select(RSlice::from_slice(&children), 4), 0);
    }

    #[test]
    fn rejects_a_negative_weight() {
        let context = PluginContext { config_toml: "c = -1.0\n".into(), base_dir: ".".into() };
        assert!(create(&context).err().unwrap().contains("c must be"));
    }
}
