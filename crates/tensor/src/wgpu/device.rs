//! The wgpu device: adapter selection, buffers, the pipeline cache and the pending command stream.
//!
//! Ops record their dispatches into one pending command encoder; it is submitted every
//! `FLUSH_EVERY` dispatches (so the GPU starts early) and whenever the host reads a buffer. Reads
//! block on `device.poll`. wgpu reports validation and out-of-memory errors asynchronously; they are
//! captured (instead of wgpu's default panic) and returned from the next synchronisation point.
//!
//! Buffer pool: `alloc` rounds requests up to a size class (four per power of two, so at most 25%
//! slack) and hands out a free buffer of that class when the pool has one, cleared to zero in the
//! command stream (so it still reads as freshly allocated, and the clear is ordered after every
//! recorded use of its previous owner). A tensor's storage returns its buffer to the pool when
//! dropped. After the first training step, identical steps therefore create no new storage
//! buffers. `memory_stats` reports live, cached and peak bytes and the creation count;
//! `release_cached` frees the cached buffers.

use super::shaders::Shader;
use crate::{Error, Result};
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use wgpu::util::DeviceExt;

/// Dispatches recorded before the pending encoder is submitted.
const FLUSH_EVERY: usize = 64;

/// A handle to a wgpu adapter, device and queue; clones share them.
#[derive(Clone)]
pub struct WgpuDevice(Arc<Inner>);

struct Inner {
    id: usize,
    info: wgpu::AdapterInfo,
    limits: wgpu::Limits,
    device: wgpu::Device,
    queue: wgpu::Queue,
    // Kept alive for the lifetime of the device.
    _adapter: wgpu::Adapter,
    _instance: wgpu::Instance,
    // Shader modules by family; also serialises compilation, whose error scopes live on a stack
    // shared by every thread using the device.
    modules: Mutex<HashMap<&'static str, wgpu::ShaderModule>>,
    kernels: Mutex<HashMap<(&'static str, &'static str), Arc<Kernel>>>,
    pending: Mutex<Pending>,
    error: Arc<Mutex<Option<String>>>,
    checks: Mutex<Vec<Check>>,
    pool: Arc<Pool>,
    /// Per-kernel wall time when `LGAA_WGPU_PROFILE` is set (see [`WgpuDevice::profile`]).
    profile: Option<Mutex<HashMap<String, KernelTime>>>,
}

/// Calls and wall time of one kernel (`shader::entry`) under `LGAA_WGPU_PROFILE`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KernelTime {
    pub kernel: String,
    pub calls: usize,
    pub seconds: f64,
}

/// Free storage buffers by size class, and the device's memory accounting. Shared with every
/// tensor storage of the device, which gives its buffer back on drop.
#[derive(Default)]
struct Pool {
    inner: Mutex<PoolInner>,
}

#[derive(Default)]
struct PoolInner {
    free: HashMap<u64, Vec<wgpu::Buffer>>,
    stats: MemoryStats,
}

/// Storage-buffer accounting of one device (bytes are whole buffers, size classes included;
/// uniform and staging buffers are not counted).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MemoryStats {
    /// Storage buffers created since the device opened (pool misses).
    pub created: usize,
    /// Allocations served from the pool.
    pub reused: usize,
    /// Bytes of buffers held now (by tensors and by kernels' scratch).
    pub live_bytes: u64,
    /// Bytes of free buffers kept in the pool for reuse.
    pub cached_bytes: u64,
    /// Highest `live_bytes + cached_bytes` since the device opened or `reset_peak`.
    pub peak_bytes: u64,
}

impl PoolInner {
    fn bump_peak(&mut self) {
        let held = self.stats.live_bytes + self.stats.cached_bytes;
        self.stats.peak_bytes = self.stats.peak_bytes.max(held);
    }
}

impl Pool {
    fn hold(&self, size: u64) {
        let mut p = lock(&self.inner);
        p.stats.live_bytes += size;
        p.bump_peak();
    }

    /// A freed buffer: kept for reuse when its size is a size class (every `alloc` buffer but an
    /// exact-size one past the binding limit is released).
    fn give_back(&self, buffer: wgpu::Buffer) {
        let mut p = lock(&self.inner);
        let size = buffer.size();
        p.stats.live_bytes -= size;
        if size_class(size) == size {
            p.stats.cached_bytes += size;
            p.free.entry(size).or_default().push(buffer);
        }
    }
}

/// A storage buffer of a device (a tensor's, or a kernel's scratch): returned to the device's pool
/// when dropped. Dereferences to the `wgpu::Buffer`.
pub struct DeviceBuffer {
    buffer: wgpu::Buffer,
    pool: Arc<Pool>,
}

impl std::ops::Deref for DeviceBuffer {
    type Target = wgpu::Buffer;
    fn deref(&self) -> &wgpu::Buffer {
        &self.buffer
    }
}

impl Drop for DeviceBuffer {
    fn drop(&mut self) {
        self.pool.give_back(self.buffer.clone());
    }
}

/// Smallest pooled size: tiny buffers (flags, scalars) share one class.
const MIN_CLASS: u64 = 256;

/// The size class of a `bytes`-byte request: four classes per power of two (256, 320, 384, 448,
/// 512, 640, …), all multiples of 4.
fn size_class(bytes: u64) -> u64 {
    let b = bytes.max(MIN_CLASS);
    let step = 1u64 << (63 - b.leading_zeros() - 2);
    b.div_ceil(step) * step
}

/// A condition a kernel could only record (e.g. an out-of-range index): two u32 words written by
/// the kernel, `[any, largest bad value]`, checked at the next synchronisation point.
struct Check {
    flags: DeviceBuffer,
    /// The verdict on the two words read back.
    verdict: Verdict,
}

/// How a deferred check judges its two flag words once they are read back.
pub type Verdict = Box<dyn FnOnce([u32; 2]) -> Result<()> + Send>;

struct Kernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

#[derive(Default)]
struct Pending {
    encoder: Option<wgpu::CommandEncoder>,
    dispatches: usize,
}

/// A buffer bound to a kernel: its `@binding` slot in group 0 (the parameters are slot 0).
pub(crate) struct Bind<'a>(pub u32, pub &'a wgpu::Buffer);

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding one of these locks leaves no broken invariant behind.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn type_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    }
}

static NEXT_ID: AtomicUsize = AtomicUsize::new(0);
/// Device-to-host reads of every device of the process (see [`WgpuDevice::readbacks`]).
static READBACKS: AtomicUsize = AtomicUsize::new(0);

type MapResult = std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>;

/// Starts mapping `staging` for reading; the receiver yields once a poll has completed it.
fn map_read(staging: &wgpu::Buffer) -> MapResult {
    let (tx, rx) = std::sync::mpsc::channel();
    staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    rx
}

/// The first failed check among `list`, whose flags were copied to `staging` (already polled);
/// every verdict runs (some also record what they saw).
fn eval_checks(staging: &wgpu::Buffer, list: Vec<Check>, rx: MapResult) -> Result<()> {
    rx.recv()
        .map_err(|_| Error::Wgpu("checks: the map callback never ran".into()))?
        .map_err(|e| Error::Wgpu(format!("checks readback: {e}")))?;
    let words: Vec<u32> = bytemuck::pod_collect_to_vec(&staging.slice(..).get_mapped_range());
    staging.unmap();
    let mut first = Ok(());
    for (c, w) in list.into_iter().zip(words.chunks_exact(2)) {
        let r = (c.verdict)([w[0], w[1]]);
        if first.is_ok() {
            first = r;
        }
    }
    first
}

/// Whether `LGAA_WGPU_PROFILE` asks for kernel timing (set, not empty, not `0`).
fn profile_from_env() -> bool {
    std::env::var_os("LGAA_WGPU_PROFILE").is_some_and(|v| !v.is_empty() && v != "0")
}

impl WgpuDevice {
    /// Opens a new device. With `LGAA_ADAPTER` set, the first adapter whose name contains it
    /// (case-insensitively) is used; otherwise the first adapter, hardware GPUs before software ones.
    /// The device gets the adapter's own limits, not WebGPU's defaults; `LGAA_WGPU_MAX_BINDING`
    /// (bytes) lowers its per-binding limit, which exercises the chunked paths of ops on tensors
    /// past it (see [`WgpuDevice::with_binding_limit`]); `LGAA_WGPU_PROFILE` (not empty or `0`)
    /// times every kernel (see [`WgpuDevice::profile`]).
    pub fn new() -> Result<WgpuDevice> {
        let binding = match std::env::var("LGAA_WGPU_MAX_BINDING") {
            Ok(v) if !v.is_empty() => Some(v.trim().parse::<u64>().map_err(|_| {
                Error::Wgpu(format!(
                    "LGAA_WGPU_MAX_BINDING={v:?} is not a byte count (e.g. 1048576)"
                ))
            })?),
            _ => None,
        };
        WgpuDevice::open(binding, None, profile_from_env())
    }

    /// Opens a new device (as [`WgpuDevice::new`]) whose `max_storage_buffer_binding_size` is at
    /// most `bytes` (at least 4 KiB): a buffer bigger than that can hold a tensor but no kernel may
    /// bind it, so ops work on such tensors in chunks. Tests use it to run the chunked paths on
    /// small tensors.
    pub fn with_binding_limit(bytes: u64) -> Result<WgpuDevice> {
        WgpuDevice::open(Some(bytes), None, profile_from_env())
    }

    /// Opens a new device (as [`WgpuDevice::with_binding_limit`]) whose `max_buffer_size` is also
    /// at most `buffer_bytes`: tests use it to reach the "no such buffer" error on adapters whose
    /// own limit is past what a test can address.
    pub fn with_buffer_limits(binding_bytes: u64, buffer_bytes: u64) -> Result<WgpuDevice> {
        WgpuDevice::open(Some(binding_bytes), Some(buffer_bytes), profile_from_env())
    }

    /// Opens a new device (as [`WgpuDevice::new`] without `LGAA_WGPU_MAX_BINDING`) that times
    /// every kernel, as `LGAA_WGPU_PROFILE` does.
    pub fn with_profiling() -> Result<WgpuDevice> {
        WgpuDevice::open(None, None, true)
    }

    fn open(binding: Option<u64>, buffer: Option<u64>, profile: bool) -> Result<WgpuDevice> {
        if let Some(b) = binding {
            if b < 4096 {
                return Err(Error::Wgpu(format!(
                    "a per-binding limit of {b} bytes is below the 4096 the kernels need"
                )));
            }
        }
        let instance = wgpu::Instance::new(&wgpu::InstanceDescriptor::from_env_or_default());
        let mut adapters = instance.enumerate_adapters(wgpu::Backends::all());
        if adapters.is_empty() {
            return Err(Error::Wgpu(
                "no wgpu adapter found (Vulkan, Metal or DX12): install a GPU driver, or Mesa's software Vulkan driver \
                 lavapipe (`apt-get install mesa-vulkan-drivers`)"
                    .into(),
            ));
        }
        let names: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
        let adapter = match std::env::var("LGAA_ADAPTER") {
            Ok(want) if !want.is_empty() => {
                let w = want.to_lowercase();
                let i = names
                    .iter()
                    .position(|n| n.to_lowercase().contains(&w))
                    .ok_or_else(|| {
                        Error::Wgpu(format!(
                            "LGAA_ADAPTER={want:?} matches no adapter; available: {names:?}"
                        ))
                    })?;
                adapters.swap_remove(i)
            }
            _ => {
                // Stable sort: among adapters of one kind, the enumeration order decides.
                adapters.sort_by_key(|a| type_rank(a.get_info().device_type));
                adapters.swap_remove(0)
            }
        };
        let info = adapter.get_info();
        let mut limits = adapter.limits();
        if let Some(b) = binding {
            let b = b.min(u32::MAX as u64) as u32;
            limits.max_storage_buffer_binding_size = limits.max_storage_buffer_binding_size.min(b);
        }
        if let Some(b) = buffer {
            limits.max_buffer_size = limits.max_buffer_size.min(b.max(4096));
        }
        let desc = wgpu::DeviceDescriptor {
            label: Some("lgaa"),
            // Float atomics where the adapter has them (the rasterizer's gradient scatter; it falls
            // back to a compare-and-swap loop without).
            required_features: adapter.features() & wgpu::Features::SHADER_FLOAT32_ATOMIC,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc)).map_err(|e| {
            Error::Wgpu(format!(
                "requesting a device from adapter {:?}: {e}",
                info.name
            ))
        })?;
        let error: Arc<Mutex<Option<String>>> = Arc::default();
        let sink = error.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            lock(&sink).get_or_insert_with(|| e.to_string());
        }));
        Ok(WgpuDevice(Arc::new(Inner {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            info,
            limits,
            device,
            queue,
            _adapter: adapter,
            _instance: instance,
            modules: Mutex::default(),
            kernels: Mutex::default(),
            pending: Mutex::default(),
            error,
            checks: Mutex::default(),
            pool: Arc::default(),
            profile: profile.then(Mutex::default),
        })))
    }

    /// The process-wide device, opened on first use (the result, error included, is cached).
    pub fn default_device() -> Result<WgpuDevice> {
        static DEFAULT: OnceLock<std::result::Result<WgpuDevice, String>> = OnceLock::new();
        DEFAULT
            .get_or_init(|| {
                WgpuDevice::new().map_err(|e| match e {
                    Error::Wgpu(m) => m,
                    e => e.to_string(),
                })
            })
            .clone()
            .map_err(Error::Wgpu)
    }

    /// How many device-to-host reads (each one waits for the queue) the process has made so far,
    /// over all devices: a diagnostic for counting the round trips of a piece of work.
    pub fn readbacks() -> usize {
        READBACKS.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Whether both handles refer to the same device.
    pub fn same(&self, other: &WgpuDevice) -> bool {
        self.0.id == other.0.id
    }

    /// The adapter's name (e.g. "llvmpipe (LLVM 15.0.7, 256 bits)" for lavapipe).
    pub fn name(&self) -> String {
        self.0.info.name.clone()
    }

    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.0.info
    }

    pub fn limits(&self) -> &wgpu::Limits {
        &self.0.limits
    }

    /// The raw wgpu device and queue, for crates that bring their own kernels (the rasterizer).
    /// Work they submit is ordered after this handle's pending work only once `flush` was called.
    pub fn wgpu_device(&self) -> &wgpu::Device {
        &self.0.device
    }

    pub fn wgpu_queue(&self) -> &wgpu::Queue {
        &self.0.queue
    }

    /// Submits the pending command stream.
    pub fn flush(&self) {
        let mut p = lock(&self.0.pending);
        self.submit_locked(&mut p, None);
    }

    /// Submits pending work and waits for the GPU to finish it.
    pub fn synchronize(&self) -> Result<()> {
        let mut enc = self
            .0
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        let checks = self.copy_checks(&mut enc);
        {
            let mut p = lock(&self.0.pending);
            self.submit_locked(&mut p, Some(enc));
        }
        let rx = checks.as_ref().map(|(staging, _)| map_read(staging));
        self.0
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Wgpu(format!("poll: {e:?}")))?;
        self.check()?;
        match (checks, rx) {
            (Some((staging, list)), Some(rx)) => eval_checks(&staging, list, rx),
            _ => Ok(()),
        }
    }

    /// A zeroed two-word flag buffer for a kernel that validates data it cannot report on (see
    /// `Check`); `defer_check` registers it once the dispatch is recorded.
    pub(crate) fn check_flags(&self) -> Result<DeviceBuffer> {
        self.alloc("check flags", 8)
    }

    /// Registers `flags` (from `check_flags`, written by a recorded dispatch of `op`): if the
    /// kernel saw an index ≥ `bound`, the next synchronisation point returns an error naming it.
    pub(crate) fn defer_check(&self, flags: DeviceBuffer, op: &'static str, bound: usize) {
        self.defer_verdict(
            flags,
            Box::new(move |w| {
                if w[0] == 0 {
                    return Ok(());
                }
                Err(Error::arg(
                    op,
                    format!(
                        "index {} out of range for size {bound} (found by the wgpu kernel; reported at the next synchronisation)",
                        w[1]
                    ),
                ))
            }),
        );
    }

    /// Registers `flags` (two u32 words written by recorded dispatches) to be read back with the
    /// next synchronisation or read, where `verdict` judges them: its error is that read's error.
    pub fn defer_verdict(&self, flags: DeviceBuffer, verdict: Verdict) {
        lock(&self.0.checks).push(Check { flags, verdict });
    }

    /// Takes the registered checks and records copies of their flags into one staging buffer.
    fn copy_checks(&self, enc: &mut wgpu::CommandEncoder) -> Option<(wgpu::Buffer, Vec<Check>)> {
        let list = std::mem::take(&mut *lock(&self.0.checks));
        if list.is_empty() {
            return None;
        }
        let staging = self.0.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("lgaa checks"),
            size: 8 * list.len() as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        for (i, c) in list.iter().enumerate() {
            enc.copy_buffer_to_buffer(&c.flags, 0, &staging, 8 * i as u64, 8);
        }
        Some((staging, list))
    }

    /// The pending command encoder (opened on first use since the last submission).
    fn encoder<'a>(&self, p: &'a mut Pending) -> &'a mut wgpu::CommandEncoder {
        p.encoder.get_or_insert_with(|| {
            self.0
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("lgaa ops"),
                })
        })
    }

    fn submit_locked(&self, p: &mut Pending, extra: Option<wgpu::CommandEncoder>) {
        let mut buffers = vec![];
        if let Some(enc) = p.encoder.take() {
            buffers.push(enc.finish());
        }
        if let Some(enc) = extra {
            buffers.push(enc.finish());
        }
        p.dispatches = 0;
        if !buffers.is_empty() {
            self.0.queue.submit(buffers);
        }
    }

    /// The first asynchronous wgpu error since the last check.
    fn check(&self) -> Result<()> {
        match lock(&self.0.error).take() {
            Some(e) => Err(Error::Wgpu(e)),
            None => Ok(()),
        }
    }

    /// Whether one storage buffer of `bytes` bytes can exist on the adapter (`max_buffer_size`);
    /// the error names the op. Kernels bind only buffers within [`WgpuDevice::binding_limit`].
    fn check_size(&self, op: &'static str, bytes: u64) -> Result<()> {
        let max = self.0.limits.max_buffer_size;
        if bytes > max {
            return Err(Error::Wgpu(format!(
                "{op}: a storage buffer of {bytes} bytes exceeds the adapter's max_buffer_size of {max} bytes ({}); \
                 use smaller tensors (e.g. a smaller batch or resolution)",
                self.0.info.name
            )));
        }
        Ok(())
    }

    /// The largest buffer a kernel may bind (`max_storage_buffer_binding_size`, capped by
    /// `max_buffer_size`). Bigger tensors exist, and ops work on them in chunks.
    pub fn binding_limit(&self) -> u64 {
        let l = &self.0.limits;
        (l.max_storage_buffer_binding_size as u64).min(l.max_buffer_size)
    }

    /// [`Error::BindingLimit`] when `buffer` is too big for a kernel of `op` to bind.
    pub(crate) fn check_binding(
        &self,
        op: impl FnOnce() -> String,
        buffer: &wgpu::Buffer,
    ) -> Result<()> {
        let limit = self.binding_limit();
        if buffer.size() > limit {
            return Err(Error::BindingLimit {
                op: op(),
                bytes: buffer.size(),
                limit,
                adapter: self.0.info.name.clone(),
            });
        }
        Ok(())
    }

    /// Records a copy of `size` bytes (offsets and size multiples of 4) between storage buffers
    /// in the command stream; copies have no binding limit.
    pub(crate) fn copy(
        &self,
        src: &wgpu::Buffer,
        src_offset: u64,
        dst: &wgpu::Buffer,
        dst_offset: u64,
        size: u64,
    ) {
        if size == 0 {
            return;
        }
        let mut p = lock(&self.0.pending);
        let enc = self.encoder(&mut p);
        enc.copy_buffer_to_buffer(src, src_offset, dst, dst_offset, size);
    }

    /// A zeroed storage buffer of at least `bytes` bytes: a pooled one of the request's size class
    /// (cleared in the command stream) or a new one.
    pub(crate) fn alloc(&self, op: &'static str, bytes: usize) -> Result<DeviceBuffer> {
        let exact = (bytes.max(4) as u64).next_multiple_of(4);
        self.check_size(op, exact)?;
        let class = size_class(exact);
        // A class past a limit the request fits (the buffer size, or the binding size a kernel
        // could bind it with) would fail where the request succeeds: allocate exactly.
        let binding = self.binding_limit();
        let size = if self.check_size(op, class).is_ok() && (class <= binding || exact > binding) {
            class
        } else {
            exact
        };
        let reused = {
            let mut p = lock(&self.0.pool.inner);
            let b = p.free.get_mut(&size).and_then(|v| v.pop());
            if b.is_some() {
                p.stats.reused += 1;
                p.stats.cached_bytes -= size;
            } else {
                p.stats.created += 1;
            }
            b
        };
        self.0.pool.hold(size);
        if let Some(buffer) = reused {
            let mut p = lock(&self.0.pending);
            let enc = self.encoder(&mut p);
            enc.clear_buffer(&buffer, 0, None);
            return Ok(self.wrap(buffer));
        }
        let buffer = self.0.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(self.wrap(buffer))
    }

    fn wrap(&self, buffer: wgpu::Buffer) -> DeviceBuffer {
        DeviceBuffer {
            buffer,
            pool: self.0.pool.clone(),
        }
    }

    /// With `LGAA_WGPU_PROFILE` set when the device opened: every kernel's calls and wall time so
    /// far, the most time first (each dispatch is then submitted alone and waited for, so the
    /// times are the GPU's per kernel, pending copies included, and the whole runs slower);
    /// `None` otherwise. [`WgpuDevice::reset_profile`] starts over.
    pub fn profile(&self) -> Option<Vec<KernelTime>> {
        let p = self.0.profile.as_ref()?;
        let mut v: Vec<KernelTime> = lock(p).values().cloned().collect();
        v.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
        Some(v)
    }

    pub fn reset_profile(&self) {
        if let Some(p) = &self.0.profile {
            lock(p).clear();
        }
    }

    /// Storage-buffer accounting: creations, reuses, live/cached/peak bytes.
    pub fn memory_stats(&self) -> MemoryStats {
        lock(&self.0.pool.inner).stats
    }

    /// Restarts peak tracking from the bytes held now.
    pub fn reset_peak(&self) {
        let mut p = lock(&self.0.pool.inner);
        p.stats.peak_bytes = p.stats.live_bytes + p.stats.cached_bytes;
    }

    /// Frees every cached buffer (GPU memory goes back to the driver once pending work that
    /// used them completes).
    pub fn release_cached(&self) {
        let mut p = lock(&self.0.pool.inner);
        p.free.clear();
        p.stats.cached_bytes = 0;
    }

    /// A storage buffer holding `bytes` (zero-padded): a pooled buffer filled by a copy from a
    /// staging buffer, recorded in the command stream so that it is ordered after every use of
    /// the pooled buffer's previous owner.
    pub(crate) fn upload(&self, bytes: &[u8]) -> Result<DeviceBuffer> {
        let buffer = self.alloc("upload", bytes.len())?;
        if bytes.is_empty() {
            return Ok(buffer);
        }
        let size = bytes.len().next_multiple_of(4);
        let staging = if size == bytes.len() {
            self.staging(bytes)
        } else {
            let mut padded = bytes.to_vec();
            padded.resize(size, 0);
            self.staging(&padded)
        };
        let mut p = lock(&self.0.pending);
        let enc = self.encoder(&mut p);
        enc.copy_buffer_to_buffer(&staging, 0, &buffer, 0, size as u64);
        Ok(buffer)
    }

    fn staging(&self, contents: &[u8]) -> wgpu::Buffer {
        self.0
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("lgaa upload"),
                contents,
                usage: wgpu::BufferUsages::COPY_SRC,
            })
    }

    /// Copies `size` bytes at byte `offset` of `buffer` to the host, after all pending work.
    pub(crate) fn read(&self, buffer: &wgpu::Buffer, offset: u64, size: u64) -> Result<Vec<u8>> {
        if size == 0 {
            return Ok(vec![]);
        }
        READBACKS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        // Copies move whole 4-byte words.
        let start = offset & !3;
        let end = (offset + size).next_multiple_of(4);
        let len = end - start;
        let staging = self.0.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("lgaa readback"),
            size: len,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self
            .0
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        enc.copy_buffer_to_buffer(buffer, start, &staging, 0, len);
        // Deferred checks ride along with the same submission and wait.
        let checks = self.copy_checks(&mut enc);
        {
            let mut p = lock(&self.0.pending);
            self.submit_locked(&mut p, Some(enc));
        }
        let rx = map_read(&staging);
        let check_rx = checks.as_ref().map(|(cs, _)| map_read(cs));
        self.0
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Wgpu(format!("poll: {e:?}")))?;
        self.check()?;
        if let (Some((cs, list)), Some(crx)) = (checks, check_rx) {
            eval_checks(&cs, list, crx)?;
        }
        rx.recv()
            .map_err(|_| Error::Wgpu("readback: the map callback never ran".into()))?
            .map_err(|e| Error::Wgpu(format!("readback: {e}")))?;
        let data = {
            let view = staging.slice(..).get_mapped_range();
            let s = (offset - start) as usize;
            view[s..s + size as usize].to_vec()
        };
        staging.unmap();
        Ok(data)
    }

    fn module(
        &self,
        modules: &mut HashMap<&'static str, wgpu::ShaderModule>,
        shader: &Shader,
    ) -> Result<wgpu::ShaderModule> {
        if let Some(m) = modules.get(shader.name) {
            return Ok(m.clone());
        }
        self.0
            .device
            .push_error_scope(wgpu::ErrorFilter::Validation);
        let m = self
            .0
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(shader.name),
                source: wgpu::ShaderSource::Wgsl(shader.source().into()),
            });
        if let Some(e) = pollster::block_on(self.0.device.pop_error_scope()) {
            return Err(Error::Wgpu(format!("compiling {}: {e}", shader.name)));
        }
        modules.insert(shader.name, m.clone());
        Ok(m)
    }

    /// The pipeline of `entry`, built on first use with a layout of one uniform (slot 0), the
    /// read-only storage slots `reads` and the read-write storage slots `writes`.
    fn kernel(
        &self,
        shader: &Shader,
        entry: &'static str,
        reads: &[u32],
        writes: &[u32],
    ) -> Result<Arc<Kernel>> {
        if let Some(k) = lock(&self.0.kernels).get(&(shader.name, entry)) {
            return Ok(k.clone());
        }
        let mut modules = lock(&self.0.modules);
        // Another thread may have built it while this one waited.
        if let Some(k) = lock(&self.0.kernels).get(&(shader.name, entry)) {
            return Ok(k.clone());
        }
        let module = self.module(&mut modules, shader)?;
        let storage = |binding: u32, read_only: bool| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        entries.extend(reads.iter().map(|&b| storage(b, true)));
        entries.extend(writes.iter().map(|&b| storage(b, false)));
        let dev = &self.0.device;
        dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let layout = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(entry),
            entries: &entries,
        });
        let pl = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(entry),
            bind_group_layouts: &[&layout],
            push_constant_ranges: &[],
        });
        let pipeline = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(entry),
            layout: Some(&pl),
            module: &module,
            entry_point: Some(entry),
            // Kernels never read workgroup memory before writing it.
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &[],
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        });
        if let Some(e) = pollster::block_on(dev.pop_error_scope()) {
            return Err(Error::Wgpu(format!(
                "building pipeline {}::{entry}: {e}",
                shader.name
            )));
        }
        let k = Arc::new(Kernel { pipeline, layout });
        lock(&self.0.kernels).insert((shader.name, entry), k.clone());
        Ok(k)
    }

    /// Records one dispatch of `shader::entry` with `params` as the slot-0 uniform.
    pub(crate) fn dispatch(
        &self,
        shader: &Shader,
        entry: &'static str,
        params: &[u8],
        reads: &[Bind<'_>],
        writes: &[Bind<'_>],
        groups: [u32; 3],
    ) -> Result<()> {
        let read_slots: Vec<u32> = reads.iter().map(|b| b.0).collect();
        let write_slots: Vec<u32> = writes.iter().map(|b| b.0).collect();
        for b in reads.iter().chain(writes) {
            self.check_binding(
                || format!("{}::{entry} (binding {})", shader.name, b.0),
                b.1,
            )?;
        }
        let k = self.kernel(shader, entry, &read_slots, &write_slots)?;
        let max = self.0.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            return Err(Error::Wgpu(format!(
                "{}::{entry}: grid {groups:?} exceeds {max} workgroups per dimension",
                shader.name
            )));
        }
        if groups.contains(&0) {
            return Ok(());
        }
        let mut padded = params.to_vec();
        padded.resize(params.len().max(16).next_multiple_of(16), 0);
        let uniform = self
            .0
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: &padded,
                usage: wgpu::BufferUsages::UNIFORM,
            });
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: uniform.as_entire_binding(),
        }];
        entries.extend(reads.iter().chain(writes).map(|b| wgpu::BindGroupEntry {
            binding: b.0,
            resource: b.1.as_entire_binding(),
        }));
        let bind_group = self.0.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &k.layout,
            entries: &entries,
        });
        let mut p = lock(&self.0.pending);
        let enc = self.encoder(&mut p);
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: None,
                timestamp_writes: None,
            });
            pass.set_pipeline(&k.pipeline);
            pass.set_bind_group(0, &bind_group, &[]);
            pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        }
        p.dispatches += 1;
        if let Some(prof) = &self.0.profile {
            let t0 = std::time::Instant::now();
            self.submit_locked(&mut p, None);
            drop(p);
            self.0
                .device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|e| Error::Wgpu(format!("poll: {e:?}")))?;
            let name = format!("{}::{entry}", shader.name);
            let mut map = lock(prof);
            let k = map.entry(name.clone()).or_insert_with(|| KernelTime {
                kernel: name,
                ..KernelTime::default()
            });
            k.calls += 1;
            k.seconds += t0.elapsed().as_secs_f64();
            return Ok(());
        }
        if p.dispatches >= FLUSH_EVERY {
            self.submit_locked(&mut p, None);
        }
        Ok(())
    }

    /// A 2-D grid of `n` workgroups (a dimension holds at most 65535).
    pub(crate) fn grid(&self, n: usize) -> Result<[u32; 3]> {
        let max = self.0.limits.max_compute_workgroups_per_dimension as usize;
        let x = n.min(max);
        let y = if x == 0 { 0 } else { n.div_ceil(x) };
        if y > max {
            return Err(Error::Wgpu(format!(
                "{n} workgroups do not fit a {max}×{max} grid"
            )));
        }
        Ok([x as u32, y as u32, 1])
    }
}
