//! `envs`: Gymnasium-style environments.
