//! Device tensors (f32 or u32, row-major, with a shape) and the autodiff graph they carry.
//!
//! A tensor made by an op that had a tracked input remembers that op (its inputs and a
//! backward rule): the list of those records, walked in reverse by [`crate::autograd`],
//! is the tape. Backward rules are written with ordinary ops, so a gradient has a tape of
//! its own and can be differentiated again (the WGAN-GP penalty needs this).

use crate::device::gpu;
use crate::error::{EngineError, Result};
use std::cell::Cell;
use std::rc::Rc;
use std::sync::atomic::{AtomicU64, Ordering};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F32,
    U32,
}

/// A pooled device buffer; goes back to the pool when the last tensor using it drops.
pub struct Storage {
    buf: Option<wgpu::Buffer>,
}

impl Drop for Storage {
    fn drop(&mut self) {
        if let (Some(b), Ok(g)) = (self.buf.take(), gpu()) {
            g.release(b, false);
        }
    }
}

/// The backward rule of an op: given the op's output, the gradient of the loss with
/// respect to it and which inputs need a gradient (`needs[i]`: input `i` lies on a path
/// to a tensor [`crate::grad`] was asked for), one entry per input: its gradient, or
/// `None` where it is not needed or not differentiable.
pub type BackwardFn = Box<dyn Fn(&Tensor, &Tensor, &[bool]) -> Result<Vec<Option<Tensor>>>>;

/// A backward rule that always computes every input's gradient (cheap ones, or ops with
/// one input); [`Tensor::record`] drops those not needed.
pub type SimpleBackwardFn = Box<dyn Fn(&Tensor, &Tensor) -> Result<Vec<Option<Tensor>>>>;

pub struct Node {
    pub op: &'static str,
    pub inputs: Vec<Tensor>,
    pub backward: BackwardFn,
}

pub struct Inner {
    id: u64,
    shape: Vec<usize>,
    dtype: DType,
    storage: Rc<Storage>,
    node: Option<Node>,
    param: bool,
    /// Byte offset into the storage of a view ([`Tensor::view`]); `None` for a tensor
    /// that owns its buffer from byte 0.
    view: Option<u64>,
}

/// A handle to a device tensor; cloning is cheap and shares the buffer.
#[derive(Clone)]
pub struct Tensor(Rc<Inner>);

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

thread_local! {
    static GRAD_ENABLED: Cell<bool> = const { Cell::new(true) };
}

/// Runs `f` without recording any op on the tape.
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    with_grad(false, f)
}

fn with_grad<R>(on: bool, f: impl FnOnce() -> R) -> R {
    let prev = GRAD_ENABLED.with(|g| g.replace(on));
    let r = f();
    GRAD_ENABLED.with(|g| g.set(prev));
    r
}

/// Runs `f` recording ops on the tape even inside [`no_grad`] (a fused op's backward
/// recomputing its unfused composition to differentiate it).
pub(crate) fn enable_grad<R>(f: impl FnOnce() -> R) -> R {
    with_grad(true, f)
}

pub fn grad_enabled() -> bool {
    GRAD_ENABLED.with(|g| g.get())
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor#{}{:?}{:?}", self.0.id, self.0.dtype, self.0.shape)
    }
}

impl Tensor {
    /// An uninitialised tensor; ops fill every element they own.
    pub fn empty(shape: &[usize], dtype: DType, name: &str) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let bytes = n as u64 * 4;
        let buf = gpu()?.alloc(bytes, name, false)?;
        let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
        let storage = Rc::new(Storage { buf: Some(buf) });
        Ok(Tensor(Rc::new(Inner { id, shape: shape.to_vec(), dtype, storage, node: None, param: false, view: None })))
    }

    /// A new tensor over `self`'s storage and dtype: `shape` from byte `view`, with its
    /// own tape `node` and `param` flag (every tensor but a fresh buffer is made here).
    fn derive(&self, shape: Vec<usize>, view: Option<u64>, node: Option<Node>, param: bool) -> Tensor {
        let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
        let (dtype, storage) = (self.0.dtype, self.0.storage.clone());
        Tensor(Rc::new(Inner { id, shape, dtype, storage, node, param, view }))
    }

    /// `shape` over `self`'s buffer from element `offset`: a window into an arena (Adam's
    /// moments), read and written from the host and by copies only. Kernels bind whole
    /// buffers, so [`Tensor::buffer`] refuses a view.
    pub(crate) fn view(&self, offset: usize, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if self.0.view.is_some() || offset + n > self.numel() {
            return Err(EngineError::Shape {
                op: "view".into(),
                msg: format!("{shape:?} at {offset} of {:?}", self.shape()),
            });
        }
        Ok(self.derive(shape.to_vec(), Some(offset as u64 * 4), None, false))
    }

    pub fn zeros(shape: &[usize]) -> Result<Tensor> {
        let t = Tensor::empty(shape, DType::F32, "zeros")?;
        gpu()?.clear(t.buffer());
        Ok(t)
    }

    pub fn from_f32(data: &[f32], shape: &[usize]) -> Result<Tensor> {
        check_len("from_f32", data.len(), shape)?;
        let t = Tensor::empty(shape, DType::F32, "upload")?;
        gpu()?.upload(t.buffer(), bytemuck::cast_slice(data));
        Ok(t)
    }

    pub fn from_u32(data: &[u32], shape: &[usize]) -> Result<Tensor> {
        check_len("from_u32", data.len(), shape)?;
        let t = Tensor::empty(shape, DType::U32, "upload")?;
        gpu()?.upload(t.buffer(), bytemuck::cast_slice(data));
        Ok(t)
    }

    /// A trainable leaf: gradients are computed for it.
    pub fn param(data: &[f32], shape: &[usize]) -> Result<Tensor> {
        Ok(Tensor::from_f32(data, shape)?.leaf())
    }

    /// A trainable leaf over the same data (the point at which a gradient is wanted).
    pub fn leaf(&self) -> Tensor {
        self.derive(self.0.shape.clone(), self.0.view, None, true)
    }

    /// Overwrites the contents in place (checkpoint loading, data batches).
    pub fn write_f32(&self, data: &[f32]) -> Result<()> {
        check_len("write_f32", data.len(), &self.0.shape)?;
        gpu()?.upload_at(self.storage_buffer(), self.byte_offset(), bytemuck::cast_slice(data));
        Ok(())
    }

    pub fn to_vec_f32(&self) -> Result<Vec<f32>> {
        let bytes = gpu()?.download_at(self.storage_buffer(), self.byte_offset(), self.numel() as u64 * 4, "tensor")?;
        // Not cast_slice: a Vec<u8> is only 1-aligned (an empty one always misaligned).
        Ok(bytes.chunks_exact(4).map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]])).collect())
    }

    pub fn to_vec_u32(&self) -> Result<Vec<u32>> {
        let bytes = gpu()?.download_at(self.storage_buffer(), self.byte_offset(), self.numel() as u64 * 4, "tensor")?;
        Ok(bytes.chunks_exact(4).map(|c| u32::from_ne_bytes([c[0], c[1], c[2], c[3]])).collect())
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> Result<f32> {
        if self.numel() != 1 {
            return Err(EngineError::Shape { op: "item".into(), msg: format!("tensor has shape {:?}", self.shape()) });
        }
        Ok(self.to_vec_f32()?[0])
    }

    pub fn id(&self) -> u64 {
        self.0.id
    }
    pub fn shape(&self) -> &[usize] {
        &self.0.shape
    }
    pub fn dims(&self) -> usize {
        self.0.shape.len()
    }
    pub fn dim(&self, i: usize) -> usize {
        self.0.shape[i]
    }
    pub fn numel(&self) -> usize {
        self.0.shape.iter().product()
    }
    pub fn dtype(&self) -> DType {
        self.0.dtype
    }
    /// The buffer a kernel binds. Not for views (an internal misuse, so a panic).
    pub fn buffer(&self) -> &wgpu::Buffer {
        assert!(self.0.view.is_none(), "a view ({:?}) bound by a kernel: views are for copies only", self.shape());
        self.storage_buffer()
    }
    /// The buffer holding the data, from [`Tensor::byte_offset`].
    pub(crate) fn storage_buffer(&self) -> &wgpu::Buffer {
        self.0.storage.buf.as_ref().expect("storage present until drop")
    }
    pub(crate) fn byte_offset(&self) -> u64 {
        self.0.view.unwrap_or(0)
    }
    pub fn node(&self) -> Option<&Node> {
        self.0.node.as_ref()
    }
    /// Whether gradients flow into this tensor.
    pub fn requires_grad(&self) -> bool {
        self.0.param || self.0.node.is_some()
    }

    /// The same data, cut off from the tape.
    pub fn detach(&self) -> Tensor {
        self.derive(self.0.shape.clone(), self.0.view, None, false)
    }

    /// Wraps an op's freshly written output, recording the op when any input is tracked.
    pub fn record(self, op: &'static str, inputs: Vec<Tensor>, backward: SimpleBackwardFn) -> Tensor {
        self.record_needs(op, inputs, Box::new(move |y, g, _| backward(y, g)))
    }

    /// [`Tensor::record`] for a rule that computes only the gradients asked for.
    pub fn record_needs(self, op: &'static str, inputs: Vec<Tensor>, backward: BackwardFn) -> Tensor {
        if !grad_enabled() || !inputs.iter().any(|t| t.requires_grad()) {
            return self;
        }
        let node = Node { op, inputs, backward };
        self.derive(self.0.shape.clone(), self.0.view, Some(node), false)
    }

    /// The same data viewed with another shape of equal size.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if n != self.numel() {
            return Err(EngineError::Shape {
                op: "reshape".into(),
                msg: format!("cannot view {:?} as {:?}", self.shape(), shape),
            });
        }
        let old = self.shape().to_vec();
        let view = self.derive(shape.to_vec(), self.0.view, None, false);
        Ok(view.record("reshape", vec![self.clone()], Box::new(move |_, g| Ok(vec![Some(g.reshape(&old)?)]))))
    }
}

fn check_len(op: &str, len: usize, shape: &[usize]) -> Result<()> {
    let n: usize = shape.iter().product();
    if n != len {
        return Err(EngineError::Shape { op: op.into(), msg: format!("{len} values for shape {shape:?}") });
    }
    Ok(())
}
