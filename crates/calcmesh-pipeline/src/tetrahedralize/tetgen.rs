//! TetGen on one solid's PLC: the boundary kept (`-pY`), the quality switches, two
//! looser fallbacks, and the tetrahedra of cavities removed (see the
//! module docs of `tetrahedralize`).

use super::params::TetgenParams;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::TriSurface;
use std::time::Duration;

/// The TetGen outcome for one solid: the mesh with the switches that worked, or what every
/// try gave.
pub(crate) type TetRun = Result<(calcmesh_tetgen::TetOutput, String), TetgenFailure>;

/// Why one TetGen try gave no usable mesh.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TryError {
    /// TetGen failed: its own error (invalid input, error code, no tetrahedra, crash, time
    /// limit).
    #[error(transparent)]
    Tetgen(#[from] calcmesh_tetgen::TetgenError),
    /// TetGen moved or dropped a surface vertex although `-Y` asks it to keep them: the
    /// stitching needs them where they were.
    #[error("did not keep the surface vertices")]
    SurfaceVerticesMoved,
    /// Every tetrahedron TetGen made lay in a cavity.
    #[error("no tetrahedron inside the surface")]
    NoTetrahedronInside,
}

/// TetGen gave no usable mesh of a solid with any of its switches: each try's switches and
/// error, in order. Displayed as the last try (what the report's `tetgen_error` says).
#[derive(Clone, Debug, PartialEq)]
pub struct TetgenFailure {
    /// `(switches, error)` of every try.
    pub tries: Vec<(String, TryError)>,
}

impl std::fmt::Display for TetgenFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.tries.last() {
            None => Ok(()),
            Some((sw, TryError::Tetgen(e))) => write!(f, "{sw}: {e}"),
            Some((sw, TryError::SurfaceVerticesMoved)) => write!(f, "TetGen ({sw}) did not keep the surface vertices"),
            Some((sw, TryError::NoTetrahedronInside)) => write!(f, "TetGen ({sw}): no tetrahedron inside the surface"),
        }
    }
}

impl std::error::Error for TetgenFailure {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.tries.last().map(|(_, e)| e as &(dyn std::error::Error + 'static))
    }
}

/// TetGen on one solid's PLC (see the module docs of `tetrahedralize`); `cavities`: the
/// PLC holds cavity surfaces, whose tetrahedra are removed.
pub(crate) fn run_tetgen(s: &TriSurface, params: &TetgenParams, cavities: bool) -> TetRun {
    let plc = calcmesh_tetgen::Plc { points: s.vertices.clone(), triangles: s.triangles.clone(), ..Default::default() };
    let n = if cavities { "n" } else { "" };
    let a = params.max_volume_mm3.map(|a| format!("a{a}")).unwrap_or_default();
    let o = format!("O{}/7", params.optimize_level.min(9));
    let mut first = format!("pY{n}q{}", params.quality_ratio);
    if let Some(d) = params.min_dihedral_deg {
        first.push_str(&format!("/{d}"));
    }
    let tries = [format!("{first}{a}{o}"), format!("pY{n}q{}{a}", params.quality_ratio.max(1.6)), format!("pY{n}")];
    let timeout = Duration::from_secs_f64(params.timeout_s.max(1.0));
    let mut failure = TetgenFailure { tries: Vec::new() };
    for sw in tries {
        match calcmesh_tetgen::tetrahedralize(&plc, &calcmesh_tetgen::Options::new(sw.clone()).with_timeout(timeout)) {
            Ok(mut out) => {
                if out.points.len() < s.num_vertices() || out.points[..s.num_vertices()] != s.vertices[..] {
                    failure.tries.push((sw, TryError::SurfaceVerticesMoved));
                    continue;
                }
                if cavities {
                    remove_cavities(&mut out, s);
                    if out.tets.is_empty() {
                        failure.tries.push((sw, TryError::NoTetrahedronInside));
                        continue;
                    }
                }
                return Ok((out, sw));
            }
            Err(e) => failure.tries.push((sw, TryError::Tetgen(e))),
        }
    }
    Err(failure)
}

/// Keeps the tetrahedra inside `s` (winding number ≠ 0): TetGen removed the outside, but
/// meshes cavities. Regions are separated by the surface's faces (flood fill over the
/// neighbours) and classified by the exact crossing number of one centroid each.
fn remove_cavities(out: &mut calcmesh_tetgen::TetOutput, s: &TriSurface) {
    let Some(nb) = out.neighbors.take() else { return };
    let bvh = TriangleBvh::new(s);
    let mut region = vec![0u32; out.tets.len()];
    let mut keep_region = Vec::new();
    for (r, members) in crate::background::face_regions(&out.tets, &nb, &s.triangles).iter().enumerate() {
        for &t in members {
            region[t] = r as u32;
        }
        let p = out.tets[members[0]].map(|v| out.points[v as usize]);
        let c = [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a] + p[3][a]) / 4.0);
        keep_region.push(bvh.crossing_number(c).is_some_and(|n| n != 0));
    }
    let keep: Vec<bool> = region.iter().map(|&r| keep_region[r as usize]).collect();
    let mut k = 0;
    out.tets.retain(|_| {
        k += 1;
        keep[k - 1]
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failure_keeps_every_try_typed_and_reads_as_the_last_one() {
        let timed_out = calcmesh_tetgen::TetgenError::TimedOut { seconds: 60.0 };
        let f = TetgenFailure {
            tries: vec![
                ("pYq1.1/15O2/7".into(), TryError::Tetgen(timed_out.clone())),
                ("pYq1.6".into(), TryError::SurfaceVerticesMoved),
                ("pY".into(), TryError::Tetgen(calcmesh_tetgen::TetgenError::NoTetrahedra)),
            ],
        };
        assert_eq!(f.to_string(), format!("pY: {}", calcmesh_tetgen::TetgenError::NoTetrahedra));
        assert!(matches!(&f.tries[0].1, TryError::Tetgen(calcmesh_tetgen::TetgenError::TimedOut { .. })));
        let source = std::error::Error::source(&f).expect("the last try's error");
        assert_eq!(source.to_string(), calcmesh_tetgen::TetgenError::NoTetrahedra.to_string());
        let moved = TetgenFailure { tries: vec![("pYq1.6".into(), TryError::SurfaceVerticesMoved)] };
        assert_eq!(moved.to_string(), "TetGen (pYq1.6) did not keep the surface vertices");
        let empty = TetgenFailure { tries: vec![("pYn".into(), TryError::NoTetrahedronInside)] };
        assert_eq!(empty.to_string(), "TetGen (pYn): no tetrahedron inside the surface");
    }

    #[test]
    fn an_open_surface_fails_every_try_with_tetgen_s_own_errors() {
        // one triangle: not a closed surface
        let s = TriSurface::new(vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], vec![[0, 1, 2]]);
        let f = run_tetgen(&s, &TetgenParams::default(), false).unwrap_err();
        assert_eq!(f.tries.len(), 3, "{f:?}");
        assert!(f.tries.iter().all(|(_, e)| matches!(e, TryError::Tetgen(_))), "{f:?}");
        assert!(f.tries[0].0.starts_with("pYq1.1/15") && f.tries[2].0 == "pY", "{f:?}");
    }
}
