//! The commands that run one stage on files: `segment`, `postprocess`, `phantom`.

use crate::job::check_output;
use crate::mesh_cmd::{self, checked_config};
use anyhow::Result;
use std::path::PathBuf;

/// Arguments of `calcmesh segment`.
#[derive(Clone, Debug, clap::Args)]
pub struct SegmentArgs {
    /// CTA image in HU: NIfTI/NRRD/MetaImage, or a DICOM series (its folder or DICOMDIR;
    /// not with --method unet).
    #[arg(long)]
    pub image: PathBuf,
    /// With a DICOM folder: the SeriesInstanceUID to read (default: the CT series with the
    /// most slices).
    #[arg(long, value_name = "UID")]
    pub series: Option<String>,
    /// Heart mesh in the image's world frame (finds the aortic lumen).
    #[arg(long)]
    pub heart: PathBuf,
    /// Output mask (.nii or .nii.gz).
    #[arg(long)]
    pub out: PathBuf,
    /// `threshold` (adaptive to the luminal attenuation) or `unet` (the 3-D U-Net; needs a
    /// build with `--features unet`). Default: the configuration's `[segment] method`,
    /// else `threshold`.
    #[arg(long)]
    pub method: Option<String>,
    /// U-Net model (.safetensors; see calcmesh-unet's model format). Default: the built-in
    /// model trained on phantoms (demo and tests only, not for patients).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Configuration file, as for `run`: its `[segment]` table (method, model, threshold
    /// parameters) and `[mesh.parts]` are used, the rest is checked and ignored.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Arguments of `calcmesh postprocess`.
#[derive(Clone, Debug, clap::Args)]
pub struct PostprocessArgs {
    /// Image-resolution calcification mask.
    #[arg(long)]
    pub seg: PathBuf,
    /// Heart mesh in the image's world frame.
    #[arg(long)]
    pub heart: PathBuf,
    /// Output mask on the 3x grid (.nii or .nii.gz).
    #[arg(long)]
    pub out: PathBuf,
    /// Configuration file, as for `run`: its `[postprocess]` parameters and
    /// `[mesh.parts]` are used, the rest is checked and ignored.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Arguments of `calcmesh phantom`.
#[derive(Clone, Debug, clap::Args)]
pub struct PhantomArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of every random draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Calcification: none, mild, moderate, severe, default.
    #[arg(long, default_value = "default")]
    pub preset: calcmesh_phantom::Preset,
    /// Image voxels along each axis: `N`, or `NX,NY,NZ` (a clinical CTA: 512,512,400).
    #[arg(long, default_value = "128", value_parser = parse_triple::<usize>)]
    pub size: Triple<usize>,
    /// Voxel spacing, mm: `S`, or `SX,SY,SZ` (a clinical CTA: 0.4,0.4,0.5).
    #[arg(long, default_value = "1.25", value_parser = parse_triple::<f64>)]
    pub spacing: Triple<f64>,
    /// Leaflet opening, 0 (closed) to 1 (partly open).
    #[arg(long, default_value_t = 0.0)]
    pub open: f64,
    /// Streak artefacts from dense calcium.
    #[arg(long)]
    pub streaks: bool,
    /// Motion blur.
    #[arg(long)]
    pub motion: bool,
    /// A coronary stent: bright metal struts (not calcium) starting 10–24 mm along one
    /// coronary.
    #[arg(long)]
    pub stent: bool,
    /// Contrast: the aortic blood's density at the annulus, HU (default: drawn in 300–500).
    #[arg(long, value_name = "HU")]
    pub blood_hu: Option<f64>,
    /// Also write preview PNGs (slices with the truth outlined, 3-D render of the mesh).
    #[arg(long)]
    pub preview: bool,
    /// Defects of real-world meshes written into heart.inp/.vtu (the image stays the clean
    /// heart's): comma-separated `cut[:MM]`, `commissure[:COLUMNS]`, `wedges[:N]`,
    /// `corner[:JACOBIAN]`, `lps`, `inverted[:N]`, or `all` (every class, default amounts);
    /// see docs/phantom.md.
    #[arg(long, value_name = "LIST", value_parser = parse_heart_defects)]
    pub heart_defects: Option<HeartDefects>,
    /// Approximate element count of the heart mesh (default 8016; e.g. 100000).
    #[arg(long, value_name = "N")]
    pub heart_elements: Option<usize>,
}

/// One value per axis, or one for all three (`--size`, `--spacing`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Triple<T> {
    /// The same on every axis.
    One(T),
    /// x, y, z.
    Each([T; 3]),
}

/// `N` or `NX,NY,NZ`.
fn parse_triple<T: std::str::FromStr + Copy>(s: &str) -> Result<Triple<T>, String> {
    let parse = |x: &str| x.trim().parse::<T>().map_err(|_| format!("`{x}` is not a number"));
    let parts: Vec<&str> = s.split(',').collect();
    match parts[..] {
        [one] => Ok(Triple::One(parse(one)?)),
        [x, y, z] => Ok(Triple::Each([parse(x)?, parse(y)?, parse(z)?])),
        _ => Err(format!("`{s}`: give one value, or three separated by commas (x,y,z)")),
    }
}

/// The value of `--heart-defects`: one list (a newtype, so that clap takes the whole
/// comma-separated value as one argument rather than a repeated flag).
#[derive(Clone, Debug)]
pub struct HeartDefects(pub Vec<calcmesh_phantom::defects::HeartDefect>);

/// `--heart-defects`: the list of [`calcmesh_phantom::defects::HeartDefect::parse_list`].
fn parse_heart_defects(s: &str) -> Result<HeartDefects, String> {
    calcmesh_phantom::defects::HeartDefect::parse_list(s).map(HeartDefects)
}

/// `calcmesh segment`: y0 of a CTA, written as a NIfTI mask.
pub fn segment(a: SegmentArgs, max_memory: Option<&str>) -> Result<()> {
    let SegmentArgs { image, series, heart, out, method, model, config } = a;
    check_output(
        &out,
        &[
            ("image", Some(&image)),
            ("heart mesh", Some(&heart)),
            ("configuration", config.as_deref()),
            ("model", model.as_deref()),
        ],
    )?;
    let cfg = checked_config(config.as_deref(), None, max_memory)?;
    let limits = mesh_cmd::read_limits(&cfg.limits, None)?;
    let method = method.unwrap_or_else(|| match cfg.segment.method {
        mesh_cmd::SegmentMethod::Threshold => "threshold".into(),
        mesh_cmd::SegmentMethod::Unet => "unet".into(),
    });
    let model = model.or(cfg.segment.model.clone());
    if method == "unet" {
        anyhow::ensure!(
            !calcmesh_dicom::is_dicom_input(&image),
            "--method unet reads an image file: convert the DICOM series (e.g. dcm2niix), or use `run` with [segment] \
             method = \"unet\", which reads series"
        );
        crate::unet_gate::segment_file(&image, &heart, model.as_deref(), &out)?;
        return Ok(());
    }
    anyhow::ensure!(method == "threshold", "--method {method}: use `threshold` (default) or `unet`");
    anyhow::ensure!(model.is_none(), "--model is for --method unet; the threshold segmenter has no model");
    // checked here too: Config::validate skips it when the file names the U-Net
    anyhow::Context::context(cfg.segment.threshold.validate(), "[segment]")?;
    let img = crate::image_input::read(&image, series.as_deref(), &limits)?.image;
    crate::run_cmd::warn_image(&img, "image");
    let heart_mesh = calcmesh_io::mesh_io::read_mesh_with(&heart, &limits)?;
    let seg = calcmesh_pipeline::segment::threshold(&img.volume, &heart_mesh, &cfg.mesh.parts, &cfg.segment.threshold)?;
    calcmesh_io::nifti::write_nifti(&out, &seg.y0, calcmesh_io::nifti::NiftiKind::Label)?;
    println!(
        "{}: {} calcified voxels (threshold {:.0} HU, lumen {:.0} ± {:.0} HU)",
        out.display(),
        seg.report.voxels,
        seg.report.threshold_hu,
        seg.report.lumen_mean_hu,
        seg.report.lumen_sd_hu
    );
    Ok(())
}

/// `calcmesh postprocess`: y0 → y_ca2 on the 3× grid, written as a NIfTI mask.
pub fn postprocess(a: PostprocessArgs, max_memory: Option<&str>) -> Result<()> {
    let PostprocessArgs { seg, heart, out, config } = a;
    check_output(
        &out,
        &[("segmentation", Some(&seg)), ("heart mesh", Some(&heart)), ("configuration", config.as_deref())],
    )?;
    let cfg = checked_config(config.as_deref(), None, max_memory)?;
    let limits = mesh_cmd::read_limits(&cfg.limits, None)?;
    // checked here too: Config::validate skips it when the file disables the stage
    anyhow::Context::context(cfg.postprocess.params.validate(), "[postprocess]")?;
    let y0 = calcmesh_io::image::read_image_with(&seg, &limits)?;
    crate::run_cmd::warn_image(&y0, "segmentation");
    let y0 = y0.volume.map(|v| (v >= 0.5) as u8);
    let heart_mesh = calcmesh_io::mesh_io::read_mesh_with(&heart, &limits)?;
    let post = calcmesh_pipeline::postprocess::postprocess(&y0, &heart_mesh, &cfg.mesh.parts, &cfg.postprocess.params)?;
    calcmesh_io::nifti::write_nifti(&out, &post.y_ca2, calcmesh_io::nifti::NiftiKind::Label)?;
    println!(
        "{}: {} voxels on the 3x grid ({} in)",
        out.display(),
        post.y_ca2.data.iter().filter(|&&v| v != 0).count(),
        post.report.input_voxels
    );
    Ok(())
}

/// `calcmesh phantom`: a synthetic aortic root written to a folder.
pub fn phantom(a: PhantomArgs, quiet: bool) -> Result<()> {
    let PhantomArgs {
        out,
        seed,
        preset,
        size,
        spacing,
        open,
        streaks,
        motion,
        stent,
        blood_hu,
        preview,
        heart_defects,
        heart_elements,
    } = a;
    let (size, dims) = match size {
        Triple::One(n) => (n, None),
        Triple::Each(d) => (d[0], Some(d)),
    };
    let (spacing, spacings) = match spacing {
        Triple::One(s) => (s, None),
        Triple::Each(s) => (s[0], Some(s)),
    };
    let params = calcmesh_phantom::PhantomParams {
        seed,
        preset,
        size,
        spacing,
        dims,
        spacings,
        open_fraction: open,
        streaks,
        motion,
        stent,
        blood_hu,
        heart_elements,
        heart_defects: heart_defects.map(|d| d.0).unwrap_or_default(),
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let stages = crate::progress::Stages::new(&["generate", "write"], quiet);
    stages.start("generate");
    let p = calcmesh_phantom::generate(&params)?;
    stages.start("write");
    let files = p.write(&out, preview)?;
    drop(stages);
    if !quiet {
        println!("phantom written in {:.2} s:", t.elapsed().as_secs_f64());
        for f in files {
            println!("  {}", f.display());
        }
    }
    Ok(())
}
