//! Run-time choice of the instruction set for the hot loops.
//!
//! Kernels are compiled three times (AVX-512, AVX2, baseline x86-64) and the best one the CPU supports
//! is used, so one portable wheel runs at full speed everywhere. [`set_max_level`] caps the choice, which
//! lets benchmarks and tests measure and check the slower paths on a machine that has the faster ones.

use std::sync::atomic::{AtomicU8, Ordering};

/// An instruction-set level, ordered from slowest to fastest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Baseline = 0,
    Avx2 = 1,
    Avx512 = 2,
}

impl Level {
    /// Lower-case name: `"baseline"`, `"avx2"`, `"avx512"`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Level::Baseline => "baseline",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
        }
    }

    /// Parse a name as returned by [`Level::name`].
    #[must_use]
    pub fn from_name(name: &str) -> Option<Level> {
        match name {
            "baseline" => Some(Level::Baseline),
            "avx2" => Some(Level::Avx2),
            "avx512" => Some(Level::Avx512),
            _ => None,
        }
    }
}

static CAP: AtomicU8 = AtomicU8::new(Level::Avx512 as u8);

/// The best level this CPU supports.
#[must_use]
pub fn supported() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
        {
            return Level::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            return Level::Avx2;
        }
    }
    Level::Baseline
}

/// The level the kernels use now: the supported one, capped by [`set_max_level`].
#[inline]
#[must_use]
pub fn current() -> Level {
    let cap = match CAP.load(Ordering::Relaxed) {
        0 => Level::Baseline,
        1 => Level::Avx2,
        _ => Level::Avx512,
    };
    supported().min(cap)
}

/// Cap the level (for benchmarks and tests); `Level::Avx512` restores the default.
pub fn set_max_level(level: Level) {
    CAP.store(level as u8, Ordering::Relaxed);
}

/// Define `$name(args) -> ret` that calls `$generic` compiled for the current [`Level`].
macro_rules! multiversion {
    ($vis:vis fn $name:ident = $generic:ident ($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty) => {
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2")]
                fn avx512($($arg: $ty),*) -> $ret {
                    $generic($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                fn avx2($($arg: $ty),*) -> $ret {
                    $generic($($arg),*)
                }
                match $crate::isa::current() {
                    // SAFETY: `current()` never exceeds what the CPU supports (`supported()`).
                    $crate::isa::Level::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::isa::Level::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::isa::Level::Baseline => {}
                }
            }
            $generic($($arg),*)
        }
    };
}
pub(crate) use multiversion;
