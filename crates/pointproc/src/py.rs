//! The Python binding (feature `python`): argument conversion, shape checks, GIL release. No kernels here.

use numpy::ndarray::{Array2, Array3, Array4};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArray4, PyReadonlyArray1, PyReadonlyArray2,
    PyReadonlyArray3, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use crate::depth::{self, DepthFrame, DepthImage, Filter};
use crate::error::Error;
use crate::feature_fps::{self, Lanes, Shape};
use crate::fps::{self, Method};
use crate::geometry::{Aabb, Intrinsics, Pose};
use crate::preprocess::{self, CameraFrame, Fit, Geometry, Preprocess, Workspace};
use crate::{crop, pool, voxel};

/// The extension's allocator: large freed buffers are kept for the next call (see `alloc.rs`).
#[global_allocator]
static ALLOCATOR: crate::alloc::ReuseAlloc = crate::alloc::ReuseAlloc::new();

impl From<Error> for PyErr {
    fn from(e: Error) -> PyErr {
        match e {
            Error::Value(m) => PyValueError::new_err(m),
            Error::Type(m) => PyTypeError::new_err(m),
        }
    }
}

fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

#[derive(FromPyObject)]
enum DepthArg<'py> {
    U16(PyReadonlyArray2<'py, u16>),
    F32(PyReadonlyArray2<'py, f32>),
}

type Points<'py> = Bound<'py, PyArray2<f32>>;
type Indices<'py> = Bound<'py, PyArray1<i64>>;
type Cameras<'py> = Bound<'py, PyArray1<i32>>;

type BoxArg<'py> = Option<(PyReadonlyArray1<'py, f32>, PyReadonlyArray1<'py, f32>)>;

fn slice<'a, T: numpy::Element>(name: &str, a: &'a [T], len: Option<usize>) -> PyResult<&'a [T]> {
    if let Some(n) = len {
        if a.len() != n {
            return Err(value_err(format!(
                "{name}: expected {n} values, got {}",
                a.len()
            )));
        }
    }
    Ok(a)
}

fn contiguous<'a, T: numpy::Element, D: numpy::ndarray::Dimension>(
    name: &str,
    a: &'a numpy::PyReadonlyArray<'_, T, D>,
) -> PyResult<&'a [T]> {
    a.as_slice()
        .map_err(|_| value_err(format!("{name}: expected a C-contiguous array")))
}

fn vec3(name: &str, a: &PyReadonlyArray1<'_, f32>) -> PyResult<[f32; 3]> {
    let s = slice(name, contiguous(name, a)?, Some(3))?;
    Ok([s[0], s[1], s[2]])
}

fn parse_box(b: &BoxArg<'_>) -> PyResult<Option<Aabb>> {
    match b {
        None => Ok(None),
        Some((lo, hi)) => Ok(Some(Aabb::new(vec3("box lo", lo)?, vec3("box hi", hi)?)?)),
    }
}

fn mat<const N: usize>(
    name: &str,
    a: &PyReadonlyArray2<'_, f64>,
    rows: usize,
) -> PyResult<[f64; N]> {
    if a.shape() != [rows, rows] {
        return Err(value_err(format!(
            "{name}: expected shape ({rows}, {rows}), got {:?}",
            a.shape()
        )));
    }
    let s = contiguous(name, a)?;
    let mut out = [0.0; N];
    out.copy_from_slice(s);
    Ok(out)
}

fn frame<'a>(
    i: Option<usize>,
    depth: &'a DepthArg<'_>,
    k: &PyReadonlyArray2<'_, f64>,
    t: &PyReadonlyArray2<'_, f64>,
    scale: f64,
) -> PyResult<DepthFrame<'a>> {
    let pre = i.map_or(String::new(), |i| format!("frames[{i}]."));
    let intr = Intrinsics::from_matrix(&mat::<9>(&format!("{pre}K"), k, 3)?)
        .map_err(|e| value_err(format!("{pre}{e}")))?;
    let pose = Pose::from_matrix(&mat::<16>(&format!("{pre}T_world_cam"), t, 4)?)
        .map_err(|e| value_err(format!("{pre}{e}")))?;
    let (img, shape) = match depth {
        DepthArg::U16(a) => (
            DepthImage::U16(contiguous(&format!("{pre}depth"), a)?),
            a.shape().to_vec(),
        ),
        DepthArg::F32(a) => (
            DepthImage::F32(contiguous(&format!("{pre}depth"), a)?),
            a.shape().to_vec(),
        ),
    };
    DepthFrame::new(img, shape[1], shape[0], intr, pose, scale)
        .map_err(|e| value_err(format!("{pre}{e}")))
}

/// The frame and filter of the single-camera functions, validated.
fn single_frame<'a>(
    depth: &'a DepthArg<'_>,
    k: &PyReadonlyArray2<'_, f64>,
    t_world_cam: &PyReadonlyArray2<'_, f64>,
    depth_scale: f64,
    min_depth: f64,
    max_depth: f64,
    bbox: &BoxArg<'_>,
) -> PyResult<(DepthFrame<'a>, Filter)> {
    let f = frame(None, depth, k, t_world_cam, depth_scale)?;
    Ok((f, Filter::new(min_depth, max_depth, parse_box(bbox)?)?))
}

/// Organized (H, W, 3) float32 world map, NaN where invalid or outside the box.
#[pyfunction]
#[pyo3(signature = (depth, k, t_world_cam, depth_scale, min_depth, max_depth, bbox=None))]
fn depth_to_points_organized<'py>(
    py: Python<'py>,
    depth: DepthArg<'py>,
    k: PyReadonlyArray2<'py, f64>,
    t_world_cam: PyReadonlyArray2<'py, f64>,
    depth_scale: f64,
    min_depth: f64,
    max_depth: f64,
    bbox: BoxArg<'py>,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let (f, filt) = single_frame(
        &depth,
        &k,
        &t_world_cam,
        depth_scale,
        min_depth,
        max_depth,
        &bbox,
    )?;
    let (h, w) = (f.height, f.width);
    let out = py.detach(|| {
        let mut out = vec![0.0_f32; 3 * h * w];
        depth::organized(&f, &filt, &mut out).map(|()| out)
    })?;
    let arr = Array3::from_shape_vec((h, w, 3), out).map_err(|e| value_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// Compact (N, 3) float32 points and their (N,) int64 flat pixel indices.
#[pyfunction]
#[pyo3(signature = (depth, k, t_world_cam, depth_scale, min_depth, max_depth, bbox=None))]
fn depth_to_points_compact<'py>(
    py: Python<'py>,
    depth: DepthArg<'py>,
    k: PyReadonlyArray2<'py, f64>,
    t_world_cam: PyReadonlyArray2<'py, f64>,
    depth_scale: f64,
    min_depth: f64,
    max_depth: f64,
    bbox: BoxArg<'py>,
) -> PyResult<(Points<'py>, Indices<'py>)> {
    let (f, filt) = single_frame(
        &depth,
        &k,
        &t_world_cam,
        depth_scale,
        min_depth,
        max_depth,
        &bbox,
    )?;
    let c = py.detach(|| depth::compact(&[f], &filt));
    let n = c.pixels.len();
    let pts = Array2::from_shape_vec((n, 3), c.points).map_err(|e| value_err(e.to_string()))?;
    Ok((pts.into_pyarray(py), c.pixels.into_pyarray(py)))
}

/// Several frames → one compact cloud: (N, 3) points, (N,) pixel indices, (N,) int32 frame indices.
#[pyfunction]
#[pyo3(signature = (depths, ks, ts, depth_scales, min_depth, max_depth, bbox=None))]
fn merge_frames<'py>(
    py: Python<'py>,
    depths: Vec<DepthArg<'py>>,
    ks: Vec<PyReadonlyArray2<'py, f64>>,
    ts: Vec<PyReadonlyArray2<'py, f64>>,
    depth_scales: Vec<f64>,
    min_depth: f64,
    max_depth: f64,
    bbox: BoxArg<'py>,
) -> PyResult<(Points<'py>, Indices<'py>, Cameras<'py>)> {
    let n = depths.len();
    if n == 0 || ks.len() != n || ts.len() != n || depth_scales.len() != n {
        return Err(value_err(format!(
            "frames: expected equally many depths, Ks, poses and scales (at least one), got {n}, {}, {}, {}",
            ks.len(),
            ts.len(),
            depth_scales.len()
        )));
    }
    let frames = (0..n)
        .map(|i| frame(Some(i), &depths[i], &ks[i], &ts[i], depth_scales[i]))
        .collect::<PyResult<Vec<_>>>()?;
    let filt = Filter::new(min_depth, max_depth, parse_box(&bbox)?)?;
    let c = py.detach(|| depth::compact(&frames, &filt));
    let m = c.pixels.len();
    let pts = Array2::from_shape_vec((m, 3), c.points).map_err(|e| value_err(e.to_string()))?;
    Ok((
        pts.into_pyarray(py),
        c.pixels.into_pyarray(py),
        c.cameras.into_pyarray(py),
    ))
}

type Planes<'py> = Bound<'py, PyArray4<f32>>;

/// Output pixels (all cameras) from which `preprocess_frames` releases the GIL (about 2 ms of work).
const GIL_RELEASE_PIXELS: usize = 1 << 20;

/// One camera of `preprocess_frames`, validated (errors prefixed with the camera's name).
fn preprocess_camera<'a>(
    name: &str,
    rgb: &'a PyReadonlyArray3<'_, u8>,
    depth: Option<&'a DepthArg<'_>>,
    points: Option<&'a PyReadonlyArray3<'_, f32>>,
    k: &PyReadonlyArray2<'_, f64>,
    t: &PyReadonlyArray2<'_, f64>,
    scale: f64,
) -> PyResult<CameraFrame<'a>> {
    let pre = format!("camera {name:?}: ");
    let err = |e: Error| value_err(format!("{pre}{e}"));
    let shape = rgb.shape();
    if shape[2] != 3 {
        return Err(value_err(format!(
            "{pre}rgb: expected shape (H, W, 3), got {shape:?}"
        )));
    }
    let (h, w) = (shape[0], shape[1]);
    let pixels = contiguous(&format!("{pre}rgb"), rgb)?;
    let geometry = match (depth, points) {
        (Some(d), _) => {
            let intr =
                Intrinsics::from_matrix(&mat::<9>(&format!("{pre}K"), k, 3)?).map_err(err)?;
            let pose =
                Pose::from_matrix(&mat::<16>(&format!("{pre}T_world_cam"), t, 4)?).map_err(err)?;
            let (img, dshape) = match d {
                DepthArg::U16(a) => (
                    DepthImage::U16(contiguous(&format!("{pre}depth"), a)?),
                    a.shape().to_vec(),
                ),
                DepthArg::F32(a) => (
                    DepthImage::F32(contiguous(&format!("{pre}depth"), a)?),
                    a.shape().to_vec(),
                ),
            };
            Geometry::Depth(
                DepthFrame::new(img, dshape[1], dshape[0], intr, pose, scale).map_err(err)?,
            )
        }
        (None, Some(p)) => {
            if p.shape() != [h, w, 3] {
                return Err(value_err(format!(
                    "{pre}points: expected shape ({h}, {w}, 3) to match the RGB image, got {:?}",
                    p.shape()
                )));
            }
            Geometry::Points(contiguous(&format!("{pre}points"), p)?)
        }
        (None, None) => return Err(value_err(format!("{pre}no depth and no world points"))),
    };
    CameraFrame::new(pixels, w, h, geometry).map_err(err)
}

/// Camera frames → the model's inputs: ((N, 3, H, W) RGB in [0, 1], (N, 3, H, W) world XYZ or, with a
/// workspace, XYZ in [-1, 1]; NaN where the depth is invalid).
#[pyfunction]
#[pyo3(signature = (
    names, rgbs, depths, points, ks, ts, depth_scales, height, width, fit, min_depth, max_depth,
    workspace=None
))]
fn preprocess_frames<'py>(
    py: Python<'py>,
    names: Vec<String>,
    rgbs: Vec<PyReadonlyArray3<'py, u8>>,
    depths: Vec<Option<DepthArg<'py>>>,
    points: Vec<Option<PyReadonlyArray3<'py, f32>>>,
    ks: Vec<PyReadonlyArray2<'py, f64>>,
    ts: Vec<PyReadonlyArray2<'py, f64>>,
    depth_scales: Vec<f64>,
    height: usize,
    width: usize,
    fit: &str,
    min_depth: f64,
    max_depth: f64,
    workspace: BoxArg<'py>,
) -> PyResult<(Planes<'py>, Planes<'py>)> {
    let n = names.len();
    let lens = [
        rgbs.len(),
        depths.len(),
        points.len(),
        ks.len(),
        ts.len(),
        depth_scales.len(),
    ];
    if n == 0 || lens.iter().any(|&l| l != n) {
        return Err(value_err(format!(
            "frames: expected equally many names, RGB images, depths, points, Ks, poses and scales (at \
             least one), got {n} and {lens:?}"
        )));
    }
    let cams = (0..n)
        .map(|i| {
            preprocess_camera(
                &names[i],
                &rgbs[i],
                depths[i].as_ref(),
                points[i].as_ref(),
                &ks[i],
                &ts[i],
                depth_scales[i],
            )
        })
        .collect::<PyResult<Vec<_>>>()?;
    let ws = match &workspace {
        None => None,
        Some((lo, hi)) => Some(Workspace::new(
            vec3("workspace lo", lo)?,
            vec3("workspace hi", hi)?,
        )?),
    };
    let p = Preprocess::new(
        height,
        width,
        Fit::from_name(fit)?,
        min_depth,
        max_depth,
        ws,
    )?;
    // A short call keeps the GIL: handing it back to a busy Python thread (a twin's physics, a servo loop)
    // costs the caller up to the interpreter's switch interval (5 ms) to get it back, 30x the work of
    // one 256x256 camera. Calls of `GIL_RELEASE_PIXELS` output pixels or more run without it.
    let (rgb, xyz) = if n * height * width >= GIL_RELEASE_PIXELS {
        py.detach(|| preprocess::preprocess_vec(&cams, &p))?
    } else {
        preprocess::preprocess_vec(&cams, &p)?
    };
    let shape = (n, 3, height, width);
    let rgb = Array4::from_shape_vec(shape, rgb).map_err(|e| value_err(e.to_string()))?;
    let xyz = Array4::from_shape_vec(shape, xyz).map_err(|e| value_err(e.to_string()))?;
    Ok((rgb.into_pyarray(py), xyz.into_pyarray(py)))
}

fn points_slice<'a>(name: &str, p: &'a PyReadonlyArray2<'_, f32>) -> PyResult<&'a [f32]> {
    if p.shape()[1] != 3 {
        return Err(value_err(format!(
            "{name}: expected shape (N, 3), got {:?}",
            p.shape()
        )));
    }
    contiguous(name, p)
}

/// Bool mask of the points inside the box.
#[pyfunction]
fn crop_box<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    lo: PyReadonlyArray1<'py, f32>,
    hi: PyReadonlyArray1<'py, f32>,
) -> PyResult<Bound<'py, PyArray1<bool>>> {
    let pts = points_slice("points", &points)?;
    let b = Aabb::new(vec3("lo", &lo)?, vec3("hi", &hi)?)?;
    let mask = py.detach(|| crop::crop_box(pts, &b));
    Ok(mask.into_pyarray(py))
}

/// Exact FPS: (k,) int64 indices.
#[pyfunction]
fn farthest_point_sampling<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    k: usize,
    start: usize,
    bucket: bool,
    skip_nonfinite: bool,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let pts = points_slice("points", &points)?;
    let method = if bucket {
        Method::Bucket
    } else {
        Method::Vanilla
    };
    let idx = py.detach(|| fps::farthest_point_sampling(pts, k, start, method, skip_nonfinite))?;
    Ok(idx.into_pyarray(py))
}

/// Exact FPS per batch element: (B, k) int64 indices.
#[pyfunction]
fn farthest_point_sampling_batched<'py>(
    py: Python<'py>,
    points: PyReadonlyArray3<'py, f32>,
    k: usize,
    start: usize,
    bucket: bool,
) -> PyResult<Bound<'py, PyArray2<i64>>> {
    let shape = points.shape().to_vec();
    if shape[2] != 3 {
        return Err(value_err(format!(
            "points: expected shape (B, N, 3), got {shape:?}"
        )));
    }
    let pts = contiguous("points", &points)?;
    let method = if bucket {
        Method::Bucket
    } else {
        Method::Vanilla
    };
    let idx = py.detach(|| {
        fps::farthest_point_sampling_batched(pts, shape[0], shape[1], k, start, method)
    })?;
    let arr = Array2::from_shape_vec((shape[0], k), idx).map_err(|e| value_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// Feature-space FPS of (B, N, D) tokens with an optional (B, N) validity mask: (B, k) int64 indices.
#[pyfunction]
#[pyo3(signature = (features, k, valid, lanes))]
fn farthest_point_sampling_features<'py>(
    py: Python<'py>,
    features: PyReadonlyArray3<'py, f32>,
    k: usize,
    valid: Option<PyReadonlyArray2<'py, bool>>,
    lanes: usize,
) -> PyResult<Bound<'py, PyArray2<i64>>> {
    let shape = features.shape().to_vec();
    let (b, n, d) = (shape[0], shape[1], shape[2]);
    let f = contiguous("features", &features)?;
    let v = match &valid {
        None => None,
        Some(m) => {
            if m.shape() != [b, n] {
                return Err(value_err(format!(
                    "valid: expected shape ({b}, {n}) to match features, got {:?}",
                    m.shape()
                )));
            }
            Some(contiguous("valid", m)?)
        }
    };
    let lanes = Lanes::from_width(lanes)
        .ok_or_else(|| value_err(format!("lanes: expected 8 or 16, got {lanes}")))?;
    let idx = py.detach(|| {
        feature_fps::farthest_point_sampling_features(f, Shape { b, n, d }, k, v, lanes)
    })?;
    let arr = Array2::from_shape_vec((b, k), idx).map_err(|e| value_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// (M, 3) voxel centroids.
#[pyfunction]
#[pyo3(signature = (points, voxel_size, origin=None))]
fn voxel_downsample<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    voxel_size: f64,
    origin: Option<PyReadonlyArray1<'py, f32>>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let pts = points_slice("points", &points)?;
    let org = origin.as_ref().map(|o| vec3("origin", o)).transpose()?;
    let out = py.detach(|| voxel::voxel_downsample(pts, voxel_size, org))?;
    let m = out.len() / 3;
    let arr = Array2::from_shape_vec((m, 3), out).map_err(|e| value_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// Resize the private thread pool (0: one thread per available core).
#[pyfunction]
fn set_num_threads(n: usize) {
    pool::set_num_threads(n);
}

/// Size of the private thread pool.
#[pyfunction]
fn get_num_threads() -> usize {
    pool::num_threads()
}

/// Keep large freed buffers for reuse (the default) or return them to the system at once.
#[pyfunction]
fn set_buffer_reuse(on: bool) {
    ALLOCATOR.set_enabled(on);
}

/// Whether large freed buffers are kept for reuse, and how many bytes are parked now.
#[pyfunction]
fn buffer_reuse() -> (bool, usize) {
    (ALLOCATOR.enabled(), ALLOCATOR.parked_bytes())
}

/// Name of the kernel level in use: "avx512", "avx2" or "baseline".
#[pyfunction]
fn fps_kernel() -> &'static str {
    fps::kernel_name()
}

/// Cap the kernel level ("baseline", "avx2", "avx512"); the best supported one up to the cap is used.
#[pyfunction]
fn set_max_kernel(name: &str) -> PyResult<()> {
    let level = crate::isa::Level::from_name(name).ok_or_else(|| {
        value_err(format!(
            "kernel: expected 'baseline', 'avx2' or 'avx512', got {name:?}"
        ))
    })?;
    crate::isa::set_max_level(level);
    Ok(())
}

#[pymodule]
fn _pointproc(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(depth_to_points_organized, m)?)?;
    m.add_function(wrap_pyfunction!(depth_to_points_compact, m)?)?;
    m.add_function(wrap_pyfunction!(merge_frames, m)?)?;
    m.add_function(wrap_pyfunction!(preprocess_frames, m)?)?;
    m.add_function(wrap_pyfunction!(crop_box, m)?)?;
    m.add_function(wrap_pyfunction!(farthest_point_sampling, m)?)?;
    m.add_function(wrap_pyfunction!(farthest_point_sampling_batched, m)?)?;
    m.add_function(wrap_pyfunction!(farthest_point_sampling_features, m)?)?;
    m.add_function(wrap_pyfunction!(voxel_downsample, m)?)?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(fps_kernel, m)?)?;
    m.add_function(wrap_pyfunction!(set_buffer_reuse, m)?)?;
    m.add_function(wrap_pyfunction!(buffer_reuse, m)?)?;
    m.add_function(wrap_pyfunction!(set_max_kernel, m)?)?;
    crate::py_servo::register(m)?;
    crate::py_ik::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
