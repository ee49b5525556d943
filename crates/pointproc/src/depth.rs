//! Depth image → world points: organized maps and compact, cropped clouds, for one or several cameras.
//!
//! Per pixel `(u, v)` with depth `z` (metres) the camera point is `[(u − cx − s·ŷ)/fx · z, ŷ · z, z]`
//! with `ŷ = (v − cy)/fy` (`s` the skew), and the world point is `R · p_cam + t`. Rewritten as
//! `a(u) · z + b(v) · z + t`, with `a(u) = R[:,0] · (u − cx)/fx` cached per column and
//! `b(v) = R[:,1] · ŷ + R[:,2] − R[:,0] · s·ŷ/fx` per row, so each pixel costs three fused terms.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geometry::{Aabb, Intrinsics, Pose, MAX_COORD, MAX_SLOPE};
use crate::pool;

/// Depth samples of one image, row-major.
#[derive(Debug, Clone, Copy)]
pub enum DepthImage<'a> {
    /// Sensor units; metres = value × `depth_scale`; 0 = no reading.
    U16(&'a [u16]),
    /// Metres; NaN or ≤ 0 = no reading.
    F32(&'a [f32]),
}

impl DepthImage<'_> {
    fn len(&self) -> usize {
        match self {
            DepthImage::U16(d) => d.len(),
            DepthImage::F32(d) => d.len(),
        }
    }
}

/// One camera frame: depth, size, intrinsics, camera-to-world pose, depth scale.
#[derive(Debug, Clone, Copy)]
pub struct DepthFrame<'a> {
    pub depth: DepthImage<'a>,
    pub width: usize,
    pub height: usize,
    pub intrinsics: Intrinsics,
    pub pose: Pose,
    /// Metres per depth unit (must be 1.0 for `F32` depth).
    pub depth_scale: f64,
}

/// Validity range and optional workspace box.
#[derive(Debug, Clone, Copy)]
pub struct Filter {
    pub min_depth: f32,
    pub max_depth: f32,
    pub bbox: Option<Aabb>,
}

impl Filter {
    /// Validate: finite `0 <= min_depth < max_depth`.
    pub fn new(min_depth: f64, max_depth: f64, bbox: Option<Aabb>) -> Result<Self> {
        if !(min_depth.is_finite() && max_depth.is_finite())
            || min_depth < 0.0
            || max_depth <= min_depth
        {
            return Err(Error::value(format!(
                "min_depth/max_depth: expected finite 0 <= min_depth < max_depth, got {min_depth}, {max_depth}"
            )));
        }
        if max_depth > MAX_COORD {
            return Err(Error::value(format!(
                "max_depth: expected at most {MAX_COORD:e} m, got {max_depth}"
            )));
        }
        Ok(Filter {
            min_depth: min_depth as f32,
            max_depth: max_depth as f32,
            bbox,
        })
    }
}

impl<'a> DepthFrame<'a> {
    /// Validate sizes, the depth scale, and that the rays of the image are not too oblique for `f32`
    /// (slopes within [`MAX_SLOPE`]: a focal length of, say, 1e-38 px is refused here rather than
    /// turning valid pixels into infinite points).
    pub fn new(
        depth: DepthImage<'a>,
        width: usize,
        height: usize,
        intrinsics: Intrinsics,
        pose: Pose,
        depth_scale: f64,
    ) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::value(format!(
                "depth: expected a non-empty image, got {height}x{width}"
            )));
        }
        if depth.len() != width * height {
            return Err(Error::value(format!(
                "depth: expected {} samples for a {height}x{width} image, got {}",
                width * height,
                depth.len()
            )));
        }
        if !depth_scale.is_finite() || depth_scale <= 0.0 {
            return Err(Error::value(format!(
                "depth_scale: expected a positive finite number, got {depth_scale}"
            )));
        }
        if matches!(depth, DepthImage::F32(_)) && (depth_scale - 1.0).abs() > 1e-12 {
            return Err(Error::value(format!(
                "depth_scale: float32 depth is in metres and needs depth_scale=1.0, got {depth_scale}"
            )));
        }
        let k = intrinsics;
        let reach = |c: f64, n: usize| c.abs().max((n as f64 - 1.0 - c).abs());
        let slope_x = reach(k.cx, width) / k.fx;
        let slope_y = reach(k.cy, height) / k.fy;
        let slope_skew = k.skew.abs() * slope_y / k.fx;
        if !(slope_x <= MAX_SLOPE && slope_y + slope_skew <= MAX_SLOPE) {
            return Err(Error::value(format!(
                "K: the rays of a {height}x{width} image are too oblique (|x/z| up to {slope_x:e}, |y/z| up to \
                 {:e}; at most {MAX_SLOPE:e}): check fx, fy, cx, cy and the skew",
                slope_y + slope_skew
            )));
        }
        Ok(DepthFrame {
            depth,
            width,
            height,
            intrinsics,
            pose,
            depth_scale,
        })
    }
}

/// Per-frame cached rays.
pub(crate) struct Rays {
    /// Column terms `R[:,0]·(u−cx)/fx`, one array per world axis, length `width`.
    pub(crate) ax: Vec<f32>,
    pub(crate) ay: Vec<f32>,
    pub(crate) az: Vec<f32>,
    /// Row terms, length `height`.
    pub(crate) bx: Vec<f32>,
    pub(crate) by: Vec<f32>,
    pub(crate) bz: Vec<f32>,
    pub(crate) t: [f32; 3],
}

impl Rays {
    fn new(f: &DepthFrame<'_>) -> Self {
        Rays::at(
            &f.intrinsics,
            &f.pose,
            (0..f.width).map(|u| u as f64),
            (0..f.height).map(|v| v as f64),
        )
    }

    /// Rays of the pixel columns `us` and rows `vs` (pixel coordinates under `k`).
    pub(crate) fn at(
        k: &Intrinsics,
        pose: &Pose,
        us: impl ExactSizeIterator<Item = f64>,
        vs: impl ExactSizeIterator<Item = f64>,
    ) -> Self {
        let r = pose.r;
        let (mut ax, mut ay, mut az) = (
            Vec::with_capacity(us.len()),
            Vec::with_capacity(us.len()),
            Vec::with_capacity(us.len()),
        );
        for u in us {
            let xn = (u - k.cx) / k.fx;
            ax.push((r[0][0] * xn) as f32);
            ay.push((r[1][0] * xn) as f32);
            az.push((r[2][0] * xn) as f32);
        }
        let (mut bx, mut by, mut bz) = (
            Vec::with_capacity(vs.len()),
            Vec::with_capacity(vs.len()),
            Vec::with_capacity(vs.len()),
        );
        for v in vs {
            let yn = (v - k.cy) / k.fy;
            let sk = -k.skew * yn / k.fx;
            bx.push((r[0][1] * yn + r[0][2] + r[0][0] * sk) as f32);
            by.push((r[1][1] * yn + r[1][2] + r[1][0] * sk) as f32);
            bz.push((r[2][1] * yn + r[2][2] + r[2][0] * sk) as f32);
        }
        let t = [pose.t[0] as f32, pose.t[1] as f32, pose.t[2] as f32];
        Rays {
            ax,
            ay,
            az,
            bx,
            by,
            bz,
            t,
        }
    }
}

/// Metres of a `u16` sample (`di · scale`), NaN for no reading (0) or outside `[lo, hi]`.
#[inline(always)]
pub(crate) fn metres_u16(di: u16, scale: f32, lo: f32, hi: f32) -> f32 {
    let m = f32::from(di) * scale;
    if di != 0 && m >= lo && m <= hi {
        m
    } else {
        f32::NAN
    }
}

/// A `f32` sample in metres, NaN for no reading (NaN or ≤ 0) or outside `[lo, hi]`.
#[inline(always)]
pub(crate) fn metres_f32(m: f32, lo: f32, hi: f32) -> f32 {
    // NaN compares false, so NaN depth is rejected here as well.
    if m > 0.0 && m >= lo && m <= hi {
        m
    } else {
        f32::NAN
    }
}

/// Metres for one row of depth samples (NaN where there is no reading or outside the range).
#[inline(always)]
fn row_depth(frame: &DepthFrame<'_>, v: usize, filter: &Filter, z: &mut [f32]) {
    let w = frame.width;
    let (lo, hi) = (filter.min_depth, filter.max_depth);
    match frame.depth {
        DepthImage::U16(d) => {
            let scale = frame.depth_scale as f32;
            for (zo, &di) in z.iter_mut().zip(&d[v * w..(v + 1) * w]) {
                *zo = metres_u16(di, scale, lo, hi);
            }
        }
        DepthImage::F32(d) => {
            for (zo, &m) in z.iter_mut().zip(&d[v * w..(v + 1) * w]) {
                *zo = metres_f32(m, lo, hi);
            }
        }
    }
}

/// World coordinates for row `v` into `out` (`3·width`, xyz interleaved), NaN where invalid or cropped.
#[inline(always)]
fn row_world(
    frame: &DepthFrame<'_>,
    rays: &Rays,
    v: usize,
    filter: &Filter,
    z: &mut [f32],
    out: &mut [f32],
) {
    row_depth(frame, v, filter, z);
    let (bx, by, bz) = (rays.bx[v], rays.by[v], rays.bz[v]);
    let [tx, ty, tz] = rays.t;
    let iter = out
        .chunks_exact_mut(3)
        .zip(z.iter())
        .zip(rays.ax.iter().zip(rays.ay.iter()).zip(rays.az.iter()));
    match filter.bbox {
        None => {
            for ((o, &zi), ((&axu, &ayu), &azu)) in iter {
                o[0] = (axu + bx) * zi + tx;
                o[1] = (ayu + by) * zi + ty;
                o[2] = (azu + bz) * zi + tz;
            }
        }
        Some(b) => {
            for ((o, &zi), ((&axu, &ayu), &azu)) in iter {
                let x = (axu + bx) * zi + tx;
                let y = (ayu + by) * zi + ty;
                let zz = (azu + bz) * zi + tz;
                let keep = b.contains(x, y, zz);
                o[0] = if keep { x } else { f32::NAN };
                o[1] = if keep { y } else { f32::NAN };
                o[2] = if keep { zz } else { f32::NAN };
            }
        }
    }
}

type Rows = std::ops::Range<usize>;

// Per-ISA copies of the row kernels (AVX-512 / AVX2 / baseline), chosen at run time, so that one
// portable wheel vectorises on every x86-64 CPU.
crate::isa::multiversion!(fn mask_rows = mask_rows_generic(
    frame: &DepthFrame<'_>,
    rays: &Rays,
    filter: &Filter,
    rows: Rows,
) -> (Vec<u64>, usize));
crate::isa::multiversion!(fn world_row = row_world(
    frame: &DepthFrame<'_>,
    rays: &Rays,
    v: usize,
    filter: &Filter,
    z: &mut [f32],
    out: &mut [f32],
) -> ());
crate::isa::multiversion!(fn organized_rows = organized_rows_generic(
    frame: &DepthFrame<'_>,
    rays: &Rays,
    filter: &Filter,
    first_row: usize,
    chunk: &mut [f32],
) -> ());

#[inline(always)]
fn organized_rows_generic(
    frame: &DepthFrame<'_>,
    rays: &Rays,
    filter: &Filter,
    first_row: usize,
    chunk: &mut [f32],
) {
    let mut z = vec![0.0_f32; frame.width];
    for (i, row) in chunk.chunks_exact_mut(3 * frame.width).enumerate() {
        row_world(frame, rays, first_row + i, filter, &mut z, row);
    }
}

/// Organized `(H, W, 3)` world map into `out` (length `3·H·W`), NaN where invalid or outside the box.
pub fn organized(frame: &DepthFrame<'_>, filter: &Filter, out: &mut [f32]) -> Result<()> {
    let (w, h) = (frame.width, frame.height);
    if out.len() != 3 * w * h {
        return Err(Error::value(format!(
            "output: expected {} floats, got {}",
            3 * w * h,
            out.len()
        )));
    }
    let rays = Rays::new(frame);
    let rows_per_chunk = rows_per_chunk(h, w);
    pool::install(|| {
        out.par_chunks_mut(3 * w * rows_per_chunk)
            .enumerate()
            .for_each(|(c, chunk)| organized_rows(frame, &rays, filter, c * rows_per_chunk, chunk));
    });
    Ok(())
}

fn rows_per_chunk(h: usize, w: usize) -> usize {
    // About 16k pixels a task: enough work to amortise scheduling, enough tasks to balance.
    (16_384 / w.max(1)).clamp(1, h.max(1))
}

/// Keep flags of row `v` (valid depth, inside the box), one byte per pixel; `z` receives the depths.
#[inline(always)]
fn row_keep(
    frame: &DepthFrame<'_>,
    rays: &Rays,
    v: usize,
    filter: &Filter,
    z: &mut [f32],
    keep: &mut [u8],
) {
    row_depth(frame, v, filter, z);
    match filter.bbox {
        None => {
            for (k, &zi) in keep.iter_mut().zip(z.iter()) {
                *k = u8::from(!zi.is_nan());
            }
        }
        Some(b) => {
            let (bx, by, bz) = (rays.bx[v], rays.by[v], rays.bz[v]);
            let [tx, ty, tz] = rays.t;
            let iter = keep
                .iter_mut()
                .zip(z.iter())
                .zip(rays.ax.iter().zip(rays.ay.iter()).zip(rays.az.iter()));
            for ((k, &zi), ((&axu, &ayu), &azu)) in iter {
                let x = (axu + bx) * zi + tx;
                let y = (ayu + by) * zi + ty;
                let zz = (azu + bz) * zi + tz;
                *k = u8::from(b.contains(x, y, zz));
            }
        }
    }
}

/// First pass over a chunk of rows: a bit mask of the kept pixels (`ceil(W/64)` words per row) and
/// their count. Vectorised; no coordinates are stored.
#[inline(always)]
fn mask_rows_generic(
    frame: &DepthFrame<'_>,
    rays: &Rays,
    filter: &Filter,
    rows: Rows,
) -> (Vec<u64>, usize) {
    let w = frame.width;
    let words = w.div_ceil(64);
    let mut masks = vec![0_u64; words * rows.len()];
    let mut z = vec![0.0_f32; w];
    let mut keep = vec![0_u8; words * 64];
    let mut count = 0usize;
    for (r, v) in rows.enumerate() {
        row_keep(frame, rays, v, filter, &mut z, &mut keep[..w]);
        for (j, chunk) in keep.chunks_exact(64).enumerate() {
            let mut word = 0_u64;
            for (i, &k) in chunk.iter().enumerate() {
                word |= u64::from(k) << i;
            }
            masks[r * words + j] = word;
            count += word.count_ones() as usize;
        }
    }
    (masks, count)
}

/// Second pass: the world point of every kept pixel, by the same arithmetic as the first pass and the
/// organized map, written into the chunk's exact slice of the output. Each row is computed whole into a
/// scratch row (vectorised, as the organized map is), then its kept pixels are copied out by the mask.
/// Returns the number of points written (the mask's count; panics past the end of `points`/`pixels`).
fn write_rows(
    frame: &DepthFrame<'_>,
    rays: &Rays,
    rows: Rows,
    masks: &[u64],
    points: &mut [MaybeUninit<f32>],
    pixels: &mut [MaybeUninit<i64>],
) -> usize {
    let w = frame.width;
    let words = w.div_ceil(64);
    let unfiltered = Filter {
        min_depth: f32::NEG_INFINITY,
        max_depth: f32::INFINITY,
        bbox: None,
    };
    let mut z = vec![0.0_f32; w];
    let mut row = vec![0.0_f32; 3 * w];
    let mut n = 0usize;
    for (r, v) in rows.enumerate() {
        let row_masks = &masks[r * words..(r + 1) * words];
        if row_masks.iter().all(|&m| m == 0) {
            continue;
        }
        world_row(frame, rays, v, &unfiltered, &mut z, &mut row);
        for (j, &mask) in row_masks.iter().enumerate() {
            let mut word = mask;
            while word != 0 {
                let u = j * 64 + word.trailing_zeros() as usize;
                word &= word - 1;
                for a in 0..3 {
                    points[3 * n + a].write(row[3 * u + a]);
                }
                pixels[n].write((v * w + u) as i64);
                n += 1;
            }
        }
    }
    n
}

/// A compact cloud: `points` (`3·N`, xyz interleaved), `pixels` (flat `v·W + u`), `cameras` (frame index).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Compact {
    pub points: Vec<f32>,
    pub pixels: Vec<i64>,
    pub cameras: Vec<i32>,
}

/// Compact cloud of several frames, merged in frame order then pixel order.
///
/// Two passes over each chunk of rows (count, then write into the chunk's exact slice of the output), so
/// no scratch buffer of the image's size is allocated; recomputing a point is cheaper than storing it.
pub fn compact(frames: &[DepthFrame<'_>], filter: &Filter) -> Compact {
    let rays: Vec<Rays> = frames.iter().map(Rays::new).collect();
    // One task per (frame, chunk of rows).
    let mut tasks: Vec<(usize, std::ops::Range<usize>)> = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let step = rows_per_chunk(f.height, f.width);
        let mut r = 0;
        while r < f.height {
            tasks.push((i, r..(r + step).min(f.height)));
            r += step;
        }
    }
    pool::install(|| {
        let masks: Vec<(Vec<u64>, usize)> = tasks
            .par_iter()
            .map(|(i, rows)| mask_rows(&frames[*i], &rays[*i], filter, rows.clone()))
            .collect();
        let total: usize = masks.iter().map(|m| m.1).sum();
        // The outputs are written once each, element by element, so they are not zeroed first.
        let mut points: Vec<f32> = Vec::with_capacity(3 * total);
        let mut pixels: Vec<i64> = Vec::with_capacity(total);
        let mut cameras: Vec<i32> = Vec::with_capacity(total);
        let mut p_rest = &mut points.spare_capacity_mut()[..3 * total];
        let mut i_rest = &mut pixels.spare_capacity_mut()[..total];
        let mut c_rest = &mut cameras.spare_capacity_mut()[..total];
        let mut jobs = Vec::with_capacity(tasks.len());
        for ((mask, count), (cam, rows)) in masks.iter().zip(&tasks) {
            let count = *count;
            let (p, pr) = std::mem::take(&mut p_rest).split_at_mut(3 * count);
            let (ix, ir) = std::mem::take(&mut i_rest).split_at_mut(count);
            let (c, cr) = std::mem::take(&mut c_rest).split_at_mut(count);
            p_rest = pr;
            i_rest = ir;
            c_rest = cr;
            jobs.push((*cam, rows.clone(), mask, p, ix, c));
        }
        jobs.into_par_iter()
            .for_each(|(cam, rows, mask, p, ix, c)| {
                let written = write_rows(&frames[cam], &rays[cam], rows, mask, p, ix);
                assert_eq!(written, c.len(), "mask count and written points disagree");
                for v in c.iter_mut() {
                    v.write(cam as i32);
                }
            });
        // SAFETY: the slices handed to the jobs tile the first `3·total` / `total` elements exactly, and each
        // job wrote every element of its slices (the assert above: as many points as its mask count).
        unsafe {
            points.set_len(3 * total);
            pixels.set_len(total);
            cameras.set_len(total);
        }
        Compact {
            points,
            pixels,
            cameras,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics::from_matrix(&[500.0, 0.0, 3.5, 0.0, 500.0, 2.5, 0.0, 0.0, 1.0]).unwrap()
    }

    #[test]
    fn identity_pose_gives_camera_points() {
        let depth: Vec<u16> = (0..48).map(|i| if i == 5 { 0 } else { 1000 + i }).collect();
        let f =
            DepthFrame::new(DepthImage::U16(&depth), 8, 6, k(), Pose::identity(), 0.001).unwrap();
        let filt = Filter::new(0.0, 10.0, None).unwrap();
        let mut out = vec![0.0; 3 * 48];
        organized(&f, &filt, &mut out).unwrap();
        for v in 0..6 {
            for u in 0..8 {
                let i = v * 8 + u;
                let p = &out[3 * i..3 * i + 3];
                if i == 5 {
                    assert!(p.iter().all(|x| x.is_nan()));
                    continue;
                }
                let z = f64::from(depth[i]) * 0.001;
                let want = [
                    (u as f64 - 3.5) / 500.0 * z,
                    (v as f64 - 2.5) / 500.0 * z,
                    z,
                ];
                for a in 0..3 {
                    assert!(
                        (f64::from(p[a]) - want[a]).abs() < 1e-6,
                        "pixel {i} axis {a}"
                    );
                }
            }
        }
        let c = compact(&[f], &filt);
        assert_eq!(c.pixels.len(), 47);
        assert!(!c.pixels.contains(&5));
        assert_eq!(&c.points[..3], &out[..3]);
    }

    #[test]
    fn box_and_range_filter() {
        let depth = vec![0.5_f32, 1.0, 2.0, f32::NAN, -1.0, 0.0];
        let f = DepthFrame::new(DepthImage::F32(&depth), 6, 1, k(), Pose::identity(), 1.0).unwrap();
        let filt = Filter::new(
            0.6,
            3.0,
            Some(Aabb::new([-10.0; 3], [10.0, 10.0, 1.5]).unwrap()),
        )
        .unwrap();
        let c = compact(&[f], &filt);
        assert_eq!(c.pixels, vec![1]);
    }

    #[test]
    fn rejects_bad_sizes() {
        let depth = vec![1_u16; 10];
        assert!(
            DepthFrame::new(DepthImage::U16(&depth), 4, 3, k(), Pose::identity(), 0.001).is_err()
        );
        assert!(
            DepthFrame::new(DepthImage::U16(&depth), 5, 2, k(), Pose::identity(), 0.0).is_err()
        );
        let dz = vec![1.0_f32; 10];
        assert!(DepthFrame::new(DepthImage::F32(&dz), 5, 2, k(), Pose::identity(), 0.001).is_err());
        assert!(Filter::new(1.0, 0.5, None).is_err());
    }

    #[test]
    fn refuses_what_would_overflow_f32() {
        // A focal length of 1e-38 px makes every ray infinite in f32: refused, with the reason.
        let tiny =
            Intrinsics::from_matrix(&[1e-38, 0.0, 3.5, 0.0, 500.0, 2.5, 0.0, 0.0, 1.0]).unwrap();
        let depth = vec![1000_u16; 10];
        let err = DepthFrame::new(DepthImage::U16(&depth), 5, 2, tiny, Pose::identity(), 0.001)
            .unwrap_err()
            .to_string();
        assert!(err.contains("too oblique"), "{err}");
        let skewed =
            Intrinsics::from_matrix(&[500.0, 1e300, 3.5, 0.0, 500.0, 2.5, 0.0, 0.0, 1.0]).unwrap();
        assert!(DepthFrame::new(
            DepthImage::U16(&depth),
            5,
            2,
            skewed,
            Pose::identity(),
            0.001
        )
        .is_err());
        // Depths and translations beyond 1e12 m.
        assert!(Filter::new(0.0, 1e13, None).is_err());
        let mut far = [
            1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        far[3] = -2e12;
        assert!(Pose::from_matrix(&far)
            .unwrap_err()
            .to_string()
            .contains("translation"));
        // At the limits every valid pixel is still a finite point.
        far[3] = -1e12;
        let wide =
            Intrinsics::from_matrix(&[1e-12, 0.0, 3.5, 0.0, 1e-12, 2.5, 0.0, 0.0, 1.0]).unwrap();
        let frame = DepthFrame::new(
            DepthImage::U16(&depth),
            5,
            2,
            wide,
            Pose::from_matrix(&far).unwrap(),
            1e3,
        )
        .unwrap();
        let filter = Filter::new(0.0, 1e12, None).unwrap();
        let cloud = compact(&[frame], &filter);
        assert_eq!(cloud.pixels.len(), 10);
        assert!(cloud.points.iter().all(|v| v.is_finite()));
    }
}
