//! PJRT layer (placeholder until the FFI lands).
