//! The working box and the heart's tissue on its grid: part masks, the tissue fraction
//! `f` of every voxel and the distance maps the lumen sample and the region filter use.

use super::SegmentError;
use crate::morphology::edt;
use crate::parts::{valve_box, Role};
use calcmesh_mesh::voxelize::voxelize_cells;
use calcmesh_mesh::{Volume, VolumeMesh};
use rayon::prelude::*;

/// The working box, voxel indices `lo` (inclusive) to `hi` (exclusive): the valve
/// tissue's bounding box plus `margin_mm`.
pub(super) fn working_box(
    image: &Volume<f32>,
    heart: &VolumeMesh,
    roles: &[Role],
    margin_mm: f64,
) -> Result<([usize; 3], [usize; 3]), SegmentError> {
    let (hmin, hmax) = valve_box(heart, roles);
    let (lo, hi) = image.index_box(hmin, hmax, margin_mm);
    if (0..3).any(|a| lo[a] >= hi[a]) {
        return Err(SegmentError::HeartOutsideImage { heart_min: hmin, heart_max: hmax });
    }
    Ok((lo, hi))
}

/// The heart's tissue on the working box's grid.
pub(super) struct Tissue {
    /// `f(x)`: the fraction of each voxel inside wall, leaflet or LV tissue (the mesh
    /// voxelised on the 3× grid).
    pub(super) frac: Vec<f64>,
    /// Voxels inside wall, leaflet or LV tissue.
    pub(super) mask: Volume<u8>,
    /// Distance (mm) to the nearest tissue voxel.
    pub(super) d_tissue: Vec<f64>,
    /// Distance (mm) to the nearest leaflet voxel.
    pub(super) d_leaflet: Vec<f64>,
    /// Distance (mm) to the nearest wall voxel.
    pub(super) d_wall: Vec<f64>,
    /// Distance (mm) to the nearest wall or leaflet voxel.
    pub(super) d_valve: Vec<f64>,
}

/// Mask slot of a cell: 0 wall, 1 leaflets, 2 LV; `None` for other cells.
fn slot(roles: &[Role], c: usize) -> Option<usize> {
    match roles.get(c) {
        Some(Role::Wall) => Some(0),
        Some(Role::Leaflet(i)) if *i < 3 => Some(1),
        Some(Role::Lv) => Some(2),
        _ => None,
    }
}

impl Tissue {
    /// Voxelises the wall, the leaflets and the LV of `heart` on `img`'s grid (and all of
    /// them on its 3× refinement, for `f`).
    pub(super) fn voxelize(heart: &VolumeMesh, roles: &[Role], img: &Volume<f32>) -> Tissue {
        let (dims, affine) = (img.dims, *img.affine());
        let spacing = img.spacing();
        let n_vox = img.len();
        let (masks, fine) = rayon::join(
            || -> Vec<Volume<u8>> {
                (0..3)
                    .into_par_iter()
                    .map(|s| voxelize_cells(heart, |c| slot(roles, c) == Some(s), dims, affine))
                    .collect()
            },
            || voxelize_cells(heart, |c| slot(roles, c).is_some(), dims.map(|d| 3 * d), affine.refined(3)),
        );
        let (wall, leaflets, lv) = (&masks[0], &masks[1], &masks[2]);
        let frac = tissue_fraction(&fine, dims);
        let valve: Vec<u8> = (0..n_vox).map(|n| wall.data[n] | leaflets.data[n]).collect();
        let mask = Volume::from_fn(dims, affine, |i, j, k| {
            let n = i + dims[0] * (j + dims[1] * k);
            valve[n] | lv.data[n]
        });
        let valve = Volume::from_data(dims, affine, valve).expect("same grid");
        let d_tissue = edt(&mask, spacing);
        let d_leaflet = edt(leaflets, spacing);
        let d_wall = edt(wall, spacing);
        let d_valve = edt(&valve, spacing);
        Tissue { frac, mask, d_tissue, d_leaflet, d_wall, d_valve }
    }
}

/// Fraction (of 27) of each coarse voxel's 3×3×3 fine voxels that are set.
pub(super) fn tissue_fraction(fine: &Volume<u8>, dims: [usize; 3]) -> Vec<f64> {
    let plane = dims[0] * dims[1];
    let mut out = vec![0.0; plane * dims[2]];
    out.par_chunks_mut(plane.max(1)).enumerate().for_each(|(k, row)| {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let mut c = 0u32;
                for dk in 0..3 {
                    for dj in 0..3 {
                        for di in 0..3 {
                            c += (fine.get(3 * i + di, 3 * j + dj, 3 * k + dk) != 0) as u32;
                        }
                    }
                }
                row[i + dims[0] * j] = c as f64 / 27.0;
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::Affine;

    #[test]
    fn tissue_fraction_counts_the_fine_voxels_of_each_coarse_voxel() {
        // coarse voxel (1, 0, 0) has 9 of its 27 fine voxels set (one fine layer)
        let fine = Volume::from_fn([6, 3, 3], Affine::IDENTITY, |i, _, _| (i == 3) as u8);
        let f = tissue_fraction(&fine, [2, 1, 1]);
        assert_eq!(f, vec![0.0, 9.0 / 27.0]);
    }
}
