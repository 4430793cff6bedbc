//! Independent check of the calcified mesh with CalculiX (Debian `calculix-ccx`): the
//! output `.inp` is read without errors, no element has a non-positive Jacobian, and a
//! static step with every heart node fixed and gravity on the calcification solves —
//! which it only does when every calcification component shares nodes with the heart
//! (a floating component makes the stiffness matrix singular).
//!
//! Skipped (with a message) when `ccx` is not installed, unless `CALCMESH_REQUIRE_CCX=1`
//! (set by `.ci/run`, which installs it).

use std::path::Path;
use std::process::Command;

mod common;
use common::calcmesh_ok;

fn have_ccx() -> bool {
    Command::new("ccx").arg("-v").output().is_ok()
}

#[test]
fn calculix_reads_and_solves_the_calcified_mesh() {
    if !have_ccx() {
        assert!(std::env::var("CALCMESH_REQUIRE_CCX").as_deref() != Ok("1"), "ccx is required but not installed");
        eprintln!("skipped: ccx (calculix-ccx) is not installed");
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
