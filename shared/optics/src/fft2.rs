//! Two-dimensional FFTs on square complex arrays (rustfft along columns,
//! which are contiguous in nalgebra's column-major storage, then rows).

use crate::grid::C64;
use nalgebra::DMatrix;
use rustfft::{Fft, FftDirection, FftPlanner};
use std::sync::Arc;

/// Frequency of FFT bin `k` of an `n`-point transform with bin spacing `df`
/// (bins n/2.. are the negative frequencies).
pub fn bin_frequency(k: usize, n: usize, df: f64) -> f64 {
    let k = if k < n / 2 {
        k as f64
    } else {
        k as f64 - n as f64
    };
    k * df
}

/// A planned 2-D FFT of size `n × n` in one direction (unnormalised).
#[derive(Clone)]
pub struct Fft2 {
    n: usize,
    plan: Arc<dyn Fft<f64>>,
}

impl std::fmt::Debug for Fft2 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Fft2({}×{})", self.n, self.n)
    }
}

impl Fft2 {
    /// Plan an `n × n` transform in `direction`.
    pub fn new(n: usize, direction: FftDirection) -> Self {
        let plan = FftPlanner::new().plan_fft(n, direction);
        Fft2 { n, plan }
    }

    /// Transform `a` in place (all columns, then all rows).
    pub fn process(&self, a: &mut DMatrix<C64>) {
        self.process_partial(a, 0..self.n, 0..self.n);
    }

    /// Transform `a` in place, doing the first (column) pass only on the
    /// columns `cols` and the second (row) pass only on the rows `rows`. This
    /// is exact when the skipped columns are zero on input and the skipped
    /// rows are not needed on output (zero padding and cropping).
    pub fn process_partial(
        &self,
        a: &mut DMatrix<C64>,
        cols: std::ops::Range<usize>,
        rows: std::ops::Range<usize>,
    ) {
        let n = self.n;
        debug_assert_eq!(a.nrows(), n);
        let mut scratch = vec![C64::new(0.0, 0.0); self.plan.get_inplace_scratch_len()];
        let data = a.as_mut_slice();
        for c in cols {
            self.plan
                .process_with_scratch(&mut data[c * n..(c + 1) * n], &mut scratch);
        }
        a.transpose_mut();
        let data = a.as_mut_slice();
        for r in rows {
            self.plan
                .process_with_scratch(&mut data[r * n..(r + 1) * n], &mut scratch);
        }
        a.transpose_mut();
    }
}
