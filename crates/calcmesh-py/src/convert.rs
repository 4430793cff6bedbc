//! Volumes across the boundary: little-endian bytes, x fastest, with a 4×4 affine.

use crate::input_error;
use calcmesh_mesh::{Affine, Volume};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

/// A volume for Python: `(bytes, dims, affine)`.
pub type VolumeOut<'py> = (Bound<'py, PyBytes>, [usize; 3], [[f64; 4]; 4]);

/// A value type that crosses as little-endian bytes.
pub trait LeBytes: Copy {
    /// Appends the value's bytes.
    fn push_le(self, out: &mut Vec<u8>);
}

impl LeBytes for u8 {
    fn push_le(self, out: &mut Vec<u8>) {
        out.push(self);
    }
}

impl LeBytes for f32 {
    fn push_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

/// `(bytes, dims, affine)` of `v`.
pub fn volume_out<'py, T: LeBytes + calcmesh_mesh::volume::Scalar>(py: Python<'py>, v: &Volume<T>) -> VolumeOut<'py> {
    let mut bytes = Vec::with_capacity(v.data.len() * std::mem::size_of::<T>());
    v.data.iter().for_each(|x| x.push_le(&mut bytes));
    (PyBytes::new(py, &bytes), v.dims, v.affine().0)
}

/// A float32 volume of little-endian `data` (x fastest) on `dims` with `affine`: the
/// length must match, the affine must be finite and invertible with last row 0 0 0 1.
pub fn volume_in(data: &[u8], dims: [usize; 3], affine: [[f64; 4]; 4]) -> PyResult<Volume<f32>> {
    let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if n.and_then(|n| n.checked_mul(4)) != Some(data.len()) || dims.contains(&0) {
        return Err(input_error(format!("image: {} bytes do not hold a {dims:?} float32 volume", data.len())));
    }
    if affine.iter().flatten().any(|x| !x.is_finite()) {
        return Err(input_error(format!("affine: every entry must be finite, got {affine:?}")));
    }
    if affine[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(input_error(format!("affine: the last row must be [0, 0, 0, 1], got {:?}", affine[3])));
    }
    let values = data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Volume::from_data(dims, Affine(affine), values).map_err(|e| input_error(format!("image: {e}")))
}
