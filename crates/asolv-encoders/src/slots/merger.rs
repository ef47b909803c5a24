//! The slot merger: complete-linkage agglomerative clustering of slot vectors under cosine
//! distance, then averaging slots and summing attention within each cluster.
//!
//! Two cuts of the same tree:
//! - [`labels_k`]: exactly K clusters, numbered by their smallest member slot (the paper's
//!   encoder; stable across frames because slot initialisation is shared).
//! - [`labels_threshold`]: SOLV's training-time cut, with scikit-learn's numbering
//!   (`AgglomerativeClustering(distance_threshold, metric="cosine", linkage="complete")`), so
//!   merged slots land in the same rows as in SOLV; two or fewer clusters mean no merge.
//!
//! Clustering runs on the host (8 slots per frame); merging is a differentiable batched matmul.

use burn::tensor::{Device, Tensor, TensorData};

/// A merge of two clusters into cluster `n + i` (scipy's linkage row `i`): ids of the two
/// children (smaller first) and their complete-linkage distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Merge {
    pub children: (usize, usize),
    pub distance: f64,
}

/// scipy's `linkage(X, 'complete', metric='cosine')` for small n: merges in order of distance.
pub fn complete_linkage(points: &[Vec<f32>]) -> Vec<Merge> {
    let n = points.len();
    let norms: Vec<f64> = points.iter().map(|p| p.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()).collect();
    let mut dist = vec![vec![0.0f64; n]; n];
    for i in 0..n {
        for j in 0..n {
            let dot: f64 = points[i].iter().zip(&points[j]).map(|(&a, &b)| a as f64 * b as f64).sum();
            let denom = norms[i] * norms[j];
            dist[i][j] = if i == j { 0.0 } else if denom == 0.0 { 1.0 } else { 1.0 - dot / denom };
        }
    }
    // Active clusters: (id, member points). Complete linkage distance = max member distance.
    let mut clusters: Vec<(usize, Vec<usize>)> = (0..n).map(|i| (i, vec![i])).collect();
    let mut merges = Vec::with_capacity(n.saturating_sub(1));
    while clusters.len() > 1 {
        let mut best = (0, 1, f64::INFINITY);
        for a in 0..clusters.len() {
            for b in a + 1..clusters.len() {
                let d = clusters[a]
                    .1
                    .iter()
                    .flat_map(|&i| clusters[b].1.iter().map(move |&j| (i, j)))
                    .map(|(i, j)| dist[i][j])
                    .fold(f64::NEG_INFINITY, f64::max);
                if d < best.2 {
                    best = (a, b, d);
                }
            }
        }
        let (a, b, d) = best;
        let (ida, idb) = (clusters[a].0, clusters[b].0);
        let mut members = clusters[a].1.clone();
        members.extend(&clusters[b].1);
        clusters.remove(b);
        clusters[a] = (n + merges.len(), members);
        merges.push(Merge { children: (ida.min(idb), ida.max(idb)), distance: d });
    }
    merges
}

/// Leaves under `node` of a linkage tree over `n` points.
fn leaves(node: usize, merges: &[Merge], n: usize, out: &mut Vec<usize>) {
    if node < n {
        out.push(node);
    } else {
        let (a, b) = merges[node - n].children;
        leaves(a, merges, n, out);
        leaves(b, merges, n, out);
    }
}

/// Cluster of each point when the tree is cut at `k` clusters, numbered by smallest member.
pub fn labels_k(merges: &[Merge], n: usize, k: usize) -> Vec<usize> {
    let k = k.clamp(1, n.max(1));
    // The k clusters are the roots left after the first n - k merges.
    let mut roots: Vec<usize> = (0..n).collect();
    for (i, m) in merges.iter().take(n - k).enumerate() {
        roots.retain(|&r| r != m.children.0 && r != m.children.1);
        roots.push(n + i);
    }
    let mut groups: Vec<Vec<usize>> = roots
        .iter()
        .map(|&r| {
            let mut v = Vec::new();
            leaves(r, merges, n, &mut v);
            v
        })
        .collect();
    groups.sort_by_key(|g| *g.iter().min().expect("clusters are non-empty"));
    let mut labels = vec![0; n];
    for (c, g) in groups.iter().enumerate() {
        for &p in g {
            labels[p] = c;
        }
    }
    labels
}

/// scikit-learn's labels for `distance_threshold` (its `_hc_cut`, heap order included),
/// then SOLV's rule: two or fewer clusters -> every slot its own cluster.
pub fn labels_threshold(merges: &[Merge], n: usize, threshold: f64) -> Vec<usize> {
    if n <= 1 {
        return vec![0; n];
    }
    let n_clusters = merges.iter().filter(|m| m.distance >= threshold).count() + 1;
    // Python's heapq on negated node ids, exactly, since labels are heap positions.
    let mut heap: Vec<i64> = vec![-((merges[n - 2].children.1 + 1) as i64)];
    for _ in 0..n_clusters - 1 {
        let (c0, c1) = merges[(-heap[0]) as usize - n].children;
        heap_push(&mut heap, -(c0 as i64));
        heap_pushpop(&mut heap, -(c1 as i64));
    }
    let mut labels = vec![0; n];
    for (i, &node) in heap.iter().enumerate() {
        let mut v = Vec::new();
        leaves((-node) as usize, merges, n, &mut v);
        for p in v {
            labels[p] = i;
        }
    }
    if labels.iter().max().copied().unwrap_or(0) <= 1 { (0..n).collect() } else { labels }
}

fn sift_down(heap: &mut [i64], start: usize, mut pos: usize) {
    let item = heap[pos];
    while pos > start {
        let parent = (pos - 1) >> 1;
        if item < heap[parent] {
            heap[pos] = heap[parent];
            pos = parent;
            continue;
        }
        break;
    }
    heap[pos] = item;
}

fn sift_up(heap: &mut [i64], mut pos: usize) {
    let end = heap.len();
    let start = pos;
    let item = heap[pos];
    let mut child = 2 * pos + 1;
    while child < end {
        let right = child + 1;
        if right < end && heap[child] >= heap[right] {
            child = right;
        }
        heap[pos] = heap[child];
        pos = child;
        child = 2 * pos + 1;
    }
    heap[pos] = item;
    sift_down(heap, start, pos);
}

fn heap_push(heap: &mut Vec<i64>, item: i64) {
    heap.push(item);
    let last = heap.len() - 1;
    sift_down(heap, 0, last);
}

fn heap_pushpop(heap: &mut [i64], item: i64) -> i64 {
    if !heap.is_empty() && heap[0] < item {
        let top = std::mem::replace(&mut heap[0], item);
        sift_up(heap, 0);
        return top;
    }
    item
}

/// The result of merging a batch.
pub struct Merged {
    /// (B, R, D): mean of each cluster's slots; rows past a sample's cluster count are zero.
    pub slots: Tensor<3>,
    /// (B, R, N): summed attention + 1e-8, renormalised over tokens.
    pub attn: Tensor<3>,
    /// Clusters per sample.
    pub counts: Vec<usize>,
}

/// Applies per-sample cluster labels (values < `rows`): `rows` = S for SOLV, K for the head.
/// slots: (B, S, D); attn: (B, S, N).
pub fn merge(slots: Tensor<3>, attn: Tensor<3>, labels: &[Vec<usize>], rows: usize, device: &Device) -> Merged {
    let member = membership(labels, rows, slots.dims()[1], device);
    let counts = labels.iter().map(|l| (0..rows).filter(|c| l.contains(c)).count()).collect();
    let sizes = member.clone().sum_dim(2); // (B, rows, 1)
    let slots = member.clone().matmul(slots) / (sizes + 1e-8);
    let attn = member.matmul(attn) + 1e-8;
    let attn = attn.clone() / attn.sum_dim(2);
    Merged { slots, attn, counts }
}

/// (B, rows, S): 1 where slot j of sample i is in cluster `labels[i][j]`.
fn membership(labels: &[Vec<usize>], rows: usize, s: usize, device: &Device) -> Tensor<3> {
    let b = labels.len();
    let mut member = vec![0.0f32; b * rows * s];
    for (i, l) in labels.iter().enumerate() {
        for (j, &c) in l.iter().enumerate() {
            member[(i * rows + c) * s + j] = 1.0;
        }
    }
    Tensor::<3>::from_data(TensorData::new(member, [b, rows, s]), device)
}

/// Per-token weights (B, S, N) of S slots summed into `rows` clusters by `labels` (each
/// sample's cluster per slot): (B, rows, N). Weights that sum to 1 over the slots still do
/// over the clusters.
pub fn merge_weights(weights: Tensor<3>, labels: &[Vec<usize>], rows: usize, device: &Device) -> Tensor<3> {
    membership(labels, rows, weights.dims()[1], device).matmul(weights)
}

/// Host copies of (B, S, D) slots, one Vec per slot, for clustering.
pub fn slot_vectors(slots: &Tensor<3>) -> Vec<Vec<Vec<f32>>> {
    let [b, s, d] = slots.dims();
    let v: Vec<f32> = slots.try_to_vec_as::<f32>().expect("float tensor");
    (0..b).map(|i| (0..s).map(|j| v[(i * s + j) * d..(i * s + j + 1) * d].to_vec()).collect()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pts() -> Vec<Vec<f32>> {
        // Two tight pairs and two loners, in 2-D directions.
        vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![1.0, 0.01], vec![-1.0, 0.2], vec![0.01, 1.0], vec![0.7, -0.7]]
    }

    #[test]
    fn complete_linkage_merges_closest_first_with_max_distance() {
        let m = complete_linkage(&pts());
        assert_eq!(m.len(), 5);
        // Pairs (0,2) and (1,4) first, both at cosine distance ~5e-5.
        let first: Vec<_> = m[..2].iter().map(|x| x.children).collect();
        assert!(first.contains(&(0, 2)) && first.contains(&(1, 4)), "{m:?}");
        assert!(m.windows(2).all(|w| w[0].distance <= w[1].distance));
        // Root distance is the largest pairwise distance overall (points 0 and 3: 1 - cos).
        let c = -1.0 / 1.04f64.sqrt();
        assert!((m[4].distance - (1.0 - c)).abs() < 1e-6);
    }

    #[test]
    fn k_cut_numbers_clusters_by_smallest_member() {
        let m = complete_linkage(&pts());
        assert_eq!(labels_k(&m, 6, 4), vec![0, 1, 0, 2, 1, 3]);
        assert_eq!(labels_k(&m, 6, 6), vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(labels_k(&m, 6, 1), vec![0; 6]);
    }

    #[test]
    fn threshold_cut_follows_sklearn_heap_numbering() {
        // Hand-run of sklearn's _hc_cut for this tree: nodes are numbered by heap position.
        let m = complete_linkage(&pts());
        let l = labels_threshold(&m, 6, 0.01);
        // Same partition as the 4-cluster cut.
        let k = labels_k(&m, 6, 4);
        for i in 0..6 {
            for j in 0..6 {
                assert_eq!(l[i] == l[j], k[i] == k[j]);
            }
        }
        // A threshold above everything leaves one cluster: SOLV then keeps every slot apart.
        assert_eq!(labels_threshold(&m, 6, 10.0), vec![0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn python_heapq_semantics() {
        let mut h = vec![-9];
        heap_push(&mut h, -3);
        assert_eq!(heap_pushpop(&mut h, -5), -9);
        assert_eq!(h, vec![-5, -3]);
        heap_push(&mut h, -7);
        assert_eq!(h, vec![-7, -3, -5]);
    }
}
