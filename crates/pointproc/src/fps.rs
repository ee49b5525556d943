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
//!   by Morton-ordered grid cell, with a binary tree over the cell ranges), collapses that tree into
//!   nodes of up to 16 children, and keeps, per child, its bounding box and the exact maximum of `d`
//!   inside it (in the spirit of QuickFPS, Han et al. 2023). A child is skipped when its box is so far
//!   from the new sample that no point inside can get closer to it than its current `d` (checked with a
//!   margin larger than `f32` rounding, so skipping never changes a value); one vector test decides for
//!   all 16 children of a node. The maximum at the root is the next sample, so the result is identical
//!   to the vanilla path, while late samples touch only a few buckets.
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
            // The first step is folded into the build (its pass over the buckets), the rest sampled.
            let first = (k > 1).then(|| {
                [
                    points[3 * start],
                    points[3 * start + 1],
                    points[3 * start + 2],
                ]
            });
            Ok(BucketTree::build(points, &s, first).sample(points, k, start))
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

/// [`update_max_generic`] over whole blocks (padded leaves), also finding where the new maximum is:
/// returns its bits and its first position (lane index over the blocks; 0 when every `d` is 0). One
/// contiguous stream, no remainder loop and no second pass: each lane keeps its maximum and the first
/// block that reached it, and the lanes are merged at the end.
#[inline(always)]
fn update_argmax_blocks<const BITS_MIN: bool>(blocks: &mut [Block], p: [f32; 3]) -> (u32, usize) {
    let mut m = [0_u32; LANES];
    let mut at = [0_u32; LANES];
    for (c, b) in blocks.iter_mut().enumerate() {
        let c = c as u32;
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
            // Written as a max and a select (not one branch on `bits > m`), which keeps `m` in a register.
            let old = m[i];
            m[i] = old.max(bits);
            at[i] = if bits > old { c } else { at[i] };
        }
    }
    let best = m.into_iter().max().unwrap_or(0);
    // The lowest position among the lanes holding the maximum, as a vector select and minimum.
    let mut first = [u32::MAX; LANES];
    for i in 0..LANES {
        first[i] = if m[i] == best {
            at[i] * LANES as u32 + i as u32
        } else {
            u32::MAX
        };
    }
    (best, first.into_iter().min().unwrap_or(0) as usize)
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

/// A node of the binary tree the build makes (collapsed into [`Wide`] nodes for sampling).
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

/// Children per node of the sampling tree.
const WIDTH: usize = 16;
// Lane masks are `u32` with a spare bit (`1 << count` must not overflow).
const _: () = assert!(WIDTH < 32);
/// Marks a child that is a bucket (a leaf); the other bits are its index in [`BucketTree::buckets`].
const BUCKET: u32 = 1 << 31;

/// A node of the sampling tree: up to [`WIDTH`] children (buckets or nodes) with their tight boxes and
/// the exact maximum of `d` inside each, lane by lane, so that one vector test decides for all of them.
/// Unused lanes have an empty box (`lo = +inf`), which every test skips.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Wide {
    lo: [[f32; WIDTH]; 3],
    hi: [[f32; WIDTH]; 3],
    /// The child's maximum of `d` (0 in unused lanes).
    max_d: [f32; WIDTH],
    /// Tree position of that maximum (the lowest input index on ties).
    max_pos: [u32; WIDTH],
    /// [`BUCKET`]` | index` or a node index.
    child: [u32; WIDTH],
    /// Lanes holding buckets (bit per lane).
    bucket_lanes: u32,
    count: u32,
}

impl Wide {
    const EMPTY: Wide = Wide {
        lo: [[f32::INFINITY; WIDTH]; 3],
        hi: [[f32::INFINITY; WIDTH]; 3],
        max_d: [0.0; WIDTH],
        max_pos: [0; WIDTH],
        child: [0; WIDTH],
        bucket_lanes: 0,
        count: 0,
    };
}

/// A node being walked in a step: the lanes still to visit, whether a child's maximum changed, and the
/// lane of its parent it hangs from.
#[derive(Debug, Clone, Copy, Default)]
struct Frame {
    node: u32,
    todo: u32,
    lane: u32,
    changed: bool,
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
    /// The sampling tree, node 0 its root.
    wide: Vec<Wide>,
    /// Per bucket: its padded range of tree positions (`start` a multiple of [`LANES`]).
    buckets: Vec<(u32, u32)>,
    /// The root's maximum (`d` and its tree position).
    root_d: f32,
    root_pos: u32,
    /// Nodes on the longest path from the root (the walk's stack depth).
    levels: usize,
    /// The build took the first step (the distances are those to the first sample).
    first_taken: bool,
}

/// The bit of `v` (< 2^10) at position `i` moved to position `3·i` (shifts and masks, so a loop of
/// these vectorises).
#[inline(always)]
const fn spread3(v: u32) -> u32 {
    let mut x = v & 0x3ff;
    x = (x | (x << 16)) & 0x0300_00ff;
    x = (x | (x << 8)) & 0x0300_f00f;
    x = (x | (x << 4)) & 0x030c_30c3;
    (x | (x << 2)) & 0x0924_9249
}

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
        spread3(q(x, 0)) | (spread3(q(y, 1)) << 1) | (spread3(q(z, 2)) << 2)
    }
}

/// A bucket as [`init_bucket`] leaves it: the bounds of its points and its maximum of `d` (`first`: the
/// position of that maximum within the bucket).
struct BucketInit {
    lo: [f32; 3],
    hi: [f32; 3],
    max_d: f32,
    first: u32,
}

/// Bounds of the first `real` points of `blocks` (a bucket): whole blocks lane by lane (a vector loop),
/// the last, partly padded block point by point.
#[inline(always)]
fn bucket_bounds(blocks: &[Block], real: usize) -> ([f32; 3], [f32; 3]) {
    #[inline(always)]
    fn lanes(blocks: &[Block], axis: impl Fn(&Block) -> &[f32; LANES]) -> (f32, f32) {
        let mut lo = [f32::INFINITY; LANES];
        let mut hi = [f32::NEG_INFINITY; LANES];
        for blk in blocks {
            let v = axis(blk);
            for l in 0..LANES {
                lo[l] = if v[l] < lo[l] { v[l] } else { lo[l] };
                hi[l] = if v[l] > hi[l] { v[l] } else { hi[l] };
            }
        }
        (
            lo.into_iter().fold(f32::INFINITY, f32::min),
            hi.into_iter().fold(f32::NEG_INFINITY, f32::max),
        )
    }
    let whole = &blocks[..real / LANES];
    let (x, y, z) = (
        lanes(whole, |blk| &blk.x),
        lanes(whole, |blk| &blk.y),
        lanes(whole, |blk| &blk.z),
    );
    let mut out = ([x.0, y.0, z.0], [x.1, y.1, z.1]);
    if real % LANES != 0 {
        let last = &blocks[real / LANES];
        for l in 0..real % LANES {
            for (ax, v) in [last.x[l], last.y[l], last.z[l]].into_iter().enumerate() {
                out.0[ax] = out.0[ax].min(v);
                out.1[ax] = out.1[ax].max(v);
            }
        }
    }
    out
}

/// Bounds of a bucket (`real` points, then padding) and, with `first`, its distances updated with that
/// first sample; the maximum is then the new one, else `+inf` at the bucket's first point.
#[inline(always)]
fn init_bucket_generic(blocks: &mut [Block], real: usize, first: Option<[f32; 3]>) -> BucketInit {
    let (lo, hi) = bucket_bounds(blocks, real);
    let (max_d, first) = match first {
        Some(p) => {
            let (bits, at) = update_argmax_blocks::<false>(blocks, p);
            (f32::from_bits(bits), at as u32)
        }
        None => (f32::INFINITY, 0),
    };
    BucketInit {
        lo,
        hi,
        max_d,
        first,
    }
}

crate::isa::multiversion!(fn init_bucket = init_bucket_generic(
    blocks: &mut [Block],
    real: usize,
    first: Option<[f32; 3]>,
) -> BucketInit);

/// `codes[j]` = the cell of point `j` of `points` (`3·m` floats, all finite).
#[inline(always)]
fn grid_cells_generic(grid: &Grid, points: &[f32], codes: &mut [u32]) {
    for (c, p) in codes.iter_mut().zip(points.chunks_exact(3)) {
        *c = grid.cell(p[0], p[1], p[2]);
    }
}

crate::isa::multiversion!(fn grid_cells = grid_cells_generic(grid: &Grid, points: &[f32], codes: &mut [u32]) -> ());

/// Add one to `hist[c]` for every cell `c` of `codes` but `u32::MAX`. Neighbouring points mostly share a
/// cell, so runs are counted first (one memory update per run, not a chain of dependent increments).
fn histogram(codes: &[u32], hist: &mut [u32]) {
    let mut last = u32::MAX;
    let mut run = 0_u32;
    for &c in codes {
        if c == last {
            run += 1;
        } else {
            if last != u32::MAX {
                hist[last as usize] += run;
            }
            last = c;
            run = 1;
        }
    }
    if last != u32::MAX {
        hist[last as usize] += run;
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

impl Scan {
    fn empty() -> Self {
        Scan {
            lo: [f32::INFINITY; 3],
            hi: [f32::NEG_INFINITY; 3],
            valid: 0,
            first_bad: None,
        }
    }

    /// Add points (`3·m` floats) whose first one is input point `first`, one at a time.
    fn add_points(&mut self, points: &[f32], first: usize) {
        for (i, p) in points.chunks_exact(3).enumerate() {
            if p[0].is_finite() && p[1].is_finite() && p[2].is_finite() {
                for a in 0..3 {
                    self.lo[a] = self.lo[a].min(p[a]);
                    self.hi[a] = self.hi[a].max(p[a]);
                }
                self.valid += 1;
            } else if self.first_bad.is_none() {
                self.first_bad = Some(first + i);
            }
        }
    }

    fn merge(&mut self, other: &Scan) {
        for a in 0..3 {
            self.lo[a] = self.lo[a].min(other.lo[a]);
            self.hi[a] = self.hi[a].max(other.hi[a]);
        }
        self.valid += other.valid;
        self.first_bad = self.first_bad.or(other.first_bad);
    }
}

/// Points per round of [`scan_chunk`]'s vector loop.
const SCAN_ROUND: usize = 16;

/// [`Scan`] of `points` (`3·m` floats) whose first one is input point `first`. The common case (every
/// value finite) runs as a vector loop over the interleaved floats, lane `j` of a round holding axis
/// `j % 3`; a chunk with an infinite or NaN value is scanned again point by point.
fn scan_chunk(points: &[f32], first: usize) -> Scan {
    const W: usize = 3 * SCAN_ROUND;
    let mut lo = [f32::INFINITY; W];
    let mut hi = [f32::NEG_INFINITY; W];
    let mut bad = [0_u32; W];
    let rounds = points.chunks_exact(W);
    let tail = rounds.remainder();
    for r in rounds {
        for j in 0..W {
            let v = r[j];
            // Plain comparisons (one instruction each); a NaN here is caught by `bad` and rescanned.
            lo[j] = if v < lo[j] { v } else { lo[j] };
            hi[j] = if v > hi[j] { v } else { hi[j] };
            // Exponent all ones: infinite or NaN.
            bad[j] |= u32::from(v.to_bits() & 0x7f80_0000 == 0x7f80_0000);
        }
    }
    let mut s = Scan::empty();
    if bad.iter().any(|&b| b != 0) {
        s.add_points(points, first);
        return s;
    }
    for j in 0..W {
        s.lo[j % 3] = s.lo[j % 3].min(lo[j]);
        s.hi[j % 3] = s.hi[j % 3].max(hi[j]);
    }
    s.valid = (points.len() - tail.len()) / 3;
    let mut rest = Scan::empty();
    rest.add_points(tail, first + s.valid);
    s.merge(&rest);
    s
}

/// Bounds and count of the finite points, and the first non-finite input index (if any).
fn scan(points: &[f32]) -> Scan {
    let per: Vec<Scan> = points
        .par_chunks(3 * SCAN_CHUNK)
        .enumerate()
        .map(|(c, chunk)| scan_chunk(chunk, c * SCAN_CHUNK))
        .collect();
    let mut out = Scan::empty();
    for s in &per {
        out.merge(s);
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

    /// Build over the finite points of `points` (`3·N`, interleaved), given their [`scan`]; with `first`
    /// (the first sample's coordinates) the first step is taken too.
    fn build(points: &[f32], scan: &Scan, first: Option<[f32; 3]>) -> Self {
        let n = points.len() / 3;
        let all_finite = scan.first_bad.is_none();
        let grid = Grid::new(scan.lo, scan.hi, TOP_BITS);
        let cells = grid.cells();
        // Pass 1, one task per thread: the cell of every point (u32::MAX when not finite) and a histogram.
        let chunk = n.div_ceil(rayon::current_num_threads().max(1)).max(1);
        let mut codes = vec![0_u32; n];
        let hists: Vec<Vec<u32>> = codes
            .par_chunks_mut(chunk)
            .zip(points.par_chunks(3 * chunk))
            .map(|(code, pts)| {
                let mut h = vec![0_u32; cells];
                if all_finite {
                    grid_cells(&grid, pts, code);
                } else {
                    for (c, p) in code.iter_mut().zip(pts.chunks_exact(3)) {
                        let finite = p[0].is_finite() && p[1].is_finite() && p[2].is_finite();
                        *c = if finite {
                            grid.cell(p[0], p[1], p[2])
                        } else {
                            u32::MAX
                        };
                    }
                }
                histogram(code, &mut h);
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
        // Pass 2: scatter into tree order, each point with d = +inf, and the padding (points at infinity
        // with d = 0, no input index) after each leaf's points: together every lane of the arrays, which
        // start uninitialised (no pass that fills them first).
        let mut blocks: Vec<Block> = Vec::with_capacity(len / LANES);
        let mut order: Vec<u32> = Vec::with_capacity(len);
        // `Block` is `repr(C)`: 4·LANES consecutive f32 (x lanes, y lanes, z lanes, d lanes).
        let out = (
            SharedMut(blocks.spare_capacity_mut().as_mut_ptr().cast::<f32>()),
            SharedMut(order.spare_capacity_mut().as_mut_ptr().cast::<u32>()),
        );
        for &l in &leaves {
            let (ob, oo) = out;
            for pos in nodes[l].end as usize..nodes[l].start as usize + padded(nodes[l].count()) {
                let at = 4 * LANES * (pos / LANES) + pos % LANES;
                // SAFETY: `pos` is a padding position of leaf `l` (inside the capacity, `len`); the scatter
                // writes only real positions.
                unsafe {
                    ob.write(at, f32::INFINITY);
                    ob.write(at + LANES, f32::INFINITY);
                    ob.write(at + 2 * LANES, f32::INFINITY);
                    ob.write(at + 3 * LANES, 0.0);
                    oo.write(pos, u32::MAX);
                }
            }
        }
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
                        ob.write(at + 3 * LANES, f32::INFINITY);
                        oo.write(pos, (t * chunk + i) as u32);
                    }
                }
            });
        drop(codes);
        // SAFETY: every position below `len` was written above (leaves' real ranges by the scatter, their
        // padding before it; the leaves' padded ranges tile `0..len`).
        unsafe {
            blocks.set_len(len / LANES);
            order.set_len(len);
        }
        let mut tree = BucketTree {
            blocks,
            order,
            wide: Vec::new(),
            buckets: Vec::new(),
            root_d: 0.0,
            root_pos: 0,
            levels: 0,
            first_taken: first.is_some(),
        };
        let mut todo: Vec<(usize, usize)> = leaves.into_iter().map(|l| (l, 0)).collect();
        while let Some((l, level)) = todo.pop() {
            if nodes[l].count() > OVERFULL * LEAF_SIZE && level < MAX_LEVELS {
                let new = tree.subdivide(&mut nodes, l);
                todo.extend(new.into_iter().map(|c| (c, level + 1)));
            }
        }
        tree.finish(&mut nodes, first);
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
            self.blocks[pos / LANES].d[pos % LANES] = f32::INFINITY;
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

    /// Tight boxes (leaves from their points, parents as the union of their children) and the sampling
    /// tree. With `first` (the first sample's coordinates), the buckets' distances are updated with it
    /// in the same pass over their points (the first step, which touches every point, at no extra read).
    fn finish(&mut self, nodes: &mut [Node], first: Option<[f32; 3]>) {
        // The leaves' padded block ranges are disjoint: split the blocks into one slice per leaf (in
        // address order) and set up the buckets in parallel.
        let mut leaves: Vec<usize> = (0..nodes.len())
            .filter(|&i| nodes[i].children == 0)
            .collect();
        leaves.sort_unstable_by_key(|&l| nodes[l].start);
        let mut slices: Vec<&mut [Block]> = Vec::with_capacity(leaves.len());
        let mut rest: &mut [Block] = &mut self.blocks;
        let mut done = 0;
        for &l in &leaves {
            let a = nodes[l].start as usize / LANES;
            let e = a + padded(nodes[l].count()) / LANES;
            let (_, tail) = std::mem::take(&mut rest).split_at_mut(a - done);
            let (mine, tail) = tail.split_at_mut(e - a);
            slices.push(mine);
            rest = tail;
            done = e;
        }
        let init: Vec<BucketInit> = slices
            .into_par_iter()
            .zip(leaves.par_iter())
            .map(|(blocks, &l)| init_bucket(blocks, nodes[l].count(), first))
            .collect();
        let mut start_max = vec![(f32::INFINITY, 0_u32); nodes.len()];
        for (&l, b) in leaves.iter().zip(&init) {
            (nodes[l].lo, nodes[l].hi) = (b.lo, b.hi);
            start_max[l] = (b.max_d, nodes[l].start + b.first);
        }
        for i in (0..nodes.len()).rev() {
            let nd = nodes[i];
            if nd.children > 0 {
                let mut lo = [f32::INFINITY; 3];
                let mut hi = [f32::NEG_INFINITY; 3];
                let c0 = nd.first_child as usize;
                for c in &nodes[c0..c0 + nd.children as usize] {
                    for ax in 0..3 {
                        lo[ax] = lo[ax].min(c.lo[ax]);
                        hi[ax] = hi[ax].max(c.hi[ax]);
                    }
                }
                nodes[i].lo = lo;
                nodes[i].hi = hi;
            }
        }
        let mut bucket_of = vec![u32::MAX; nodes.len()];
        let mut bucket_max = Vec::with_capacity(leaves.len());
        for (i, nd) in nodes.iter().enumerate() {
            if nd.children == 0 {
                bucket_of[i] = self.buckets.len() as u32;
                self.buckets
                    .push((nd.start, nd.start + padded(nd.count()) as u32));
                bucket_max.push(start_max[i]);
            }
        }
        let (d, pos, levels) = self.collapse(nodes, 0, &bucket_of, &bucket_max);
        (self.root_d, self.root_pos, self.levels) = (d, pos, levels);
    }

    /// Make the sampling node for binary node `id` and its subtree: its children are `id`'s, the one
    /// with the most points replaced by its own children while they fit in [`WIDTH`] lanes. Bucket `b`
    /// starts with the maximum `bucket_max[b]` (`d`, tree position). Returns the new node's maximum and
    /// its levels (1 for a node of buckets only).
    fn collapse(
        &mut self,
        nodes: &[Node],
        id: usize,
        bucket_of: &[u32],
        bucket_max: &[(f32, u32)],
    ) -> (f32, u32, usize) {
        let kids = |m: usize| {
            let c0 = nodes[m].first_child as usize;
            c0..c0 + nodes[m].children as usize
        };
        let mut members: Vec<usize> = if nodes[id].children == 0 {
            vec![id]
        } else {
            kids(id).collect()
        };
        loop {
            let room = WIDTH - members.len();
            let widest = members
                .iter()
                .enumerate()
                .filter(|&(_, &m)| nodes[m].children > 0 && nodes[m].children as usize - 1 <= room)
                .max_by_key(|&(_, &m)| nodes[m].count())
                .map(|(i, _)| i);
            let Some(i) = widest else { break };
            let m = members[i];
            members.splice(i..=i, kids(m));
        }
        let me = self.wide.len();
        self.wide.push(Wide::EMPTY);
        let mut levels = 1;
        for (lane, &m) in members.iter().enumerate() {
            let (child, d, pos) = if nodes[m].children == 0 {
                let b = bucket_of[m];
                let (d, pos) = bucket_max[b as usize];
                (BUCKET | b, d, pos)
            } else {
                let sub = self.wide.len() as u32;
                let (d, pos, sub_levels) = self.collapse(nodes, m, bucket_of, bucket_max);
                levels = levels.max(sub_levels + 1);
                (sub, d, pos)
            };
            let w = &mut self.wide[me];
            for ax in 0..3 {
                w.lo[ax][lane] = nodes[m].lo[ax];
                w.hi[ax][lane] = nodes[m].hi[ax];
            }
            w.child[lane] = child;
            w.max_d[lane] = d;
            w.max_pos[lane] = pos;
            if child & BUCKET != 0 {
                w.bucket_lanes |= 1 << lane;
            }
        }
        self.wide[me].count = members.len() as u32;
        let (d, pos) = self.summary(me);
        (d, pos, levels)
    }

    /// Lanes of node `id` whose box is near enough to `p` that some point inside can get a smaller `d`
    /// (bit per lane). The test is in `f32` with a relative margin above its rounding error
    /// ([`BOX_MARGIN`]), so a skipped child is one whose points provably keep their `d`.
    #[inline(always)]
    fn near(&self, id: usize, p: [f32; 3]) -> u32 {
        let w = &self.wide[id];
        let mut mask = 0_u32;
        for l in 0..WIDTH {
            let gap = |a: usize| {
                let below = w.lo[a][l] - p[a];
                let above = p[a] - w.hi[a][l];
                let g = if below > above { below } else { above };
                if g > 0.0 {
                    g
                } else {
                    0.0
                }
            };
            let (gx, gy, gz) = (gap(0), gap(1), gap(2));
            let far = (gx * gx + gy * gy + gz * gz) * (1.0 - BOX_MARGIN) >= w.max_d[l];
            mask |= u32::from(!far) << l;
        }
        mask
    }

    /// Bucket `b`: update `d` with the new sample `p`; returns the bucket's new maximum (`d`, position).
    #[inline(always)]
    fn update_bucket<const BITS_MIN: bool>(&mut self, b: usize, p: [f32; 3]) -> (f32, u32) {
        let (start, end) = self.buckets[b];
        let (a, e) = (start as usize / LANES, end as usize / LANES);
        // Buckets hold their points in input order: the first maximum has the lowest input index.
        let (bits, first) = update_argmax_blocks::<BITS_MIN>(&mut self.blocks[a..e], p);
        (f32::from_bits(bits), (LANES * a + first) as u32)
    }

    /// Node `id`'s maximum over its children (`d`, position; ties to the lowest input index).
    #[inline(always)]
    fn summary(&self, id: usize) -> (f32, u32) {
        let w = &self.wide[id];
        let mut best = 0_u32;
        for l in 0..WIDTH {
            best = best.max(w.max_d[l].to_bits());
        }
        let mut ties = 0_u32;
        for l in 0..WIDTH {
            ties |= u32::from(w.max_d[l].to_bits() == best) << l;
        }
        ties &= (1_u32 << w.count) - 1;
        let mut lane = ties.trailing_zeros() as usize;
        ties &= ties - 1;
        while ties != 0 {
            let other = ties.trailing_zeros() as usize;
            ties &= ties - 1;
            if self.order[w.max_pos[other] as usize] < self.order[w.max_pos[lane] as usize] {
                lane = other;
            }
        }
        (f32::from_bits(best), w.max_pos[lane])
    }

    /// One FPS step: update every bucket that the new sample `p` can change, and the maxima on the way
    /// back up (a node only when a child's changed).
    ///
    /// Depth-first with an explicit stack of [`Frame`]s: a node's near lanes are found by one vector test
    /// when it is entered (and the first blocks of its near buckets fetched), then visited in order; a
    /// node left with a changed child recomputes its maximum into its parent's lane.
    #[inline(always)]
    fn step<const BITS_MIN: bool>(&mut self, p: [f32; 3], frames: &mut [Frame]) {
        // A sample that can change nothing finds no near lane at the root and ends here.
        frames[0] = self.enter(0, 0, p);
        let mut top = 1;
        while top > 0 {
            let f = frames[top - 1];
            if f.todo == 0 {
                top -= 1;
                if f.changed {
                    let (d, pos) = self.summary(f.node as usize);
                    if top == 0 {
                        (self.root_d, self.root_pos) = (d, pos);
                    } else {
                        let parent = &mut frames[top - 1];
                        parent.changed |= self.set_lane(parent.node, f.lane, d, pos);
                    }
                }
                continue;
            }
            let lane = f.todo.trailing_zeros();
            frames[top - 1].todo &= f.todo - 1;
            let child = self.wide[f.node as usize].child[lane as usize];
            if child & BUCKET != 0 {
                let (d, pos) = self.update_bucket::<BITS_MIN>((child & !BUCKET) as usize, p);
                frames[top - 1].changed |= self.set_lane(f.node, lane, d, pos);
            } else {
                frames[top] = self.enter(child, lane, p);
                top += 1;
            }
        }
    }

    /// The frame for entering node `id` (hanging from its parent's lane `lane`); fetches the first block
    /// of each near bucket meanwhile.
    #[inline(always)]
    fn enter(&self, id: u32, lane: u32, p: [f32; 3]) -> Frame {
        let todo = self.near(id as usize, p);
        let w = &self.wide[id as usize];
        let mut buckets = todo & w.bucket_lanes;
        while buckets != 0 {
            let l = buckets.trailing_zeros() as usize;
            buckets &= buckets - 1;
            let b = (w.child[l] & !BUCKET) as usize;
            self.prefetch_block(self.buckets[b].0 as usize / LANES);
        }
        Frame {
            node: id,
            todo,
            lane,
            changed: false,
        }
    }

    /// Store a child's new maximum in lane `lane` of node `id`; returns whether it changed.
    #[inline(always)]
    fn set_lane(&mut self, id: u32, lane: u32, d: f32, pos: u32) -> bool {
        let w = &mut self.wide[id as usize];
        let l = lane as usize;
        let changed = d.to_bits() != w.max_d[l].to_bits() || pos != w.max_pos[l];
        w.max_d[l] = d;
        w.max_pos[l] = pos;
        changed
    }

    /// `k` samples from input point `start` of `points` (the cloud the tree was built on, with `start`'s
    /// coordinates as `first` or none); input indices.
    #[inline(always)]
    fn sample_generic<const BITS_MIN: bool>(
        &mut self,
        points: &[f32],
        k: usize,
        start: usize,
    ) -> Vec<i64> {
        let mut out = Vec::with_capacity(k);
        let mut frames = vec![Frame::default(); self.levels];
        // Samples are kept as tree positions (their coordinates are next to their `d`, often still in
        // cache) and turned into input indices at the end.
        let mut picked: Vec<u32> = Vec::with_capacity(k);
        for i in 1..k {
            if i > 1 || !self.first_taken {
                let p = match picked.last() {
                    Some(&pos) => self.point(pos as usize),
                    None => [
                        points[3 * start],
                        points[3 * start + 1],
                        points[3 * start + 2],
                    ],
                };
                self.step::<BITS_MIN>(p, &mut frames);
            }
            picked.push(self.root_pos);
        }
        out.push(start as i64);
        out.extend(
            picked
                .iter()
                .map(|&pos| i64::from(self.order[pos as usize])),
        );
        out
    }

    /// [`BucketTree::sample_generic`] compiled for the current [`crate::isa::Level`] (the whole loop, so
    /// the distance kernel inlines into the traversal).
    fn sample(mut self, points: &[f32], k: usize, start: usize) -> Vec<i64> {
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2")]
            fn avx512(t: &mut BucketTree, points: &[f32], k: usize, start: usize) -> Vec<i64> {
                t.sample_generic::<false>(points, k, start)
            }
            #[target_feature(enable = "avx2")]
            fn avx2(t: &mut BucketTree, points: &[f32], k: usize, start: usize) -> Vec<i64> {
                t.sample_generic::<true>(points, k, start)
            }
            match crate::isa::current() {
                // SAFETY: `current()` never exceeds what the CPU supports.
                crate::isa::Level::Avx512 => return unsafe { avx512(&mut self, points, k, start) },
                // SAFETY: as above.
                crate::isa::Level::Avx2 => return unsafe { avx2(&mut self, points, k, start) },
                crate::isa::Level::Baseline => {}
            }
        }
        self.sample_generic::<false>(points, k, start)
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
        let tree = BucketTree::build(&pts, &s, None);
        let biggest = tree.buckets.iter().map(|&(a, b)| b - a).max().unwrap();
        assert!(
            (biggest as usize) <= OVERFULL * LEAF_SIZE + LANES,
            "largest leaf {biggest}"
        );
    }

    #[test]
    fn a_sampling_tree_of_several_levels_is_exact_with_and_without_ties() {
        // 70 000 points make about 300 buckets: more than one node of WIDTH lanes holds, so the walk
        // passes through three levels. Quantised to a 24³ lattice, most distances tie, which the
        // maxima carried up the levels must resolve to the lowest input index.
        let pts = cloud(70_000, 31);
        let s = scan(&pts);
        let tree = BucketTree::build(&pts, &s, None);
        assert!(
            tree.buckets.len() > WIDTH * WIDTH,
            "{} buckets",
            tree.buckets.len()
        );
        assert!(tree.levels >= 3, "{} levels", tree.levels);
        assert!(tree
            .wide
            .iter()
            .all(|w| (1..=WIDTH as u32).contains(&w.count)));
        assert_eq!(
            farthest_point_sampling(&pts, 300, 12_345, Method::Bucket, false).unwrap(),
            textbook(&pts, 300, 12_345)
        );
        let lattice: Vec<f32> = pts.iter().map(|v| (v * 24.0).floor()).collect();
        assert_eq!(
            farthest_point_sampling(&lattice, 300, 5, Method::Bucket, false).unwrap(),
            textbook(&lattice, 300, 5)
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
        let tree = BucketTree::build(&pts, &s, None);
        let mut seen = vec![false; 20_000];
        for &(a, b) in &tree.buckets {
            let (a, b) = (a as usize, b as usize);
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
