//! Checkpoints: safetensors files holding weights, optimiser state and metadata
//! (kind, configuration, epoch, data hash), with a checksum over all of it.
//!
//! Written atomically: to a temporary file in the same folder, synced, then renamed over
//! the old one, so a crash mid-write leaves the previous checkpoint intact. The bytes
//! depend only on the contents: metadata and tensors are written in name order, so the
//! same run (same inputs and seed) gives the same file.
//!
//! Tensors are stored in named groups, a group being a key prefix: a model's parameters
//! under `""` (the autoencoder, translators, upsampler), an optimiser's moments under
//! `<prefix>.m.` and `<prefix>.v.` ([`Checkpoint::save_adam`]). A new kind of state (say,
//! per-shape values) is one more group: [`Checkpoint::add_group`] to save it,
//! [`Checkpoint::has_group`] and [`Checkpoint::restore_group`] to read it back, so
//! checkpoints written before the group existed still load.

use crate::error::{Context, Error, Result};
use crate::io::write_atomic;
use logan_engine::nn::Param;
use logan_engine::optim::Adam;
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

/// What a checkpoint file is, as its `kind` entry says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Autoencoder,
    Translator,
    Upsampler,
    Codes,
}

impl Kind {
    /// The `kind` entry written into the file.
    pub fn tag(self) -> &'static str {
        match self {
            Kind::Autoencoder => "logan-autoencoder",
            Kind::Translator => "logan-translator",
            Kind::Upsampler => "logan-upsampler",
            Kind::Codes => "logan-codes",
        }
    }

    /// What the file is, in words ("an autoencoder checkpoint").
    fn what(self) -> &'static str {
        match self {
            Kind::Autoencoder => "an autoencoder checkpoint",
            Kind::Translator => "a translator checkpoint",
            Kind::Upsampler => "an upsampler checkpoint",
            Kind::Codes => "a codes file",
        }
    }

    /// The command that writes it.
    fn made_by(self) -> &'static str {
        match self {
            Kind::Autoencoder => "logan-gpu train-ae",
            Kind::Translator => "logan-gpu train-translator",
            Kind::Upsampler => "logan-gpu train-upsampler",
            Kind::Codes => "logan-gpu encode",
        }
    }
}

/// Why [`Checkpoint::load_kind`] refused a file.
#[derive(Debug, Clone, PartialEq)]
pub enum LoadError {
    /// No file at the path.
    Missing { path: PathBuf, kind: Kind },
    /// A whole checkpoint, but of another kind (`found`: its `kind` entry).
    WrongKind { path: PathBuf, want: Kind, found: String },
    /// Unreadable, truncated, corrupt, or without a `kind` entry.
    Bad(Error),
}

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LoadError::Missing { path, kind } => {
                let what = kind.what().split_once(' ').map_or("", |(_, w)| w);
                write!(f, "{}: no {what} (run `{}` first)", path.display(), kind.made_by())
            }
            LoadError::WrongKind { path, want, found } => {
                write!(f, "{}: not {} (it is a '{found}' file)", path.display(), want.what())
            }
            LoadError::Bad(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for LoadError {}

impl From<LoadError> for Error {
    fn from(e: LoadError) -> Self {
        match e {
            LoadError::Bad(e) => e,
            other => Error::new(other.to_string()),
        }
    }
}

pub struct Checkpoint {
    pub meta: BTreeMap<String, String>,
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    /// The file it was read from (empty for a new one): errors name it.
    path: PathBuf,
}

const CHECKSUM: &str = "checksum";
const KIND: &str = "kind";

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

/// The safetensors bytes of `tensors` and `meta`, every map in name order. (The crate's
/// own writer takes the metadata as a hash map and so writes it in a different order
/// each process.)
fn serialize(meta: &BTreeMap<String, String>, tensors: &BTreeMap<String, (Vec<usize>, Vec<f32>)>) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    let mut offset = 0usize;
    for (name, (shape, data)) in tensors {
        let end = offset + data.len() * 4;
        header.insert(name.clone(), serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [offset, end]}));
        offset = end;
    }
    // serde_json's map keeps its keys sorted, so the header is the same for the same contents.
    header.insert("__metadata__".into(), serde_json::json!(meta));
    let mut head = serde_json::Value::Object(header).to_string().into_bytes();
    // The format pads the header with spaces to a multiple of 8 bytes.
    head.resize(head.len().next_multiple_of(8), b' ');
    let mut bytes = Vec::with_capacity(8 + head.len() + offset);
    bytes.extend((head.len() as u64).to_le_bytes());
    bytes.extend(head);
    for (_, data) in tensors.values() {
        bytes.extend(bytemuck_f32(data));
    }
    bytes
}

impl Checkpoint {
    pub fn new() -> Checkpoint {
        Checkpoint { meta: BTreeMap::new(), tensors: BTreeMap::new(), path: PathBuf::new() }
    }

    /// A new checkpoint of `kind`.
    pub fn of_kind(kind: Kind) -> Checkpoint {
        let mut ck = Checkpoint::new();
        ck.meta.insert(KIND.into(), kind.tag().into());
        ck
    }

    /// Downloads the tensors of `params` under `prefix` (keys `<prefix><name>`).
    pub fn add_params(&mut self, prefix: &str, params: &[Param]) -> Result<()> {
        for p in params {
            let data = p.tensor.to_vec_f32()?;
            self.tensors.insert(format!("{prefix}{}", p.name), (p.tensor.shape().to_vec(), data));
        }
        Ok(())
    }

    /// Uploads stored values into `params`; names and shapes must match exactly.
    pub fn restore_params(&self, prefix: &str, params: &[Param]) -> Result<()> {
        let file = self.path.display();
        for p in params {
            let key = format!("{prefix}{}", p.name);
            let Some((shape, data)) = self.tensors.get(&key) else {
                return Err(Error::new(format!(
                    "{file}: checkpoint has no tensor '{key}' (a checkpoint of another model?)"
                )));
            };
            if shape != p.tensor.shape() {
                return Err(Error::new(format!(
                    "{file}: tensor '{key}' has shape {shape:?}, the model needs {:?}",
                    p.tensor.shape()
                )));
            }
            p.tensor.write_f32(data)?;
        }
        Ok(())
    }

    /// Saves `tensors` as the group `group` (keys `<group>.<name>`).
    pub fn add_group(&mut self, group: &str, tensors: &[Param]) -> Result<()> {
        self.add_params(&format!("{group}."), tensors)
    }

    /// Whether the checkpoint holds any tensor of the group `group`.
    pub fn has_group(&self, group: &str) -> bool {
        let prefix = format!("{group}.");
        self.tensors.range(prefix.clone()..).next().is_some_and(|(k, _)| k.starts_with(&prefix))
    }

    /// Uploads the group `group` into `tensors`; names and shapes must match exactly.
    pub fn restore_group(&self, group: &str, tensors: &[Param]) -> Result<()> {
        self.restore_params(&format!("{group}."), tensors)
    }

    /// Saves an optimiser's state as `<prefix>.m.<name>`, `<prefix>.v.<name>` and the
    /// entry `<prefix>.step`.
    pub fn save_adam(&mut self, prefix: &str, adam: &Adam) -> Result<()> {
        self.add_group(&format!("{prefix}.m"), &moments(adam, &adam.m))?;
        self.add_group(&format!("{prefix}.v"), &moments(adam, &adam.v))?;
        self.meta.insert(format!("{prefix}.step"), adam.step.to_string());
        Ok(())
    }

    /// Restores what [`Checkpoint::save_adam`] saved under `prefix`. The step count of
    /// checkpoints written before it was `<prefix>.step` is read from `<prefix>_step`
    /// (the autoencoder's `adam_step`).
    pub fn restore_adam(&self, prefix: &str, adam: &mut Adam) -> Result<()> {
        self.restore_group(&format!("{prefix}.m"), &moments(adam, &adam.m))?;
        self.restore_group(&format!("{prefix}.v"), &moments(adam, &adam.v))?;
        let key = format!("{prefix}.step");
        let legacy = format!("{prefix}_step");
        adam.step = match (self.meta.contains_key(&key), self.meta.get(&legacy)) {
            (false, Some(text)) => self.parse(&legacy, text)?,
            _ => self.number(&key)?,
        };
        Ok(())
    }

    /// Stores `value` as JSON under `key`.
    pub fn put_json<T: Serialize>(&mut self, key: &str, value: &T) -> Result<()> {
        let text = serde_json::to_string(value).map_err(|e| Error::new(format!("'{key}': {e}")))?;
        self.meta.insert(key.into(), text);
        Ok(())
    }

    /// The JSON entry `key` (a configuration), naming the file when it is missing or bad.
    pub fn json<T: DeserializeOwned>(&self, key: &str) -> Result<T> {
        serde_json::from_str(self.get(key)?)
            .map_err(|e| Error::new(format!("{}: bad {key} in checkpoint: {e}", self.path.display())))
    }

    /// The number stored under `key` (epoch, step).
    pub fn number<T: std::str::FromStr>(&self, key: &str) -> Result<T> {
        self.parse(key, self.get(key)?)
    }

    fn parse<T: std::str::FromStr>(&self, key: &str, text: &str) -> Result<T> {
        text.parse().map_err(|_| {
            Error::new(format!("{}: checkpoint entry '{key}' is not a number: '{text}'", self.path.display()))
        })
    }

    /// Writes the checkpoint (with its checksum) atomically.
    pub fn save(&mut self, path: &Path) -> Result<()> {
        let sum = checksum(&self.meta, &self.tensors);
        self.meta.insert(CHECKSUM.into(), sum);
        write_atomic(path, &serialize(&self.meta, &self.tensors))
    }

    /// Reads a checkpoint of any kind, checking its format and checksum.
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
        let ck = Checkpoint { meta, tensors, path: path.to_path_buf() };
        let want = ck.meta.get(CHECKSUM).cloned().unwrap_or_default();
        if want != checksum(&ck.meta, &ck.tensors) {
            return Err(Error::new(format!("{}: checksum mismatch: the checkpoint is corrupt", path.display())));
        }
        Ok(ck)
    }

    /// Reads a checkpoint that must be of `kind`: a missing file says which command makes
    /// it, a file of another kind is refused as such.
    pub fn load_kind(path: &Path, kind: Kind) -> std::result::Result<Checkpoint, LoadError> {
        if !path.exists() {
            return Err(LoadError::Missing { path: path.to_path_buf(), kind });
        }
        let ck = Checkpoint::load(path).map_err(LoadError::Bad)?;
        let found = ck.get(KIND).map_err(LoadError::Bad)?;
        if found != kind.tag() {
            return Err(LoadError::WrongKind { path: path.to_path_buf(), want: kind, found: found.to_string() });
        }
        Ok(ck)
    }

    /// The metadata entry `key`.
    pub fn get(&self, key: &str) -> Result<&str> {
        self.meta.get(key).map(|s| s.as_str()).ok_or_else(|| {
            Error::new(format!(
                "{}: checkpoint has no '{key}' entry (a checkpoint of another model?)",
                self.path.display()
            ))
        })
    }

    /// Refuses a checkpoint whose settings `found` differ from `want`: "<file>: `what`
    /// (field: want vs found; ...)", naming every differing field.
    pub fn same_config<T: Serialize>(&self, what: &str, want: &T, found: &T) -> Result<()> {
        let d = crate::config::diff_configs(want, found);
        if d.is_empty() {
            Ok(())
        } else {
            Err(Error::new(format!("{}: {what} ({})", self.path.display(), d.join("; "))))
        }
    }

    /// The file it was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// An optimiser's moment tensors named after its parameters.
fn moments(adam: &Adam, ts: &[logan_engine::Tensor]) -> Vec<Param> {
    adam.params.iter().zip(ts).map(|(p, t)| Param { name: p.name.clone(), tensor: t.clone() }).collect()
}

impl Default for Checkpoint {
    fn default() -> Self {
        Checkpoint::new()
    }
}
