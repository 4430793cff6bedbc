//! Segmentation metrics of the paper's Table 1 (DESIGN.md, "Metrics"): Dice, HD95, CD,
//! CD_heart, and false-positive voxels on empty targets.
//!
//! # Surfaces of masks
//!
//! The surface of a mask is represented by the centres of its *exposed voxel faces*
//! (faces between a foreground voxel and a background or out-of-grid voxel), in world
//! millimetres. On an isotropic grid these samples are area-uniform; they lie exactly on
//! the voxelised surface, so a mask compared with itself has distance 0 and a mask whose
//! face touches the heart has CD_heart 0 at that face. (The issue allows boundary-voxel
//! samples for masks; face centres are the same idea without the half-voxel bias.)
//!
//! * HD95: the 95th percentile of the pooled symmetric distances `{d(a, B)} ∪ {d(b, A)}`
//!   (nearest-rank percentile).
//! * CD: `½ (mean_a d(a, B) + mean_b d(b, A))`.
//! * CD_heart: `mean_a d(a, S_heart)` over the calcification's surface samples, with the
//!   exact point–triangle distance to the heart's boundary surface.
//!
//! Distances between two masks are undefined when either is empty: they are `None`.

use crate::morphology::foreground_indices;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::Volume;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// Errors of the metric functions.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum MetricError {
    /// The two masks are not on compatible grids.
    #[error("the masks are on different grids ({0}); resample one onto the other's grid first (same spacing and orientation, voxel centres aligned)")]
    GridMismatch(String),
}

/// The metrics of one prediction against one target.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SegMetrics {
    /// Predicted foreground voxels.
    pub pred_voxels: usize,
    /// Target foreground voxels.
    pub truth_voxels: usize,
    /// Dice overlap (1 when both are empty).
    pub dice: f64,
    /// HD95 (mm); `None` when either mask is empty.
    pub hd95: Option<f64>,
    /// Mean symmetric chamfer distance (mm); `None` when either mask is empty.
    pub cd: Option<f64>,
    /// CD_heart of the prediction (mm); `None` when no heart surface was given or the
    /// prediction is empty.
    pub cd_heart: Option<f64>,
    /// Predicted voxels when the target is empty; `None` for a non-empty target.
    pub false_positive_voxels: Option<usize>,
}

/// Computes every metric of `pred` against `truth`; `heart` (the heart's boundary
/// surface) enables CD_heart. The grids must be aligned (see [`aligned_offset`]).
pub fn evaluate(pred: &Volume<u8>, truth: &Volume<u8>, heart: Option<&TriangleBvh>) -> Result<SegMetrics, MetricError> {
    let (pred_voxels, truth_voxels, inter) = overlap_counts(pred, truth)?;
    let dice = dice_from_counts(pred_voxels, truth_voxels, inter);
    let pa = surface_points(pred);
    let pb = surface_points(truth);
    let (hd95, cd) = match symmetric_distances(&pa, &pb) {
        Some(d) => (Some(percentile(&d.pooled(), 0.95)), Some(0.5 * (mean(&d.a_to_b) + mean(&d.b_to_a)))),
        None => (None, None),
    };
    let cd_heart = heart.and_then(|h| cd_heart_points(&pa, h));
    Ok(SegMetrics {
        pred_voxels,
        truth_voxels,
        dice,
        hd95,
        cd,
        cd_heart,
        false_positive_voxels: (truth_voxels == 0).then_some(pred_voxels),
    })
}

/// Dice overlap `2|A∩B| / (|A| + |B|)`; 1 when both are empty.
pub fn dice(a: &Volume<u8>, b: &Volume<u8>) -> Result<f64, MetricError> {
    let (na, nb, i) = overlap_counts(a, b)?;
    Ok(dice_from_counts(na, nb, i))
}

fn dice_from_counts(na: usize, nb: usize, inter: usize) -> f64 {
    if na + nb == 0 {
        1.0
    } else {
        2.0 * inter as f64 / (na + nb) as f64
    }
}

/// HD95 (mm) between the surfaces of two masks; `None` when either is empty.
pub fn hd95(a: &Volume<u8>, b: &Volume<u8>) -> Option<f64> {
    symmetric_distances(&surface_points(a), &surface_points(b)).map(|d| percentile(&d.pooled(), 0.95))
}

/// Mean symmetric chamfer distance (mm) between the surfaces of two masks; `None` when
/// either is empty.
pub fn chamfer(a: &Volume<u8>, b: &Volume<u8>) -> Option<f64> {
    symmetric_distances(&surface_points(a), &surface_points(b)).map(|d| 0.5 * (mean(&d.a_to_b) + mean(&d.b_to_a)))
}

/// CD_heart (mm): mean distance from the calcification mask's surface samples to the
/// heart surface; `None` for an empty mask or an empty heart.
pub fn cd_heart(calc: &Volume<u8>, heart: &TriangleBvh) -> Option<f64> {
    cd_heart_points(&surface_points(calc), heart)
}

fn cd_heart_points(p: &[[f64; 3]], heart: &TriangleBvh) -> Option<f64> {
    if p.is_empty() || heart.num_triangles() == 0 {
        return None;
    }
    let d: Vec<f64> = p.par_iter().map(|&x| heart.distance(x)).collect();
    Some(mean(&d))
}

/// Foreground voxels of a prediction (the false positives when the target is empty).
pub fn false_positive_voxels(pred: &Volume<u8>) -> usize {
    pred.data.par_iter().filter(|&&v| v != 0).count()
}

/// The integer offset `o` with `b`'s voxel `v` at `a`'s voxel `v + o`, when the grids
/// have the same linear part (relative 1e-6) and voxel centres coincide (to 1e-3
/// voxel); `None` otherwise.
pub fn aligned_offset(a: &Volume<u8>, b: &Volume<u8>) -> Option<[i64; 3]> {
    let (la, lb) = (a.affine().linear(), b.affine().linear());
    let scale = la.iter().flatten().map(|x| x.abs()).fold(0.0, f64::max).max(1e-300);
    if la.iter().flatten().zip(lb.iter().flatten()).any(|(x, y)| (x - y).abs() > 1e-6 * scale) {
        return None;
    }
    let o = a.world_to_voxel(b.voxel_to_world([0.0; 3]));
    let r = o.map(f64::round);
    if (0..3).any(|k| (o[k] - r[k]).abs() > 1e-3) {
        return None;
    }
    Some(r.map(|x| x as i64))
}

/// `(|A|, |B|, |A ∩ B|)` on aligned grids (B may be a crop of A's grid or vice versa).
fn overlap_counts(a: &Volume<u8>, b: &Volume<u8>) -> Result<(usize, usize, usize), MetricError> {
    let off = aligned_offset(a, b).ok_or_else(|| {
        MetricError::GridMismatch(format!(
            "spacing {:?} vs {:?}, origin {:?} vs {:?}",
            a.spacing(),
            b.spacing(),
            a.voxel_to_world([0.0; 3]),
            b.voxel_to_world([0.0; 3])
        ))
    })?;
    let fb = foreground_indices(b);
    let inter = fb
        .par_iter()
        .filter(|&&n| {
            let v = b.ijk(n);
            a.get_checked(v[0] as i64 + off[0], v[1] as i64 + off[1], v[2] as i64 + off[2]).is_some_and(|x| x != 0)
        })
        .count();
    Ok((false_positive_voxels(a), fb.len(), inter))
}

/// World centres of the exposed faces of the mask's voxels (faces towards background or
/// outside the grid), in voxel order then face order (−i, +i, −j, +j, −k, +k).
pub fn surface_points(mask: &Volume<u8>) -> Vec<[f64; 3]> {
    let fg = foreground_indices(mask);
    const DIRS: [[i64; 3]; 6] = [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]];
    fg.par_iter()
        .flat_map_iter(|&n| {
            let v = mask.ijk(n).map(|x| x as i64);
            DIRS.iter().filter_map(move |d| {
                let q = [v[0] + d[0], v[1] + d[1], v[2] + d[2]];
                let exposed = matches!(mask.get_checked(q[0], q[1], q[2]), None | Some(0));
                exposed.then(|| {
                    mask.voxel_to_world([
                        v[0] as f64 + 0.5 * d[0] as f64,
                        v[1] as f64 + 0.5 * d[1] as f64,
                        v[2] as f64 + 0.5 * d[2] as f64,
                    ])
                })
            })
        })
        .collect()
}

/// Directed nearest distances between two point sets.
pub struct SymmetricDistances {
    /// `d(a, B)` for each `a`.
    pub a_to_b: Vec<f64>,
    /// `d(b, A)` for each `b`.
    pub b_to_a: Vec<f64>,
}

impl SymmetricDistances {
    /// Both directions pooled.
    pub fn pooled(&self) -> Vec<f64> {
        self.a_to_b.iter().chain(self.b_to_a.iter()).copied().collect()
    }
}

/// Nearest-neighbour distances from each point of `a` to `b` and back; `None` when either
/// set is empty.
pub fn symmetric_distances(a: &[[f64; 3]], b: &[[f64; 3]]) -> Option<SymmetricDistances> {
    if a.is_empty() || b.is_empty() {
        return None;
    }
    Some(SymmetricDistances { a_to_b: nearest_distances(a, b), b_to_a: nearest_distances(b, a) })
}

/// Distance from each query point to the nearest point of `set` (`+∞` for an empty set).
pub fn nearest_distances(queries: &[[f64; 3]], set: &[[f64; 3]]) -> Vec<f64> {
    if set.is_empty() {
        return vec![f64::INFINITY; queries.len()];
    }
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(set).expect("kd-tree of finite points");
    queries.par_iter().map(|q| tree.query(q).nearest_one::<SquaredEuclidean<f64>>().execute().distance.sqrt()).collect()
}

/// Nearest-rank percentile `q ∈ [0, 1]` (NaN for an empty slice).
pub fn percentile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::{Affine, TriSurface};

    fn cube(dims: [usize; 3], lo: [usize; 3], hi: [usize; 3], a: Affine) -> Volume<u8> {
        Volume::from_fn(dims, a, |i, j, k| {
            ((lo[0]..hi[0]).contains(&i) && (lo[1]..hi[1]).contains(&j) && (lo[2]..hi[2]).contains(&k)) as u8
        })
    }

    #[test]
    fn identical_masks_score_perfectly() {
        let a = cube([12, 12, 12], [2, 3, 4], [8, 9, 7], Affine::scaling([0.5, 0.5, 0.5]));
        let m = evaluate(&a, &a, None).unwrap();
        assert_eq!(m.dice, 1.0);
        assert_eq!(m.hd95, Some(0.0));
        assert_eq!(m.cd, Some(0.0));
        assert_eq!(m.false_positive_voxels, None);
    }

    #[test]
    fn shifted_cube_has_known_dice_and_distances() {
        let sp = 0.5;
        let af = Affine::scaling([sp; 3]);
        let a = cube([16, 16, 16], [2, 2, 2], [10, 10, 10], af);
        let b = cube([16, 16, 16], [3, 2, 2], [11, 10, 10], af);
        // overlap 7×8×8 of 8×8×8 each
        assert!((dice(&a, &b).unwrap() - 7.0 / 8.0).abs() < 1e-12);
        // the ±i faces are one voxel (0.5 mm) from their counterparts; other faces
        // slide along themselves and are at distance ≤ 0.5 mm, mostly 0
        let h = hd95(&a, &b).unwrap();
        assert!(h <= 0.5 + 1e-12 && h > 0.0, "{h}");
        let c = chamfer(&a, &b).unwrap();
        assert!(c > 0.0 && c < 0.5, "{c}");
    }

    #[test]
    fn crops_of_the_same_grid_compare_and_misaligned_grids_are_refused() {
        let af = Affine::from_parts([[0.0, 1.2, 0.0], [-1.2, 0.0, 0.0], [0.0, 0.0, 1.2]], [5.0, -3.0, 2.0]);
        let a = cube([20, 20, 20], [5, 5, 5], [9, 9, 9], af);
        let c = a.crop([3, 4, 5], [15, 15, 15]);
        assert_eq!(dice(&c, &a).unwrap(), 1.0);
        assert_eq!(dice(&a, &c).unwrap(), 1.0);
        let shifted = Volume::from_data(
            a.dims,
            af.shifted([0, 0, 0])
                .compose(&Affine::from_parts([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [0.5, 0.0, 0.0])),
            a.data.clone(),
        )
        .unwrap();
        assert!(matches!(dice(&a, &shifted), Err(MetricError::GridMismatch(_))));
    }

    #[test]
    fn empty_target_reports_false_positives_and_no_distances() {
        let af = Affine::IDENTITY;
        let a = cube([8, 8, 8], [1, 1, 1], [3, 2, 2], af);
        let e = Volume::filled([8, 8, 8], af, 0u8);
        let m = evaluate(&a, &e, None).unwrap();
        assert_eq!(m.false_positive_voxels, Some(2));
        assert_eq!(m.dice, 0.0);
        assert_eq!(m.hd95, None);
        let m = evaluate(&e, &e, None).unwrap();
        assert_eq!((m.dice, m.false_positive_voxels), (1.0, Some(0)));
    }

    #[test]
    fn cd_heart_is_zero_for_a_face_on_the_heart_and_grows_with_the_gap() {
        // heart: the plane x = 4.5 as two big triangles (voxel faces between i = 4 and 5)
        let heart = TriSurface::new(vec![[4.5, -50.0, -50.0], [4.5, 50.0, -50.0], [4.5, 0.0, 50.0]], vec![[0, 1, 2]]);
        let bvh = TriangleBvh::new(&heart);
        // one voxel at i = 4: its +i face lies on the plane, the others at 0.5 (±j, ±k
        // face centres are 0.5 from the plane) and 1.0 (the −i face)
        let v = cube([10, 10, 10], [4, 4, 4], [5, 5, 5], Affine::IDENTITY);
        let c = cd_heart(&v, &bvh).unwrap();
        assert!((c - (0.0 + 1.0 + 4.0 * 0.5) / 6.0).abs() < 1e-12, "{c}");
        let far = cube([10, 10, 10], [1, 4, 4], [2, 5, 5], Affine::IDENTITY);
        assert!(cd_heart(&far, &bvh).unwrap() > c + 2.9);
    }

    #[test]
    fn percentile_is_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(|x| x as f64).collect();
        assert_eq!(percentile(&v, 0.95), 95.0);
        assert_eq!(percentile(&[3.0], 0.95), 3.0);
    }
}
