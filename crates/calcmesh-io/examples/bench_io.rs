//! Reads and writes a 1-million-element hexahedral mesh in each volume format and prints
//! the times.
//!
//! ```text
//! cargo run --release -p calcmesh-io --example bench_io [-- N [FORMATS]]
//! ```
//! `FORMATS` is a comma-separated list (default `inp,msh,vtu`). `N` (default 100) is the number of hexahedra along each axis: N³ elements,
//! (N+1)³ nodes, with two element sets, a node set and a surface. Files go to a temporary
//! folder that is removed at the end. Each read is checked against the mesh written.

use calcmesh_io::mesh_io::{read_mesh, write_mesh};
use calcmesh_mesh::mesh::{FaceSet, NamedSet, VolumeMesh};
use calcmesh_mesh::shapes;
use std::time::Instant;

/// The `n³` block of `shapes::hex_grid` in the unit cube, stretched and shifted, with the
/// cells of the lower half in part `WALL`, the others in `LEAFLET`.
fn grid(n: usize) -> VolumeMesh {
    let np = n + 1;
    let mut m = shapes::hex_grid(n, n, n, 1.0 / n as f64);
    for p in &mut m.nodes {
        // irrational-looking coordinates, so that the text is full length
        *p = [p[0] * 1.1, p[1] * 0.7 + 0.123456789, p[2] * 1.3];
    }
    m.part_names[0] = "WALL".into(); // the grid's one part
    let leaf = m.part_index("LEAFLET");
    for (c, part) in m.cell_part.iter_mut().enumerate() {
        if c / (n * n) >= n / 2 {
            *part = leaf;
        }
    }
    let half = (n * n * (n / 2)) as u32;
    m.element_sets.push(NamedSet { name: "WALL".into(), members: (0..half).collect() });
    m.element_sets.push(NamedSet { name: "LEAFLET".into(), members: (half..(n * n * n) as u32).collect() });
    m.node_sets.push(NamedSet { name: "BOTTOM".into(), members: (0..(np * np) as u32).collect() });
    m.surfaces.push(FaceSet { name: "BOTTOM_FACES".into(), faces: (0..(n * n) as u32).map(|c| (c, 0)).collect() });
    m
}

/// CPU time (user + system) of this process so far, seconds (Linux; 0 elsewhere). On a
/// shared machine wall time depends on the load; CPU time does not.
fn cpu_time() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let tick = |i: usize| fields.get(i).and_then(|s| s.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0 // utime, stime in clock ticks (USER_HZ = 100)
}

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let t = Instant::now();
    let mesh = grid(n);
    println!(
        "mesh: {} hex8, {} nodes (built in {:.2} s, {} threads)",
        mesh.num_cells(),
        mesh.num_nodes(),
        t.elapsed().as_secs_f64(),
        rayon::current_num_threads()
    );
    let dir = tempfile::tempdir().expect("temporary folder");
    let formats = std::env::args().nth(2).unwrap_or_else(|| "inp,msh,vtu".into());
    for ext in formats.split(',') {
        let path = dir.path().join(format!("grid.{ext}"));
        let (t, c) = (Instant::now(), cpu_time());
        if let Err(e) = write_mesh(&path, &mesh) {
            println!("write {ext}: not available ({e})");
            continue;
        }
        let (tw, cw) = (t.elapsed().as_secs_f64(), cpu_time() - c);
        let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        let (t, c) = (Instant::now(), cpu_time());
        let back = match read_mesh(&path) {
            Ok(m) => m,
            Err(e) => {
                println!("read {ext}: failed ({e})");
                continue;
            }
        };
        let (tr, cr) = (t.elapsed().as_secs_f64(), cpu_time() - c);
        let same = back.num_cells() == mesh.num_cells()
            && back.node_ids == mesh.node_ids
            && back.nodes == mesh.nodes
            && back.cell_ids == mesh.cell_ids;
        println!("write {ext}: {tw:.2} s ({:.0} MB; {cw:.2} s CPU)", size as f64 / 1e6);
        println!("read {ext}: {tr:.2} s ({cr:.2} s CPU){}", if same { "" } else { "  (MISMATCH: read-back differs)" });
    }
}
