//! Step 4, size-adaptive cut ([`ThresholdParams::size_adaptive`]): each lesion cut again
//! at a fraction its volume at the first cut gives.

use super::filters::grow_once;
use super::ThresholdParams;

/// The size-adaptive cut (module docs, step 4) of a lesion of volume `v_mm3` at the first
/// cut: `small_fraction` up to `small_lesion_mm3`, then falling exponentially towards
/// `large_fraction` over `size_scale_mm3`.
pub fn size_adaptive_fraction(p: &ThresholdParams, v_mm3: f64) -> f64 {
    let over = (v_mm3 - p.small_lesion_mm3).max(0.0);
    p.large_fraction + (p.small_fraction - p.large_fraction) * (-over / p.size_scale_mm3).exp()
}

/// The fraction of each of `n_lesions` lesions from its voxel count in `owner` (the
/// first cut; `u32::MAX` for no lesion).
pub(super) fn lesion_fractions(owner: &[u32], n_lesions: usize, spacing: [f64; 3], p: &ThresholdParams) -> Vec<f64> {
    let mut size = vec![0usize; n_lesions];
    for &o in owner {
        if o != u32::MAX {
            size[o as usize] += 1;
        }
    }
    let voxel_mm3 = spacing[0] * spacing[1] * spacing[2];
    size.iter().map(|&n| size_adaptive_fraction(p, n as f64 * voxel_mm3)).collect()
}

/// Where a lesion cut lower than at first may grow: its first cut grown by one voxel
/// (the half-calcium voxels its half maximum missed; a lower flood would follow streaks
/// out of it).
pub(super) fn growth_shell(dims: [usize; 3], owner: &[u32]) -> Vec<bool> {
    let first: Vec<bool> = owner.iter().map(|&o| o != u32::MAX).collect();
    grow_once(dims, &first)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fractions_follow_each_lesions_size() {
        let p = ThresholdParams::default();
        // lesion 0: 1 voxel (small), lesion 1: 100 voxels of 1 mm³ (large)
        let mut owner = vec![u32::MAX; 120];
        owner[0] = 0;
        for o in &mut owner[10..110] {
            *o = 1;
        }
        let f = lesion_fractions(&owner, 3, [1.0; 3], &p);
        assert_eq!(f[0], p.small_fraction);
        assert!((f[1] - p.large_fraction).abs() < 1e-4, "{}", f[1]);
        // an empty lesion is small
        assert_eq!(f[2], p.small_fraction);
        let shell = growth_shell([120, 1, 1], &owner);
        assert!(shell[1] && !shell[2] && shell[9] && shell[110] && !shell[111]);
    }
}
