//! A planned joint path sampled at the control period, checked against the joint and step limits.
//!
//! The path is `(times, q)`: `times` `(n,)` s from the start (`times[0] == 0`, strictly increasing), `q`
//! `(n, 6)` rad. Setpoint `k` (k = 0 … m−1) is the linear interpolation of the path at
//! `min((k + 1) · period, T)`, with `m = ceil(T / period)` (one setpoint for a one-point path): the first
//! frame's reply is already one period along the path and the last setpoint is `q[n − 1]`. The stream
//! sends one setpoint per cycle; a late cycle delays the rest of the motion by a period instead of
//! skipping a setpoint, so no step ever exceeds the one checked here.

use crate::error::{value, Error};

/// Joint limits and the largest joint step per control period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub lower: [f64; 6],
    pub upper: [f64; 6],
    /// rad per period, per joint (> 0; infinite: unchecked).
    pub max_step: [f64; 6],
}

impl Limits {
    /// Checked limits: finite lower < upper, max_step > 0 (may be infinite).
    pub fn new(lower: [f64; 6], upper: [f64; 6], max_step: [f64; 6]) -> Result<Self, Error> {
        for j in 0..6 {
            if !(lower[j].is_finite() && upper[j].is_finite() && lower[j] < upper[j]) {
                return Err(value(format!(
                    "limits: joint {j} needs finite lower < upper, got {} .. {}",
                    lower[j], upper[j]
                )));
            }
            if max_step[j].is_nan() || max_step[j] <= 0.0 {
                return Err(value(format!(
                    "limits: joint {j} max step must be > 0 rad, got {}",
                    max_step[j]
                )));
            }
        }
        Ok(Limits {
            lower,
            upper,
            max_step,
        })
    }

    /// Refuse a point that is not finite or outside the joint limits; `what` names it in the error.
    pub fn check_point(&self, q: &[f64; 6], what: &str) -> Result<(), Error> {
        for j in 0..6 {
            if !q[j].is_finite() {
                return Err(value(format!("{what}: joint {j} is not finite ({})", q[j])));
            }
            if q[j] < self.lower[j] || q[j] > self.upper[j] {
                return Err(value(format!(
                    "{what}: joint {j} = {:.6} rad is outside its limits [{:.6}, {:.6}]",
                    q[j], self.lower[j], self.upper[j]
                )));
            }
        }
        Ok(())
    }

    /// Refuse a step from `from` to `to` larger than `max_step` on any joint.
    pub fn check_step(&self, from: &[f64; 6], to: &[f64; 6], what: &str) -> Result<(), Error> {
        for j in 0..6 {
            let d = (to[j] - from[j]).abs();
            if d > self.max_step[j] * (1.0 + 1e-9) {
                return Err(value(format!(
                    "{what}: joint {j} steps {d:.6} rad in one period, over its limit {:.6} rad",
                    self.max_step[j]
                )));
            }
        }
        Ok(())
    }
}

/// The setpoints of a path at the control period (see the module docs), every one checked.
pub fn sample(
    times: &[f64],
    q: &[[f64; 6]],
    period: f64,
    limits: &Limits,
) -> Result<Vec<[f64; 6]>, Error> {
    if !(period.is_finite() && period > 0.0) {
        return Err(value(format!(
            "trajectory: period must be > 0 s, got {period}"
        )));
    }
    let n = times.len();
    if n == 0 {
        return Err(value("trajectory: needs at least one point"));
    }
    if q.len() != n {
        return Err(value(format!(
            "trajectory: {n} times but {} joint vectors",
            q.len()
        )));
    }
    if times[0] != 0.0 {
        return Err(value(format!(
            "trajectory: times[0] must be 0 s, got {}",
            times[0]
        )));
    }
    for i in 1..n {
        if !times[i].is_finite() || times[i] <= times[i - 1] {
            return Err(value(format!(
                "trajectory: times must be finite and strictly increasing; times[{i}] = {} after {}",
                times[i],
                times[i - 1]
            )));
        }
    }
    for (i, p) in q.iter().enumerate() {
        limits.check_point(p, &format!("trajectory point {i}"))?;
    }
    let total = times[n - 1];
    let m = if n == 1 {
        1
    } else {
        ((total / period) - 1e-9).ceil().max(1.0) as usize
    };
    if m > 10_000_000 {
        return Err(value(format!(
            "trajectory: {total} s is too long ({m} setpoints)"
        )));
    }
    let mut out = Vec::with_capacity(m);
    let mut seg = 0usize;
    for k in 0..m {
        let t = (((k + 1) as f64) * period).min(total);
        let p = if n == 1 {
            q[0]
        } else {
            while seg + 2 < n && times[seg + 1] < t {
                seg += 1;
            }
            let (t0, t1) = (times[seg], times[seg + 1]);
            let (a, b) = (&q[seg], &q[seg + 1]);
            if t >= t1 {
                *b
            } else {
                std::array::from_fn(|j| a[j] + (b[j] - a[j]) / (t1 - t0) * (t - t0))
            }
        };
        let prev = out.last().unwrap_or(&q[0]);
        limits.check_step(prev, &p, &format!("trajectory setpoint {k}"))?;
        out.push(p);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits(step: f64) -> Limits {
        Limits::new([-6.0; 6], [6.0; 6], [step; 6]).unwrap()
    }

    #[test]
    fn straight_line_reaches_its_end_in_whole_periods() {
        let q0 = [0.0; 6];
        let q1 = [0.1, -0.1, 0.05, 0.0, 0.2, -0.2];
        let s = sample(&[0.0, 1.0], &[q0, q1], 0.002, &limits(0.01)).unwrap();
        assert_eq!(s.len(), 500);
        assert_eq!(*s.last().unwrap(), q1);
        assert!((s[0][4] - 0.2 * 0.002).abs() < 1e-15);
        assert!((s[249][0] - 0.05).abs() < 1e-12);
    }

    #[test]
    fn a_fractional_tail_ends_on_the_last_point() {
        let q1 = [0.01; 6];
        let s = sample(&[0.0, 0.005], &[[0.0; 6], q1], 0.002, &limits(1.0)).unwrap();
        assert_eq!(s.len(), 3);
        assert_eq!(s[2], q1);
        let one = sample(&[0.0], &[q1], 0.002, &limits(1.0)).unwrap();
        assert_eq!(one, vec![q1]);
    }

    #[test]
    fn refuses_bad_paths_with_the_reason() {
        let l = limits(0.01);
        let q = [[0.0; 6], [0.1; 6]];
        let err =
            |t: &[f64], q: &[[f64; 6]], l: &Limits| sample(t, q, 0.002, l).unwrap_err().to_string();
        assert!(err(&[0.0, 1.0], &q[..1], &l).contains("2 times but 1"));
        assert!(err(&[0.1, 1.0], &q, &l).contains("times[0]"));
        assert!(err(&[0.0, 0.0], &q, &l).contains("strictly increasing"));
        assert!(err(&[0.0, f64::NAN], &q, &l).contains("strictly increasing"));
        assert!(err(&[0.0, 0.002], &q, &l).contains("over its limit"));
        let mut nan = q;
        nan[1][3] = f64::NAN;
        assert!(err(&[0.0, 1.0], &nan, &l).contains("joint 3 is not finite"));
        let mut far = q;
        far[1][2] = 7.0;
        assert!(err(&[0.0, 100.0], &far, &l).contains("outside its limits"));
        assert!(err(&[], &[], &l).contains("at least one"));
        assert!(Limits::new([0.0; 6], [0.0; 6], [1.0; 6]).is_err());
        assert!(Limits::new([0.0; 6], [1.0; 6], [0.0; 6]).is_err());
    }
}
