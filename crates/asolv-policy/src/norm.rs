//! TOTO's normalisation statistics (`BCAgent.get_stats`): per-column mean and standard
//! deviation, a standard deviation below 1e-4 replaced by 1 (constant columns pass through
//! unscaled). TOTO takes `std(0)` of a torch tensor, the unbiased one (divisor N - 1).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Stats {
    /// Statistics of the columns of a row-major (rows, dim) matrix, accumulated in f64; the
    /// standard deviation unbiased (divisor rows - 1, as torch's `std`) or the population one
    /// (rows). With one row the unbiased one is undefined (torch: NaN) and is taken as 1.
    pub fn of(data: &[f32], dim: usize, unbiased: bool) -> Stats {
        let rows = (data.len() / dim.max(1)).max(1) as f64;
        let divisor = if unbiased { rows - 1.0 } else { rows };
        let mut mean = vec![0f64; dim];
        for row in data.chunks_exact(dim) {
            row.iter().zip(&mut mean).for_each(|(&x, m)| *m += x as f64);
        }
        mean.iter_mut().for_each(|m| *m /= rows);
        let mut var = vec![0f64; dim];
        for row in data.chunks_exact(dim) {
            row.iter().zip(&mean).zip(&mut var).for_each(|((&x, m), v)| *v += (x as f64 - m).powi(2));
        }
        let std = var.iter().map(|v| (v / divisor).sqrt()).map(|s| if !(s >= 1e-4) { 1.0 } else { s as f32 }).collect();
        Stats { mean: mean.iter().map(|&m| m as f32).collect(), std }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_std_with_constant_columns_unscaled() {
        // Columns: [1, 2, 3, 4] -> mean 2.5, squared deviations 5, std sqrt(5/3) unbiased,
        // sqrt(5/4) population; [5, 5, 5, 5] -> std 0 -> 1; [0, 0, 0, 1e-5] -> std 5e-6 < 1e-4 -> 1.
        let data = [1.0, 5.0, 0.0, 2.0, 5.0, 0.0, 3.0, 5.0, 0.0, 4.0, 5.0, 1e-5];
        let s = Stats::of(&data, 3, true);
        assert_eq!(s.mean[..2], [2.5, 5.0]);
        assert!((s.mean[2] - 2.5e-6).abs() < 1e-12);
        assert_eq!(s.std, vec![(5.0f64 / 3.0).sqrt() as f32, 1.0, 1.0]);
        assert_eq!(Stats::of(&data, 3, false).std, vec![1.25f64.sqrt() as f32, 1.0, 1.0]);
        // One row: the unbiased std is undefined; taken as 1 rather than TOTO's NaN.
        assert_eq!(Stats::of(&[3.0, 4.0], 2, true).std, vec![1.0, 1.0]);
    }
}
