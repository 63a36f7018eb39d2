//! The shared state behind every handle of one PJRT client (the client itself, its buffers and
//! executables): the API table and the client, destroyed when the last handle goes. Its own
//! module so that the client, buffer and executable modules each use it without using each
//! other.

use std::path::PathBuf;
use std::sync::atomic::AtomicUsize;

use super::call::call;
use super::ffi::{self, Args};

/// The shared state behind every handle; dropping the last handle destroys the PJRT client.
pub(super) struct SharedClient {
    pub(super) api: &'static ffi::PJRT_Api,
    pub(super) client: *mut ffi::PJRT_Client,
    pub(super) device: *mut ffi::PJRT_Device,
    pub(super) platform: String,
    pub(super) version: (i32, i32),
    pub(super) path: PathBuf,
    pub(super) live: AtomicUsize,
    /// Compiles answered by the compile cache (`cache.rs`).
    pub(super) cache_hits: AtomicUsize,
}

// SAFETY: PJRT clients, buffers and executables are thread-safe objects (the C API wraps XLA's
// PjRtClient, whose methods may be called concurrently); the raw pointers are only handles.
unsafe impl Send for SharedClient {}
unsafe impl Sync for SharedClient {}

impl Drop for SharedClient {
    fn drop(&mut self) {
        let mut d = ffi::PJRT_Client_Destroy_Args::new();
        d.client = self.client;
        if let Err(e) = call!(self.api, Client_Destroy, &mut d) {
            eprintln!("graphs::pjrt: {e:#}");
        }
    }
}
