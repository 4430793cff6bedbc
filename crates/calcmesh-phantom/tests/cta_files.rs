//! The full phantom: CTA densities, determinism (bytes, thread count), and the written
//! files read back by calcmesh-io.

use calcmesh_io::nifti::read_nifti;
use calcmesh_mesh::{topology, Volume};
use calcmesh_phantom::{files, generate, Phantom, PhantomParams, Preset};

fn small(seed: u64, preset: Preset) -> PhantomParams {
    PhantomParams { seed, preset, size: 80, spacing: 2.0, ..Default::default() }
}

fn mean_where(img: &Volume<f32>, pick: impl Fn([f64; 3]) -> bool) -> (f64, usize) {
    let mut s = 0.0;
    let mut n = 0;
    for (idx, &v) in img.data.iter().enumerate() {
        let ijk = img.ijk(idx);
        if pick(img.voxel_to_world(ijk.map(|x| x as f64))) {
            s += v as f64;
            n += 1;
        }
    }
    (s / n.max(1) as f64, n)
}

#[test]
fn cta_densities_are_those_of_a_contrast_cardiac_ct() {
    let ph = generate(&PhantomParams { seed: 4, preset: Preset::Severe, ..Default::default() }).unwrap();
    let img = &ph.image;
    assert_eq!(img.dims, [128, 128, 128]);
    assert_eq!(img.spacing(), [1.25, 1.25, 1.25]);
    assert!(img.data.iter().all(|v| v.fract() == 0.0 && (-1024.0..=3071.0).contains(v)));
    let f = ph.info.root_frame;
    let r = &ph.info.root;
    // blood pool on the root axis above the valve
    let (blood, n) = mean_where(img, |p| {
        let q = f.to_local(p);
        (q[0] * q[0] + q[1] * q[1]).sqrt() < 0.5 * r.r_stj && q[2] > r.z_stj && q[2] < r.z_stj + 10.0
    });
    assert!(n > 20 && (280.0..=520.0).contains(&blood), "aortic blood {blood} HU over {n} voxels");
    // calcification: the truth voxels are bright
    let mut ca = Vec::new();
    for (i, &t) in ph.truth.data.iter().enumerate() {
        if t != 0 {
            ca.push(img.data[i] as f64);
        }
    }
    assert!(!ca.is_empty());
    let mean_ca = ca.iter().sum::<f64>() / ca.len() as f64;
    assert!(mean_ca > blood + 150.0, "calcium {mean_ca} HU vs blood {blood}");
    // lungs and air far out are dark
    let darkest = img.data.iter().cloned().fold(f32::INFINITY, f32::min);
    assert!(darkest < -700.0, "no lung in the field of view (min {darkest} HU)");
}

#[test]
fn same_params_give_identical_phantoms_whatever_the_thread_count() {
    let p = small(9, Preset::Moderate);
    let a = generate(&p).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let b: Phantom = pool.install(|| generate(&p).unwrap());
    assert_eq!(a.image.data, b.image.data);
    assert_eq!(a.heart, b.heart);
    assert_eq!(a.truth.data, b.truth.data);
    assert_eq!(a.truth_fine.data, b.truth_fine.data);
    assert_eq!(a.truth_surface, b.truth_surface);
    assert_eq!(serde_json::to_string(&a.info).unwrap(), serde_json::to_string(&b.info).unwrap());
    let c = generate(&small(10, Preset::Moderate)).unwrap();
    assert_ne!(a.image.data, c.image.data);
}

#[test]
fn artefact_flags_change_the_image_but_not_the_truth() {
    let base = small(2, Preset::Severe);
    let a = generate(&base).unwrap();
    let b = generate(&PhantomParams { streaks: true, motion: true, ..base.clone() }).unwrap();
    assert_eq!(a.truth.data, b.truth.data);
    let diff = a.image.data.iter().zip(&b.image.data).filter(|(x, y)| x != y).count();
    assert!(diff > 1000, "{diff} voxels changed");
}

#[test]
fn written_files_read_back_and_are_byte_identical_on_rewrite() {
    let ph = generate(&small(5, Preset::Default)).unwrap();
    let d1 = tempfile::tempdir().unwrap();
    let d2 = tempfile::tempdir().unwrap();
    let w1 = ph.write(d1.path(), true).unwrap();
    let again = generate(&small(5, Preset::Default)).unwrap();
    let w2 = again.write(d2.path(), false).unwrap();
    let names: Vec<String> = w1.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    for f in [
        files::IMAGE,
        files::HEART_INP,
        files::HEART_VTU,
        files::TRUTH,
        files::TRUTH_FINE,
        files::TRUTH_SURFACE,
        files::INFO,
    ] {
        assert!(names.iter().any(|n| n == f), "{f} not written: {names:?}");
    }
    assert!(names.iter().filter(|n| n.ends_with(".png")).count() >= 3);
    for p in &w2 {
        let name = p.file_name().unwrap();
        assert_eq!(
            std::fs::read(p).unwrap(),
            std::fs::read(d1.path().join(name)).unwrap(),
            "{name:?} differs between runs"
        );
    }
    let img = read_nifti(&d1.path().join(files::IMAGE)).unwrap();
    assert_eq!(img.volume.dims, ph.image.dims);
    assert_eq!(img.volume.data, ph.image.data);
    let fine = read_nifti(&d1.path().join(files::TRUTH_FINE)).unwrap();
    assert_eq!(fine.volume.dims, ph.truth_fine.dims);
    for r in 0..3 {
        for c in 0..4 {
            assert!((fine.volume.affine().0[r][c] - ph.truth_fine.affine().0[r][c]).abs() < 1e-4);
        }
    }
    let inp = calcmesh_io::inp::read_inp(&d1.path().join(files::HEART_INP)).unwrap();
    assert_eq!(inp.num_cells(), ph.heart.num_cells());
    assert_eq!(inp.cell_ids, ph.heart.cell_ids);
    for name in ["AORTA", "LEAFLET1", "LEAFLET2", "LEAFLET3", "LV"] {
        assert_eq!(
            inp.element_set(name).map(|s| s.members.len()),
            ph.heart.element_set(name).map(|s| s.members.len()),
            "{name}"
        );
    }
    let vtu = calcmesh_io::vtu::read_vtu(&d1.path().join(files::HEART_VTU)).unwrap();
    assert_eq!(vtu.num_cells(), ph.heart.num_cells());
    vtu.validate().unwrap();
    let stl = calcmesh_io::surface_io::read_stl(&d1.path().join(files::TRUTH_SURFACE)).unwrap();
    assert_eq!(stl.num_triangles(), ph.truth_surface.num_triangles());
    assert!(topology::check_surface(&stl).closed);
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(d1.path().join(files::INFO)).unwrap()).unwrap();
    assert_eq!(json["params"]["seed"], 5);
    assert!(json["derived"]["annulus_diameter"].as_f64().unwrap() > 18.0);
}

#[test]
fn an_empty_target_still_writes_every_file() {
    let ph = generate(&small(1, Preset::None)).unwrap();
    assert_eq!(ph.truth_surface.num_triangles(), 0);
    let d = tempfile::tempdir().unwrap();
    let w = ph.write(d.path(), false).unwrap();
    assert_eq!(w.len(), 7);
}

#[test]
fn a_stent_adds_bright_struts_far_from_the_valve_and_leaves_the_truth() {
    let base = PhantomParams { seed: 3, preset: Preset::Moderate, ..Default::default() };
    let a = generate(&base).unwrap();
    let b = generate(&PhantomParams { stent: true, ..base.clone() }).unwrap();
    assert_eq!(a.truth.data, b.truth.data);
    assert_eq!(a.heart, b.heart);
    let stent = b.info.imaging.stent.clone().expect("the info records the stent");
    assert!(a.info.imaging.stent.is_none());
    // the voxels the struts brightened: several, by hundreds of HU, and none near the annulus
    let annulus = b.info.root_frame.origin;
    let mut bright = 0;
    for (n, (x, y)) in a.image.data.iter().zip(&b.image.data).enumerate() {
        if y - x > 200.0 {
            bright += 1;
            let w = b.image.voxel_to_world(b.image.ijk(n).map(|v| v as f64));
            let d = (0..3).map(|k| (w[k] - annulus[k]).powi(2)).sum::<f64>().sqrt();
            assert!(d > 10.0, "a strut voxel {d:.1} mm from the annulus ({stent:?})");
        }
    }
    assert!(bright >= 20, "{bright} voxels brightened by the stent {stent:?}");
}

#[test]
fn the_blood_density_can_be_set_and_moves_the_lumen() {
    let base = small(6, Preset::None);
    let a = generate(&PhantomParams { blood_hu: Some(250.0), ..base.clone() }).unwrap();
    let b = generate(&PhantomParams { blood_hu: Some(550.0), ..base.clone() }).unwrap();
    assert_eq!(a.info.densities.blood, 250.0);
    assert_eq!(b.info.densities.blood, 550.0);
    let sum = |img: &Volume<f32>| img.data.iter().map(|&v| v as f64).sum::<f64>();
    assert!(sum(&b.image) - sum(&a.image) > 1e5, "the lumen did not brighten");
    let bad = PhantomParams { blood_hu: Some(5000.0), ..base };
    let e = generate(&bad).unwrap_err().to_string();
    assert!(e.contains("blood_hu"), "{e}");
}
