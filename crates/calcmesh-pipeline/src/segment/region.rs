//! Step 5: the components of the delineated lesions near the aortic root and large enough,
//! pasted into a mask on the whole image's grid.

use super::{SegmentReport, ThresholdParams};
use crate::morphology::{label_components, Components};
use calcmesh_mesh::Volume;

/// Which components to keep: within `root_distance_mm` of the valve tissue (`d_valve`)
/// and at least `min_component_mm3`; the removals and kept ones are counted in `report`.
fn kept_components(
    comps: &Components,
    d_valve: &[f64],
    voxel_mm3: f64,
    params: &ThresholdParams,
    report: &mut SegmentReport,
) -> Vec<bool> {
    let mut near = vec![false; comps.count()];
    for (n, &l) in comps.labels.iter().enumerate() {
        if l != 0 && d_valve[n] <= params.root_distance_mm {
            near[l as usize - 1] = true;
        }
    }
    let mut keep = vec![false; comps.count()];
    for c in 0..comps.count() {
        if !near[c] {
            report.components_removed_far += 1;
        } else if (comps.sizes[c] as f64) * voxel_mm3 < params.min_component_mm3 {
            report.components_removed_small += 1;
        } else {
            keep[c] = true;
            report.components_kept += 1;
        }
    }
    keep
}

/// `y0` on `image`'s grid: the kept components of the lesions of `owner` (per voxel of
/// the working box `img`, whose first voxel is `lo` of `image`; `u32::MAX` for none).
pub(super) fn keep_near_root(
    image: &Volume<f32>,
    img: &Volume<f32>,
    lo: [usize; 3],
    owner: &[u32],
    d_valve: &[f64],
    params: &ThresholdParams,
    report: &mut SegmentReport,
) -> Volume<u8> {
    let affine = *img.affine();
    let grown =
        Volume::from_data(img.dims, affine, owner.iter().map(|&o| (o != u32::MAX) as u8).collect()).expect("same grid");
    let comps = label_components(&grown);
    let keep = kept_components(&comps, d_valve, affine.determinant().abs(), params, report);
    let mut y0 = Volume::filled(image.dims, *image.affine(), 0u8);
    for (n, &l) in comps.labels.iter().enumerate() {
        if l != 0 && keep[l as usize - 1] {
            let v = img.ijk(n);
            y0.set(v[0] + lo[0], v[1] + lo[1], v[2] + lo[2], 1);
            report.voxels += 1;
        }
    }
    y0
}
