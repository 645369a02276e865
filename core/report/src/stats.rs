//! The few statistics a report shows.

/// The 95% Wilson score interval of a success rate: unlike the normal
/// approximation it stays inside [0, 1] and is not empty at 0/n or n/n,
/// which small evaluations often give.
pub fn wilson(successes: usize, n: usize) -> Option<(f64, f64)> {
    if n == 0 {
        return None;
    }
    const Z: f64 = 1.959_963_984_540_054;
    let (n, p) = (n as f64, successes as f64 / n as f64);
    let denominator = 1.0 + Z * Z / n;
    let centre = (p + Z * Z / (2.0 * n)) / denominator;
    let half = Z * (p * (1.0 - p) / n + Z * Z / (4.0 * n * n)).sqrt() / denominator;
    Some(((centre - half).max(0.0), (centre + half).min(1.0)))
}

/// Minimum, quartiles and maximum (linear interpolation between order statistics).
pub fn five_numbers(values: &[f64]) -> Option<[f64; 5]> {
    if values.is_empty() {
        return None;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let at = |q: f64| {
        let x = q * (sorted.len() - 1) as f64;
        let (low, high) = (x.floor() as usize, x.ceil() as usize);
        sorted[low] + (sorted[high] - sorted[low]) * (x - low as f64)
    };
    Some([at(0.0), at(0.25), at(0.5), at(0.75), at(1.0)])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_hand_computation() {
        // 9/10: p = 0.9, z^2 = 3.8415; centre = (0.9 + 0.19207) / 1.38415 = 0.78898,
        // half = 1.96 * sqrt(0.009 + 0.0096037) / 1.38415 = 0.19316.
        let (low, high) = wilson(9, 10).unwrap();
        assert!((low - 0.5958).abs() < 1e-4 && (high - 0.9821).abs() < 1e-4, "{low} {high}");
        // 0/10 is not the empty interval [0, 0].
        let (low, high) = wilson(0, 10).unwrap();
        assert_eq!(low, 0.0);
        assert!((high - 0.2775).abs() < 1e-4, "{high}");
        assert_eq!(wilson(3, 0), None);
    }

    #[test]
    fn five_numbers_interpolate() {
        assert_eq!(five_numbers(&[4.0, 1.0, 3.0, 2.0, 5.0]), Some([1.0, 2.0, 3.0, 4.0, 5.0]));
        assert_eq!(five_numbers(&[1.0, 2.0]).unwrap()[2], 1.5);
        assert_eq!(five_numbers(&[]), None);
    }
}
