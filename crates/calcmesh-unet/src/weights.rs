//! The model file format and loading of PyTorch state dicts.
//!
//! # Format
//!
//! A model is two files side by side:
//!
//! * `NAME.safetensors`: the weights as a **PyTorch-style state dict** in safetensors, F32,
//!   keys sorted. Keys are the module paths of [`crate::model::UNet`]:
//!   `enc.{l}.conv{1,2}.{weight,bias}`, `enc.{l}.norm{1,2}.{weight,bias}` (InstanceNorm affine
//!   scale and shift; burn calls them `gamma`/`beta`), `up.{l}.{weight,bias}`,
//!   `dec.{l}.conv…`/`dec.{l}.norm…`, `head.{weight,bias}`. Shapes are PyTorch's:
//!   `Conv3d` `[out, in, kd, kh, kw]`, `ConvTranspose3d` `[in, out, kd, kh, kw]`. The
//!   `__metadata__` holds `calcmesh.model`, the JSON of [`ModelInfo`] again, so the
//!   `.safetensors` file alone is enough.
//! * `NAME.json`: [`ModelInfo`]: `format` (`"calcmesh-unet"`), `version` (1), `config`
//!   ([`UNetConfig`]: `base`, `levels`, `dropout`, `window`, `crop`, `spacing_mm`),
//!   `layout`, and free-form `training` notes (data, steps, time).
//!
//! # Layout (axis order of the kernels)
//!
//! calcmesh feeds the network `[batch, 1, k, j, i]` (the NIfTI voxel order with `i` fastest,
//! i.e. a C array `[nk, nj, ni]`): layout `"kji"`, what calcmesh writes. A network trained in
//! PyTorch on arrays from nibabel or MONAI (`img.get_fdata()` is `[ni, nj, nk]`) has layout
//! `"ijk"`: its kernels' three spatial axes are reversed on import so that the same weights
//! compute the same function on calcmesh's tensors. Layout `"ijk"` is assumed for a
//! safetensors file with neither a `NAME.json` nor calcmesh metadata.
//!
//! # Loading foreign state dicts
//!
//! [`load_model`] accepts a state dict of the same architecture written by PyTorch
//! (`safetensors.torch.save_file(model.state_dict(), ...)`): one common key prefix
//! (`module.`, `model.`, ...) is stripped, `gamma`/`beta` are accepted for `weight`/`bias`,
//! InstanceNorm without affine parameters (`affine=False`, PyTorch's default) loads as scale 1
//! and shift 0, and a conv without bias loads with bias 0. When no config is given, the
//! architecture is read off the shapes (`base` from `enc.0.conv1.weight`, `levels` from the
//! number of `enc.*` blocks) and the window and crop take their defaults. Anything else —
//! a missing or extra tensor, a shape that does not fit, running statistics (InstanceNorm with
//! `track_running_stats=True` behaves differently in eval mode) — is an error that names the
//! tensor.

use crate::model::{UNet, UNetConfig};
use crate::safetensors::{SafeTensors, TensorF32};
use crate::UnetError;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The `format` string of [`ModelInfo`].
pub const FORMAT: &str = "calcmesh-unet";
/// Metadata key of the safetensors header holding the [`ModelInfo`] JSON.
pub const METADATA_KEY: &str = "calcmesh.model";

/// Axis order of the kernels' spatial dimensions; see the module docs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// calcmesh's order `[k, j, i]` (what calcmesh writes).
    #[default]
    Kji,
    /// nibabel/MONAI array order `[i, j, k]` (PyTorch models trained on `get_fdata()` arrays).
    Ijk,
}

/// The JSON description of a model file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelInfo {
    /// Always [`FORMAT`].
    #[serde(default = "default_format")]
    pub format: String,
    /// Format version (1).
    #[serde(default = "default_version")]
    pub version: u32,
    /// Architecture and preprocessing.
    pub config: UNetConfig,
    /// Kernel axis order.
    #[serde(default)]
    pub layout: Layout,
    /// Free-form notes on how the model was trained.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<serde_json::Value>,
}

fn default_format() -> String {
    FORMAT.into()
}
fn default_version() -> u32 {
    1
}

impl ModelInfo {
    /// A description of a calcmesh-trained model with `config`.
    pub fn new(config: UNetConfig) -> ModelInfo {
        ModelInfo { format: FORMAT.into(), version: 1, config, layout: Layout::Kji, training: None }
    }
}

/// The sidecar JSON path of a model file: `NAME.json` beside `NAME.safetensors`.
pub fn sidecar_path(model: &Path) -> PathBuf {
    model.with_extension("json")
}

/// File key of a burn parameter path (`norm*.gamma` → `norm*.weight`, `beta` → `bias`).
fn file_key(path: &[String]) -> String {
    let n = path.len();
    let mut parts: Vec<&str> = path.iter().map(String::as_str).collect();
    if n >= 2 && parts[n - 2].starts_with("norm") {
        parts[n - 1] = match parts[n - 1] {
            "gamma" => "weight",
            "beta" => "bias",
            other => other,
        };
    }
    parts.join(".")
}

struct Collect {
    path: Vec<String>,
    out: BTreeMap<String, TensorF32>,
}

impl ModuleVisitor for Collect {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let shape = t.dims().to_vec();
        let data = t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 data");
        self.out.insert(file_key(&self.path), TensorF32 { shape, data });
    }
}

/// The weights of `model` as a state dict in calcmesh's layout (PyTorch key names).
pub fn state_dict(model: &UNet) -> BTreeMap<String, TensorF32> {
    let mut c = Collect { path: Vec::new(), out: BTreeMap::new() };
    model.visit(&mut c);
    c.out
}

struct Assign<'a> {
    path: Vec<String>,
    dict: &'a BTreeMap<String, TensorF32>,
    device: Device,
    next_id: u64,
    errors: Vec<String>,
    used: Vec<String>,
}

impl ModuleMapper for Assign<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        // Deterministic ids (traversal order) so that optimiser state saved by one process
        // matches the parameters of the next (resume).
        self.next_id += 1;
        let id = ParamId::from(self.next_id);
        let key = file_key(&self.path);
        let current = param.val();
        let shape: Vec<usize> = current.dims().to_vec();
        let value = match self.dict.get(&key) {
            Some(t) if t.shape == shape => {
                self.used.push(key.clone());
                Tensor::<D>::from_data(TensorData::new(t.data.clone(), shape), &self.device)
            }
            Some(t) => {
                self.errors.push(format!("{key}: shape {:?}, the architecture needs {:?}", t.shape, shape));
                current
            }
            None => {
                self.errors.push(format!("{key}: missing"));
                current
            }
        };
        let value = if self.device.is_autodiff() { value.require_grad() } else { value };
        Param::initialized(id, value)
    }
}

/// Builds a network of `config` on `device` from a state dict in calcmesh's layout and key
/// names (as [`state_dict`] returns). Every tensor must be present with the right shape and
/// no extra tensor may be left; the error lists each problem by key.
pub fn from_state_dict(
    config: &UNetConfig,
    dict: &BTreeMap<String, TensorF32>,
    device: &Device,
) -> Result<UNet, String> {
    config.validate()?;
    // Build on the plain device (the random init is thrown away), then assign.
    let plain = device.clone().inner();
    let model = config.init(&plain);
    let mut a =
        Assign { path: Vec::new(), dict, device: device.clone(), next_id: 0, errors: Vec::new(), used: Vec::new() };
    let model = model.map(&mut a);
    let mut errors = a.errors;
    for k in dict.keys() {
        if !a.used.contains(k) {
            errors.push(format!(
                "{k}: not a tensor of this architecture (base {}, levels {})",
                config.base, config.levels
            ));
        }
    }
    if errors.is_empty() {
        Ok(model)
    } else {
        Err(errors.join("; "))
    }
}

/// Gives every parameter of `model` its deterministic id and places it on `device` (with
/// gradients when `device` is an autodiff device); the values are kept.
pub fn canonical(model: UNet, device: &Device) -> UNet {
    let dict = state_dict(&model);
    let mut a = Assign {
        path: Vec::new(),
        dict: &dict,
        device: device.clone(),
        next_id: 0,
        errors: Vec::new(),
        used: Vec::new(),
    };
    let model = model.map(&mut a);
    debug_assert!(a.errors.is_empty(), "{:?}", a.errors);
    model
}

/// A freshly initialised network whose weights come from a ChaCha8 stream seeded by `seed`
/// (not from burn's device RNG, which is global and shared by concurrent users), so the same
/// seed gives the same weights whatever else runs. Kernels and biases are uniform in
/// `±1/√fan_in` (`fan_in = shape[1] · k³`, burn's and PyTorch's default bound), InstanceNorm
/// scale 1 and shift 0.
pub fn seeded(config: &UNetConfig, seed: u64, device: &Device) -> Result<UNet, String> {
    use rand::{Rng, SeedableRng};
    config.validate()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut dict = state_dict(&config.init(&device.clone().inner()));
    let fans: BTreeMap<String, usize> = dict
        .iter()
        .filter(|(_, t)| t.shape.len() == 5)
        .map(|(k, t)| (k.trim_end_matches(".weight").to_string(), t.shape[1..].iter().product()))
        .collect();
    for (k, t) in dict.iter_mut() {
        let module = k.rsplit_once('.').map(|(m, _)| m).unwrap_or("");
        let is_norm = module.rsplit('.').next().is_some_and(|m| m.starts_with("norm"));
        if is_norm {
            let v = if k.ends_with(".weight") { 1.0 } else { 0.0 };
            t.data.iter_mut().for_each(|x| *x = v);
        } else {
            let fan = fans.get(module).copied().unwrap_or(1).max(1);
            let b = 1.0 / (fan as f32).sqrt();
            t.data.iter_mut().for_each(|x| *x = rng.gen_range(-b..b));
        }
    }
    from_state_dict(config, &dict, device)
}

/// Reverses the three spatial axes of a 5-D kernel (layout `ijk` ↔ `kji`).
fn reverse_spatial(t: &TensorF32) -> TensorF32 {
    if t.shape.len() != 5 {
        return t.clone();
    }
    let [a, b, d0, d1, d2] = [t.shape[0], t.shape[1], t.shape[2], t.shape[3], t.shape[4]];
    let mut data = vec![0.0f32; t.data.len()];
    let block = d0 * d1 * d2;
    for ab in 0..a * b {
        let src = &t.data[ab * block..(ab + 1) * block];
        let dst = &mut data[ab * block..(ab + 1) * block];
        for x in 0..d0 {
            for y in 0..d1 {
                for z in 0..d2 {
                    // src [x, y, z] → dst [z, y, x]
                    dst[(z * d1 + y) * d0 + x] = src[(x * d1 + y) * d2 + z];
                }
            }
        }
    }
    TensorF32 { shape: vec![a, b, d2, d1, d0], data }
}

/// Normalises the keys of a foreign state dict: strips one prefix common to all keys when
/// the bare names are not found, maps `gamma`/`beta` to `weight`/`bias`, refuses running
/// statistics.
fn normalise_keys(mut dict: BTreeMap<String, TensorF32>) -> Result<BTreeMap<String, TensorF32>, String> {
    if !dict.contains_key("head.weight") {
        if let Some(prefix) = dict.keys().find(|k| k.ends_with(".head.weight")).map(|k| k[..k.len() - 11].to_string()) {
            if dict.keys().all(|k| k.starts_with(&prefix)) {
                dict = dict.into_iter().map(|(k, v)| (k[prefix.len()..].to_string(), v)).collect();
            }
        }
    }
    let stats: Vec<&String> = dict
        .keys()
        .filter(|k| k.ends_with("running_mean") || k.ends_with("running_var") || k.ends_with("num_batches_tracked"))
        .collect();
    if !stats.is_empty() {
        return Err(format!(
            "running statistics ({}, ...): InstanceNorm3d(track_running_stats=True) normalises with them in eval \
             mode, which this U-Net does not; re-export with track_running_stats=False",
            stats[0]
        ));
    }
    Ok(dict
        .into_iter()
        .map(|(k, v)| {
            let k = if let Some(s) = k.strip_suffix(".gamma") {
                format!("{s}.weight")
            } else if let Some(s) = k.strip_suffix(".beta") {
                format!("{s}.bias")
            } else {
                k
            };
            (k, v)
        })
        .collect())
}

/// Fills what PyTorch may legitimately omit: affine-free InstanceNorm (scale 1, shift 0) and
/// bias-free convolutions (bias 0).
fn fill_defaults(dict: &mut BTreeMap<String, TensorF32>, config: &UNetConfig) {
    let reference = state_dict(&config.init(&Device::flex()));
    let given: std::collections::BTreeSet<String> = dict.keys().cloned().collect();
    for (k, t) in &reference {
        if dict.contains_key(k) {
            continue;
        }
        let is_norm = k.split('.').rev().nth(1).is_some_and(|m| m.starts_with("norm"));
        let fill = if is_norm && k.ends_with(".weight") && !given.contains(&k.replace(".weight", ".bias")) {
            Some(1.0)
        } else if k.ends_with(".bias") && (is_norm != given.contains(&k.replace(".bias", ".weight"))) {
            // affine-free norm (neither given) or a conv given without bias
            Some(0.0)
        } else {
            None
        };
        if let Some(v) = fill {
            dict.insert(k.clone(), TensorF32 { shape: t.shape.clone(), data: vec![v; t.data.len()] });
        }
    }
}

/// Reads the architecture off a (key-normalised) state dict: `base` from
/// `enc.0.conv1.weight`, `levels` from the `enc.*` blocks.
pub fn infer_config(dict: &BTreeMap<String, TensorF32>) -> Result<UNetConfig, String> {
    let w = dict
        .get("enc.0.conv1.weight")
        .or_else(|| dict.iter().find(|(k, _)| k.ends_with("enc.0.conv1.weight")).map(|(_, v)| v))
        .ok_or("no enc.0.conv1.weight: not a calcmesh U-Net state dict (see the model format in calcmesh-unet docs)")?;
    if w.shape.len() != 5 || w.shape[1] != 1 {
        return Err(format!("enc.0.conv1.weight has shape {:?}; expected [base, 1, 3, 3, 3]", w.shape));
    }
    let levels = (0..)
        .take_while(|l| dict.keys().any(|k| k.starts_with(&format!("enc.{l}.")) || k.contains(&format!(".enc.{l}."))))
        .count();
    Ok(UNetConfig { base: w.shape[0], levels, ..Default::default() })
}

/// Writes `model` to `path` (`.safetensors`) and its [`ModelInfo`] to the sidecar JSON, both
/// atomically.
pub fn save_model(path: &Path, model: &UNet, info: &ModelInfo) -> Result<(), UnetError> {
    let mut st = SafeTensors { tensors: state_dict(model), metadata: BTreeMap::new() };
    let json = serde_json::to_string_pretty(info).expect("ModelInfo serialises");
    st.metadata.insert(METADATA_KEY.into(), serde_json::to_string(info).expect("ModelInfo serialises"));
    st.metadata.insert("format".into(), "pt".into());
    let bytes = st.to_bytes();
    calcmesh_io::atomic::write_atomic(path, |w| w.write_all(&bytes))?;
    calcmesh_io::atomic::write_atomic(&sidecar_path(path), |w| {
        w.write_all(json.as_bytes())?;
        w.write_all(b"\n")
    })?;
    Ok(())
}

/// Loads a model: `path` is a `.safetensors` state dict; the [`ModelInfo`] comes from the
/// sidecar JSON if present, else from the file's metadata, else it is inferred from the
/// shapes (layout `ijk`, default window and crop; see the module docs). `config_override`
/// replaces the JSON (e.g. a user's file for a PyTorch model).
pub fn load_model(
    path: &Path,
    config_override: Option<&Path>,
    device: &Device,
) -> Result<(UNet, ModelInfo), UnetError> {
    let bytes = std::fs::read(path).map_err(|e| calcmesh_io::IoError::os(path, e))?;
    load_model_from(&bytes, path, config_override, true, device)
}

/// Loads a model from the bytes of a `.safetensors` file held in memory (e.g. one embedded
/// in the binary with `include_bytes!`); `name` is what errors call it. The [`ModelInfo`]
/// comes from the file's metadata (else it is inferred from the shapes, as [`load_model`]).
pub fn load_model_bytes(bytes: &[u8], name: &Path, device: &Device) -> Result<(UNet, ModelInfo), UnetError> {
    load_model_from(bytes, name, None, false, device)
}

fn load_model_from(
    bytes: &[u8],
    path: &Path,
    config_override: Option<&Path>,
    use_sidecar: bool,
    device: &Device,
) -> Result<(UNet, ModelInfo), UnetError> {
    let bad = |p: &Path, message: String| UnetError::Model { path: p.to_path_buf(), message };
    let st = SafeTensors::parse(bytes).map_err(|m| bad(path, m))?;
    let read_info = |p: &Path| -> Result<ModelInfo, UnetError> {
        let text = std::fs::read_to_string(p).map_err(|e| calcmesh_io::IoError::os(p, e))?;
        serde_json::from_str::<ModelInfo>(&text).map_err(|e| {
            bad(p, format!("line {}: {e} (fields: format, version, config {{base, levels, dropout, window, crop, spacing_mm}}, layout \"kji\"|\"ijk\", training)", e.line()))
        })
    };
    let sidecar = sidecar_path(path);
    let (mut info, inferred) = if let Some(c) = config_override {
        (read_info(c)?, false)
    } else if use_sidecar && sidecar.is_file() {
        (read_info(&sidecar)?, false)
    } else if let Some(m) = st.metadata.get(METADATA_KEY) {
        (serde_json::from_str::<ModelInfo>(m).map_err(|e| bad(path, format!("metadata {METADATA_KEY}: {e}")))?, false)
    } else {
        let mut info = ModelInfo::new(UNetConfig::default());
        info.layout = Layout::Ijk;
        (info, true)
    };
    if info.format != FORMAT {
        return Err(bad(path, format!("format {:?}; expected {FORMAT:?}", info.format)));
    }
    let mut dict = normalise_keys(st.tensors).map_err(|m| bad(path, m))?;
    if inferred {
        let c = infer_config(&dict).map_err(|m| bad(path, m))?;
        info.config.base = c.base;
        info.config.levels = c.levels;
    }
    info.config.validate().map_err(|m| bad(path, format!("config: {m}")))?;
    if info.layout == Layout::Ijk {
        dict = dict.into_iter().map(|(k, v)| (k, reverse_spatial(&v))).collect();
    }
    fill_defaults(&mut dict, &info.config);
    let model = from_state_dict(&info.config, &dict, device).map_err(|m| bad(path, m))?;
    Ok((model, info))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_keys_use_pytorch_norm_names() {
        let p = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(file_key(&p(&["enc", "0", "norm1", "gamma"])), "enc.0.norm1.weight");
        assert_eq!(file_key(&p(&["enc", "0", "norm2", "beta"])), "enc.0.norm2.bias");
        assert_eq!(file_key(&p(&["head", "weight"])), "head.weight");
    }

    #[test]
    fn reverse_spatial_transposes_kernel_axes() {
        let t = TensorF32 { shape: vec![1, 1, 2, 3, 4], data: (0..24).map(|v| v as f32).collect() };
        let r = reverse_spatial(&t);
        assert_eq!(r.shape, vec![1, 1, 4, 3, 2]);
        // element [x=1, y=2, z=3] of t is r[z=3, y=2, x=1]
        let (x, y, z) = (1, 2, 3);
        assert_eq!(t.data[(x * 3 + y) * 4 + z], r.data[(z * 3 + y) * 2 + x]);
        assert_eq!(reverse_spatial(&r), t);
    }
}
