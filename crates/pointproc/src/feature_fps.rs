//! Exact farthest point sampling over D-dimensional feature vectors (scene tokens), batched and masked.
//!
//! The definition reproduced exactly (the rule of the policy's torch loop, `policy/fps.py`): per batch
//! item, keep `dist[i]`, the smallest squared Euclidean distance from token `i` to the tokens chosen so
//! far (`+inf` at first). The first sample is the first valid token. Each step updates `dist` of the
//! valid tokens with the newest sample and picks the valid token with the largest `dist`, ties going to
//! the lowest index; invalid tokens are never picked. When every valid token has been picked (fewer
//! valid tokens than samples) every `dist` is zero and the picks repeat the first valid token.
//!
//! **Distances.** `dist` is computed in `f32` as torch computes `(x - c).pow(2).sum(-1)` on the CPU:
//! each difference and each square rounded to `f32` (no fused multiply-add), then summed in the order of
//! ATen's CPU sum kernel (`SumKernel.cpp`) for a vector width of [`Lanes`] floats: for `D` of at least
//! one vector, vectors of the row go round-robin into four accumulators (with ATen's cascade of
//! levels for very long rows), the leftover whole vectors into the first, the four are added in order,
//! then the leftover scalars and the vector's lanes are added one by one; for shorter rows the same
//! four-accumulator scheme over scalars. The distances therefore equal torch's bit for bit when torch
//! uses that vector width (8 floats under its AVX2/default kernels, 16 under AVX-512 ones; torch's sum runs
//! the AVX2 kernel even on AVX-512 CPUs, so the policy measures the width), so even near-ties
//! break the same way; under another width they differ by a few ulp (relative error ≤ D·2⁻²⁴), which
//! only matters for tokens whose distances are that close. Exact ties (equal vectors, or sums that are
//! exact such as small integer coordinates) are identical under every order.
//!
//! **Speed.** Each step visits every token in the plain loop (`N·D` floats per step). Two things cut
//! that without changing a single value: an AVX2 kernel computes eight tokens' distances at a time in
//! exactly the order above (the portable code, compiled per instruction set, gives the same bits), and
//! the triangle inequality rules out, with a margin larger than the rounding error, the tokens whose
//! distance the new sample cannot lower (see `Pruning` in the source), so on clustered data such as
//! image features most steps compute a small share of the tokens. On data where pruning does not pay
//! (most tokens still computed), the steps run unpruned.

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::pool;

/// The vector width (floats) whose summation order the distances follow; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lanes {
    /// Torch's AVX2 and baseline CPU kernels (and NEON): 8 floats.
    Eight,
    /// Torch's AVX-512 CPU kernels: 16 floats.
    Sixteen,
}

impl Lanes {
    /// From a width in floats (8 or 16).
    #[must_use]
    pub fn from_width(w: usize) -> Option<Lanes> {
        match w {
            8 => Some(Lanes::Eight),
            16 => Some(Lanes::Sixteen),
            _ => None,
        }
    }
}

/// The shape and options of one call.
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    /// Batch items.
    pub b: usize,
    /// Tokens per item.
    pub n: usize,
    /// Channels per token.
    pub d: usize,
}

/// Feature-space FPS of `b` items of `n` tokens of `d` channels (`features`: `b·n·d` floats, row
/// major), `k` samples per item. `valid` (`b·n`, or `None` when all are valid) marks the tokens that may
/// be picked; invalid tokens are never picked and may hold anything (NaN included). Returns `b·k`
/// token indices.
///
/// Errors: inconsistent lengths, `k` outside `1..=n`, an item with no valid token, a non-finite value in
/// a valid token.
pub fn farthest_point_sampling_features(
    features: &[f32],
    shape: Shape,
    k: usize,
    valid: Option<&[bool]>,
    lanes: Lanes,
) -> Result<Vec<i64>> {
    let Shape { b, n, d } = shape;
    let total = b
        .checked_mul(n)
        .and_then(|bn| bn.checked_mul(d))
        .ok_or_else(|| Error::value(format!("features: shape ({b}, {n}, {d}) is too large")))?;
    if features.len() != total {
        return Err(Error::value(format!(
            "features: expected {total} floats for ({b}, {n}, {d}), got {}",
            features.len()
        )));
    }
    if n == 0 || d == 0 {
        return Err(Error::value(format!(
            "features: expected at least one token and one channel, got shape ({b}, {n}, {d})"
        )));
    }
    if k == 0 || k > n {
        return Err(Error::value(format!(
            "k: expected 1 <= k <= {n} (the number of tokens), got {k}"
        )));
    }
    if let Some(v) = valid {
        if v.len() != b * n {
            return Err(Error::value(format!(
                "valid: expected {} flags for ({b}, {n}), got {}",
                b * n,
                v.len()
            )));
        }
    }
    if b == 0 {
        return Ok(Vec::new());
    }
    let item_valid = |i: usize| valid.map(|v| &v[i * n..(i + 1) * n]);
    pool::install(|| {
        let starts = (0..b)
            .into_par_iter()
            .map(|i| check_item(&features[i * n * d..(i + 1) * n * d], d, item_valid(i)))
            .collect::<Vec<_>>();
        let starts = starts
            .into_iter()
            .enumerate()
            .map(|(i, r)| r.map_err(|m| Error::value(format!("batch item {i}: {m}"))))
            .collect::<Result<Vec<(usize, bool)>>>()?;
        // Items in parallel; with fewer items than threads, each step of an item is split over its tokens.
        let threads = rayon::current_num_threads();
        let parts = if b >= threads { 1 } else { threads.div_ceil(b) };
        let mut out = vec![0_i64; b * k];
        out.par_chunks_mut(k).enumerate().for_each(|(i, o)| {
            let f = &features[i * n * d..(i + 1) * n * d];
            let (start, prune) = starts[i];
            sample_item(f, d, item_valid(i), start, lanes, parts, prune, o);
        });
        Ok(out)
    })
}

/// Values of magnitude up to this keep every squared distance (at most `4·D·1e30` for `D < 1e7`) far
/// from `f32` overflow, which the pruning tests assume; items with larger values are not pruned.
const PRUNE_MAX_ABS: f32 = 1e15;

/// The first valid token of one item and whether its valid tokens allow pruning, after checking that
/// every valid token is finite.
fn check_item(
    features: &[f32],
    d: usize,
    valid: Option<&[bool]>,
) -> std::result::Result<(usize, bool), String> {
    let mut first = None;
    let mut small = d < 10_000_000;
    for (t, row) in features.chunks_exact(d).enumerate() {
        if valid.is_some_and(|v| !v[t]) {
            continue;
        }
        if let Some(j) = row.iter().position(|x| !x.is_finite()) {
            return Err(format!(
                "features: valid token {t} is not finite ({} at channel {j}); mark it invalid or fix the input",
                row[j]
            ));
        }
        small &= row.iter().all(|x| x.abs() <= PRUNE_MAX_ABS);
        first.get_or_insert(t);
    }
    first
        .map(|f| (f, small))
        .ok_or_else(|| "valid: the item has no valid token".to_string())
}

/// Tokens per part at least, when one item's steps are split over threads.
const MIN_PART: usize = 256;

/// Squared distances at least this large are pruned by the triangle inequality (see [`Pruning`]); below
/// it, `f32` underflow could exceed the relative error bound, and the token is recomputed.
const PRUNE_FLOOR: f32 = 1e-20;

/// When a pruned step still computes more than this share of the tokens, the next [`DENSE_RUN`] steps
/// compute every token without testing (pruning does not pay on such data).
const DENSE_SHARE: f64 = 0.5;
const DENSE_RUN: usize = 16;

/// Exact pruning by the triangle inequality. Token `t` at squared distance `dist[t]` from its nearest
/// sample `a = owner[t]` keeps `dist[t]` for the new sample `c` when `|c - a| >= 2·|t - a|` (then
/// `|t - c| >= |t - a|`). Tested on computed squares with a margin: every computed squared distance here
/// is a sum of `D` rounded squares of rounded differences, within a relative `(D + 3)·2⁻²⁴` of the true
/// one, so `δ² >= margin·dist[t]` with `margin = 4·(1 + 8·(D + 4)·2⁻²⁴)` implies that the computed
/// `dist(t, c)` is at least the computed `dist[t]`, i.e. that `min` would keep it. Two tests, cheapest
/// first: `margin·dist[t] <= R²`, where `R²` is the new sample's own `dist` (its computed squared distance
/// to its nearest sample, so a lower bound of every computed `|c - a|²`); then the computed `|c - a|²`
/// itself, computed each pruned step for the earlier samples whose tokens the first test cannot all rule
/// out (by `cell_max`).
struct Pruning {
    margin: f64,
    /// Per earlier sample, its computed squared distance to the newest one (0 where not needed).
    centre_dist: Vec<f32>,
    /// Per sample, an upper bound of the `dist` of the tokens it owns (their largest `dist` when they
    /// joined it; tokens only leave, and `dist` only falls).
    cell_max: Vec<f32>,
    owner: Vec<u32>,
    /// Tokens whose distance this step computes.
    active: Vec<u32>,
    /// The samples so far, as token indices.
    samples: Vec<u32>,
    fresh: Vec<f32>,
    previous: Vec<f32>,
}

impl Pruning {
    /// The margin rounded up for an `f32` product: `fl(dt·m) >= dt·margin`, and so is
    /// `fl(cell_max·m)` for every `dt <= cell_max`.
    fn margin32(&self) -> f32 {
        (self.margin * (1.0 + 1e-6)) as f32
    }
}

/// The FPS loop of one item, writing its `out.len()` picks. `parts > 1` splits the steps that visit
/// every token over that many pieces of the token range (run on the pool). `prune` turns the
/// triangle-inequality pruning on (the result is identical either way).
fn sample_item(
    features: &[f32],
    d: usize,
    valid: Option<&[bool]>,
    start: usize,
    lanes: Lanes,
    parts: usize,
    prune: bool,
    out: &mut [i64],
) {
    let n = features.len() / d;
    // Invalid tokens sit at -inf: never picked, never pruned, never updated.
    let mut dist: Vec<f32> = (0..n)
        .map(|t| {
            if valid.is_none_or(|v| v[t]) {
                f32::INFINITY
            } else {
                f32::NEG_INFINITY
            }
        })
        .collect();
    let part = n.div_ceil(parts).max(MIN_PART);
    let k = out.len();
    let mut pr = Pruning {
        margin: 4.0 * (1.0 + 8.0 * (d as f64 + 4.0) * f64::from(f32::EPSILON) / 2.0),
        centre_dist: vec![0.0; if prune { k } else { 0 }],
        cell_max: vec![0.0; if prune { k } else { 0 }],
        owner: vec![0; if prune { n } else { 0 }],
        active: Vec::new(),
        samples: Vec::new(),
        fresh: Vec::new(),
        previous: Vec::new(),
    };
    let mut dense_left = 1; // the first step has nothing to prune with
    let mut far = start;
    for s in 0..k {
        out[s] = far as i64;
        if s + 1 == k {
            break;
        }
        let centre = &features[far * d..(far + 1) * d];
        let (best, at) = if !prune || dense_left > 0 {
            if prune {
                pr.previous.clear();
                pr.previous.extend_from_slice(&dist);
            }
            let r = if part >= n {
                update(features, d, centre, &mut dist, valid, lanes)
            } else {
                dist.par_chunks_mut(part)
                    .zip(features.par_chunks(part * d))
                    .enumerate()
                    .map(|(c, (dst, f))| {
                        let v = valid.map(|v| &v[c * part..c * part + dst.len()]);
                        let (m, i) = update(f, d, centre, dst, v, lanes);
                        (m, if i == usize::MAX { i } else { c * part + i })
                    })
                    .reduce(|| (f32::NEG_INFINITY, usize::MAX), better)
            };
            if prune {
                pr.cell_max[s] = owners_after_dense(&dist, &pr.previous, &mut pr.owner, s as u32);
            }
            r
        } else {
            sparse_step(features, d, out, s, &mut dist, &mut pr, lanes)
        };
        if prune {
            if dense_left > 0 {
                dense_left -= 1;
            } else if pr.active.len() as f64 > DENSE_SHARE * n as f64 {
                dense_left = DENSE_RUN;
            }
            pr.active.clear();
        }
        far = at;
        if best == 0.0 {
            // Every valid token is at distance zero: the pick stays the same from now on.
            out[s + 1..].fill(far as i64);
            break;
        }
    }
}

crate::isa::multiversion!(fn owners_after_dense = owners_after_dense_generic(
    dist: &[f32], previous: &[f32], owner: &mut [u32], step: u32,
) -> f32);

/// After a step that updated every token: the tokens whose `dist` fell now belong to `step`; returns the
/// largest of their new `dist` (0 when none). Branch-free, so it vectorises.
#[inline(always)]
fn owners_after_dense_generic(dist: &[f32], previous: &[f32], owner: &mut [u32], step: u32) -> f32 {
    let mut joined = 0_u32;
    for ((&now, &before), o) in dist.iter().zip(previous).zip(owner.iter_mut()) {
        let fell = now < before;
        *o = if fell { step } else { *o };
        // `now` >= 0 where it fell, so its bits order like its value.
        joined = joined.max(if fell { now.to_bits() } else { 0 });
    }
    f32::from_bits(joined)
}

/// One pruned step for the sample `out[s]`: the tokens the tests of [`Pruning`] cannot rule out get
/// their distance computed; returns the new largest `dist` and its first index.
fn sparse_step(
    features: &[f32],
    d: usize,
    out: &[i64],
    s: usize,
    dist: &mut [f32],
    pr: &mut Pruning,
    lanes: Lanes,
) -> (f32, usize) {
    let c = out[s] as usize;
    let centre = &features[c * d..(c + 1) * d];
    // The new sample's distance to the earlier ones whose tokens the first test cannot all rule out
    // (`cell_max`: an upper bound of the `dist` of the tokens each owns); the others' stays 0, which
    // rules nothing out (torch order; any order would do for the tests).
    let r2 = dist[c];
    let m = pr.margin32();
    pr.samples.clear();
    pr.samples.extend(
        (0..s)
            .filter(|&j| pr.cell_max[j] * m > r2)
            .map(|j| out[j] as u32),
    );
    pr.fresh.resize(pr.samples.len(), 0.0);
    dists(features, d, &pr.samples, centre, &mut pr.fresh, lanes);
    pr.centre_dist[..s].fill(0.0);
    let mut computed = pr.fresh.iter();
    for j in 0..s {
        if pr.cell_max[j] * m > r2 {
            pr.centre_dist[j] = *computed.next().expect("one distance per listed sample");
        }
    }
    prune_pass(r2, s, dist, pr);
    pr.fresh.resize(pr.active.len(), 0.0);
    dists(features, d, &pr.active, centre, &mut pr.fresh, lanes);
    for (&t, &nd) in pr.active.iter().zip(&pr.fresh) {
        let t = t as usize;
        if nd < dist[t] {
            dist[t] = nd;
            pr.owner[t] = s as u32;
            pr.cell_max[s] = pr.cell_max[s].max(nd);
        }
    }
    first_max(dist)
}

crate::isa::multiversion!(fn prune_pass = prune_pass_generic(
    r2: f32, s: usize, dist: &[f32], pr: &mut Pruning,
) -> ());

/// The tests of [`Pruning`] over every token, branch-free, for the sample of step `s` at `dist` `r2`
/// (its distances to the earlier samples in `pr.centre_dist`): the tokens they cannot rule out go to
/// `pr.active`.
#[inline(always)]
fn prune_pass_generic(r2: f32, s: usize, dist: &[f32], pr: &mut Pruning) {
    let m = pr.margin32();
    let cdist = &pr.centre_dist[..s];
    pr.active.resize(dist.len(), 0);
    let mut len = 0;
    for (t, (&dt, &o)) in dist.iter().zip(&pr.owner).enumerate() {
        let need = dt * m;
        // dt <= 0: invalid (-inf) or a sample's duplicate (0): its distance cannot change.
        let skip =
            (dt <= 0.0) | ((dt >= PRUNE_FLOOR) & ((need <= r2) | (need <= cdist[o as usize])));
        pr.active[len] = t as u32;
        len += usize::from(!skip);
    }
    pr.active.truncate(len);
}

crate::isa::multiversion!(fn first_max = first_max_generic(dist: &[f32]) -> (f32, usize));

/// The largest value of `dist` (no NaN, no -0.0) and its first index, as integer maximum and search.
#[inline(always)]
fn first_max_generic(dist: &[f32]) -> (f32, usize) {
    // Non-negative floats and -inf order like their bit patterns read as i32.
    let m = dist
        .iter()
        .map(|x| x.to_bits() as i32)
        .fold(i32::MIN, i32::max);
    let at = dist
        .iter()
        .position(|x| x.to_bits() as i32 == m)
        .unwrap_or(usize::MAX);
    (f32::from_bits(m as u32), at)
}

/// Distances (torch order) from `centre` to the tokens `idx`, into `out`.
fn dists(features: &[f32], d: usize, idx: &[u32], centre: &[f32], out: &mut [f32], lanes: Lanes) {
    #[cfg(target_arch = "x86_64")]
    if lanes == Lanes::Eight
        && (8..CASCADE_FROM * 32).contains(&d)
        && crate::isa::current() >= crate::isa::Level::Avx2
    {
        // SAFETY: `current()` never exceeds what the CPU supports (`supported()`).
        unsafe { avx2::dists_w8(features, d, idx, centre, out) };
        return;
    }
    dists_portable(features, d, idx, centre, out, lanes);
}

crate::isa::multiversion!(fn dists_portable = dists_generic(
    features: &[f32], d: usize, idx: &[u32], centre: &[f32], out: &mut [f32], lanes: Lanes,
) -> ());

#[inline(always)]
fn dists_generic(
    features: &[f32],
    d: usize,
    idx: &[u32],
    centre: &[f32],
    out: &mut [f32],
    lanes: Lanes,
) {
    for (&t, o) in idx.iter().zip(out.iter_mut()) {
        let row = &features[t as usize * d..(t as usize + 1) * d];
        *o = match lanes {
            Lanes::Eight => torch_sq_dists::<8, 1>([row], centre)[0],
            Lanes::Sixteen => torch_sq_dists::<16, 1>([row], centre)[0],
        };
    }
}

/// The larger of two (distance, index) candidates, the lower index on a tie.
fn better(a: (f32, usize), b: (f32, usize)) -> (f32, usize) {
    if b.0 > a.0 || (b.0 == a.0 && b.1 < a.1) {
        b
    } else {
        a
    }
}

/// Update `dist` of the valid tokens with the distance to `centre` and return the largest valid `dist`
/// and its first index (`(-inf, usize::MAX)` when no token here is valid). Torch's 8-lane order for
/// rows of 8 to 511 floats (the policy's case) runs the AVX2 kernel of [`avx2`] when the CPU has it;
/// everything else the portable code (compiled per instruction set), which gives the same bits.
fn update(
    features: &[f32],
    d: usize,
    centre: &[f32],
    dist: &mut [f32],
    valid: Option<&[bool]>,
    lanes: Lanes,
) -> (f32, usize) {
    #[cfg(target_arch = "x86_64")]
    if lanes == Lanes::Eight
        && (8..CASCADE_FROM * 32).contains(&d)
        && crate::isa::current() >= crate::isa::Level::Avx2
    {
        // SAFETY: `current()` never exceeds what the CPU supports (`supported()`).
        return unsafe { avx2::update_w8(features, d, centre, dist, valid) };
    }
    update_portable(features, d, centre, dist, valid, lanes)
}

crate::isa::multiversion!(fn update_portable = update_generic(
    features: &[f32], d: usize, centre: &[f32], dist: &mut [f32], valid: Option<&[bool]>, lanes: Lanes,
) -> (f32, usize));

/// [`update`] in portable code.
#[inline(always)]
fn update_generic(
    features: &[f32],
    d: usize,
    centre: &[f32],
    dist: &mut [f32],
    valid: Option<&[bool]>,
    lanes: Lanes,
) -> (f32, usize) {
    match lanes {
        Lanes::Eight => update_lanes::<8>(features, d, centre, dist, valid),
        Lanes::Sixteen => update_lanes::<16>(features, d, centre, dist, valid),
    }
}

/// Tokens whose distances are computed before `dist` is updated from them.
const TILE: usize = 64;

#[inline(always)]
fn update_lanes<const W: usize>(
    features: &[f32],
    d: usize,
    centre: &[f32],
    dist: &mut [f32],
    valid: Option<&[bool]>,
) -> (f32, usize) {
    let mut best = f32::NEG_INFINITY;
    let mut at = usize::MAX;
    let mut nd = [0.0_f32; TILE];
    for (tile, (cur, f)) in dist
        .chunks_mut(TILE)
        .zip(features.chunks(TILE * d))
        .enumerate()
    {
        let m = cur.len();
        let mut rows = f.chunks_exact(2 * d);
        for (pair, o) in rows.by_ref().zip(nd.chunks_exact_mut(2)) {
            let (r0, r1) = pair.split_at(d);
            let [a, b] = torch_sq_dists::<W, 2>([r0, r1], centre);
            o[0] = a;
            o[1] = b;
        }
        if m % 2 == 1 {
            nd[m - 1] = torch_sq_dists::<W, 1>([rows.remainder()], centre)[0];
        }
        let base = tile * TILE;
        for (j, (c, &x)) in cur.iter_mut().zip(&nd[..m]).enumerate() {
            if valid.is_some_and(|v| !v[base + j]) {
                continue;
            }
            let v = if x < *c { x } else { *c };
            *c = v;
            if v > best {
                best = v;
                at = base + j;
            }
        }
    }
    (best, at)
}

/// ATen's `multi_row_sum` of the squared differences: four accumulator rows of `L` lanes over `size`
/// groups of four consecutive `L`-vectors, with its cascade of four levels (used from
/// [`CASCADE_FROM`] groups on, i.e. rows of 64 vectors or more).
#[inline(always)]
fn multi_row_sum<const L: usize>(row: &[f32], centre: &[f32], size: usize) -> [[f32; L]; 4] {
    const LEVELS: usize = 4;
    let ceil_log2 = if size <= 1 {
        0
    } else {
        usize::BITS - (size - 1).leading_zeros()
    } as usize;
    let power = (ceil_log2 / LEVELS).max(4);
    let step = 1_usize << power;
    let mask = step - 1;
    let mut acc = [[[0.0_f32; L]; 4]; LEVELS];
    let mut i = 0;
    while i + step <= size {
        for _ in 0..step {
            for k in 0..4 {
                add_sq::<L>(
                    &mut acc[0][k],
                    row,
                    vec_at(centre, 4 * i + k),
                    (4 * i + k) * L,
                );
            }
            i += 1;
        }
        for j in 1..LEVELS {
            for k in 0..4 {
                for l in 0..L {
                    acc[j][k][l] += acc[j - 1][k][l];
                    acc[j - 1][k][l] = 0.0;
                }
            }
            if i & (mask << (j * power)) != 0 {
                break;
            }
        }
    }
    while i < size {
        for k in 0..4 {
            add_sq::<L>(
                &mut acc[0][k],
                row,
                vec_at(centre, 4 * i + k),
                (4 * i + k) * L,
            );
        }
        i += 1;
    }
    for j in 1..LEVELS {
        for k in 0..4 {
            for l in 0..L {
                acc[0][k][l] += acc[j][k][l];
            }
        }
    }
    acc[0]
}

/// `sum((row - centre)²)` in `f32` for `T` rows at once (interleaved, for instruction-level
/// parallelism), each in the order of torch's CPU sum for a vector width of `W` floats.
#[inline(always)]
fn torch_sq_dists<const W: usize, const T: usize>(rows: [&[f32]; T], centre: &[f32]) -> [f32; T] {
    let d = centre.len();
    if d < W {
        // Shorter than one vector: ATen's scalar row sum (four accumulators, then the rest).
        return rows.map(|r| scalar_row_sum(&r[..d], centre));
    }
    let vecs = d / W;
    let quads = vecs / 4;
    let mut acc = [[[0.0_f32; W]; 4]; T];
    if quads >= CASCADE_FROM {
        for t in 0..T {
            acc[t] = multi_row_sum::<W>(rows[t], centre, quads);
        }
    } else {
        // The common case (rows under 64 vectors): no cascade, the accumulators in registers.
        for q in 0..quads {
            for k in 0..4 {
                let at = (4 * q + k) * W;
                let c: &[f32; W] = centre[at..at + W].try_into().expect("W floats");
                for t in 0..T {
                    add_sq::<W>(&mut acc[t][k], rows[t], c, at);
                }
            }
        }
    }
    for v in 4 * quads..vecs {
        let c: &[f32; W] = centre[v * W..v * W + W].try_into().expect("W floats");
        for t in 0..T {
            add_sq::<W>(&mut acc[t][0], rows[t], c, v * W);
        }
    }
    let mut total = [0.0_f32; T];
    for t in 0..T {
        for k in 1..4 {
            for l in 0..W {
                acc[t][0][l] += acc[t][k][l];
            }
        }
        for j in vecs * W..d {
            let e = rows[t][j] - centre[j];
            total[t] += e * e;
        }
    }
    for l in 0..W {
        for t in 0..T {
            total[t] += acc[t][0][l];
        }
    }
    total
}

/// Groups of four vectors from which ATen's `multi_row_sum` cascades its accumulators.
const CASCADE_FROM: usize = 16;

/// `acc += (row[at..] - c)²` over `W` floats.
#[inline(always)]
fn add_sq<const W: usize>(acc: &mut [f32; W], row: &[f32], c: &[f32; W], at: usize) {
    let r: &[f32; W] = row[at..at + W].try_into().expect("W floats");
    for l in 0..W {
        let e = r[l] - c[l];
        acc[l] += e * e;
    }
}

/// Vector `v` (of `L` floats) of `x`.
#[inline(always)]
fn vec_at<const L: usize>(x: &[f32], v: usize) -> &[f32; L] {
    x[v * L..v * L + L].try_into().expect("L floats")
}

/// ATen's scalar `row_sum` of the squares: four accumulators over groups of four, the rest into the
/// first, then the four added in order (rows shorter than 64 floats, so no cascade).
#[inline(always)]
fn scalar_row_sum(row: &[f32], centre: &[f32]) -> f32 {
    let d = row.len();
    let quads = d / 4;
    let mut acc = [0.0_f32; 4];
    for q in 0..quads {
        for k in 0..4 {
            let e = row[4 * q + k] - centre[4 * q + k];
            acc[k] += e * e;
        }
    }
    for j in 4 * quads..d {
        let e = row[j] - centre[j];
        acc[0] += e * e;
    }
    ((acc[0] + acc[1]) + acc[2]) + acc[3]
}

/// The AVX2 kernel for torch's 8-lane order and rows of 8 to 511 floats: eight tokens at a time, each
/// summed along its row in 8-float vectors exactly as ATen does, then the eight lane sums transposed so
/// that the final lane-by-lane additions, the `dist` update and the running maximum are vector ops.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::{
        __m256, _mm256_add_ps, _mm256_blendv_epi8, _mm256_blendv_ps, _mm256_castps_si256,
        _mm256_cmp_ps, _mm256_cmpgt_epi32, _mm256_cvtepu8_epi32, _mm256_loadu_ps, _mm256_max_ps,
        _mm256_min_ps, _mm256_mul_ps, _mm256_permute2f128_ps, _mm256_set1_epi32, _mm256_set1_ps,
        _mm256_setzero_ps, _mm256_setzero_si256, _mm256_shuffle_ps, _mm256_storeu_ps,
        _mm256_storeu_si256, _mm256_sub_ps, _mm256_unpackhi_ps, _mm256_unpacklo_ps, _mm_set_epi64x,
        _CMP_GT_OQ,
    };

    use super::{better, update_lanes, CASCADE_FROM};

    /// `out[l]` lane `t` = `a[t]` lane `l`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn transpose8(a: [__m256; 8]) -> [__m256; 8] {
        let t0 = _mm256_unpacklo_ps(a[0], a[1]);
        let t1 = _mm256_unpackhi_ps(a[0], a[1]);
        let t2 = _mm256_unpacklo_ps(a[2], a[3]);
        let t3 = _mm256_unpackhi_ps(a[2], a[3]);
        let t4 = _mm256_unpacklo_ps(a[4], a[5]);
        let t5 = _mm256_unpackhi_ps(a[4], a[5]);
        let t6 = _mm256_unpacklo_ps(a[6], a[7]);
        let t7 = _mm256_unpackhi_ps(a[6], a[7]);
        let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        [
            _mm256_permute2f128_ps::<0x20>(s0, s4),
            _mm256_permute2f128_ps::<0x20>(s1, s5),
            _mm256_permute2f128_ps::<0x20>(s2, s6),
            _mm256_permute2f128_ps::<0x20>(s3, s7),
            _mm256_permute2f128_ps::<0x31>(s0, s4),
            _mm256_permute2f128_ps::<0x31>(s1, s5),
            _mm256_permute2f128_ps::<0x31>(s2, s6),
            _mm256_permute2f128_ps::<0x31>(s3, s7),
        ]
    }

    /// ATen's vector accumulation of `T` rows (`vecs` whole vectors each), interleaved for
    /// instruction-level parallelism: per row, four accumulators round-robin over the first `4·(vecs/4)`
    /// vectors, the rest into the first, then the four added in order.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn row_vectors<const T: usize>(rows: [&[f32]; T], centre: &[f32], vecs: usize) -> [__m256; T] {
        fn four(x: &[f32]) -> [&[f32; 8]; 4] {
            let (a, rest) = x.split_at(8);
            let (b, rest) = rest.split_at(8);
            let (c, e) = rest.split_at(8);
            [a, b, c, e].map(|v| v.try_into().expect("8 floats"))
        }
        let load = |x: &[f32; 8]| {
            // SAFETY: `x` is 8 floats.
            unsafe { _mm256_loadu_ps(x.as_ptr()) }
        };
        let quads = vecs / 4;
        let mut a = [[_mm256_setzero_ps(); 4]; T];
        for q in 0..quads {
            let c = four(&centre[32 * q..32 * q + 32]);
            for t in 0..T {
                let r = four(&rows[t][32 * q..32 * q + 32]);
                for k in 0..4 {
                    let e = _mm256_sub_ps(load(r[k]), load(c[k]));
                    a[t][k] = _mm256_add_ps(a[t][k], _mm256_mul_ps(e, e));
                }
            }
        }
        for v in 4 * quads..vecs {
            let c: &[f32; 8] = centre[8 * v..8 * v + 8].try_into().expect("8 floats");
            for t in 0..T {
                let r: &[f32; 8] = rows[t][8 * v..8 * v + 8].try_into().expect("8 floats");
                let e = _mm256_sub_ps(load(r), load(c));
                a[t][0] = _mm256_add_ps(a[t][0], _mm256_mul_ps(e, e));
            }
        }
        a.map(|a| _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(a[0], a[1]), a[2]), a[3]))
    }

    /// Rows accumulated together.
    const GROUP: usize = 2;

    /// Torch-order squared distances from `centre` of 8 rows (`d` floats each, `vecs = d / 8`), as one
    /// vector: the rows' vector sums, transposed, plus their scalar tails.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn block_dists(rows: [&[f32]; 8], centre: &[f32], vecs: usize) -> __m256 {
        let d = centre.len();
        let mut acc = [_mm256_setzero_ps(); 8];
        for g in 0..8 / GROUP {
            let mut group: [&[f32]; GROUP] = [&[]; GROUP];
            group.copy_from_slice(&rows[GROUP * g..GROUP * (g + 1)]);
            let sums = row_vectors::<GROUP>(group, centre, vecs);
            acc[GROUP * g..GROUP * (g + 1)].copy_from_slice(&sums);
        }
        let mut tail = [0.0_f32; 8];
        if 8 * vecs < d {
            for (t, row) in rows.iter().enumerate() {
                for j in 8 * vecs..d {
                    let e = row[j] - centre[j];
                    tail[t] += e * e;
                }
            }
        }
        let mut tot = unsafe_load(&tail);
        for col in transpose8(acc) {
            tot = _mm256_add_ps(tot, col);
        }
        tot
    }

    /// [`super::dists`] for 8 lanes and `8 <= d < 512`.
    #[target_feature(enable = "avx2")]
    pub(super) fn dists_w8(
        features: &[f32],
        d: usize,
        idx: &[u32],
        centre: &[f32],
        out: &mut [f32],
    ) {
        assert!((8..CASCADE_FROM * 32).contains(&d) && centre.len() == d && out.len() == idx.len());
        let vecs = d / 8;
        let row = |t: u32| &features[t as usize * d..(t as usize + 1) * d];
        let mut groups = idx.chunks_exact(8);
        let mut outs = out.chunks_exact_mut(8);
        for (g, o) in groups.by_ref().zip(outs.by_ref()) {
            let mut rows: [&[f32]; 8] = [&[]; 8];
            for (r, &t) in rows.iter_mut().zip(g) {
                *r = row(t);
            }
            let o: &mut [f32; 8] = o.try_into().expect("8 floats");
            // SAFETY: `o` is 8 floats.
            unsafe { _mm256_storeu_ps(o.as_mut_ptr(), block_dists(rows, centre, vecs)) };
        }
        for (&t, o) in groups.remainder().iter().zip(outs.into_remainder()) {
            *o = super::torch_sq_dists::<8, 1>([row(t)], centre)[0];
        }
    }

    /// [`super::update`] for 8 lanes and `8 <= d < 512`.
    #[target_feature(enable = "avx2")]
    pub(super) fn update_w8(
        features: &[f32],
        d: usize,
        centre: &[f32],
        dist: &mut [f32],
        valid: Option<&[bool]>,
    ) -> (f32, usize) {
        let n = dist.len();
        assert!(
            (8..CASCADE_FROM * 32).contains(&d) && features.len() == n * d && centre.len() == d
        );
        let vecs = d / 8;
        let blocks = n / 8;
        let mut m = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut at = _mm256_setzero_si256();
        for blk in 0..blocks {
            let block = &features[8 * blk * d..8 * (blk + 1) * d];
            let mut rows: [&[f32]; 8] = [&[]; 8];
            for (r, chunk) in rows.iter_mut().zip(block.chunks_exact(d)) {
                *r = chunk;
            }
            let tot = block_dists(rows, centre, vecs);
            let cur_slice: &mut [f32; 8] = (&mut dist[8 * blk..8 * blk + 8]).try_into().expect("8");
            let cur = unsafe_load(cur_slice);
            let lower = _mm256_min_ps(tot, cur);
            let (new, cand) = match valid {
                None => (lower, lower),
                Some(v) => {
                    let mut bytes = [0_u8; 8];
                    for (b, &f) in bytes.iter_mut().zip(&v[8 * blk..8 * blk + 8]) {
                        *b = u8::from(f);
                    }
                    let wide = _mm256_cvtepu8_epi32(_mm_set_epi64x(0, i64::from_le_bytes(bytes)));
                    let mask = std::arch::x86_64::_mm256_castsi256_ps(_mm256_cmpgt_epi32(
                        wide,
                        _mm256_setzero_si256(),
                    ));
                    (
                        _mm256_blendv_ps(cur, lower, mask),
                        _mm256_blendv_ps(_mm256_set1_ps(f32::NEG_INFINITY), lower, mask),
                    )
                }
            };
            // SAFETY: `cur_slice` is 8 floats.
            unsafe { _mm256_storeu_ps(cur_slice.as_mut_ptr(), new) };
            let gt = _mm256_cmp_ps::<_CMP_GT_OQ>(cand, m);
            m = _mm256_max_ps(cand, m);
            at = _mm256_blendv_epi8(at, _mm256_set1_epi32(blk as i32), _mm256_castps_si256(gt));
        }
        let mut mv = [0.0_f32; 8];
        let mut av = [0_i32; 8];
        // SAFETY: both arrays are 8 lanes of 4 bytes.
        unsafe {
            _mm256_storeu_ps(mv.as_mut_ptr(), m);
            _mm256_storeu_si256(av.as_mut_ptr().cast(), at);
        }
        let mut best = (f32::NEG_INFINITY, usize::MAX);
        for l in 0..8 {
            if mv[l] > f32::NEG_INFINITY {
                best = better(best, (mv[l], av[l] as usize * 8 + l));
            }
        }
        let done = 8 * blocks;
        if done < n {
            let (m2, i2) = update_lanes::<8>(
                &features[done * d..],
                d,
                centre,
                &mut dist[done..],
                valid.map(|v| &v[done..]),
            );
            if i2 != usize::MAX {
                best = better(best, (m2, done + i2));
            }
        }
        best
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn unsafe_load(x: &[f32; 8]) -> __m256 {
        // SAFETY: `x` is 8 floats.
        unsafe { _mm256_loadu_ps(x.as_ptr()) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rng(seed: u64) -> impl FnMut() -> f32 {
        let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((state >> 40) as f32) / (1u64 << 24) as f32 - 0.5
        }
    }

    /// The torch loop of `policy/fps.py`, written plainly: `-1` for invalid tokens, argmax over all.
    fn reference(
        f: &[f32],
        n: usize,
        d: usize,
        k: usize,
        valid: &[bool],
        lanes: Lanes,
    ) -> Vec<i64> {
        let mut dist: Vec<f32> = valid
            .iter()
            .map(|&v| if v { f32::INFINITY } else { -1.0 })
            .collect();
        let mut far = valid.iter().position(|&v| v).unwrap();
        let mut out = Vec::new();
        for _ in 0..k {
            out.push(far as i64);
            let c = &f[far * d..(far + 1) * d];
            for t in 0..n {
                let row = &f[t * d..(t + 1) * d];
                let nd = match lanes {
                    Lanes::Eight => torch_sq_dists::<8, 1>([row], c)[0],
                    Lanes::Sixteen => torch_sq_dists::<16, 1>([row], c)[0],
                };
                if valid[t] && nd < dist[t] {
                    dist[t] = nd;
                }
            }
            far = 0;
            for t in 1..n {
                if dist[t] > dist[far] {
                    far = t;
                }
            }
        }
        out
    }

    #[test]
    fn short_rows_sum_in_aten_scalar_order() {
        // d = 7 < 8 lanes: ((((s0 + s4) + s5) + s6) + s1) + s2) + s3 with s_j the squares.
        let row = [1.0e-4_f32, 3.0, 1.0e4, 7.0, 0.1, 2.5e-3, 9.0e3];
        let c = [0.0_f32; 7];
        let s: Vec<f32> = row.iter().map(|x| x * x).collect();
        let want = (((((s[0] + s[4]) + s[5]) + s[6]) + s[1]) + s[2]) + s[3];
        assert_eq!(
            torch_sq_dists::<8, 1>([&row], &c)[0].to_bits(),
            want.to_bits()
        );
    }

    #[test]
    fn vector_rows_sum_in_aten_vector_order() {
        // d = 20 with 8 lanes: two vectors (leftover, into accumulator 0) and 4 scalars.
        let mut next = rng(5);
        let row: Vec<f32> = (0..20).map(|_| next() * 1000.0).collect();
        let c = vec![0.0_f32; 20];
        let s: Vec<f32> = row.iter().map(|x| x * x).collect();
        let mut total = 0.0_f32;
        for j in 16..20 {
            total += s[j];
        }
        for l in 0..8 {
            total += s[l] + s[8 + l];
        }
        assert_eq!(
            torch_sq_dists::<8, 1>([&row], &c)[0].to_bits(),
            total.to_bits()
        );
    }

    #[test]
    fn matches_reference_random_masked_and_tied() {
        for (b, n, d, k, seed) in [
            (1, 1, 1, 1, 1),
            (2, 50, 3, 50, 2),
            (3, 200, 120, 41, 3),
            (1, 600, 120, 150, 4),
            (2, 300, 37, 70, 5),
            (1, 300, 520, 40, 6),
        ] {
            let mut next = rng(seed);
            let mut f: Vec<f32> = (0..b * n * d).map(|_| next()).collect();
            if seed % 2 == 0 {
                // Ties: small integers, many duplicates.
                for x in &mut f {
                    *x = (*x * 6.0).round();
                }
            }
            let valid: Vec<bool> = (0..b * n)
                .map(|i| (i * 7 + seed as usize) % 5 != 0)
                .collect();
            for lanes in [Lanes::Eight, Lanes::Sixteen] {
                for mask in [None, Some(&valid[..])] {
                    let got =
                        farthest_point_sampling_features(&f, Shape { b, n, d }, k, mask, lanes)
                            .unwrap();
                    for i in 0..b {
                        let all = vec![true; n];
                        let v = mask.map_or(&all[..], |m| &m[i * n..(i + 1) * n]);
                        let want = reference(&f[i * n * d..(i + 1) * n * d], n, d, k, v, lanes);
                        assert_eq!(
                            &got[i * k..(i + 1) * k],
                            &want[..],
                            "b={b} n={n} d={d} item {i}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn split_steps_equal_whole_steps() {
        let (n, d, k) = (1100, 24, 200);
        let mut next = rng(9);
        let f: Vec<f32> = (0..n * d).map(|_| (next() * 4.0).round()).collect();
        // The first parts hold no valid token.
        let valid: Vec<bool> = (0..n).map(|i| i >= 600 && i % 3 != 1).collect();
        let mut whole = vec![0; k];
        let mut split = vec![0; k];
        sample_item(&f, d, Some(&valid), 600, Lanes::Eight, 1, false, &mut whole);
        pool::install(|| sample_item(&f, d, Some(&valid), 600, Lanes::Eight, 4, false, &mut split));
        assert_eq!(whole, split);
    }

    /// Clustered tokens (where pruning skips most of them), some duplicated, some masked.
    fn clustered(n: usize, d: usize, clusters: usize, seed: u64) -> (Vec<f32>, Vec<bool>) {
        let mut next = rng(seed);
        let centres: Vec<f32> = (0..clusters * d).map(|_| next() * 20.0).collect();
        let mut f = Vec::with_capacity(n * d);
        for t in 0..n {
            let c = (t * 7 + t / 3) % clusters;
            let spread = if t % 5 == 0 {
                0.0
            } else {
                0.3 + (t % 3) as f32
            };
            for j in 0..d {
                f.push(centres[c * d + j] + spread * next());
            }
        }
        let valid = (0..n).map(|t| t % 11 != 4).collect();
        (f, valid)
    }

    #[test]
    fn pruned_steps_equal_full_steps() {
        for (n, d, k, clusters, seed) in [
            (700, 120, 300, 12, 1),
            (900, 24, 899, 40, 2),
            (500, 5, 200, 9, 3),
            (400, 130, 120, 3, 4),
        ] {
            let (f, valid) = clustered(n, d, clusters, seed);
            let start = valid.iter().position(|&v| v).unwrap();
            for lanes in [Lanes::Eight, Lanes::Sixteen] {
                for mask in [None, Some(&valid[..])] {
                    let s0 = if mask.is_some() { start } else { 0 };
                    let mut full = vec![0; k];
                    let mut pruned = vec![0; k];
                    sample_item(&f, d, mask, s0, lanes, 1, false, &mut full);
                    sample_item(&f, d, mask, s0, lanes, 1, true, &mut pruned);
                    assert_eq!(
                        full,
                        pruned,
                        "n={n} d={d} {lanes:?} masked={}",
                        mask.is_some()
                    );
                }
            }
        }
    }

    #[test]
    fn fewer_valid_tokens_than_samples_repeat_the_first_valid() {
        let f: Vec<f32> = (0..6).map(|i| i as f32).collect(); // 6 tokens, d = 1
        let valid = [false, true, false, true, true, false];
        let got = farthest_point_sampling_features(
            &f,
            Shape { b: 1, n: 6, d: 1 },
            5,
            Some(&valid),
            Lanes::Eight,
        )
        .unwrap();
        assert_eq!(got, vec![1, 4, 3, 1, 1]);
    }

    #[test]
    fn bad_input_is_an_error_naming_it() {
        let f = vec![0.0_f32; 2 * 4 * 3];
        let s = Shape { b: 2, n: 4, d: 3 };
        let err = |r: Result<Vec<i64>>| r.unwrap_err().to_string();
        assert!(err(farthest_point_sampling_features(
            &f[1..],
            s,
            2,
            None,
            Lanes::Eight
        ))
        .contains("features"));
        assert!(err(farthest_point_sampling_features(
            &f,
            s,
            0,
            None,
            Lanes::Eight
        ))
        .contains("k:"));
        assert!(err(farthest_point_sampling_features(
            &f,
            s,
            5,
            None,
            Lanes::Eight
        ))
        .contains("k:"));
        let none = [true, true, true, true, false, false, false, false];
        assert!(err(farthest_point_sampling_features(
            &f,
            s,
            2,
            Some(&none),
            Lanes::Eight
        ))
        .contains("batch item 1: valid"));
        assert!(err(farthest_point_sampling_features(
            &f,
            s,
            2,
            Some(&none[1..]),
            Lanes::Eight
        ))
        .contains("valid:"));
        let mut g = f.clone();
        g[4 * 3 + 2 * 3 + 1] = f32::NAN;
        assert!(err(farthest_point_sampling_features(
            &g,
            s,
            2,
            None,
            Lanes::Eight
        ))
        .contains("batch item 1: features: valid token 2 is not finite"));
        // The same NaN in an invalid token is harmless.
        let skip = [true, true, true, true, true, true, false, true];
        assert!(farthest_point_sampling_features(&g, s, 2, Some(&skip), Lanes::Eight).is_ok());
    }
}
