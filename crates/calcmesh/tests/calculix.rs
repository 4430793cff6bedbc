//! Independent check of the calcified mesh with CalculiX (Debian `calculix-ccx`): the
//! output `.inp` is read without errors, no element has a non-positive Jacobian, and a
//! static step with every heart node fixed and gravity on the calcification solves —
//! which it only does when every calcification component shares nodes with the heart
//! (a floating component makes the stiffness matrix singular).
//!
//! The demo's simulation deck (`demo --deck calculix`) runs too: the pressure step
//! converges, displacements are finite, and the most calcified leaflet moves less than the
//! same leaflet of the same phantom without calcification (`--preset none`): the sign that
//! the shared contact nodes carry load.
//!
//! Skipped (with a message) when `ccx` is not installed, unless `CALCMESH_REQUIRE_CCX=1`
//! (set by `.ci/run`, which installs it).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

mod common;
use common::{calcmesh_ok, s};

fn have_ccx() -> bool {
    Command::new("ccx").arg("-v").output().is_ok()
}

/// False (after a message) when the test should be skipped; panics when `ccx` is
/// required (`CALCMESH_REQUIRE_CCX=1`) and missing.
fn ccx_or_skip() -> bool {
    if !have_ccx() {
        assert!(std::env::var("CALCMESH_REQUIRE_CCX").as_deref() != Ok("1"), "ccx is required but not installed");
        eprintln!("skipped: ccx (calculix-ccx) is not installed");
        return false;
    }
    true
}

#[test]
fn calculix_reads_and_solves_the_calcified_mesh() {
    if !ccx_or_skip() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("phantom");
    let out = d.path().join("out");
    calcmesh_ok(&["phantom", "--out", p.to_str().unwrap(), "--preset", "moderate", "--seed", "5", "--size", "96"]);
    calcmesh_ok(&[
        "mesh",
        "--seg",
        p.join("calcification_truth.nii.gz").to_str().unwrap(),
        "--heart",
        p.join("heart.inp").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let heart = calcmesh_io::mesh_io::read_mesh(&p.join("heart.inp")).unwrap();
    let calcified = calcmesh_io::mesh_io::read_mesh(&out.join("calcified.inp")).unwrap();
    assert!(calcified.num_cells() > heart.num_cells(), "the moderate phantom must gain calcification");
    write_deck(&out, &heart);
    let o = Command::new("ccx").arg("check").current_dir(&out).output().unwrap();
    let log = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(!log.contains("*ERROR"), "CalculiX reported errors:\n{log}");
    assert!(!log.to_lowercase().contains("nonpositive jacobian"), "{log}");
    assert!(log.contains("Job finished"), "CalculiX did not finish:\n{log}");
    assert!(o.status.success(), "{log}");
}

fn write_deck(dir: &Path, heart: &calcmesh_mesh::VolumeMesh) {
    let mut deck = String::from("*INCLUDE, INPUT=calcified.inp\n");
    // every heart node is fixed (the phantom's ids run 1..N)
    deck += &format!("*NSET, NSET=HEART_NODES, GENERATE\n1, {}, 1\n", heart.max_node_id());
    deck += "*MATERIAL, NAME=TISSUE\n*ELASTIC\n2.0, 0.45\n*DENSITY\n1.1e-9\n";
    deck += "*MATERIAL, NAME=CALCIUM\n*ELASTIC\n10000.0, 0.3\n*DENSITY\n2.0e-9\n";
    for part in ["AORTA", "LEAFLET1", "LEAFLET2", "LEAFLET3", "LV"] {
        if heart.element_set(part).is_some_and(|s| !s.members.is_empty()) {
            deck += &format!("*SOLID SECTION, ELSET={part}, MATERIAL=TISSUE\n");
        }
    }
    deck += "*SOLID SECTION, ELSET=CALCIFICATION, MATERIAL=CALCIUM\n";
    deck += "*STEP\n*STATIC\n*BOUNDARY\nHEART_NODES, 1, 3\n";
    deck += "*DLOAD\nCALCIFICATION, GRAV, 9810., 0., 0., -1.\n*NODE FILE\nU\n*END STEP\n";
    std::fs::write(dir.join("check.inp"), deck).unwrap();
}

/// Runs `ccx job` in `dir`; returns the log after checking that the job finished without
/// an error.
fn run_ccx(dir: &Path, job: &str) -> String {
    let o = Command::new("ccx").arg(job).current_dir(dir).output().unwrap();
    let log = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(!log.contains("*ERROR"), "CalculiX reported errors:\n{log}");
    assert!(log.contains("Job finished") && o.status.success(), "CalculiX did not finish:\n{log}");
    log
}

/// The last `*NODE PRINT` block of node set `set` in `job.dat`: its step time and node
/// id → displacement.
fn last_displacements(path: &Path, set: &str) -> (f64, BTreeMap<u64, [f64; 3]>) {
    let text = std::fs::read_to_string(path).unwrap();
    let head = format!(" displacements (vx,vy,vz) for set {set} ");
    let block = text.rsplit(&head).next().filter(|b| b.len() < text.len()).expect("a block of the set");
    let mut lines = block.lines();
    let time: f64 = lines.next().unwrap().split_whitespace().last().unwrap().parse().unwrap();
    let mut u = BTreeMap::new();
    for l in lines {
        let v: Vec<&str> = l.split_whitespace().collect();
        if v.len() == 4 {
            u.insert(v[0].parse().unwrap(), [v[1], v[2], v[3]].map(|x| x.parse::<f64>().unwrap()));
        }
    }
    (time, u)
}

/// The deck of `demo --deck calculix` in `dir`, with a one-increment step (for the
/// test's time), run in CalculiX: its leaflet displacements.
fn demo_deck_displacements(dir: &Path, preset: &str) -> BTreeMap<u64, [f64; 3]> {
    demo_deck_run(dir, preset, "");
    last_displacements(&dir.join("coarse.dat"), "DECK_LEAFLET_NODES").1
}

/// [`demo_deck_displacements`]'s run, with `extra` lines in the `[deck]` table.
fn demo_deck_run(dir: &Path, preset: &str, extra: &str) {
    calcmesh_ok(&["demo", "-q", "--out", dir.to_str().unwrap(), "--preset", preset, "--deck", "calculix"]);
    let deck = std::fs::read_to_string(dir.join("simulation.inp")).unwrap();
    assert!(deck.contains("*INCLUDE, INPUT=calcified.inp\n"), "the deck includes the mesh");
    std::fs::write(dir.join("coarse.toml"), format!("[deck]\ninitial_increment = 1.0\n{extra}")).unwrap();
    let (mesh, cfg) = (dir.join("calcified.inp"), dir.join("coarse.toml"));
    let out = dir.join("coarse.inp");
    calcmesh_ok(&["deck", "-q", "--mesh", s(&mesh), "--config", s(&cfg), "--out", s(&out)]);
    let coarse = std::fs::read_to_string(&out).unwrap();
    if extra.is_empty() {
        let static_line = |t: &str| t.lines().skip_while(|l| *l != "*STATIC").nth(1).unwrap().to_string();
        let same = coarse.replace(&static_line(&coarse), "") == deck.replace(&static_line(&deck), "");
        assert!(same, "`calcmesh deck` writes the demo's deck, but for the step's increments");
    }
    run_ccx(dir, "coarse");
    let (time, u) = last_displacements(&dir.join("coarse.dat"), "DECK_LEAFLET_NODES");
    assert_eq!(time, 1.0, "the step reached its end: it converged");
    assert!(!u.is_empty() && u.values().flatten().all(|x| x.is_finite()), "finite displacements");
}

/// The covered quads of a deck with interface equations, as `(node ids, signs)` from
/// their x equations: the quad's twist `(u_a − u_b + u_c − u_d) / 4` is the gap between
/// the bilinear hex face and the two triangles at the quad's centre.
fn covered_quads(deck: &str) -> Vec<[(u64, f64); 4]> {
    let eqs: Vec<&str> = deck.split("*EQUATION\n4\n").skip(1).map(|e| e.lines().next().unwrap()).collect();
    eqs.iter()
        .filter(|e| e.split(", ").nth(1) == Some("1"))
        .map(|e| {
            let f: Vec<&str> = e.split(", ").collect();
            [0, 1, 2, 3].map(|i| (f[3 * i].parse().unwrap(), f[3 * i + 2].parse().unwrap()))
        })
        .collect()
}

/// The largest gap over the quads, mm.
fn largest_gap(quads: &[[(u64, f64); 4]], u: &BTreeMap<u64, [f64; 3]>) -> f64 {
    let gap = |q: &[(u64, f64); 4]| {
        let g = [0, 1, 2].map(|k| q.iter().map(|(n, s)| s * u[n][k]).sum::<f64>() / 4.0);
        g.iter().map(|x| x * x).sum::<f64>().sqrt()
    };
    quads.iter().map(gap).fold(0.0, f64::max)
}

#[test]
fn the_interface_equations_close_the_hex_tet_gap() {
    if !ccx_or_skip() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let (eq, shared) = (d.path().join("equations"), d.path().join("shared"));
    demo_deck_run(&eq, "default", "");
    demo_deck_run(&shared, "default", "interface = \"shared\"\n");
    let quads = covered_quads(&std::fs::read_to_string(eq.join("coarse.inp")).unwrap());
    assert!(quads.len() > 50, "the demo has quads covered by two calcification triangles: {}", quads.len());
    let set = "DECK_INTERFACE_NODES";
    let gap_eq = largest_gap(&quads, &last_displacements(&eq.join("coarse.dat"), set).1);
    let gap_shared = largest_gap(&quads, &last_displacements(&shared.join("coarse.dat"), set).1);
    eprintln!(
        "{} covered quads: largest gap {gap_shared:.3e} mm shared nodes only, {gap_eq:.3e} mm with equations",
        quads.len()
    );
    assert!(gap_eq < 1e-6 && gap_shared > 1e3 * gap_eq, "gap {gap_eq} mm with equations, {gap_shared} mm without");
}

#[test]
fn the_demo_deck_converges_and_calcification_stiffens_its_leaflet() {
    if !ccx_or_skip() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let (calcified, plain) = (d.path().join("calcified"), d.path().join("none"));
    let u_calc = demo_deck_displacements(&calcified, "default");
    let u_none = demo_deck_displacements(&plain, "none");
    let mesh = calcmesh_io::mesh_io::read_mesh(&calcified.join("calcified.inp")).unwrap();
    let contact: BTreeSet<u32> = mesh.node_set("CALC_CONTACT_NODES").unwrap().members.iter().copied().collect();
    // the leaflet with the most contact nodes, and its nodes' ids
    let leaflet_nodes = |k: usize| -> BTreeSet<u32> {
        let set = mesh.element_set(&format!("LEAFLET{k}")).unwrap();
        set.members.iter().flat_map(|&c| mesh.cell(c as usize).to_vec()).collect()
    };
    let k = (1..=3).max_by_key(|&k| leaflet_nodes(k).intersection(&contact).count()).unwrap();
    let ids: Vec<u64> = leaflet_nodes(k).iter().map(|&n| mesh.node_ids[n as usize]).collect();
    let mean = |u: &BTreeMap<u64, [f64; 3]>| {
        ids.iter().map(|id| u[id].iter().map(|x| x * x).sum::<f64>().sqrt()).sum::<f64>() / ids.len() as f64
    };
    let (with, without) = (mean(&u_calc), mean(&u_none));
    eprintln!("leaflet {k}: mean displacement {with:.4} mm calcified, {without:.4} mm without calcification");
    assert!(
        with > 0.0 && with < 0.95 * without,
        "the calcified leaflet moves {with} mm, without calcification {without}"
    );
}
