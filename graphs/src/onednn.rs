//! The `onednn` dot backend: a `dot_general` of the common matmul forms lowers to a
//! `stablehlo.custom_call` (typed XLA FFI, `api_version = 4`) whose handler, registered in the
//! plugin through PJRT's FFI extension, runs a oneDNN matmul primitive inside the compiled
//! program. On CPUs with AMX, oneDNN runs bf16 operands on the tile units, which XLA:CPU's own
//! dot never reaches: it widens bf16 to f32 before Eigen sees it.
//!
//! Numerics: bf16 x bf16 operands with f32 accumulation and an f32 result (the contract of
//! `MatmulPrecision::Bf16`), or f32 x f32 -> f32 (oneDNN's AVX-512 kernels, for measurement).
//!
//! Which dots: one contracting axis each, no batch axis (rank 2) or the seed axis (rank 3,
//! axis 0) as the only batch axis, and each operand's contracting axis one of its last two:
//! C[b] = op(A[b]) op(B[b]) with op a transpose or not. Every forward dot of an MLP and both
//! dots of its VJP have this form. Transposes go in as strides, never copies: each of the four
//! transpose combinations is its own FFI target, so the handler needs no attributes.
//!
//! The library is loaded with `dlopen` from `.deps/` (`scripts/setup` fetches the pinned
//! `onednn-cpu-gomp` wheel); its C API facts are those of oneDNN 3.2's `dnnl.h`, and the XLA FFI
//! facts those of jaxlib 0.11.2's `xla/ffi/api/c_api.h`, the XLA the CPU plugin is built from.
//! Primitives are created once per shape and thread and cached with their memory objects (XLA
//! may run independent thunks on several threads; a per-thread cache needs no lock). Each runs
//! on one thread, the XLA thread that calls it (see [`run`] for the measurement), unless
//! `OMP_NUM_THREADS` is set.

use std::cell::RefCell;
use std::collections::HashMap;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::path::PathBuf;
use std::sync::OnceLock;

// ---------------------------------------------------------------------------------------------
// oneDNN's C API (dnnl.h, dnnl_types.h, dnnl_common_types.h of 3.2)
// ---------------------------------------------------------------------------------------------

type Status = c_int;
type Handle = *mut c_void;
type Dims = [i64; 12];

const DNNL_SUCCESS: Status = 0;
const DNNL_CPU: c_int = 1;
const DNNL_STREAM_IN_ORDER: u32 = 1;
const DNNL_BF16: c_int = 2;
const DNNL_F32: c_int = 3;
const DNNL_ARG_SRC: c_int = 1;
const DNNL_ARG_DST: c_int = 17;
const DNNL_ARG_WEIGHTS: c_int = 33;
const DNNL_QUERY_IMPL_INFO_STR: c_int = 8;

#[repr(C)]
struct ExecArg {
    arg: c_int,
    memory: Handle,
}

/// The oneDNN functions the backend calls.
struct Dnnl {
    engine_create: unsafe extern "C" fn(*mut Handle, c_int, usize) -> Status,
    stream_create: unsafe extern "C" fn(*mut Handle, Handle, u32) -> Status,
    stream_wait: unsafe extern "C" fn(Handle) -> Status,
    memory_desc_create_with_strides: unsafe extern "C" fn(*mut Handle, c_int, *const i64, c_int, *const i64) -> Status,
    memory_desc_destroy: unsafe extern "C" fn(Handle) -> Status,
    matmul_primitive_desc_create:
        unsafe extern "C" fn(*mut Handle, Handle, Handle, Handle, Handle, Handle, Handle) -> Status,
    primitive_desc_query: unsafe extern "C" fn(Handle, c_int, c_int, *mut c_void) -> Status,
    primitive_desc_destroy: unsafe extern "C" fn(Handle) -> Status,
    primitive_create: unsafe extern "C" fn(*mut Handle, Handle) -> Status,
    primitive_execute: unsafe extern "C" fn(Handle, Handle, c_int, *const ExecArg) -> Status,
    memory_create: unsafe extern "C" fn(*mut Handle, Handle, Handle, *mut c_void) -> Status,
    memory_set_data_handle: unsafe extern "C" fn(Handle, *mut c_void) -> Status,
    /// libgomp's, a dependency of this oneDNN build: the threads of the calling thread's
    /// parallel regions.
    omp_set_num_threads: unsafe extern "C" fn(c_int),
}

/// `dnnl_set_max_cpu_isa`: called once, before any primitive exists (later calls fail).
type SetMaxCpuIsa = unsafe extern "C" fn(c_int) -> Status;

// SAFETY: plain function pointers into a library that is never unloaded.
unsafe impl Send for Dnnl {}
unsafe impl Sync for Dnnl {}

/// Where `scripts/setup` unpacks libdnnl (`MODERATE_ONEDNN_LIB` overrides).
pub fn library_path() -> PathBuf {
    match std::env::var_os("MODERATE_ONEDNN_LIB") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => crate::deps::deps_dir().join("onednn-cpu-gomp/onednn_cpu_gomp-2023.2.0.data/data/lib/libdnnl.so.3"),
    }
}

fn load() -> Result<Dnnl, String> {
    let path = library_path();
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes())
        .map_err(|_| format!("{} contains a NUL byte", path.display()))?;
    // SAFETY: dlopen of a path; the library is kept loaded for the process.
    let handle = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL) };
    if handle.is_null() {
        // SAFETY: dlerror returns null or a NUL-terminated thread-local string.
        let why = unsafe { libc::dlerror() };
        let why = if why.is_null() {
            "unknown error".into()
        } else {
            unsafe { CStr::from_ptr(why) }.to_string_lossy().into_owned()
        };
        return Err(format!("oneDNN could not be loaded from {} ({why}); run scripts/setup", path.display()));
    }
    macro_rules! sym {
        ($name:literal: $t:ty) => {{
            // SAFETY: a symbol of the library just opened.
            let p = unsafe { libc::dlsym(handle, concat!($name, "\0").as_ptr() as *const c_char) };
            if p.is_null() {
                return Err(format!("{} has no symbol {}", path.display(), $name));
            }
            // SAFETY: the symbol is the dnnl.h function of this name, with this signature.
            unsafe { std::mem::transmute::<*mut c_void, $t>(p) }
        }};
    }
    // A cap of MODERATE_MAX_CPU_ISA reaches oneDNN's own dispatch before anything else runs,
    // so the kernels it hides are really absent (the probes below then fail as on such a CPU).
    let cpu = crate::cpu::cpu()?;
    if let Some(cap) = cpu.cap {
        let set_max_cpu_isa = sym!("dnnl_set_max_cpu_isa": SetMaxCpuIsa);
        // SAFETY: a plain enum argument; no primitive has been created in this process yet.
        let status = unsafe { set_max_cpu_isa(cap.onednn_max_isa()) };
        if status != DNNL_SUCCESS {
            return Err(format!(
                "oneDNN refused the cap {}={} (dnnl_set_max_cpu_isa returned status {status})",
                crate::cpu::MAX_ISA_VAR,
                cap.name()
            ));
        }
    }
    Ok(Dnnl {
        engine_create: sym!("dnnl_engine_create": unsafe extern "C" fn(*mut Handle, c_int, usize) -> Status),
        stream_create: sym!("dnnl_stream_create": unsafe extern "C" fn(*mut Handle, Handle, u32) -> Status),
        stream_wait: sym!("dnnl_stream_wait": unsafe extern "C" fn(Handle) -> Status),
        memory_desc_create_with_strides: sym!("dnnl_memory_desc_create_with_strides": unsafe extern "C" fn(*mut Handle, c_int, *const i64, c_int, *const i64) -> Status),
        memory_desc_destroy: sym!("dnnl_memory_desc_destroy": unsafe extern "C" fn(Handle) -> Status),
        matmul_primitive_desc_create: sym!("dnnl_matmul_primitive_desc_create": unsafe extern "C" fn(*mut Handle, Handle, Handle, Handle, Handle, Handle, Handle) -> Status),
        primitive_desc_query: sym!("dnnl_primitive_desc_query": unsafe extern "C" fn(Handle, c_int, c_int, *mut c_void) -> Status),
        primitive_desc_destroy: sym!("dnnl_primitive_desc_destroy": unsafe extern "C" fn(Handle) -> Status),
        primitive_create: sym!("dnnl_primitive_create": unsafe extern "C" fn(*mut Handle, Handle) -> Status),
        primitive_execute: sym!("dnnl_primitive_execute": unsafe extern "C" fn(Handle, Handle, c_int, *const ExecArg) -> Status),
        memory_create: sym!("dnnl_memory_create": unsafe extern "C" fn(*mut Handle, Handle, Handle, *mut c_void) -> Status),
        memory_set_data_handle: sym!("dnnl_memory_set_data_handle": unsafe extern "C" fn(Handle, *mut c_void) -> Status),
        omp_set_num_threads: sym!("omp_set_num_threads": unsafe extern "C" fn(c_int)),
    })
}

/// The loaded library, or why it is not there.
fn dnnl() -> Result<&'static Dnnl, String> {
    static DNNL: OnceLock<Result<Dnnl, String>> = OnceLock::new();
    DNNL.get_or_init(load).as_ref().map_err(|e| e.clone())
}

/// Whether this process may use the AMX bf16 tile units ([`crate::cpu::visible`]: the CPU has
/// them and `MODERATE_MAX_CPU_ISA` does not hide them).
pub fn cpu_has_amx() -> bool {
    crate::cpu::visible().amx
}

/// Why the backend cannot run here, or `None` when it can (the library loads). Whether it
/// gains is another matter: the bf16 speed-up needs AMX ([`cpu_has_amx`]).
pub fn unavailable() -> Option<String> {
    dnnl().err()
}

/// Whether oneDNN has a bf16 matmul on this CPU (AVX-512 BF16 or AMX, unless
/// `MODERATE_MAX_CPU_ISA` hides them): probed once by creating a small bf16 primitive. Without
/// one (an AVX2-only CPU) bf16 dots stay on XLA's dot.
pub fn bf16_supported() -> bool {
    static SUPPORTED: OnceLock<bool> = OnceLock::new();
    *SUPPORTED.get_or_init(|| {
        let Ok(d) = dnnl() else { return false };
        let mut engine: Handle = std::ptr::null_mut();
        // SAFETY: engine creation; a probe engine lives for the process.
        if unsafe { (d.engine_create)(&mut engine, DNNL_CPU, 0) } != DNNL_SUCCESS {
            return false;
        }
        let p = Problem { batch: 0, m: 2, k: 32, n: 2, transpose_a: false, transpose_b: false, bf16: true };
        create(d, engine, &p).is_ok()
    })
}

// ---------------------------------------------------------------------------------------------
// One matmul: its primitive and memory objects, cached per shape and thread
// ---------------------------------------------------------------------------------------------

/// A matmul problem: C[b] (m x n, row-major) = op(A[b]) (m x k) op(B[b]) (k x n).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Problem {
    /// Batch (the seed axis; 0 for a rank-2 dot).
    pub batch: i64,
    /// Rows of the result.
    pub m: i64,
    /// The contracted size.
    pub k: i64,
    /// Columns of the result.
    pub n: i64,
    /// A is stored k x m (its contracting axis comes first).
    pub transpose_a: bool,
    /// B is stored n x k.
    pub transpose_b: bool,
    /// bf16 operands (else f32); the result is f32 either way.
    pub bf16: bool,
}

struct Matmul {
    primitive: Handle,
    src: Handle,
    weights: Handle,
    dst: Handle,
}

struct ThreadState {
    engine: Handle,
    stream: Handle,
    matmuls: HashMap<Problem, Matmul>,
}

thread_local! {
    static STATE: RefCell<Option<ThreadState>> = const { RefCell::new(None) };
}

fn check(status: Status, what: &str) -> Result<(), String> {
    if status == DNNL_SUCCESS {
        Ok(())
    } else {
        Err(format!("oneDNN {what} failed with status {status}"))
    }
}

/// The memory descriptor of a [batch,] rows x cols view with the given strides.
fn memory_desc(
    d: &Dnnl,
    p: &Problem,
    rows: i64,
    cols: i64,
    row_stride: i64,
    col_stride: i64,
    dtype: c_int,
) -> Result<Handle, String> {
    let (mut dims, mut strides): (Dims, Dims) = ([0; 12], [0; 12]);
    let ndims = if p.batch > 0 {
        (dims[0], dims[1], dims[2]) = (p.batch, rows, cols);
        (strides[0], strides[1], strides[2]) = (rows * cols, row_stride, col_stride);
        3
    } else {
        (dims[0], dims[1]) = (rows, cols);
        (strides[0], strides[1]) = (row_stride, col_stride);
        2
    };
    let mut md: Handle = std::ptr::null_mut();
    // SAFETY: dims and strides hold `ndims` valid entries; md is written on success.
    check(
        unsafe { (d.memory_desc_create_with_strides)(&mut md, ndims, dims.as_ptr(), dtype, strides.as_ptr()) },
        "memory_desc_create",
    )?;
    Ok(md)
}

/// The primitive of `p` and the name of the oneDNN implementation it picked.
fn create(d: &Dnnl, engine: Handle, p: &Problem) -> Result<(Matmul, String), String> {
    let operand = if p.bf16 { DNNL_BF16 } else { DNNL_F32 };
    // A as m x k: stored m x k (row-major) or k x m (the transpose).
    let a = if p.transpose_a {
        memory_desc(d, p, p.m, p.k, 1, p.m, operand)?
    } else {
        memory_desc(d, p, p.m, p.k, p.k, 1, operand)?
    };
    let b = if p.transpose_b {
        memory_desc(d, p, p.k, p.n, 1, p.k, operand)?
    } else {
        memory_desc(d, p, p.k, p.n, p.n, 1, operand)?
    };
    let c = memory_desc(d, p, p.m, p.n, p.n, 1, DNNL_F32)?;
    let mut pd: Handle = std::ptr::null_mut();
    // SAFETY: valid descriptors; no bias; default attributes.
    let made = check(
        unsafe {
            (d.matmul_primitive_desc_create)(&mut pd, engine, a, b, std::ptr::null_mut(), c, std::ptr::null_mut())
        },
        "matmul_primitive_desc_create",
    );
    let result = made.and_then(|()| {
        let mut info: *const c_char = std::ptr::null();
        // SAFETY: the query writes a pointer to a string owned by the descriptor.
        check(
            unsafe { (d.primitive_desc_query)(pd, DNNL_QUERY_IMPL_INFO_STR, 0, &mut info as *mut _ as *mut c_void) },
            "primitive_desc_query",
        )?;
        let implementation =
            if info.is_null() { String::new() } else { unsafe { CStr::from_ptr(info) }.to_string_lossy().into_owned() };
        let mut primitive: Handle = std::ptr::null_mut();
        // SAFETY: a valid primitive descriptor.
        check(unsafe { (d.primitive_create)(&mut primitive, pd) }, "primitive_create")?;
        let mut mems = [std::ptr::null_mut(); 3];
        for (m, md) in mems.iter_mut().zip([a, b, c]) {
            // SAFETY: a null handle is replaced per call by memory_set_data_handle.
            check(unsafe { (d.memory_create)(m, md, engine, std::ptr::null_mut()) }, "memory_create")?;
        }
        Ok((Matmul { primitive, src: mems[0], weights: mems[1], dst: mems[2] }, implementation))
    });
    // SAFETY: descriptors are copied into the primitive and memory objects; ours can go.
    unsafe {
        if !pd.is_null() {
            (d.primitive_desc_destroy)(pd);
        }
        for md in [a, b, c] {
            (d.memory_desc_destroy)(md);
        }
    }
    result
}

static IMPLEMENTATIONS: std::sync::Mutex<std::collections::BTreeSet<String>> =
    std::sync::Mutex::new(std::collections::BTreeSet::new());

fn record_implementation(name: &str) {
    IMPLEMENTATIONS.lock().unwrap_or_else(|e| e.into_inner()).insert(name.to_string());
}

/// The oneDNN implementations this process has created matmul primitives with, in name order
/// (e.g. `brg:avx512_core_amx`): what a run records as having run its matmuls (the probe of
/// [`bf16_supported`] is not one of them).
pub fn implementations_used() -> Vec<String> {
    IMPLEMENTATIONS.lock().unwrap_or_else(|e| e.into_inner()).iter().cloned().collect()
}

static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// How many oneDNN matmuls this process has run: tests read it to know the custom call, not
/// XLA's dot, computed what they check.
pub fn calls() -> u64 {
    CALLS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Run `p` on raw buffers: `a` and `b` of the operand dtype, `c` f32, laid out as `p` says.
///
/// # Safety
/// The pointers must hold the sizes `p` implies for the duration of the call.
pub unsafe fn run(p: &Problem, a: *mut c_void, b: *mut c_void, c: *mut c_void) -> Result<(), String> {
    let d = dnnl()?;
    STATE.with(|cell| {
        let mut state = cell.borrow_mut();
        if state.is_none() {
            // One thread per matmul, inside the XLA thread that runs the custom call, unless
            // OMP_NUM_THREADS says otherwise: XLA already runs independent thunks (the two
            // critics, the actor) on its own threads, and an OpenMP team of two on two cores
            // stalls whenever the other core is busy. Measured on SAC Hopper-v4, bf16, 2 cores
            // (`bench train`, 3 alternating repeats): at S = 5 one thread gave 1.18-1.37x XLA's
            // dot against 1.01-1.10x with two; at S = 1 the two were within the noise.
            if std::env::var_os("OMP_NUM_THREADS").is_none() {
                // SAFETY: libgomp's setter of the calling thread's team size; no pointers.
                unsafe { (d.omp_set_num_threads)(1) };
            }
            let (mut engine, mut stream) = (std::ptr::null_mut(), std::ptr::null_mut());
            check(unsafe { (d.engine_create)(&mut engine, DNNL_CPU, 0) }, "engine_create")?;
            check(unsafe { (d.stream_create)(&mut stream, engine, DNNL_STREAM_IN_ORDER) }, "stream_create")?;
            *state = Some(ThreadState { engine, stream, matmuls: HashMap::new() });
        }
        let st = state.as_mut().expect("just set");
        if !st.matmuls.contains_key(p) {
            let (m, implementation) = create(d, st.engine, p)?;
            record_implementation(&implementation);
            st.matmuls.insert(*p, m);
        }
        let m = &st.matmuls[p];
        unsafe {
            check((d.memory_set_data_handle)(m.src, a), "memory_set_data_handle")?;
            check((d.memory_set_data_handle)(m.weights, b), "memory_set_data_handle")?;
            check((d.memory_set_data_handle)(m.dst, c), "memory_set_data_handle")?;
            let args = [
                ExecArg { arg: DNNL_ARG_SRC, memory: m.src },
                ExecArg { arg: DNNL_ARG_WEIGHTS, memory: m.weights },
                ExecArg { arg: DNNL_ARG_DST, memory: m.dst },
            ];
            check((d.primitive_execute)(m.primitive, st.stream, 3, args.as_ptr()), "primitive_execute")?;
            check((d.stream_wait)(st.stream), "stream_wait")?;
        }
        CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Ok(())
    })
}

// ---------------------------------------------------------------------------------------------
// The XLA FFI side (xla/ffi/api/c_api.h of jaxlib 0.11.2)
// ---------------------------------------------------------------------------------------------

const FFI_API_MAJOR: i32 = 0;
const FFI_API_MINOR: i32 = 4;
const FFI_EXTENSION_METADATA: c_int = 1;
const FFI_STAGE_EXECUTE: c_int = 3;
const FFI_ERROR_INVALID_ARGUMENT: c_int = 3;
const FFI_ERROR_INTERNAL: c_int = 13;
const FFI_BF16: c_int = 16;
const FFI_F32: c_int = 11;

#[repr(C)]
struct InternalExtension {
    struct_size: usize,
    kind: c_int,
    next: *mut InternalExtension,
}

#[repr(C)]
struct ApiVersion {
    struct_size: usize,
    extension_start: *mut InternalExtension,
    major: c_int,
    minor: c_int,
}

#[repr(C)]
struct Metadata {
    struct_size: usize,
    api_version: ApiVersion,
    traits: u32,
}

#[repr(C)]
struct MetadataExtension {
    base: InternalExtension,
    metadata: *mut Metadata,
}

#[repr(C)]
struct ErrorCreateArgs {
    struct_size: usize,
    extension_start: *mut InternalExtension,
    message: *const c_char,
    code: c_int,
}

/// The head of `XLA_FFI_Api`: only the error constructor is used.
#[repr(C)]
struct FfiApi {
    struct_size: usize,
    extension_start: *mut InternalExtension,
    api_version: ApiVersion,
    internal_api: *const c_void,
    error_create: unsafe extern "C" fn(*mut ErrorCreateArgs) -> *mut c_void,
}

#[repr(C)]
struct FfiBuffer {
    struct_size: usize,
    extension_start: *mut InternalExtension,
    dtype: c_int,
    data: *mut c_void,
    rank: i64,
    dims: *const i64,
}

#[repr(C)]
struct FfiList {
    struct_size: usize,
    extension_start: *mut InternalExtension,
    size: i64,
    types: *const c_int,
    items: *const *mut FfiBuffer,
}

#[repr(C)]
struct CallFrame {
    struct_size: usize,
    extension_start: *mut InternalExtension,
    api: *const FfiApi,
    ctx: *mut c_void,
    stage: c_int,
    args: FfiList,
    rets: FfiList,
}

fn ffi_error(api: *const FfiApi, code: c_int, message: &str) -> *mut c_void {
    let msg = std::ffi::CString::new(message.replace('\0', " ")).expect("no NUL");
    let mut args = ErrorCreateArgs {
        struct_size: std::mem::size_of::<ErrorCreateArgs>(),
        extension_start: std::ptr::null_mut(),
        message: msg.as_ptr(),
        code,
    };
    // SAFETY: the runtime's API table; it copies the message.
    unsafe { ((*api).error_create)(&mut args) }
}

/// The handler body of one transpose combination.
///
/// # Safety
/// `frame` is the call frame XLA passes a typed FFI handler.
unsafe fn handle(frame: *mut CallFrame, transpose_a: bool, transpose_b: bool) -> *mut c_void {
    let f = &*frame;
    // Registration asks the handler for its metadata first: the FFI version it was written for.
    let mut ext = f.extension_start;
    while !ext.is_null() {
        if (*ext).kind == FFI_EXTENSION_METADATA {
            let m = &mut *(*(ext as *mut MetadataExtension)).metadata;
            m.api_version.major = FFI_API_MAJOR;
            m.api_version.minor = FFI_API_MINOR;
            m.traits = 0;
            return std::ptr::null_mut();
        }
        ext = (*ext).next;
    }
    if f.stage != FFI_STAGE_EXECUTE {
        return std::ptr::null_mut();
    }
    if f.args.size != 2 || f.rets.size != 1 {
        return ffi_error(
            f.api,
            FFI_ERROR_INVALID_ARGUMENT,
            &format!("onednn matmul: expects 2 operands and 1 result, got {} and {}", f.args.size, f.rets.size),
        );
    }
    let (a, b, c) = (&**f.args.items, &**f.args.items.add(1), &**f.rets.items);
    let dims = |x: &FfiBuffer| std::slice::from_raw_parts(x.dims, x.rank as usize).to_vec();
    let (ad, bd, cd) = (dims(a), dims(b), dims(c));
    let bf16 = a.dtype == FFI_BF16;
    let rank = ad.len();
    let shapes_ok = (rank == 2 || rank == 3)
        && bd.len() == rank
        && cd.len() == rank
        && a.dtype == b.dtype
        && (bf16 || a.dtype == FFI_F32)
        && c.dtype == FFI_F32;
    if !shapes_ok {
        return ffi_error(
            f.api,
            FFI_ERROR_INVALID_ARGUMENT,
            &format!(
                "onednn matmul: unsupported operands {ad:?} x {bd:?} -> {cd:?} (dtypes {} {} {})",
                a.dtype, b.dtype, c.dtype
            ),
        );
    }
    let (r, s) = (rank - 2, rank - 1);
    let (m, k) = if transpose_a { (ad[s], ad[r]) } else { (ad[r], ad[s]) };
    let (kb, n) = if transpose_b { (bd[s], bd[r]) } else { (bd[r], bd[s]) };
    let batch = if rank == 3 { ad[0] } else { 0 };
    if kb != k || cd[r] != m || cd[s] != n || (rank == 3 && (bd[0] != batch || cd[0] != batch)) {
        return ffi_error(
            f.api,
            FFI_ERROR_INVALID_ARGUMENT,
            &format!("onednn matmul: operands {ad:?} x {bd:?} do not give {cd:?}"),
        );
    }
    let p = Problem { batch, m, k, n, transpose_a, transpose_b, bf16 };
    match run(&p, a.data, b.data, c.data) {
        Ok(_) => std::ptr::null_mut(),
        Err(e) => ffi_error(f.api, FFI_ERROR_INTERNAL, &e),
    }
}

macro_rules! handlers {
    ($($name:ident: $ta:expr, $tb:expr;)+) => {
        $(
            unsafe extern "C" fn $name(frame: *mut c_void) -> *mut c_void {
                // SAFETY: XLA calls a typed FFI handler with its call frame.
                unsafe { handle(frame as *mut CallFrame, $ta, $tb) }
            }
        )+
    };
}

handlers! {
    matmul_nn: false, false;
    matmul_tn: true, false;
    matmul_nt: false, true;
    matmul_tt: true, true;
}

/// The FFI target of a transpose combination (`_tn`: A stored transposed).
pub fn target_name(transpose_a: bool, transpose_b: bool) -> &'static str {
    match (transpose_a, transpose_b) {
        (false, false) => "moderate_onednn_matmul_nn",
        (true, false) => "moderate_onednn_matmul_tn",
        (false, true) => "moderate_onednn_matmul_nt",
        (true, true) => "moderate_onednn_matmul_tt",
    }
}

/// Every (target name, handler) pair to register.
pub fn handlers() -> [(&'static str, unsafe extern "C" fn(*mut c_void) -> *mut c_void); 4] {
    [
        (target_name(false, false), matmul_nn),
        (target_name(true, false), matmul_tn),
        (target_name(false, true), matmul_nt),
        (target_name(true, true), matmul_tt),
    ]
}

#[cfg(test)]
mod tests;
