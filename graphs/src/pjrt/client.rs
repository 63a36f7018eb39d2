//! The client: plugin discovery, client creation with per-plugin create options,
//! compilation of StableHLO text, and host-to-device copies. Buffers are `buffer.rs`, running a
//! compiled program is `executable.rs`.

use std::ffi::c_void;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};

use super::buffer::{buffer_type, DeviceBuffer, Element};
use super::cache::{cache_dir, Entry};
use super::call::{await_event, call};
use super::executable::Executable;
use super::ffi::{self, Args};
use super::plugin::open_plugin;
use super::shared::SharedClient;
use crate::aval::{Aval, DType};
use crate::deps::deps_dir;

/// `CompileOptionsProto { executable_build_options { num_replicas: 1, num_partitions: 1 } }`.
/// An empty blob, or one with only `num_replicas`, makes both plugins abort (doc §6).
const COMPILE_OPTIONS: [u8; 6] = [0x1a, 0x04, 0x20, 0x01, 0x28, 0x01];

/// First minor version whose CPU client accepts the `asynchronous` create option. P2 (0.115)
/// does, P1 (0.81) silently ignores unknown options (doc §3 table, §7.7).
const ASYNC_OPTION_MIN_MINOR: i32 = 100;

/// Plugin path under the deps dir, as `scripts/setup` unpacks it (P2 of the doc).
const DEFAULT_PLUGIN_REL: &str = "lammps-jax-pjrt-cpu/lammps_jax_pjrt_cpu/pjrt_c_api_cpu_plugin.so";

/// A PJRT client on device 0 of one plugin. Cheap to clone (an `Arc` inside); the client is
/// destroyed when the last clone, buffer and executable are gone.
#[derive(Clone)]
pub struct Client {
    inner: Arc<SharedClient>,
    /// XLA debug options that every executable compiled through this handle carries
    /// ([`Client::with_compile_options`]).
    options: Arc<Vec<(String, OptionValue)>>,
    /// Where compiled programs are kept across processes ([`Client::with_compile_cache`]);
    /// `GRAPHS_COMPILE_CACHE` by default, none without it.
    compile_cache: Option<Arc<PathBuf>>,
}

/// The value of one XLA debug option set per executable: CompileOptionsProto's
/// `env_option_overrides` map to an `OptionOverrideProto`, whose `oneof` holds a string (field 1),
/// a bool (2) or an int64 (3).
#[derive(Clone, Debug, PartialEq)]
pub enum OptionValue {
    /// `string_field`, e.g. an ISA name for `xla_cpu_max_isa`.
    Str(String),
    /// `bool_field`.
    Bool(bool),
    /// `int_field`.
    Int(i64),
}

impl fmt::Display for OptionValue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            OptionValue::Str(s) => write!(f, "{s}"),
            OptionValue::Bool(b) => write!(f, "{b}"),
            OptionValue::Int(i) => write!(f, "{i}"),
        }
    }
}

/// One `env_option_overrides` map entry `{ 1: name, 2: OptionOverrideProto }`, appended to a
/// CompileOptionsProto as field 7.
fn push_option(options: &mut Vec<u8>, name: &str, value: &OptionValue) {
    let mut value_proto = vec![];
    match value {
        OptionValue::Str(s) => {
            value_proto.push(0x0a);
            push_varint(&mut value_proto, s.len() as u64);
            value_proto.extend_from_slice(s.as_bytes());
        }
        OptionValue::Bool(b) => value_proto.extend_from_slice(&[0x10, *b as u8]),
        OptionValue::Int(i) => {
            value_proto.push(0x18);
            // int64 is a two's-complement varint: a negative value takes ten bytes.
            push_varint(&mut value_proto, *i as u64);
        }
    }
    let mut entry = vec![0x0a];
    push_varint(&mut entry, name.len() as u64);
    entry.extend_from_slice(name.as_bytes());
    entry.push(0x12);
    push_varint(&mut entry, value_proto.len() as u64);
    entry.extend(value_proto);
    options.push(0x3a);
    push_varint(options, entry.len() as u64);
    options.extend(entry);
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
    /// The CPU client: the plugin named by `MODERATE_PJRT_PLUGIN` if set, else the CPU plugin
    /// that `scripts/setup` unpacks under `$MODERATE_DEPS_DIR` (default: the workspace's `.deps`).
    pub fn cpu() -> Result<Client> {
        Client::load(&Client::cpu_plugin_path())
    }

    /// What [`Client::cpu`] checks of this process's environment before it loads the plugin
    /// (`XLA_FLAGS` against that plugin, the XLA thread count), without loading it: so that a
    /// command refuses them before it creates anything.
    pub fn check_cpu_environment() -> Result<()> {
        Client::check_environment(&Client::cpu_plugin_path())
    }

    /// What this process's environment must hold for `plugin`, checked before it is loaded:
    /// an `XLA_FLAGS` it would not abort on, and a valid XLA thread count.
    fn check_environment(plugin: &Path) -> Result<()> {
        super::xla_flags::check_env(plugin)?;
        super::threads::xla_threads().map(|_| ())
    }

    /// The plugin [`Client::cpu`] loads: `MODERATE_PJRT_PLUGIN`, else the default.
    fn cpu_plugin_path() -> PathBuf {
        match std::env::var_os("MODERATE_PJRT_PLUGIN") {
            Some(p) if !p.is_empty() => PathBuf::from(p),
            _ => Client::default_plugin_path(),
        }
    }

    /// `$MODERATE_DEPS_DIR` (else the workspace's `.deps`) joined with the lammps-jax CPU plugin
    /// path that `scripts/setup` unpacks.
    fn default_plugin_path() -> PathBuf {
        deps_dir().join(DEFAULT_PLUGIN_REL)
    }

    /// Registers the `onednn` dot backend's FFI handlers in this client's plugin (once per
    /// plugin and process), after checking the backend can run here; the error says why not.
    pub fn enable_onednn_dots(&self) -> Result<()> {
        if let Some(why) = crate::onednn::unavailable() {
            bail!("the onednn dot backend cannot run here: {why}");
        }
        for (name, handler) in crate::onednn::handlers() {
            super::custom_call::register(self.inner.api, name, handler as *const std::ffi::c_void)
                .with_context(|| format!("registering the FFI handler {name}"))?;
        }
        Ok(())
    }

    /// Opens `plugin`, initialises it (once per process), and creates a client on its first
    /// addressable device.
    pub fn load(plugin: &Path) -> Result<Client> {
        // The plugins log INFO lines (create options, ...) to stderr through absl/TSL logging;
        // level 1 keeps warnings and errors. Only set when the user has not chosen a level.
        if std::env::var_os("TF_CPP_MIN_LOG_LEVEL").is_none() {
            std::env::set_var("TF_CPP_MIN_LOG_LEVEL", "1");
        }
        Client::check_environment(plugin)?;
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
        call!(api, Client_Create, &mut cc).with_context(|| format!("creating a client from {}", plugin.display()))?;
        // From here on the client is owned by `inner` and destroyed by its Drop on any error.
        let mut inner = SharedClient {
            api,
            client: cc.client,
            device: std::ptr::null_mut(),
            platform: String::new(),
            version,
            path: plugin.to_path_buf(),
            live: AtomicUsize::new(0),
            cache_hits: AtomicUsize::new(0),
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
        let compile_cache = cache_dir().map(Arc::new);
        Ok(Client { inner: Arc::new(inner), options: Arc::new(Vec::new()), compile_cache })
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
    /// The handle's own options ([`Client::with_compile_options`]) come first, so a per-call
    /// option of the same name overrides them.
    pub fn compile_with(
        &self,
        mlir: &str,
        inputs: &[Aval],
        outputs: &[Aval],
        donated: &[usize],
        bool_options: &[(&str, bool)],
    ) -> Result<Executable> {
        let mut options = COMPILE_OPTIONS.to_vec();
        let per_call = bool_options.iter().map(|(n, b)| (*n, OptionValue::Bool(*b)));
        let all: Vec<(&str, OptionValue)> =
            self.options.iter().map(|(n, v)| (n.as_str(), v.clone())).chain(per_call).collect();
        for (name, value) in &all {
            push_option(&mut options, name, value);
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
        let cache = self.compile_cache.as_ref().map(|dir| Entry::new(dir, &self.inner.path, &options, mlir));
        if let Some(exe) = cache.as_ref().and_then(|c| self.load_cached(c, inputs, outputs, donated)) {
            return Ok(exe);
        }
        // Another thread or process may be compiling it right now: wait for it and load its
        // entry; otherwise compile and store it holding the others off (until this returns).
        let compiling = cache.as_ref().and_then(Entry::compiling);
        if let (Some(entry), Some(_)) = (&cache, &compiling) {
            if let Some(exe) = self.load_cached(entry, inputs, outputs, donated) {
                return Ok(exe);
            }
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
        // Owned from here, so every error path of `adopt` destroys it.
        let exe = Executable::adopt(&self.inner, ca.executable, inputs, outputs, donated)?;
        if let Some(entry) = &cache {
            // A plugin that cannot serialize leaves the cache empty: only slower.
            if let Ok(bytes) = exe.serialize() {
                entry.store(&bytes);
            }
        }
        Ok(exe)
    }

    /// The executable of the compile cache's `entry`, if it holds one the plugin loads and whose
    /// outputs check; any failure is a miss.
    fn load_cached(&self, entry: &Entry, inputs: &[Aval], outputs: &[Aval], donated: &[usize]) -> Option<Executable> {
        let bytes = entry.load()?;
        let mut de = ffi::PJRT_Executable_DeserializeAndLoad_Args::new();
        de.client = self.inner.client;
        de.serialized_executable = bytes.as_ptr() as *const _;
        de.serialized_executable_size = bytes.len();
        call!(self.inner.api, Executable_DeserializeAndLoad, &mut de).ok()?;
        let exe = Executable::adopt(&self.inner, de.loaded_executable, inputs, outputs, donated).ok()?;
        self.inner.cache_hits.fetch_add(1, Ordering::Relaxed);
        Some(exe)
    }

    /// How many compiles of this client (all its handles) the compile cache answered.
    pub fn compile_cache_hits(&self) -> usize {
        self.inner.cache_hits.load(Ordering::Relaxed)
    }

    /// A handle to the same client whose compiles all carry `options` (XLA debug options set per
    /// executable, e.g. `("xla_cpu_use_onednn", Bool(true))`), in place of this handle's. Buffers
    /// and executables are shared between the handles; only compiles differ. An option the
    /// plugin does not know fails the compile with an error naming it (never an abort).
    pub fn with_compile_options(&self, options: Vec<(String, OptionValue)>) -> Client {
        Client { options: Arc::new(options), ..self.clone() }
    }

    /// A handle to the same client whose compiles go through the persistent compile cache in
    /// `dir` (`None`: no cache), in place of the one `GRAPHS_COMPILE_CACHE` named when the
    /// client was created. A program found there is loaded, not compiled; what is compiled is
    /// written there (`cache.rs` says what a hit requires).
    pub fn with_compile_cache(&self, dir: Option<PathBuf>) -> Client {
        Client { compile_cache: dir.map(Arc::new), ..self.clone() }
    }

    /// The options of [`Client::with_compile_options`] (empty by default).
    pub fn compile_options(&self) -> &[(String, OptionValue)] {
        &self.options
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

/// Protocol-buffer varint encoding.
fn push_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}
