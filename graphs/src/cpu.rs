//! The CPU this process runs on, as the matmul paths see it: its model, its cores, and the
//! four features a dot's kernel depends on (AVX2, AVX-512, AVX-512 BF16, AMX).
//!
//! `MODERATE_MAX_CPU_ISA` (one of [`Isa::NAMES`]) hides every feature above the named one from
//! this process: from [`visible`], which the notes and the benches read, and from oneDNN, whose
//! own dispatch is capped at the same level when it is loaded (`dnnl_set_max_cpu_isa`), so a
//! hidden kernel is really absent and not only unreported. That is how the suite runs the
//! fall-back paths of an AVX2-only CPU on an AVX-512 or AMX machine. XLA's own code generation
//! is not capped: its dot widens bf16 to f32 and runs on every CPU alike.

use std::sync::OnceLock;

/// The environment variable that caps the features this process uses.
pub const MAX_ISA_VAR: &str = "MODERATE_MAX_CPU_ISA";

/// A level of the x86-64 vector extensions, each including the ones before it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// x86-64 without AVX2 (SSE4.1 and AVX at most).
    Baseline,
    /// 256-bit FMA.
    Avx2,
    /// 512-bit vectors (AVX-512 F, BW, VL, DQ: oneDNN's `avx512_core`).
    Avx512,
    /// AVX-512 with the bf16 dot product (`vdpbf16ps`).
    Avx512Bf16,
    /// The AMX bf16 tile units.
    Amx,
}

impl Isa {
    /// Every level, lowest first.
    pub const ALL: [Isa; 5] = [Isa::Baseline, Isa::Avx2, Isa::Avx512, Isa::Avx512Bf16, Isa::Amx];
    /// The names `MODERATE_MAX_CPU_ISA` takes, in the order of [`Isa::ALL`].
    pub const NAMES: [&'static str; 5] = ["baseline", "avx2", "avx512", "avx512_bf16", "amx"];

    /// The level's name, as `MODERATE_MAX_CPU_ISA` spells it.
    pub fn name(self) -> &'static str {
        Isa::NAMES[self as usize]
    }

    /// The level named `s`, or an error that names the variable and the accepted names.
    pub fn parse(s: &str) -> Result<Isa, String> {
        Isa::NAMES
            .iter()
            .position(|n| n.eq_ignore_ascii_case(s.trim()))
            .map(|i| Isa::ALL[i])
            .ok_or_else(|| format!("{MAX_ISA_VAR}={s:?} is not a CPU level; expected one of {}", Isa::NAMES.join(", ")))
    }

    /// oneDNN's `dnnl_cpu_isa_t` for this cap (dnnl_types.h of oneDNN 3.2): the highest of its
    /// levels that uses nothing above ours.
    pub fn onednn_max_isa(self) -> i32 {
        match self {
            Isa::Baseline => 0x3,    // dnnl_cpu_isa_avx
            Isa::Avx2 => 0x7,        // dnnl_cpu_isa_avx2
            Isa::Avx512 => 0x67,     // dnnl_cpu_isa_avx512_core_vnni
            Isa::Avx512Bf16 => 0xe7, // dnnl_cpu_isa_avx512_core_bf16
            Isa::Amx => 0xfef,       // dnnl_cpu_isa_avx512_core_amx
        }
    }
}

/// Which of the four features a CPU has (or shows).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Features {
    /// AVX2 with FMA.
    pub avx2: bool,
    /// AVX-512 F, BW, VL and DQ.
    pub avx512: bool,
    /// AVX-512 BF16.
    pub avx512_bf16: bool,
    /// AMX-BF16, enabled by the operating system.
    pub amx: bool,
}

impl Features {
    /// These features with every one above `cap` hidden.
    pub fn capped(self, cap: Isa) -> Features {
        Features {
            avx2: self.avx2 && cap >= Isa::Avx2,
            avx512: self.avx512 && cap >= Isa::Avx512,
            avx512_bf16: self.avx512_bf16 && cap >= Isa::Avx512Bf16,
            amx: self.amx && cap >= Isa::Amx,
        }
    }

    /// The features present, by name ("AVX2, AVX-512, AVX-512 BF16, AMX"), or "none of AVX2,
    /// AVX-512, AVX-512 BF16, AMX".
    pub fn names(self) -> String {
        let all =
            [(self.avx2, "AVX2"), (self.avx512, "AVX-512"), (self.avx512_bf16, "AVX-512 BF16"), (self.amx, "AMX")];
        let have: Vec<&str> = all.iter().filter(|(on, _)| *on).map(|(_, n)| *n).collect();
        if have.is_empty() {
            "none of AVX2, AVX-512, AVX-512 BF16, AMX".into()
        } else {
            have.join(", ")
        }
    }
}

/// This machine's CPU, as detected and as this process may use it.
#[derive(Clone, Debug)]
pub struct Cpu {
    /// The brand string (e.g. "AMD EPYC 7B13"), or "unknown CPU".
    pub model: String,
    /// The cores this process may run on (its affinity and cgroup quota included).
    pub cores: usize,
    /// What the CPU and the operating system support.
    pub detected: Features,
    /// The cap of `MODERATE_MAX_CPU_ISA`, if set.
    pub cap: Option<Isa>,
    /// What this process uses: `detected` under `cap`.
    pub visible: Features,
}

impl Cpu {
    /// One line for logs and records: "AMD EPYC 7B13, 2 cores, AVX2 (no AVX-512, AVX-512 BF16,
    /// AMX)", with the cap and what it hides when one is set.
    pub fn describe(&self) -> String {
        let v = self.visible;
        let missing: Vec<&str> =
            [(v.avx2, "AVX2"), (v.avx512, "AVX-512"), (v.avx512_bf16, "AVX-512 BF16"), (v.amx, "AMX")]
                .iter()
                .filter(|(on, _)| !*on)
                .map(|(_, n)| *n)
                .collect();
        let mut line = format!("{}, {} cores, {}", self.model, self.cores, v.names());
        if !missing.is_empty() && v != Features::default() {
            line += &format!(" (no {})", missing.join(", "));
        }
        if let Some(cap) = self.cap {
            let hidden = self.detected != self.visible;
            line += &format!("; {MAX_ISA_VAR}={}", cap.name());
            if hidden {
                line += &format!(" hides what the CPU has: {}", self.detected.names());
            }
        }
        line
    }
}

/// The CPU as this process sees it, or the error of a `MODERATE_MAX_CPU_ISA` that names no
/// level (every use of the features reports it; none guesses a cap).
pub fn cpu() -> Result<&'static Cpu, String> {
    static CPU: OnceLock<Result<Cpu, String>> = OnceLock::new();
    CPU.get_or_init(|| {
        let cap = match std::env::var(MAX_ISA_VAR) {
            Ok(s) if !s.trim().is_empty() => Some(Isa::parse(&s)?),
            Ok(_) | Err(std::env::VarError::NotPresent) => None,
            Err(std::env::VarError::NotUnicode(s)) => {
                return Err(format!(
                    "{MAX_ISA_VAR}={s:?} is not a CPU level; expected one of {}",
                    Isa::NAMES.join(", ")
                ))
            }
        };
        let detected = detect();
        Ok(Cpu {
            model: model(),
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            detected,
            cap,
            visible: cap.map_or(detected, |c| detected.capped(c)),
        })
    })
    .as_ref()
    .map_err(|e| e.clone())
}

/// The features this process may use; none where `MODERATE_MAX_CPU_ISA` is not a level (the
/// callers that can fail report [`cpu`]'s error).
pub fn visible() -> Features {
    cpu().map(|c| c.visible).unwrap_or_default()
}

/// [`Cpu::describe`] of this process, or the cap's error.
pub fn describe() -> String {
    cpu().map_or_else(|e| e, |c| c.describe())
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Features {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    let avx512 = std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512vl")
        && std::arch::is_x86_feature_detected!("avx512dq");
    // AMX has no stable detection macro: CPUID.(7,0):EDX[22] is AMX-BF16, and the operating
    // system must enable the tile state (XCR0 bits 17 and 18) for a program to use it.
    #[allow(unused_unsafe)]
    let amx = unsafe {
        let max_leaf = __cpuid(0).eax;
        let osxsave = __cpuid(1).ecx & (1 << 27) != 0;
        max_leaf >= 7 && __cpuid_count(7, 0).edx & (1 << 22) != 0 && osxsave && xcr0() & (0b11 << 17) == (0b11 << 17)
    };
    Features {
        avx2: std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
        avx512,
        avx512_bf16: avx512 && std::arch::is_x86_feature_detected!("avx512bf16"),
        amx: avx512 && amx,
    }
}

/// The XCR0 register: the state components the operating system saves (only read once CPUID
/// says OSXSAVE).
#[cfg(target_arch = "x86_64")]
fn xcr0() -> u64 {
    #[target_feature(enable = "xsave")]
    unsafe fn read() -> u64 {
        std::arch::x86_64::_xgetbv(0)
    }
    // SAFETY: called only where CPUID reports OSXSAVE, which makes xgetbv available.
    unsafe { read() }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Features {
    Features::default()
}

/// The CPU's brand string (CPUID leaves 0x80000002-4), trimmed.
#[cfg(target_arch = "x86_64")]
fn model() -> String {
    use std::arch::x86_64::__cpuid;
    #[allow(unused_unsafe)]
    let bytes: Vec<u8> = unsafe {
        if __cpuid(0x8000_0000).eax < 0x8000_0004 {
            return "unknown CPU".into();
        }
        (0x8000_0002u32..=0x8000_0004)
            .flat_map(|leaf| {
                let r = __cpuid(leaf);
                [r.eax, r.ebx, r.ecx, r.edx].into_iter().flat_map(u32::to_le_bytes)
            })
            .collect()
    };
    let s = String::from_utf8_lossy(&bytes).trim_matches(|c: char| c == '\0' || c.is_whitespace()).to_string();
    let s = s.split_whitespace().collect::<Vec<_>>().join(" ");
    if s.is_empty() {
        "unknown CPU".into()
    } else {
        s
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn model() -> String {
    "unknown CPU".into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cap_hides_every_feature_above_it_and_nothing_at_or_below() {
        let all = Features { avx2: true, avx512: true, avx512_bf16: true, amx: true };
        let got: Vec<Features> = Isa::ALL.iter().map(|&c| all.capped(c)).collect();
        let f = |a, b, c, d| Features { avx2: a, avx512: b, avx512_bf16: c, amx: d };
        assert_eq!(
            got,
            [
                f(false, false, false, false),
                f(true, false, false, false),
                f(true, true, false, false),
                f(true, true, true, false),
                all
            ]
        );
        // A cap above what the CPU has shows nothing new.
        let avx2_only = f(true, false, false, false);
        assert_eq!(avx2_only.capped(Isa::Amx), avx2_only);
    }

    #[test]
    fn levels_parse_by_name_and_a_wrong_one_is_named_with_the_choices() {
        for (isa, name) in Isa::ALL.iter().zip(Isa::NAMES) {
            assert_eq!(Isa::parse(name), Ok(*isa));
            assert_eq!(isa.name(), name);
        }
        assert_eq!(Isa::parse(" AVX512_BF16 "), Ok(Isa::Avx512Bf16));
        let e = Isa::parse("avx-512").unwrap_err();
        assert!(
            e.contains("MODERATE_MAX_CPU_ISA=\"avx-512\"") && e.contains("baseline, avx2, avx512, avx512_bf16, amx"),
            "{e}"
        );
    }

    #[test]
    fn the_line_names_the_model_cores_features_and_what_a_cap_hides() {
        let detected = Features { avx2: true, avx512: true, avx512_bf16: true, amx: false };
        let mut c = Cpu { model: "AMD EPYC".into(), cores: 2, detected, cap: None, visible: detected };
        assert_eq!(c.describe(), "AMD EPYC, 2 cores, AVX2, AVX-512, AVX-512 BF16 (no AMX)");
        c.cap = Some(Isa::Avx2);
        c.visible = detected.capped(Isa::Avx2);
        assert_eq!(
            c.describe(),
            "AMD EPYC, 2 cores, AVX2 (no AVX-512, AVX-512 BF16, AMX); MODERATE_MAX_CPU_ISA=avx2 hides what the CPU \
             has: AVX2, AVX-512, AVX-512 BF16"
        );
        // This machine's own line names what it detected, whatever that is.
        let here = cpu().expect("the suite runs with a valid cap or none");
        assert!(here.describe().contains(&format!("{} cores", here.cores)), "{}", here.describe());
        assert!(here.visible.avx2 || !here.visible.avx512, "AVX-512 without AVX2: {:?}", here.visible);
    }
}
