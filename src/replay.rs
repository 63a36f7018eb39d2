//! Host replay buffer (in progress).
