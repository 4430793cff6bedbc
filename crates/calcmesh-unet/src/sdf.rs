//! Signed distance of a binary mask in voxel units, clipped (the boundary loss's `SDF(y)`).

/// Signed distance of `mask` (`dims` `[ni, nj, nk]`, `i` fastest; non-zero = inside) in voxels,
/// positive inside, negative outside, zero on the `y = 0.5` boundary halfway between an inside
/// and an outside voxel centre (`±(d − ½)` with `d` the Euclidean distance to the nearest voxel
/// of the other label), clipped to `[−clip, clip]`. A mask without inside voxels is `−clip`
/// everywhere, one without outside voxels `+clip`.
pub fn clipped_sdf(mask: &[u8], dims: [usize; 3], clip: f32) -> Vec<f32> {
    let [ni, nj, nk] = dims;
    assert_eq!(mask.len(), ni * nj * nk, "mask size");
    let idx = |i: usize, j: usize, k: usize| i + ni * (j + nj * k);
    let inside = |i: usize, j: usize, k: usize| mask[idx(i, j, k)] != 0;
    // distance to the other label, initialised to "far"
    let far = clip + 0.5;
    let mut dist = vec![far; mask.len()];
    let r = far.ceil() as i64;
    let offsets: Vec<(i64, i64, i64, f32)> = (-r..=r)
        .flat_map(|a| (-r..=r).flat_map(move |b| (-r..=r).map(move |c| (a, b, c))))
        .map(|(a, b, c)| (a, b, c, ((a * a + b * b + c * c) as f32).sqrt()))
        .filter(|o| o.3 > 0.0 && o.3 < far)
        .collect();
    for k in 0..nk {
        for j in 0..nj {
            for i in 0..ni {
                let me = inside(i, j, k);
                // a voxel whose 26-neighbourhood holds the other label is a boundary voxel; the
                // nearest voxel of the other label is always such a voxel (module docs of the
                // crate's loss), so stamping from boundary voxels is exact within the clip.
                let mut boundary = false;
                'n: for c in -1i64..=1 {
                    for b in -1i64..=1 {
                        for a in -1i64..=1 {
                            let (x, y, z) = (i as i64 + a, j as i64 + b, k as i64 + c);
                            if x >= 0
                                && y >= 0
                                && z >= 0
                                && (x as usize) < ni
                                && (y as usize) < nj
                                && (z as usize) < nk
                                && inside(x as usize, y as usize, z as usize) != me
                            {
                                boundary = true;
                                break 'n;
                            }
                        }
                    }
                }
                if !boundary {
                    continue;
                }
                for &(a, b, c, d) in &offsets {
                    let (x, y, z) = (i as i64 + a, j as i64 + b, k as i64 + c);
                    if x < 0 || y < 0 || z < 0 || x as usize >= ni || y as usize >= nj || z as usize >= nk {
                        continue;
                    }
                    let n = idx(x as usize, y as usize, z as usize);
                    if (mask[n] != 0) != me && d < dist[n] {
                        dist[n] = d;
                    }
                }
            }
        }
    }
    mask.iter()
        .zip(&dist)
        .map(|(&m, &d)| {
            let s = (d - 0.5).min(clip);
            if m != 0 {
                s
            } else {
                -s
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn single_voxel_and_empty_masks() {
        let dims = [9, 9, 9];
        let mut m = vec![0u8; 729];
        assert!(clipped_sdf(&m, dims, 3.0).iter().all(|&v| v == -3.0));
        m[4 + 9 * (4 + 9 * 4)] = 1;
        let s = clipped_sdf(&m, dims, 3.0);
        let at = |i: usize, j: usize, k: usize| s[i + 9 * (j + 9 * k)];
        assert_eq!(at(4, 4, 4), 0.5); // nearest outside voxel at distance 1
        assert_eq!(at(5, 4, 4), -0.5);
        assert!((at(5, 5, 4) + (2f32.sqrt() - 0.5)).abs() < 1e-6);
        assert_eq!(at(7, 4, 4), -2.5);
        assert_eq!(at(8, 4, 4), -3.0); // clipped (3.5)
        assert_eq!(at(0, 0, 0), -3.0);
        assert!(clipped_sdf(&[1u8; 27], [3, 3, 3], 3.0).iter().all(|&v| v == 3.0));
    }

    #[test]
    fn slab_matches_the_analytic_distance() {
        // inside: i < 5 on a 16-wide axis; SDF(i) = 4.5 - i clipped
        let dims = [16, 2, 2];
        let m: Vec<u8> = (0..64).map(|n| ((n % 16) < 5) as u8).collect();
        let s = clipped_sdf(&m, dims, 3.0);
        for i in 0..16 {
            let want = (4.5 - i as f32).clamp(-3.0, 3.0);
            assert!((s[i] - want).abs() < 1e-6, "i={i}: {} vs {want}", s[i]);
        }
    }
}
