//! `puct-value`: value-augmented PUCT, `score_i = Q_i + c * psi_i * sqrt(N) / (1 + n_i)`,
//! with `Q_i` the mean rollout return through child i measured from the parent
//! (0 before its first visit). The VLAPS reference code uses c = 1.4 and takes
//! Q from the child's own state; here c defaults to 1.0 (set `c = 1.4` to match).

use serde::Deserialize;
use vlaps_plugin_api::{
    argmax, ensure, export_plugin, parse_plugin_config, ChildStats, PluginContext, Result, SelectionRule,
};

pub struct PuctValue {
    pub c: f64,
}

impl SelectionRule for PuctValue {
    fn select(&self, children: &[ChildStats], parent_visits: u32) -> Result<usize> {
        Ok(argmax(children, children.iter().map(|c| c.mean_value() + self.c * c.exploration(parent_visits))))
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

fn create(context: &PluginContext) -> Result<PuctValue> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    ensure!(config.c.is_finite() && config.c >= 0.0, "c must be a finite number >= 0, found {}", config.c);
    Ok(PuctValue { c: config.c })
}

export_plugin!(SelectionRule, create);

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
        assert_eq!(PuctValue { c: 1.0 }.select(&children, 4).unwrap(), 1);
        // c = 10: 5.33 vs 1.83; the prior wins.
        assert_eq!(PuctValue { c: 10.0 }.select(&children, 4).unwrap(), 0);
    }

    #[test]
    fn rejects_a_negative_weight() {
        let context = PluginContext { config_toml: "c = -1.0\n".into(), ..Default::default() };
        assert!(create(&context).err().unwrap().to_string().contains("c must be"));
    }
}
