//! `puct-prior`: the paper's selection rule (eq. 2), PUCT with Q = 0:
//! `score_i = psi_i * sqrt(N) / (1 + n_i)`; visits then follow the prior.
//! Exact ties go to the higher prior, then the lower index.

use serde::Deserialize;
use vlaps_plugin_api::{argmax, export_plugin, parse_plugin_config, ChildStats, PluginContext, Result, SelectionRule};

pub struct PuctPrior;

impl SelectionRule for PuctPrior {
    fn select(&self, children: &[ChildStats], parent_visits: u32) -> Result<usize> {
        Ok(argmax(children, children.iter().map(|c| c.exploration(parent_visits))))
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {}

fn create(context: &PluginContext) -> Result<PuctPrior> {
    let _: Config = parse_plugin_config(&context.config_toml)?;
    Ok(PuctPrior)
}

export_plugin!(SelectionRule, create);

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
        assert_eq!(PuctPrior.select(&children, 9).unwrap(), 1);
        let children = [child(0.6, 1), child(0.3, 1), child(0.1, 1)];
        assert_eq!(PuctPrior.select(&children, 3).unwrap(), 0);
    }

    #[test]
    fn exact_ties_go_to_the_higher_prior_then_the_lower_index() {
        // 0.2 * 2 / 1 = 0.4 = 0.4 * 2 / 2: the second child has the higher prior.
        let children = [child(0.2, 0), child(0.4, 1), child(0.4, 1)];
        assert_eq!(PuctPrior.select(&children, 4).unwrap(), 1);
    }

    #[test]
    fn visit_shares_approach_the_prior() {
        let mut children = [child(0.5, 1), child(0.3, 1), child(0.2, 1)];
        for n in 3..1000 {
            let i = PuctPrior.select(&children, n).unwrap();
            children[i].visits += 1;
        }
        let shares: Vec<f64> = children.iter().map(|c| c.visits as f64 / 1000.0).collect();
        for (share, prior) in shares.iter().zip([0.5, 0.3, 0.2]) {
            assert!((share - prior).abs() < 0.01, "{shares:?}");
        }
    }
}
