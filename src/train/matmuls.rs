//! The matmul settings every program of a run is traced and lowered with: the operand precision
//! (`matmul_precision`) and the library that runs the dots (`dot_backend`), resolved once on
//! the machine the run is on. Training, the bias evaluations, `moderate eval` and the benches
//! all compile through [`Matmuls::apply`], so a run's programs never mix two settings.
//!
//! `dot_backend = "onednn"` falls back to XLA's dot, with a one-line note that says why, where
//! oneDNN cannot run: its library does not load (no `scripts/setup`), or the run's bf16
//! operands have no oneDNN kernel on this CPU (neither AMX nor AVX-512 BF16). A machine with
//! AVX-512 BF16 but no AMX keeps the oneDNN backend: its bf16 kernels there still beat XLA's f32
//! dot (docs/benchmarks.md, "The oneDNN custom call"), and the note says which units run them.

use crate::config::{DotBackend, MatmulPrecision, TrainConfig};
use graphs::pjrt::Client;
use graphs::prims::DotBackend as Lowering;

/// A run's resolved matmul settings.
#[derive(Clone, Debug)]
pub struct Matmuls {
    precision: MatmulPrecision,
    backend: DotBackend,
    /// Why the requested backend is not the one that runs, or which units run it; printed once.
    pub note: Option<String>,
}

impl Matmuls {
    /// The settings of `cfg` on this machine, after printing their note (if any) to stderr.
    /// For `onednn` this registers its FFI handlers in `client`'s plugin (the programs compiled
    /// after it call them).
    pub fn resolve(cfg: &TrainConfig, client: &Client) -> Matmuls {
        let m = Matmuls::decide(cfg, client);
        if let Some(note) = &m.note {
            eprintln!("{note}");
        }
        m
    }

    fn decide(cfg: &TrainConfig, client: &Client) -> Matmuls {
        let precision = cfg.matmul_precision;
        let keep = |backend, note| Matmuls { precision, backend, note };
        if cfg.dot_backend == DotBackend::Xla {
            return keep(DotBackend::Xla, None);
        }
        if let Err(e) = client.enable_onednn_dots() {
            return keep(
                DotBackend::Xla,
                Some(format!("dot_backend = \"onednn\": {e:#}; the matmuls run on XLA's dot")),
            );
        }
        let bf16 = precision == MatmulPrecision::Bf16;
        if bf16 && !graphs::onednn::bf16_supported() {
            let why = "oneDNN has no bf16 matmul on this CPU (neither AMX nor AVX-512 BF16)";
            return keep(
                DotBackend::Xla,
                Some(format!("dot_backend = \"onednn\": {why}; the matmuls run on XLA's dot")),
            );
        }
        let note = (bf16 && !graphs::onednn::cpu_has_amx()).then(|| {
            "dot_backend = \"onednn\": this CPU has no AMX; oneDNN runs the bf16 matmuls on AVX-512 BF16".into()
        });
        keep(DotBackend::Onednn, note)
    }

    /// Run `f` (a trace, a lowering, a compile) with these settings; the previous ones come back
    /// afterwards.
    pub fn apply<R>(&self, f: impl FnOnce() -> R) -> R {
        let lowering = match self.backend {
            DotBackend::Xla => Lowering::Xla,
            DotBackend::Onednn => Lowering::OneDnn,
        };
        graphs::prims::with_dot_backend(lowering, || graphs::ops::with_matmul_precision(self.precision.into(), f))
    }

    /// The backend that runs the dots (after any fall-back).
    pub fn backend(&self) -> DotBackend {
        self.backend
    }

    /// What ran, for `summary.json` and the benches: the backend's name, and for `onednn` the
    /// oneDNN implementations this process created (e.g. `brg:avx512_core_amx`), which exist
    /// only once a program has run.
    pub fn record(&self) -> serde_json::Value {
        let kernels = match self.backend {
            DotBackend::Xla => vec![],
            DotBackend::Onednn => graphs::onednn::implementations_used(),
        };
        serde_json::json!({ "backend": self.backend.name(), "onednn_kernels": kernels })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{default_config, Algo};

    #[test]
    fn xla_needs_nothing_and_onednn_either_runs_or_says_why_not() {
        let client = Client::cpu().unwrap();
        let mut cfg = default_config(Algo::Sac, "Pendulum-v1");
        let m = Matmuls::resolve(&cfg, &client);
        assert_eq!((m.backend(), m.note.is_none()), (DotBackend::Xla, true));
        assert_eq!(m.record()["backend"], "xla");
        cfg.dot_backend = DotBackend::Onednn;
        cfg.matmul_precision = MatmulPrecision::Bf16;
        let m = Matmuls::resolve(&cfg, &client);
        let expect = if graphs::onednn::unavailable().is_none() && graphs::onednn::bf16_supported() {
            DotBackend::Onednn
        } else {
            DotBackend::Xla
        };
        assert_eq!(m.backend(), expect, "{:?}", m.note);
        if expect == DotBackend::Xla {
            assert!(m.note.as_deref().is_some_and(|n| n.contains("XLA's dot")), "{:?}", m.note);
        }
    }
}
