//! The chamfer term of the GDL + chamfer loss (the paper's Eq. (chamfer), `L_Gch`):
//! the symmetric chamfer distance between points on the predicted surface and points on the
//! target surface, differentiable with respect to the predicted probabilities.
//!
//! # Surfaces (marching tetrahedra, as DMTet)
//!
//! The voxel centres of a crop are the vertices of a grid; every cube of 2×2×2 neighbouring
//! centres is split into the 6 tetrahedra of the Kuhn (Freudenthal) triangulation: the paths
//! from corner `(0,0,0)` to `(1,1,1)` that step along `x`, `y`, `z` in each of the 6 orders.
//! The split is the same in every cube, so neighbouring cubes share their faces and the edges
//! are exactly the grid vertex pairs `(v, v + d)` with `d` one of the 7 non-zero 0/1 vectors
//! ([`KUHN_DIRECTIONS`]): 3 cube edges, 3 face diagonals, 1 body diagonal. An edge whose end
//! values straddle ½ (one `≥ ½`, the other `< ½`) carries one surface point at the linear
//! zero crossing of `p − ½`:
//!
//! ```text
//! x = a + (b − a) · t,   t = (p_a − ½) / (p_a − p_b)  ∈ (0, 1]
//! ```
//!
//! These points are the vertices of the marching-tetrahedra surface of `p = ½` (the surface
//! DMTet extracts), and serve as the point clouds `A` (prediction) and `B` (target) of the
//! paper's equation. For the prediction, `t` is computed with tensor ops from `p_a` and `p_b`
//! gathered out of the probability tensor (`select` on the flattened tensor), so `x` — and
//! the loss — is differentiable in `p`; the set of crossing edges is piecewise constant in `p`
//! (as in DMTet) and carries no gradient. For the target, the same rule on the binary label
//! gives the edge midpoints; they are constants.
//!
//! # Distance
//!
//! `C(A, B) = 1/|A| Σ_a min_b ‖a − b‖² + 1/|B| Σ_b min_a ‖b − a‖²`, squared distances in
//! **voxel units** (training crops are on the model's isotropic grid, 1.25 mm: multiply by
//! 1.5625 for mm²). The nearest neighbours are found on the CPU with detached values (brute
//! force on small sets with the lowest index winning ties, else a k-d tree, both
//! deterministic); the squared distances to them are then computed with tensor ops, so
//! gradients flow into `p` through the point positions.
//!
//! # Empty surfaces
//!
//! When either surface is empty (no calcium in the target crop, or no predicted voxel at or
//! above ½, or one of them fills the crop) the distance is undefined; the term is then **0**
//! for that sample and the GDL term alone carries the loss (with ε₁ = 100, GDL makes every
//! predicted voxel on an empty target cost, and a missed target costs its whole Dice). The
//! batch value is the mean over the samples, the empty ones counting 0.

use crate::target::Target;
use burn::prelude::*;
use burn::tensor::Int;
use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// The 7 edge directions of the Kuhn triangulation of a cube grid.
pub const KUHN_DIRECTIONS: [[usize; 3]; 7] =
    [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1]];

/// The 6 tetrahedra of the Kuhn split of the unit cube, as corner indices `x + 2y + 4z`.
pub const KUHN_TETS: [[usize; 4]; 6] =
    [[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]];

/// Edges of the Kuhn triangulation whose end values straddle `level`, on a grid of
/// `dims = [nx, ny, nz]` (values x-fastest): pairs of flat vertex indices `(a, b)` with
/// `b = a + d` for `d` in [`KUHN_DIRECTIONS`], in increasing `(a, d)` order.
pub fn crossing_edges(values: &[f32], dims: [usize; 3], level: f32) -> Vec<(u32, u32)> {
    let [nx, ny, nz] = dims;
    debug_assert_eq!(values.len(), nx * ny * nz);
    let mut out = Vec::new();
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let a = x + nx * (y + ny * z);
                let ina = values[a] >= level;
                for d in KUHN_DIRECTIONS {
                    let (bx, by, bz) = (x + d[0], y + d[1], z + d[2]);
                    if bx >= nx || by >= ny || bz >= nz {
                        continue;
                    }
                    let b = bx + nx * (by + ny * bz);
                    if (values[b] >= level) != ina {
                        out.push((a as u32, b as u32));
                    }
                }
            }
        }
    }
    out
}

fn coords(i: u32, dims: [usize; 3]) -> [f64; 3] {
    let i = i as usize;
    [(i % dims[0]) as f64, ((i / dims[0]) % dims[1]) as f64, (i / (dims[0] * dims[1])) as f64]
}

/// The crossing points of `edges` on `values` (see the module docs), in voxel units.
pub fn crossing_points(values: &[f32], dims: [usize; 3], edges: &[(u32, u32)], level: f32) -> Vec<[f64; 3]> {
    edges
        .iter()
        .map(|&(a, b)| {
            let (pa, pb) = (values[a as usize] as f64, values[b as usize] as f64);
            let t = (pa - level as f64) / (pa - pb);
            let (ca, cb) = (coords(a, dims), coords(b, dims));
            std::array::from_fn(|k| ca[k] + (cb[k] - ca[k]) * t)
        })
        .collect()
}

/// Index into `set` of the nearest point of each query (squared Euclidean distance).
/// Deterministic: brute force with the lowest index winning ties when
/// `|set|·|queries| ≤ 2^20`, else a k-d tree. `set` must not be empty.
pub fn nearest(set: &[[f64; 3]], queries: &[[f64; 3]]) -> Vec<u32> {
    assert!(!set.is_empty(), "nearest: empty set");
    let d2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>();
    if set.len() * queries.len() <= 1 << 20 {
        return queries
            .iter()
            .map(|q| {
                let mut best = (f64::INFINITY, 0u32);
                for (i, s) in set.iter().enumerate() {
                    let d = d2(q, s);
                    if d < best.0 {
                        best = (d, i as u32);
                    }
                }
                best.1
            })
            .collect();
    }
    use rayon::prelude::*;
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(set).expect("k-d tree of finite points");
    queries.par_iter().map(|q| tree.query(q).nearest_one::<SquaredEuclidean<f64>>().execute().item as u32).collect()
}

fn int_tensor(v: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::<1, Int>::from_data(TensorData::new(v, [n]), device)
}

fn float_tensor(v: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(v, shape), device)
}

/// The chamfer term (module docs) of probabilities `p` (`[n, 1, d, h, w]`) against
/// `target.y`: mean over the batch of `C(A_s, B_s)` in squared voxels, 0 for a sample where
/// either surface is empty. Returns a 1-element tensor, differentiable in `p`.
pub fn chamfer(p: Tensor<5>, target: &Target) -> Tensor<1> {
    let device = p.device();
    let [n, _, d, h, w] = p.dims();
    let dims = [w, h, d];
    let v = w * h * d;
    let pv = p.clone().detach().into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 probabilities");
    let yv = target.y.clone().detach().into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 labels");
    let flat = p.reshape([-1]);
    let mut total: Option<Tensor<1>> = None;
    for s in 0..n {
        let (ps, ys) = (&pv[s * v..(s + 1) * v], &yv[s * v..(s + 1) * v]);
        let pred_edges = crossing_edges(ps, dims, 0.5);
        let target_edges = crossing_edges(ys, dims, 0.5);
        if pred_edges.is_empty() || target_edges.is_empty() {
            continue;
        }
        let a_fixed = crossing_points(ps, dims, &pred_edges, 0.5);
        let b = crossing_points(ys, dims, &target_edges, 0.5);
        let nn_of_a = nearest(&b, &a_fixed);
        let nn_of_b = nearest(&a_fixed, &b);
        // differentiable predicted points: x = base + dir · t(p_a, p_b)
        let m = pred_edges.len();
        let off = (s * v) as i64;
        let ia = int_tensor(pred_edges.iter().map(|e| e.0 as i64 + off).collect(), &device);
        let ib = int_tensor(pred_edges.iter().map(|e| e.1 as i64 + off).collect(), &device);
        let mut base = Vec::with_capacity(3 * m);
        let mut dir = Vec::with_capacity(3 * m);
        for &(ea, eb) in &pred_edges {
            let (ca, cb) = (coords(ea, dims), coords(eb, dims));
            for k in 0..3 {
                base.push(ca[k] as f32);
                dir.push((cb[k] - ca[k]) as f32);
            }
        }
        let pa = flat.clone().select(0, ia);
        let pb = flat.clone().select(0, ib);
        let t = (pa.clone().sub_scalar(0.5) / (pa - pb)).reshape([m as i32, 1]);
        let x = float_tensor(base, [m, 3], &device) + float_tensor(dir, [m, 3], &device) * t;
        let b_of_a: Vec<f32> = nn_of_a.iter().flat_map(|&j| b[j as usize].map(|c| c as f32)).collect();
        let a_to_b = (x.clone() - float_tensor(b_of_a, [m, 3], &device)).powi_scalar(2).sum_dim(1).mean();
        let k = b.len();
        let bt = float_tensor(b.iter().flat_map(|q| q.map(|c| c as f32)).collect(), [k, 3], &device);
        let x_of_b = x.select(0, int_tensor(nn_of_b.iter().map(|&i| i as i64).collect(), &device));
        let b_to_a = (bt - x_of_b).powi_scalar(2).sum_dim(1).mean();
        let term = a_to_b + b_to_a;
        total = Some(match total {
            Some(t) => t + term,
            None => term,
        });
    }
    match total {
        Some(t) => t.div_scalar(n as f64),
        None => Tensor::<1>::zeros([1], &device),
    }
}

/// The chamfer distance (module docs) between the `½`-surfaces of two grids of values, on
/// the CPU (no gradient); `None` when either surface is empty.
pub fn chamfer_value(a: &[f32], b: &[f32], dims: [usize; 3]) -> Option<f64> {
    let pa = crossing_points(a, dims, &crossing_edges(a, dims, 0.5), 0.5);
    let pb = crossing_points(b, dims, &crossing_edges(b, dims, 0.5), 0.5);
    if pa.is_empty() || pb.is_empty() {
        return None;
    }
    let d2 = |p: &[f64; 3], q: &[f64; 3]| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
    let one = |from: &[[f64; 3]], to: &[[f64; 3]]| {
        let nn = nearest(to, from);
        from.iter().zip(&nn).map(|(p, &j)| d2(p, &to[j as usize])).sum::<f64>() / from.len() as f64
    };
    Some(one(&pa, &pb) + one(&pb, &pa))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kuhn_tets_use_exactly_the_kuhn_directions() {
        // every edge of every tetrahedron is a corner pair differing by one of the 7 directions
        let c = |i: usize| [i & 1, (i >> 1) & 1, (i >> 2) & 1];
        let mut seen = std::collections::BTreeSet::new();
        for t in KUHN_TETS {
            for i in 0..4 {
                for j in i + 1..4 {
                    let (a, b) = (c(t[i].min(t[j])), c(t[i].max(t[j])));
                    let d: [usize; 3] = std::array::from_fn(|k| b[k] - a[k]);
                    assert!(KUHN_DIRECTIONS.contains(&d), "{t:?}: {a:?}→{b:?}");
                    seen.insert((t[i].min(t[j]), t[i].max(t[j])));
                }
            }
        }
        // 12 cube edges + 6 face diagonals (one per face) + the body diagonal
        assert_eq!(seen.len(), 19);
        // the 6 tetrahedra fill the cube: volumes 1/6 each
        let vol: f64 = KUHN_TETS
            .iter()
            .map(|t| {
                let p: Vec<[f64; 3]> = t.iter().map(|&i| c(i).map(|v| v as f64)).collect();
                let e = |k: usize| [p[k][0] - p[0][0], p[k][1] - p[0][1], p[k][2] - p[0][2]];
                let (a, b, cc) = (e(1), e(2), e(3));
                (a[0] * (b[1] * cc[2] - b[2] * cc[1]) - a[1] * (b[0] * cc[2] - b[2] * cc[0])
                    + a[2] * (b[0] * cc[1] - b[1] * cc[0]))
                    .abs()
                    / 6.0
            })
            .sum();
        assert!((vol - 1.0).abs() < 1e-12);
    }

    #[test]
    fn crossing_points_lie_at_the_linear_zero_crossing() {
        // 2×1×1 grid: values 0.8 and 0.2 → crossing at t = 0.3/0.6 = 0.5
        let e = crossing_edges(&[0.8, 0.2], [2, 1, 1], 0.5);
        assert_eq!(e, vec![(0, 1)]);
        let p = crossing_points(&[0.8, 0.2], [2, 1, 1], &e, 0.5);
        assert!((p[0][0] - 0.5).abs() < 1e-6, "{p:?}");
        let p = crossing_points(&[0.9, 0.4], [2, 1, 1], &e, 0.5);
        assert!((p[0][0] - 0.8).abs() < 1e-6, "{p:?}");
        assert!(crossing_edges(&[0.6, 0.7], [2, 1, 1], 0.5).is_empty());
    }

    #[test]
    fn nearest_brute_force_and_tree_agree() {
        use rand::{Rng, SeedableRng};
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let set: Vec<[f64; 3]> = (0..1500).map(|_| std::array::from_fn(|_| r.gen_range(0.0..20.0))).collect();
        let q: Vec<[f64; 3]> = (0..800).map(|_| std::array::from_fn(|_| r.gen_range(0.0..20.0))).collect();
        let tree = nearest(&set, &q); // 1.2e6 pairs: the k-d tree
        let d2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>();
        for (qi, &i) in q.iter().zip(&tree) {
            let best = set.iter().map(|s| d2(qi, s)).fold(f64::INFINITY, f64::min);
            assert!((d2(qi, &set[i as usize]) - best).abs() < 1e-12);
        }
        // ties: the lowest index
        assert_eq!(nearest(&[[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], &[[0.0, 0.0, 0.0]]), vec![0]);
    }
}
