//! Where `scripts/setup` unpacks the native pieces (the PJRT plugins, oneDNN): one place, read
//! by the plugin loader (`pjrt`) and the oneDNN backend (`onednn`).

use std::path::PathBuf;

/// `$MODERATE_DEPS_DIR`, else the workspace's `.deps`.
pub fn deps_dir() -> PathBuf {
    match std::env::var_os("MODERATE_DEPS_DIR") {
        Some(d) if !d.is_empty() => PathBuf::from(d),
        _ => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.deps")),
    }
}
