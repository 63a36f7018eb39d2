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

/// What the machine offers the `onednn` backend.
#[derive(Clone, Debug)]
struct Probe {
    /// The library loaded and its handlers registered, or why not.
    loaded: Result<(), String>,
    /// oneDNN created a bf16 matmul here.
    bf16_kernel: bool,
    /// The AMX tile units are there and not hidden.
    amx: bool,
    /// `MODERATE_MAX_CPU_ISA`, named in the notes of what it hides.
    cap: Option<graphs::cpu::Isa>,
}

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
        let m = Matmuls::choose(cfg, || Probe {
            loaded: client.enable_onednn_dots().map_err(|e| format!("{e:#}")),
            bf16_kernel: graphs::onednn::bf16_supported(),
            amx: graphs::onednn::cpu_has_amx(),
            cap: graphs::cpu::cpu().ok().and_then(|c| c.cap),
        });
        if let Some(note) = &m.note {
            eprintln!("{note}");
        }
        m
    }

    /// The settings of `cfg` given what the probe found: the decision alone, so that every
    /// branch is tested on any CPU.
    /// The probe runs only for `onednn`: a run on XLA's dot reads none of it.
    fn choose(cfg: &TrainConfig, probe: impl FnOnce() -> Probe) -> Matmuls {
        let precision = cfg.matmul_precision;
        let keep = |backend, note| Matmuls { precision, backend, note };
        let fallback_note = |why: &str| Some(format!("dot_backend = \"onednn\": {why}; the matmuls run on XLA's dot"));
        if cfg.dot_backend == DotBackend::Xla {
            return keep(DotBackend::Xla, None);
        }
        let probe = probe();
        if let Err(e) = &probe.loaded {
            return keep(DotBackend::Xla, fallback_note(e));
        }
        let hidden =
            probe.cap.map(|c| format!(", hidden by {}={}", graphs::cpu::MAX_ISA_VAR, c.name())).unwrap_or_default();
        let bf16 = precision == MatmulPrecision::Bf16;
        if bf16 && !probe.bf16_kernel {
            let why = format!("oneDNN has no bf16 matmul on this CPU (neither AMX nor AVX-512 BF16{hidden})");
            return keep(DotBackend::Xla, fallback_note(&why));
        }
        let note = (bf16 && !probe.amx).then(|| {
            format!("dot_backend = \"onednn\": this CPU has no AMX{hidden}; oneDNN runs the bf16 matmuls on its vector units")
        });
        keep(DotBackend::Onednn, note)
    }

    /// Run `f` (a trace, a lowering, a compile) with these settings; the previous ones come back
    /// afterwards.
    pub fn apply<R>(&self, f: impl FnOnce() -> R) -> R {
        let lowering = if self.backend == DotBackend::Xla { Lowering::Xla } else { Lowering::OneDnn };
        graphs::prims::with_dot_backend(lowering, || graphs::ops::with_matmul_precision(self.precision.into(), f))
    }

    /// The backend that runs the dots (after any fall-back).
    pub fn backend(&self) -> DotBackend {
        self.backend
    }

    /// What ran, for `summary.json` and the benches: the backend's name, for `onednn` the
    /// oneDNN implementations this process created (e.g. `brg:avx512_core_amx`), which exist
    /// only once a program has run, the note of a fall-back (or `null`), the CPU's line
    /// ([`graphs::cpu::describe`]: what the kernels could use), and XLA's thread count and the
    /// CPUs the process was allowed (`graphs::pjrt::threads`).
    pub fn record(&self) -> serde_json::Value {
        let kernels = if self.backend == DotBackend::Xla { vec![] } else { graphs::onednn::implementations_used() };
        serde_json::json!({
            "backend": self.backend.name(),
            "onednn_kernels": kernels,
            "note": self.note,
            "cpu": graphs::cpu::describe(),
            "xla_threads": graphs::pjrt::threads::xla_threads().ok(),
            "cpu_affinity": graphs::pjrt::threads::affinity(),
        })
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
        let kernel = graphs::onednn::unavailable().is_none() && graphs::onednn::bf16_supported();
        let expect = if kernel { DotBackend::Onednn } else { DotBackend::Xla };
        let ran = if kernel { "oneDNN's bf16 kernel" } else { "the fall-back to XLA's dot" };
        eprintln!("ran: {ran} on {}", graphs::cpu::describe());
        assert_eq!(m.backend(), expect, "{:?}", m.note);
        if expect == DotBackend::Xla {
            assert!(m.note.as_deref().is_some_and(|n| n.contains("XLA's dot")), "{:?}", m.note);
        }
        assert_eq!(m.record()["cpu"], graphs::cpu::describe());
        assert_eq!(m.record()["xla_threads"], graphs::pjrt::threads::xla_threads().unwrap());
    }

    /// Every branch of the decision, whatever this CPU has: the probe's findings are inputs.
    #[test]
    fn each_finding_of_the_probe_gives_its_backend_and_one_line_note() {
        let mut cfg = default_config(Algo::Sac, "Pendulum-v1");
        cfg.dot_backend = DotBackend::Onednn;
        let probe = |loaded: bool, bf16_kernel, amx, cap| Probe {
            loaded: loaded.then_some(()).ok_or("oneDNN could not be loaded from x (gone); run scripts/setup".into()),
            bf16_kernel,
            amx,
            cap,
        };
        let cases: [(MatmulPrecision, Probe, DotBackend, Option<&str>); 6] = [
            (MatmulPrecision::F32, probe(true, false, false, None), DotBackend::Onednn, None),
            (MatmulPrecision::Bf16, probe(true, true, true, None), DotBackend::Onednn, None),
            (
                MatmulPrecision::Bf16,
                probe(true, true, false, None),
                DotBackend::Onednn,
                Some("this CPU has no AMX; oneDNN runs the bf16 matmuls on its vector units"),
            ),
            (
                MatmulPrecision::Bf16,
                probe(true, false, false, None),
                DotBackend::Xla,
                Some("oneDNN has no bf16 matmul on this CPU (neither AMX nor AVX-512 BF16); the matmuls run on XLA's dot"),
            ),
            (
                MatmulPrecision::Bf16,
                probe(true, false, false, Some(graphs::cpu::Isa::Avx2)),
                DotBackend::Xla,
                Some("(neither AMX nor AVX-512 BF16, hidden by MODERATE_MAX_CPU_ISA=avx2); the matmuls run on XLA's dot"),
            ),
            (MatmulPrecision::F32, probe(false, true, true, None), DotBackend::Xla, Some("run scripts/setup; the matmuls run on XLA's dot")),
        ];
        for (precision, p, backend, note) in cases {
            cfg.matmul_precision = precision;
            let m = Matmuls::choose(&cfg, || p.clone());
            assert_eq!(m.backend(), backend, "{precision:?} {p:?}");
            match note {
                None => assert_eq!(m.note, None, "{precision:?} {p:?}"),
                Some(n) => {
                    let got = m.note.unwrap_or_default();
                    assert!(got.contains(n) && !got.contains('\n'), "{precision:?} {p:?}: {got}");
                }
            }
        }
        cfg.dot_backend = DotBackend::Xla;
        assert_eq!(Matmuls::choose(&cfg, || probe(false, false, false, None)).backend(), DotBackend::Xla);
    }
}
