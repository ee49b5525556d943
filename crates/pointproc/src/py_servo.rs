//! The binding of the UR servo stream (crate `urstream`): argument conversion and GIL release only.
//!
//! Every method releases the GIL before it touches the stream, and the stream's own thread never calls
//! into Python, so the servo loop runs whatever the interpreter is doing.

use std::os::fd::BorrowedFd;
use std::time::Duration;

use numpy::ndarray::Array2;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use urstream::stream::{Config, Event, Stream};
use urstream::trajectory::Limits;
use urstream::Error;

fn to_py(e: Error) -> PyErr {
    match e {
        Error::Value(m) => PyValueError::new_err(m),
        Error::State(m) => PyRuntimeError::new_err(m),
    }
}

/// A `(6,)` float64 array as `[f64; 6]` (also used by the IK binding); names `name` in the error.
pub(crate) fn six(name: &str, a: &PyReadonlyArray1<'_, f64>) -> PyResult<[f64; 6]> {
    let s = a.as_slice().map_err(|_| {
        PyValueError::new_err(format!("{name}: expected a C-contiguous float64 array"))
    })?;
    <[f64; 6]>::try_from(s)
        .map_err(|_| PyValueError::new_err(format!("{name}: expected 6 values, got {}", s.len())))
}

fn fd_arg(name: &str, fd: i32) -> PyResult<BorrowedFd<'static>> {
    if fd < 0 {
        return Err(PyValueError::new_err(format!(
            "{name}: expected an open file descriptor, got {fd}"
        )));
    }
    // SAFETY: the caller passes the descriptor of a socket it keeps open during the call; the stream
    // duplicates it at once (a closed descriptor makes the duplication fail with a ValueError).
    Ok(unsafe { BorrowedFd::borrow_raw(fd) })
}

/// A UR servo stream on its own OS thread (see the `urstream` crate and
/// `metadp_deploy.robots.ur.native_stream`, its typed facade).
#[pyclass(frozen, module = "metadp_deploy._pointproc")]
struct UrServoStream {
    inner: Stream,
}

#[pymethods]
impl UrServoStream {
    #[new]
    #[pyo3(signature = (rt_fd, period, read_timeout_ms, poll_timeout_ms, lower, upper, max_step,
        realtime_priority, timer_slack_ns, spin_s, storm_late, storm_window, log_capacity, accepted_lengths))]
    fn new(
        py: Python<'_>,
        rt_fd: i32,
        period: f64,
        read_timeout_ms: i32,
        poll_timeout_ms: i32,
        lower: PyReadonlyArray1<'_, f64>,
        upper: PyReadonlyArray1<'_, f64>,
        max_step: PyReadonlyArray1<'_, f64>,
        realtime_priority: Option<i32>,
        timer_slack_ns: Option<u64>,
        spin_s: f64,
        storm_late: u32,
        storm_window: u32,
        log_capacity: usize,
        accepted_lengths: Vec<u32>,
    ) -> PyResult<Self> {
        let limits = Limits::new(
            six("lower", &lower)?,
            six("upper", &upper)?,
            six("max_step", &max_step)?,
        )
        .map_err(to_py)?;
        let cfg = Config {
            period,
            read_timeout_ms,
            poll_timeout_ms,
            realtime_priority,
            timer_slack_ns,
            spin_s,
            limits,
            storm_late,
            storm_window,
            log_capacity,
            accepted_lengths,
        };
        let fd = fd_arg("rt_fd", rt_fd)?;
        let inner = py.detach(|| Stream::start(fd, cfg)).map_err(to_py)?;
        Ok(UrServoStream { inner })
    }

    fn reset(&self, py: Python<'_>, q_now: PyReadonlyArray1<'_, f64>) -> PyResult<()> {
        let q = six("q_now", &q_now)?;
        py.detach(|| self.inner.reset(q));
        Ok(())
    }

    fn servoj(&self, py: Python<'_>, q: PyReadonlyArray1<'_, f64>, t_call: f64) -> PyResult<()> {
        let q = six("q", &q)?;
        py.detach(|| self.inner.servoj(q, t_call)).map_err(to_py)
    }

    fn trajectory(
        &self,
        py: Python<'_>,
        times: PyReadonlyArray1<'_, f64>,
        q: PyReadonlyArray2<'_, f64>,
        t_call: f64,
    ) -> PyResult<usize> {
        let t = times
            .as_slice()
            .map_err(|_| PyValueError::new_err("trajectory: times must be C-contiguous float64"))?
            .to_vec();
        let rows = rows6("trajectory", &q)?;
        py.detach(|| self.inner.trajectory(&t, &rows, t_call))
            .map_err(to_py)
    }

    fn speedj(
        &self,
        py: Python<'_>,
        qd: PyReadonlyArray1<'_, f64>,
        t_call: f64,
        deadline: f64,
    ) -> PyResult<()> {
        let qd = six("qd", &qd)?;
        py.detach(|| self.inner.speedj(qd, t_call, deadline))
            .map_err(to_py)
    }

    fn hold(&self, py: Python<'_>) {
        py.detach(|| self.inner.hold());
    }

    fn freedrive(&self, py: Python<'_>, on: bool) {
        py.detach(|| self.inner.freedrive(on));
    }

    fn end_freedrive(&self, py: Python<'_>) -> bool {
        py.detach(|| self.inner.end_freedrive())
    }

    fn stop_program(&self, py: Python<'_>) {
        py.detach(|| self.inner.stop_program());
    }

    fn idle(&self, py: Python<'_>) {
        py.detach(|| self.inner.idle());
    }

    fn attach_reverse(&self, py: Python<'_>, fd: i32) -> PyResult<()> {
        let fd = fd_arg("fd", fd)?;
        py.detach(|| self.inner.attach_reverse(fd)).map_err(to_py)
    }

    fn detach_reverse(&self, py: Python<'_>) {
        py.detach(|| self.inner.detach_reverse());
    }

    fn stop(&self) {
        self.inner.stop();
    }

    fn join(&self, py: Python<'_>, timeout: f64) -> PyResult<bool> {
        let d = Duration::try_from_secs_f64(timeout).map_err(|_| {
            PyValueError::new_err(format!("join: timeout must be >= 0 s, got {timeout}"))
        })?;
        Ok(py.detach(|| self.inner.join(d)))
    }

    fn mode(&self, py: Python<'_>) -> i32 {
        py.detach(|| self.inner.mode())
    }

    fn sent_target<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        py.detach(|| self.inner.sent_target())
            .map(|q| q.to_vec().into_pyarray(py))
    }

    fn trajectory_progress(&self, py: Python<'_>) -> Option<(usize, usize)> {
        py.detach(|| self.inner.trajectory_progress())
    }

    fn fault(&self, py: Python<'_>) -> Option<String> {
        py.detach(|| self.inner.fault())
    }

    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = py.detach(|| self.inner.stats());
        let d = PyDict::new(py);
        d.set_item("cycles", s.cycles)?;
        d.set_item("sent", s.sent)?;
        d.set_item("late_cycles", s.late_cycles)?;
        d.set_item("missed_periods", s.missed_periods)?;
        d.set_item("bad_frames", s.bad_frames)?;
        d.set_item("skipped_bytes", s.skipped_bytes)?;
        d.set_item("faults", s.faults)?;
        Ok(d)
    }

    fn log_rows<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let rows = py.detach(|| self.inner.log_rows());
        let n = rows.len();
        let flat: Vec<f64> = rows.into_iter().flatten().collect();
        Array2::from_shape_vec((n, urstream::log::COLUMNS), flat)
            .unwrap_or_else(|_| Array2::zeros((0, urstream::log::COLUMNS)))
            .into_pyarray(py)
    }

    #[pyo3(signature = (capacity=None))]
    fn clear_log(&self, py: Python<'_>, capacity: Option<usize>) -> PyResult<()> {
        if capacity == Some(0) {
            return Err(PyValueError::new_err("clear_log: capacity must be >= 1"));
        }
        py.detach(|| self.inner.clear_log(capacity));
        Ok(())
    }

    fn log_capacity(&self, py: Python<'_>) -> usize {
        py.detach(|| self.inner.log_capacity())
    }

    /// Wait up to `timeout` s for a frame newer than `after` frames or an event:
    /// `((frames, batch, t_recv, raw) or None, [(kind, message)], ended)`.
    #[allow(clippy::type_complexity)]
    fn wait<'py>(
        &self,
        py: Python<'py>,
        after: u64,
        timeout: f64,
    ) -> PyResult<(
        Option<(u64, usize, f64, Bound<'py, PyBytes>)>,
        Vec<(&'static str, String)>,
        bool,
    )> {
        let d = Duration::try_from_secs_f64(timeout).map_err(|_| {
            PyValueError::new_err(format!("wait: timeout must be >= 0 s, got {timeout}"))
        })?;
        let (snap, events, ended) = py.detach(|| self.inner.wait(after, d));
        let snap = snap.map(|s| (s.frames, s.batch, s.t_recv, PyBytes::new(py, &s.raw)));
        let events = events
            .into_iter()
            .map(|e| match e {
                Event::Warning(m) => ("warning", m),
                Event::ProgramEnded(m) => ("program_ended", m),
                Event::StoppedByHost => ("stopped_by_host", String::new()),
                Event::LinkLost(m) => ("link_lost", m),
                Event::Fault(m) => ("fault", m),
            })
            .collect();
        Ok((snap, events, ended))
    }
}

fn rows6(name: &str, q: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<[f64; 6]>> {
    let shape = q.shape();
    if shape.len() != 2 || shape[1] != 6 {
        return Err(PyValueError::new_err(format!(
            "{name}: q must have shape (n, 6), got {shape:?}"
        )));
    }
    let flat = q
        .as_slice()
        .map_err(|_| PyValueError::new_err(format!("{name}: q must be C-contiguous float64")))?;
    Ok(flat
        .chunks_exact(6)
        .map(|c| std::array::from_fn(|j| c[j]))
        .collect())
}

/// The setpoints `(m, 6)` of a joint path sampled at `period` (the stream's rule; see
/// `urstream::trajectory::sample`), every one checked against the limits.
#[pyfunction]
fn ur_sample_trajectory<'py>(
    py: Python<'py>,
    times: PyReadonlyArray1<'py, f64>,
    q: PyReadonlyArray2<'py, f64>,
    period: f64,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    max_step: PyReadonlyArray1<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let limits = Limits::new(
        six("lower", &lower)?,
        six("upper", &upper)?,
        six("max_step", &max_step)?,
    )
    .map_err(to_py)?;
    let t = times
        .as_slice()
        .map_err(|_| PyValueError::new_err("trajectory: times must be C-contiguous float64"))?
        .to_vec();
    let rows = rows6("trajectory", &q)?;
    let out = py
        .detach(|| urstream::trajectory::sample(&t, &rows, period, &limits))
        .map_err(to_py)?;
    let n = out.len();
    let flat: Vec<f64> = out.into_iter().flatten().collect();
    Ok(Array2::from_shape_vec((n, 6), flat)
        .unwrap_or_else(|_| Array2::zeros((0, 6)))
        .into_pyarray(py))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<UrServoStream>()?;
    m.add_function(wrap_pyfunction!(ur_sample_trajectory, m)?)
}
