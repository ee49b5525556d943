//! The binding of the UR path IK (crate `urstream`, module `ik`): argument conversion and GIL release only.

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::py_servo::six;
use urstream::ik::{DhTable, Mat4, PathSolution, Thresholds, UrIk};
use urstream::Error;

/// Paths of at least this many samples are solved without the GIL (about 1 ms on a nominal table, 2 ms on a
/// calibrated one, at 4 and 8 µs a sample on the shared 2-core VM). A shorter one keeps it: getting the GIL
/// back from a busy Python thread (the servo loop, a twin's physics) can take up to the 5 ms switch
/// interval, more than the whole solve.
const GIL_RELEASE_SAMPLES: usize = 256;

fn to_py(e: Error) -> PyErr {
    match e {
        Error::Value(m) | Error::State(m) => PyValueError::new_err(m),
    }
}

fn rows<const N: usize>(name: &str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<[f64; N]>> {
    let shape = a.shape();
    if shape[1] != N {
        return Err(PyValueError::new_err(format!(
            "{name}: expected shape (n, {N}), got {shape:?}"
        )));
    }
    let flat = a.as_slice().map_err(|_| {
        PyValueError::new_err(format!("{name}: expected a C-contiguous float64 array"))
    })?;
    Ok(flat
        .chunks_exact(N)
        .map(|c| std::array::from_fn(|j| c[j]))
        .collect())
}

fn mat4(name: &str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<Mat4> {
    if a.shape() != [4, 4] {
        return Err(PyValueError::new_err(format!(
            "{name}: expected shape (4, 4), got {:?}",
            a.shape()
        )));
    }
    let r = rows::<4>(name, a)?;
    Ok([r[0], r[1], r[2], r[3]])
}

/// The IK of a UR arm along a path of TCP poses `(n, 7)` in the world frame, from `q_start`: the
/// solutions `(k, 6)` of the samples before the first failure (all `n` without one) and the failure,
/// `(index, reason, message)` or None. See `urstream::ik`; Python's `URKinematics.solve_path` wraps it.
#[pyfunction]
#[pyo3(signature = (poses, q_start, *, dh, lower, upper, max_joint_step, wrist_singularity,
    elbow_singularity, shoulder_singularity, t_base_world, t_tcp_flange))]
#[allow(clippy::type_complexity)]
fn ur_ik_path<'py>(
    py: Python<'py>,
    poses: PyReadonlyArray2<'py, f64>,
    q_start: PyReadonlyArray1<'py, f64>,
    dh: PyReadonlyArray2<'py, f64>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    max_joint_step: f64,
    wrist_singularity: f64,
    elbow_singularity: f64,
    shoulder_singularity: f64,
    t_base_world: PyReadonlyArray2<'py, f64>,
    t_tcp_flange: PyReadonlyArray2<'py, f64>,
) -> PyResult<(
    Bound<'py, PyArray2<f64>>,
    Option<(usize, &'static str, String)>,
)> {
    if dh.shape() != [4, 6] {
        return Err(PyValueError::new_err(format!(
            "dh: expected shape (4, 6) (rows d, a, alpha, theta), got {:?}",
            dh.shape()
        )));
    }
    let table = rows::<6>("dh", &dh)?;
    let table = DhTable::new(table[0], table[1], table[2], table[3]).map_err(to_py)?;
    let thresholds = Thresholds {
        max_joint_step,
        wrist_singularity,
        elbow_singularity,
        shoulder_singularity,
    };
    let solver = UrIk::new(
        table,
        six("lower", &lower)?,
        six("upper", &upper)?,
        thresholds,
        mat4("t_base_world", &t_base_world)?,
        mat4("t_tcp_flange", &t_tcp_flange)?,
    )
    .map_err(to_py)?;
    let q0 = six("q_start", &q_start)?;
    let poses = rows::<7>("poses", &poses)?;
    let run = || solver.solve_path(&poses, &q0);
    let PathSolution { qs, failure } = if poses.len() >= GIL_RELEASE_SAMPLES {
        py.detach(run)
    } else {
        run()
    }
    .map_err(to_py)?;
    let n = qs.len();
    let flat: Vec<f64> = qs.into_iter().flatten().collect();
    let out = Array2::from_shape_vec((n, 6), flat)
        .unwrap_or_else(|_| Array2::zeros((0, 6)))
        .into_pyarray(py);
    Ok((
        out,
        failure.map(|f| (f.index, f.reason.as_str(), f.message)),
    ))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(ur_ik_path, m)?)
}
