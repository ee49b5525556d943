//! The crate's private rayon thread pool (separate from any global pool, so it does not oversubscribe
//! with torch's or another library's threads). Its size is configurable at run time.

use std::sync::{Arc, RwLock};

use rayon::{ThreadPool, ThreadPoolBuilder};

/// The pool and the id of the process that built it: a forked child (e.g. a DataLoader worker) inherits
/// the parent's pool object but none of its threads, so it must build its own.
static POOL: RwLock<Option<(u32, Arc<ThreadPool>)>> = RwLock::new(None);

fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

fn build(n: usize) -> Arc<ThreadPool> {
    let threads = if n == 0 { default_threads() } else { n };
    let pool = ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("pointproc-{i}"))
        .build()
        .unwrap_or_else(|_| {
            ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .expect("a 1-thread pool")
        });
    Arc::new(pool)
}

/// The pool, created on first use (and again after a `fork`) with one thread per available core, or
/// with the size last set.
pub fn pool() -> Arc<ThreadPool> {
    let pid = std::process::id();
    let inherited_size = {
        let guard = POOL
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        match guard.as_ref() {
            Some((owner, p)) if *owner == pid => return p.clone(),
            Some((_, p)) => p.current_num_threads(),
            None => 0,
        }
    };
    let mut guard = POOL
        .write()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    match guard.as_ref() {
        Some((owner, p)) if *owner == pid => p.clone(),
        _ => {
            // A forked child keeps the parent's configured size but needs threads of its own.
            let p = build(inherited_size);
            *guard = Some((pid, p.clone()));
            p
        }
    }
}

/// Replace the pool with one of `n` threads (`0`: one per available core).
pub fn set_num_threads(n: usize) {
    let mut guard = POOL
        .write()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    *guard = Some((std::process::id(), build(n)));
}

/// Current number of threads in the pool.
#[must_use]
pub fn num_threads() -> usize {
    pool().current_num_threads()
}

/// Run `f` inside the pool (so `par_iter` calls in it use the pool's threads).
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    pool().install(f)
}
