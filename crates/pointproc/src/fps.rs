//! Exact farthest point sampling (FPS).
//!
//! The definition every method here reproduces exactly ("textbook FPS"): keep `d[i]`, the smallest
//! squared distance from point `i` to the points chosen so far (`+inf` at first); choose `start`; then
//! repeat: update `d` with the newest choice, using `d = (dx·dx + dy·dy) + dz·dz` in `f32` (in that
//! order, no fused multiply-add), and choose the point with the largest `d`, ties going to the lowest
//! index. Once every remaining distance is zero (fewer distinct points than samples) the lowest index of
//! distance zero is chosen, as textbook FPS does.
//!
//! * [`Method::Vanilla`] is that definition, one pass over the cloud per sample: the reference path.
//! * [`Method::Bucket`] sorts the cloud into buckets of at most a few hundred points (a counting sort
//!   by Morton-ordered grid cell, with a binary tree over the cell ranges) and keeps, per node, its
//!   bounding box and the exact maximum of `d` inside it (in the spirit of QuickFPS, Han et al. 2023).
//!   A node is skipped when its box is so far from the new sample that no point inside can get closer to
//!   it than its current `d` (checked with a margin larger than `f32` rounding, so skipping never
//!   changes a value). The maximum at the root is the next sample, so the result is identical to the
//!   vanilla path, while late samples touch only a few buckets.
//!
//! The hot loops are compiled for AVX-512, AVX2 and baseline x86-64 and the best one is picked at run
//! time (see [`crate::isa`]), so a wheel built on any machine runs at full speed on machines with and
//! without AVX-512.

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::pool;

/// Which algorithm computes the (identical) FPS sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    Vanilla,
    Bucket,
}

/// Points per bucket (a leaf of the tree) at most, except in a cell that no grid splits further: up to
/// `OVERFULL`·`LEAF_SIZE` after the last nested level, any number when the points coincide.
pub const LEAF_SIZE: usize = 256;
/// Relative margin on the box test, computed in `f32`: larger than the rounding error of a point's
/// squared distance (≤ 5 ulp ≈ 6e-7) plus that of the box distance itself (≤ 6 ulp), so a skipped box is
/// one whose points provably keep their `d`.
const BOX_MARGIN: f32 = 1e-5;

/// Structure-of-arrays copy of the finite points, with the map back to input indices.
struct Soa {
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// `index[j]` = input index of point `j`.
    index: Vec<u32>,
}

fn to_soa(points: &[f32], skip_nonfinite: bool) -> Result<Soa> {
    let n = points.len() / 3;
    let mut soa = Soa {
        xs: Vec::with_capacity(n),
        ys: Vec::with_capacity(n),
        zs: Vec::with_capacity(n),
        index: Vec::with_capacity(n),
    };
    for (i, p) in points.chunks_exact(3).enumerate() {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            if skip_nonfinite {
                continue;
            }
            return Err(Error::value(format!(
                "points: point {i} is not finite ({}, {}, {}); remove it or pass nonfinite='skip'",
                p[0], p[1], p[2]
            )));
        }
        soa.xs.push(p[0]);
        soa.ys.push(p[1]);
        soa.zs.push(p[2]);
        soa.index.push(i as u32);
    }
    Ok(soa)
}

/// Farthest point sampling of `points` (`3·N` floats, xyz interleaved). Returns `k` input indices.
pub fn farthest_point_sampling(
    points: &[f32],
    k: usize,
    start: usize,
    method: Method,
    skip_nonfinite: bool,
) -> Result<Vec<i64>> {
    if points.len() % 3 != 0 {
        return Err(Error::value(format!(
            "points: expected 3·N floats, got {}",
            points.len()
        )));
    }
    let n = points.len() / 3;
    if n > u32::MAX as usize {
        return Err(Error::value(format!(
            "points: at most {} points are supported, got {n}",
            u32::MAX
        )));
    }
    if start >= n {
        return Err(Error::value(format!(
            "start: expected 0 <= start < {n}, got {start}"
        )));
    }
    let bad_start = || {
        Error::value(format!(
            "start: point {start} is not finite and cannot be the first sample"
        ))
    };
    let bad_k = |valid: usize| {
        Error::value(format!(
            "k: expected 1 <= k <= {valid} (the number of valid points), got {k}"
        ))
    };
    let not_finite = |i: usize| {
        let p = &points[3 * i..3 * i + 3];
        Error::value(format!(
            "points: point {i} is not finite ({}, {}, {}); remove it or pass nonfinite='skip'",
            p[0], p[1], p[2]
        ))
    };
    if !points[3 * start..3 * start + 3]
        .iter()
        .all(|v| v.is_finite())
        && skip_nonfinite
    {
        return Err(bad_start());
    }
    match method {
        Method::Vanilla => {
            let soa = to_soa(points, skip_nonfinite)?;
            let valid = soa.xs.len();
            let start_j = soa
                .index
                .binary_search(&(start as u32))
                .map_err(|_| bad_start())?;
            if k == 0 || k > valid {
                return Err(bad_k(valid));
            }
            Ok(vanilla(&soa, k, start_j)
                .into_iter()
                .map(|j| i64::from(soa.index[j as usize]))
                .collect())
        }
        Method::Bucket => pool::install(|| {
            let s = scan(points);
            if let (Some(i), false) = (s.first_bad, skip_nonfinite) {
                return Err(not_finite(i));
            }
            if k == 0 || k > s.valid {
                return Err(bad_k(s.valid));
            }
            Ok(BucketTree::build(points, s.lo, s.hi, start).sample(k))
        }),
    }
}

/// FPS for each of `b` clouds of `n` points (`3·b·n` floats), in parallel. Returns `b·k` indices.
pub fn farthest_point_sampling_batched(
    points: &[f32],
    b: usize,
    n: usize,
    k: usize,
    start: usize,
    method: Method,
) -> Result<Vec<i64>> {
    if points.len() != 3 * b * n {
        return Err(Error::value(format!(
            "points: expected {} floats for ({b}, {n}, 3), got {}",
            3 * b * n,
            points.len()
        )));
    }
    if b == 0 {
        return Ok(Vec::new());
    }
    let per: Vec<Result<Vec<i64>>> = pool::install(|| {
        points
            .par_chunks(3 * n)
            .map(|cloud| farthest_point_sampling(cloud, k, start, method, false))
            .collect()
    });
    let mut out = Vec::with_capacity(b * k);
    for (i, r) in per.into_iter().enumerate() {
        match r {
            Ok(v) => out.extend(v),
            Err(Error::Value(m)) => return Err(Error::Value(format!("batch element {i}: {m}"))),
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

// ---- kernels ----------------------------------------------------------------------------------------

/// Update `dist` with the squared distance to `p` and return the largest new value's bits (an `f32`
/// ≥ 0 orders like its bit pattern, which lets the maximum vectorise as an integer max).
///
/// `BITS_MIN` picks how the new minimum is formed: a float select (best for baseline SSE2 and AVX-512) or
/// an integer minimum on the bit patterns (equal, since both values are ≥ +0.0 and never NaN). With AVX2
/// the float select lets LLVM turn the store into a masked store (`vmaskmovps`), several times slower on
/// some CPUs, which the integer form avoids.
#[inline(always)]
fn update_max_generic<const BITS_MIN: bool>(
    xs: &[f32],
    ys: &[f32],
    zs: &[f32],
    dist: &mut [f32],
    p: [f32; 3],
) -> u32 {
    let mut m = 0_u32;
    for (((&x, &y), &z), d) in xs.iter().zip(ys).zip(zs).zip(dist.iter_mut()) {
        let dx = x - p[0];
        let dy = y - p[1];
        let dz = z - p[2];
        let nd = (dx * dx + dy * dy) + dz * dz;
        let bits = if BITS_MIN {
            nd.to_bits().min(d.to_bits())
        } else {
            let cur = *d;
            (if nd < cur { nd } else { cur }).to_bits()
        };
        *d = f32::from_bits(bits);
        m = if bits > m { bits } else { m };
    }
    m
}

/// [`update_max_generic`] over whole blocks (padded leaves): one contiguous stream, no remainder loop.
#[inline(always)]
fn update_max_blocks<const BITS_MIN: bool>(blocks: &mut [Block], p: [f32; 3]) -> u32 {
    let mut m = [0_u32; LANES];
    for b in blocks {
        for i in 0..LANES {
            let dx = b.x[i] - p[0];
            let dy = b.y[i] - p[1];
            let dz = b.z[i] - p[2];
            let nd = (dx * dx + dy * dy) + dz * dz;
            let bits = if BITS_MIN {
                nd.to_bits().min(b.d[i].to_bits())
            } else {
                let cur = b.d[i];
                (if nd < cur { nd } else { cur }).to_bits()
            };
            b.d[i] = f32::from_bits(bits);
            m[i] = m[i].max(bits);
        }
    }
    m.into_iter().max().unwrap_or(0)
}

/// First position (lane index over the blocks) whose `d` has the bit pattern `bits` (0 when none).
#[inline(always)]
fn first_with_bits_blocks(blocks: &[Block], bits: u32) -> usize {
    for (c, b) in blocks.iter().enumerate() {
        let mut mask = 0_u32;
        for (i, d) in b.d.iter().enumerate() {
            mask |= u32::from(d.to_bits() == bits) << i;
        }
        if mask != 0 {
            return LANES * c + mask.trailing_zeros() as usize;
        }
    }
    0
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2")]
fn update_max_avx512(xs: &[f32], ys: &[f32], zs: &[f32], dist: &mut [f32], p: [f32; 3]) -> u32 {
    update_max_generic::<false>(xs, ys, zs, dist, p)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn update_max_avx2(xs: &[f32], ys: &[f32], zs: &[f32], dist: &mut [f32], p: [f32; 3]) -> u32 {
    update_max_generic::<true>(xs, ys, zs, dist, p)
}

/// The kernel for the current [`crate::isa::Level`].
#[inline]
fn update_max(xs: &[f32], ys: &[f32], zs: &[f32], dist: &mut [f32], p: [f32; 3]) -> u32 {
    #[cfg(target_arch = "x86_64")]
    match crate::isa::current() {
        // SAFETY: `current()` never exceeds what the CPU supports.
        crate::isa::Level::Avx512 => return unsafe { update_max_avx512(xs, ys, zs, dist, p) },
        // SAFETY: as above.
        crate::isa::Level::Avx2 => return unsafe { update_max_avx2(xs, ys, zs, dist, p) },
        crate::isa::Level::Baseline => {}
    }
    update_max_generic::<false>(xs, ys, zs, dist, p)
}

/// Name of the kernel level in use (for benchmarks and bug reports).
#[must_use]
pub fn kernel_name() -> &'static str {
    crate::isa::current().name()
}

/// First position of `dist` whose bit pattern is `bits` (0 when none), 16 lanes at a time.
#[inline(always)]
fn first_with_bits(dist: &[f32], bits: u32) -> usize {
    let mut chunks = dist.chunks_exact(16);
    for (c, chunk) in chunks.by_ref().enumerate() {
        let mut mask = 0_u32;
        for (i, d) in chunk.iter().enumerate() {
            mask |= u32::from(d.to_bits() == bits) << i;
        }
        if mask != 0 {
            return 16 * c + mask.trailing_zeros() as usize;
        }
    }
    let tail = dist.len() - dist.len() % 16;
    chunks
        .remainder()
        .iter()
        .position(|d| d.to_bits() == bits)
        .map_or(0, |i| tail + i)
}

// ---- vanilla ----------------------------------------------------------------------------------------

/// Block length of the vanilla pass: the maximum is tracked per block, and the first index holding it is
/// then found inside the winning block only.
const BLOCK: usize = 2048;

fn vanilla(s: &Soa, k: usize, start: usize) -> Vec<u32> {
    let n = s.xs.len();
    let mut dist = vec![f32::INFINITY; n];
    let mut out = Vec::with_capacity(k);
    let mut cur = start;
    out.push(cur as u32);
    for _ in 1..k {
        let p = [s.xs[cur], s.ys[cur], s.zs[cur]];
        let mut best_bits = 0_u32;
        let mut best_block = 0_usize;
        for (b, lo) in (0..n).step_by(BLOCK).enumerate() {
            let hi = (lo + BLOCK).min(n);
            let m = update_max(
                &s.xs[lo..hi],
                &s.ys[lo..hi],
                &s.zs[lo..hi],
                &mut dist[lo..hi],
                p,
            );
            if m > best_bits {
                best_bits = m;
                best_block = b;
            }
        }
        let lo = best_block * BLOCK;
        let hi = (lo + BLOCK).min(n);
        cur = lo + first_with_bits(&dist[lo..hi], best_bits);
        out.push(cur as u32);
    }
    out
}

// ---- bucket -----------------------------------------------------------------------------------------

/// The build sorts the points into the cells of a grid over their bounding box, `2^TOP_BITS` cells a
/// side, numbered in Morton order (a counting sort: one histogram pass, one scatter pass). A binary tree
/// over the Morton ranges of cells makes the nodes, a leaf being a range of at most [`LEAF_SIZE`]
/// points (or a single cell). A leaf over [`OVERFULL`]·[`LEAF_SIZE`] points (a dense cell, e.g. when a
/// far outlier stretched the box) is sorted again by a finer grid of `2^NESTED_BITS` cells a side over
/// its own box, up to [`MAX_LEVELS`] times. The scatter is stable, so each leaf holds its points in input
/// order, which is what the tie rule needs. Each leaf is padded to a multiple of [`LANES`] points with
/// points at infinity whose `d` is 0 (never above a real point's, and after them), so the distance
/// kernel runs whole vectors only.
const TOP_BITS: u32 = 5;
const NESTED_BITS: u32 = 3;
const OVERFULL: usize = 4;
const MAX_LEVELS: usize = 4;
/// Vector width the leaves are padded to.
const LANES: usize = 16;

fn padded(m: usize) -> usize {
    m.div_ceil(LANES) * LANES
}

/// A node while the tree is built (split into [`NodeBox`] and [`Link`] for sampling).
#[derive(Debug, Clone, Copy)]
struct Node {
    lo: [f32; 3],
    hi: [f32; 3],
    /// Tree positions of a leaf's points (`end − start` real points, then padding).
    start: u32,
    end: u32,
    first_child: u32,
    /// Number of children (contiguous from `first_child`); 0 for a leaf.
    children: u32,
}

impl Node {
    fn leaf(count: usize) -> Self {
        Node {
            lo: [0.0; 3],
            hi: [0.0; 3],
            start: 0,
            end: count as u32,
            first_child: 0,
            children: 0,
        }
    }

    fn count(&self) -> usize {
        (self.end - self.start) as usize
    }
}

/// The hot half of a node: its tight box and the exact maximum of `d` over its points.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(32))]
struct NodeBox {
    lo: [f32; 3],
    max_d: f32,
    hi: [f32; 3],
    _pad: f32,
}

/// The rest of a node.
#[derive(Debug, Clone, Copy)]
struct Link {
    /// A leaf's padded range of tree positions.
    start: u32,
    end: u32,
    first_child: u32,
    /// Number of children (contiguous from `first_child`); 0 for a leaf.
    children: u32,
    /// Tree position holding `max_d` (lowest input index on ties).
    max_pos: u32,
}

/// [`LANES`] points and their `d`, one after the other (tree position `p` is lane `p % LANES` of block
/// `p / LANES`): a leaf is a run of whole blocks, read by the distance kernel as one contiguous stream.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Block {
    x: [f32; LANES],
    y: [f32; LANES],
    z: [f32; LANES],
    d: [f32; LANES],
}

/// A block of padding: points at infinity with `d = 0`.
const PAD_BLOCK: Block = Block {
    x: [f32::INFINITY; LANES],
    y: [f32::INFINITY; LANES],
    z: [f32::INFINITY; LANES],
    d: [0.0; LANES],
};

struct BucketTree {
    /// Points in tree order: each leaf's points contiguous and in input order, then its padding.
    blocks: Vec<Block>,
    /// Tree position → input index (`u32::MAX` for padding).
    order: Vec<u32>,
    /// Per node (node 0 is the root; children have larger indices than their parent): the box and the
    /// maximum of `d` (what the traversal reads most), and the point range and children.
    boxes: Vec<NodeBox>,
    links: Vec<Link>,
    /// Per node: its maximum changed in the current step (always all false between steps).
    dirty: Vec<bool>,
    /// Tree position of the input point `start` given to [`BucketTree::build`].
    start_pos: usize,
}

/// The bit of `v` (< 2^10) at position `i` moved to position `3·i`.
const fn spread3(v: u32) -> u32 {
    let mut out = 0;
    let mut i = 0;
    while i < 10 {
        out |= ((v >> i) & 1) << (3 * i);
        i += 1;
    }
    out
}

const SPREAD: [u32; 64] = {
    let mut t = [0_u32; 64];
    let mut i = 0;
    while i < 64 {
        t[i] = spread3(i as u32);
        i += 1;
    }
    t
};

/// Maps points to grid cells over a box: `bits` (≤ 6) bits per axis, Morton-ordered cell ids.
#[derive(Clone, Copy)]
struct Grid {
    lo: [f32; 3],
    scale: [f32; 3],
    max_q: f32,
    bits: u32,
}

impl Grid {
    fn new(lo: [f32; 3], hi: [f32; 3], bits: u32) -> Self {
        let side = (1_u32 << bits) as f32;
        let mut scale = [0.0_f32; 3];
        for a in 0..3 {
            let ext = hi[a] - lo[a];
            // A flat axis (or one whose extent overflows) puts everything in cell 0 along it.
            scale[a] = if ext > 0.0 && ext.is_finite() {
                side / ext
            } else {
                0.0
            };
        }
        Grid {
            lo,
            scale,
            max_q: side - 1.0,
            bits,
        }
    }

    fn cells(&self) -> usize {
        1 << (3 * self.bits)
    }

    /// Cell of a finite point inside the grid's box.
    #[inline(always)]
    fn cell(&self, x: f32, y: f32, z: f32) -> u32 {
        let q = |v: f32, a: usize| {
            // `max` before `min` maps NaN to 0: `v − lo` overflows to +inf on an axis whose extent does
            // (scale 0 there), and inf · 0 is NaN.
            let c = ((v - self.lo[a]) * self.scale[a]).max(0.0).min(self.max_q);
            // SAFETY: `c` is a number in [0, 63] (never NaN, see above), so the conversion is exact.
            unsafe { c.to_int_unchecked::<u32>() }
        };
        SPREAD[q(x, 0) as usize] | (SPREAD[q(y, 1) as usize] << 1) | (SPREAD[q(z, 2) as usize] << 2)
    }
}

/// A binary tree over the Morton ranges of a cell histogram given as exclusive prefix sums
/// (`prefix.len() = cells + 1`): a node covering more than [`LEAF_SIZE`] points and more than one cell is
/// split into the halves of its range (empty halves dropped; a node with one non-empty half takes that
/// half's range). Returns the nodes (root first, children contiguous and after their parent; leaves with
/// `start = 0` and `end` = their count) and each node's cell range.
fn radix_tree(prefix: &[u32]) -> (Vec<Node>, Vec<(u32, u32)>) {
    let cells = prefix.len() - 1;
    let count = |c0: usize, c1: usize| (prefix[c1] - prefix[c0]) as usize;
    let mut nodes = vec![Node::leaf(count(0, cells))];
    let mut ranges = vec![(0_u32, cells as u32)];
    let mut i = 0;
    while i < nodes.len() {
        let (mut c0, mut c1) = (ranges[i].0 as usize, ranges[i].1 as usize);
        let m = count(c0, c1);
        while m > LEAF_SIZE && c1 - c0 > 1 {
            let mid = c0 + (c1 - c0) / 2;
            let (l, r) = (count(c0, mid), count(mid, c1));
            if l == 0 {
                c0 = mid;
            } else if r == 0 {
                c1 = mid;
            } else {
                nodes[i].first_child = nodes.len() as u32;
                nodes[i].children = 2;
                nodes.push(Node::leaf(l));
                nodes.push(Node::leaf(r));
                ranges.push((c0 as u32, mid as u32));
                ranges.push((mid as u32, c1 as u32));
                break;
            }
        }
        ranges[i] = (c0 as u32, c1 as u32);
        i += 1;
    }
    (nodes, ranges)
}

/// Give the leaves among `nodes[first..]` consecutive padded ranges of tree positions from `base`.
/// Returns the end of the last range.
fn place_leaves(nodes: &mut [Node], base: usize) -> usize {
    let mut next = base;
    for nd in nodes.iter_mut().filter(|nd| nd.children == 0) {
        let m = nd.count();
        nd.start = next as u32;
        nd.end = (next + m) as u32;
        next += padded(m);
    }
    next
}

/// Exclusive prefix sums of `counts` (length + 1).
fn prefix_sums(counts: &[u32]) -> Vec<u32> {
    let mut p = Vec::with_capacity(counts.len() + 1);
    let mut acc = 0_u32;
    p.push(0);
    for &c in counts {
        acc += c;
        p.push(acc);
    }
    p
}

/// A raw pointer that tasks writing disjoint positions of one buffer may share.
#[derive(Clone, Copy)]
struct SharedMut<T>(*mut T);
// SAFETY: only used by the scatter, whose tasks write pairwise disjoint positions (see there).
unsafe impl<T> Send for SharedMut<T> {}
// SAFETY: as above.
unsafe impl<T> Sync for SharedMut<T> {}

impl<T> SharedMut<T> {
    /// # Safety
    /// `i` is in bounds and no other thread accesses position `i` meanwhile.
    #[inline(always)]
    unsafe fn write(self, i: usize, v: T) {
        unsafe { self.0.add(i).write(v) };
    }
}

/// Points per task of the parallel scan.
const SCAN_CHUNK: usize = 32_768;

/// What [`scan`] finds: the bounds of the finite points, their count, the first non-finite input index.
struct Scan {
    lo: [f32; 3],
    hi: [f32; 3],
    valid: usize,
    first_bad: Option<usize>,
}

/// Bounds and count of the finite points, and the first non-finite input index (if any).
fn scan(points: &[f32]) -> Scan {
    let per: Vec<Scan> = points
        .par_chunks(3 * SCAN_CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let mut s = Scan {
                lo: [f32::INFINITY; 3],
                hi: [f32::NEG_INFINITY; 3],
                valid: 0,
                first_bad: None,
            };
            for (i, p) in chunk.chunks_exact(3).enumerate() {
                if p[0].is_finite() && p[1].is_finite() && p[2].is_finite() {
                    for a in 0..3 {
                        s.lo[a] = s.lo[a].min(p[a]);
                        s.hi[a] = s.hi[a].max(p[a]);
                    }
                    s.valid += 1;
                } else if s.first_bad.is_none() {
                    s.first_bad = Some(c * SCAN_CHUNK + i);
                }
            }
            s
        })
        .collect();
    let mut out = Scan {
        lo: [f32::INFINITY; 3],
        hi: [f32::NEG_INFINITY; 3],
        valid: 0,
        first_bad: None,
    };
    for s in per {
        for a in 0..3 {
            out.lo[a] = out.lo[a].min(s.lo[a]);
            out.hi[a] = out.hi[a].max(s.hi[a]);
        }
        out.valid += s.valid;
        out.first_bad = out.first_bad.or(s.first_bad);
    }
    out
}

impl BucketTree {
    /// Ask the CPU to start loading block `b` (a hint; no effect on results).
    #[inline(always)]
    fn prefetch_block(&self, b: usize) {
        #[cfg(target_arch = "x86_64")]
        if let Some(block) = self.blocks.get(b) {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let at = std::ptr::from_ref(block).cast::<i8>();
            // SAFETY: prefetching is a hint that never faults; the four lines lie inside this 256-byte
            // block (64-byte aligned).
            unsafe {
                for line in 0..4 {
                    _mm_prefetch::<_MM_HINT_T0>(at.add(64 * line));
                }
            }
        }
    }

    #[inline(always)]
    fn point(&self, pos: usize) -> [f32; 3] {
        let b = &self.blocks[pos / LANES];
        let l = pos % LANES;
        [b.x[l], b.y[l], b.z[l]]
    }

    #[inline(always)]
    fn set_point(&mut self, pos: usize, p: [f32; 3]) {
        let b = &mut self.blocks[pos / LANES];
        let l = pos % LANES;
        (b.x[l], b.y[l], b.z[l]) = (p[0], p[1], p[2]);
    }

    /// Build over the finite points of `points` (`3·N`, interleaved) whose bounds are `lo..hi` (from
    /// [`scan`]); `start` is the input index of the first sample (finite).
    fn build(points: &[f32], lo: [f32; 3], hi: [f32; 3], start: usize) -> Self {
        let n = points.len() / 3;
        let grid = Grid::new(lo, hi, TOP_BITS);
        let cells = grid.cells();
        // Pass 1, one task per thread: the cell of every point (u32::MAX when not finite) and a histogram.
        let chunk = n.div_ceil(rayon::current_num_threads().max(1)).max(1);
        let mut codes = vec![0_u32; n];
        let hists: Vec<Vec<u32>> = codes
            .par_chunks_mut(chunk)
            .zip(points.par_chunks(3 * chunk))
            .map(|(code, pts)| {
                let mut h = vec![0_u32; cells];
                for (c, p) in code.iter_mut().zip(pts.chunks_exact(3)) {
                    if p[0].is_finite() && p[1].is_finite() && p[2].is_finite() {
                        let cell = grid.cell(p[0], p[1], p[2]);
                        h[cell as usize] += 1;
                        *c = cell;
                    } else {
                        *c = u32::MAX;
                    }
                }
                h
            })
            .collect();
        let mut total = hists[0].clone();
        for h in &hists[1..] {
            for (t, &c) in total.iter_mut().zip(h) {
                *t += c;
            }
        }
        let prefix = prefix_sums(&total);
        let (mut nodes, ranges) = radix_tree(&prefix);
        let len = place_leaves(&mut nodes, 0);
        // Leaf of every occupied cell, and each task's first position per leaf: the leaf's start plus the
        // points of earlier tasks in it (so the scatter is stable across tasks too).
        let mut cell_leaf = vec![0_u32; cells];
        let leaves: Vec<usize> = (0..nodes.len())
            .filter(|&i| nodes[i].children == 0)
            .collect();
        for &l in &leaves {
            let (c0, c1) = ranges[l];
            cell_leaf[c0 as usize..c1 as usize].fill(l as u32);
        }
        let mut cursors: Vec<Vec<u32>> = Vec::with_capacity(hists.len());
        let mut next: Vec<u32> = nodes.iter().map(|nd| nd.start).collect();
        for h in &hists {
            cursors.push(next.clone());
            for &l in &leaves {
                let (c0, c1) = ranges[l];
                next[l] += h[c0 as usize..c1 as usize].iter().sum::<u32>();
            }
        }
        drop(hists);
        // Pass 2: scatter into tree order (padding: points at infinity, no input index).
        let mut blocks = vec![PAD_BLOCK; len / LANES];
        let mut order = vec![u32::MAX; len];
        // `Block` is `repr(C)`: 4·LANES consecutive f32 (x lanes, y lanes, z lanes, d lanes).
        let out = (
            SharedMut(blocks.as_mut_ptr().cast::<f32>()),
            SharedMut(order.as_mut_ptr()),
        );
        codes
            .par_chunks(chunk)
            .zip(points.par_chunks(3 * chunk))
            .zip(cursors.par_iter_mut())
            .enumerate()
            .for_each(|(t, ((code, pts), cur))| {
                let (ob, oo) = out;
                for (i, (&cell, p)) in code.iter().zip(pts.chunks_exact(3)).enumerate() {
                    if cell == u32::MAX {
                        continue;
                    }
                    let l = cell_leaf[cell as usize] as usize;
                    let pos = cur[l] as usize;
                    cur[l] += 1;
                    // SAFETY: `pos` lies in this task's own share of leaf `l`'s real range (the cursors
                    // start each task after the points of earlier tasks and advance once per point of
                    // this task in the leaf), so no two tasks write one position, and `pos < len`.
                    let at = 4 * LANES * (pos / LANES) + pos % LANES;
                    unsafe {
                        ob.write(at, p[0]);
                        ob.write(at + LANES, p[1]);
                        ob.write(at + 2 * LANES, p[2]);
                        oo.write(pos, (t * chunk + i) as u32);
                    }
                }
            });
        drop(codes);
        let mut tree = BucketTree {
            blocks,
            order,
            boxes: Vec::new(),
            links: Vec::new(),
            dirty: Vec::new(),
            start_pos: 0,
        };
        let mut todo: Vec<(usize, usize)> = leaves.into_iter().map(|l| (l, 0)).collect();
        while let Some((l, level)) = todo.pop() {
            if nodes[l].count() > OVERFULL * LEAF_SIZE && level < MAX_LEVELS {
                let new = tree.subdivide(&mut nodes, l);
                todo.extend(new.into_iter().map(|c| (c, level + 1)));
            }
        }
        tree.finish(&mut nodes, start);
        tree
    }

    /// Sort leaf `l`'s points by a finer grid over their own box into new leaves (placed after the
    /// current arrays) and turn `l` into their parent. Returns the new leaves (none when the points
    /// cannot be separated: all in one cell).
    fn subdivide(&mut self, nodes: &mut Vec<Node>, l: usize) -> Vec<usize> {
        let (a, b) = (nodes[l].start as usize, nodes[l].end as usize);
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for j in a..b {
            for (ax, v) in self.point(j).into_iter().enumerate() {
                lo[ax] = lo[ax].min(v);
                hi[ax] = hi[ax].max(v);
            }
        }
        let grid = Grid::new(lo, hi, NESTED_BITS);
        let codes: Vec<u32> = (a..b)
            .map(|j| {
                let [x, y, z] = self.point(j);
                grid.cell(x, y, z)
            })
            .collect();
        let mut hist = vec![0_u32; grid.cells()];
        for &c in &codes {
            hist[c as usize] += 1;
        }
        let (mut local, ranges) = radix_tree(&prefix_sums(&hist));
        if local[0].children == 0 {
            return Vec::new();
        }
        let base = self.order.len();
        let len = place_leaves(&mut local, base);
        self.blocks.resize(len / LANES, PAD_BLOCK);
        self.order.resize(len, u32::MAX);
        let mut cell_leaf = vec![0_u32; grid.cells()];
        let mut cursor: Vec<u32> = local.iter().map(|nd| nd.start).collect();
        for (i, nd) in local.iter().enumerate() {
            if nd.children == 0 {
                cell_leaf[ranges[i].0 as usize..ranges[i].1 as usize].fill(i as u32);
            }
        }
        // Stable: the old range is read in order (input order) and left behind unused.
        for (j, &c) in (a..b).zip(&codes) {
            let li = cell_leaf[c as usize] as usize;
            let pos = cursor[li] as usize;
            cursor[li] += 1;
            let pt = self.point(j);
            self.set_point(pos, pt);
            self.order[pos] = self.order[j];
        }
        // Splice: local node 0 becomes node `l`, local node i ≥ 1 becomes node `first + i − 1`.
        let first = nodes.len();
        let map = |i: u32| {
            if i == 0 {
                l as u32
            } else {
                (first - 1) as u32 + i
            }
        };
        let mut new_leaves = Vec::new();
        for (i, mut nd) in local.into_iter().enumerate() {
            if nd.children > 0 {
                nd.first_child = map(nd.first_child);
            } else {
                new_leaves.push(map(i as u32) as usize);
            }
            if i == 0 {
                nodes[l] = nd;
            } else {
                nodes.push(nd);
            }
        }
        new_leaves
    }

    /// Tight boxes (leaves from their points, parents as the union of their children), the sampling
    /// arrays, and the initial distances (+inf for points, 0 for padding).
    fn finish(&mut self, nodes: &mut [Node], start: usize) {
        for i in (0..nodes.len()).rev() {
            let nd = nodes[i];
            let mut lo = [f32::INFINITY; 3];
            let mut hi = [f32::NEG_INFINITY; 3];
            if nd.children == 0 {
                let (a, b) = (nd.start as usize, nd.end as usize);
                for j in a..b {
                    for (ax, v) in self.point(j).into_iter().enumerate() {
                        lo[ax] = lo[ax].min(v);
                        hi[ax] = hi[ax].max(v);
                    }
                    self.blocks[j / LANES].d[j % LANES] = f32::INFINITY;
                }
                if let Some(j) = self.order[a..b].iter().position(|&o| o as usize == start) {
                    self.start_pos = a + j;
                }
            } else {
                let c0 = nd.first_child as usize;
                for c in &nodes[c0..c0 + nd.children as usize] {
                    for ax in 0..3 {
                        lo[ax] = lo[ax].min(c.lo[ax]);
                        hi[ax] = hi[ax].max(c.hi[ax]);
                    }
                }
            }
            nodes[i].lo = lo;
            nodes[i].hi = hi;
        }
        self.boxes = nodes
            .iter()
            .map(|nd| NodeBox {
                lo: nd.lo,
                max_d: f32::INFINITY,
                hi: nd.hi,
                _pad: 0.0,
            })
            .collect();
        self.links = nodes
            .iter()
            .map(|nd| Link {
                start: nd.start,
                end: if nd.children == 0 {
                    nd.start + padded(nd.count()) as u32
                } else {
                    nd.end
                },
                first_child: nd.first_child,
                children: nd.children,
                max_pos: nd.start,
            })
            .collect();
        self.dirty = vec![false; nodes.len()];
        // Initial maxima of the inner nodes (all d = +inf: the child holding the lowest input index). A
        // step recomputes a node only when a child's maximum changed, which a bucket whose distances all
        // stay +inf (overflowing coordinates) never reports.
        for i in (0..nodes.len()).rev() {
            if self.links[i].children > 0 {
                self.reduce(i);
            }
        }
    }

    /// Whether node `id`'s box is so far from `p` that none of its points can get a smaller `d` from it.
    #[inline(always)]
    fn skip(&self, id: usize, p: [f32; 3]) -> bool {
        let b = &self.boxes[id];
        let gap = |a: usize| (b.lo[a] - p[a]).max(p[a] - b.hi[a]).max(0.0);
        let (gx, gy, gz) = (gap(0), gap(1), gap(2));
        (gx * gx + gy * gy + gz * gz) * (1.0 - BOX_MARGIN) >= b.max_d
    }

    /// Leaf `id`: update `d` with the new sample `p` and the leaf's maximum; returns whether it changed.
    #[inline(always)]
    fn update_leaf<const BITS_MIN: bool>(&mut self, id: usize, p: [f32; 3]) -> bool {
        let link = self.links[id];
        let (a, b) = (link.start as usize / LANES, link.end as usize / LANES);
        let blocks = &mut self.blocks[a..b];
        let bits = update_max_blocks::<BITS_MIN>(blocks, p);
        // Leaves hold their points in input order: the first maximum has the lowest input index.
        let pos = (LANES * a + first_with_bits_blocks(blocks, bits)) as u32;
        let changed = bits != self.boxes[id].max_d.to_bits() || pos != link.max_pos;
        self.boxes[id].max_d = f32::from_bits(bits);
        self.links[id].max_pos = pos;
        changed
    }

    /// Internal node `id`: its maximum from its children's (ties to the lowest input index).
    #[inline(always)]
    fn reduce(&mut self, id: usize) -> bool {
        let link = self.links[id];
        let (c0, c1) = (
            link.first_child as usize,
            (link.first_child + link.children) as usize,
        );
        let mut best = (self.boxes[c0].max_d, self.links[c0].max_pos);
        for c in c0 + 1..c1 {
            let (d, pos) = (self.boxes[c].max_d, self.links[c].max_pos);
            if d > best.0 || (d == best.0 && self.order[pos as usize] < self.order[best.1 as usize])
            {
                best = (d, pos);
            }
        }
        let changed = best.0.to_bits() != self.boxes[id].max_d.to_bits() || best.1 != link.max_pos;
        self.boxes[id].max_d = best.0;
        self.links[id].max_pos = best.1;
        changed
    }

    /// One FPS step: update every node that the new sample `p` can change, then the maxima on the way up.
    ///
    /// Depth-first with an explicit stack: the leaves within reach are updated and the internal nodes
    /// passed through are listed in pre-order; walking that list backwards reaches every node after all
    /// of its descendants, so each recomputes its maximum only when a child's changed.
    #[inline(always)]
    fn step<const BITS_MIN: bool>(
        &mut self,
        p: [f32; 3],
        stack: &mut Vec<u32>,
        passed: &mut Vec<u32>,
        leaves: &mut Vec<u32>,
    ) {
        if self.skip(0, p) {
            return;
        }
        stack.clear();
        passed.clear();
        leaves.clear();
        stack.push(0);
        while let Some(id) = stack.pop() {
            let id = id as usize;
            let link = self.links[id];
            if link.children == 0 {
                // Updated after the walk: the box tests above read only their own node's maximum, which
                // no leaf update of this step changes, so the order does not matter. Meanwhile the
                // leaf's first block is fetched.
                self.prefetch_block(link.start as usize / LANES);
                leaves.push(id as u32);
                continue;
            }
            passed.push(id as u32);
            for c in link.first_child..link.first_child + link.children {
                if !self.skip(c as usize, p) {
                    stack.push(c);
                }
            }
        }
        for &id in leaves.iter() {
            self.dirty[id as usize] = self.update_leaf::<BITS_MIN>(id as usize, p);
        }
        for &id in passed.iter().rev() {
            let id = id as usize;
            let link = self.links[id];
            let kids = link.first_child as usize..(link.first_child + link.children) as usize;
            if self.dirty[kids.clone()].iter().any(|&d| d) {
                self.dirty[kids].fill(false);
                self.dirty[id] = self.reduce(id);
            }
        }
        self.dirty[0] = false;
    }

    /// `k` samples, the first being the `start` given to [`BucketTree::build`]; input indices.
    #[inline(always)]
    fn sample_generic<const BITS_MIN: bool>(&mut self, k: usize) -> Vec<i64> {
        let mut out = Vec::with_capacity(k);
        let mut stack = Vec::with_capacity(64);
        let mut passed = Vec::with_capacity(self.links.len());
        let mut leaves = Vec::with_capacity(self.links.len());
        let mut pos = self.start_pos;
        for i in 0..k {
            out.push(i64::from(self.order[pos]));
            if i + 1 == k {
                break;
            }
            let p = self.point(pos);
            self.step::<BITS_MIN>(p, &mut stack, &mut passed, &mut leaves);
            pos = self.links[0].max_pos as usize;
        }
        out
    }

    /// [`BucketTree::sample_generic`] compiled for the current [`crate::isa::Level`] (the whole loop, so
    /// the distance kernel inlines into the traversal).
    fn sample(mut self, k: usize) -> Vec<i64> {
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2")]
            fn avx512(t: &mut BucketTree, k: usize) -> Vec<i64> {
                t.sample_generic::<false>(k)
            }
            #[target_feature(enable = "avx2")]
            fn avx2(t: &mut BucketTree, k: usize) -> Vec<i64> {
                t.sample_generic::<true>(k)
            }
            match crate::isa::current() {
                // SAFETY: `current()` never exceeds what the CPU supports.
                crate::isa::Level::Avx512 => return unsafe { avx512(&mut self, k) },
                // SAFETY: as above.
                crate::isa::Level::Avx2 => return unsafe { avx2(&mut self, k) },
                crate::isa::Level::Baseline => {}
            }
        }
        self.sample_generic::<false>(k)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Textbook FPS, written as plainly as possible (the definition in the module docs).
    fn textbook(points: &[f32], k: usize, start: usize) -> Vec<i64> {
        let n = points.len() / 3;
        let mut d = vec![f32::INFINITY; n];
        let mut out = vec![start as i64];
        let mut cur = start;
        for _ in 1..k {
            for i in 0..n {
                let dx = points[3 * i] - points[3 * cur];
                let dy = points[3 * i + 1] - points[3 * cur + 1];
                let dz = points[3 * i + 2] - points[3 * cur + 2];
                let v = (dx * dx + dy * dy) + dz * dz;
                if v < d[i] {
                    d[i] = v;
                }
            }
            let mut best = 0;
            for i in 1..n {
                if d[i] > d[best] {
                    best = i;
                }
            }
            cur = best;
            out.push(cur as i64);
        }
        out
    }

    fn cloud(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        (0..3 * n)
            .map(|_| {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((state >> 40) as f32) / (1u64 << 24) as f32
            })
            .collect()
    }

    #[test]
    fn both_methods_match_textbook() {
        for (n, k, start, seed) in [
            (1, 1, 0, 1),
            (10, 10, 3, 2),
            (500, 50, 7, 3),
            (5000, 300, 4999, 4),
        ] {
            let pts = cloud(n, seed);
            let want = textbook(&pts, k, start);
            for m in [Method::Vanilla, Method::Bucket] {
                assert_eq!(
                    farthest_point_sampling(&pts, k, start, m, false).unwrap(),
                    want,
                    "{m:?} n={n}"
                );
            }
        }
    }

    #[test]
    fn dense_cluster_next_to_a_far_outlier_is_subdivided_and_exact() {
        // 6000 points in a 1 mm cube plus one point 1 km away: the top grid puts the cluster in one cell,
        // which the nested grids split further.
        let mut pts: Vec<f32> = cloud(6000, 11).iter().map(|v| v * 1e-3).collect();
        pts.extend([1000.0, -1000.0, 500.0]);
        let want = textbook(&pts, 700, 6000);
        assert_eq!(
            farthest_point_sampling(&pts, 700, 6000, Method::Bucket, false).unwrap(),
            want
        );
        let s = scan(&pts);
        assert_eq!(s.valid, 6001);
        let tree = BucketTree::build(&pts, s.lo, s.hi, 0);
        let biggest = tree
            .links
            .iter()
            .filter(|l| l.children == 0)
            .map(|l| l.end - l.start)
            .max()
            .unwrap();
        assert!(
            (biggest as usize) <= OVERFULL * LEAF_SIZE + LANES,
            "largest leaf {biggest}"
        );
    }

    #[test]
    fn coordinates_whose_extent_overflows_f32() {
        // x spans ±3e38: the extent is +inf in f32 (the grid puts that axis in one cell), and distances
        // across the sign overflow to +inf, so some buckets keep d = inf through the first steps (their
        // parents' initial maxima must already follow the tie rule).
        let mut pts = cloud(2000, 8);
        for (i, p) in pts.chunks_exact_mut(3).enumerate() {
            p[0] *= if i % 2 == 0 { 3e38 } else { -3e38 };
        }
        assert_eq!(
            farthest_point_sampling(&pts, 300, 1, Method::Bucket, false).unwrap(),
            textbook(&pts, 300, 1)
        );
    }

    #[test]
    fn identical_and_flat_clouds() {
        // All points equal: every d is 0 after the first sample, and ties go to the lowest index (textbook
        // FPS then picks index 0 again and again).
        let same: Vec<f32> = (0..2000).flat_map(|_| [0.25_f32, -1.0, 3.0]).collect();
        let want: Vec<i64> = std::iter::once(7)
            .chain(std::iter::repeat_n(0, 9))
            .collect();
        assert_eq!(textbook(&same, 10, 7), want);
        assert_eq!(
            farthest_point_sampling(&same, 10, 7, Method::Bucket, false).unwrap(),
            want
        );
        // A plane (one flat axis) and a line (two flat axes).
        let plane: Vec<f32> = cloud(3000, 4)
            .chunks_exact(3)
            .flat_map(|p| [p[0], p[1], 0.5])
            .collect();
        let line: Vec<f32> = cloud(3000, 5)
            .chunks_exact(3)
            .flat_map(|p| [1.0, p[1], 2.0])
            .collect();
        for pts in [plane, line] {
            assert_eq!(
                farthest_point_sampling(&pts, 400, 3, Method::Bucket, false).unwrap(),
                textbook(&pts, 400, 3)
            );
        }
    }

    #[test]
    fn every_leaf_is_padded_and_holds_its_points_in_input_order() {
        let pts = cloud(20_000, 21);
        let s = scan(&pts);
        let tree = BucketTree::build(&pts, s.lo, s.hi, 0);
        let mut seen = vec![false; 20_000];
        for l in tree.links.iter().filter(|l| l.children == 0) {
            let (a, b) = (l.start as usize, l.end as usize);
            assert_eq!((b - a) % LANES, 0);
            let real: Vec<u32> = tree.order[a..b]
                .iter()
                .copied()
                .filter(|&o| o != u32::MAX)
                .collect();
            assert!(
                real.windows(2).all(|w| w[0] < w[1]),
                "leaf not in input order"
            );
            assert!(tree.order[a..b]
                .iter()
                .skip(real.len())
                .all(|&o| o == u32::MAX));
            for &o in &real {
                assert!(!seen[o as usize]);
                seen[o as usize] = true;
            }
        }
        assert!(seen.iter().all(|&s| s), "every point in exactly one leaf");
    }

    #[test]
    fn duplicates_follow_the_tie_rule() {
        // A 4x4x4 integer grid, every point twice: many exact ties.
        let mut pts = Vec::new();
        for rep in 0..2 {
            let _ = rep;
            for i in 0..64 {
                pts.extend([(i % 4) as f32, ((i / 4) % 4) as f32, (i / 16) as f32]);
            }
        }
        let want = textbook(&pts, 128, 5);
        for m in [Method::Vanilla, Method::Bucket] {
            assert_eq!(
                farthest_point_sampling(&pts, 128, 5, m, false).unwrap(),
                want,
                "{m:?}"
            );
        }
    }

    #[test]
    fn nonfinite_points() {
        let mut pts = cloud(100, 9);
        pts[3 * 10] = f32::NAN;
        assert!(farthest_point_sampling(&pts, 5, 0, Method::Bucket, false).is_err());
        let got = farthest_point_sampling(&pts, 99, 0, Method::Bucket, true).unwrap();
        assert!(!got.contains(&10));
        assert_eq!(
            got,
            farthest_point_sampling(&pts, 99, 0, Method::Vanilla, true).unwrap()
        );
        assert!(farthest_point_sampling(&pts, 100, 0, Method::Bucket, true).is_err());
        assert!(farthest_point_sampling(&pts, 5, 10, Method::Bucket, true).is_err());
    }

    #[test]
    fn rejects_bad_arguments() {
        let pts = cloud(10, 1);
        assert!(farthest_point_sampling(&pts, 0, 0, Method::Bucket, false).is_err());
        assert!(farthest_point_sampling(&pts, 11, 0, Method::Bucket, false).is_err());
        assert!(farthest_point_sampling(&pts, 3, 10, Method::Bucket, false).is_err());
        assert!(farthest_point_sampling(&pts[..4], 1, 0, Method::Bucket, false).is_err());
    }

    #[test]
    fn batched_matches_single() {
        let pts = cloud(3 * 400, 5);
        let got = farthest_point_sampling_batched(&pts, 3, 400, 40, 2, Method::Bucket).unwrap();
        for b in 0..3 {
            let one = farthest_point_sampling(
                &pts[b * 1200..(b + 1) * 1200],
                40,
                2,
                Method::Vanilla,
                false,
            )
            .unwrap();
            assert_eq!(&got[b * 40..(b + 1) * 40], &one[..]);
        }
    }
}
