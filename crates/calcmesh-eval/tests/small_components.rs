//! Where the small calcification components go: an ignored diagnosis that prints, per
//! phantom, every y_ca2 component outside the tissue and what each stage made of it. Run
//! with `cargo test -p calcmesh-eval --release --test small_components -- --ignored
//! --nocapture`.

use calcmesh_eval::eval_mesh::calcify_case;
use calcmesh_mesh::isosurface::grid_isosurface;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::voxelize::voxelize_surface;
use calcmesh_phantom::{generate_model, PhantomParams, Preset};
use calcmesh_pipeline::background::{background, NodeRole};
use calcmesh_pipeline::calcify::Mask;
use calcmesh_pipeline::config::Config;
use calcmesh_pipeline::dmtet::{boundary_probe, sample_sdf};
use calcmesh_pipeline::dmtet_opt::dmtet_opt;
use calcmesh_pipeline::mesh_stage::{prepare_segmentation, MeshParams};
use calcmesh_pipeline::morphology::label_components;

/// Per case (`CALCMESH_EVAL_CASES` = `preset:seed,...`, default the cohort's worst): every
/// y_ca2 component outside the tissue, what the background saw in it, and where the HD95
/// comes from; `CALCMESH_EVAL_CONFIG` names a configuration file whose `[mesh]` table is
/// used (as `eval-quality --config`). Prints; asserts nothing beyond the pipeline running.
#[test]
#[ignore = "diagnosis; prints numbers (release: seconds per case)"]
fn small_component_diagnosis() {
    let cases =
        std::env::var("CALCMESH_EVAL_CASES").unwrap_or_else(|_| "severe:6,mild:0,mild:4,mild:16,mild:24".into());
    let mut mp = match std::env::var("CALCMESH_EVAL_CONFIG") {
        Ok(path) => {
            let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
            Config::parse(&text).unwrap_or_else(|e| panic!("{path}: {e}")).mesh
        }
        Err(_) => MeshParams::default(),
    };
    mp.resample_factor = 1;
    for case in cases.split(',') {
        let (p, s) = case.split_once(':').unwrap();
        let preset = match p {
            "mild" => Preset::Mild,
            "moderate" => Preset::Moderate,
            "severe" => Preset::Severe,
            _ => Preset::Default,
        };
        let seed: u64 = s.parse().unwrap();
        let ph = generate_model(&PhantomParams { seed, preset, ..Default::default() }).unwrap();
        let t0 = std::time::Instant::now();
        let out = calcify_case(Mask::U8(&ph.truth_fine), &ph.heart, &mp).unwrap();
        let out_report = out.report.mesh.clone().unwrap();
        let secs = t0.elapsed().as_secs_f64();
        let m = &out_report.metrics;
        println!(
            "== {p}-{seed}: {secs:.2} s success {} dice {:?} hd95 {:?} cd {:?} retained {:?} lost {} (+{} small) {:?}",
            m.success,
            m.dice,
            m.hd95_mm,
            m.cd_mm,
            m.volume_retained,
            m.lost_components,
            m.lost_small_components,
            m.failure
        );
        let roles = mp.parts.classify(&ph.heart).unwrap();
        let y = prepare_segmentation(&ph.truth_fine, &ph.heart, 10.0 * 1.25 + 3.0 * 1.25, 1).unwrap();
        let h = y.spacing()[0];
        let bg = background(&ph.heart, &roles, 1.25, h, Some(&y), &mp.background).unwrap();
        let dm = dmtet_opt(&bg, &y, &mp.dmtet, &mp.opt).unwrap();
        let count = |k: &str| bg.report.counts.get(k).copied();
        println!(
            "   background: {:?} small-component nodes, {:?} refinement nodes in all, {:?} interior nodes",
            count("small_component_points"),
            count("refine_points"),
            count("interior_nodes")
        );
        let tissue = voxelize_surface(&bg.heart_surface, y.dims, *y.affine());
        let mut y_out = y.clone();
        for (v, &t) in y_out.data.iter_mut().zip(&tissue.data) {
            if t != 0 {
                *v = 0;
            }
        }
        let hb = TriangleBvh::new(&bg.heart_surface);
        let raw = sample_sdf(&bg, &y);
        let probe = boundary_probe(&bg, &y, mp.dmtet.probe_voxels);
        let kept = voxelize_surface(&out.calc_surface, y.dims, *y.affine());
        let lab = label_components(&y_out);
        for c in 0..lab.count() {
            let vox: Vec<usize> = (0..y.len()).filter(|&i| lab.labels[i] == c as u32 + 1).collect();
            let pts: Vec<[f64; 3]> = vox
                .iter()
                .map(|&i| {
                    let q = y.ijk(i);
                    y.voxel_to_world([q[0] as f64, q[1] as f64, q[2] as f64])
                })
                .collect();
            let centre = [0, 1, 2].map(|a| pts.iter().map(|p| p[a]).sum::<f64>() / pts.len() as f64);
            let thick = pts.iter().map(|&p| hb.distance(p)).fold(0.0f64, f64::max);
            let covered = vox.iter().filter(|&&i| kept.data[i] != 0).count();
            let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for p in &pts {
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a] - h);
                    hi[a] = hi[a].max(p[a] + h);
                }
            }
            let (mut ni, mut ni_in, mut nh, mut nh_in) = (0, 0, 0, 0);
            for (k, p) in bg.nodes.iter().enumerate() {
                if !(0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]) {
                    continue;
                }
                match bg.roles[k] {
                    NodeRole::Interior => {
                        ni += 1;
                        ni_in += (raw[k] > 0.0) as usize;
                    }
                    NodeRole::HeartBoundary => {
                        nh += 1;
                        nh_in += (probe[k] > 0.5) as usize;
                    }
                    _ => {}
                }
            }
            let dm_hits = dm
                .components
                .iter()
                .filter(|s| s.surface.vertices.iter().any(|p| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a])))
                .count();
            println!(
                "   y_out comp {c}: {} vox at ({:.1}, {:.1}, {:.1}), max dist from tissue {thick:.2} mm, {covered} covered by mesh; \
                 box: interior {ni} ({ni_in} inside), heart {nh} ({nh_in} probe > ½); DMTet comps in box {dm_hits}",
                vox.len(),
                centre[0],
                centre[1],
                centre[2]
            );
        }
        // where the HD95 comes from: samples of either surface far from the other
        let target = grid_isosurface(&y_out, 0.5);
        if !out.calc_surface.triangles.is_empty() && !target.triangles.is_empty() {
            let (bc, bt) = (TriangleBvh::new(&out.calc_surface), TriangleBvh::new(&target));
            let far = |s: &calcmesh_mesh::TriSurface, other: &TriangleBvh| {
                let mut v: Vec<(f64, [f64; 3])> = s
                    .triangles
                    .iter()
                    .map(|t| {
                        let c = [0, 1, 2].map(|a| t.iter().map(|&i| s.vertices[i as usize][a]).sum::<f64>() / 3.0);
                        (other.distance(c), c)
                    })
                    .collect();
                v.sort_by(|a, b| b.0.total_cmp(&a.0));
                let n_far = v.iter().filter(|x| x.0 > 2.0).count();
                (n_far, v.len(), v.first().copied())
            };
            println!(
                "   mesh→target: far (> 2 mm) {:?}; target→mesh: far {:?}",
                far(&out.calc_surface, &bt),
                far(&target, &bc)
            );
        }
    }
}
