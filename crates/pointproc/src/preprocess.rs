//! Camera frames → the model's inputs, for one or several cameras in one pass.
//!
//! Per camera: fit the frame to the model's `H × W` (a centred crop with the intrinsics following the
//! crop, or a nearest resize by torch's `mode="nearest"` rule), back-project its depth to an organized
//! world map (or take stored world points), optionally map the points into the workspace cube
//! `[-1, 1]³`, and write RGB as float CHW in `[0, 1]`. Each output pixel is computed once, from its
//! source pixel, with the same arithmetic as [`crate::depth::organized`] on the fitted frame, so the
//! result equals "crop/resize, then back-project, then transpose" exactly.
//!
//! Outputs are `(N, 3, H, W)` f32, NaN where the depth is invalid or out of range.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::depth::{metres_f32, metres_u16, DepthFrame, DepthImage, Rays};
use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, MAX_COORD};
use crate::pool;

/// How a frame of another size becomes the model's `H × W`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fit {
    /// The centred `H × W` window (top-left `((h − H) / 2, (w − W) / 2)`); the frame must be at least as
    /// large.
    Crop,
    /// Nearest neighbour: output pixel `i` takes source `min(floor(i · in / out), in − 1)`.
    Resize,
}

impl Fit {
    /// Parse `"crop"` or `"resize"`.
    pub fn from_name(name: &str) -> Result<Fit> {
        match name {
            "crop" => Ok(Fit::Crop),
            "resize" => Ok(Fit::Resize),
            _ => Err(Error::value(format!(
                "fit: expected 'crop' or 'resize', got {name:?}"
            ))),
        }
    }
}

/// Where a camera's world points come from.
#[derive(Debug, Clone, Copy)]
pub enum Geometry<'a> {
    /// A depth image with its intrinsics and pose (the frame's size is the depth image's).
    Depth(DepthFrame<'a>),
    /// Stored `(h, w, 3)` world points, metres, row-major.
    Points(&'a [f32]),
}

/// One camera's frame.
#[derive(Debug, Clone, Copy)]
pub struct CameraFrame<'a> {
    /// `(h, w, 3)` RGB, row-major.
    pub rgb: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub geometry: Geometry<'a>,
}

impl<'a> CameraFrame<'a> {
    /// Validate the sizes: RGB and depth (or points) of the same `h × w`.
    pub fn new(rgb: &'a [u8], width: usize, height: usize, geometry: Geometry<'a>) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::value(format!(
                "rgb: expected a non-empty image, got {height}x{width}"
            )));
        }
        if rgb.len() != 3 * width * height {
            return Err(Error::value(format!(
                "rgb: expected {} bytes for a {height}x{width}x3 image, got {}",
                3 * width * height,
                rgb.len()
            )));
        }
        match geometry {
            Geometry::Depth(d) => {
                if (d.height, d.width) != (height, width) {
                    return Err(Error::value(format!(
                        "depth: {}x{} differs from the RGB image's {height}x{width}",
                        d.height, d.width
                    )));
                }
            }
            Geometry::Points(p) => {
                if p.len() != 3 * width * height {
                    return Err(Error::value(format!(
                        "points: expected {} floats for a {height}x{width}x3 map, got {}",
                        3 * width * height,
                        p.len()
                    )));
                }
            }
        }
        Ok(CameraFrame {
            rgb,
            width,
            height,
            geometry,
        })
    }
}

/// The workspace box that maps to `[-1, 1]³`: `(p − lo) / (hi − lo) · 2 − 1` per axis, in f32.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    lo: [f32; 3],
    span: [f32; 3],
}

impl Workspace {
    /// Validate: finite `lo < hi` on every axis, within ±[`MAX_COORD`].
    pub fn new(lo: [f32; 3], hi: [f32; 3]) -> Result<Self> {
        let ok = (0..3).all(|i| {
            lo[i].is_finite()
                && hi[i].is_finite()
                && lo[i] < hi[i]
                && f64::from(lo[i].abs().max(hi[i].abs())) <= MAX_COORD
        });
        if !ok {
            return Err(Error::value(format!(
                "workspace: expected finite 3-vectors lo < hi, got lo={lo:?} hi={hi:?}"
            )));
        }
        Ok(Workspace {
            lo,
            span: [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]],
        })
    }
}

/// The model's input size, fit, depth range and optional workspace normalisation.
#[derive(Debug, Clone, Copy)]
pub struct Preprocess {
    pub height: usize,
    pub width: usize,
    pub fit: Fit,
    pub min_depth: f32,
    pub max_depth: f32,
    pub workspace: Option<Workspace>,
}

impl Preprocess {
    /// Validate: positive size, finite `0 <= min_depth < max_depth <= MAX_COORD`.
    pub fn new(
        height: usize,
        width: usize,
        fit: Fit,
        min_depth: f64,
        max_depth: f64,
        workspace: Option<Workspace>,
    ) -> Result<Self> {
        if height == 0 || width == 0 {
            return Err(Error::value(format!(
                "image_size: expected positive (H, W), got ({height}, {width})"
            )));
        }
        let range = crate::depth::Filter::new(min_depth, max_depth, None)?;
        Ok(Preprocess {
            height,
            width,
            fit,
            min_depth: range.min_depth,
            max_depth: range.max_depth,
            workspace,
        })
    }
}

/// Nearest-resize source index of each of `size_out` output pixels over `size_in` source pixels
/// (`floor(i · (in / out))` in f64, clamped to `in − 1`: torch's and `observation.nearest_index`'s rule).
#[must_use]
pub fn nearest_index(size_in: usize, size_out: usize) -> Vec<usize> {
    let step = size_in as f64 / size_out as f64;
    (0..size_out)
        .map(|i| ((i as f64 * step).floor() as usize).min(size_in - 1))
        .collect()
}

/// Per camera: the source row and column of every output pixel, and the rays of the fitted frame.
struct Plan {
    rows: Vec<usize>,
    cols: Vec<usize>,
    /// `Some(c0)` when the columns are `c0, c0 + 1, ...` (a crop): rows are then read as slices.
    first_col: Option<usize>,
    rays: Option<Rays>,
}

fn plan(i: usize, cam: &CameraFrame<'_>, p: &Preprocess) -> Result<Plan> {
    let (h, w) = (cam.height, cam.width);
    let (oh, ow) = (p.height, p.width);
    let cropped = p.fit == Fit::Crop || (h, w) == (oh, ow);
    if cropped {
        if h < oh || w < ow {
            return Err(Error::value(format!(
                "frames[{i}]: frame {h}x{w} is smaller than the model's {oh}x{ow}"
            )));
        }
        let (r0, c0) = ((h - oh) / 2, (w - ow) / 2);
        // The crop's intrinsics (cx − c0, cy − r0) at the crop's own pixel coordinates, as
        // `crop_frame` then `depth_to_points` computes them.
        let rays = match cam.geometry {
            Geometry::Depth(d) => {
                let k = Intrinsics {
                    cx: d.intrinsics.cx - c0 as f64,
                    cy: d.intrinsics.cy - r0 as f64,
                    ..d.intrinsics
                };
                Some(Rays::at(
                    &k,
                    &d.pose,
                    (0..ow).map(|u| u as f64),
                    (0..oh).map(|v| v as f64),
                ))
            }
            Geometry::Points(_) => None,
        };
        return Ok(Plan {
            rows: (r0..r0 + oh).collect(),
            cols: (c0..c0 + ow).collect(),
            first_col: Some(c0),
            rays,
        });
    }
    // Resize: the full frame's rays at the source pixels (back-project, then pick the nearest pixel).
    let rows = nearest_index(h, oh);
    let cols = nearest_index(w, ow);
    let rays = match cam.geometry {
        Geometry::Depth(d) => Some(Rays::at(
            &d.intrinsics,
            &d.pose,
            cols.iter().map(|&u| u as f64),
            rows.iter().map(|&v| v as f64),
        )),
        Geometry::Points(_) => None,
    };
    Ok(Plan {
        rows,
        cols,
        first_col: None,
        rays,
    })
}

/// One task's output: rows `first_row..` of the six planes (R, G, B and X, Y, Z) of one camera. Every
/// element is written once (the outputs need not be initialised).
struct Rows<'o> {
    cam: usize,
    first_row: usize,
    rgb: [&'o mut [MaybeUninit<f32>]; 3],
    xyz: [&'o mut [MaybeUninit<f32>]; 3],
}

fn write_row(dst: &mut [MaybeUninit<f32>], src: &[f32]) {
    for (d, &v) in dst.iter_mut().zip(src) {
        d.write(v);
    }
}

/// Rows of output per task: about 16k pixels (as the depth kernels).
fn rows_per_task(h: usize, w: usize) -> usize {
    (16_384 / w.max(1)).clamp(1, h.max(1))
}

crate::isa::multiversion!(fn fill_rows = fill_rows_generic(
    cam: &CameraFrame<'_>,
    plan: &Plan,
    p: &Preprocess,
    out: &mut Rows<'_>,
) -> ());

#[inline(always)]
fn fill_rows_generic(cam: &CameraFrame<'_>, plan: &Plan, p: &Preprocess, out: &mut Rows<'_>) {
    let ow = p.width;
    let w = cam.width;
    let inv255 = (1.0_f64 / 255.0) as f32;
    // One output row of each plane, computed here (in cache) and then written out.
    let mut z = vec![0.0_f32; ow];
    let mut scratch = vec![0.0_f32; 6 * ow];
    let n_rows = out.rgb[0].len() / ow;
    for i in 0..n_rows {
        let r = out.first_row + i;
        let src_row = plan.rows[r] * w;
        let (rgb_rows, xyz_rows) = scratch.split_at_mut(3 * ow);
        // RGB: u8 → f32 × (1/255), channel planes.
        {
            let (o0, rest) = rgb_rows.split_at_mut(ow);
            let (o1, o2) = rest.split_at_mut(ow);
            if let Some(c0) = plan.first_col {
                let px = &cam.rgb[3 * (src_row + c0)..3 * (src_row + c0 + ow)];
                let planes = o0.iter_mut().zip(o1.iter_mut()).zip(o2.iter_mut());
                for (((a, b), c), q) in planes.zip(px.chunks_exact(3)) {
                    *a = f32::from(q[0]) * inv255;
                    *b = f32::from(q[1]) * inv255;
                    *c = f32::from(q[2]) * inv255;
                }
            } else {
                for (c, &sc) in plan.cols.iter().enumerate() {
                    let s = 3 * (src_row + sc);
                    o0[c] = f32::from(cam.rgb[s]) * inv255;
                    o1[c] = f32::from(cam.rgb[s + 1]) * inv255;
                    o2[c] = f32::from(cam.rgb[s + 2]) * inv255;
                }
            }
        }
        {
            let (ox, rest) = xyz_rows.split_at_mut(ow);
            let (oy, oz) = rest.split_at_mut(ow);
            match (cam.geometry, plan.rays.as_ref()) {
                (Geometry::Depth(d), Some(rays)) => {
                    let (lo, hi) = (p.min_depth, p.max_depth);
                    match d.depth {
                        DepthImage::U16(dd) => {
                            let scale = d.depth_scale as f32;
                            if let Some(c0) = plan.first_col {
                                let src = &dd[src_row + c0..src_row + c0 + ow];
                                for (zc, &di) in z.iter_mut().zip(src) {
                                    *zc = metres_u16(di, scale, lo, hi);
                                }
                            } else {
                                for (zc, &sc) in z.iter_mut().zip(&plan.cols) {
                                    *zc = metres_u16(dd[src_row + sc], scale, lo, hi);
                                }
                            }
                        }
                        DepthImage::F32(dd) => {
                            if let Some(c0) = plan.first_col {
                                let src = &dd[src_row + c0..src_row + c0 + ow];
                                for (zc, &m) in z.iter_mut().zip(src) {
                                    *zc = metres_f32(m, lo, hi);
                                }
                            } else {
                                for (zc, &sc) in z.iter_mut().zip(&plan.cols) {
                                    *zc = metres_f32(dd[src_row + sc], lo, hi);
                                }
                            }
                        }
                    }
                    let (bx, by, bz) = (rays.bx[r], rays.by[r], rays.bz[r]);
                    let [tx, ty, tz] = rays.t;
                    let (ax, ay, az) = (&rays.ax[..ow], &rays.ay[..ow], &rays.az[..ow]);
                    let (ox, oy, oz, z) = (&mut ox[..ow], &mut oy[..ow], &mut oz[..ow], &z[..ow]);
                    for c in 0..ow {
                        let zi = z[c];
                        ox[c] = (ax[c] + bx) * zi + tx;
                        oy[c] = (ay[c] + by) * zi + ty;
                        oz[c] = (az[c] + bz) * zi + tz;
                    }
                }
                (Geometry::Points(pts), _) => {
                    for (c, &sc) in plan.cols.iter().enumerate() {
                        let s = 3 * (src_row + sc);
                        ox[c] = pts[s];
                        oy[c] = pts[s + 1];
                        oz[c] = pts[s + 2];
                    }
                }
                (Geometry::Depth(_), None) => unreachable!("a depth camera always has rays"),
            }
        }
        if let Some(ws) = p.workspace {
            for (a, o) in xyz_rows.chunks_exact_mut(ow).enumerate() {
                let (l, s) = (ws.lo[a], ws.span[a]);
                for v in o.iter_mut() {
                    *v = (*v - l) / s * 2.0 - 1.0;
                }
            }
        }
        let span = i * ow..(i + 1) * ow;
        for (k, row) in scratch.chunks_exact(ow).enumerate() {
            let dst = if k < 3 {
                &mut out.rgb[k]
            } else {
                &mut out.xyz[k - 3]
            };
            write_row(&mut dst[span.clone()], row);
        }
    }
}

/// Split one camera's `(3, H, W)` block into its three planes, each into chunks of `step` floats.
fn plane_chunks(
    block: &mut [MaybeUninit<f32>],
    plane: usize,
    step: usize,
) -> [Vec<&mut [MaybeUninit<f32>]>; 3] {
    let (a, rest) = block.split_at_mut(plane);
    let (b, c) = rest.split_at_mut(plane);
    [
        a.chunks_mut(step).collect(),
        b.chunks_mut(step).collect(),
        c.chunks_mut(step).collect(),
    ]
}

/// The model's inputs of `cameras` into `rgb_out` and `xyz_out`, each `N · 3 · H · W` floats
/// (`(N, 3, H, W)`, camera-major). Cameras and row blocks run in parallel on the crate's pool.
pub fn preprocess(
    cameras: &[CameraFrame<'_>],
    p: &Preprocess,
    rgb_out: &mut [f32],
    xyz_out: &mut [f32],
) -> Result<()> {
    // SAFETY: `MaybeUninit<f32>` has the layout of `f32`, and only initialised values are written.
    let as_uninit = |s: &mut [f32]| unsafe {
        std::slice::from_raw_parts_mut(s.as_mut_ptr().cast::<MaybeUninit<f32>>(), s.len())
    };
    preprocess_into(cameras, p, as_uninit(rgb_out), as_uninit(xyz_out))
}

/// [`preprocess`] into new vectors (not zeroed first: every element is written once).
pub fn preprocess_vec(cameras: &[CameraFrame<'_>], p: &Preprocess) -> Result<(Vec<f32>, Vec<f32>)> {
    let len = cameras.len() * 3 * p.height * p.width;
    let mut rgb: Vec<f32> = Vec::with_capacity(len);
    let mut xyz: Vec<f32> = Vec::with_capacity(len);
    preprocess_into(
        cameras,
        p,
        &mut rgb.spare_capacity_mut()[..len],
        &mut xyz.spare_capacity_mut()[..len],
    )?;
    // SAFETY: `preprocess_into` returned Ok, so its tasks, which tile both outputs exactly, wrote every
    // one of the `len` elements.
    unsafe {
        rgb.set_len(len);
        xyz.set_len(len);
    }
    Ok((rgb, xyz))
}

fn preprocess_into(
    cameras: &[CameraFrame<'_>],
    p: &Preprocess,
    rgb_out: &mut [MaybeUninit<f32>],
    xyz_out: &mut [MaybeUninit<f32>],
) -> Result<()> {
    let (oh, ow) = (p.height, p.width);
    let plane = oh * ow;
    let want = cameras.len() * 3 * plane;
    if cameras.is_empty() {
        return Err(Error::value("frames: expected at least one camera"));
    }
    if rgb_out.len() != want || xyz_out.len() != want {
        return Err(Error::value(format!(
            "output: expected {want} floats each, got {} and {}",
            rgb_out.len(),
            xyz_out.len()
        )));
    }
    let plans = cameras
        .iter()
        .enumerate()
        .map(|(i, c)| plan(i, c, p))
        .collect::<Result<Vec<_>>>()?;
    let step_rows = rows_per_task(oh, ow);
    let mut tasks: Vec<Rows<'_>> = Vec::new();
    for (cam, (rgb_block, xyz_block)) in rgb_out
        .chunks_exact_mut(3 * plane)
        .zip(xyz_out.chunks_exact_mut(3 * plane))
        .enumerate()
    {
        let [r0, r1, r2] = plane_chunks(rgb_block, plane, step_rows * ow);
        let [x0, x1, x2] = plane_chunks(xyz_block, plane, step_rows * ow);
        let chunks = r0
            .into_iter()
            .zip(r1)
            .zip(r2)
            .zip(x0.into_iter().zip(x1).zip(x2));
        for (k, (((a, b), c), ((x, y), z))) in chunks.enumerate() {
            tasks.push(Rows {
                cam,
                first_row: k * step_rows,
                rgb: [a, b, c],
                xyz: [x, y, z],
            });
        }
    }
    pool::install(|| {
        tasks
            .into_par_iter()
            .for_each(|mut t| fill_rows(&cameras[t.cam], &plans[t.cam], p, &mut t));
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::{organized, Filter};
    use crate::geometry::Pose;

    fn k(cx: f64, cy: f64) -> Intrinsics {
        Intrinsics::from_matrix(&[300.0, 0.0, cx, 0.0, 310.0, cy, 0.0, 0.0, 1.0]).unwrap()
    }

    fn pose() -> Pose {
        // A rotation about z by 90° and a translation.
        Pose::from_matrix(&[
            0.0, -1.0, 0.0, 0.1, 1.0, 0.0, 0.0, -0.2, 0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 1.0,
        ])
        .unwrap()
    }

    fn rgb_of(w: usize, h: usize) -> Vec<u8> {
        (0..3 * w * h).map(|i| (i * 7 % 256) as u8).collect()
    }

    #[test]
    fn nearest_index_follows_torch() {
        assert_eq!(nearest_index(4, 2), vec![0, 2]);
        assert_eq!(nearest_index(3, 5), vec![0, 0, 1, 1, 2]);
        assert_eq!(nearest_index(5, 5), vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn crop_equals_crop_then_organized() {
        let (w, h, ow, oh) = (9, 7, 4, 3);
        let depth: Vec<u16> = (0..w * h)
            .map(|i| if i % 5 == 0 { 0 } else { 500 + 11 * i as u16 })
            .collect();
        let rgb = rgb_of(w, h);
        let kf = k(4.2, 3.1);
        let f = DepthFrame::new(DepthImage::U16(&depth), w, h, kf, pose(), 0.001).unwrap();
        let cam = CameraFrame::new(&rgb, w, h, Geometry::Depth(f)).unwrap();
        let p = Preprocess::new(oh, ow, Fit::Crop, 0.1, 0.9, None).unwrap();
        let mut rgb_o = vec![0.0; 3 * ow * oh];
        let mut xyz_o = vec![0.0; 3 * ow * oh];
        preprocess(&[cam], &p, &mut rgb_o, &mut xyz_o).unwrap();
        // Reference: crop the depth, shift the principal point, organized map, transpose.
        let (r0, c0) = ((h - oh) / 2, (w - ow) / 2);
        let crop: Vec<u16> = (0..oh)
            .flat_map(|r| depth[(r0 + r) * w + c0..(r0 + r) * w + c0 + ow].to_vec())
            .collect();
        let kc = k(4.2 - c0 as f64, 3.1 - r0 as f64);
        let fc = DepthFrame::new(DepthImage::U16(&crop), ow, oh, kc, pose(), 0.001).unwrap();
        let mut want = vec![0.0; 3 * ow * oh];
        organized(&fc, &Filter::new(0.1, 0.9, None).unwrap(), &mut want).unwrap();
        for r in 0..oh {
            for c in 0..ow {
                for a in 0..3 {
                    let got = xyz_o[a * ow * oh + r * ow + c];
                    let exp = want[3 * (r * ow + c) + a];
                    assert!(
                        got.to_bits() == exp.to_bits(),
                        "({r}, {c}) axis {a}: {got} vs {exp}"
                    );
                    let s = 3 * ((r0 + r) * w + c0 + c) + a;
                    // numpy's rule: u8 → f32, times float32(1/255).
                    let want_rgb = f32::from(rgb[s]) * ((1.0_f64 / 255.0) as f32);
                    assert_eq!(rgb_o[a * ow * oh + r * ow + c], want_rgb);
                }
            }
        }
        assert!(xyz_o.iter().any(|v| v.is_nan()) && xyz_o.iter().any(|v| v.is_finite()));
    }

    #[test]
    fn resize_and_points_and_workspace() {
        let (w, h, ow, oh) = (5, 3, 8, 6);
        let pts: Vec<f32> = (0..3 * w * h).map(|i| i as f32 * 0.01).collect();
        let rgb = rgb_of(w, h);
        let cam = CameraFrame::new(&rgb, w, h, Geometry::Points(&pts)).unwrap();
        let ws = Workspace::new([0.0, -1.0, 0.0], [1.0, 1.0, 2.0]).unwrap();
        let p = Preprocess::new(oh, ow, Fit::Resize, 0.0, 10.0, Some(ws)).unwrap();
        let mut rgb_o = vec![0.0; 2 * 3 * ow * oh];
        let mut xyz_o = vec![0.0; 2 * 3 * ow * oh];
        preprocess(&[cam, cam], &p, &mut rgb_o, &mut xyz_o).unwrap();
        let (rows, cols) = (nearest_index(h, oh), nearest_index(w, ow));
        for r in 0..oh {
            for c in 0..ow {
                for a in 0..3 {
                    let v = pts[3 * (rows[r] * w + cols[c]) + a];
                    let (lo, hi) = ([0.0_f32, -1.0, 0.0][a], [1.0_f32, 1.0, 2.0][a]);
                    let want = (v - lo) / (hi - lo) * 2.0 - 1.0;
                    for cam in 0..2 {
                        assert_eq!(xyz_o[(cam * 3 + a) * ow * oh + r * ow + c], want);
                    }
                }
            }
        }
    }

    #[test]
    fn refusals() {
        let rgb = rgb_of(4, 4);
        let depth = vec![1000_u16; 16];
        let f = DepthFrame::new(DepthImage::U16(&depth), 4, 4, k(2.0, 2.0), pose(), 0.001).unwrap();
        assert!(CameraFrame::new(&rgb[..30], 4, 4, Geometry::Depth(f)).is_err());
        assert!(CameraFrame::new(&rgb, 2, 8, Geometry::Depth(f)).is_err());
        let cam = CameraFrame::new(&rgb, 4, 4, Geometry::Depth(f)).unwrap();
        let p = Preprocess::new(5, 5, Fit::Crop, 0.0, 10.0, None).unwrap();
        let mut a = vec![0.0; 75];
        let mut b = vec![0.0; 75];
        let err = preprocess(&[cam], &p, &mut a, &mut b)
            .unwrap_err()
            .to_string();
        assert!(err.contains("smaller than the model's 5x5"), "{err}");
        assert!(Workspace::new([0.0; 3], [1.0, 0.0, 1.0]).is_err());
        assert!(Workspace::new([f32::NAN; 3], [1.0; 3]).is_err());
        assert!(Fit::from_name("stretch").is_err());
        assert!(Preprocess::new(0, 5, Fit::Crop, 0.0, 1.0, None).is_err());
        assert!(preprocess(&[], &p, &mut [], &mut []).is_err());
    }
}
