//! Shared builders for the integration tests: structured hex grids, icospheres, tori,
//! random triangle soups.
#![allow(dead_code)]

use calcmesh_mesh::{CellKind, TriSurface, VolumeMesh};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The structured hex block of the shapes module: node (i, j, k) has index
/// i + (nx+1)(j + (ny+1)k).
pub use calcmesh_mesh::shapes::hex_grid;

/// Adds a unit hex with its lower corner at `o`, reusing existing nodes at the same
/// position (so cells touching at a face, edge or vertex share nodes), in the part of
/// [`hex_grid`].
pub fn add_hex(m: &mut VolumeMesh, o: [f64; 3]) {
    let part = m.part_index(calcmesh_mesh::shapes::HEX_GRID_PART);
    let mut idx = |p: [f64; 3]| -> u32 {
        if let Some(i) = m.nodes.iter().position(|q| *q == p) {
            return i as u32;
        }
        let id = m.max_node_id() + 1;
        m.push_node(id, p)
    };
    let corners = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]];
    let c: Vec<u32> =
        corners.iter().map(|d| idx([o[0] + d[0] as f64, o[1] + d[1] as f64, o[2] + d[2] as f64])).collect();
    let id = m.max_cell_id() + 1;
    m.push_cell(CellKind::Hex8, id, &c, part);
}

/// The unit icosphere around the origin, `level` subdivisions
/// ([`calcmesh_mesh::shapes::icosphere`]).
pub fn icosphere(level: u32) -> TriSurface {
    calcmesh_mesh::shapes::icosphere(level as usize, 1.0, [0.0; 3])
}

/// A torus around the z axis (major radius `r_major`, minor `r_minor`), `nu × nv` quads
/// split in two, outward.
pub fn torus(r_major: f64, r_minor: f64, nu: usize, nv: usize) -> TriSurface {
    let mut v = Vec::new();
    for i in 0..nu {
        let u = 2.0 * std::f64::consts::PI * i as f64 / nu as f64;
        for j in 0..nv {
            let w = 2.0 * std::f64::consts::PI * j as f64 / nv as f64;
            let rr = r_major + r_minor * w.cos();
            v.push([rr * u.cos(), rr * u.sin(), r_minor * w.sin()]);
        }
    }
    let id = |i: usize, j: usize| ((i % nu) * nv + (j % nv)) as u32;
    let mut f = Vec::new();
    for i in 0..nu {
        for j in 0..nv {
            let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1));
            f.push([a, b, c]);
            f.push([a, c, d]);
        }
    }
    TriSurface::new(v, f)
}

/// `n` random triangles: corners snapped to a 1/`grid` lattice inside `[0, 1]³` (which
/// makes exact coplanarity, shared lines and touching common), size up to `size`; about
/// a third of the triangles reuse a vertex of an earlier one and a few reuse an edge.
pub fn random_soup(seed: u64, n: usize, size: f64, grid: f64) -> TriSurface {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let snap = |x: f64| (x * grid).round() / grid;
    let mut v: Vec<[f64; 3]> = Vec::new();
    let mut f: Vec<[u32; 3]> = Vec::new();
    for _ in 0..n {
        let flat = rng.gen_bool(0.2);
        let z0 = snap(rng.gen_range(0.0..1.0));
        let base: [f64; 3] = [rng.gen_range(0.0..1.0), rng.gen_range(0.0..1.0), z0];
        let corner = |rng: &mut ChaCha8Rng| {
            let mut p = [0.0; 3];
            for k in 0..3 {
                p[k] = snap((base[k] + rng.gen_range(-size..size)).clamp(0.0, 1.0));
            }
            if flat {
                p[2] = z0;
            }
            p
        };
        let mut tri = [0u32; 3];
        let reuse = if !f.is_empty() { rng.gen_range(0..10) } else { 9 };
        let start = match reuse {
            0..=2 => {
                // share one vertex of an earlier triangle
                let t = f[rng.gen_range(0..f.len())];
                tri[0] = t[rng.gen_range(0..3)];
                1
            }
            3 => {
                // share an edge of an earlier triangle (reversed)
                let t = f[rng.gen_range(0..f.len())];
                let k = rng.gen_range(0..3);
                tri[0] = t[(k + 1) % 3];
                tri[1] = t[k];
                2
            }
            _ => 0,
        };
        for slot in tri.iter_mut().skip(start) {
            v.push(corner(&mut rng));
            *slot = (v.len() - 1) as u32;
        }
        if tri[0] != tri[1] && tri[1] != tri[2] && tri[0] != tri[2] {
            f.push(tri);
        }
    }
    TriSurface::new(v, f)
}

/// The triangles of `s` translated by `d`, appended as a separate component.
pub fn append_translated(s: &mut TriSurface, other: &TriSurface, d: [f64; 3]) {
    let off = s.vertices.len() as u32;
    s.vertices.extend(other.vertices.iter().map(|p| [p[0] + d[0], p[1] + d[1], p[2] + d[2]]));
    s.triangles.extend(other.triangles.iter().map(|t| t.map(|v| v + off)));
}

/// CPU time (user + system, all threads) of this process in seconds, from
/// `/proc/self/stat` (10 ms resolution); NaN where unavailable.
pub fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return f64::NAN };
    // fields after the parenthesised command name; utime and stime are fields 14 and 15
    let Some(rest) = stat.rsplit_once(')').map(|x| x.1) else { return f64::NAN };
    let f: Vec<&str> = rest.split_whitespace().collect();
    match (f.get(11).and_then(|x| x.parse::<f64>().ok()), f.get(12).and_then(|x| x.parse::<f64>().ok())) {
        (Some(u), Some(s)) => (u + s) / 100.0,
        _ => f64::NAN,
    }
}

/// Wall and CPU seconds of `f`, printed as `label: wall X s, cpu Y s`.
pub fn timed<T>(label: &str, f: impl FnOnce() -> T) -> T {
    let (t, c) = (std::time::Instant::now(), cpu_seconds());
    let out = f();
    println!("{label}: wall {:.3} s, cpu {:.2} s", t.elapsed().as_secs_f64(), cpu_seconds() - c);
    out
}
