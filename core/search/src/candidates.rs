//! A node's candidates (paper section IV-B): k chunks drawn without
//! replacement from the library by beta, around the VLA's chunk, with the
//! selection prior psi over them.

use vlaps_plugin_api::ChunkDistance;

use crate::components::SearchError;
use crate::library::ChunkLibrary;
use crate::sampling;
use crate::settings::{Prior, Proposal, ProposalSampling, SearchSettings};
use crate::tree::{child_seed, stream, Candidate, Stream};

/// The candidates of the node whose streams derive from `node_seed` and whose
/// VLA chunk is `vla_chunk`, and their indices in descending prior order.
pub(crate) fn draw(
    s: &SearchSettings,
    library: &ChunkLibrary,
    distance: &dyn ChunkDistance,
    node_seed: u64,
    vla_chunk: &[f32],
) -> Result<(Vec<Candidate>, Vec<usize>), SearchError> {
    let a = library.shape.action_dim as usize;
    let query = library.normalization.normalize(vla_chunk, a);
    let distances = distance
        .distances(&query, library.normalized(), library.shape)
        .map_err(|e| SearchError::Distance(format!("{e:#}")))?;
    if distances.len() != library.len() {
        return Err(SearchError::Distance(format!(
            "returned {} distances for a library of {} chunks",
            distances.len(),
            library.len()
        )));
    }
    if let Some(i) = distances.iter().position(|d| d.is_nan()) {
        return Err(SearchError::Distance(format!("returned NaN for library chunk {i}")));
    }
    let from_library = s.candidates.saturating_sub(s.include_vla_chunk as usize);
    let rng = &mut stream(node_seed, Stream::Draws);
    let drawn = match (s.proposal, s.proposal_sampling) {
        (Proposal::Softmax, ProposalSampling::Mixture) => {
            let log_beta = sampling::log_epsilon_softmax(&distances, s.alpha_beta, s.epsilon);
            sampling::sample_without_replacement(&log_beta, from_library, rng)
        }
        (Proposal::Softmax, ProposalSampling::Reference) => {
            sampling::sample_coin_then_softmax(&distances, s.alpha_beta, s.epsilon, from_library, rng)
        }
        (Proposal::Uniform, _) => sampling::sample_without_replacement(&vec![0.0; library.len()], from_library, rng),
    };

    let mut chunks: Vec<Vec<f32>> = Vec::with_capacity(drawn.len() + 1);
    let mut candidate_distances = Vec::with_capacity(drawn.len() + 1);
    let mut seeds = Vec::with_capacity(drawn.len() + 1);
    if s.include_vla_chunk {
        chunks.push(vla_chunk.to_vec());
        candidate_distances.push(0.0);
        seeds.push(child_seed(node_seed, None));
    }
    for &i in &drawn {
        chunks.push(library.actions(i).to_vec());
        candidate_distances.push(distances[i]);
        seeds.push(child_seed(node_seed, Some(i)));
    }
    let prior = match s.prior {
        Prior::Softmax => sampling::epsilon_softmax(&candidate_distances, s.alpha_psi, s.prior_epsilon),
        Prior::Uniform => sampling::uniform(chunks.len()),
    };
    let mut order: Vec<usize> = (0..chunks.len()).collect();
    order.sort_by(|&x, &y| prior[y].total_cmp(&prior[x]).then(x.cmp(&y)));

    let candidates = chunks
        .into_iter()
        .zip(prior)
        .zip(candidate_distances)
        .zip(seeds)
        .map(|(((actions, prior), distance), seed)| Candidate { actions, prior, distance, child: None, seed })
        .collect();
    Ok((candidates, order))
}
