//! A global allocator that keeps large freed blocks for reuse instead of returning them to the OS.
//!
//! Why: the kernels here allocate a few large buffers per call (a 180k-point FPS builds about 9 MB of
//! tree arrays; a merged 4-camera cloud returns about 4 MB). The system allocator maps such blocks fresh
//! from the OS and unmaps them on free, so every call pays a page fault per 4 KiB page it touches. On the
//! 2-core VM these benchmarks run on that was more than half of the time of the 4-camera pipeline (the
//! measurement is in `benches/README.md`). Keeping a few freed blocks per size class makes the second and
//! later calls fault-free.
//!
//! How: blocks of at least [`MIN_CACHED`] bytes are rounded up to a power of two and, when freed, parked
//! in one of [`SLOTS`] lock-free slots of their size class (up to [`MAX_CACHED`] in all); an allocation
//! of that class takes a parked block first. Smaller blocks, and everything once the cache is full, go
//! straight to the system allocator. The Python extension installs it as its global allocator (it only
//! affects the extension's own Rust allocations, including the arrays it hands to numpy).

use std::alloc::{GlobalAlloc, Layout, System};
use std::ptr;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicUsize, Ordering};

/// Smallest block kept for reuse (smaller ones come from the system allocator's own free lists).
pub const MIN_CACHED: usize = 256 * 1024;
/// Largest block kept for reuse.
pub const MAX_BLOCK: usize = 256 * 1024 * 1024;
/// Parked blocks per size class.
pub const SLOTS: usize = 16;
/// Most bytes parked at once.
pub const MAX_CACHED: usize = 512 * 1024 * 1024;
/// Alignment of every cached block (a page: covers any `Layout` alignment up to it).
const BLOCK_ALIGN: usize = 4096;
const CLASSES: usize = (MAX_BLOCK / MIN_CACHED).trailing_zeros() as usize + 1;

/// The caching allocator (see the module docs).
pub struct ReuseAlloc {
    slots: [[AtomicPtr<u8>; SLOTS]; CLASSES],
    parked: AtomicUsize,
    enabled: AtomicBool,
}

impl ReuseAlloc {
    /// An empty cache.
    #[must_use]
    pub const fn new() -> Self {
        ReuseAlloc {
            slots: [const { [const { AtomicPtr::new(ptr::null_mut()) }; SLOTS] }; CLASSES],
            parked: AtomicUsize::new(0),
            enabled: AtomicBool::new(true),
        }
    }

    /// Turn reuse on or off. Off: every block goes back to the system allocator when freed (and the
    /// parked ones when next asked for), for benchmarks that compare both and for callers that want freed
    /// memory returned to the OS at once.
    pub fn set_enabled(&self, on: bool) {
        self.enabled.store(on, Ordering::Relaxed);
        if !on {
            for class in 0..CLASSES {
                let block = MIN_CACHED << class;
                loop {
                    let p = self.take(class, block);
                    if p.is_null() {
                        break;
                    }
                    // SAFETY: a parked block of this class was allocated by the system allocator with
                    // `block_layout(block)` and is owned by nobody else once taken.
                    unsafe { System.dealloc(p, block_layout(block)) };
                }
            }
        }
    }

    /// Whether reuse is on.
    pub fn enabled(&self) -> bool {
        self.enabled.load(Ordering::Relaxed)
    }

    /// Bytes currently parked for reuse.
    pub fn parked_bytes(&self) -> usize {
        self.parked.load(Ordering::Relaxed)
    }

    /// Size class of `layout` (and its block size), or None when it is not cached.
    fn class(layout: Layout) -> Option<(usize, usize)> {
        let size = layout.size();
        if !(MIN_CACHED..=MAX_BLOCK).contains(&size) || layout.align() > BLOCK_ALIGN {
            return None;
        }
        let block = size.next_power_of_two();
        Some(((block / MIN_CACHED).trailing_zeros() as usize, block))
    }

    fn take(&self, class: usize, block: usize) -> *mut u8 {
        // From the last slot down (parking fills from the first up): the block freed last, likely still
        // in cache, is reused first.
        for slot in self.slots[class].iter().rev() {
            let p = slot.swap(ptr::null_mut(), Ordering::Acquire);
            if !p.is_null() {
                self.parked.fetch_sub(block, Ordering::Relaxed);
                return p;
            }
        }
        ptr::null_mut()
    }

    fn park(&self, class: usize, block: usize, p: *mut u8) -> bool {
        if !self.enabled.load(Ordering::Relaxed) {
            return false;
        }
        if self.parked.fetch_add(block, Ordering::Relaxed) + block > MAX_CACHED {
            self.parked.fetch_sub(block, Ordering::Relaxed);
            return false;
        }
        for slot in &self.slots[class] {
            if slot
                .compare_exchange(ptr::null_mut(), p, Ordering::Release, Ordering::Relaxed)
                .is_ok()
            {
                return true;
            }
        }
        self.parked.fetch_sub(block, Ordering::Relaxed);
        false
    }
}

impl Default for ReuseAlloc {
    fn default() -> Self {
        Self::new()
    }
}

/// Layout of a cached block of `block` bytes.
fn block_layout(block: usize) -> Layout {
    // `block` is a power of two between MIN_CACHED and MAX_BLOCK, a multiple of BLOCK_ALIGN: always valid.
    Layout::from_size_align(block, BLOCK_ALIGN).unwrap_or_else(|_| unreachable!())
}

// SAFETY: every block handed out is either the system allocator's answer for the same layout, or (for a
// cached size class) a block of the class's power-of-two size and page alignment, which is at least as
// large and as aligned as the request; a parked block is owned by exactly one slot (swap/compare-exchange)
// and handed to exactly one caller; `dealloc` recomputes the class from the same layout it was allocated
// with, so a block always returns to the allocator that made it.
unsafe impl GlobalAlloc for ReuseAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        match Self::class(layout) {
            None => unsafe { System.alloc(layout) },
            Some((class, block)) => {
                let p = self.take(class, block);
                if p.is_null() {
                    unsafe { System.alloc(block_layout(block)) }
                } else {
                    p
                }
            }
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        match Self::class(layout) {
            None => unsafe { System.alloc_zeroed(layout) },
            Some((class, block)) => {
                let p = self.take(class, block);
                if p.is_null() {
                    unsafe { System.alloc_zeroed(block_layout(block)) }
                } else {
                    // SAFETY: `p` points to a block of `block >= layout.size()` bytes owned by the caller.
                    unsafe { ptr::write_bytes(p, 0, layout.size()) };
                    p
                }
            }
        }
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        match Self::class(layout) {
            None => unsafe { System.dealloc(p, layout) },
            Some((class, block)) => {
                if !self.park(class, block, p) {
                    unsafe { System.dealloc(p, block_layout(block)) };
                }
            }
        }
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let old = Self::class(layout);
        // SAFETY: the caller guarantees that `new_size` with `layout.align()` is a valid layout.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        match (old, Self::class(new_layout)) {
            (None, None) => unsafe { System.realloc(p, layout, new_size) },
            // Growing or shrinking within the same block: nothing to move.
            (Some((_, a)), Some((_, b))) if a == b => p,
            _ => {
                let q = unsafe { self.alloc(new_layout) };
                if !q.is_null() {
                    // SAFETY: both blocks hold at least min(old, new) bytes and do not overlap.
                    unsafe { ptr::copy_nonoverlapping(p, q, layout.size().min(new_size)) };
                    unsafe { self.dealloc(p, layout) };
                }
                q
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_blocks_are_reused_small_ones_are_not_cached() {
        let a = ReuseAlloc::new();
        let big = Layout::from_size_align(300_000, 8).unwrap();
        unsafe {
            let p = a.alloc(big);
            assert!(!p.is_null());
            assert_eq!(p as usize % BLOCK_ALIGN, 0);
            p.write_bytes(7, big.size());
            a.dealloc(p, big);
            assert_eq!(a.parked_bytes(), 512 * 1024);
            // Same class (300 kB and 500 kB both round to 512 KiB): the parked block comes back.
            let other = Layout::from_size_align(500_000, 16).unwrap();
            let q = a.alloc(other);
            assert_eq!(q, p);
            assert_eq!(a.parked_bytes(), 0);
            a.dealloc(q, other);
            // Zeroed allocation of a reused block is zeroed.
            let z = a.alloc_zeroed(big);
            assert_eq!(z, p);
            assert!(std::slice::from_raw_parts(z, big.size())
                .iter()
                .all(|&b| b == 0));
            a.dealloc(z, big);

            let small = Layout::from_size_align(1000, 8).unwrap();
            let s = a.alloc(small);
            a.dealloc(s, small);
            assert_eq!(a.parked_bytes(), 512 * 1024);
        }
    }

    #[test]
    fn switching_reuse_off_releases_the_parked_blocks() {
        let a = ReuseAlloc::new();
        let l = Layout::from_size_align(MIN_CACHED, 8).unwrap();
        unsafe {
            let p = a.alloc(l);
            a.dealloc(p, l);
            assert_eq!(a.parked_bytes(), MIN_CACHED);
            a.set_enabled(false);
            assert!(!a.enabled());
            assert_eq!(a.parked_bytes(), 0);
            let q = a.alloc(l);
            a.dealloc(q, l);
            assert_eq!(a.parked_bytes(), 0);
            a.set_enabled(true);
            let r = a.alloc(l);
            a.dealloc(r, l);
            assert_eq!(a.parked_bytes(), MIN_CACHED);
        }
    }

    #[test]
    fn full_slots_fall_back_to_the_system() {
        let a = ReuseAlloc::new();
        let l = Layout::from_size_align(MIN_CACHED, 8).unwrap();
        unsafe {
            let ps: Vec<*mut u8> = (0..SLOTS + 3).map(|_| a.alloc(l)).collect();
            for &p in &ps {
                a.dealloc(p, l);
            }
            assert_eq!(a.parked_bytes(), SLOTS * MIN_CACHED);
            let again: Vec<*mut u8> = (0..SLOTS + 3).map(|_| a.alloc(l)).collect();
            assert_eq!(a.parked_bytes(), 0);
            for &p in &again {
                a.dealloc(p, l);
            }
        }
    }

    #[test]
    fn realloc_keeps_the_contents_across_classes() {
        let a = ReuseAlloc::new();
        let l = Layout::from_size_align(1000, 8).unwrap();
        unsafe {
            let p = a.alloc(l);
            for i in 0..1000 {
                *p.add(i) = (i % 251) as u8;
            }
            let q = a.realloc(p, l, 400_000); // small → cached class
            let l2 = Layout::from_size_align(400_000, 8).unwrap();
            for i in 0..1000 {
                assert_eq!(*q.add(i), (i % 251) as u8);
            }
            let r = a.realloc(q, l2, 450_000); // same 512 KiB block
            assert_eq!(r, q);
            let l3 = Layout::from_size_align(450_000, 8).unwrap();
            let s = a.realloc(r, l3, 2000); // back to the system allocator
            for i in 0..1000 {
                assert_eq!(*s.add(i), (i % 251) as u8);
            }
            a.dealloc(s, Layout::from_size_align(2000, 8).unwrap());
        }
    }

    #[test]
    fn threads_share_the_cache() {
        static A: ReuseAlloc = ReuseAlloc::new();
        let l = Layout::from_size_align(1 << 20, 64).unwrap();
        let handles: Vec<_> = (0..4)
            .map(|t| {
                std::thread::spawn(move || {
                    for i in 0..200 {
                        unsafe {
                            let p = A.alloc(l);
                            assert!(!p.is_null());
                            *p = (t * 31 + i) as u8;
                            *p.add(l.size() - 1) = 1;
                            assert_eq!(*p, (t * 31 + i) as u8);
                            A.dealloc(p, l);
                        }
                    }
                })
            })
            .collect();
        for h in handles {
            h.join().unwrap();
        }
        assert!(A.parked_bytes() <= SLOTS * (1 << 20));
    }
}
