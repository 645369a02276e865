//! Distances between action chunks, row-major `steps x action_dim`.

/// Flattened Euclidean distance `||a - b||_2` (the paper's rho).
pub fn euclidean(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum::<f64>().sqrt()
}

/// DTW cost between two chunks of `steps x action_dim` (row-major).
pub fn dtw(a: &[f32], b: &[f32], action_dim: usize, band: Option<usize>) -> f64 {
    let n = a.len() / action_dim;
    let m = b.len() / action_dim;
    let step_cost = |i: usize, j: usize| {
        euclidean(&a[i * action_dim..(i + 1) * action_dim], &b[j * action_dim..(j + 1) * action_dim])
    };
    // cost[i][j] = best alignment of a[..=i] with b[..=j]; one rolling row.
    let mut previous = vec![f64::INFINITY; m];
    let mut current = vec![f64::INFINITY; m];
    for i in 0..n {
        current.fill(f64::INFINITY);
        for j in 0..m {
            if band.is_some_and(|w| i.abs_diff(j) > w) {
                continue;
            }
            let best_before = match (i, j) {
                (0, 0) => 0.0,
                (0, _) => current[j - 1],
                (_, 0) => previous[j],
                _ => previous[j].min(current[j - 1]).min(previous[j - 1]),
            };
            current[j] = step_cost(i, j) + best_before;
        }
        std::mem::swap(&mut previous, &mut current);
    }
    previous[m - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euclidean_of_flattened_chunks() {
        assert_eq!(euclidean(&[0.0, 0.0, 0.0, 0.0], &[3.0, 4.0, 0.0, 0.0]), 5.0);
    }

    #[test]
    fn identical_and_time_shifted_chunks() {
        let a = [0.0f32, 1.0, 2.0, 3.0];
        assert_eq!(dtw(&a, &a, 1, None), 0.0);
        // b is a shifted by one step: DTW aligns 0-0,0-1(cost 1)? Hand computation:
        // b = [0, 0, 1, 2]; best path (0,0)(0,1)(1,2)(2,3)(3,3) costs 0+0+0+0+1 = 1.
        let b = [0.0f32, 0.0, 1.0, 2.0];
        assert_eq!(dtw(&a, &b, 1, None), 1.0);
        // Flattened Euclidean would give sqrt(0+1+1+1) = 1.73: DTW forgives the shift.
    }

    #[test]
    fn band_forbids_far_alignments() {
        let a = [0.0f32, 0.0, 5.0, 5.0];
        let b = [0.0f32, 5.0, 5.0, 5.0];
        // Unconstrained, a's second 0 waits on b's first: (0,0)(1,0)(2,1)(3,2)(3,3) costs 0.
        assert_eq!(dtw(&a, &b, 1, None), 0.0);
        // Band 0 is the diagonal only: the per-step sum 0 + 5 + 0 + 0.
        assert_eq!(dtw(&a, &b, 1, Some(0)), 5.0);
        assert_eq!(dtw(&a, &b, 1, Some(1)), 0.0);
    }

    #[test]
    fn multi_dimensional_step_cost() {
        let a = [0.0f32, 0.0];
        let b = [3.0f32, 4.0];
        assert_eq!(dtw(&a, &b, 2, None), 5.0);
    }
}
