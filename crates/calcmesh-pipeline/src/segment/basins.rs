//! Step 3: the noise of the excess, the candidate voxels and the watershed of `Ẽ` that
//! splits them into basins.

use super::filters::{grow_once, median, robust_sd};
use super::ThresholdParams;
use crate::morphology::neighbours;
use calcmesh_mesh::union_find::UnionFind;

/// The noise of the excess and the levels derived from it.
pub(super) struct ExcessNoise {
    /// `SD_E`: robust SD of the smoothed excess `Ẽ` inside the domain, HU.
    pub(super) sd_e: f64,
    /// `k·SD_E`: a lesion's smoothed peak must exceed it.
    pub(super) noise_margin: f64,
    /// `max(Δ/2, floor_sd·SD)` (SD of the raw excess): no delineation level is lower.
    pub(super) floor: f64,
}

impl ExcessNoise {
    /// Measures the noise inside the domain, away from its edge (where the smoothing mixes
    /// in the zeros outside it).
    pub(super) fn measure(
        dims: [usize; 3],
        domain: &[bool],
        excess: &[f64],
        excess_s: &[f64],
        params: &ThresholdParams,
    ) -> ExcessNoise {
        let outside_domain: Vec<bool> = domain.iter().map(|&d| !d).collect();
        let near_edge = grow_once(dims, &outside_domain);
        let inner: Vec<usize> = (0..domain.len()).filter(|&n| !near_edge[n]).collect();
        let mut pool_vals: Vec<f64> = inner.iter().map(|&n| excess_s[n]).collect();
        let med_e = median(&mut pool_vals);
        let sd_e = robust_sd(&pool_vals, med_e);
        let mut raw_vals: Vec<f64> = inner.iter().map(|&n| excess[n]).collect();
        let med_r = median(&mut raw_vals);
        let sd_raw = robust_sd(&raw_vals, med_r);
        let noise_margin = params.k_sd * sd_e;
        let floor = (0.5 * params.min_margin_hu).max(params.floor_sd * sd_raw);
        ExcessNoise { sd_e, noise_margin, floor }
    }
}

/// `h = max(Δ/2, split_sd·SD_E)`: a basin whose peak stands more than this above the
/// level where it meets a higher one stays a basin of its own.
pub(super) fn merge_height(params: &ThresholdParams, sd_e: f64) -> f64 {
    (0.5 * params.min_margin_hu).max(params.split_sd * sd_e)
}

/// The candidate voxels: in the domain with `E ≥ floor` or `Ẽ` above the noise margin,
/// in descending order of `Ẽ` (ties by index), the order the watershed floods them in.
pub(super) fn candidates(domain: &[bool], excess: &[f64], excess_s: &[f64], noise: &ExcessNoise) -> Vec<usize> {
    let mut cand: Vec<usize> = (0..domain.len())
        .filter(|&n| domain[n] && (excess[n] >= noise.floor || excess_s[n] > noise.noise_margin))
        .collect();
    cand.sort_by(|&a, &b| excess_s[b].total_cmp(&excess_s[a]).then(a.cmp(&b)));
    cand
}

/// The basins of the watershed.
pub(super) struct Basins {
    /// The candidate voxels in flooding order.
    pub(super) cand: Vec<usize>,
    /// Root basin per voxel, `u32::MAX` outside the candidates.
    pub(super) roots: Vec<u32>,
    /// The basins (merged ones point to their root).
    pub(super) sets: UnionFind,
    /// Smoothed peak `Ẽ` per basin (at its first voxel).
    pub(super) peak_s: Vec<f64>,
    /// Raw peak `(E, voxel)` per root basin, over its merged basins.
    pub(super) peak_raw: Vec<(f64, usize)>,
}

/// The larger of two `(E, voxel)` peaks, the lower voxel index on a tie.
fn better(x: (f64, usize), y: (f64, usize)) -> (f64, usize) {
    if y.0 > x.0 || (y.0 == x.0 && y.1 < x.1) {
        y
    } else {
        x
    }
}

/// Floods `cand` (in its order) over the 26-neighbourhood: a voxel with no flooded
/// neighbour starts a basin; otherwise it joins the basin of highest peak among its
/// neighbours', and each other neighbouring basin whose peak stands less than `h` above
/// the voxel's `Ẽ` merges into that one.
pub(super) fn watershed(dims: [usize; 3], cand: Vec<usize>, excess: &[f64], excess_s: &[f64], h: f64) -> Basins {
    let n_vox = excess.len();
    let mut basin = vec![u32::MAX; n_vox];
    let mut sets = UnionFind::new(0);
    let mut peak_s: Vec<f64> = Vec::new();
    let mut peak_raw: Vec<(f64, usize)> = Vec::new();
    for &v in &cand {
        let mut roots: Vec<u32> = Vec::new();
        for m in neighbours(dims, v) {
            if basin[m] != u32::MAX {
                let r = sets.find(basin[m]);
                if !roots.contains(&r) {
                    roots.push(r);
                }
            }
        }
        let main = match roots
            .iter()
            .copied()
            .max_by(|&a, &b| peak_s[a as usize].total_cmp(&peak_s[b as usize]).then(b.cmp(&a)))
        {
            None => {
                let b = sets.push();
                peak_s.push(excess_s[v]);
                peak_raw.push((excess[v], v));
                b
            }
            Some(main) => {
                for &r in &roots {
                    if r != main && peak_s[r as usize] - excess_s[v] < h {
                        sets.link(r, main);
                        peak_raw[main as usize] = better(peak_raw[main as usize], peak_raw[r as usize]);
                    }
                }
                main
            }
        };
        basin[v] = main;
        peak_raw[main as usize] = better(peak_raw[main as usize], (excess[v], v));
    }
    let roots: Vec<u32> =
        (0..n_vox).map(|n| if basin[n] == u32::MAX { u32::MAX } else { sets.find(basin[n]) }).collect();
    Basins { cand, roots, sets, peak_s, peak_raw }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_peaks_merge_unless_the_lower_stands_more_than_h_above_the_saddle() {
        // a 1-D profile: peaks 10 (voxel 1) and 8 (voxel 5), saddle 5 (voxel 3)
        let e: Vec<f64> = vec![0.0, 10.0, 7.0, 5.0, 7.0, 8.0, 0.0];
        let dims = [7, 1, 1];
        let mut cand: Vec<usize> = (1..6).collect();
        cand.sort_by(|&a, &b| e[b].total_cmp(&e[a]).then(a.cmp(&b)));
        // the lower peak stands 3 above the saddle: merged with h = 4, apart with h = 2
        let merged = watershed(dims, cand.clone(), &e, &e, 4.0);
        assert!(merged.roots[1..6].iter().all(|&r| r == merged.roots[1]));
        assert_eq!(merged.peak_raw[merged.roots[1] as usize], (10.0, 1));
        let apart = watershed(dims, cand, &e, &e, 2.0);
        assert_ne!(apart.roots[1], apart.roots[5]);
        assert_eq!(apart.roots[0], u32::MAX);
    }
}
