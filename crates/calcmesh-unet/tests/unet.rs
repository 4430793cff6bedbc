//! Integration tests of the U-Net crate on tiny images (16³–24³) so that they stay fast.

use burn::prelude::*;
use calcmesh_mesh::{Affine, Volume};
use calcmesh_unet::data::Case;
use calcmesh_unet::loss::{self, LossKind, Target};
use calcmesh_unet::safetensors::{SafeTensors, TensorF32};
use calcmesh_unet::train::{self, TrainConfig, Trainer};
use calcmesh_unet::weights::{self, ModelInfo};
use calcmesh_unet::{cpu_device, infer, InferOptions, UNetConfig};
use std::collections::BTreeMap;

fn tiny_config(base: usize, crop: usize) -> UNetConfig {
    UNetConfig { base, crop, dropout: 0.0, ..UNetConfig::default() }
}

fn random_input(dims: [usize; 3], seed: u64, device: &Device) -> Tensor<5> {
    let n = dims[0] * dims[1] * dims[2];
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let v: Vec<f32> = (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 33) as f32) / (1u64 << 31) as f32
        })
        .collect();
    Tensor::<5>::from_data(TensorData::new(v, [1, 1, dims[2], dims[1], dims[0]]), device)
}

fn to_vec(t: Tensor<5>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
}

/// A synthetic "CTA": 300 HU blood, −100 HU fat slab, 900–1300 HU spheres (the label).
fn blob_case(seed: u64, n: usize) -> Case {
    let aff = Affine::scaling([1.25; 3]);
    let centres: Vec<[f64; 3]> = (0..2)
        .map(|k| {
            let f = |a: u64| 4.0 + ((seed * 7 + a * 13 + k * 29) % (n as u64 - 8)) as f64;
            [f(1), f(2), f(3)]
        })
        .collect();
    let inside = |i: usize, j: usize, k: usize| {
        centres.iter().any(|c| {
            let d = (i as f64 - c[0]).powi(2) + (j as f64 - c[1]).powi(2) + (k as f64 - c[2]).powi(2);
            d <= 4.5
        })
    };
    let label = Volume::from_fn([n; 3], aff, |i, j, k| inside(i, j, k) as u8);
    let image = Volume::from_fn([n; 3], aff, |i, j, k| {
        let noise = (((i * 31 + j * 17 + k * 7 + seed as usize * 3) % 23) as f32 - 11.0) * 4.0;
        let base = if j < 3 { -100.0 } else { 300.0 };
        if inside(i, j, k) {
            1000.0 + noise
        } else {
            base + noise
        }
    });
    Case::new(format!("blob{seed}"), image, label, None).unwrap()
}

#[test]
fn forward_output_has_input_shape_and_probabilities() {
    let device = cpu_device();
    for levels in [2, 3] {
        let cfg = UNetConfig { levels, ..tiny_config(2, 16) };
        let model = cfg.init(&device);
        let x = random_input([16, 20, 24], 1, &device);
        let y = model.forward_prob(x);
        assert_eq!(y.dims(), [1, 1, 24, 20, 16]);
        let v = to_vec(y);
        assert!(v.iter().all(|p| (0.0..=1.0).contains(p) && p.is_finite()));
    }
}

/// A DiceCE trainer of a base-4 U-Net on four 16³ blob cases (lr 1e−2, batch 2, no
/// augmentation) and its one fixed batch of crops: the set-up of the tiny training tests.
fn tiny_trainer() -> (Trainer, Vec<calcmesh_unet::data::Crop>) {
    let cases: Vec<Case> = (0..4).map(|s| blob_case(s, 16)).collect();
    let cfg = TrainConfig {
        model: tiny_config(4, 16),
        loss: LossKind::dice_ce(),
        lr: 1e-2,
        epochs: 1,
        steps_per_epoch: 1,
        batch: 2,
        fg_fraction: 1.0,
        augment: calcmesh_unet::augment::AugmentConfig::none(),
        seed: 1,
    };
    let tr = Trainer::new(cfg, &cpu_device()).unwrap();
    let crops = tr.sample_crops(&cases, 1, 0);
    (tr, crops)
}

#[test]
fn training_on_tiny_images_lowers_the_loss() {
    let (mut tr, crops) = tiny_trainer();
    let (before, _) = tr.evaluate(&crops);
    let mut losses = Vec::new();
    for _ in 0..30 {
        losses.push(tr.train_step(&crops));
    }
    let (after, _) = tr.evaluate(&crops);
    assert!(after < 0.85 * before, "loss {before:.4} -> {after:.4} (steps: {losses:?})");
    assert!(losses.windows(2).filter(|w| w[1] < w[0]).count() >= 25, "mostly falling: {losses:?}");
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let device = cpu_device();
    device.seed(7);
    let cfg = tiny_config(3, 16);
    let model = weights::canonical(cfg.init(&device), &device);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    weights::save_model(&path, &model, &ModelInfo::new(cfg.clone())).unwrap();
    assert!(weights::sidecar_path(&path).is_file());
    let (back, info) = weights::load_model(&path, None, &device).unwrap();
    assert_eq!(info.config, cfg);
    let x = random_input([16, 16, 16], 3, &device);
    assert_eq!(to_vec(model.forward(x.clone())), to_vec(back.forward(x.clone())));
    // without the sidecar the safetensors metadata carries the config
    std::fs::remove_file(weights::sidecar_path(&path)).unwrap();
    let (back2, info2) = weights::load_model(&path, None, &device).unwrap();
    assert_eq!(info2.config, cfg);
    assert_eq!(to_vec(model.forward(x.clone())), to_vec(back2.forward(x)));
    // the bytes are deterministic
    let again = dir.path().join("m2.safetensors");
    weights::save_model(&again, &back, &ModelInfo::new(cfg)).unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), std::fs::read(&again).unwrap());
}

/// Reverses the spatial axes of a 5-D kernel the way a PyTorch model trained on
/// nibabel-order arrays stores it.
fn to_ijk(t: &TensorF32) -> TensorF32 {
    if t.shape.len() != 5 {
        return t.clone();
    }
    let (a, b, d0, d1, d2) = (t.shape[0], t.shape[1], t.shape[2], t.shape[3], t.shape[4]);
    let mut out = vec![0.0; t.data.len()];
    let blk = d0 * d1 * d2;
    for ab in 0..a * b {
        for x in 0..d0 {
            for y in 0..d1 {
                for z in 0..d2 {
                    out[ab * blk + (z * d1 + y) * d0 + x] = t.data[ab * blk + (x * d1 + y) * d2 + z];
                }
            }
        }
    }
    TensorF32 { shape: vec![a, b, d2, d1, d0], data: out }
}

#[test]
fn pytorch_state_dict_in_safetensors_loads() {
    let device = cpu_device();
    device.seed(11);
    let cfg = tiny_config(2, 16);
    let model = weights::canonical(cfg.init(&device), &device);
    let dict = weights::state_dict(&model);
    assert!(
        dict.contains_key("enc.0.norm1.weight") && dict.contains_key("up.1.weight") && dict.contains_key("head.bias")
    );
    // A PyTorch export: DataParallel prefix, nibabel (i, j, k) kernels, no calcmesh metadata,
    // InstanceNorm3d without affine parameters (the fresh init's are 1 and 0 anyway).
    let mut torch: BTreeMap<String, TensorF32> = BTreeMap::new();
    for (k, v) in &dict {
        if k.contains(".norm") {
            continue;
        }
        torch.insert(format!("module.{k}"), to_ijk(v));
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("torch.safetensors");
    std::fs::write(&path, SafeTensors { tensors: torch.clone(), metadata: BTreeMap::new() }.to_bytes()).unwrap();
    let (back, info) = weights::load_model(&path, None, &device).unwrap();
    assert_eq!((info.config.base, info.config.levels), (2, 3));
    assert_eq!(info.layout, weights::Layout::Ijk);
    let x = random_input([16, 16, 16], 5, &device);
    let (a, b) = (to_vec(model.forward(x.clone())), to_vec(back.forward(x)));
    let worst = a.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "max difference {worst}");

    // a wrong shape is named
    let mut bad = torch.clone();
    bad.insert("module.head.weight".into(), TensorF32 { shape: vec![1, 3, 1, 1, 1], data: vec![0.0; 3] });
    std::fs::write(&path, SafeTensors { tensors: bad, metadata: BTreeMap::new() }.to_bytes()).unwrap();
    let e = weights::load_model(&path, None, &device).unwrap_err().to_string();
    assert!(e.contains("head.weight") && e.contains("shape"), "{e}");
    // running statistics are refused
    let mut bad = torch;
    bad.insert("module.enc.0.norm1.running_mean".into(), TensorF32 { shape: vec![2], data: vec![0.0; 2] });
    std::fs::write(&path, SafeTensors { tensors: bad, metadata: BTreeMap::new() }.to_bytes()).unwrap();
    let e = weights::load_model(&path, None, &device).unwrap_err().to_string();
    assert!(e.contains("running"), "{e}");
}

#[test]
fn sliding_window_equals_a_direct_pass_when_the_image_fits_one_crop() {
    let device = cpu_device();
    device.seed(3);
    let cfg = tiny_config(2, 16);
    let model = cfg.init(&device);
    let case = blob_case(2, 16);
    let one_pass = InferOptions { mirror_axes: 0, ..InferOptions::default() };
    let p = infer::predict(&model, &cfg, &case.image, None, &one_pass, &device).unwrap();
    let x: Vec<f32> = case.image.data.iter().map(|&h| calcmesh_unet::data::normalise(h, cfg.window)).collect();
    let direct = to_vec(model.forward_prob(Tensor::<5>::from_data(TensorData::new(x, [1, 1, 16, 16, 16]), &device)));
    let worst = p.data.iter().zip(&direct).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst < 1e-6, "max difference {worst}");

    // a bigger image is covered by overlapping windows; a region restricts the output
    let big = blob_case(3, 24);
    let p =
        infer::predict(&model, &cfg, &big.image, Some(([2, 2, 2], [22, 20, 24])), &InferOptions::default(), &device)
            .unwrap();
    assert!(p.data.iter().all(|v| (0.0..=1.0).contains(v)));
    assert_eq!(p.get(0, 0, 0), 0.0, "outside the region");
    assert!(p.get(10, 10, 10) > 0.0);
}

/// `v` with voxel axis `a` reversed.
fn mirrored(v: &calcmesh_mesh::Volume<f32>, a: usize) -> calcmesh_mesh::Volume<f32> {
    let d = v.dims;
    calcmesh_mesh::Volume::from_fn(d, *v.affine(), |x, y, z| {
        let mut q = [x, y, z];
        q[a] = d[a] - 1 - q[a];
        v.get(q[0], q[1], q[2])
    })
}

#[test]
fn mirrored_inference_is_mirror_equivariant_and_keeps_to_its_region() {
    let device = cpu_device();
    device.seed(5);
    let cfg = tiny_config(2, 16);
    let model = cfg.init(&device);
    let case = blob_case(4, 16);
    let tta = InferOptions::default();
    assert_eq!(tta.mirror_axes, 0b011, "the default mirrors axes i and j");
    let p = infer::predict(&model, &cfg, &case.image, None, &tta, &device).unwrap();
    // averaged over the mirrorings of i and j, the probability of the image mirrored along
    // i (or j) is the probability mirrored back: each pass meets its mirror image
    for a in [0, 1] {
        let q = infer::predict(&model, &cfg, &mirrored(&case.image, a), None, &tta, &device).unwrap();
        let back = mirrored(&q, a);
        let worst = p.data.iter().zip(&back.data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "axis {a}: mirrored inference differs by {worst}");
    }
    // a single pass is not (an untrained network is no more symmetric than its weights),
    // so the test above can fail
    let one_pass = InferOptions { mirror_axes: 0, ..InferOptions::default() };
    let p1 = infer::predict(&model, &cfg, &case.image, None, &one_pass, &device).unwrap();
    let q1 = mirrored(&infer::predict(&model, &cfg, &mirrored(&case.image, 0), None, &one_pass, &device).unwrap(), 0);
    let asym = p1.data.iter().zip(&q1.data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(asym > 1e-4, "one pass is already mirror-symmetric ({asym}): the test proves nothing");
    // it is the mean of the four passes, each mirrored back
    let pass = |img: &calcmesh_mesh::Volume<f32>| infer::predict(&model, &cfg, img, None, &one_pass, &device).unwrap();
    let i = &case.image;
    let four = [
        pass(i),
        mirrored(&pass(&mirrored(i, 0)), 0),
        mirrored(&pass(&mirrored(i, 1)), 1),
        mirrored(&mirrored(&pass(&mirrored(&mirrored(i, 0), 1)), 1), 0),
    ];
    for (k, &v) in p.data.iter().enumerate() {
        let mean = four.iter().map(|q| q.data[k]).sum::<f32>() / 4.0;
        assert!((v - mean).abs() < 1e-6, "voxel {k}: {v} against the mean of the passes {mean}");
    }
    // in a region: zero outside, and inside what the region cut out gives (its extents
    // are multiples of the network's, so no window reaches past it)
    let (lo, hi) = ([2, 0, 3], [14, 16, 11]);
    let r = infer::predict(&model, &cfg, &case.image, Some((lo, hi)), &tta, &device).unwrap();
    let cut = infer::predict(&model, &cfg, &case.image.crop(lo, hi), None, &tta, &device).unwrap();
    for (k, &v) in r.data.iter().enumerate() {
        let [i, j, l] = r.ijk(k);
        if (0..3).all(|a| [i, j, l][a] >= lo[a] && [i, j, l][a] < hi[a]) {
            assert_eq!(v, cut.get(i - lo[0], j - lo[1], l - lo[2]), "voxel {:?}", [i, j, l]);
        } else {
            assert_eq!(v, 0.0, "voxel {:?} outside the region", [i, j, l]);
        }
    }
    // a region narrower than a window (9 voxels along i: windows of 12 read 3 past it, to
    // i = 14 in the single pass, from i = 0 in the mirrored ones): mirroring the image
    // about the region's centre (i -> 14 - i, which maps voxels 0 to 14 onto each other)
    // mirrors the result, since each mirrored pass reads the mirror image of what the
    // single pass reads past the region
    let region = Some(([3, 0, 0], [12, 16, 16]));
    let r = infer::predict(&model, &cfg, &case.image, region, &tta, &device).unwrap();
    let about = calcmesh_mesh::Volume::from_fn(case.image.dims, *case.image.affine(), |x, y, z| {
        case.image.get_checked(14 - x as i64, y as i64, z as i64).unwrap_or(-1000.0)
    });
    let ra = infer::predict(&model, &cfg, &about, region, &tta, &device).unwrap();
    let mut worst = 0.0f32;
    for z in 0..16 {
        for y in 0..16 {
            for x in 3..12 {
                worst = worst.max((r.get(x, y, z) - ra.get(14 - x, y, z)).abs());
            }
        }
    }
    assert!(worst < 1e-5, "mirrored about the region's centre, the result differs by {worst}");
    // an empty region and unknown mirror bits are refused
    let e = infer::predict(&model, &cfg, &case.image, Some(([16, 0, 0], [20, 4, 4])), &tta, &device).unwrap_err();
    assert!(e.to_string().contains("holds no voxel"), "{e}");
    let bad = InferOptions { mirror_axes: 0b1000, ..InferOptions::default() };
    let e = infer::predict(&model, &cfg, &case.image, None, &bad, &device).unwrap_err();
    assert!(e.to_string().contains("mirror_axes"), "{e}");
}

fn target(y: Vec<f32>, dims: [usize; 5]) -> Target {
    let device = cpu_device();
    let fg = vec![y.iter().sum::<f32>() as f64];
    let voxels = y.len();
    Target { y: Tensor::<5>::from_data(TensorData::new(y, dims), &device), fg_counts: fg, voxels, sdf: None }
}

fn logits(p: &[f64], dims: [usize; 5]) -> Tensor<5> {
    let z: Vec<f32> = p.iter().map(|&p| (p / (1.0 - p)).ln() as f32).collect();
    Tensor::<5>::from_data(TensorData::new(z, dims), &cpu_device())
}

#[test]
fn gdl_and_dice_ce_match_hand_computed_values() {
    let dims = [1, 1, 1, 2, 2];
    let y = vec![1.0, 0.0, 0.0, 0.0];
    let p = [0.8, 0.3, 0.1, 0.2];
    let t = target(y.clone(), dims);
    // GDL with ε₀ = ε₁ = 0: w1 = 1, w0 = 1/9
    let (w0, w1) = (1.0 / 9.0, 1.0);
    let num = w0 * (0.7 + 0.9 + 0.8) + w1 * 0.8;
    let den = w0 * (3.0 + 2.6) + w1 * (1.0 + 1.4);
    let want = 1.0 - 2.0 * num / den;
    let got =
        loss::loss(&LossKind::Gdl { eps0: 0.0, eps1: 0.0 }, logits(&p, dims), &t, 0.0).into_scalar::<f32>() as f64;
    assert!((got - want).abs() < 1e-5, "GDL {got} vs {want}");
    // the paper's ε: w1 = 1/101², background 3 − 100 < 1 is clamped to 1
    let (w0, w1) = (1.0, 1.0 / (101.0f64 * 101.0));
    let num = w0 * (0.7 + 0.9 + 0.8) + w1 * 0.8;
    let den = w0 * (3.0 + 2.6) + w1 * (1.0 + 1.4);
    let want = 1.0 - 2.0 * num / den;
    let got = loss::loss(&LossKind::gdl(), logits(&p, dims), &t, 0.0).into_scalar::<f32>() as f64;
    assert!((got - want).abs() < 1e-5, "GDL(paper ε) {got} vs {want}");
    // DiceCE, λ = 1, ε = 1
    let dice = 1.0 - 2.0 * 0.8 / (1.0 + 1.4 + 1.0);
    let bce = -(0.8f64.ln() + 0.7f64.ln() + 0.9f64.ln() + 0.8f64.ln()) / 4.0;
    let got = loss::loss(&LossKind::dice_ce(), logits(&p, dims), &t, 0.0).into_scalar::<f32>() as f64;
    assert!((got - (dice + bce)).abs() < 1e-5, "DiceCE {got} vs {}", dice + bce);
    // a perfect, confident prediction has GDL ≈ 0; an empty target predicted empty too
    let sure = [0.999999, 1e-6, 1e-6, 1e-6];
    let got = loss::loss(&LossKind::gdl(), logits(&sure, dims), &t, 0.0).into_scalar::<f32>();
    assert!(got.abs() < 1e-4, "{got}");
    let empty = target(vec![0.0; 4], dims);
    let none = [1e-6; 4];
    let got = loss::loss(&LossKind::gdl(), logits(&none, dims), &empty, 0.0).into_scalar::<f32>();
    assert!(got.abs() < 1e-4, "{got}");
    let fp = [0.9, 1e-6, 1e-6, 1e-6];
    let worse = loss::loss(&LossKind::gdl(), logits(&fp, dims), &empty, 0.0).into_scalar::<f32>();
    assert!(worse > got + 1e-3, "a false positive on an empty target costs: {worse} vs {got}");
}

#[test]
fn boundary_term_follows_the_lambda_schedule() {
    let dims = [1, 1, 1, 2, 2];
    let y = vec![1.0, 0.0, 0.0, 0.0];
    let mut t = target(y.clone(), dims);
    let sdf = calcmesh_unet::sdf::clipped_sdf(&[1, 0, 0, 0], [2, 2, 1], 3.0);
    t.sdf = Some(Tensor::<5>::from_data(TensorData::new(sdf.clone(), dims), &cpu_device()));
    let p = [0.8, 0.3, 0.1, 0.2];
    let kind = LossKind::GdlBoundary { eps0: 0.0, eps1: 0.0, lambda_max: 2.0, ramp: [0.25, 0.5] };
    let gdl =
        loss::loss(&LossKind::Gdl { eps0: 0.0, eps1: 0.0 }, logits(&p, dims), &t, 0.0).into_scalar::<f32>() as f64;
    let at = |frac: f64| loss::loss(&kind, logits(&p, dims), &t, frac).into_scalar::<f32>() as f64;
    assert!((at(0.1) - gdl).abs() < 1e-6);
    let term: f64 = sdf.iter().zip(p).map(|(s, p)| -(*s as f64) * p).sum::<f64>() / 4.0;
    assert!((at(0.9) - (gdl + 2.0 * term)).abs() < 1e-5, "{} vs {}", at(0.9), gdl + 2.0 * term);
    assert!((at(0.375) - (gdl + 1.0 * term)).abs() < 1e-5);
}

#[test]
fn fit_writes_curve_and_checkpoint_and_resumes() {
    let device = cpu_device();
    let cases: Vec<Case> = (0..3).map(|s| blob_case(s, 16)).collect();
    let cfg = TrainConfig {
        model: tiny_config(2, 16),
        loss: LossKind::gdl(),
        lr: 1e-3,
        epochs: 2,
        steps_per_epoch: 2,
        batch: 1,
        seed: 5,
        ..TrainConfig::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    let mut tr = Trainer::new(cfg.clone(), &device).unwrap();
    let mut events = 0;
    let s = train::fit(&mut tr, &cases[..2], &cases[2..], &out, &mut |_| events += 1).unwrap();
    assert_eq!((s.epochs, s.steps), (2, 4));
    assert_eq!(events, 1 + 4 + 2);
    let csv = std::fs::read_to_string(train::companion(&out, "loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.lines().nth(1).unwrap().starts_with("1,2,"));
    assert!(std::fs::read(train::companion(&out, "loss.png")).unwrap().starts_with(b"\x89PNG"));
    assert!(out.is_file() && weights::sidecar_path(&out).is_file());
    // resume to 3 epochs: history and step counter continue
    let mut tr2 = Trainer::resume(&out, Some(3), &device).unwrap();
    assert_eq!((tr2.epoch, tr2.steps, tr2.history.len()), (2, 4, 2));
    let s = train::fit(&mut tr2, &cases[..2], &cases[2..], &out, &mut |_| {}).unwrap();
    assert_eq!((s.epochs, s.steps), (3, 6));
    let csv = std::fs::read_to_string(train::companion(&out, "loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4);
    // the resumed trainer's weights equal what was checkpointed after epoch 2, so its first
    // epoch-3 step equals an uninterrupted run's (same seeds): compare with a fresh 3-epoch run
    let out_b = dir.path().join("b.safetensors");
    let mut tr3 = Trainer::new(TrainConfig { epochs: 3, ..cfg }, &device).unwrap();
    train::fit(&mut tr3, &cases[..2], &cases[2..], &out_b, &mut |_| {}).unwrap();
    let a = weights::state_dict(&tr2.inference_model());
    let b = weights::state_dict(&tr3.inference_model());
    let worst = a
        .iter()
        .map(|(k, t)| t.data.iter().zip(&b[k].data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max))
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "resumed and uninterrupted runs differ by {worst}");
}

#[test]
fn shipped_model_finds_phantom_calcium_and_nothing_on_an_empty_phantom() {
    use calcmesh_phantom::{generate, PhantomParams, Preset};
    let seg = calcmesh_unet::Segmenter::load(&calcmesh_unet::shipped_model_path()).unwrap();
    assert_eq!((seg.info.config.base, seg.info.config.levels), (8, 3));
    for (preset, seed) in [(Preset::Severe, 300_003u64), (Preset::None, 300_000)] {
        let p = generate(&PhantomParams { seed, preset, size: 96, ..Default::default() }).unwrap();
        let y = seg.segment_heart(&p.image, &p.heart).unwrap();
        let pred = y.data.iter().filter(|&&v| v != 0).count();
        let truth = p.truth.data.iter().filter(|&&v| v != 0).count();
        let inter = y.data.iter().zip(&p.truth.data).filter(|(&a, &b)| a != 0 && b != 0).count();
        if truth == 0 {
            assert!(pred <= 5, "{preset}: {pred} false-positive voxels");
        } else {
            let dice = 2.0 * inter as f64 / (pred + truth) as f64;
            assert!(dice > 0.5, "{preset}: Dice {dice:.3} (pred {pred}, truth {truth})");
        }
    }
}

#[test]
fn a_finer_scan_is_segmented_on_the_model_grid_and_mapped_back() {
    use calcmesh_phantom::{generate, PhantomParams, Preset};
    let seg = calcmesh_unet::Segmenter::load(&calcmesh_unet::shipped_model_path()).unwrap();
    // a 0.625 mm scan: twice the model's resolution, where the network alone sees calcium
    // twice as large as it was trained on
    let p = generate(&PhantomParams {
        seed: 300_003,
        preset: Preset::Severe,
        size: 160,
        spacing: 0.625,
        ..Default::default()
    })
    .unwrap();
    let y = seg.segment_heart(&p.image, &p.heart).unwrap();
    assert_eq!((y.dims, y.affine()), (p.image.dims, p.image.affine()));
    let pred = y.data.iter().filter(|&&v| v != 0).count();
    let truth = p.truth.data.iter().filter(|&&v| v != 0).count();
    let inter = y.data.iter().zip(&p.truth.data).filter(|(&a, &b)| a != 0 && b != 0).count();
    let dice = 2.0 * inter as f64 / (pred + truth) as f64;
    assert!(dice > 0.5, "Dice {dice:.3} (pred {pred}, truth {truth})");
    // and better than the network run at the scan's own spacing (0.745 against 0.685 with
    // one pass of the model shipped on 2026-12-25)
    let (lo0, hi0) = calcmesh_unet::data::mesh_box(&p.heart);
    let native =
        seg.segment(&p.image, Some(p.image.index_box(lo0, hi0, calcmesh_unet::data::HEART_MARGIN_MM))).unwrap();
    let np = native.data.iter().filter(|&&v| v != 0).count();
    let ni = native.data.iter().zip(&p.truth.data).filter(|(&a, &b)| a != 0 && b != 0).count();
    let native_dice = 2.0 * ni as f64 / (np + truth) as f64;
    assert!(dice > native_dice, "resampled Dice {dice:.3}, at the scan's spacing {native_dice:.3}");
    // nothing outside the heart's region
    let (a, b) = p.image.index_box(lo0, hi0, calcmesh_unet::data::HEART_MARGIN_MM);
    for (n, &v) in y.data.iter().enumerate() {
        let v3 = y.ijk(n);
        if v != 0 {
            assert!((0..3).all(|k| v3[k] >= a[k] && v3[k] < b[k]), "calcium at {v3:?} outside the region");
        }
    }
}

// ---- GDL + chamfer (issue 7, the paper's L_Gch)

/// Values of a smooth "ball" `sigmoid((r − |x − c|)/s)` on a grid (x fastest).
fn soft_ball(dims: [usize; 3], c: [f64; 3], r: f64, s: f64) -> Vec<f32> {
    let mut v = Vec::new();
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let d = ((x as f64 - c[0]).powi(2) + (y as f64 - c[1]).powi(2) + (z as f64 - c[2]).powi(2)).sqrt();
                v.push((1.0 / (1.0 + (-(r - d) / s).exp())) as f32);
            }
        }
    }
    v
}

fn label_of(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&p| (p >= 0.5) as u8 as f32).collect()
}

#[test]
fn chamfer_of_a_label_against_itself_is_zero() {
    use calcmesh_unet::chamfer::{chamfer, chamfer_value};
    let dims = [8, 8, 8];
    let y = label_of(&soft_ball(dims, [3.6, 4.1, 3.8], 2.3, 0.5));
    assert!(y.iter().any(|&v| v > 0.0));
    let t = target(y.clone(), [1, 1, 8, 8, 8]);
    assert_eq!(chamfer_value(&y, &y, dims), Some(0.0));
    let p = Tensor::<5>::from_data(TensorData::new(y.clone(), [1, 1, 8, 8, 8]), &cpu_device());
    let c = chamfer(p, &t).into_scalar::<f32>();
    assert!(c.abs() < 1e-7, "{c}");
    // and a shifted ball is at a positive distance
    let q = label_of(&soft_ball(dims, [4.6, 4.1, 3.8], 2.3, 0.5));
    assert!(chamfer_value(&q, &y, dims).unwrap() > 0.1);
}

#[test]
fn chamfer_is_zero_when_either_surface_is_empty() {
    use calcmesh_unet::chamfer::{chamfer, chamfer_value};
    let dims = [6, 6, 6];
    let ball = soft_ball(dims, [2.4, 2.6, 2.3], 1.7, 0.6);
    let empty = vec![0.0f32; 216];
    let tensor = |v: &[f32]| Tensor::<5>::from_data(TensorData::new(v.to_vec(), [1, 1, 6, 6, 6]), &cpu_device());
    // empty target, non-empty prediction / empty prediction, non-empty target
    assert_eq!(chamfer(tensor(&ball), &target(empty.clone(), [1, 1, 6, 6, 6])).into_scalar::<f32>(), 0.0);
    let low: Vec<f32> = ball.iter().map(|p| p * 0.4).collect();
    assert_eq!(chamfer(tensor(&low), &target(label_of(&ball), [1, 1, 6, 6, 6])).into_scalar::<f32>(), 0.0);
    assert_eq!(chamfer_value(&ball, &empty, dims), None);
    // the loss is then GDL alone, and GDL still charges the false positives
    let kind = LossKind::GdlChamfer { eps0: -100.0, eps1: 100.0, lambda_max: 0.1, ramp: [-1.0, 0.0] };
    let z = |v: &[f32]| {
        let l: Vec<f32> =
            v.iter().map(|&p| (p.clamp(1e-6, 1.0 - 1e-6) / (1.0 - p.clamp(1e-6, 1.0 - 1e-6))).ln()).collect();
        Tensor::<5>::from_data(TensorData::new(l, [1, 1, 6, 6, 6]), &cpu_device())
    };
    let t0 = target(empty, [1, 1, 6, 6, 6]);
    let with = loss::loss(&kind, z(&ball), &t0, 1.0).into_scalar::<f32>();
    let plain = loss::loss(&LossKind::gdl(), z(&ball), &t0, 1.0).into_scalar::<f32>();
    assert!((with - plain).abs() < 1e-7 && plain > 1e-3, "{with} vs {plain}");
}

#[test]
fn chamfer_gradient_matches_central_finite_differences() {
    use calcmesh_unet::chamfer::{chamfer, chamfer_value};
    let dims = [6, 6, 6];
    // generic centres (no mirror symmetry of the grid values, which would make nearest
    // neighbours tie exactly)
    let p = soft_ball(dims, [2.37, 2.61, 2.23], 1.7, 0.6);
    let y = label_of(&soft_ball(dims, [2.71, 2.29, 2.53], 1.3, 0.5));
    let ad = cpu_device().autodiff();
    let pt = Tensor::<5>::from_data(TensorData::new(p.clone(), [1, 1, 6, 6, 6]), &ad).require_grad();
    let t_ad = Target {
        y: Tensor::<5>::from_data(TensorData::new(y.clone(), [1, 1, 6, 6, 6]), &ad),
        ..target(y.clone(), [1, 1, 6, 6, 6])
    };
    let c = chamfer(pt.clone(), &t_ad);
    let value = c.clone().into_scalar::<f32>() as f64;
    let c0 = chamfer_value(&p, &y, dims).unwrap();
    assert!((value - c0).abs() < 1e-4 * c0.max(1.0), "tensor {value} vs CPU {c0}");
    let g = to_vec(pt.grad(&c.backward()).expect("gradient of p"));
    let (mut checked, mut nonzero, mut kinks) = (0, 0, 0);
    // one-sided differences (f(p ± h) − f(p)) / ±h at step h; their gap is h·f'' where f is
    // smooth and does not shrink with h at a kink (a nearest-neighbour switch right at p)
    let one_sided = |i: usize, h: f32| {
        let (mut up, mut down) = (p.clone(), p.clone());
        up[i] += h;
        down[i] -= h;
        let (cu, cd) = (chamfer_value(&up, &y, dims).unwrap(), chamfer_value(&down, &y, dims).unwrap());
        let central = (cu - cd) / (up[i] as f64 - down[i] as f64);
        (central, (cu - c0) / (up[i] - p[i]) as f64 - (c0 - cd) / (p[i] - down[i]) as f64)
    };
    for i in 0..p.len() {
        if (p[i] - 0.5).abs() < 1e-3 {
            continue; // the perturbation would change which edges cross
        }
        let (_, gap_big) = one_sided(i, 1e-4);
        let (fd, gap) = one_sided(i, 1e-5);
        if gap.abs() > 1e-3 * (1.0 + fd.abs()) && gap.abs() > 0.5 * gap_big.abs() {
            kinks += 1; // not differentiable here
            continue;
        }
        let an = g[i] as f64;
        assert!((fd - an).abs() <= 1e-3 + 1e-3 * fd.abs(), "voxel {i} (p = {}): autodiff {an} vs FD {fd}", p[i]);
        checked += 1;
        if fd.abs() > 1e-3 {
            nonzero += 1;
        }
    }
    assert!(kinks <= 2, "{kinks} voxels at a nearest-neighbour switch");
    assert!(checked > 150 && nonzero >= 20, "{checked} voxels checked, {nonzero} with a gradient");
}

#[test]
fn training_with_gdl_chamfer_lowers_the_loss() {
    use calcmesh_unet::chamfer::chamfer_value;
    let (mut tr, crops) = tiny_trainer();
    // as the paper's schedule (λ = 0 first): a region loss first, so that the predicted
    // surface exists near the target; then GDL + chamfer with λ = λ_max = 0.1 (the ramp
    // lies before t = 0)
    for _ in 0..15 {
        tr.train_step(&crops);
    }
    tr.config.lr = 3e-3;
    tr.config.loss = LossKind::GdlChamfer { eps0: -100.0, eps1: 100.0, lambda_max: 0.1, ramp: [-1.0, 0.0] };
    let device = cpu_device();
    let surface_distance = |tr: &Trainer| {
        let m = tr.inference_model();
        let (x, _) = train::batch_tensors(&crops, 16, false, &device);
        let p = to_vec(m.forward_prob(x));
        let v = 16 * 16 * 16;
        (0..crops.len())
            .filter_map(|s| {
                let y: Vec<f32> = crops[s].y.iter().map(|&l| l as f32).collect();
                chamfer_value(&p[s * v..(s + 1) * v], &y, [16; 3])
            })
            .sum::<f64>()
    };
    let (before, _) = tr.evaluate(&crops);
    let d_before = surface_distance(&tr);
    let mut losses = Vec::new();
    for _ in 0..25 {
        losses.push(tr.train_step(&crops));
    }
    let (after, _) = tr.evaluate(&crops);
    let d_after = surface_distance(&tr);
    assert!(losses.iter().all(|l| l.is_finite()), "{losses:?}");
    // GDL moves slowly on these crops (ε₁ = 100); the chamfer term falls several-fold
    assert!(after < before - 0.03, "loss {before:.4} -> {after:.4} (steps: {losses:?})");
    assert!(d_after < 0.5 * d_before, "chamfer distance {d_before:.3} -> {d_after:.3}");
}

/// Cost of one training step, GDL vs GDL + chamfer (λ on), at the same crop:
/// `cargo test -p calcmesh-unet --test unet -- --ignored --nocapture bench_chamfer`.
#[test]
#[ignore]
fn bench_chamfer_step_cost() {
    let device = cpu_device();
    let crop: usize = std::env::var("CROP").ok().and_then(|v| v.parse().ok()).unwrap_or(32);
    let cases: Vec<Case> = (0..2).map(|s| blob_case(s, crop)).collect();
    for kind in
        [LossKind::gdl(), LossKind::GdlChamfer { eps0: -100.0, eps1: 100.0, lambda_max: 0.1, ramp: [-1.0, 0.0] }]
    {
        let cfg = TrainConfig {
            model: UNetConfig { base: 8, crop, dropout: 0.0, ..UNetConfig::default() },
            loss: kind.clone(),
            batch: 1,
            seed: 2,
            ..TrainConfig::default()
        };
        let mut tr = Trainer::new(cfg, &device).unwrap();
        let crops = tr.sample_crops(&cases, 1, 0);
        tr.train_step(&crops); // warm-up
        let n = 5;
        let t = std::time::Instant::now();
        for _ in 0..n {
            tr.train_step(&crops);
        }
        println!("{kind:?}: {:.3} s per step at crop {crop}³, base 8", t.elapsed().as_secs_f64() / n as f64);
        let (x, _) = train::batch_tensors(&crops, crop, false, &device);
        let p = to_vec(tr.inference_model().forward_prob(x));
        let e = calcmesh_unet::chamfer::crossing_edges(&p, [crop; 3], 0.5);
        println!("  predicted surface points of the model after these steps: {}", e.len());
    }
    // the chamfer term alone (forward + backward) on a worst-case prediction: p = ½ ± noise
    // everywhere, so about half of the 7·crop³ edges cross
    let (_, target) = train::batch_tensors(
        &[blob_case(0, crop)]
            .iter()
            .map(|c| {
                let mut r = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
                calcmesh_unet::data::make_crop(
                    c,
                    c.fixed_centre(),
                    crop,
                    [-200.0, 1500.0],
                    &calcmesh_unet::augment::AugmentConfig::none(),
                    &mut r,
                )
            })
            .collect::<Vec<_>>(),
        crop,
        false,
        &device,
    );
    let noisy: Vec<f32> = random_input([crop; 3], 9, &device)
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
        .iter()
        .map(|v| 0.4 + 0.2 * v)
        .collect();
    let ad = device.clone().autodiff();
    let t = std::time::Instant::now();
    let pt = Tensor::<5>::from_data(TensorData::new(noisy.clone(), [1, 1, crop, crop, crop]), &ad).require_grad();
    let tg = Target { y: Tensor::<5>::from_data(target.y.clone().into_data(), &ad), ..target.clone() };
    let c = calcmesh_unet::chamfer::chamfer(pt.clone(), &tg);
    let _ = pt.grad(&c.backward());
    println!(
        "chamfer term alone, worst case ({} predicted points): {:.3} s forward + backward at crop {crop}³",
        calcmesh_unet::chamfer::crossing_edges(&noisy, [crop; 3], 0.5).len(),
        t.elapsed().as_secs_f64()
    );
}

#[test]
fn the_embedded_model_is_the_shipped_file() {
    let a = calcmesh_unet::Segmenter::shipped().unwrap();
    let b = calcmesh_unet::Segmenter::load(&calcmesh_unet::shipped_model_path()).unwrap();
    assert_eq!(a.info, b.info, "the file's metadata equals its sidecar JSON");
    assert_eq!(weights::state_dict(&a.model), weights::state_dict(&b.model));
}
