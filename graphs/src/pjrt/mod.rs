//! PJRT layer: load a PJRT C-API plugin with `dlopen`, create a client on device 0, compile
//! StableHLO text, move buffers between host and device, and execute with buffer donation.
//!
//! What lives here: the safe owners of every plugin object ([`Client`], [`DeviceBuffer`],
//! [`Executable`]), the error conversion, and the input checks that the plugin does not do.
//! What does not: the raw C declarations (`ffi.rs`, read it next) and the donation benchmark
//! (`bench.rs`). Lowering to StableHLO text is the tracer's job, not this module's.
//!
//! Facts this file relies on come from `shared/docs/pjrt-stablehlo.md` (the "doc") and the 0.81
//! `pjrt_c_api.h` (the "header"):
//! * every `PJRT_Error*` must be read and then destroyed exactly once (header, `PJRT_Error_Destroy`);
//! * an empty CompileOptions blob aborts the process, so the 6-byte blob is always sent (doc §6);
//! * both plugins check only byte sizes at execute, so dtype and shape are checked here (doc §7.2);
//! * a donated input stays a valid handle that must still be destroyed (doc §7.4);
//! * unknown `XLA_FLAGS` abort the process, so this layer never sets or forwards them (doc §7.1).

pub mod bench;
mod ffi;

use std::ffi::{c_void, CStr, CString};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, bail, Context, Result};

use crate::aval::{Aval, DType};
use ffi::Args;

pub use bench::bench_donated_chain;

/// `CompileOptionsProto { executable_build_options { num_replicas: 1, num_partitions: 1 } }`.
/// An empty blob, or one with only `num_replicas`, makes both plugins abort (doc §6).
const COMPILE_OPTIONS: [u8; 6] = [0x1a, 0x04, 0x20, 0x01, 0x28, 0x01];

/// Major version of the header we were written against (`PJRT_API_MAJOR`); a different major is
/// a breaking change per the header's versioning comment.
const HEADER_MAJOR: i32 = 0;

/// First minor version whose CPU client accepts the `asynchronous` create option. P2 (0.115)
/// does, P1 (0.81) silently ignores unknown options (doc §3 table, §7.7).
const ASYNC_OPTION_MIN_MINOR: i32 = 100;

/// Plugin path under the deps dir, as `scripts/setup` unpacks it (P2 of the doc).
const DEFAULT_PLUGIN_REL: &str = "lammps-jax-pjrt-cpu/lammps_jax_pjrt_cpu/pjrt_c_api_cpu_plugin.so";

// ---------------------------------------------------------------------------------------------
// Calling the vtable
// ---------------------------------------------------------------------------------------------

/// Absl status code names, indexed by `PJRT_Error_Code` (header: the enum follows absl).
const CODE_NAMES: [&str; 17] = [
    "OK",
    "CANCELLED",
    "UNKNOWN",
    "INVALID_ARGUMENT",
    "DEADLINE_EXCEEDED",
    "NOT_FOUND",
    "ALREADY_EXISTS",
    "PERMISSION_DENIED",
    "RESOURCE_EXHAUSTED",
    "FAILED_PRECONDITION",
    "ABORTED",
    "OUT_OF_RANGE",
    "UNIMPLEMENTED",
    "INTERNAL",
    "UNAVAILABLE",
    "DATA_LOSS",
    "UNAUTHENTICATED",
];

/// Turns a returned `PJRT_Error*` into an `anyhow` error carrying the plugin's message, the code
/// (number and absl name) and the API function name, destroying the error exactly once.
fn take_error(api: &ffi::PJRT_Api, err: *mut ffi::PJRT_Error, func: &str) -> Result<()> {
    if err.is_null() {
        return Ok(());
    }
    // The three error entry points are the first slots of every vtable version.
    let mut m = ffi::PJRT_Error_Message_Args::new();
    m.error = err;
    let mut c = ffi::PJRT_Error_GetCode_Args::new();
    c.error = err;
    let mut msg = String::from("<no message>");
    // SAFETY: `err` is a live error returned by the plugin; the message points into it and is
    // copied out before the error is destroyed below.
    unsafe {
        if let Some(f) = api.Error_Message {
            f(&mut m as *mut _ as *mut c_void);
            if !m.message.is_null() {
                let bytes = plugin_slice(m.message as *const u8, m.message_size);
                msg = String::from_utf8_lossy(bytes).into_owned();
            }
        }
        let mut code = -1;
        if let Some(f) = api.Error_GetCode {
            let e2 = f(&mut c as *mut _ as *mut c_void);
            if e2.is_null() {
                code = c.code;
            }
            // A failing GetCode would hand us a second error; there is nothing sane to report
            // about it, and destroying it could recurse, so it is left alone (never observed).
        }
        let mut d = ffi::PJRT_Error_Destroy_Args::new();
        d.error = err;
        if let Some(f) = api.Error_Destroy {
            f(&mut d as *mut _ as *mut c_void);
        }
        let name = usize::try_from(code).ok().and_then(|i| CODE_NAMES.get(i)).unwrap_or(&"?");
        Err(anyhow!("{func} failed: {name} (code {code}): {msg}"))
    }
}

/// Looks up a vtable slot, refusing slots beyond the plugin's `PJRT_Api.struct_size`: an older
/// plugin's table is a prefix of ours (append-only, doc §6), so reading past its end is UB.
fn slot(api: &ffi::PJRT_Api, offset: usize, f: Option<ffi::ApiFn>, func: &str) -> Result<ffi::ApiFn> {
    if offset + std::mem::size_of::<usize>() > api.struct_size {
        bail!(
            "{func} is not provided by this plugin (PJRT_Api.struct_size {} <= offset {offset})",
            api.struct_size
        );
    }
    f.ok_or_else(|| anyhow!("{func} is a null pointer in this plugin's PJRT_Api"))
}

/// `call!(api, Client_Create, &mut args)` calls `PJRT_Client_Create` and converts its error.
macro_rules! call {
    ($api:expr, $f:ident, $args:expr) => {{
        let api: &ffi::PJRT_Api = $api;
        let name = concat!("PJRT_", stringify!($f));
        match slot(api, std::mem::offset_of!(ffi::PJRT_Api, $f), api.$f, name) {
            // SAFETY: the slot is inside the plugin's table, and `$args` is the `*_Args` struct
            // the header declares for this function, with `struct_size` set by `Args::new`.
            Ok(f) => take_error(api, unsafe { f($args as *mut _ as *mut c_void) }, name),
            Err(e) => Err(e),
        }
    }};
}

/// Awaits an event and destroys it (both always, so it is destroyed exactly once).
fn await_event(api: &ffi::PJRT_Api, ev: *mut ffi::PJRT_Event) -> Result<()> {
    if ev.is_null() {
        return Ok(());
    }
    let mut a = ffi::PJRT_Event_Await_Args::new();
    a.event = ev;
    let awaited = call!(api, Event_Await, &mut a);
    let mut d = ffi::PJRT_Event_Destroy_Args::new();
    d.event = ev;
    let destroyed = call!(api, Event_Destroy, &mut d);
    awaited.and(destroyed)
}

fn buffer_type(dtype: DType) -> ffi::PJRT_Buffer_Type {
    match dtype {
        DType::F32 => ffi::BUFFER_TYPE_F32,
        DType::F64 => ffi::BUFFER_TYPE_F64,
        DType::I32 => ffi::BUFFER_TYPE_S32,
        DType::U32 => ffi::BUFFER_TYPE_U32,
        DType::U64 => ffi::BUFFER_TYPE_U64,
        DType::Bool => ffi::BUFFER_TYPE_PRED,
    }
}

fn dtype_of(t: ffi::PJRT_Buffer_Type) -> Option<DType> {
    Some(match t {
        ffi::BUFFER_TYPE_F32 => DType::F32,
        ffi::BUFFER_TYPE_F64 => DType::F64,
        ffi::BUFFER_TYPE_S32 => DType::I32,
        ffi::BUFFER_TYPE_U32 => DType::U32,
        ffi::BUFFER_TYPE_U64 => DType::U64,
        ffi::BUFFER_TYPE_PRED => DType::Bool,
        _ => return None,
    })
}

// ---------------------------------------------------------------------------------------------
// Plugin loading
// ---------------------------------------------------------------------------------------------

/// Plugins already opened and initialised, as (dlopen handle, `PJRT_Api*`). The header asks for
/// `PJRT_Plugin_Initialize` once per plugin, and `dlopen` of the same file returns the same
/// handle, so the handle is the key. Plugins are never `dlclose`d: XLA starts threads and
/// registers static state that would dangle after unloading, and the process keeps at most a
/// couple of plugins, so keeping them mapped is both the safe and the cheap choice. This is what
/// keeps the plugin alive while any handle lives.
static PLUGINS: Mutex<Vec<(usize, usize)>> = Mutex::new(Vec::new());

fn hint() -> &'static str {
    "run `scripts/setup` to fetch the plugins, or set MODERATE_PJRT_PLUGIN to a PJRT plugin .so"
}

fn dlerror_string() -> String {
    // SAFETY: dlerror returns null or a NUL-terminated thread-local string.
    unsafe {
        let e = libc::dlerror();
        if e.is_null() {
            "unknown dlopen error".into()
        } else {
            CStr::from_ptr(e).to_string_lossy().into_owned()
        }
    }
}

fn open_plugin(path: &Path) -> Result<&'static ffi::PJRT_Api> {
    if !path.is_file() {
        bail!("PJRT plugin not found at {}: {}", path.display(), hint());
    }
    let cpath = CString::new(path.as_os_str().as_encoded_bytes())
        .with_context(|| format!("plugin path {} contains a NUL byte", path.display()))?;
    let mut plugins = PLUGINS.lock().unwrap_or_else(|p| p.into_inner());
    // SAFETY: plain dlopen of a path; RTLD_LOCAL keeps the plugin's (large, XLA-internal)
    // symbols out of the global namespace so two different plugins can coexist.
    let handle = unsafe { libc::dlopen(cpath.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL) };
    if handle.is_null() {
        bail!("{} is not a loadable PJRT plugin (dlopen: {}): {}", path.display(), dlerror_string(), hint());
    }
    if let Some(&(_, api)) = plugins.iter().find(|(h, _)| *h == handle as usize) {
        // SAFETY: stored below from GetPjrtApi of this still-mapped handle.
        return Ok(unsafe { &*(api as *const ffi::PJRT_Api) });
    }
    // SAFETY: looking up a symbol in a handle we just opened.
    let sym = unsafe { libc::dlsym(handle, c"GetPjrtApi".as_ptr()) };
    if sym.is_null() {
        // SAFETY: not a plugin, and nothing of it is referenced: unloading is fine here.
        unsafe { libc::dlclose(handle) };
        bail!("{} is not a PJRT plugin (no GetPjrtApi symbol): {}", path.display(), hint());
    }
    // SAFETY: the header declares `const PJRT_Api* GetPjrtApi(void)`.
    let get: unsafe extern "C" fn() -> *const ffi::PJRT_Api = unsafe { std::mem::transmute(sym) };
    let api_ptr = unsafe { get() };
    if api_ptr.is_null() {
        bail!("GetPjrtApi of {} returned null", path.display());
    }
    // SAFETY: the plugin owns the table for the life of the mapping, which is the process.
    let api: &'static ffi::PJRT_Api = unsafe { &*api_ptr };
    let v = &api.pjrt_api_version;
    if v.major_version != HEADER_MAJOR {
        bail!(
            "{} speaks PJRT API {}.{}, but this layer was written for major version {HEADER_MAJOR}",
            path.display(),
            v.major_version,
            v.minor_version
        );
    }
    let mut init = ffi::PJRT_Plugin_Initialize_Args::new();
    call!(api, Plugin_Initialize, &mut init)?;
    plugins.push((handle as usize, api_ptr as usize));
    Ok(api)
}

// ---------------------------------------------------------------------------------------------
// Client
// ---------------------------------------------------------------------------------------------

/// The shared state behind every handle; dropping the last handle destroys the PJRT client.
struct Inner {
    api: &'static ffi::PJRT_Api,
    client: *mut ffi::PJRT_Client,
    device: *mut ffi::PJRT_Device,
    platform: String,
    version: (i32, i32),
    path: PathBuf,
    live: AtomicUsize,
}

// SAFETY: PJRT clients, buffers and executables are thread-safe objects (the C API wraps XLA's
// PjRtClient, whose methods may be called concurrently); the raw pointers are only handles.
unsafe impl Send for Inner {}
unsafe impl Sync for Inner {}

impl Drop for Inner {
    fn drop(&mut self) {
        let mut d = ffi::PJRT_Client_Destroy_Args::new();
        d.client = self.client;
        if let Err(e) = call!(self.api, Client_Destroy, &mut d) {
            eprintln!("graphs::pjrt: {e:#}");
        }
    }
}

/// A PJRT client on device 0 of one plugin. Cheap to clone (an `Arc` inside); the client is
/// destroyed when the last clone, buffer and executable are gone.
#[derive(Clone)]
pub struct Client {
    inner: Arc<Inner>,
}

impl fmt::Debug for Client {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Client")
            .field("platform", &self.inner.platform)
            .field("api_version", &self.inner.version)
            .field("plugin", &self.inner.path)
            .finish()
    }
}

impl Client {
    /// The CPU client: the plugin named by `MODERATE_PJRT_PLUGIN` if set, else
    /// [`Client::default_plugin_path`].
    pub fn cpu() -> Result<Client> {
        match std::env::var_os("MODERATE_PJRT_PLUGIN") {
            Some(p) if !p.is_empty() => Client::load(Path::new(&p)),
            _ => Client::load(&Client::default_plugin_path()),
        }
    }

    /// `$MODERATE_DEPS_DIR` (else the workspace's `.deps`) joined with the lammps-jax CPU plugin
    /// path that `scripts/setup` unpacks.
    pub fn default_plugin_path() -> PathBuf {
        let deps = match std::env::var_os("MODERATE_DEPS_DIR") {
            Some(d) if !d.is_empty() => PathBuf::from(d),
            _ => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.deps")),
        };
        deps.join(DEFAULT_PLUGIN_REL)
    }

    /// Opens `plugin`, initialises it (once per process), and creates a client on its first
    /// addressable device.
    pub fn load(plugin: &Path) -> Result<Client> {
        // The plugins log INFO lines (create options, ...) to stderr through absl/TSL logging;
        // level 1 keeps warnings and errors. Only set when the user has not chosen a level.
        if std::env::var_os("TF_CPP_MIN_LOG_LEVEL").is_none() {
            std::env::set_var("TF_CPP_MIN_LOG_LEVEL", "1");
        }
        let api = open_plugin(plugin)?;
        let version = (api.pjrt_api_version.major_version, api.pjrt_api_version.minor_version);

        // Create options are built per plugin because P2 rejects unknown or mistyped ones
        // (doc §7.7). Whether the plugin is a CPU one has to be guessed from its file name, since
        // the platform name is only known after the client exists.
        let is_cpu = plugin.file_name().is_some_and(|n| n.to_string_lossy().contains("cpu"));
        let mut opts = Vec::new();
        if is_cpu {
            // The CPU client defaults to 4 devices regardless of cores (doc §7.6).
            let mut o = ffi::PJRT_NamedValue::new();
            o.name = c"cpu_device_count".as_ptr();
            o.name_size = "cpu_device_count".len();
            o.type_ = ffi::NAMED_VALUE_INT64;
            o.value.int64_value = 1;
            o.value_size = 1;
            opts.push(o);
            if version.1 >= ASYNC_OPTION_MIN_MINOR {
                // 2-5x lower dispatch latency for small programs on P2; must be kBool (doc §3).
                let mut o = ffi::PJRT_NamedValue::new();
                o.name = c"asynchronous".as_ptr();
                o.name_size = "asynchronous".len();
                o.type_ = ffi::NAMED_VALUE_BOOL;
                o.value.bool_value = false;
                o.value_size = 1;
                opts.push(o);
            }
        }
        let mut cc = ffi::PJRT_Client_Create_Args::new();
        cc.create_options = opts.as_ptr();
        cc.num_options = opts.len();
        call!(api, Client_Create, &mut cc)
            .with_context(|| format!("creating a client from {}", plugin.display()))?;
        // From here on the client is owned by `inner` and destroyed by its Drop on any error.
        let mut inner = Inner {
            api,
            client: cc.client,
            device: std::ptr::null_mut(),
            platform: String::new(),
            version,
            path: plugin.to_path_buf(),
            live: AtomicUsize::new(0),
        };

        let mut pn = ffi::PJRT_Client_PlatformName_Args::new();
        pn.client = inner.client;
        call!(api, Client_PlatformName, &mut pn)?;
        // SAFETY: the plugin returns a (pointer, size) pair that lives as long as the client.
        inner.platform = unsafe {
            String::from_utf8_lossy(std::slice::from_raw_parts(pn.platform_name as *const u8, pn.platform_name_size))
                .into_owned()
        };

        let mut ad = ffi::PJRT_Client_AddressableDevices_Args::new();
        ad.client = inner.client;
        call!(api, Client_AddressableDevices, &mut ad)?;
        if ad.num_addressable_devices == 0 || ad.addressable_devices.is_null() {
            bail!("{} has no addressable devices", plugin.display());
        }
        // SAFETY: the array has `num_addressable_devices` (>= 1) entries owned by the client.
        inner.device = unsafe { *ad.addressable_devices };
        Ok(Client { inner: Arc::new(inner) })
    }

    /// Platform name reported by the plugin: "cpu", "cuda", ...
    pub fn platform_name(&self) -> &str {
        &self.inner.platform
    }

    /// PJRT API version (major, minor) the plugin implements, e.g. (0, 115).
    pub fn api_version(&self) -> (i32, i32) {
        self.inner.version
    }

    /// The plugin file this client was loaded from.
    pub fn plugin_path(&self) -> &Path {
        &self.inner.path
    }

    /// Number of [`DeviceBuffer`]s of this client alive right now (for leak tests).
    pub fn live_buffers(&self) -> usize {
        self.inner.live.load(Ordering::Relaxed)
    }

    /// Compiles StableHLO text whose `@main` takes `inputs` and returns `outputs`.
    ///
    /// `donated` lists the input indices whose MLIR argument carries `tf.aliasing_output`; the
    /// caller writes that attribute into the text, this only records which inputs must be passed
    /// as [`Arg::Donated`]. The output count (and, where the plugin reports them, output dtypes
    /// and shapes) is checked against `outputs` here.
    pub fn compile(&self, mlir: &str, inputs: &[Aval], outputs: &[Aval], donated: &[usize]) -> Result<Executable> {
        self.compile_with(mlir, inputs, outputs, donated, &[])
    }

    /// [`Client::compile`] with per-executable XLA debug options (boolean ones, e.g.
    /// `("xla_cpu_multi_thread_eigen", false)`). They travel in CompileOptionsProto's
    /// `env_option_overrides` (field 7), where an unknown name is a clean error, unlike
    /// `XLA_FLAGS`, which aborts the process on one (pjrt-stablehlo.md §3, §7).
    pub fn compile_with(&self, mlir: &str, inputs: &[Aval], outputs: &[Aval], donated: &[usize], bool_options: &[(&str, bool)]) -> Result<Executable> {
        let mut options = COMPILE_OPTIONS.to_vec();
        for (name, value) in bool_options {
            // map entry { 1: name, 2: OptionOverrideProto { 2: bool } }
            let mut entry = vec![0x0a];
            push_varint(&mut entry, name.len() as u64);
            entry.extend_from_slice(name.as_bytes());
            entry.extend_from_slice(&[0x12, 0x02, 0x10, *value as u8]);
            options.push(0x3a);
            push_varint(&mut options, entry.len() as u64);
            options.extend(entry);
        }
        let mut donated_sorted = donated.to_vec();
        donated_sorted.sort_unstable();
        donated_sorted.dedup();
        if donated_sorted.len() != donated.len() {
            bail!("donated indices {donated:?} contain duplicates");
        }
        if let Some(&i) = donated_sorted.iter().find(|&&i| i >= inputs.len()) {
            bail!("donated index {i} is out of range: the program has {} inputs", inputs.len());
        }
        let api = self.inner.api;
        let mut prog = ffi::PJRT_Program::new();
        prog.code = mlir.as_ptr() as *mut _;
        prog.code_size = mlir.len();
        prog.format = c"mlir".as_ptr();
        prog.format_size = 4;
        let mut ca = ffi::PJRT_Client_Compile_Args::new();
        ca.client = self.inner.client;
        ca.program = &prog;
        ca.compile_options = options.as_ptr() as *const _;
        ca.compile_options_size = options.len();
        call!(api, Client_Compile, &mut ca)?;
        let non_donated = (0..inputs.len()).filter(|i| !donated_sorted.contains(i)).map(|i| i as i64).collect();
        // Owned from here, so every error path below destroys it.
        let exe = Executable {
            inner: self.inner.clone(),
            raw: ca.executable,
            inputs: inputs.to_vec(),
            outputs: outputs.to_vec(),
            donated: donated.to_vec(),
            is_donated: (0..inputs.len()).map(|i| donated_sorted.contains(&i)).collect(),
            non_donated,
        };
        exe.check_outputs()?;
        Ok(exe)
    }

    /// Copies `data` (row-major, `shape.iter().product()` elements) to a new device buffer.
    pub fn buffer<T: Element>(&self, data: &[T], shape: &[usize]) -> Result<DeviceBuffer> {
        let aval = Aval::new(T::DTYPE, shape);
        if data.len() != aval.numel() {
            bail!("buffer: {} elements given for shape {shape:?} ({} elements)", data.len(), aval.numel());
        }
        self.upload(aval, data.as_ptr() as *const c_void)
    }

    /// Copies raw little-endian bytes (exactly `aval.size_bytes()`, bools one byte each) to a new
    /// device buffer.
    pub fn buffer_from_bytes(&self, aval: &Aval, bytes: &[u8]) -> Result<DeviceBuffer> {
        if bytes.len() != aval.size_bytes() {
            bail!("buffer_from_bytes: {} bytes given for {aval} ({} bytes)", bytes.len(), aval.size_bytes());
        }
        if aval.dtype == DType::Bool && bytes.iter().any(|&b| b > 1) {
            bail!("buffer_from_bytes: a bool buffer may only hold bytes 0 and 1");
        }
        self.upload(aval.clone(), bytes.as_ptr() as *const c_void)
    }

    /// Host-to-device copy; `data` must hold `aval.size_bytes()` bytes.
    fn upload(&self, aval: Aval, data: *const c_void) -> Result<DeviceBuffer> {
        let api = self.inner.api;
        let dims: Vec<i64> = aval.shape.iter().map(|&d| d as i64).collect();
        let mut h = ffi::PJRT_Client_BufferFromHostBuffer_Args::new();
        h.client = self.inner.client;
        h.data = data;
        h.type_ = buffer_type(aval.dtype);
        h.dims = dims.as_ptr();
        h.num_dims = dims.len();
        // The runtime may read `data` after returning, until `done_with_host_buffer` fires; we
        // await that event below, while the caller's borrow keeps `data` alive.
        h.host_buffer_semantics = ffi::HOST_BUFFER_IMMUTABLE_UNTIL_TRANSFER_COMPLETES;
        h.device = self.inner.device;
        call!(api, Client_BufferFromHostBuffer, &mut h)?;
        let buf = DeviceBuffer::wrap(&self.inner, h.buffer, aval);
        await_event(api, h.done_with_host_buffer)?;
        Ok(buf)
    }
}

// ---------------------------------------------------------------------------------------------
// Buffers
// ---------------------------------------------------------------------------------------------

mod sealed {
    /// Keeps [`super::Element`] closed: `to_host` copies raw bytes into `Vec<T>`, which is sound
    /// only for the six types below.
    pub trait Sealed {}
}

/// A host element type that maps one-to-one onto a [`DType`]: f32, f64, i32, u32, u64, bool.
pub trait Element: Copy + Send + 'static + sealed::Sealed {
    /// The dtype of a buffer of this element type.
    const DTYPE: DType;
}

macro_rules! element {
    ($($t:ty => $d:ident),*) => {$(
        impl sealed::Sealed for $t {}
        impl Element for $t { const DTYPE: DType = DType::$d; }
    )*};
}
element!(f32 => F32, f64 => F64, i32 => I32, u32 => U32, u64 => U64, bool => Bool);

/// One device buffer, owning one `PJRT_Buffer`, destroyed exactly once on drop. Keeps its client
/// (and so the plugin) alive.
pub struct DeviceBuffer {
    inner: Arc<Inner>,
    raw: *mut ffi::PJRT_Buffer,
    aval: Aval,
}

// SAFETY: see `Inner`; a PJRT_Buffer may be read from several threads, and it is only
// destroyed through `&mut self` (Drop).
unsafe impl Send for DeviceBuffer {}
unsafe impl Sync for DeviceBuffer {}

impl fmt::Debug for DeviceBuffer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "DeviceBuffer({})", self.aval)
    }
}

impl Drop for DeviceBuffer {
    fn drop(&mut self) {
        // Donated buffers come here too: the plugin marks them deleted but the handle must still
        // be destroyed (doc §2, §7.4).
        let mut d = ffi::PJRT_Buffer_Destroy_Args::new();
        d.buffer = self.raw;
        if let Err(e) = call!(self.inner.api, Buffer_Destroy, &mut d) {
            eprintln!("graphs::pjrt: {e:#}");
        }
        self.inner.live.fetch_sub(1, Ordering::Relaxed);
    }
}

impl DeviceBuffer {
    fn wrap(inner: &Arc<Inner>, raw: *mut ffi::PJRT_Buffer, aval: Aval) -> DeviceBuffer {
        inner.live.fetch_add(1, Ordering::Relaxed);
        DeviceBuffer { inner: inner.clone(), raw, aval }
    }

    /// Dtype and shape of the buffer.
    pub fn aval(&self) -> &Aval {
        &self.aval
    }

    /// Copies the buffer to the host as `Vec<T>`; an error if `T` is not the buffer's dtype.
    pub fn to_host<T: Element>(&self) -> Result<Vec<T>> {
        if T::DTYPE != self.aval.dtype {
            bail!("to_host::<{}> called on a {} buffer", T::DTYPE, self.aval);
        }
        let n = self.aval.numel();
        let mut out: Vec<T> = Vec::with_capacity(n);
        // SAFETY: `out` has room for n elements = size_bytes bytes; `read_into` fills exactly that.
        unsafe {
            let dst = std::slice::from_raw_parts_mut(out.as_mut_ptr() as *mut u8, self.aval.size_bytes());
            self.read_into(dst)?;
            if T::DTYPE == DType::Bool {
                // PRED is one byte; anything but 0/1 would be an invalid Rust bool.
                for b in dst.iter_mut() {
                    *b = (*b != 0) as u8;
                }
            }
            out.set_len(n);
        }
        Ok(out)
    }

    /// Copies the buffer to the host as raw little-endian bytes (`aval().size_bytes()` of them).
    pub fn to_host_bytes(&self) -> Result<Vec<u8>> {
        let mut out = vec![0u8; self.aval.size_bytes()];
        self.read_into(&mut out)?;
        Ok(out)
    }

    /// Device-to-host copy into `dst`, which must be exactly the buffer's size.
    fn read_into(&self, dst: &mut [u8]) -> Result<()> {
        let api = self.inner.api;
        // First call with dst = NULL asks for the size the plugin will write (header).
        let mut q = ffi::PJRT_Buffer_ToHostBuffer_Args::new();
        q.src = self.raw;
        call!(api, Buffer_ToHostBuffer, &mut q)?;
        await_event(api, q.event)?;
        if q.dst_size != dst.len() {
            bail!("device buffer holds {} bytes, but {} needs {}", q.dst_size, self.aval, dst.len());
        }
        let mut t = ffi::PJRT_Buffer_ToHostBuffer_Args::new();
        t.src = self.raw;
        t.dst = dst.as_mut_ptr() as *mut c_void;
        t.dst_size = dst.len();
        call!(api, Buffer_ToHostBuffer, &mut t)?;
        // The copy is asynchronous; `dst` is only valid once the event fires.
        await_event(api, t.event)
    }
}

// ---------------------------------------------------------------------------------------------
// Executables
// ---------------------------------------------------------------------------------------------

/// One argument of [`Executable::execute`].
pub enum Arg<'a> {
    /// Read-only input; the buffer survives the call.
    Borrowed(&'a DeviceBuffer),
    /// Input consumed by the call: its memory becomes the aliased output. Moving the value in
    /// makes reuse impossible; the dead handle is destroyed after the call.
    Donated(DeviceBuffer),
}

impl Arg<'_> {
    fn buffer(&self) -> &DeviceBuffer {
        match self {
            Arg::Borrowed(b) => b,
            Arg::Donated(b) => b,
        }
    }
}

/// A compiled program on device 0, with the input and output avals it was compiled for.
pub struct Executable {
    inner: Arc<Inner>,
    raw: *mut ffi::PJRT_LoadedExecutable,
    inputs: Vec<Aval>,
    outputs: Vec<Aval>,
    donated: Vec<usize>,
    /// `is_donated[i]` iff `i` is in `donated`: a lookup table, since `execute` checks every
    /// input on every call and `contains` would be quadratic (150 inputs in the benchmark).
    is_donated: Vec<bool>,
    /// Every input not in `donated`, sent as `non_donatable_input_indices` so that a borrowed
    /// buffer survives even if the MLIR text aliases it by mistake (that option wins over the
    /// attributes, doc §2).
    non_donated: Vec<i64>,
}

// SAFETY: see `Inner`; PjRtLoadedExecutable::Execute may be called concurrently.
unsafe impl Send for Executable {}
unsafe impl Sync for Executable {}

impl fmt::Debug for Executable {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Executable")
            .field("inputs", &self.inputs)
            .field("outputs", &self.outputs)
            .field("donated", &self.donated)
            .finish()
    }
}

impl Drop for Executable {
    fn drop(&mut self) {
        let mut d = ffi::PJRT_LoadedExecutable_Destroy_Args::new();
        d.executable = self.raw;
        if let Err(e) = call!(self.inner.api, LoadedExecutable_Destroy, &mut d) {
            eprintln!("graphs::pjrt: {e:#}");
        }
    }
}

/// Owns the `PJRT_Executable` that `GetExecutable` hands out; the header says the caller
/// destroys it, independently of the loaded executable.
struct ExeGuard<'a>(&'a ffi::PJRT_Api, *mut ffi::PJRT_Executable);

impl Drop for ExeGuard<'_> {
    fn drop(&mut self) {
        let mut d = ffi::PJRT_Executable_Destroy_Args::new();
        d.executable = self.1;
        if let Err(e) = call!(self.0, Executable_Destroy, &mut d) {
            eprintln!("graphs::pjrt: {e:#}");
        }
    }
}

impl Executable {
    /// Avals of the inputs, in parameter order.
    pub fn inputs(&self) -> &[Aval] {
        &self.inputs
    }

    /// Avals of the outputs, in result order.
    pub fn outputs(&self) -> &[Aval] {
        &self.outputs
    }

    /// Input indices that must be passed as [`Arg::Donated`].
    pub fn donated(&self) -> &[usize] {
        &self.donated
    }

    /// Checks `outputs` against what the compiled program returns.
    fn check_outputs(&self) -> Result<()> {
        let api = self.inner.api;
        let mut ge = ffi::PJRT_LoadedExecutable_GetExecutable_Args::new();
        ge.loaded_executable = self.raw;
        call!(api, LoadedExecutable_GetExecutable, &mut ge)?;
        let guard = ExeGuard(api, ge.executable);
        let mut no = ffi::PJRT_Executable_NumOutputs_Args::new();
        no.executable = guard.1;
        call!(api, Executable_NumOutputs, &mut no)?;
        if no.num_outputs != self.outputs.len() {
            bail!("the program returns {} results, but `outputs` lists {}", no.num_outputs, self.outputs.len());
        }
        // OutputElementTypes / OutputDimensions are newer than 0.54; `call!` refuses them on a
        // plugin whose table is too short, and then only the count is checked.
        let mut et = ffi::PJRT_Executable_OutputElementTypes_Args::new();
        et.executable = guard.1;
        if call!(api, Executable_OutputElementTypes, &mut et).is_ok() && et.num_output_types == no.num_outputs {
            // SAFETY: `num_output_types` entries owned by the executable, alive while `guard` is.
            let types = unsafe { plugin_slice(et.output_types, et.num_output_types) };
            for (i, (&t, want)) in types.iter().zip(&self.outputs).enumerate() {
                if dtype_of(t) != Some(want.dtype) {
                    bail!("output {i}: `outputs` says {want}, but the program returns PJRT element type {t}");
                }
            }
        }
        let mut od = ffi::PJRT_Executable_OutputDimensions_Args::new();
        od.executable = guard.1;
        if call!(api, Executable_OutputDimensions, &mut od).is_ok() && od.num_outputs == no.num_outputs {
            // SAFETY: `dim_sizes` has num_outputs entries and `dims` their sum, owned by the executable.
            let sizes = unsafe { plugin_slice(od.dim_sizes, od.num_outputs) };
            let total: usize = sizes.iter().sum();
            let dims = unsafe { plugin_slice(od.dims, total) };
            let mut at = 0;
            for (i, (&n, want)) in sizes.iter().zip(&self.outputs).enumerate() {
                let got: Vec<usize> = dims[at..at + n].iter().map(|&d| d as usize).collect();
                at += n;
                if got != want.shape {
                    bail!("output {i}: `outputs` says {want}, but the program returns shape {got:?}");
                }
            }
        }
        Ok(())
    }

    /// Runs the program. Every index in [`Executable::donated`] must get [`Arg::Donated`], every
    /// other one [`Arg::Borrowed`]; count, dtype and shape of every input are checked against
    /// [`Executable::inputs`] before the plugin is called (it checks only byte sizes).
    pub fn execute(&self, args: Vec<Arg<'_>>) -> Result<Vec<DeviceBuffer>> {
        if args.len() != self.inputs.len() {
            bail!("executable takes {} inputs, but {} were given", self.inputs.len(), args.len());
        }
        for (i, (arg, want)) in args.iter().zip(&self.inputs).enumerate() {
            let donated = self.is_donated[i];
            match arg {
                Arg::Borrowed(_) if donated => {
                    bail!("input {i} is donated (tf.aliasing_output) and must be passed as Arg::Donated, not Arg::Borrowed")
                }
                Arg::Donated(_) if !donated => {
                    bail!("input {i} is not a donated input and must be passed as Arg::Borrowed, not Arg::Donated")
                }
                _ => {}
            }
            let b = arg.buffer();
            if !Arc::ptr_eq(&b.inner, &self.inner) {
                bail!("input {i} belongs to a different client ({})", b.inner.path.display());
            }
            if b.aval != *want {
                bail!("input {i}: expected {want}, got {}", b.aval);
            }
        }
        let raws: Vec<*mut ffi::PJRT_Buffer> = args.iter().map(|a| a.buffer().raw).collect();
        let r = self.run(&raws);
        // Donated inputs are dropped (destroyed) here, after the call, whether or not it worked.
        drop(args);
        r
    }

    /// [`Executable::execute`] for a program without donated inputs.
    pub fn execute_borrowed(&self, args: &[&DeviceBuffer]) -> Result<Vec<DeviceBuffer>> {
        if !self.donated.is_empty() {
            bail!("execute_borrowed: inputs {:?} are donated; use execute with Arg::Donated", self.donated);
        }
        self.execute(args.iter().map(|&b| Arg::Borrowed(b)).collect())
    }

    fn run(&self, raws: &[*mut ffi::PJRT_Buffer]) -> Result<Vec<DeviceBuffer>> {
        let api = self.inner.api;
        let mut opts = ffi::PJRT_ExecuteOptions::new();
        opts.non_donatable_input_indices = self.non_donated.as_ptr();
        opts.num_non_donatable_input_indices = self.non_donated.len();
        // One device: argument_lists[1][n], output_lists[1][m], device_complete_events[1],
        // all caller-allocated (doc §6).
        let arg_list: [*const *mut ffi::PJRT_Buffer; 1] = [raws.as_ptr()];
        let mut outs: Vec<*mut ffi::PJRT_Buffer> = vec![std::ptr::null_mut(); self.outputs.len()];
        let out_list: [*mut *mut ffi::PJRT_Buffer; 1] = [outs.as_mut_ptr()];
        let mut events: [*mut ffi::PJRT_Event; 1] = [std::ptr::null_mut()];
        let mut ex = ffi::PJRT_LoadedExecutable_Execute_Args::new();
        ex.executable = self.raw;
        ex.options = &mut opts;
        ex.argument_lists = arg_list.as_ptr();
        ex.num_devices = 1;
        ex.num_args = raws.len();
        ex.output_lists = out_list.as_ptr();
        ex.device_complete_events = events.as_mut_ptr();
        let r = call!(api, LoadedExecutable_Execute, &mut ex);
        // Own whatever outputs the plugin produced before looking at the result, so that none
        // leaks on an error path.
        let bufs: Vec<DeviceBuffer> = outs
            .iter()
            .zip(&self.outputs)
            .filter(|(p, _)| !p.is_null())
            .map(|(&p, a)| DeviceBuffer::wrap(&self.inner, p, a.clone()))
            .collect();
        // The completion event is awaited (and destroyed) even after an error, so that it is
        // destroyed exactly once whatever happened.
        let done = await_event(api, events[0]);
        r?;
        done?;
        if bufs.len() != self.outputs.len() {
            bail!("execute returned {} of {} outputs", bufs.len(), self.outputs.len());
        }
        Ok(bufs)
    }
}

/// A slice over plugin-owned memory. Plugins return a null pointer for empty arrays (e.g. the
/// dims of an all-scalar output list), which `from_raw_parts` must never see.
///
/// # Safety
/// When `len > 0`, `ptr` must point to `len` initialised values that outlive the slice.
unsafe fn plugin_slice<'a, T>(ptr: *const T, len: usize) -> &'a [T] {
    if len == 0 || ptr.is_null() {
        &[]
    } else {
        std::slice::from_raw_parts(ptr, len)
    }
}

/// Protocol-buffer varint encoding.
fn push_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}
