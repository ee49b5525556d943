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
//! * [`Method::Bucket`] builds a kd-tree over the cloud whose leaves are buckets of a few hundred points
//!   and keeps, per node, its bounding box and the exact maximum of `d` inside it (in the spirit of
//!   QuickFPS, Han et al. 2023). A node is skipped when its box is so far from the new sample that no
//!   point inside can get closer to it than its current `d` (checked with a margin larger than `f32`
//!   rounding, so skipping never changes a value). The maximum at the root is the next sample, so the
//!   result is identical to the vanilla path, while late samples touch only a few buckets.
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

/// Points per bucket at most (leaf size of the kd-tree).
pub const LEAF_SIZE: usize = 256;
/// Relative margin on the box test: larger than the `f32` rounding error of a squared distance
/// (about 5 ulp ≈ 3e-7), so a skipped box is one whose points provably keep their `d`.
const BOX_MARGIN: f64 = 1e-6;
const MAX_DEPTH: usize = 40;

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
    let soa = to_soa(points, skip_nonfinite)?;
    let valid = soa.xs.len();
    let Ok(start_j) = soa.index.binary_search(&(start as u32)) else {
        return Err(Error::value(format!(
            "start: point {start} is not finite and cannot be the first sample"
        )));
    };
    if k == 0 || k > valid {
        return Err(Error::value(format!(
            "k: expected 1 <= k <= {valid} (the number of valid points), got {k}"
        )));
    }
    let picked = match method {
        Method::Vanilla => vanilla(&soa, k, start_j),
        Method::Bucket => BucketTree::build(&soa).sample(k, start_j),
    };
    Ok(picked
        .into_iter()
        .map(|j| i64::from(soa.index[j as usize]))
        .collect())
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

fn first_with_bits(dist: &[f32], bits: u32) -> usize {
    dist.iter().position(|d| d.to_bits() == bits).unwrap_or(0)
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

#[derive(Debug, Clone, Copy)]
struct Node {
    lo: [f32; 3],
    hi: [f32; 3],
    start: u32,
    end: u32,
    /// Child node indices; `left == 0` marks a leaf (the root is node 0 and is nobody's child).
    left: u32,
    right: u32,
    /// Exact maximum of `d` over the node's points, and the position holding it (lowest input index on ties).
    max_d: f32,
    max_pos: u32,
}

struct BucketTree {
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    dist: Vec<f32>,
    /// Position in the tree order → position in the `Soa` (whose order is the input order).
    order: Vec<u32>,
    nodes: Vec<Node>,
}

/// Subtrees larger than this are built on two threads (`rayon::join`).
const PARALLEL_BUILD: usize = 32_768;

/// Build the subtree over `pts` (whose first element sits at `offset` in the whole array) with the
/// given bounds. Node indices in the result are relative to its own root (index 0).
fn build_subtree(
    pts: &mut [[f32; 4]],
    scratch: &mut [[f32; 4]],
    offset: usize,
    lo: [f32; 3],
    hi: [f32; 3],
    depth: usize,
) -> Vec<Node> {
    let n = pts.len();
    let leaf = Node {
        lo,
        hi,
        start: offset as u32,
        end: (offset + n) as u32,
        left: 0,
        right: 0,
        max_d: f32::INFINITY,
        // The partition is stable, so a bucket holds its points in input order and the first maximum
        // inside it is the one with the lowest input index.
        max_pos: offset as u32,
    };
    let ext = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    let axis = if ext[0] >= ext[1] && ext[0] >= ext[2] {
        0
    } else if ext[1] >= ext[2] {
        1
    } else {
        2
    };
    if n <= LEAF_SIZE || depth >= MAX_DEPTH || ext[axis] <= 0.0 {
        return vec![leaf];
    }
    let mid = lo[axis] + 0.5 * ext[axis];
    let m = stable_partition(pts, scratch, axis, mid);
    if m == 0 || m == n {
        return vec![leaf];
    }
    let (pl, pr) = pts.split_at_mut(m);
    let (sl, sr) = scratch.split_at_mut(m);
    let mut go_left = move || {
        let (l, h) = bounds(pl);
        build_subtree(pl, sl, offset, l, h, depth + 1)
    };
    let mut go_right = move || {
        let (l, h) = bounds(pr);
        build_subtree(pr, sr, offset + m, l, h, depth + 1)
    };
    let (left, right) = if n > PARALLEL_BUILD {
        rayon::join(go_left, go_right)
    } else {
        (go_left(), go_right())
    };
    // Concatenate: root, left subtree (from index 1), right subtree, shifting child indices.
    let mut nodes = Vec::with_capacity(1 + left.len() + right.len());
    nodes.push(Node {
        left: 1,
        right: 1 + left.len() as u32,
        ..leaf
    });
    for (shift, part) in [(1_u32, left), (0, right)] {
        let shift = if shift == 1 { 1 } else { nodes.len() as u32 };
        nodes.extend(part.into_iter().map(|mut nd| {
            if nd.left != 0 {
                nd.left += shift;
                nd.right += shift;
            }
            nd
        }));
    }
    nodes
}

impl BucketTree {
    fn build(s: &Soa) -> Self {
        let n = s.xs.len();
        // Packed points (x, y, z, Soa position as bits): partitioning moves 16-byte records through
        // contiguous memory instead of chasing an index array.
        let mut pts: Vec<[f32; 4]> = (0..n)
            .map(|j| [s.xs[j], s.ys[j], s.zs[j], f32::from_bits(j as u32)])
            .collect();
        let mut scratch = vec![[0.0_f32; 4]; n];
        let (lo, hi) = bounds(&pts);
        let nodes = pool::install(|| build_subtree(&mut pts, &mut scratch, 0, lo, hi, 0));
        BucketTree {
            xs: pts.iter().map(|p| p[0]).collect(),
            ys: pts.iter().map(|p| p[1]).collect(),
            zs: pts.iter().map(|p| p[2]).collect(),
            dist: vec![f32::INFINITY; n],
            order: pts.iter().map(|p| p[3].to_bits()).collect(),
            nodes,
        }
    }

    /// Lower bound of the squared distance from `p` to node `id`'s box, in f64.
    #[inline]
    fn box_dist2(&self, id: usize, p: [f32; 3]) -> f64 {
        let nd = &self.nodes[id];
        let mut acc = 0.0_f64;
        for a in 0..3 {
            let v = f64::from(p[a]);
            let g = (f64::from(nd.lo[a]) - v)
                .max(v - f64::from(nd.hi[a]))
                .max(0.0);
            acc += g * g;
        }
        acc
    }

    fn visit(&mut self, id: usize, p: [f32; 3]) {
        let max_d = self.nodes[id].max_d;
        if self.box_dist2(id, p) * (1.0 - BOX_MARGIN) >= f64::from(max_d) {
            return; // no point of this node can get a smaller d from p
        }
        let nd = self.nodes[id];
        if nd.left == 0 {
            let (a, b) = (nd.start as usize, nd.end as usize);
            let bits = update_max(
                &self.xs[a..b],
                &self.ys[a..b],
                &self.zs[a..b],
                &mut self.dist[a..b],
                p,
            );
            let pos = a + first_with_bits(&self.dist[a..b], bits);
            self.nodes[id].max_d = f32::from_bits(bits);
            self.nodes[id].max_pos = pos as u32;
            return;
        }
        self.visit(nd.left as usize, p);
        self.visit(nd.right as usize, p);
        let (l, r) = (self.nodes[nd.left as usize], self.nodes[nd.right as usize]);
        let take_left = l.max_d > r.max_d
            || (l.max_d == r.max_d
                && self.order[l.max_pos as usize] < self.order[r.max_pos as usize]);
        let best = if take_left { l } else { r };
        self.nodes[id].max_d = best.max_d;
        self.nodes[id].max_pos = best.max_pos;
    }

    fn sample(mut self, k: usize, start: usize) -> Vec<u32> {
        let mut out = Vec::with_capacity(k);
        out.push(start as u32);
        let pos0 = self
            .order
            .iter()
            .position(|&o| o as usize == start)
            .unwrap_or(0);
        let mut p = [self.xs[pos0], self.ys[pos0], self.zs[pos0]];
        for _ in 1..k {
            self.visit(0, p);
            let pos = self.nodes[0].max_pos as usize;
            out.push(self.order[pos]);
            p = [self.xs[pos], self.ys[pos], self.zs[pos]];
        }
        out
    }
}

fn bounds(pts: &[[f32; 4]]) -> ([f32; 3], [f32; 3]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{
            __m128, _mm_loadu_ps, _mm_max_ps, _mm_min_ps, _mm_set1_ps, _mm_storeu_ps,
        };
        // SAFETY: SSE is part of the x86-64 baseline; the loads read exactly one [f32; 4] record each and
        // the stores write into local 4-float arrays.
        unsafe {
            let mut lo: __m128 = _mm_set1_ps(f32::INFINITY);
            let mut hi: __m128 = _mm_set1_ps(f32::NEG_INFINITY);
            for p in pts {
                let v = _mm_loadu_ps(p.as_ptr());
                lo = _mm_min_ps(lo, v);
                hi = _mm_max_ps(hi, v);
            }
            let (mut l, mut h) = ([0.0_f32; 4], [0.0_f32; 4]);
            _mm_storeu_ps(l.as_mut_ptr(), lo);
            _mm_storeu_ps(h.as_mut_ptr(), hi);
            ([l[0], l[1], l[2]], [h[0], h[1], h[2]])
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in pts {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        (lo, hi)
    }
}

/// Stable partition: the points with coordinate `axis` below `mid` first, each side keeping its order
/// (so every bucket ends up in input order). Branch-free: each point is written to both sides' cursors and
/// only one advances. Returns the count below `mid`.
fn stable_partition(v: &mut [[f32; 4]], scratch: &mut [[f32; 4]], axis: usize, mid: f32) -> usize {
    let n = v.len();
    assert!(scratch.len() >= n, "scratch buffer too small");
    let mut l = 0usize;
    let mut r = 0usize;
    for i in 0..n {
        // SAFETY: l <= i < n and r <= i < n <= scratch.len() at every step (each of l and r advances at
        // most once per iteration), so every index is in bounds.
        unsafe {
            let p = *v.get_unchecked(i);
            let below = *p.get_unchecked(axis) < mid;
            // Left side is compacted in place, the right side goes to the scratch buffer.
            *v.get_unchecked_mut(l) = p;
            *scratch.get_unchecked_mut(r) = p;
            l += usize::from(below);
            r += usize::from(!below);
        }
    }
    v[l..].copy_from_slice(&scratch[..r]);
    l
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
