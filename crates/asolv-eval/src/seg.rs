//! Segmentation metrics of slot masks against ground-truth object ids: FG-ARI (the adjusted
//! Rand index over foreground pixels, as in the slot-attention literature) and mIoU with a
//! Hungarian matching of predicted segments to ground-truth objects.

use std::collections::HashMap;

fn pairs(n: u64) -> f64 {
    (n * n.saturating_sub(1)) as f64 / 2.0
}

/// Adjusted Rand index of two labelings of the same items (scikit-learn's
/// `adjusted_rand_score`, including its convention that two single-cluster or two all-singleton
/// labelings score 1).
pub fn adjusted_rand_index(truth: &[u32], pred: &[u32]) -> f64 {
    assert_eq!(truth.len(), pred.len(), "labelings of different lengths");
    let n = truth.len() as u64;
    let mut table: HashMap<(u32, u32), u64> = HashMap::new();
    let (mut rows, mut cols): (HashMap<u32, u64>, HashMap<u32, u64>) = (HashMap::new(), HashMap::new());
    for (&t, &p) in truth.iter().zip(pred) {
        *table.entry((t, p)).or_default() += 1;
        *rows.entry(t).or_default() += 1;
        *cols.entry(p).or_default() += 1;
    }
    let (k_true, k_pred) = (rows.len(), cols.len());
    if k_true == k_pred && (k_true <= 1 || k_true as u64 == n) {
        return 1.0;
    }
    let index: f64 = table.values().map(|&c| pairs(c)).sum();
    let (a, b): (f64, f64) = (rows.values().map(|&c| pairs(c)).sum(), cols.values().map(|&c| pairs(c)).sum());
    let expected = a * b / pairs(n);
    let max = (a + b) / 2.0;
    if max == expected {
        return 1.0;
    }
    (index - expected) / (max - expected)
}

/// FG-ARI: the ARI over the pixels whose ground-truth id is not background.
pub fn fg_ari(truth: &[u32], pred: &[u32], is_background: impl Fn(u32) -> bool) -> Option<f64> {
    let (t, p): (Vec<u32>, Vec<u32>) = truth.iter().zip(pred).filter(|(t, _)| !is_background(**t)).map(|(t, p)| (*t, *p)).unzip();
    (!t.is_empty()).then(|| adjusted_rand_index(&t, &p))
}

/// mIoU: the mean of [`matched_ious`], None when no ground-truth segment is present.
pub fn mean_iou(ious: &[(u32, f64)]) -> Option<f64> {
    (!ious.is_empty()).then(|| ious.iter().map(|(_, iou)| iou).sum::<f64>() / ious.len() as f64)
}

/// Each ground-truth segment present (ascending id; those `is_background` accepts are left out)
/// with its IoU with the predicted segment it is matched to, each predicted segment matched to
/// at most one so that the total IoU is largest; a segment left without a match scores 0.
pub fn matched_ious(truth: &[u32], pred: &[u32], is_background: impl Fn(u32) -> bool) -> Vec<(u32, f64)> {
    matched_segments(truth, pred, is_background).into_iter().map(|(g, _, iou)| (g, iou)).collect()
}

/// [`matched_ious`] with the predicted segment each ground-truth segment is matched to (None
/// when it is left without one): (truth id, predicted id, IoU).
pub fn matched_segments(truth: &[u32], pred: &[u32], is_background: impl Fn(u32) -> bool) -> Vec<(u32, Option<u32>, f64)> {
    let mut gt_ids: Vec<u32> = truth.iter().copied().filter(|&t| !is_background(t)).collect();
    gt_ids.sort_unstable();
    gt_ids.dedup();
    let mut pred_ids: Vec<u32> = pred.to_vec();
    pred_ids.sort_unstable();
    pred_ids.dedup();
    if gt_ids.is_empty() {
        return Vec::new();
    }
    let gi: HashMap<u32, usize> = gt_ids.iter().enumerate().map(|(i, &g)| (g, i)).collect();
    let pi: HashMap<u32, usize> = pred_ids.iter().enumerate().map(|(i, &p)| (p, i)).collect();
    let (ng, np) = (gt_ids.len(), pred_ids.len());
    let (mut inter, mut gt_area, mut pred_area) = (vec![0u64; ng * np], vec![0u64; ng], vec![0u64; np]);
    for (&t, &p) in truth.iter().zip(pred) {
        let j = pi[&p];
        pred_area[j] += 1;
        if let Some(&i) = gi.get(&t) {
            gt_area[i] += 1;
            inter[i * np + j] += 1;
        }
    }
    let iou: Vec<f64> = (0..ng * np)
        .map(|k| {
            let (i, j) = (k / np, k % np);
            let union = gt_area[i] + pred_area[j] - inter[k];
            if union == 0 { 0.0 } else { inter[k] as f64 / union as f64 }
        })
        .collect();
    let assignment = hungarian_max(&iou, ng, np);
    gt_ids.iter().zip(&assignment).enumerate().map(|(i, (&g, j))| (g, j.map(|j| pred_ids[j]), j.map_or(0.0, |j| iou[i * np + j]))).collect()
}

/// Maximum-weight assignment of rows to columns (each used at most once) for a row-major
/// `rows x cols` weight matrix: the Hungarian algorithm on the padded square cost matrix.
pub fn hungarian_max(weights: &[f64], rows: usize, cols: usize) -> Vec<Option<usize>> {
    let n = rows.max(cols);
    let max_w = weights.iter().copied().fold(0.0, f64::max);
    // Cost = max - weight; padding costs max (weight 0).
    let cost = |i: usize, j: usize| if i < rows && j < cols { max_w - weights[i * cols + j] } else { max_w };
    // Jonker-Volgenant style potentials (1-indexed, as in the classic O(n^3) formulation).
    let (mut u, mut v) = (vec![0.0; n + 1], vec![0.0; n + 1]);
    let (mut p, mut way) = (vec![0usize; n + 1], vec![0usize; n + 1]);
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![f64::INFINITY; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let (mut delta, mut j1) = (f64::INFINITY, 0);
            for j in 1..=n {
                if !used[j] {
                    let cur = cost(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![None; rows];
    for j in 1..=n {
        if p[j] >= 1 && p[j] <= rows && j <= cols {
            out[p[j] - 1] = Some(j - 1);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ari_matches_hand_computed_values() {
        // Identical up to renaming: 1.
        assert_eq!(adjusted_rand_index(&[0, 0, 1, 1], &[5, 5, 7, 7]), 1.0);
        // scikit-learn: adjusted_rand_score([0, 0, 1, 1], [0, 0, 1, 2]) = 0.5714285714285715
        // (index 1, a 2, b 1, expected 1/3, max 1.5 -> (1 - 1/3) / (1.5 - 1/3) = 4/7).
        assert!((adjusted_rand_index(&[0, 0, 1, 1], &[0, 0, 1, 2]) - 4.0 / 7.0).abs() < 1e-12);
        // adjusted_rand_score([0, 0, 1, 1], [0, 1, 0, 1]) = -0.5
        assert!((adjusted_rand_index(&[0, 0, 1, 1], &[0, 1, 0, 1]) + 0.5).abs() < 1e-12);
        // One cluster each: 1 by convention.
        assert_eq!(adjusted_rand_index(&[3, 3, 3], &[1, 1, 1]), 1.0);
    }

    #[test]
    fn fg_ari_ignores_background_pixels() {
        // Background (id 0) predictions are wrong but do not count.
        let truth = [0, 0, 1, 1, 2, 2];
        let pred = [9, 8, 1, 1, 2, 2];
        assert_eq!(fg_ari(&truth, &pred, |t| t == 0), Some(1.0));
        assert_eq!(fg_ari(&[0, 0], &[1, 2], |t| t == 0), None);
    }

    #[test]
    fn miou_matches_segments_one_to_one_for_the_largest_total() {
        // GT objects 1 (pixels 0-3) and 2 (4-7); prediction A covers 0-5, B covers 6-7.
        let truth = [1, 1, 1, 1, 2, 2, 2, 2];
        let pred = [0, 0, 0, 0, 0, 0, 1, 1];
        // IoU(1, A) = 4/6, IoU(2, A) = 2/8, IoU(2, B) = 2/4: best is 1-A, 2-B: (2/3 + 1/2) / 2.
        let m = mean_iou(&matched_ious(&truth, &pred, |_| false)).unwrap();
        assert!((m - (2.0 / 3.0 + 0.5) / 2.0).abs() < 1e-12, "{m}");
        // More objects than segments: the unmatched object scores 0.
        let m = mean_iou(&matched_ious(&[1, 1, 2, 2, 3, 3], &[0, 0, 0, 0, 0, 0], |_| false)).unwrap();
        assert!((m - (2.0 / 6.0) / 3.0).abs() < 1e-12, "{m}");
        // Per object: the first case's objects get 2/3 and 1/2; background (0) is left out and
        // its pixels still count in the predicted segments' areas.
        assert_eq!(matched_ious(&truth, &pred, |_| false), vec![(1, 2.0 / 3.0), (2, 0.5)]);
        let with_background = [0, 0, 1, 1, 2, 2];
        assert_eq!(matched_ious(&with_background, &[5, 6, 5, 5, 6, 6], |t| t == 0), vec![(1, 2.0 / 3.0), (2, 2.0 / 3.0)]);
        assert!(matched_ious(&[0, 0], &[1, 2], |t| t == 0).is_empty());
        assert_eq!(mean_iou(&[]), None);
        // The segments matched: 1 to A (0), 2 to B (1); an object left over has none.
        assert_eq!(matched_segments(&truth, &pred, |_| false), vec![(1, Some(0), 2.0 / 3.0), (2, Some(1), 0.5)]);
        assert_eq!(matched_segments(&[1, 1, 2, 2], &[7, 7, 7, 7], |_| false).iter().filter(|m| m.1.is_none()).count(), 1);
    }

    #[test]
    fn hungarian_finds_the_best_assignment_where_greedy_does_not() {
        // Greedy takes (0, 0) = 0.9 then (1, 1) = 0.1: 1.0; the optimum is 0.8 + 0.7 = 1.5.
        let w = [0.9, 0.8, 0.7, 0.1];
        assert_eq!(hungarian_max(&w, 2, 2), vec![Some(1), Some(0)]);
        // Rectangular: 3 rows, 2 columns.
        let w = [0.1, 0.2, 0.9, 0.3, 0.4, 0.8];
        assert_eq!(hungarian_max(&w, 3, 2), vec![None, Some(0), Some(1)]);
    }
}
