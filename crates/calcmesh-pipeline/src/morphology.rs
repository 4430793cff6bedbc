//! Binary morphology on voxel masks: exact Euclidean distance transform, 26-connected
//! component labelling, dilation / erosion / closing with arbitrary structuring elements,
//! and the *adaptive* (spatially variant) ellipsoidal kernels of the paper's
//! FilterHeartSeg and AdaptiveClose (the post-processing stage).
//!
//! Masks are [`Volume<u8>`] (nonzero = foreground). Every operation keeps the grid and
//! its affine. Operations that take an index box `[lo, hi)` only compute, and only
//! change, voxels inside it; voxels outside keep their input value.
//!
//! Border rule: dilation never reaches outside the grid; erosion treats voxels outside
//! the grid (or the box) as foreground, so that a closing `ε(δ(X))` always contains `X`.

use calcmesh_mesh::union_find::UnionFind;
use calcmesh_mesh::vec3::norm;
use calcmesh_mesh::{Affine, Volume};
use rayon::prelude::*;

/// A half-open index box `[lo, hi)`.
pub type IndexBox = ([usize; 3], [usize; 3]);

/// The whole grid as an index box.
pub fn full_box(dims: [usize; 3]) -> IndexBox {
    ([0; 3], dims)
}

/// A structuring element: voxel offsets relative to the origin (which it should contain
/// for closings to be extensive). Sorted and duplicate-free.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StructuringElement {
    offsets: Vec<[i32; 3]>,
}

impl StructuringElement {
    /// An element from arbitrary offsets (sorted, duplicates removed).
    pub fn from_offsets(mut offsets: Vec<[i32; 3]>) -> StructuringElement {
        offsets.sort_unstable();
        offsets.dedup();
        StructuringElement { offsets }
    }

    /// The offsets, sorted.
    pub fn offsets(&self) -> &[[i32; 3]] {
        &self.offsets
    }

    /// Number of offsets.
    pub fn len(&self) -> usize {
        self.offsets.len()
    }

    /// True when the element has no offset.
    pub fn is_empty(&self) -> bool {
        self.offsets.is_empty()
    }

    /// The `(2r+1)³` cube.
    pub fn cube(r: i32) -> StructuringElement {
        let mut o = Vec::new();
        for k in -r..=r {
            for j in -r..=r {
                for i in -r..=r {
                    o.push([i, j, k]);
                }
            }
        }
        StructuringElement::from_offsets(o)
    }

    /// A ball in *index* units: offsets with `|o| ≤ radius` (radius 1 gives the 7-voxel
    /// "spherical 3×3×3" element, radius √2 the 19-voxel one).
    pub fn ball(radius: f64) -> StructuringElement {
        let r = radius.floor() as i32;
        let mut o = Vec::new();
        for k in -r..=r {
            for j in -r..=r {
                for i in -r..=r {
                    if ((i * i + j * j + k * k) as f64) <= radius * radius + 1e-9 {
                        o.push([i, j, k]);
                    }
                }
            }
        }
        StructuringElement::from_offsets(o)
    }

    /// An ellipsoid in *world* millimetres on a grid with linear part `linear` (the
    /// affine's 3×3 part): offsets `o` with `|w·a|²/A² + (|w|² − |w·a|²)/B² ≤ 1` where
    /// `w = linear·o`, `a` the unit major axis, `A` and `B` the semi-major and semi-minor
    /// axes (mm); clipped to the `(2h+1)³` box. Always contains the origin.
    pub fn ellipsoid(
        axis: [f64; 3],
        semi_major: f64,
        semi_minor: f64,
        linear: [[f64; 3]; 3],
        h: i32,
    ) -> StructuringElement {
        let n = norm(axis);
        let a = if n > 0.0 { axis.map(|x| x / n) } else { [0.0, 0.0, 1.0] };
        let mut o = Vec::new();
        for k in -h..=h {
            for j in -h..=h {
                for i in -h..=h {
                    let v = [i as f64, j as f64, k as f64];
                    let w = [0, 1, 2].map(|r| linear[r][0] * v[0] + linear[r][1] * v[1] + linear[r][2] * v[2]);
                    let along = w[0] * a[0] + w[1] * a[1] + w[2] * a[2];
                    let perp2 = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2] - along * along).max(0.0);
                    let q = along * along / (semi_major * semi_major) + perp2 / (semi_minor * semi_minor);
                    if q <= 1.0 + 1e-9 {
                        o.push([i, j, k]);
                    }
                }
            }
        }
        StructuringElement::from_offsets(o)
    }

    /// Largest absolute offset along each axis.
    pub fn extent(&self) -> [i32; 3] {
        let mut e = [0; 3];
        for o in &self.offsets {
            for a in 0..3 {
                e[a] = e[a].max(o[a].abs());
            }
        }
        e
    }
}

/// Ellipsoidal kernels for a set of quantised directions (paper: "the filter values were
/// ellipsoidal with the major principal axis pointing in the same direction as the
/// closest heart mesh node's surface normal"). The directions are a Fibonacci lattice on
/// the upper hemisphere (an ellipsoid is symmetric, so `n` and `−n` share a kernel); one
/// kernel is precomputed per direction.
#[derive(Clone, Debug)]
pub struct AdaptiveKernels {
    directions: Vec<[f64; 3]>,
    kernels: Vec<StructuringElement>,
}

impl AdaptiveKernels {
    /// `count` directions (≥ 1), ellipsoids of semi-axes `semi_major`, `semi_minor` (mm)
    /// on a grid with linear part `linear`, clipped to the `(2h+1)³` box.
    pub fn new(count: usize, semi_major: f64, semi_minor: f64, linear: [[f64; 3]; 3], h: i32) -> AdaptiveKernels {
        let directions = hemisphere_directions(count.max(1));
        let kernels = directions
            .par_iter()
            .map(|&d| StructuringElement::ellipsoid(d, semi_major, semi_minor, linear, h))
            .collect();
        AdaptiveKernels { directions, kernels }
    }

    /// Number of directions.
    pub fn len(&self) -> usize {
        self.directions.len()
    }

    /// True when there is no direction (never, for a constructed value).
    pub fn is_empty(&self) -> bool {
        self.directions.is_empty()
    }

    /// The quantised unit directions.
    pub fn directions(&self) -> &[[f64; 3]] {
        &self.directions
    }

    /// Kernel `d`.
    pub fn kernel(&self, d: u16) -> &StructuringElement {
        &self.kernels[d as usize]
    }

    /// The direction whose axis is closest to `n` (largest `|n·d|`; ties to the lower
    /// index). A zero or non-finite `n` gives direction 0.
    pub fn quantise(&self, n: [f64; 3]) -> u16 {
        let mut best = (0usize, f64::NEG_INFINITY);
        for (i, d) in self.directions.iter().enumerate() {
            let c = (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]).abs();
            if c > best.1 {
                best = (i, c);
            }
        }
        best.0 as u16
    }
}

/// `count` unit vectors spread evenly over the hemisphere `z ≥ 0`: the three grid axes
/// first (normals of grid-aligned surfaces get a kernel aligned with the grid, with no
/// tilt), then a Fibonacci lattice over the rest.
fn hemisphere_directions(count: usize) -> Vec<[f64; 3]> {
    let axes = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    let mut d: Vec<[f64; 3]> = axes.iter().copied().take(count).collect();
    let rest = count.saturating_sub(3);
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    for i in 0..rest {
        let z = 1.0 - (i as f64 + 0.5) / rest as f64;
        let r = (1.0 - z * z).max(0.0).sqrt();
        let phi = golden * i as f64;
        d.push([r * phi.cos(), r * phi.sin(), z]);
    }
    d
}

/// Clamps a box to the grid.
fn clamp_box(b: IndexBox, dims: [usize; 3]) -> IndexBox {
    let hi = [0, 1, 2].map(|a| b.1[a].min(dims[a]));
    let lo = [0, 1, 2].map(|a| b.0[a].min(hi[a]));
    (lo, hi)
}

/// Bounding box `[lo, hi)` of the nonzero voxels, `None` when there are none.
pub fn foreground_box(mask: &Volume<u8>) -> Option<IndexBox> {
    let [nx, ny, _] = mask.dims;
    let plane = nx * ny;
    if plane == 0 {
        return None;
    }
    let per_slice: Vec<Option<IndexBox>> = mask
        .data
        .par_chunks(plane)
        .enumerate()
        .map(|(k, s)| {
            let mut lo = [usize::MAX; 3];
            let mut hi = [0usize; 3];
            for (n, &v) in s.iter().enumerate() {
                if v != 0 {
                    let p = [n % nx, n / nx, k];
                    for a in 0..3 {
                        lo[a] = lo[a].min(p[a]);
                        hi[a] = hi[a].max(p[a] + 1);
                    }
                }
            }
            (lo[0] != usize::MAX).then_some((lo, hi))
        })
        .collect();
    per_slice
        .into_iter()
        .flatten()
        .reduce(|a, b| ([0, 1, 2].map(|x| a.0[x].min(b.0[x])), [0, 1, 2].map(|x| a.1[x].max(b.1[x]))))
}

/// Linear indices of the nonzero voxels, ascending.
pub fn foreground_indices(mask: &Volume<u8>) -> Vec<usize> {
    let plane = (mask.dims[0] * mask.dims[1]).max(1);
    mask.data
        .par_chunks(plane)
        .enumerate()
        .flat_map_iter(|(k, s)| s.iter().enumerate().filter(|(_, &v)| v != 0).map(move |(n, _)| k * plane + n))
        .collect()
}

/// Binary dilation by `se` (output voxel `x` is set when some `x − o`, `o ∈ se`, is
/// foreground), computed only inside `bbox` (the whole grid when `None`). Parallel over
/// slices; work is limited to the foreground's bounding box grown by the element.
pub fn dilate(mask: &Volume<u8>, se: &StructuringElement, bbox: Option<IndexBox>) -> Volume<u8> {
    let dims = mask.dims;
    let (lo, hi) = clamp_box(bbox.unwrap_or(full_box(dims)), dims);
    let mut out = mask.clone();
    let Some((flo, fhi)) = foreground_box(mask) else {
        return out;
    };
    let e = se.extent();
    let wlo = [0, 1, 2].map(|a| lo[a].max(flo[a].saturating_sub(e[a] as usize)));
    let whi = [0, 1, 2].map(|a| hi[a].min(fhi[a] + e[a] as usize));
    if (0..3).any(|a| wlo[a] >= whi[a]) {
        return out;
    }
    let [nx, ny, nz] = dims.map(|d| d as i64);
    let plane = (dims[0] * dims[1]).max(1);
    let src = &mask.data;
    out.data.par_chunks_mut(plane).enumerate().for_each(|(k, slice)| {
        if k < wlo[2] || k >= whi[2] {
            return;
        }
        for j in wlo[1]..whi[1] {
            for i in wlo[0]..whi[0] {
                let dst = &mut slice[i + dims[0] * j];
                if *dst != 0 {
                    continue;
                }
                let hit = se.offsets.iter().any(|o| {
                    let (x, y, z) = (i as i64 - o[0] as i64, j as i64 - o[1] as i64, k as i64 - o[2] as i64);
                    x >= 0
                        && y >= 0
                        && z >= 0
                        && x < nx
                        && y < ny
                        && z < nz
                        && src[(x + nx * (y + ny * z)) as usize] != 0
                });
                if hit {
                    *dst = 1;
                }
            }
        }
    });
    out
}

/// Binary erosion by `se` (output voxel `x` is set when every `x + o`, `o ∈ se`, is
/// foreground; voxels outside the grid or the box count as foreground), computed only
/// inside `bbox`.
pub fn erode(mask: &Volume<u8>, se: &StructuringElement, bbox: Option<IndexBox>) -> Volume<u8> {
    let dims = mask.dims;
    let (lo, hi) = clamp_box(bbox.unwrap_or(full_box(dims)), dims);
    let mut out = mask.clone();
    let plane = (dims[0] * dims[1]).max(1);
    let src = &mask.data;
    out.data.par_chunks_mut(plane).enumerate().for_each(|(k, slice)| {
        if k < lo[2] || k >= hi[2] {
            return;
        }
        for j in lo[1]..hi[1] {
            for i in lo[0]..hi[0] {
                let dst = &mut slice[i + dims[0] * j];
                if *dst == 0 {
                    continue;
                }
                let keep = se.offsets.iter().all(|o| {
                    let p = [i as i64 + o[0] as i64, j as i64 + o[1] as i64, k as i64 + o[2] as i64];
                    let inside = (0..3).all(|a| p[a] >= lo[a] as i64 && p[a] < hi[a] as i64);
                    !inside || src[p[0] as usize + dims[0] * (p[1] as usize + dims[1] * p[2] as usize)] != 0
                });
                if !keep {
                    *dst = 0;
                }
            }
        }
    });
    out
}

/// Binary closing `erode(dilate(mask))` inside `bbox`; contains `mask`.
pub fn close(mask: &Volume<u8>, se: &StructuringElement, bbox: Option<IndexBox>) -> Volume<u8> {
    erode(&dilate(mask, se, bbox), se, bbox)
}

/// Spatially variant dilation: kernel `kernels.kernel(direction[x])` is stamped at every
/// foreground voxel `x` inside `bbox` (paper: calcification is sparse, so kernels are
/// stamped on foreground voxels only). `direction` has one entry per voxel (only read
/// at foreground voxels).
pub fn dilate_adaptive(
    mask: &Volume<u8>,
    kernels: &AdaptiveKernels,
    direction: &[u16],
    bbox: Option<IndexBox>,
) -> Volume<u8> {
    let dims = mask.dims;
    let (lo, hi) = clamp_box(bbox.unwrap_or(full_box(dims)), dims);
    let fg = foreground_indices(mask);
    let stamped: Vec<usize> = fg
        .par_iter()
        .flat_map_iter(|&n| {
            let p = mask.ijk(n);
            let inside = (0..3).all(|a| p[a] >= lo[a] && p[a] < hi[a]);
            let offs: &[[i32; 3]] = if inside { kernels.kernel(direction[n]).offsets() } else { &[] };
            offs.iter().filter_map(move |o| {
                let q = [0, 1, 2].map(|a| p[a] as i64 + o[a] as i64);
                (0..3)
                    .all(|a| q[a] >= lo[a] as i64 && q[a] < hi[a] as i64)
                    .then(|| q[0] as usize + dims[0] * (q[1] as usize + dims[1] * q[2] as usize))
            })
        })
        .collect();
    let mut out = mask.clone();
    for n in stamped {
        out.data[n] = 1;
    }
    out
}

/// Spatially variant erosion, the adjoint of [`dilate_adaptive`]: a foreground voxel `x`
/// inside `bbox` survives when `x + kernel(direction[x])` lies in the mask (outside the
/// grid or box counts as foreground). With this pairing `erode_adaptive(dilate_adaptive(X))`
/// is a closing: it contains `X` and is idempotent for fixed directions.
pub fn erode_adaptive(
    mask: &Volume<u8>,
    kernels: &AdaptiveKernels,
    direction: &[u16],
    bbox: Option<IndexBox>,
) -> Volume<u8> {
    let dims = mask.dims;
    let (lo, hi) = clamp_box(bbox.unwrap_or(full_box(dims)), dims);
    let fg = foreground_indices(mask);
    let removed: Vec<usize> = fg
        .par_iter()
        .filter(|&&n| {
            let p = mask.ijk(n);
            if !(0..3).all(|a| p[a] >= lo[a] && p[a] < hi[a]) {
                return false;
            }
            !kernels.kernel(direction[n]).offsets().iter().all(|o| {
                let q = [0, 1, 2].map(|a| p[a] as i64 + o[a] as i64);
                let inside = (0..3).all(|a| q[a] >= lo[a] as i64 && q[a] < hi[a] as i64);
                !inside || mask.data[q[0] as usize + dims[0] * (q[1] as usize + dims[1] * q[2] as usize)] != 0
            })
        })
        .copied()
        .collect();
    let mut out = mask.clone();
    for n in removed {
        out.data[n] = 0;
    }
    out
}

/// Connected components of a mask.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Components {
    /// Label per voxel: 0 background, `1..=count` components.
    pub labels: Vec<u32>,
    /// Voxel count per component; `sizes[l − 1]` for label `l`.
    pub sizes: Vec<u32>,
}

impl Components {
    /// Number of components.
    pub fn count(&self) -> usize {
        self.sizes.len()
    }
}

/// 26-connected component labelling. Labels are numbered in raster order (x fastest) of
/// each component's first voxel, so the numbering depends only on the mask.
pub fn label_components(mask: &Volume<u8>) -> Components {
    let [nx, ny, nz] = mask.dims;
    let n = mask.len();
    let mut labels = vec![0u32; n];
    // union–find over provisional labels
    // label 0 is the background, its own set
    let mut sets = UnionFind::new(1);
    // the 13 neighbours that precede a voxel in raster order
    let mut back: Vec<[i64; 3]> = Vec::new();
    for dk in -1..=1i64 {
        for dj in -1..=1i64 {
            for di in -1..=1i64 {
                if (dk, dj, di) < (0, 0, 0) {
                    back.push([di, dj, dk]);
                }
            }
        }
    }
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let idx = i + nx * (j + ny * k);
                if mask.data[idx] == 0 {
                    continue;
                }
                let mut cur = 0u32;
                for d in &back {
                    let (x, y, z) = (i as i64 + d[0], j as i64 + d[1], k as i64 + d[2]);
                    if x < 0 || y < 0 || z < 0 || x >= nx as i64 || y >= ny as i64 {
                        continue;
                    }
                    let l = labels[(x as usize) + nx * (y as usize + ny * z as usize)];
                    if l == 0 {
                        continue;
                    }
                    if cur == 0 {
                        cur = sets.find(l);
                    } else {
                        let (ra, rb) = (sets.find(cur), sets.find(l));
                        if ra != rb {
                            cur = sets.union_min(ra, rb);
                        }
                    }
                }
                if cur == 0 {
                    cur = sets.push();
                }
                labels[idx] = cur;
            }
        }
    }
    // final labels in order of first appearance
    let mut final_of = vec![0u32; sets.len()];
    let mut sizes: Vec<u32> = Vec::new();
    for l in labels.iter_mut() {
        if *l == 0 {
            continue;
        }
        let r = sets.find(*l) as usize;
        if final_of[r] == 0 {
            sizes.push(0);
            final_of[r] = sizes.len() as u32;
        }
        *l = final_of[r];
        sizes[*l as usize - 1] += 1;
    }
    Components { labels, sizes }
}

/// Squared Euclidean distance (mm²) from every voxel centre to the nearest foreground
/// voxel centre, with per-axis voxel spacing `spacing` (mm); 0 on foreground, `+∞` when
/// the mask is empty. Exact: the separable lower-envelope algorithm of Felzenszwalb &
/// Huttenlocher ("Distance Transforms of Sampled Functions", Theory of Computing 8, 2012),
/// one pass per axis, lines in parallel. Axis-aligned spacing only (the distance is
/// measured in index space scaled per axis, which is exact for a diagonal affine and the
/// usual approximation for an oblique one).
pub fn edt_squared(mask: &Volume<u8>, spacing: [f64; 3]) -> Vec<f64> {
    let [nx, ny, nz] = mask.dims;
    let mut d: Vec<f64> = mask.data.par_iter().map(|&v| if v != 0 { 0.0 } else { f64::INFINITY }).collect();
    if d.is_empty() {
        return d;
    }
    let w2 = spacing.map(|s| s * s);
    // axis 0: contiguous rows
    d.par_chunks_mut(nx).for_each(|row| {
        let mut scratch = Scratch::new(nx);
        let input = row.to_vec();
        envelope_1d(&input, w2[0], row, &mut scratch);
    });
    // axis 1: per slice, columns
    d.par_chunks_mut(nx * ny).for_each(|slice| {
        let mut scratch = Scratch::new(ny);
        let mut line = vec![0.0; ny];
        let mut res = vec![0.0; ny];
        for i in 0..nx {
            for j in 0..ny {
                line[j] = slice[i + nx * j];
            }
            envelope_1d(&line, w2[1], &mut res, &mut scratch);
            for j in 0..ny {
                slice[i + nx * j] = res[j];
            }
        }
    });
    // axis 2: per j, the (i, k) plane, then scattered back
    if nz > 1 {
        let planes: Vec<Vec<f64>> = (0..ny)
            .into_par_iter()
            .map(|j| {
                let mut scratch = Scratch::new(nz);
                let mut line = vec![0.0; nz];
                let mut res = vec![0.0; nz];
                let mut out = vec![0.0; nx * nz];
                for i in 0..nx {
                    for k in 0..nz {
                        line[k] = d[i + nx * (j + ny * k)];
                    }
                    envelope_1d(&line, w2[2], &mut res, &mut scratch);
                    out[i * nz..(i + 1) * nz].copy_from_slice(&res);
                }
                out
            })
            .collect();
        for (j, p) in planes.iter().enumerate() {
            for i in 0..nx {
                for k in 0..nz {
                    d[i + nx * (j + ny * k)] = p[i * nz + k];
                }
            }
        }
    }
    d
}

/// Euclidean distance (mm) to the nearest foreground voxel centre; see [`edt_squared`].
pub fn edt(mask: &Volume<u8>, spacing: [f64; 3]) -> Vec<f64> {
    let mut d = edt_squared(mask, spacing);
    d.par_iter_mut().for_each(|x| *x = x.sqrt());
    d
}

struct Scratch {
    v: Vec<usize>,
    z: Vec<f64>,
}

impl Scratch {
    fn new(n: usize) -> Scratch {
        Scratch { v: vec![0; n], z: vec![0.0; n + 1] }
    }
}

/// `out[p] = min_q (w2·(p − q)² + f[q])` over the finite `f[q]` (FH lower envelope).
fn envelope_1d(f: &[f64], w2: f64, out: &mut [f64], s: &mut Scratch) {
    let n = f.len();
    let mut k: usize = 0;
    let mut any = false;
    for q in 0..n {
        if !f[q].is_finite() {
            continue;
        }
        if !any {
            any = true;
            s.v[0] = q;
            s.z[0] = f64::NEG_INFINITY;
            s.z[1] = f64::INFINITY;
            continue;
        }
        loop {
            let r = s.v[k];
            let qf = q as f64;
            let rf = r as f64;
            // intersection of the parabolas rooted at r and q
            let x = ((f[q] + w2 * qf * qf) - (f[r] + w2 * rf * rf)) / (2.0 * w2 * (qf - rf));
            if x <= s.z[k] {
                if k == 0 {
                    s.v[0] = q;
                    s.z[0] = f64::NEG_INFINITY;
                    s.z[1] = f64::INFINITY;
                    break;
                }
                k -= 1;
                continue;
            }
            k += 1;
            s.v[k] = q;
            s.z[k] = x;
            s.z[k + 1] = f64::INFINITY;
            break;
        }
    }
    if !any {
        out.fill(f64::INFINITY);
        return;
    }
    let mut k = 0;
    for p in 0..n {
        let pf = p as f64;
        while s.z[k + 1] < pf {
            k += 1;
        }
        let r = s.v[k];
        let dr = pf - r as f64;
        out[p] = w2 * dr * dr + f[r];
    }
}

/// A mask of the voxels where `pred(linear index)` holds, on the grid of `like`.
pub fn mask_where(dims: [usize; 3], affine: Affine, pred: impl Fn(usize) -> bool + Sync) -> Volume<u8> {
    let n = dims[0] * dims[1] * dims[2];
    let data: Vec<u8> = (0..n).into_par_iter().map(|i| pred(i) as u8).collect();
    Volume::from_data(dims, affine, data).expect("mask_where: invalid affine")
}

/// The 26 neighbours (fewer at the grid's faces) of voxel `n` of a grid of `dims`, as
/// linear indices (x fastest).
pub fn neighbours(dims: [usize; 3], n: usize) -> impl Iterator<Item = usize> {
    let p = [n % dims[0], (n / dims[0]) % dims[1], n / (dims[0] * dims[1])].map(|x| x as i64);
    (0..27).filter(|&c| c != 13).filter_map(move |c| {
        let q = [p[0] + c % 3 - 1, p[1] + (c / 3) % 3 - 1, p[2] + c / 9 - 1];
        if (0..3).any(|a| q[a] < 0 || q[a] >= dims[a] as i64) {
            return None;
        }
        Some(q[0] as usize + dims[0] * (q[1] as usize + dims[1] * q[2] as usize))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbours_are_the_26_adjacent_voxels_inside_the_grid() {
        let dims = [4, 5, 6];
        let ijk = |n: usize| [n % 4, (n / 4) % 5, n / 20].map(|x| x as i64);
        for (n, expected) in [(1 + 4 * (2 + 5 * 3), 26), (0, 7), (3 + 4 * 2, 11)] {
            let mut got: Vec<usize> = neighbours(dims, n).collect();
            assert_eq!(got.len(), expected, "voxel {:?}", ijk(n));
            got.sort();
            got.dedup();
            assert_eq!(got.len(), expected, "a neighbour repeats");
            for m in got {
                let d = (0..3).map(|a| (ijk(m)[a] - ijk(n)[a]).abs()).max().unwrap();
                assert_eq!(d, 1, "{:?} is not adjacent to {:?}", ijk(m), ijk(n));
            }
        }
    }

    fn vol(dims: [usize; 3], f: impl Fn(usize, usize, usize) -> bool + Sync) -> Volume<u8> {
        Volume::from_fn(dims, Affine::IDENTITY, |i, j, k| f(i, j, k) as u8)
    }

    fn count(v: &Volume<u8>) -> usize {
        v.data.iter().filter(|&&x| x != 0).count()
    }

    #[test]
    fn edt_matches_brute_force_with_anisotropic_spacing() {
        let dims = [13, 9, 7];
        let pts = [[1usize, 2usize, 3usize], [10, 7, 0], [6, 0, 6], [6, 1, 6]];
        let m = vol(dims, |i, j, k| pts.contains(&[i, j, k]));
        let sp = [0.7, 1.3, 2.1];
        let d = edt_squared(&m, sp);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let bf = pts
                        .iter()
                        .map(|p| {
                            let dx = (i as f64 - p[0] as f64) * sp[0];
                            let dy = (j as f64 - p[1] as f64) * sp[1];
                            let dz = (k as f64 - p[2] as f64) * sp[2];
                            dx * dx + dy * dy + dz * dz
                        })
                        .fold(f64::INFINITY, f64::min);
                    let got = d[i + dims[0] * (j + dims[1] * k)];
                    assert!((got - bf).abs() < 1e-9, "({i},{j},{k}): {got} vs {bf}");
                }
            }
        }
        assert!(edt_squared(&vol(dims, |_, _, _| false), sp).iter().all(|x| x.is_infinite()));
    }

    #[test]
    fn labelling_is_26_connected_and_numbered_in_raster_order() {
        // a diagonal chain (26-connected only), a separate block, a single voxel
        let m = vol([10, 10, 10], |i, j, k| {
            (i == j && j == k && i < 4)
                || ((6..8).contains(&i) && (6..8).contains(&j) && k == 2)
                || (i, j, k) == (9, 0, 9)
        });
        let c = label_components(&m);
        assert_eq!(c.count(), 3);
        assert_eq!(c.labels[0], 1); // voxel (0,0,0) comes first
        assert_eq!(c.sizes, vec![4, 4, 1]);
        let l = |i: usize, j: usize, k: usize| c.labels[i + 10 * (j + 10 * k)];
        assert_eq!(l(3, 3, 3), 1);
        assert_eq!(l(6, 7, 2), 2);
        assert_eq!(l(9, 0, 9), 3);
        // a U shape whose arms meet only late in raster order gets one label
        let u = vol([7, 5, 3], |i, j, k| k == 1 && ((i == 1 || i == 5) && j >= 1 || j == 4 && (1..=5).contains(&i)));
        let c = label_components(&u);
        assert_eq!(c.count(), 1);
        assert_eq!(c.sizes[0] as usize, count(&u));
    }

    #[test]
    fn closing_fills_a_gap_and_contains_the_input() {
        // two slabs with a 3-voxel gap (i = 6, 7, 8): a radius-1 ball bridges at most 2
        let m = vol([20, 12, 12], |i, j, k| (4..8).contains(&j) && (4..8).contains(&k) && (i == 5 || i == 9));
        let cl = close(&m, &StructuringElement::ball(1.0), None);
        assert_eq!(cl.get(7, 5, 5), 0);
        assert_eq!(cl, m, "nothing to fill for the small ball");
        let cl = close(&m, &StructuringElement::cube(2), None);
        for i in 6..9 {
            assert_eq!(cl.get(i, 5, 5), 1, "gap voxel {i}");
        }
        assert_eq!(cl.get(4, 5, 5), 0);
        assert_eq!(cl.get(10, 5, 5), 0);
        for n in 0..m.len() {
            assert!(cl.data[n] >= m.data[n]);
        }
    }

    #[test]
    fn operations_restricted_to_a_box_leave_the_outside_alone() {
        let m = vol([12, 12, 12], |i, j, k| (i, j, k) == (3, 3, 3) || (i, j, k) == (9, 9, 9));
        let b = ([0, 0, 0], [6, 6, 6]);
        let d = dilate(&m, &StructuringElement::cube(1), Some(b));
        assert_eq!(count(&d), 27 + 1);
        assert_eq!(d.get(10, 9, 9), 0);
        let e = erode(&d, &StructuringElement::cube(1), Some(b));
        assert_eq!(e.get(3, 3, 3), 1);
        assert_eq!(e.get(9, 9, 9), 1, "outside the box nothing changes");
        assert_eq!(count(&e), 2);
    }

    #[test]
    fn ellipsoid_kernel_follows_its_axis() {
        let lin = Affine::IDENTITY.linear();
        let k = StructuringElement::ellipsoid([0.0, 0.0, 1.0], 3.0, 1.0, lin, 3);
        assert!(k.offsets().contains(&[0, 0, 3]));
        assert!(k.offsets().contains(&[0, 0, -3]));
        assert!(!k.offsets().contains(&[3, 0, 0]));
        assert!(k.offsets().contains(&[1, 0, 0]));
        assert_eq!(k.extent(), [1, 1, 3]);
        // anisotropic grid: 2 mm along k halves the reach in index units
        let lin2 = Affine::scaling([1.0, 1.0, 2.0]).linear();
        let k2 = StructuringElement::ellipsoid([0.0, 0.0, 1.0], 3.0, 1.0, lin2, 3);
        assert_eq!(k2.extent(), [1, 1, 1]);
        let ak = AdaptiveKernels::new(200, 3.0, 1.5, lin, 3);
        assert_eq!(ak.len(), 200);
        let d = ak.quantise([1.0, 0.0, 0.0]);
        let dir = ak.directions()[d as usize];
        assert!(dir[0].abs() > 0.95, "{dir:?}");
        assert_eq!(ak.quantise([-1.0, 0.0, 0.0]), d, "n and −n share a kernel");
        let e = ak.kernel(d).extent();
        assert!(e[0] >= 2 && e[0] > e[1] && e[0] > e[2], "{e:?}");
    }

    #[test]
    fn adaptive_closing_is_extensive_and_fills_along_the_axis_only() {
        // a slab (heart) at k = 2 and a small blob at k = 6: a gap of 3 voxels along k
        let m = vol([16, 16, 12], |i, j, k| k == 2 || (k == 6 && (6..9).contains(&i) && (6..9).contains(&j)));
        let lin = Affine::IDENTITY.linear();
        let ak = AdaptiveKernels::new(64, 3.0, 1.5, lin, 3);
        let up = ak.quantise([0.0, 0.0, 1.0]);
        let dir = vec![up; m.len()];
        let d = dilate_adaptive(&m, &ak, &dir, None);
        let c = erode_adaptive(&d, &ak, &dir, None);
        for n in 0..m.len() {
            assert!(c.data[n] >= m.data[n]);
        }
        // the gap under the blob is filled ...
        for k in 3..6 {
            assert_eq!(c.get(7, 7, k), 1, "k = {k}");
        }
        // ... but not far beside it
        assert_eq!(c.get(12, 7, 4), 0);
        assert_eq!(c.get(7, 12, 4), 0);
        // idempotent for fixed directions
        let c2 = erode_adaptive(&dilate_adaptive(&c, &ak, &dir, None), &ak, &dir, None);
        assert_eq!(c2, c);
    }
}
