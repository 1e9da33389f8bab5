//! Checkpoints: safetensors files holding weights, optimiser state and metadata
//! (kind, configuration, epoch, data hash), with a checksum over all of it.
//!
//! Written atomically: to a temporary file in the same folder, synced, then renamed over
//! the old one, so a crash mid-write leaves the previous checkpoint intact.

use crate::error::{Context, Error, Result};
use crate::io::write_atomic;
use logan_engine::nn::Param;
use std::collections::BTreeMap;
use std::path::Path;

pub struct Checkpoint {
    pub meta: BTreeMap<String, String>,
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
}

const CHECKSUM: &str = "checksum";

fn checksum(meta: &BTreeMap<String, String>, tensors: &BTreeMap<String, (Vec<usize>, Vec<f32>)>) -> String {
    // FNV-1a 64 over metadata and tensor bytes in name order: catches truncation and bit flips.
    let mut h: u64 = 0xcbf29ce484222325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= b as u64;
            h = h.wrapping_mul(0x100000001b3);
        }
    };
    for (k, v) in meta {
        if k != CHECKSUM {
            eat(k.as_bytes());
            eat(v.as_bytes());
        }
    }
    for (k, (shape, data)) in tensors {
        eat(k.as_bytes());
        for d in shape {
            eat(&(*d as u64).to_le_bytes());
        }
        eat(bytemuck_f32(data));
    }
    format!("{h:016x}")
}

fn bytemuck_f32(d: &[f32]) -> &[u8] {
    // SAFETY: f32 has no padding and any byte view of it is valid.
    unsafe { std::slice::from_raw_parts(d.as_ptr() as *const u8, std::mem::size_of_val(d)) }
}

impl Checkpoint {
    pub fn new() -> Checkpoint {
        Checkpoint { meta: BTreeMap::new(), tensors: BTreeMap::new() }
    }

    /// Downloads the tensors of `params` under `prefix`.
    pub fn add_params(&mut self, prefix: &str, params: &[Param]) -> Result<()> {
        for p in params {
            let data = p.tensor.to_vec_f32()?;
            self.tensors.insert(format!("{prefix}{}", p.name), (p.tensor.shape().to_vec(), data));
        }
        Ok(())
    }

    /// Uploads stored values into `params`; names and shapes must match exactly.
    pub fn restore_params(&self, prefix: &str, params: &[Param], file: &Path) -> Result<()> {
        for p in params {
            let key = format!("{prefix}{}", p.name);
            let Some((shape, data)) = self.tensors.get(&key) else {
                return Err(Error::new(format!(
                    "{}: checkpoint has no tensor '{key}' (a checkpoint of another model?)",
                    file.display()
                )));
            };
            if shape != p.tensor.shape() {
                return Err(Error::new(format!(
                    "{}: tensor '{key}' has shape {shape:?}, the model needs {:?}",
                    file.display(),
                    p.tensor.shape()
                )));
            }
            p.tensor.write_f32(data)?;
        }
        Ok(())
    }

    pub fn save(&mut self, path: &Path) -> Result<()> {
        let sum = checksum(&self.meta, &self.tensors);
        self.meta.insert(CHECKSUM.into(), sum);
        let views: Vec<(String, safetensors::tensor::TensorView)> = self
            .tensors
            .iter()
            .map(|(k, (shape, data))| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytemuck_f32(data))
                    .map(|v| (k.clone(), v))
                    .map_err(|e| Error::new(format!("tensor '{k}': {e}")))
            })
            .collect::<Result<_>>()?;
        let meta: std::collections::HashMap<String, String> = self.meta.clone().into_iter().collect();
        let bytes =
            safetensors::serialize(views, Some(meta)).map_err(|e| Error::new(format!("{}: {e}", path.display())))?;
        write_atomic(path, &bytes)
    }

    pub fn load(path: &Path) -> Result<Checkpoint> {
        let bytes = std::fs::read(path).ctx(path.display())?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
            Error::new(format!("{}: not a valid checkpoint (truncated or corrupt): {e}", path.display()))
        })?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| Error::new(format!("{}: unreadable checkpoint header: {e}", path.display())))?;
        let meta: BTreeMap<String, String> = header.metadata().clone().unwrap_or_default().into_iter().collect();
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(Error::new(format!("{}: tensor '{name}' is not f32", path.display())));
            }
            let data: Vec<f32> =
                view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            tensors.insert(name, (view.shape().to_vec(), data));
        }
        let ck = Checkpoint { meta, tensors };
        let want = ck.meta.get(CHECKSUM).cloned().unwrap_or_default();
        if want != checksum(&ck.meta, &ck.tensors) {
            return Err(Error::new(format!("{}: checksum mismatch: the checkpoint is corrupt", path.display())));
        }
        Ok(ck)
    }

    pub fn get(&self, key: &str, file: &Path) -> Result<&str> {
        self.meta.get(key).map(|s| s.as_str()).ok_or_else(|| {
            Error::new(format!("{}: checkpoint has no '{key}' entry (a checkpoint of another model?)", file.display()))
        })
    }
}

impl Default for Checkpoint {
    fn default() -> Self {
        Checkpoint::new()
    }
}
