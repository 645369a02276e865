//! `puct-prior`: the paper's selection rule (eq. 2), PUCT with Q = 0:
//! `score_i = psi_i * sqrt(N) / (1 + n_i)`; visits then follow the prior.

use abi_stable::sabi_trait::TD_Opaque;
use abi_stable::std_types::RSlice;
use serde::Deserialize;
use vlaps_plugin_api::{
    argmax, export_plugin, parse_plugin_config, ChildStats, PluginContext, PluginInstance, PluginKind, SelectionRule,
    SelectionRule_TO,
};

pub struct PuctPrior;

impl SelectionRule for PuctPrior {
    fn select(&self, children: RSlice<'_, ChildStats>, parent_visits: u32) -> u32 {
        argmax(children.iter().map(|c| c.exploration(parent_visits)))
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {}

fn create(context: &PluginContext) -> Result<PluginInstance, String> {
    let _: Config = parse_plugin_config(&context.config_toml)?;
    Ok(PluginInstance::Selection(SelectionRule_TO::from_value(PuctPrior, TD_Opaque)))
}

export_plugin!(PluginKind::Selection, create);

#[cfg(test)]
mod tests {
    use super::*;

    fn child(prior: f64, visits: u32) -> ChildStats {
        ChildStats { prior, visits, value_sum: 100.0 * visits as f64 }
    }

    #[test]
    fn ignores_values_and_follows_prior_over_visits() {
        // Scores with N = 9: 0.6*3/4 = 0.45, 0.3*3/1 = 0.9, 0.1*3/2 = 0.15.
        let children = [child(0.6, 3), child(0.3, 0), child(0.1, 1)];
        assert_eq!(PuctPrior.select(RSlice::from_slice(&children), 9), 1);
        let children = [child(0.6, 1), child(0.3, 1), child(0.1, 1)];
        assert_eq!(PuctPrior.select(RSlice::from_slice(&children), 3), 0);
    }

    #[test]
    fn visit_shares_approach_the_prior() {
        let mut children = [child(0.5, 1), child(0.3, 1), child(0.2, 1)];
        for n in 3..1000 {
            let i = PuctPrior.select(RSlice::from_slice(&children), n) as usize;
            children[i].visits += 1;
        }
        let shares: Vec<f64> = children.iter().map(|c| c.visits as f64 / 1000.0).collect();
        for (share, prior) in shares.iter().zip([0.5, 0.3, 0.2]) {
            assert!((share - prior).abs() < 0.01, "{shares:?}");
        }
    }
}
