//! Times writing and reading a 1-million-hex mesh as `.vtu` (and legacy binary `.vtk`).
//!
//! ```text
//! cargo run --release -p calcmesh-io --example bench_vtu [-- N]   # N³ hexes, default 100
//! ```
//!
//! The mesh carries what a real heart mesh carries: node and element ids (offset, not
//! 1..N), two parts, two element sets and a node set. Each read is checked equal to the
//! mesh written.

use calcmesh_io::{vtk, vtu};
use calcmesh_mesh::{shapes, NamedSet, VolumeMesh};
use std::time::Instant;

/// The `n³` block of `shapes::hex_grid` (edge 0.5 mm) with offset ids and the cells of the
/// lower half in part `WALL`, the others in `LEAFLET`.
fn hex_grid(n: usize) -> VolumeMesh {
    let mut m = shapes::hex_grid(n, n, n, 0.5);
    let np = n + 1;
    for (k, id) in m.node_ids.iter_mut().enumerate() {
        *id = 1000 + k as u64;
    }
    for (c, id) in m.cell_ids.iter_mut().enumerate() {
        *id = 5 + c as u64;
    }
    m.part_names[0] = "WALL".into(); // the grid's one part
    let leaflet = m.part_index("LEAFLET");
    for (c, part) in m.cell_part.iter_mut().enumerate() {
        if c / (n * n) >= n / 2 {
            *part = leaflet;
        }
    }
    let nc = m.num_cells() as u32;
    m.element_sets.push(NamedSet { name: "WALL".into(), members: (0..nc / 2).collect() });
    m.element_sets.push(NamedSet { name: "EVERY_7TH".into(), members: (0..nc).step_by(7).collect() });
    m.node_sets.push(NamedSet { name: "BOTTOM".into(), members: (0..(np * np) as u32).collect() });
    m
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let n: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(100);
    let mesh = hex_grid(n);
    let dir = tempfile::tempdir()?;
    let keep = std::env::var_os("BENCH_KEEP");
    println!("mesh: {} hexes, {} nodes, 2 parts, 2 element sets, 1 node set", mesh.num_cells(), mesh.num_nodes());
    type W = fn(&std::path::Path, &VolumeMesh) -> Result<(), calcmesh_io::IoError>;
    type R = fn(&std::path::Path) -> Result<VolumeMesh, calcmesh_io::IoError>;
    let formats: [(&str, W, R); 2] = [
        ("vtu (appended raw)", vtu::write_vtu, vtu::read_vtu),
        ("vtk (legacy binary)", |p, m| vtk::write_vtk(p, m, true), vtk::read_vtk),
    ];
    for (name, write, read) in formats {
        let p = dir.path().join(if name.starts_with("vtu") { "bench.vtu" } else { "bench.vtk" });
        let t = Instant::now();
        write(&p, &mesh)?;
        let tw = t.elapsed().as_secs_f64();
        let size = std::fs::metadata(&p)?.len() as f64 / 1e6;
        let t = Instant::now();
        let back = read(&p)?;
        let tr = t.elapsed().as_secs_f64();
        assert_eq!(back, mesh, "{name}: read back differs");
        if let Some(k) = &keep {
            if name.starts_with("vtu") {
                std::fs::copy(&p, k)?;
            }
        }
        println!("{name}: write {tw:.2} s, read {tr:.2} s, {size:.0} MB");
    }
    Ok(())
}
