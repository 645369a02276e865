//! Small dense linear algebra for the controllers, on faer, with every buffer
//! allocated once so a physics substep allocates nothing.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::evd::{
    pseudoinverse_from_self_adjoint_evd_scratch, pseudoinverse_from_self_adjoint_evd_with_tolerance,
    self_adjoint_evd, self_adjoint_evd_scratch, ComputeEigenvectors,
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

#[cfg(test)]
mod tests {
    use super::*;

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
