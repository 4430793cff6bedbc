//! `calcmesh eval-quality`: where the bad calcification tetrahedra are. For each phantom of
//! a cohort, the tetrahedra with the smallest dihedral angles classified by how many of
//! their corners are heart nodes (H), free surface vertices (S) or TetGen's interior
//! Steiner points (I), and the free surface triangles whose three corners are all heart
//! nodes.
//!
//! ```text
//! calcmesh eval-quality [--phantoms 6] [--seed-base 1] [--presets mild,moderate,severe]
//!                       [--size 128] [--config FILE] [--cavities] [--sharp-edges]
//! ```
//!
//! The input of each case is the phantom's truth on the 3× grid (`truth_fine`, resample
//! factor 1, no post-processing), meshed with the `[mesh]` table of `--config` (defaults
//! otherwise): an ablation is a configuration file, e.g. `[mesh.opt] enabled = false`,
//! `[mesh.tetrahedralize] quality_ratio`, `min_dihedral_deg`, `optimize_level`,
//! `max_volume_mm3`, `[mesh.improve] interior_passes` (0: off), `peel_below_deg`,
//! `peel_max_volume_fraction`, `nudge_below_deg`, `nudge_max_move_fraction`,
//! `flip_below_deg`, `smooth_sweeps`, `[mesh.background] refine_spacing`,
//! `refine_clearance`.
//!
//! Per case: the surface's own bound on the dihedral angle per edge class, `by corners`
//! (the count and mean scaled Jacobian of the tetrahedra with a heart-node corner, with
//! surface corners only and with an interior corner), the improvement's time and the
//! metrics, and the worst tetrahedra with their corner patterns. Then `SUMMARY` and the
//! lines after it: the cohort means (the per-case minimum scaled Jacobian, merged nodes,
//! contact faces peeled) and each corner pattern's count and mean scaled Jacobian.
//! `--cavities` lists the solids with cavities and what peeling did to them;
//! `--sharp-edges` the surface edges below 2° with the heart parts of their corners.

use anyhow::{Context, Result};
use calcmesh_mesh::quality::{cross, dot, norm, sub, tet_dihedral_range, tet_scaled_jacobian};
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{topology, TriSurface, VolumeMesh};
use calcmesh_phantom::{generate_model, PhantomModel, PhantomParams, Preset};
use calcmesh_pipeline::calcify::{Calcified, Mask};
use calcmesh_pipeline::config::Config;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::PathBuf;

/// Arguments of `calcmesh eval-quality`.
#[derive(Clone, Debug, clap::Args)]
pub struct QualityArgs {
    /// Number of generated phantoms (seeds seed-base .. seed-base + N).
    #[arg(long, default_value_t = 6)]
    pub phantoms: usize,
    /// First phantom seed.
    #[arg(long, default_value_t = 1)]
    pub seed_base: u64,
    /// Phantom presets, cycled over the seeds (one preset: all cases).
    #[arg(long, value_delimiter = ',', default_value = "mild,moderate,severe")]
    pub presets: Vec<Preset>,
    /// Phantom image voxels per axis.
    #[arg(long, default_value_t = 128)]
    pub size: usize,
    /// Configuration (TOML, as for `calcmesh run --config`): its `[mesh]` table.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// List the solids with cavities and what peeling did to them.
    #[arg(long)]
    pub cavities: bool,
    /// List the surface edges whose interior angle is below 2°, with the heart parts at
    /// their corners.
    #[arg(long)]
    pub sharp_edges: bool,
}

/// What the cohort adds up, for the summary lines.
#[derive(Default)]
struct Cohort {
    /// Tetrahedra with a dihedral angle below 5°, per corner pattern.
    bad_patterns: BTreeMap<String, usize>,
    /// Tetrahedra and the sum of their scaled Jacobians, per corner pattern.
    all_patterns: BTreeMap<String, (usize, f64)>,
    /// Per case: success, Dice, HD95, CD, mean |J|, min dihedral, seconds.
    summary: Vec<[f64; 7]>,
    min_sj: Vec<f64>,
    merged: Vec<f64>,
    peeled_contact: Vec<f64>,
}

/// One meshed case and what the diagnosis reads from it.
struct Meshed<'a> {
    seed: u64,
    ph: &'a PhantomModel,
    out: &'a Calcified,
    /// The calcification surface's vertex → heart node (`NO_NODE`: free).
    vn: Vec<u32>,
    /// The heart's boundary triangles as sorted node triples.
    heart_tris: HashSet<[u32; 3]>,
}

/// Runs the diagnosis with `config`'s `[mesh]` table and prints it on stdout.
pub fn run(args: &QualityArgs, config: &Config) -> Result<()> {
    anyhow::ensure!(args.phantoms > 0, "--phantoms must be at least 1");
    anyhow::ensure!(!args.presets.is_empty(), "--presets is empty");
    let mut params = config.mesh.clone();
    params.resample_factor = 1;
    let mut cohort = Cohort::default();
    for i in 0..args.phantoms {
        let seed = args.seed_base + i as u64;
        let preset = args.presets[i % args.presets.len()];
        let ph = generate_model(&PhantomParams { seed, preset, size: args.size, ..Default::default() })
            .with_context(|| format!("phantom {preset}-{seed}"))?;
        let t0 = std::time::Instant::now();
        let out = crate::eval_mesh::calcify_case(Mask::U8(&ph.truth_fine), &ph.heart, &params)
            .with_context(|| format!("meshing phantom {preset}-{seed}"))?;
        let secs = t0.elapsed().as_secs_f64();
        let case = Meshed {
            seed,
            ph: &ph,
            out: &out,
            vn: out.calc_surface.vertex_node.clone().unwrap_or_default(),
            heart_tris: heart_triangles(&ph.heart),
        };
        case_lines(&case, preset, secs, args, &mut cohort)?;
    }
    print_summary(&cohort);
    Ok(())
}

/// The heart's boundary triangles as sorted node triples.
fn heart_triangles(heart: &VolumeMesh) -> HashSet<[u32; 3]> {
    let hs = topology::boundary_surface(heart, |_| true);
    let hvn = hs.vertex_node.clone().unwrap_or_default();
    hs.triangles
        .iter()
        .map(|t| {
            let mut k = t.map(|v| hvn[v as usize]);
            k.sort_unstable();
            k
        })
        .collect()
}

/// The lines of one case; adds it to `cohort`.
fn case_lines(c: &Meshed<'_>, preset: Preset, secs: f64, args: &QualityArgs, cohort: &mut Cohort) -> Result<()> {
    let (seed, out) = (c.seed, c.out);
    let report = out.report.mesh.as_ref().context("no mesh report")?;
    let mm = &report.metrics;
    cohort.min_sj.push(mm.quality.min_scaled_jacobian);
    cohort.merged.push(mm.merged_nodes as f64);
    cohort.peeled_contact.push(report.components.iter().map(|c| c.peel.contact_faces_removed).sum::<usize>() as f64);
    cohort.summary.push([
        mm.success as u8 as f64,
        mm.dice.unwrap_or(f64::NAN),
        mm.hd95_mm.unwrap_or(f64::NAN),
        mm.cd_mm.unwrap_or(f64::NAN),
        mm.quality.mean_scaled_jacobian,
        mm.quality.min_dihedral_deg,
        secs,
    ]);
    for comp in report.components.iter().filter(|comp| comp.cavities > 0 && args.cavities) {
        println!("seed {seed}: solid with {} cavities, {} tets, peel {:?}", comp.cavities, comp.tets, comp.peel);
    }
    if !mm.success {
        println!("seed {seed}: FAILED {:?}", mm.failure);
    }
    let (mut all_h, mut all_h_heart) = (0, 0);
    for t in &out.calc_surface.triangles {
        let k = t.map(|v| c.vn[v as usize]);
        if k.iter().all(|&n| n != NO_NODE) {
            all_h += 1;
            let mut s = k;
            s.sort_unstable();
            all_h_heart += c.heart_tris.contains(&s) as usize;
        }
    }
    surface_bound(c, args.sharp_edges);
    let worst = corner_patterns(c, cohort);
    let imp: f64 = report.components.iter().map(|c| c.improve.seconds).sum();
    let kept = || report.components.iter().filter(|c| !c.dropped);
    let imp_before: f64 = kept().map(|c| c.improve.mean_before * c.tets as f64).sum::<f64>()
        / kept().map(|c| c.tets as f64).sum::<f64>().max(1.0);
    println!(
        "seed {seed}: improve::interior {imp:.3} s, |J| {imp_before:.3} before it (tet-weighted), total {secs:.2} s; \
         dice {:.4} hd95 {:.4} cd {:.4}; failure {:?}",
        mm.dice.unwrap_or(f64::NAN),
        mm.hd95_mm.unwrap_or(f64::NAN),
        mm.cd_mm.unwrap_or(f64::NAN),
        mm.failure
    );
    println!(
        "seed {seed} {preset:?}: tets {} |J| {:.3} min dih {:.2}; surface tris with 3 heart corners: {all_h} ({all_h_heart} are heart faces); worst: {:?}",
        worst.len(),
        mm.quality.mean_scaled_jacobian,
        mm.quality.min_dihedral_deg,
        worst.iter().take(6).map(|w| format!("{:.1}° {:.2} {}", w.0, w.1, w.2)).collect::<Vec<_>>()
    );
    Ok(())
}

/// The unit normal of surface triangle `f`.
fn normal(s: &TriSurface, f: usize) -> [f64; 3] {
    let t = s.triangles[f].map(|v| s.vertices[v as usize]);
    let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
    let l = norm(n).max(1e-300);
    n.map(|x| x / l)
}

/// Prints the surface's own bound. A tetrahedralisation that keeps the surface has a
/// tetrahedron with a dihedral no larger than the interior angle between the two faces at
/// any surface edge, so no interior work can beat it. Edge classes: CC (two contact
/// faces), CF (rim), FF (two free faces).
fn surface_bound(c: &Meshed<'_>, sharp_edges: bool) {
    let s = &c.out.calc_surface;
    let mut edge_faces: BTreeMap<(u32, u32), Vec<usize>> = BTreeMap::new();
    for (f, t) in s.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            edge_faces.entry((a.min(b), a.max(b))).or_default().push(f);
        }
    }
    let is_contact = |f: usize| s.triangles[f].iter().all(|&v| c.vn[v as usize] != NO_NODE);
    let node_parts = sharp_edges.then(|| node_parts(&c.ph.heart));
    let mut bound: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
    for (&(a, b), fs) in &edge_faces {
        if fs.len() != 2 {
            continue;
        }
        let (n1, n2) = (normal(s, fs[0]), normal(s, fs[1]));
        let opposite = |f: usize| s.triangles[f].iter().copied().find(|&v| v != a && v != b).unwrap_or(a);
        let pa = s.vertices[a as usize];
        let side = dot(n1, sub(s.vertices[opposite(fs[1]) as usize], pa));
        let between = dot(n1, n2).clamp(-1.0, 1.0).acos().to_degrees();
        let interior = if side <= 0.0 { 180.0 - between } else { 180.0 + between };
        let class = match (is_contact(fs[0]), is_contact(fs[1])) {
            (true, true) => "CC",
            (false, false) => "FF",
            _ => "CF",
        };
        if let (true, Some(np)) = (interior < 2.0, &node_parts) {
            sharp_edge_line(c, np, [a, b], [fs[0], fs[1]], [opposite(fs[0]), opposite(fs[1])], class, interior);
        }
        let e = bound.entry(class).or_insert((f64::INFINITY, 0));
        e.0 = e.0.min(interior);
        e.1 += (interior < 5.0) as usize;
    }
    println!(
        "seed {}: surface interior angle bound (min°, edges < 5°): {:?}",
        c.seed,
        bound.iter().map(|(k, v)| format!("{k} {:.2} {}", v.0, v.1)).collect::<Vec<_>>()
    );
}

/// The heart parts each heart node belongs to.
fn node_parts(heart: &VolumeMesh) -> Vec<Vec<u32>> {
    let mut parts: Vec<Vec<u32>> = vec![Vec::new(); heart.num_nodes()];
    for c in 0..heart.num_cells() {
        let (s, e) = (heart.offsets[c] as usize, heart.offsets[c + 1] as usize);
        for &v in &heart.connectivity[s..e] {
            let p = heart.cell_part[c];
            if !parts[v as usize].contains(&p) {
                parts[v as usize].push(p);
            }
        }
    }
    parts
}

/// One `--sharp-edges` line: edge `ab` between faces `fs` with opposite corners `cd`.
fn sharp_edge_line(
    c: &Meshed<'_>,
    node_parts: &[Vec<u32>],
    [a, b]: [u32; 2],
    fs: [usize; 2],
    [c1, d]: [u32; 2],
    class: &str,
    interior: f64,
) {
    let s = &c.out.calc_surface;
    let pa = s.vertices[a as usize];
    let parts = |v: u32| {
        let n = c.vn[v as usize];
        if n == NO_NODE {
            return "free".to_string();
        }
        node_parts[n as usize].iter().map(|&p| c.ph.heart.part_names[p as usize].clone()).collect::<Vec<_>>().join("+")
    };
    let gap = |x: u32, f: usize| dot(normal(s, f), sub(s.vertices[x as usize], pa)).abs();
    let l = |x: u32| norm(sub(s.vertices[x as usize], pa));
    let hf = |f: usize| {
        let mut k = s.triangles[f].map(|v| c.vn[v as usize]);
        k.sort_unstable();
        c.heart_tris.contains(&k)
    };
    print!("   heart faces {}/{} ", hf(fs[0]), hf(fs[1]));
    println!(
        "   {class} edge {:.2}°: a {} b {} | c {} (dist {:.2}, off f2 {:.3}) | d {} (dist {:.2}, off f1 {:.3}) at {:?}",
        interior,
        parts(a),
        parts(b),
        parts(c1),
        l(c1),
        gap(c1, fs[1]),
        parts(d),
        l(d),
        gap(d, fs[0]),
        pa.map(|x| (x * 10.0).round() / 10.0)
    );
}

/// Classifies every calcification tetrahedron by its corners (`hHsSiI/bb`: heart nodes,
/// free surface vertices, interior points, faces on the boundary), prints the `by corners`
/// line, adds the patterns to `cohort`; the tetrahedra as (min dihedral, |J|, pattern),
/// worst first.
fn corner_patterns(c: &Meshed<'_>, cohort: &mut Cohort) -> Vec<(f64, f64, String)> {
    let (m, nh, nc) = (&c.out.mesh, c.ph.heart.num_nodes(), c.ph.heart.num_cells());
    let s = &c.out.calc_surface;
    let free: HashSet<[u64; 3]> = s
        .vertices
        .iter()
        .zip(s.vertex_node.as_deref().unwrap_or(&[]))
        .filter(|(_, &n)| n == NO_NODE)
        .map(|(p, _)| p.map(f64::to_bits))
        .collect();
    let tet = |cell: usize| -> Vec<usize> {
        let (a, b) = (m.offsets[cell] as usize, m.offsets[cell + 1] as usize);
        m.connectivity[a..b].iter().map(|&v| v as usize).collect()
    };
    let face = |t: &[usize], k: usize| {
        let mut f: Vec<usize> = (0..4).filter(|&j| j != k).map(|j| t[j]).collect();
        f.sort_unstable();
        [f[0], f[1], f[2]]
    };
    let mut calc_faces: HashMap<[usize; 3], usize> = HashMap::new();
    for t in (nc..m.num_cells()).map(tet).filter(|t| t.len() == 4) {
        for k in 0..4 {
            *calc_faces.entry(face(&t, k)).or_default() += 1;
        }
    }
    let mut worst = Vec::new();
    let mut groups = [(0usize, 0.0f64); 3];
    for t in (nc..m.num_cells()).map(tet).filter(|t| t.len() == 4) {
        let p = [m.nodes[t[0]], m.nodes[t[1]], m.nodes[t[2]], m.nodes[t[3]]];
        let (lo, _) = tet_dihedral_range(p);
        let sj = tet_scaled_jacobian(p);
        let h = t.iter().filter(|&&v| v < nh).count();
        let sf = t.iter().filter(|&&v| v >= nh && free.contains(&m.nodes[v].map(f64::to_bits))).count();
        let it = 4 - h - sf;
        let nb = (0..4).filter(|&k| calc_faces.get(&face(&t, k)) == Some(&1)).count();
        let pat = format!("{h}H{sf}S{it}I/{nb}b");
        let e = cohort.all_patterns.entry(pat.clone()).or_default();
        e.0 += 1;
        e.1 += sj;
        if lo < 5.0 {
            *cohort.bad_patterns.entry(pat.clone()).or_default() += 1;
        }
        let g = if h > 0 {
            0
        } else if it == 0 {
            1
        } else {
            2
        };
        groups[g].0 += 1;
        groups[g].1 += sj;
        worst.push((lo, sj, pat));
    }
    let g = groups.map(|(n, s)| (n, (s / n.max(1) as f64 * 1000.0).round() / 1000.0));
    println!(
        "seed {}: by corners (count, mean |J|): heart {:?}, surface only {:?}, with interior {:?}",
        c.seed, g[0], g[1], g[2]
    );
    worst.sort_by(|a, b| a.0.total_cmp(&b.0));
    worst
}

/// The cohort lines after the cases.
fn print_summary(c: &Cohort) {
    let n = c.summary.len() as f64;
    let mean = |k: usize| c.summary.iter().map(|r| r[k]).filter(|v| v.is_finite()).sum::<f64>() / n;
    println!(
        "SUMMARY {} cases: success {:.0} % dice {:.3} hd95 {:.3} cd {:.3} |J| {:.3} min dih mean {:.2} worst {:.2} time {:.2} s",
        c.summary.len(),
        100.0 * mean(0),
        mean(1),
        mean(2),
        mean(3),
        mean(4),
        mean(5),
        c.summary.iter().map(|r| r[5]).fold(f64::INFINITY, f64::min),
        mean(6)
    );
    println!(
        "min |J| per case: mean {:.4} worst {:.4}",
        c.min_sj.iter().sum::<f64>() / n,
        c.min_sj.iter().copied().fold(f64::INFINITY, f64::min)
    );
    println!(
        "merged nodes mean {:.1}, contact faces peeled mean {:.1}",
        c.merged.iter().sum::<f64>() / n,
        c.peeled_contact.iter().sum::<f64>() / n
    );
    println!("tets with min dihedral < 5° by corner pattern: {:?}", c.bad_patterns);
    for (k, (n, s)) in &c.all_patterns {
        println!("  {k}: {n} tets, mean |J| {:.3}", s / *n as f64);
    }
}
