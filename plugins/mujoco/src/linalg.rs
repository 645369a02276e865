//! Small dense linear algebra for the controllers, on faer, with every buffer
//! allocated once so a physics substep allocates nothing.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::evd::{
    pseudoinverse_from_self_adjoint_evd_scratch, pseudoinverse_from_self_adjoint_evd_with_tolerance, self_adjoint_evd,
    self_adjoint_evd_scratch, ComputeEigenvectors,
};
use faer::{Col, Mat, MatMut, MatRef, Par};

/// Pseudo-inverse of symmetric matrices of one size, as `numpy.linalg.pinv`
/// computes it (singular values below `1e-15 * largest` count as zero); for a
/// symmetric matrix the eigen-decomposition gives the same result as the SVD.
pub struct SymmetricPinv {
    eigenvalues: Col<f64>,
    eigenvectors: Mat<f64>,
    buffer: MemBuffer,
}

impl SymmetricPinv {
    pub fn new(n: usize) -> Self {
        let req = StackReq::any_of(&[
            self_adjoint_evd_scratch::<f64>(n, ComputeEigenvectors::Yes, Par::Seq, Default::default()),
            pseudoinverse_from_self_adjoint_evd_scratch::<f64>(n, Par::Seq),
        ]);
        SymmetricPinv { eigenvalues: Col::zeros(n), eigenvectors: Mat::zeros(n, n), buffer: MemBuffer::new(req) }
    }

    /// Writes the pseudo-inverse of `a` into `out`. A decomposition that does not
    /// converge (only for non-finite input) leaves NaN in `out`, which the caller's
    /// finiteness check reports as an unstable simulation.
    pub fn compute(&mut self, a: MatRef<'_, f64>, out: MatMut<'_, f64>) {
        let stack = MemStack::new(&mut self.buffer);
        let mut out = out;
        if self_adjoint_evd(
            a,
            self.eigenvalues.as_diagonal_mut(),
            Some(self.eigenvectors.as_mut()),
            Par::Seq,
            stack,
            Default::default(),
        )
        .is_err()
        {
            out.fill(f64::NAN);
            return;
        }
        let stack = MemStack::new(&mut self.buffer);
        // numpy: eigenvalues below rcond * the largest count as zero, rcond = 1e-15.
        pseudoinverse_from_self_adjoint_evd_with_tolerance(
            out,
            self.eigenvalues.as_diagonal(),
            self.eigenvectors.as_ref(),
            0.0,
            1e-15,
            Par::Seq,
            stack,
        );
    }
}

/// Inverse of symmetric positive definite matrices of one size by Cholesky,
/// which is what the pseudo-inverse of such a matrix is (numpy's `pinv` and
/// `inv` agree on it to rounding) at a fraction of an eigen-decomposition's
/// cost. A matrix that is not numerically positive definite (a singular arm
/// configuration) goes to the eigen-decomposition pseudo-inverse instead.
pub struct SpdInverse {
    n: usize,
    /// The Cholesky factor L (row-major, lower), then its inverse in place.
    factor: Vec<f64>,
    fallback: SymmetricPinv,
}

impl SpdInverse {
    pub fn new(n: usize) -> Self {
        SpdInverse { n, factor: vec![0.0; n * n], fallback: SymmetricPinv::new(n) }
    }

    /// Writes the inverse of `a` (its lower triangle is read) into `out`.
    pub fn compute(&mut self, a: MatRef<'_, f64>, out: MatMut<'_, f64>) {
        let n = self.n;
        let l = &mut self.factor;
        let largest = (0..n).map(|i| a[(i, i)].abs()).fold(0.0, f64::max);
        for j in 0..n {
            let d = a[(j, j)] - (0..j).map(|k| l[j * n + k] * l[j * n + k]).sum::<f64>();
            // numpy's pinv cut-off: what is below 1e-15 of the largest counts as
            // zero; a NaN pivot (non-finite input) goes the same way.
            if d.is_nan() || d <= 1e-15 * largest {
                return self.fallback.compute(a, out);
            }
            let diagonal = d.sqrt();
            l[j * n + j] = diagonal;
            for i in j + 1..n {
                l[i * n + j] = (a[(i, j)] - (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum::<f64>()) / diagonal;
            }
        }
        // L^-1 in place, column by column (forward substitution against the identity).
        for j in 0..n {
            l[j * n + j] = 1.0 / l[j * n + j];
            for i in j + 1..n {
                let sum: f64 = (j..i).map(|k| l[i * n + k] * l[k * n + j]).sum();
                l[i * n + j] = -sum / l[i * n + i];
            }
        }
        // A^-1 = L^-T L^-1, symmetric.
        let mut out = out;
        for r in 0..n {
            for c in 0..=r {
                let v: f64 = (r..n).map(|k| l[k * n + r] * l[k * n + c]).sum();
                out[(r, c)] = v;
                out[(c, r)] = v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cholesky_inverse_is_the_pseudo_inverse_of_a_positive_definite_matrix() {
        // A = B B^T + 0.1 I for a fixed pseudo-random B, 7 x 7 like an arm's inertia.
        let mut x = 0.5f64;
        let mut next = || {
            x = (x * 3.7 + 0.13).fract();
            x - 0.5
        };
        let b = Mat::from_fn(7, 7, |_, _| next());
        let a = &b * b.transpose() + Mat::<f64>::identity(7, 7) * 0.1;
        let (mut fast, mut reference) = (Mat::zeros(7, 7), Mat::zeros(7, 7));
        SpdInverse::new(7).compute(a.as_ref(), fast.as_mut());
        SymmetricPinv::new(7).compute(a.as_ref(), reference.as_mut());
        let scale = reference.norm_max();
        assert!((&fast - &reference).norm_max() < 1e-12 * scale, "{fast:?} vs {reference:?}");
        // A singular matrix falls back to the pseudo-inverse.
        let singular = Mat::from_fn(2, 2, |_, _| 1.0);
        let mut out = Mat::zeros(2, 2);
        SpdInverse::new(2).compute(singular.as_ref(), out.as_mut());
        assert!((out[(0, 1)] - 0.25).abs() < 1e-12, "{out:?}");
    }

    #[test]
    fn inverse_of_a_regular_matrix_and_pinv_of_a_singular_one() {
        let a = Mat::from_fn(3, 3, |i, j| [[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]][i][j]);
        let mut out = Mat::zeros(3, 3);
        let mut pinv = SymmetricPinv::new(3);
        pinv.compute(a.as_ref(), out.as_mut());
        let identity = &a * &out;
        for i in 0..3 {
            for j in 0..3 {
                let expected = if i == j { 1.0 } else { 0.0 };
                assert!((identity[(i, j)] - expected).abs() < 1e-12, "{identity:?}");
            }
        }
        // Rank one: v v^T with |v| = sqrt(2) has pseudo-inverse v v^T / 4.
        let singular = Mat::from_fn(2, 2, |_, _| 1.0);
        let mut out = Mat::zeros(2, 2);
        SymmetricPinv::new(2).compute(singular.as_ref(), out.as_mut());
        for v in out.col_iter().flat_map(|c| c.iter().copied().collect::<Vec<_>>()) {
            assert!((v - 0.25).abs() < 1e-12, "{out:?}");
        }
    }
}
