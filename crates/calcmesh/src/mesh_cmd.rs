//! The configuration shared by `calcmesh run`, `mesh` and `demo` (one TOML file with a
//! table per stage), the stage flags that override it, and `calcmesh mesh`'s own
//! arguments.
//!
//! Precedence: built-in defaults < the `--config` file < command-line flags. The
//! effective configuration is written next to the outputs as `config.toml`; passing it
//! back with `--config` reruns the same case.
//!
//! ```toml
//! [segment]            # how y0 is made (run/demo; not used by `mesh`)
//! method = "threshold" # or "unet" (needs a build with `--features unet`)
//! # model = "m.safetensors" # unet only: the model (default: the built-in phantom model)
//! k_sd = 3.5           # ... every field of segment::ThresholdParams
//!
//! [postprocess]        # PostProcessCa2Seg (Alg. 2)
//! enabled = true       # --postprocess / --no-postprocess
//! min_island_mm3 = 2.0 # ... every field of postprocess::PostprocessParams
//!
//! [mesh]               # the meshing core: mesh_stage::MeshParams
//! resample_factor = 3  # only used without post-processing
//! [mesh.background]
//! offset_voxels = 10.0 # --offset-voxels
//! [mesh.opt]
//! enabled = true       # --opt / --no-opt
//! [mesh.remesh]
//! enabled = true       # --remesh / --no-remesh
//! ```
//!
//! Unknown keys anywhere in the file are refused with their full path (`mesh.backgroud`),
//! so a typo never silently runs the defaults.

use anyhow::{Context, Result};
use calcmesh_pipeline::mesh_stage::{MeshParams, MeshStageError};
use calcmesh_pipeline::postprocess::PostprocessParams;
use calcmesh_pipeline::segment::ThresholdParams;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The configuration file (`calcmesh.toml`): one table per stage.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// `[segment]`: the segmenter (run and demo).
    pub segment: SegmentConfig,
    /// `[postprocess]`: PostProcessCa2Seg.
    pub postprocess: PostprocessConfig,
    /// `[mesh]`: the meshing core.
    pub mesh: MeshParams,
    /// `[limits]`: the memory budget of every read.
    pub limits: LimitsConfig,
}

/// `[limits]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LimitsConfig {
    /// The memory budget of each file read (`"4 GiB"`, `"512 MiB"`, `"8G"`, or bytes):
    /// what a header claims and what decompression produces are checked against it
    /// before they are allocated. `--max-memory` overrides it. Default 4 GiB.
    pub max_memory: String,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        LimitsConfig { max_memory: "4 GiB".into() }
    }
}

/// Parses a size: a number of bytes, or a number with a unit `K`, `M`, `G`, `T` (powers
/// of 1024; `KiB`, `MB`, `GiB`, ... are the same), e.g. `"4 GiB"`, `"512M"`, `"2.5G"`.
pub fn parse_size(text: &str) -> Result<u64> {
    let t = text.trim();
    let split = t.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(t.len());
    let (num, unit) = (t[..split].trim(), t[split..].trim());
    let value: f64 = num.parse().map_err(|_| anyhow::anyhow!("{text:?} is not a size (e.g. \"4 GiB\", \"512M\")"))?;
    let scale: u64 = match unit.to_ascii_uppercase().trim_end_matches('B').trim_end_matches('I') {
        "" => 1,
        "K" => 1 << 10,
        "M" => 1 << 20,
        "G" => 1 << 30,
        "T" => 1 << 40,
        _ => anyhow::bail!("{text:?}: unknown unit {unit:?} (use K, M, G or T)"),
    };
    let bytes = value * scale as f64;
    anyhow::ensure!(
        bytes.is_finite() && bytes >= calcmesh_io::limits::MIN_MAX_BYTES as f64 && bytes <= (1u64 << 50) as f64,
        "{text:?}: a memory budget must be between 1 MiB and 1 PiB"
    );
    Ok(bytes as u64)
}

impl LimitsConfig {
    /// The budget, with `flag` (`--max-memory`) over the file's value.
    pub fn limits(&self, flag: Option<&str>) -> Result<calcmesh_io::limits::Limits> {
        let (text, what) = match flag {
            Some(f) => (f, "--max-memory"),
            None => (self.max_memory.as_str(), "[limits] max_memory"),
        };
        Ok(calcmesh_io::limits::Limits::with_max_bytes(parse_size(text).with_context(|| what.to_string())?))
    }
}

/// Which segmenter makes y0.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SegmentMethod {
    /// The adaptive threshold relative to the luminal attenuation (default).
    #[default]
    Threshold,
    /// The 3D U-Net (cargo feature `unet` of the CLI).
    Unet,
}

/// `[segment]`: the method and the threshold segmenter's parameters (flattened into the
/// same table).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SegmentConfig {
    /// `threshold` or `unet`.
    pub method: SegmentMethod,
    /// The U-Net model file for `method = "unet"` (relative paths: to the working
    /// directory); `None`: the built-in phantom model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<PathBuf>,
    /// Parameters of the threshold segmenter.
    #[serde(flatten)]
    pub threshold: ThresholdParams,
}

/// `[postprocess]`: whether it runs and its parameters (flattened into the same table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PostprocessConfig {
    /// Run PostProcessCa2Seg on an image-resolution segmentation. Default true.
    pub enabled: bool,
    /// Its parameters.
    #[serde(flatten)]
    pub params: PostprocessParams,
}

impl Default for PostprocessConfig {
    fn default() -> Self {
        PostprocessConfig { enabled: true, params: PostprocessParams::default() }
    }
}

impl Config {
    /// Reads a TOML configuration; a missing path gives the defaults. Unknown keys at any
    /// depth are an error naming them.
    pub fn load(path: Option<&Path>) -> Result<Config> {
        let Some(path) = path else { return Ok(Config::default()) };
        // a configuration is small: 1 MiB is far more than any has
        let bytes = calcmesh_io::limits::read_file(path, &calcmesh_io::limits::Limits::with_max_bytes(1 << 20))?;
        let text = String::from_utf8(bytes).map_err(|_| anyhow::anyhow!("{}: not UTF-8 text", path.display()))?;
        Config::parse(&text).with_context(|| format!("{}: not a valid calcmesh configuration", path.display()))
    }

    /// Parses a TOML configuration (see [`Config::load`]).
    pub fn parse(text: &str) -> Result<Config> {
        let raw: toml::Value = toml::from_str(text)?;
        let mut cfg: Config = toml::from_str(text)?;
        let effective = toml::Value::try_from(&cfg).context("serialising the configuration")?;
        let mut unknown = Vec::new();
        unknown_keys(&raw, &effective, "", &mut unknown);
        if !unknown.is_empty() {
            anyhow::bail!(
                "unknown key{} {}; `calcmesh run --help` lists the tables, and config.toml in any output folder \
                 shows every key with its value",
                if unknown.len() > 1 { "s" } else { "" },
                unknown.join(", ")
            );
        }
        // files written before [mesh.improve] existed have its keys under
        // [mesh.tetrahedralize] (read there, so not unknown): they move to where they are now
        cfg.mesh.tetrahedralize.move_legacy_keys(&mut cfg.mesh.improve).context("[mesh.tetrahedralize]")?;
        Ok(cfg)
    }

    /// Checks every parameter of the stages this configuration runs (the threshold
    /// segmenter's only with `method = "threshold"`, post-processing only when enabled),
    /// so a bad value is refused before any work and before any output is written. The
    /// error names the table and the key.
    pub fn validate(&self) -> Result<()> {
        if self.segment.method == SegmentMethod::Threshold {
            self.segment.threshold.validate().context("[segment]")?;
        }
        if self.postprocess.enabled {
            self.postprocess.params.validate().context("[postprocess]")?;
        }
        self.mesh.validate().context("[mesh]")?;
        parse_size(&self.limits.max_memory).context("[limits] max_memory")?;
        Ok(())
    }

    /// The effective configuration as TOML, with a header saying what it is.
    pub fn to_toml(&self, command: &str) -> Result<String> {
        let body = toml::to_string_pretty(self).context("serialising the configuration")?;
        Ok(format!(
            "# calcmesh effective configuration, written by `calcmesh {command}`\n\
             # (built-in defaults < --config file < command-line flags).\n\
             # Rerun the same case with `--config config.toml`. When post-processing runs, the\n\
             # mesher takes y_ca2 on its own grid and mesh.resample_factor is not used.\n\n{body}"
        ))
    }
}

/// Keys of `raw` that `effective` (the parsed configuration serialised back) lacks.
fn unknown_keys(raw: &toml::Value, effective: &toml::Value, prefix: &str, out: &mut Vec<String>) {
    match (raw, effective) {
        (toml::Value::Table(r), toml::Value::Table(e)) => {
            for (k, v) in r {
                let path = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                match e.get(k) {
                    Some(ev) => unknown_keys(v, ev, &path, out),
                    None => out.push(format!("`{path}`")),
                }
            }
        }
        (toml::Value::Array(r), toml::Value::Array(e)) if r.len() == e.len() => {
            for (i, (a, b)) in r.iter().zip(e).enumerate() {
                unknown_keys(a, b, &format!("{prefix}[{i}]"), out);
            }
        }
        _ => {}
    }
}

/// Flags of `run`, `mesh` and `demo` that override the configuration file.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct StageFlags {
    /// Run DMTetOpt, the DMTet optimisation (sets mesh.opt.enabled).
    #[arg(long, overrides_with = "no_opt")]
    pub opt: bool,
    /// Skip DMTetOpt (plain DMTet).
    #[arg(long, overrides_with = "opt")]
    pub no_opt: bool,
    /// Run ConstrainedRemesh (sets mesh.remesh.enabled).
    #[arg(long, overrides_with = "no_remesh")]
    pub remesh: bool,
    /// Skip ConstrainedRemesh.
    #[arg(long, overrides_with = "remesh")]
    pub no_remesh: bool,
    /// Run PostProcessCa2Seg on an image-resolution segmentation (sets postprocess.enabled).
    #[arg(long, overrides_with = "no_postprocess")]
    pub postprocess: bool,
    /// Skip PostProcessCa2Seg: the segmentation is only resampled 3× (mesh.resample_factor)
    /// before meshing.
    #[arg(long, overrides_with = "postprocess")]
    pub no_postprocess: bool,
    /// Offset distance of the background mesh, in image voxel spacings (paper: 10; sets
    /// mesh.background.offset_voxels).
    #[arg(long, value_name = "VOXELS")]
    pub offset_voxels: Option<f64>,
}

impl StageFlags {
    /// Applies the flags given on the command line over `cfg`.
    pub fn apply(&self, cfg: &mut Config) {
        let pick = |on: bool, off: bool| {
            if on {
                Some(true)
            } else if off {
                Some(false)
            } else {
                None
            }
        };
        if let Some(v) = pick(self.opt, self.no_opt) {
            cfg.mesh.opt.enabled = v;
        }
        if let Some(v) = pick(self.remesh, self.no_remesh) {
            cfg.mesh.remesh.enabled = v;
        }
        if let Some(v) = pick(self.postprocess, self.no_postprocess) {
            cfg.postprocess.enabled = v;
        }
        if let Some(v) = self.offset_voxels {
            cfg.mesh.background.offset_voxels = v;
        }
    }
}

/// Arguments of `calcmesh mesh`.
#[derive(Clone, Debug, clap::Args)]
pub struct MeshArgs {
    /// Calcification segmentation (NIfTI/NRRD/MetaImage; ≥ 0.5 is calcium). By default it is
    /// taken to be at image resolution (y0) and post-processed first; with --fine it is
    /// y_ca2 already (e.g. a y_ca2.nii.gz calcmesh wrote).
    #[arg(long)]
    pub seg: PathBuf,
    /// Heart mesh (.inp, .vtu, .vtk, .msh) in the image's world frame (RAS, mm).
    #[arg(long)]
    pub heart: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// The segmentation is on the fine (3×) grid already — a y_ca2 such as the
    /// y_ca2.nii.gz of an earlier run: no post-processing and no resampling
    /// (mesh.resample_factor 1); offsets are counted in units of 3 fine voxels.
    #[arg(long)]
    pub fine: bool,
    /// Configuration file (TOML; tables [segment], [postprocess], [mesh]).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Overrides of the configuration.
    #[command(flatten)]
    pub flags: StageFlags,
}

/// The stage an error of the meshing core comes from (for the report).
pub fn failed_stage(e: &MeshStageError) -> &'static str {
    match e {
        MeshStageError::Heart(_) | MeshStageError::Parts(_) => "read_inputs",
        MeshStageError::Segmentation(_) | MeshStageError::BadParams(_) => "prepare",
        MeshStageError::Background(_) => "background",
        MeshStageError::Dmtet(_) => "dmtet",
        MeshStageError::Remesh(_) => "remesh",
        MeshStageError::Tetrahedralize(_) => "tetrahedralize",
        MeshStageError::Assemble(_) => "assemble",
        _ => "mesh",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_through_toml() {
        let c = Config::default();
        let text = c.to_toml("run").unwrap();
        assert_eq!(Config::parse(&text).unwrap(), c);
        assert!(text.contains("[postprocess]") && text.contains("[mesh.opt]") && text.contains("[segment]"));
    }

    #[test]
    fn tables_set_nested_and_flattened_fields() {
        let c = Config::parse(
            "[segment]\nmethod = \"threshold\"\nk_sd = 4.0\n[postprocess]\nenabled = false\nmin_island_mm3 = 5.0\n\
             [mesh.background]\noffset_voxels = 8.0\n[mesh.opt]\nenabled = false\n",
        )
        .unwrap();
        assert_eq!(c.segment.threshold.k_sd, 4.0);
        assert!(!c.postprocess.enabled);
        assert_eq!(c.postprocess.params.min_island_mm3, 5.0);
        assert_eq!(c.mesh.background.offset_voxels, 8.0);
        assert!(!c.mesh.opt.enabled, "the file turns the (default-on) optimisation off");
        assert_eq!(c.mesh.dmtet, Config::default().mesh.dmtet, "untouched tables keep their defaults");
    }

    #[test]
    fn an_old_file_with_the_improvement_under_tetrahedralize_gives_the_new_layout() {
        let old = Config::parse(
            "[mesh.tetrahedralize]\nquality_ratio = 1.2\nimprove_passes = 3\npeel_below_deg = 4.0\n\
             peel_max_volume_fraction = 0.02\nnudge_below_deg = 8\nnudge_max_move_fraction = 0.2\nflip_below_deg = 0\n\
             smooth_sweeps = 1\n",
        )
        .unwrap();
        let new = Config::parse(
            "[mesh.tetrahedralize]\nquality_ratio = 1.2\n[mesh.improve]\ninterior_passes = 3\npeel_below_deg = 4.0\n\
             peel_max_volume_fraction = 0.02\nnudge_below_deg = 8.0\nnudge_max_move_fraction = 0.2\nflip_below_deg = 0.0\n\
             smooth_sweeps = 1\n",
        )
        .unwrap();
        assert_eq!(old, new);
        assert_eq!(new.mesh.improve.interior_passes, 3);
        assert_eq!(new.mesh.tetrahedralize.quality_ratio, 1.2);
        old.validate().unwrap();
        // the effective configuration (config.toml) is the new layout, and reads back the same
        let text = old.to_toml("run").unwrap();
        assert_eq!(text, new.to_toml("run").unwrap());
        assert!(text.contains("[mesh.improve]") && text.contains("interior_passes = 3"), "{text}");
        assert!(!text.contains("improve_passes"), "{text}");
        assert_eq!(Config::parse(&text).unwrap(), old);
        // a key given in both places with two values is refused, naming it
        let e = format!(
            "{:#}",
            Config::parse("[mesh.tetrahedralize]\nsmooth_sweeps = 1\n[mesh.improve]\nsmooth_sweeps = 2\n").unwrap_err()
        );
        assert!(e.contains("smooth_sweeps") && e.contains("[mesh.improve]"), "{e}");
        // an out-of-range old key is refused like the new one
        let c = Config::parse("[mesh.tetrahedralize]\nflip_below_deg = 31.0\n").unwrap();
        let e = format!("{:#}", c.validate().unwrap_err());
        assert!(e.contains("[mesh]") && e.contains("flip_below_deg"), "{e}");
    }

    #[test]
    fn unknown_keys_are_named_with_their_path() {
        for (text, needle) in [
            ("[mesh.backgroud]\noffset_voxels = 8.0\n", "`mesh.backgroud`"),
            ("[mesh.background]\noffset_voxel = 8.0\n", "`mesh.background.offset_voxel`"),
            ("[postprocess]\nmin_island = 1.0\n", "`postprocess.min_island`"),
            ("[segment]\nmethod = \"threshold\"\nksd = 1.0\n", "`segment.ksd`"),
            ("[meshing]\n", "meshing"),
        ] {
            let e = format!("{:#}", Config::parse(text).unwrap_err());
            assert!(e.contains(needle), "{text:?}: {e}");
        }
        let e = format!("{:#}", Config::parse("[segment]\nmethod = \"magic\"\n").unwrap_err());
        assert!(e.contains("magic"), "{e}");
    }

    #[test]
    fn sizes_parse_with_binary_units_and_bad_ones_are_named() {
        assert_eq!(parse_size("4 GiB").unwrap(), 4 << 30);
        assert_eq!(parse_size("512M").unwrap(), 512 << 20);
        assert_eq!(parse_size("2.5G").unwrap(), 5 << 29);
        assert_eq!(parse_size("8GB").unwrap(), 8 << 30);
        assert_eq!(parse_size("1048576").unwrap(), 1 << 20);
        for bad in ["lots", "4 XB", "-1G", "0", "NaN"] {
            assert!(parse_size(bad).is_err(), "{bad}");
        }
        let c = Config::parse("[limits]\nmax_memory = \"8 GiB\"\n").unwrap();
        assert_eq!(c.limits.limits(None).unwrap().max_bytes, 8 << 30);
        assert_eq!(c.limits.limits(Some("1G")).unwrap().max_bytes, 1 << 30, "the flag wins");
        let e = format!("{:#}", Config::parse("[limits]\nmax_memory = \"huge\"\n").unwrap().validate().unwrap_err());
        assert!(e.contains("[limits] max_memory") && e.contains("huge"), "{e}");
    }

    #[test]
    fn flags_override_the_file() {
        let mut c = Config::parse("[mesh.opt]\nenabled = true\n[postprocess]\nenabled = true\n").unwrap();
        let f = StageFlags {
            no_opt: true,
            no_postprocess: true,
            remesh: true,
            offset_voxels: Some(7.0),
            ..Default::default()
        };
        f.apply(&mut c);
        assert!(!c.mesh.opt.enabled && !c.postprocess.enabled && c.mesh.remesh.enabled);
        assert_eq!(c.mesh.background.offset_voxels, 7.0);
        // no flag: the file's values stay
        let mut d = Config::parse("[mesh.opt]\nenabled = false\n").unwrap();
        StageFlags::default().apply(&mut d);
        assert!(!d.mesh.opt.enabled);
        // --opt turns it back on
        StageFlags { opt: true, ..Default::default() }.apply(&mut d);
        assert!(d.mesh.opt.enabled);
    }
}
