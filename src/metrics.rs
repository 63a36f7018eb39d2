//! Run-directory metric writers (in progress).
