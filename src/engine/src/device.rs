//! The one wgpu device of the process: adapter choice, pipelines, buffer pool, batched
//! command recording and error capture.
//!
//! Everything goes through [`gpu()`]. One device per process because lavapipe leaks
//! when devices are created repeatedly; [`init`] chooses the adapter before first use.

use crate::error::{EngineError, Result};
use std::cell::Cell;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

/// 0: not yet read from the environment; 1: unfused; 2: fused.
static FUSED: AtomicU8 = AtomicU8::new(0);

/// Whether the engine takes its fused paths: gradients only where asked for, fused
/// layers and elementwise chains, one Adam dispatch per optimiser, cached bind groups
/// and parameter uniforms. On unless `LOGAN_UNFUSED=1`; the unfused path is the engine
/// as it was before them, kept so that benchmarks can compare both in one process.
pub fn fused() -> bool {
    match FUSED.load(Ordering::Relaxed) {
        0 => {
            let on = std::env::var("LOGAN_UNFUSED").map_or(true, |v| v.is_empty() || v == "0");
            FUSED.store(if on { 2 } else { 1 }, Ordering::Relaxed);
            on
        }
        v => v == 2,
    }
}

/// Whether `LOGAN_PROFILE=1`: every dispatch is submitted and waited for on its own, and
/// its wall time added to its kernel's total ([`Gpu::kernel_times`]). Slower overall (no
/// batching), but it shows which kernels a step's device time goes to.
pub fn profiling() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| std::env::var("LOGAN_PROFILE").is_ok_and(|v| !v.is_empty() && v != "0"))
}

/// Whether `LOGAN_PROFILE=shapes`: [`profiling`], with each kernel's time split by its
/// first six parameter words (for most kernels the shape: a product's m, n, k) and its
/// grid, so that one kernel's cost can be traced to the calls that make it.
pub fn profiling_shapes() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| std::env::var("LOGAN_PROFILE").is_ok_and(|v| v == "shapes"))
}

/// `name [words] [grid]` for [`profiling_shapes`], made 'static once per distinct key.
fn shape_key(name: &'static str, params: &[u32], groups: [u32; 3]) -> &'static str {
    static KEYS: OnceLock<Mutex<std::collections::HashSet<&'static str>>> = OnceLock::new();
    let key = format!("{name} {:?} {groups:?}", &params[..params.len().min(6)]);
    let mut keys = KEYS.get_or_init(Default::default).lock().unwrap();
    match keys.get(key.as_str()) {
        Some(k) => k,
        None => {
            let k: &'static str = Box::leak(key.into_boxed_str());
            keys.insert(k);
            k
        }
    }
}

/// Chooses the fused or the unfused path from now on (see [`fused`]).
pub fn set_fused(on: bool) {
    FUSED.store(if on { 2 } else { 1 }, Ordering::Relaxed);
}

/// How to pick the adapter.
#[derive(Debug, Clone, Default)]
pub struct DeviceOptions {
    /// Case-insensitive substring of the adapter name; `LOGAN_ADAPTER` when `None`.
    pub adapter: Option<String>,
}

/// A compute kernel: one WGSL file and one entry point.
#[derive(Debug, Clone, Copy)]
pub struct Kernel {
    pub name: &'static str,
    pub source: &'static str,
    pub entry: &'static str,
}

/// An empty kernel (`shaders/noop.wgsl`): the fixed cost of a dispatch, for benchmarks.
#[doc(hidden)]
pub const NOOP: Kernel = crate::kernel!("noop.wgsl", "noop");

/// Declares a kernel from a file in `shaders/`.
#[macro_export]
macro_rules! kernel {
    ($file:literal, $entry:literal) => {
        $crate::device::Kernel {
            name: concat!($file, "::", $entry),
            source: include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shaders/", $file)),
            entry: $entry,
        }
    };
    // A shader with parts appended (`shaders/part_*.wgsl`: helpers several shaders share,
    // or that differ by device), in this order.
    ($file:literal $(+ $part:literal)+, $entry:literal) => {
        $crate::device::Kernel {
            name: concat!($file, $("+", $part,)+ "::", $entry),
            source: concat!(
                include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shaders/", $file)),
                $(include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shaders/", $part)),)+
            ),
            entry: $entry,
        }
    };
}

const PARAM_SLOT: u64 = 256;
const PARAM_RING_SLOTS: u64 = 4096;
/// Pending dispatches before we submit anyway, so huge graphs do not grow one encoder
/// forever.
const MAX_PENDING_PASSES: usize = 2048;
/// One chunk of the uniform staging buffer: the largest uniform binding WebGPU
/// guarantees (and llvmpipe's limit).
pub const UNIFORM_CHUNK_BYTES: u64 = 65536;
/// Chunks in the uniform staging buffer, each bound on its own: kernels read an operand
/// of up to this many chunks (a 256 x 256 weight) from uniforms.
pub const UNIFORM_CHUNKS: u64 = 4;
/// Size of the uniform staging buffer.
pub const UNIFORM_STAGING_BYTES: u64 = UNIFORM_CHUNK_BYTES * UNIFORM_CHUNKS;

/// What is recorded and not yet submitted: consecutive dispatches share one compute pass
/// (wgpu still orders dependent dispatches inside it); a copy or clear ends the pass.
/// One pass instead of a pass per dispatch halves lavapipe's fixed cost per dispatch
/// (measured: about 78 against 38 us for 2,000 small dispatches).
struct Pending {
    // Declared before the encoder so that, when both go, the pass ends first.
    pass: Option<wgpu::ComputePass<'static>>,
    encoder: Option<wgpu::CommandEncoder>,
    passes: usize,
    param_slot: u64,
    last_op: &'static str,
    reuse: Reuse,
}

/// What the fused path keeps between dispatches: a training step records the same
/// dispatches with the same parameters on the same pooled buffers every time, so their
/// parameter uniforms and bind groups are made once and found again (ratchet's pools).
#[derive(Default)]
struct Reuse {
    /// Parameter words -> (page, offset) of a uniform slot holding them, written once.
    slots: HashMap<Vec<u32>, (usize, u64)>,
    pages: Vec<wgpu::Buffer>,
    next_slot: u64,
    binds: HashMap<BindKey, wgpu::BindGroup>,
}

/// A bind group's identity: the pipeline, the parameter slot, and (binding, buffer,
/// offset, size): the pieces of a split op bind ranges of one buffer.
#[derive(PartialEq, Eq, Hash)]
struct BindKey {
    pipeline: usize,
    slot: (usize, u64),
    buffers: Vec<(u32, wgpu::Buffer, u64, Option<u64>)>,
}

/// Parameter slots per uniform page, and pages before the slots are recycled (dropout
/// seeds and Adam's bias corrections change every step, so new contents keep coming).
const SLOTS_PER_PAGE: u64 = 4096;
const MAX_PAGES: usize = 4;
/// Cached bind groups before the cache starts over (each holds its buffers alive).
const MAX_BINDS: usize = 65536;

impl Pending {
    /// The encoder with no pass open, for copies and clears.
    fn encoder(&mut self, device: &wgpu::Device) -> &mut wgpu::CommandEncoder {
        self.pass = None;
        self.encoder.get_or_insert_with(|| {
            device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("step") })
        })
    }

    /// The open compute pass (begun on the encoder if there is none).
    fn pass(&mut self, device: &wgpu::Device) -> &mut wgpu::ComputePass<'static> {
        if self.pass.is_none() {
            let enc = self.encoder.get_or_insert_with(|| {
                device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("step") })
            });
            let pass =
                enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("step"), timestamp_writes: None });
            self.pass = Some(pass.forget_lifetime());
        }
        self.pass.as_mut().expect("just set")
    }
}

/// `size` bytes of a buffer from `offset` (`None`: to its end), as one binding.
#[derive(Debug, Clone, Copy)]
pub struct Binding<'a> {
    pub buffer: &'a wgpu::Buffer,
    pub offset: u64,
    pub size: Option<u64>,
}

impl<'a> Binding<'a> {
    pub fn whole(buffer: &'a wgpu::Buffer) -> Binding<'a> {
        Binding { buffer, offset: 0, size: None }
    }
    /// Bytes bound.
    pub fn len(&self) -> u64 {
        self.size.unwrap_or(self.buffer.size().saturating_sub(self.offset))
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Split thresholds below the adapter's, so tests reach the splitting paths at tiny
/// sizes: ops split their work as if a storage binding held at most `binding_bytes`
/// and a split-able reduction (a matrix product's K) could loop `loop_trips` times.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SplitLimits {
    pub binding_bytes: u64,
    pub loop_trips: u64,
}

thread_local! {
    // Per thread: tensors live on the thread that made them, and parallel tests must
    // not lower each other's limits.
    static SPLIT_LIMITS: Cell<Option<SplitLimits>> = const { Cell::new(None) };
}

/// Runs `f` with ops on this thread splitting their work at `limits` (or the adapter's,
/// where lower).
pub fn with_split_limits<R>(limits: SplitLimits, f: impl FnOnce() -> R) -> R {
    let prev = SPLIT_LIMITS.with(|l| l.replace(Some(limits)));
    let r = f();
    SPLIT_LIMITS.with(|l| l.set(prev));
    r
}

/// The lowered limits of [`with_split_limits`], if any.
pub fn split_limits_override() -> Option<SplitLimits> {
    SPLIT_LIMITS.with(|l| l.get())
}

/// Counters for tests and benchmarks.
#[derive(Debug, Default, Clone, Copy)]
pub struct Stats {
    pub buffers_created: u64,
    /// Bytes of every buffer created: the pool keeps them, so this is the device memory held.
    pub bytes_held: u64,
    pub bytes_live: u64,
    pub bytes_peak: u64,
    pub dispatches: u64,
    pub submits: u64,
    /// Bind groups created (on the fused path, cache misses only).
    pub bind_groups: u64,
}

pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    pipelines: Mutex<HashMap<String, Arc<wgpu::ComputePipeline>>>,
    modules: Mutex<HashMap<String, Arc<wgpu::ShaderModule>>>,
    /// Free buffers by (size, readback). Ordered sets, and `alloc` takes the first: the
    /// buffers a step gets then depend only on which are free, not on the order earlier
    /// steps released them, so a repeated step binds the same buffers and finds its
    /// cached bind groups.
    pool: Mutex<HashMap<(u64, bool), std::collections::BTreeSet<wgpu::Buffer>>>,
    pending: Mutex<Pending>,
    params: wgpu::Buffer,
    uniform_staging: Option<wgpu::Buffer>,
    errors: Arc<Mutex<Vec<String>>>,
    lost: Arc<Mutex<Option<String>>>,
    stats: Mutex<Stats>,
    by_kernel: Mutex<HashMap<&'static str, u64>>,
    /// With [`profiling`]: (seconds, dispatches) per kernel.
    kernel_secs: Mutex<HashMap<&'static str, (f64, u64)>>,
}

static GPU: OnceLock<std::result::Result<Gpu, EngineError>> = OnceLock::new();

/// Creates the device with these options; later calls return the existing one.
pub fn init(opts: &DeviceOptions) -> Result<&'static Gpu> {
    GPU.get_or_init(|| Gpu::new(opts)).as_ref().map_err(|e| e.clone())
}

/// The process's device (created with default options on first use).
pub fn gpu() -> Result<&'static Gpu> {
    init(&DeviceOptions::default())
}

const NO_ADAPTER: &str = "no GPU adapter found: install a Vulkan driver, or the CPU one with `apt-get install mesa-vulkan-drivers libvulkan1`";

fn type_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// Names of all adapters wgpu can see, for `logan-gpu info` and error messages.
pub fn list_adapters() -> Vec<wgpu::AdapterInfo> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all())).iter().map(|a| a.get_info()).collect()
}

impl Gpu {
    fn new(opts: &DeviceOptions) -> Result<Gpu> {
        // lavapipe complains loudly without a valid runtime dir; give it a private one.
        if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
            let dir = std::env::temp_dir().join(format!("logan-xdg-{}", std::process::id()));
            if std::fs::create_dir_all(&dir).is_ok() {
                #[cfg(unix)]
                {
                    use std::os::unix::fs::PermissionsExt;
                    let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
                }
                // SAFETY: called before any other thread of ours uses the environment.
                unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
            }
        }
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        if adapters.is_empty() {
            return Err(EngineError::NoAdapter(NO_ADAPTER.into()));
        }
        let wanted = opts.adapter.clone().or_else(|| std::env::var("LOGAN_ADAPTER").ok()).filter(|s| !s.is_empty());
        if let Some(w) = &wanted {
            let w = w.to_lowercase();
            adapters.retain(|a| a.get_info().name.to_lowercase().contains(&w));
            if adapters.is_empty() {
                let names: Vec<String> = list_adapters().into_iter().map(|i| i.name).collect();
                return Err(EngineError::NoAdapter(format!(
                    "no adapter matches '{w}'; available: {}",
                    names.join(", ")
                )));
            }
        }
        // Vulkan first among equals: it is the backend we test on.
        adapters.sort_by_key(|a| {
            let i = a.get_info();
            (type_rank(i.device_type), i.backend != wgpu::Backend::Vulkan)
        });
        let adapter = adapters.remove(0);
        let info = adapter.get_info();
        if info.device_type == wgpu::DeviceType::Cpu && info.backend == wgpu::Backend::Gl {
            // Measured: the EMD bench 2-3x slower than on lavapipe (Vulkan) on the same cores.
            eprintln!(
                "warning: running on {} through OpenGL (no Vulkan driver found), 2-3x slower than lavapipe: install it with `apt-get install mesa-vulkan-drivers libvulkan1`",
                info.name
            );
        }
        let limits = adapter.limits();
        // SUBGROUP: the CPU matmul kernel shares loads across lanes (ops/matmul.rs).
        let features = adapter.features() & (wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::SUBGROUP);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("logan"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| EngineError::NoAdapter(format!("could not open adapter '{}': {e}", info.name)))?;

        let errors = Arc::new(Mutex::new(Vec::new()));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().unwrap().push(e.to_string());
        }));
        let lost = Arc::new(Mutex::new(None));
        let lost_sink = lost.clone();
        device.set_device_lost_callback(move |reason, msg| {
            *lost_sink.lock().unwrap() = Some(format!("{reason:?}: {msg}"));
        });
        let params = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params-ring"),
            size: PARAM_SLOT * PARAM_RING_SLOTS,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        // A fixed uniform buffer that small operands are copied into, for kernels that
        // read them faster as uniforms (matmul_sg.wgsl on llvmpipe), bound as 64 KiB
        // chunks beside the parameters.
        let uniform_staging = (limits.max_uniform_buffer_binding_size as u64 >= UNIFORM_CHUNK_BYTES
            && limits.max_uniform_buffers_per_shader_stage as u64 > UNIFORM_CHUNKS)
            .then(|| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("uniform-staging"),
                    size: UNIFORM_STAGING_BYTES,
                    usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            });
        Ok(Gpu {
            device,
            queue,
            info,
            limits,
            features,
            pipelines: Mutex::new(HashMap::new()),
            modules: Mutex::new(HashMap::new()),
            pool: Mutex::new(HashMap::new()),
            pending: Mutex::new(Pending {
                pass: None,
                encoder: None,
                passes: 0,
                param_slot: 0,
                last_op: "",
                reuse: Reuse::default(),
            }),
            params,
            uniform_staging,
            errors,
            lost,
            stats: Mutex::new(Stats::default()),
            by_kernel: Mutex::new(HashMap::new()),
            kernel_secs: Mutex::new(HashMap::new()),
        })
    }

    pub fn stats(&self) -> Stats {
        *self.stats.lock().unwrap()
    }

    /// Dispatches recorded so far per kernel (`file::entry`), most first.
    pub fn dispatches_by_kernel(&self) -> Vec<(&'static str, u64)> {
        let mut v: Vec<_> = self.by_kernel.lock().unwrap().iter().map(|(k, n)| (*k, *n)).collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(b.0)));
        v
    }

    /// With [`profiling`] on: seconds and dispatches per kernel (`file::entry`) so far,
    /// most time first; empty otherwise.
    pub fn kernel_times(&self) -> Vec<(&'static str, f64, u64)> {
        let mut v: Vec<_> = self.kernel_secs.lock().unwrap().iter().map(|(k, &(t, n))| (*k, t, n)).collect();
        v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(b.0)));
        v
    }

    /// Forgets the [`Gpu::kernel_times`] so far.
    pub fn reset_kernel_times(&self) {
        self.kernel_secs.lock().unwrap().clear();
    }

    pub fn reset_peak(&self) {
        let mut s = self.stats.lock().unwrap();
        s.bytes_peak = s.bytes_live;
    }

    /// The uniform staging buffer ([`UNIFORM_STAGING_BYTES`], bound in chunks of
    /// [`UNIFORM_CHUNK_BYTES`]), where the device allows uniform bindings that large and
    /// that many of them. Fill it with [`Gpu::dispatch_after_copy`]: recorded
    /// commands run in order, so each dispatch sees the copy recorded just before it.
    pub(crate) fn uniform_staging(&self) -> Option<&wgpu::Buffer> {
        self.uniform_staging.as_ref()
    }

    /// The staging buffer's chunks at bindings 8 .. 11 (`bu0` .. in `shaders/matmul_sg.wgsl`):
    /// all of them, as the kernel's layout has them all.
    pub(crate) fn uniform_chunk_bindings<'a>(&self, staging: &'a wgpu::Buffer) -> Vec<(u32, Binding<'a>)> {
        (0..UNIFORM_CHUNKS)
            .map(|c| {
                let offset = c * UNIFORM_CHUNK_BYTES;
                (8 + c as u32, Binding { buffer: staging, offset, size: Some(UNIFORM_CHUNK_BYTES) })
            })
            .collect()
    }

    /// Largest buffer range a kernel may bind.
    pub fn max_binding(&self) -> u64 {
        self.limits.max_storage_buffer_binding_size.min(self.limits.max_buffer_size)
    }

    /// Largest tensor: one buffer, bound by ops in ranges of at most [`Gpu::split_binding`].
    pub fn max_buffer(&self) -> u64 {
        self.limits.max_buffer_size
    }

    /// The most bytes an op binds at once: [`Gpu::max_binding`], or a lower test
    /// override ([`with_split_limits`]).
    pub fn split_binding(&self) -> u64 {
        let dev = self.max_binding();
        split_limits_override().map_or(dev, |l| l.binding_bytes.clamp(4, dev))
    }

    /// Byte alignment of a binding's offset (at least 16, for vec4 views).
    pub fn binding_alignment(&self) -> u64 {
        (self.limits.min_storage_buffer_offset_alignment as u64).max(16)
    }

    /// Turns captured wgpu errors into one engine error naming the op that ran last.
    pub fn check(&self) -> Result<()> {
        if let Some(m) = self.lost.lock().unwrap().clone() {
            return Err(EngineError::DeviceLost(m));
        }
        let mut errs = self.errors.lock().unwrap();
        if let Some(first) = errs.first().cloned() {
            errs.clear();
            let op = self.pending.lock().unwrap().last_op;
            return Err(EngineError::Device { op: op.to_string(), msg: first });
        }
        Ok(())
    }

    /// Takes a storage buffer of at least `bytes` from the pool, or creates one.
    pub(crate) fn alloc(&self, bytes: u64, name: &str, readback: bool) -> Result<wgpu::Buffer> {
        let size = bytes.max(4).div_ceil(256) * 256;
        // Ops bind a large tensor in ranges (ops/split.rs); one buffer is the limit.
        if bytes > self.max_buffer() {
            return Err(EngineError::TooLarge { tensor: name.into(), bytes, limit: self.max_buffer() });
        }
        if let Some(b) = self.pool.lock().unwrap().get_mut(&(size, readback)).and_then(|v| v.pop_first()) {
            self.account(size as i64, false);
            return Ok(b);
        }
        let usage = if readback {
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST
        } else {
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST
        };
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(name),
            size,
            usage,
            mapped_at_creation: false,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(EngineError::Device {
                op: format!("allocating '{name}' ({bytes} bytes)"),
                msg: format!("{e} (use a smaller batch or point count)"),
            });
        }
        self.account(size as i64, true);
        Ok(buf)
    }

    fn account(&self, delta: i64, created: bool) {
        let mut s = self.stats.lock().unwrap();
        s.bytes_live = (s.bytes_live as i64 + delta).max(0) as u64;
        s.bytes_peak = s.bytes_peak.max(s.bytes_live);
        if created {
            s.buffers_created += 1;
            s.bytes_held += delta.max(0) as u64;
        }
    }

    /// Returns a buffer to the pool. Safe while recorded commands still use it: queue
    /// order keeps later writers behind earlier readers.
    pub(crate) fn release(&self, buf: wgpu::Buffer, readback: bool) {
        let size = buf.size();
        self.account(-(size as i64), false);
        self.pool.lock().unwrap().entry((size, readback)).or_default().insert(buf);
    }

    /// Whether kernels read their parameters (binding 0) as a read-only storage buffer:
    /// on llvmpipe. lavapipe inlines uniform values that steer loops and compiles the
    /// shader again at dispatches (Mesa 22.3: 10-30 ms each for the fused layer at 4-24
    /// rows, against 0.2 ms from storage; the same speed at large shapes).
    pub(crate) fn params_in_storage(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    fn pipeline(&self, k: &Kernel, constants: &[(&str, f64)]) -> Arc<wgpu::ComputePipeline> {
        let mut key = k.name.to_string();
        for (n, v) in constants {
            key.push_str(&format!("|{n}={v}"));
        }
        if let Some(p) = self.pipelines.lock().unwrap().get(&key) {
            return p.clone();
        }
        let file = k.name.split("::").next().unwrap_or(k.name);
        let module = self
            .modules
            .lock()
            .unwrap()
            .entry(file.to_string())
            .or_insert_with(|| {
                let source = if self.params_in_storage() {
                    // Both rewrites are for llvmpipe, the one CPU adapter we know.
                    std::borrow::Cow::Owned(unguarded_sqdist(&params_as_storage(k.source)))
                } else {
                    std::borrow::Cow::Borrowed(k.source)
                };
                Arc::new(self.device.create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(file),
                    source: wgpu::ShaderSource::Wgsl(source),
                }))
            })
            .clone();
        let p = Arc::new(self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(k.name),
            layout: None,
            module: &module,
            entry_point: Some(k.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants,
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        }));
        self.pipelines.lock().unwrap().insert(key, p.clone());
        p
    }

    /// Records one dispatch. Binding 0 is the uniform `params` (at most 64 words), the
    /// others are `(binding, buffer)` pairs: exactly those the entry point uses.
    /// Nothing runs until [`Gpu::flush`] or a read.
    pub fn dispatch(
        &self,
        k: &Kernel,
        constants: &[(&str, f64)],
        params: &[u32],
        buffers: &[(u32, &wgpu::Buffer)],
        groups: [u32; 3],
    ) -> Result<()> {
        let bound: Vec<(u32, Binding)> = buffers.iter().map(|&(i, b)| (i, Binding::whole(b))).collect();
        self.dispatch_after_copy(k, constants, params, &bound, groups, None)
    }

    /// [`Gpu::dispatch`] with buffer ranges (the pieces of a split op, ops/split.rs).
    pub fn dispatch_bound(
        &self,
        k: &Kernel,
        constants: &[(&str, f64)],
        params: &[u32],
        buffers: &[(u32, Binding)],
        groups: [u32; 3],
    ) -> Result<()> {
        self.dispatch_after_copy(k, constants, params, buffers, groups, None)
    }

    /// [`Gpu::dispatch_bound`], first copying `bytes` from `src` to the start of `dst`,
    /// recorded together so that no other thread's commands land between the two (`dst`
    /// may be a shared buffer such as the uniform staging one).
    pub(crate) fn dispatch_after_copy(
        &self,
        k: &Kernel,
        constants: &[(&str, f64)],
        params: &[u32],
        buffers: &[(u32, Binding)],
        groups: [u32; 3],
        copy: Option<(Binding, &wgpu::Buffer, u64)>,
    ) -> Result<()> {
        if groups.contains(&0) {
            return Ok(());
        }
        let max = self.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            return Err(EngineError::Device {
                op: k.name.into(),
                msg: format!("dispatch of {groups:?} workgroups exceeds the limit {max}"),
            });
        }
        // An op that could not split its work: a clear error rather than wgpu's.
        if let Some((i, b)) = buffers.iter().find(|(_, b)| b.len() > self.max_binding()) {
            return Err(EngineError::Device {
                op: k.name.into(),
                msg: format!(
                    "binding {i} is {} bytes, more than the adapter's {} bytes per storage binding, and this op does not split its work",
                    b.len(),
                    self.max_binding()
                ),
            });
        }
        let pipeline = self.pipeline(k, constants);
        let mut pending = self.pending.lock().unwrap();
        if pending.param_slot >= PARAM_RING_SLOTS || pending.passes >= MAX_PENDING_PASSES {
            self.submit_locked(&mut pending);
        }
        let bind = if fused() {
            self.cached_bind_group(&mut pending, k, &pipeline, params, buffers)
        } else {
            let offset = pending.param_slot * PARAM_SLOT;
            pending.param_slot += 1;
            let mut bytes = [0u32; (PARAM_SLOT / 4) as usize];
            bytes[..params.len()].copy_from_slice(params);
            self.queue.write_buffer(&self.params, offset, bytemuck::cast_slice(&bytes));
            self.create_bind_group(k, &pipeline, (&self.params, offset), buffers)
        };
        if let Some((src, dst, bytes)) = copy {
            pending.encoder(&self.device).copy_buffer_to_buffer(src.buffer, src.offset, dst, 0, bytes);
        }
        let pass = pending.pass(&self.device);
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bind, &[]);
        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        pending.passes += 1;
        pending.last_op = k.name;
        self.stats.lock().unwrap().dispatches += 1;
        *self.by_kernel.lock().unwrap().entry(k.name).or_default() += 1;
        if profiling() {
            // Every dispatch waits for the previous one, so this submit holds only it and
            // the copies recorded since.
            let t = std::time::Instant::now();
            self.submit_locked(&mut pending);
            drop(pending);
            let _ = self.device.poll(wgpu::PollType::wait_indefinitely());
            let mut times = self.kernel_secs.lock().unwrap();
            let key = if profiling_shapes() { shape_key(k.name, params, groups) } else { k.name };
            let e = times.entry(key).or_insert((0.0, 0));
            e.0 += t.elapsed().as_secs_f64();
            e.1 += 1;
        }
        Ok(())
    }

    fn create_bind_group(
        &self,
        k: &Kernel,
        pipeline: &wgpu::ComputePipeline,
        (params, offset): (&wgpu::Buffer, u64),
        buffers: &[(u32, Binding)],
    ) -> wgpu::BindGroup {
        let layout = pipeline.get_bind_group_layout(0);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: params,
                offset,
                size: wgpu::BufferSize::new(PARAM_SLOT),
            }),
        }];
        for (binding, b) in buffers {
            entries.push(wgpu::BindGroupEntry {
                binding: *binding,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: b.buffer,
                    offset: b.offset,
                    size: b.size.and_then(wgpu::BufferSize::new),
                }),
            });
        }
        self.stats.lock().unwrap().bind_groups += 1;
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(k.name),
            layout: &layout,
            entries: &entries,
        })
    }

    /// The bind group of a dispatch on the fused path: its parameters in a uniform slot
    /// found by content (written once), the group found by (pipeline, slot, buffers).
    fn cached_bind_group(
        &self,
        pending: &mut Pending,
        k: &Kernel,
        pipeline: &Arc<wgpu::ComputePipeline>,
        params: &[u32],
        buffers: &[(u32, Binding)],
    ) -> wgpu::BindGroup {
        let slot = match pending.reuse.slots.get(params) {
            Some(s) => *s,
            None => {
                if pending.reuse.next_slot >= SLOTS_PER_PAGE * MAX_PAGES as u64 {
                    // Slots are about to be rewritten: what was recorded reading them
                    // goes first (a write lands before the next submit's commands).
                    self.submit_locked(pending);
                    pending.reuse.slots.clear();
                    pending.reuse.next_slot = 0;
                }
                let (page, offset) = (
                    (pending.reuse.next_slot / SLOTS_PER_PAGE) as usize,
                    pending.reuse.next_slot % SLOTS_PER_PAGE * PARAM_SLOT,
                );
                pending.reuse.next_slot += 1;
                if page == pending.reuse.pages.len() {
                    pending.reuse.pages.push(self.device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("param-slots"),
                        size: PARAM_SLOT * SLOTS_PER_PAGE,
                        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                        mapped_at_creation: false,
                    }));
                }
                let mut bytes = [0u32; (PARAM_SLOT / 4) as usize];
                bytes[..params.len()].copy_from_slice(params);
                self.queue.write_buffer(&pending.reuse.pages[page], offset, bytemuck::cast_slice(&bytes));
                pending.reuse.slots.insert(params.to_vec(), (page, offset));
                (page, offset)
            }
        };
        let key = BindKey {
            pipeline: Arc::as_ptr(pipeline) as usize,
            slot,
            buffers: buffers.iter().map(|(i, b)| (*i, b.buffer.clone(), b.offset, b.size)).collect(),
        };
        if let Some(b) = pending.reuse.binds.get(&key) {
            return b.clone();
        }
        if pending.reuse.binds.len() >= MAX_BINDS {
            pending.reuse.binds.clear();
        }
        let bind = self.create_bind_group(k, pipeline, (&pending.reuse.pages[slot.0], slot.1), buffers);
        pending.reuse.binds.insert(key, bind.clone());
        bind
    }

    /// Records a zero fill of a buffer.
    pub(crate) fn clear(&self, buf: &wgpu::Buffer) {
        let mut pending = self.pending.lock().unwrap();
        pending.encoder(&self.device).clear_buffer(buf, 0, None);
    }

    /// Records a copy of `bytes` from `src` at `src_offset` to `dst` at `dst_offset`.
    pub(crate) fn copy_at(&self, src: &wgpu::Buffer, src_offset: u64, dst: &wgpu::Buffer, dst_offset: u64, bytes: u64) {
        if bytes == 0 {
            return;
        }
        let mut pending = self.pending.lock().unwrap();
        pending.encoder(&self.device).copy_buffer_to_buffer(src, src_offset, dst, dst_offset, bytes);
    }

    /// Records a zero fill of `bytes` of a buffer from `offset`.
    pub(crate) fn clear_range(&self, buf: &wgpu::Buffer, offset: u64, bytes: u64) {
        if bytes == 0 {
            return;
        }
        let mut pending = self.pending.lock().unwrap();
        pending.encoder(&self.device).clear_buffer(buf, offset, Some(bytes));
    }

    fn submit_locked(&self, pending: &mut Pending) {
        pending.pass = None;
        if let Some(enc) = pending.encoder.take() {
            self.queue.submit([enc.finish()]);
            self.stats.lock().unwrap().submits += 1;
        }
        pending.passes = 0;
        pending.param_slot = 0;
    }

    /// Submits everything recorded so far (does not wait).
    pub fn flush(&self) {
        let mut pending = self.pending.lock().unwrap();
        self.submit_locked(&mut pending);
    }

    /// Submits and waits for the device to finish; reports captured errors.
    pub fn sync(&self) -> Result<()> {
        self.flush();
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| EngineError::DeviceLost(e.to_string()))?;
        self.check()
    }

    /// Writes host data into a buffer, ordered after all work recorded so far.
    pub(crate) fn upload(&self, buf: &wgpu::Buffer, data: &[u8]) {
        self.upload_at(buf, 0, data);
    }

    /// [`Gpu::upload`] from byte `offset` of the buffer.
    pub(crate) fn upload_at(&self, buf: &wgpu::Buffer, offset: u64, data: &[u8]) {
        // write_buffer lands before the *next* submit's commands, so recorded work that
        // still reads this (pooled) buffer's old contents must be submitted first.
        self.flush();
        if !data.is_empty() {
            self.queue.write_buffer(buf, offset, data);
        }
    }

    /// Copies `bytes` of a buffer from byte `offset` back to the host (submits and waits).
    pub(crate) fn download_at(&self, buf: &wgpu::Buffer, offset: u64, bytes: u64, name: &str) -> Result<Vec<u8>> {
        if bytes == 0 {
            return Ok(Vec::new());
        }
        let staging = self.alloc(bytes, name, true)?;
        self.copy_at(buf, offset, &staging, 0, bytes.div_ceil(4) * 4);
        self.flush();
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, 0..bytes.div_ceil(4) * 4, move |r| {
            let _ = tx.send(r);
        });
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| EngineError::DeviceLost(e.to_string()))?;
        self.check()?;
        rx.recv()
            .map_err(|e| EngineError::DeviceLost(e.to_string()))?
            .map_err(|e| EngineError::Device { op: format!("reading '{name}'"), msg: e.to_string() })?;
        let out = {
            let view = staging
                .get_mapped_range(0..bytes.div_ceil(4) * 4)
                .map_err(|e| EngineError::Device { op: format!("reading '{name}'"), msg: e.to_string() })?;
            view[..bytes as usize].to_vec()
        };
        staging.unmap();
        self.release(staging, true);
        Ok(out)
    }
}

/// Loop trips after which llvmpipe ends every loop of a shader invocation (Mesa gallivm
/// `LP_MAX_TGSI_LOOP_ITERATIONS`).
pub const LLVMPIPE_LOOP_TRIPS: u64 = 65_535;

/// Loop trips one invocation may make on this adapter before the driver silently ends
/// its loops: llvmpipe (lavapipe) stops every loop of a shader invocation once all its
/// loops together made [`LLVMPIPE_LOOP_TRIPS`] trips. `None`: no such limit known. CPU adapters are all treated as llvmpipe.
pub fn loop_trip_limit() -> Result<Option<u64>> {
    Ok((gpu()?.info.device_type == wgpu::DeviceType::Cpu).then_some(LLVMPIPE_LOOP_TRIPS))
}

/// Errors when a kernel's invocations would loop more often than [`loop_trip_limit`].
pub fn check_loop_trips(op: &str, trips: u64) -> Result<()> {
    match loop_trip_limit()? {
        Some(limit) if trips >= limit => Err(EngineError::LoopLimit { op: op.to_string(), trips, limit }),
        _ => Ok(()),
    }
}

/// Workgroup counts for `n` invocations of `wg` threads, split over x and y so no
/// dimension passes the 65,535 limit. Shaders compute `i = gid.x + gid.y * nwg.x * wg`.
pub fn grid(n: u64, wg: u32) -> [u32; 3] {
    let groups = n.div_ceil(wg as u64);
    if groups <= 65535 {
        [groups as u32, 1, 1]
    } else {
        let y = groups.div_ceil(65535);
        [groups.div_ceil(y) as u32, y as u32, 1]
    }
}

/// The declaration every kernel gives its parameters at binding 0.
pub const PARAMS_UNIFORM: &str = "@group(0) @binding(0) var<uniform> p: Params;";

/// The declaration `shaders/part_sqdist.wgsl` gives its guard against fma contraction.
pub const SQDIST_GUARDED: &str = "const SQDIST_GUARD: bool = true;";

/// A kernel's source with `part_sqdist.wgsl`'s products left unguarded: for llvmpipe,
/// whose JIT code rounds every product on its own (it has no fused multiply-add, even for
/// WGSL `fma()`), so the guard's ORs only cost time there; the same bits either way (the
/// auction tests compare the device with the CPU reference bit for bit).
pub fn unguarded_sqdist(source: &str) -> String {
    source.replace(SQDIST_GUARDED, "const SQDIST_GUARD: bool = false;")
}

/// A kernel's source with its parameters read from a read-only storage buffer instead of
/// a uniform one (the same bytes bound; see [`Gpu::params_in_storage`]).
pub fn params_as_storage(source: &str) -> String {
    source.replace(PARAMS_UNIFORM, "@group(0) @binding(0) var<storage, read> p: Params;")
}
