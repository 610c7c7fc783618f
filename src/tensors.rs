//! Reading and writing named f32 tensors in safetensors files.

use crate::error::{Result, TriageError};
use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;
use std::path::Path;

/// The bytes of a file, with the path in the error.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| TriageError::Io { path: path.display().to_string(), reason: e })
}

/// An f32 tensor's values and shape from a parsed file.
pub fn f32_tensor(st: &SafeTensors<'_>, name: &str, file: &Path) -> Result<(Vec<f32>, Vec<usize>)> {
    let t = st.tensor(name).map_err(|e| TriageError::Config(format!("{}: tensor '{name}': {e}", file.display())))?;
    if t.dtype() != Dtype::F32 {
        return Err(TriageError::Config(format!("{}: tensor '{name}' is {:?}, expected F32", file.display(), t.dtype())));
    }
    let v = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok((v, t.shape().to_vec()))
}

/// Parses a safetensors buffer, naming the file in the error (e.g. a truncated file).
pub fn parse<'a>(bytes: &'a [u8], file: &Path) -> Result<SafeTensors<'a>> {
    SafeTensors::deserialize(bytes)
        .map_err(|e| TriageError::Config(format!("{} is not a readable safetensors file ({e}); it may be truncated", file.display())))
}

/// Writes f32 tensors (name -> (values, shape)).
pub fn write_f32(path: &Path, tensors: &BTreeMap<String, (Vec<f32>, Vec<usize>)>) -> Result<()> {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(k, (v, shape))| {
            let bytes: &[u8] = bytemuck::cast_slice(v);
            (k.clone(), safetensors::tensor::TensorView::new(Dtype::F32, shape.clone(), bytes).expect("shape matches data"))
        })
        .collect();
    safetensors::serialize_to_file(views, None, path).map_err(|e| TriageError::Config(format!("writing {}: {e}", path.display())))
}

/// Hex sha256 of bytes.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    let d = sha2::Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// An f64 tensor's values and shape from a parsed file.
pub fn f64_tensor(st: &SafeTensors<'_>, name: &str, file: &Path) -> Result<(Vec<f64>, Vec<usize>)> {
    let t = st.tensor(name).map_err(|e| TriageError::Config(format!("{}: tensor '{name}': {e}", file.display())))?;
    if t.dtype() != Dtype::F64 {
        return Err(TriageError::Config(format!("{}: tensor '{name}' is {:?}, expected F64", file.display(), t.dtype())));
    }
    let v = t.data().chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
    Ok((v, t.shape().to_vec()))
}

/// Writes f64 tensors (name -> (values, shape)).
pub fn write_f64(path: &Path, tensors: &BTreeMap<String, (Vec<f64>, Vec<usize>)>) -> Result<()> {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(k, (v, shape))| {
            let bytes: &[u8] = bytemuck::cast_slice(v);
            (k.clone(), safetensors::tensor::TensorView::new(Dtype::F64, shape.clone(), bytes).expect("shape matches data"))
        })
        .collect();
    safetensors::serialize_to_file(views, None, path).map_err(|e| TriageError::Config(format!("writing {}: {e}", path.display())))
}
