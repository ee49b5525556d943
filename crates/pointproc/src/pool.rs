//! The crate's private rayon thread pool (separate from any global pool, so it does not oversubscribe
//! with torch's or another library's threads). Its size is configurable at run time.

use std::sync::{Arc, RwLock};

use rayon::{ThreadPool, ThreadPoolBuilder};

static POOL: RwLock<Option<Arc<ThreadPool>>> = RwLock::new(None);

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

/// The pool, created on first use with one thread per available core.
pub fn pool() -> Arc<ThreadPool> {
    if let Some(p) = POOL.read().ok().and_then(|g| g.clone()) {
        return p;
    }
    let mut guard = POOL
        .write()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    guard.get_or_insert_with(|| build(0)).clone()
}

/// Replace the pool with one of `n` threads (`0`: one per available core).
pub fn set_num_threads(n: usize) {
    let mut guard = POOL
        .write()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    *guard = Some(build(n));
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
