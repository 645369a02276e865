//! The two distributions of VLAPS (paper section IV): the proposal beta over the
//! library and the prior psi over a node's candidates.

use crate::rng::Rng;

/// `softmax(-alpha * d)`, computed stably.
pub fn softmax_neg(distances: &[f64], alpha: f64) -> Vec<f64> {
    let min = distances.iter().cloned().fold(f64::INFINITY, f64::min);
    let weights: Vec<f64> = distances.iter().map(|d| (-alpha * (d - min)).exp()).collect();
    let total: f64 = weights.iter().sum();
    weights.into_iter().map(|w| w / total).collect()
}

/// `(1 - eps) softmax(-alpha * d) + eps / n`: the paper's eq. (1).
pub fn epsilon_softmax(distances: &[f64], alpha: f64, epsilon: f64) -> Vec<f64> {
    let n = distances.len() as f64;
    softmax_neg(distances, alpha).into_iter().map(|p| (1.0 - epsilon) * p + epsilon / n).collect()
}

pub fn uniform(n: usize) -> Vec<f64> {
    vec![1.0 / n as f64; n]
}

/// `ln((1 - eps) softmax(-alpha * d) + eps / n)`, finite where the softmax
/// itself underflows to 0 (eps = 0 with a large alpha), so that sampling still
/// follows the distances there.
pub fn log_epsilon_softmax(distances: &[f64], alpha: f64, epsilon: f64) -> Vec<f64> {
    let min = distances.iter().cloned().fold(f64::INFINITY, f64::min);
    let logits: Vec<f64> = distances.iter().map(|d| -alpha * (d - min)).collect();
    let log_total = logits.iter().map(|l| l.exp()).sum::<f64>().ln();
    let log_uniform = (epsilon / distances.len() as f64).ln();
    logits
        .into_iter()
        .map(|l| {
            let log_softmax = (1.0 - epsilon).ln() + l - log_total;
            log_add_exp(log_softmax, log_uniform)
        })
        .collect()
}

fn log_add_exp(a: f64, b: f64) -> f64 {
    let high = a.max(b);
    if high == f64::NEG_INFINITY {
        return high;
    }
    high + ((a - high).exp() + (b - high).exp()).ln()
}

/// Draws `k` distinct indices with probabilities proportional to
/// `exp(log_weights)` (successive sampling without replacement) by Gumbel-top-k:
/// the `k` largest `log w + Gumbel` keys. Log weights keep tiny weights apart
/// that would underflow to 0 as plain weights.
pub fn sample_without_replacement(log_weights: &[f64], k: usize, rng: &mut Rng) -> Vec<usize> {
    let mut keyed: Vec<(f64, usize)> = log_weights
        .iter()
        .enumerate()
        .map(|(i, &lw)| {
            // 1 - u is in (0, 1], so the Gumbel noise -ln(-ln(.)) stays finite.
            let gumbel = -(-(1.0 - rng.next_f64()).ln()).ln();
            (if lw == f64::NEG_INFINITY { lw } else { lw + gumbel }, i)
        })
        .collect();
    let k = k.min(keyed.len());
    // Larger key first; equal keys (only zero weights) by index, for determinism.
    let order = |a: &(f64, usize), b: &(f64, usize)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
    if k > 0 && k < keyed.len() {
        keyed.select_nth_unstable_by(k - 1, order);
    }
    keyed.truncate(k);
    keyed.sort_by(order);
    keyed.into_iter().map(|(_, i)| i).collect()
}

/// The reference implementation's draws of `k` distinct indices: each draw
/// flips a coin that comes up heads with probability `epsilon`; heads draws
/// uniformly among the indices not yet drawn, tails from `softmax(-alpha * d)`
/// renormalized over them (a Gumbel argmax over their logits, so that weights
/// far below the nearest chunk's never underflow to ties).
pub fn sample_coin_then_softmax(distances: &[f64], alpha: f64, epsilon: f64, k: usize, rng: &mut Rng) -> Vec<usize> {
    let mut left: Vec<usize> = (0..distances.len()).collect();
    let mut drawn = Vec::with_capacity(k.min(left.len()));
    while drawn.len() < k && !left.is_empty() {
        let position = if rng.next_f64() < epsilon {
            rng.below(left.len())
        } else {
            let logits: Vec<f64> = left.iter().map(|&i| -alpha * distances[i]).collect();
            sample_without_replacement(&logits, 1, rng)[0]
        };
        drawn.push(left.remove(position));
    }
    drawn
}

/// Samples an index with probability proportional to `weights`.
pub fn sample_index(weights: &[f64], rng: &mut Rng) -> usize {
    let total: f64 = weights.iter().sum();
    let mut target = rng.next_f64() * total;
    for (i, w) in weights.iter().enumerate() {
        if target < *w {
            return i;
        }
        target -= w;
    }
    weights.iter().rposition(|w| *w > 0.0).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-12, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn beta_matches_hand_computation() {
        // d = [0, 1, 2], alpha = 1, eps = 0.1:
        // softmax = [1, e^-1, e^-2] / (1 + e^-1 + e^-2) = [0.665241, 0.244728, 0.090031]
        // beta = 0.9 * softmax + 0.1 / 3
        let beta = epsilon_softmax(&[0.0, 1.0, 2.0], 1.0, 0.1);
        let z = 1.0 + (-1f64).exp() + (-2f64).exp();
        close(&beta, &[0.9 / z + 0.1 / 3.0, 0.9 * (-1f64).exp() / z + 0.1 / 3.0, 0.9 * (-2f64).exp() / z + 0.1 / 3.0]);
        assert!((beta[0] - 0.632050).abs() < 1e-6);
        assert!((beta[2] - 0.114361).abs() < 1e-6);
        assert!((beta.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn psi_with_paper_alpha_matches_hand_computation() {
        // alpha_psi = 5, d = [0, 0.2]: softmax = [1, e^-1] / (1 + e^-1) = [0.731059, 0.268941]
        let psi = softmax_neg(&[0.0, 0.2], 5.0);
        assert!((psi[0] - 0.731_058_578_6).abs() < 1e-9);
        assert!((psi[1] - 0.268_941_421_4).abs() < 1e-9);
    }

    #[test]
    fn softmax_survives_large_distances() {
        let p = softmax_neg(&[1000.0, 1001.0], 10.0);
        assert!(p.iter().all(|x| x.is_finite()));
        assert!((p[0] - 1.0 / (1.0 + (-10f64).exp())).abs() < 1e-12);
    }

    #[test]
    fn sampling_without_replacement_is_distinct_and_follows_weights() {
        let mut rng = Rng::new(1);
        let weights: Vec<f64> = [0.7f64, 0.1, 0.1, 0.05, 0.05].iter().map(|w| w.ln()).collect();
        let mut first = [0usize; 5];
        for _ in 0..20_000 {
            let drawn = sample_without_replacement(&weights, 3, &mut rng);
            assert_eq!(drawn.len(), 3);
            let mut sorted = drawn.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), 3, "indices repeat: {drawn:?}");
            first[drawn[0]] += 1;
        }
        // The first draw of successive sampling follows the weights themselves.
        let share = first[0] as f64 / 20_000.0;
        assert!((share - 0.7).abs() < 0.02, "share of index 0 first: {share}");
        assert_eq!(sample_without_replacement(&weights, 10, &mut rng).len(), 5);
    }

    /// Frequencies of ordered pairs (first, second) over `n` draws of 2 of 3.
    fn pair_frequencies(n: usize, mut draw: impl FnMut() -> Vec<usize>) -> [[f64; 3]; 3] {
        let mut counts = [[0.0; 3]; 3];
        for _ in 0..n {
            let d = draw();
            counts[d[0]][d[1]] += 1.0 / n as f64;
        }
        counts
    }

    #[test]
    fn the_reference_sampler_follows_its_coin_then_softmax() {
        // d = [0, 1, 2], alpha = 1, eps = 0.1, two draws. By hand:
        // P(first = i) = eps/3 + (1 - eps) e^-d_i / Z (Z = 1 + e^-1 + e^-2), as beta;
        // P(second = j | first = i) = eps/2 + (1 - eps) e^-d_j / (Z - e^-d_i).
        let d = [0.0f64, 1.0, 2.0];
        let (eps, z) = (0.1, 1.0 + (-1f64).exp() + (-2f64).exp());
        let w = |i: usize| (-d[i]).exp();
        let mut rng = Rng::new(11);
        let n = 200_000;
        let reference = pair_frequencies(n, || sample_coin_then_softmax(&d, 1.0, eps, 2, &mut rng));
        let mut rng = Rng::new(12);
        let log_beta = log_epsilon_softmax(&d, 1.0, eps);
        let mixture = pair_frequencies(n, || sample_without_replacement(&log_beta, 2, &mut rng));
        let beta = epsilon_softmax(&d, 1.0, eps);
        for i in 0..3 {
            for j in (0..3).filter(|&j| j != i) {
                let by_hand = (eps / 3.0 + (1.0 - eps) * w(i) / z) * (eps / 2.0 + (1.0 - eps) * w(j) / (z - w(i)));
                assert!(
                    (reference[i][j] - by_hand).abs() < 0.004,
                    "P({i}, {j}) = {} by sampling, {by_hand} by hand",
                    reference[i][j]
                );
                let successive = beta[i] * beta[j] / (1.0 - beta[i]);
                assert!(
                    (mixture[i][j] - successive).abs() < 0.004,
                    "mixture P({i}, {j}) = {}, {successive} by hand",
                    mixture[i][j]
                );
            }
        }
        // The two differ where it matters: the second draw after the nearest chunk
        // lands on the farthest one 0.292 of the time (reference) against 0.311.
        let far_second = |f: &[[f64; 3]; 3]| f[0][2] / (f[0][1] + f[0][2]);
        assert!(far_second(&mixture) - far_second(&reference) > 0.01);
        assert!(sample_coin_then_softmax(&d, 1.0, eps, 5, &mut rng).len() == 3);
    }

    #[test]
    fn zero_weights_come_last() {
        let mut rng = Rng::new(2);
        let drawn = sample_without_replacement(&[f64::NEG_INFINITY, 0.0, f64::NEG_INFINITY], 2, &mut rng);
        assert_eq!(drawn, vec![1, 0]);
    }

    #[test]
    fn log_beta_matches_beta_and_survives_underflow() {
        let d = [0.0, 1.0, 2.0];
        let log_beta = log_epsilon_softmax(&d, 1.0, 0.1);
        for (l, b) in log_beta.iter().zip(epsilon_softmax(&d, 1.0, 0.1)) {
            assert!((l.exp() - b).abs() < 1e-12);
        }
        // eps = 0, alpha = 1000: the plain weights of 1 and 2 underflow to 0 ...
        let far = [0.0, 1.0, 2.0, 3.0];
        assert_eq!(&epsilon_softmax(&far, 1000.0, 0.0)[1..], &[0.0, 0.0, 0.0]);
        // ... but in log space the nearer chunk still comes before the farther ones.
        let log_beta = log_epsilon_softmax(&far, 1000.0, 0.0);
        assert!(log_beta.iter().all(|l| l.is_finite()), "{log_beta:?}");
        let mut rng = Rng::new(3);
        for _ in 0..100 {
            assert_eq!(sample_without_replacement(&log_beta, 4, &mut rng), vec![0, 1, 2, 3]);
        }
    }
}
