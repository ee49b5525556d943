//! Inverse kinematics of a UR arm for a whole sampled path, in one call.
//!
//! This is a port of the Python reference (`metadp_deploy.motion.ik`: `ur_ik_candidates`, `refine_ur_ik`,
//! `ur_closest_ik` and the checks of `URKinematics.solve`), operation for operation, so that a path solved
//! here and one solved sample by sample in Python agree to rounding (the tests of
//! `tests/motion/test_path_ik.py` hold them within 1e-12 rad). For each sample, from the previous sample's
//! joints (`q_start` for the first):
//!
//! 1. the closed-form solutions of the table's nominal part ([`candidates`]), each shifted by multiples of
//!    2π to the equivalent nearest the previous joints and dropped outside the joint limits; the one with the
//!    smallest largest-joint difference wins ([`closest`]);
//! 2. on a calibrated table (not [`DhTable::has_nominal_structure`]), Newton's method on the exact model
//!    ([`refine`]); when the winner is farther than [`IK_BRANCH_CHECK`], a Newton solve from the previous
//!    joints is kept instead if it is closer;
//! 3. the checks, in this order: no solution (`unreachable` when the closed form has none, else
//!    `joint_limits`), wrist / elbow / shoulder singularity (`singular`), a flip of the shoulder, elbow or
//!    wrist sign (`branch_switch`), a joint change above `max_joint_step` (`joint_jump`).
//!
//! The first failing sample ends the path: [`PathSolution::failure`] names it, its reason and the same
//! message as the Python `IKError`.
//!
//! Matrices are row-major `[[f64; 4]; 4]` homogeneous transforms, poses `[x, y, z, qx, qy, qz, qw]`.

use std::f64::consts::PI;
use std::fmt;

use crate::error::{value, Error};

/// A row-major homogeneous transform.
pub type Mat4 = [[f64; 4]; 4];
type Mat3 = [[f64; 3]; 3];

const TWO_PI: f64 = 2.0 * PI;

/// When the closest closed-form solution is farther than this from the previous joints (largest joint
/// difference, rad), a Newton solve from the previous joints is tried too (as in the Python reference).
pub const IK_BRANCH_CHECK: f64 = 0.1;

/// Newton's stopping tolerance (metres and rad) and its iteration cap.
pub const REFINE_TOLERANCE: f64 = 1e-10;
pub const REFINE_ITERATIONS: usize = 20;

/// Slack of the joint-limit test, rad.
const LIMIT_SLACK: f64 = 1e-9;

/// The twists of a UR arm's nominal DH table.
pub const UR_ALPHA: [f64; 6] = [PI / 2.0, 0.0, 0.0, PI / 2.0, -PI / 2.0, 0.0];

const IDENTITY: Mat4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// Standard DH table of a 6-joint UR arm: row `i` is `Rz(q_i + theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhTable {
    pub d: [f64; 6],
    pub a: [f64; 6],
    pub alpha: [f64; 6],
    pub theta: [f64; 6],
}

impl DhTable {
    /// A checked table (every value finite).
    pub fn new(d: [f64; 6], a: [f64; 6], alpha: [f64; 6], theta: [f64; 6]) -> Result<Self, Error> {
        for (name, v) in [("d", &d), ("a", &a), ("alpha", &alpha), ("theta", &theta)] {
            if let Some(j) = v.iter().position(|x| !x.is_finite()) {
                return Err(value(format!(
                    "DH {name}: expected 6 finite numbers, entry {j} is {}",
                    v[j]
                )));
            }
        }
        Ok(DhTable { d, a, alpha, theta })
    }

    /// The UR3's nominal table (UR's published values).
    #[must_use]
    pub fn ur3() -> Self {
        DhTable {
            d: [0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819],
            a: [0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0],
            alpha: UR_ALPHA,
            theta: [0.0; 6],
        }
    }

    /// True when the closed form is exact for this table (`d2 = d3 = 0`, `a1 = a4 = a5 = a6 = 0`, the
    /// nominal twists, no angle offsets).
    #[must_use]
    pub fn has_nominal_structure(&self) -> bool {
        let zero = [
            self.d[1], self.d[2], self.a[0], self.a[3], self.a[4], self.a[5],
        ];
        zero.iter()
            .chain(self.theta.iter())
            .all(|v| v.abs() < 1e-12)
            && self
                .alpha
                .iter()
                .zip(UR_ALPHA.iter())
                .all(|(x, y)| (x - y).abs() < 1e-12)
    }

    /// The flange pose `T_base_flange` for joints `q` (the chain in plain floats, as the Python
    /// `DHParameters.forward`).
    #[must_use]
    pub fn forward(&self, q: &[f64; 6]) -> Mat4 {
        let (mut r00, mut r01, mut r02, mut px) = (1.0, 0.0, 0.0, 0.0);
        let (mut r10, mut r11, mut r12, mut py) = (0.0, 1.0, 0.0, 0.0);
        let (mut r20, mut r21, mut r22, mut pz) = (0.0, 0.0, 1.0, 0.0);
        for i in 0..6 {
            let th = q[i] + self.theta[i];
            let (ct, st) = (th.cos(), th.sin());
            let (ca, sa) = (self.alpha[i].cos(), self.alpha[i].sin());
            let (a, d) = (self.a[i], self.d[i]);
            let (b00, b01, b02, b03) = (ct, -st * ca, st * sa, a * ct);
            let (b10, b11, b12, b13) = (st, ct * ca, -ct * sa, a * st);
            let (b21, b22) = (sa, ca);
            (r00, r01, r02, px) = (
                r00 * b00 + r01 * b10,
                r00 * b01 + r01 * b11 + r02 * b21,
                r00 * b02 + r01 * b12 + r02 * b22,
                r00 * b03 + r01 * b13 + r02 * d + px,
            );
            (r10, r11, r12, py) = (
                r10 * b00 + r11 * b10,
                r10 * b01 + r11 * b11 + r12 * b21,
                r10 * b02 + r11 * b12 + r12 * b22,
                r10 * b03 + r11 * b13 + r12 * d + py,
            );
            (r20, r21, r22, pz) = (
                r20 * b00 + r21 * b10,
                r20 * b01 + r21 * b11 + r22 * b21,
                r20 * b02 + r21 * b12 + r22 * b22,
                r20 * b03 + r21 * b13 + r22 * d + pz,
            );
        }
        [
            [r00, r01, r02, px],
            [r10, r11, r12, py],
            [r20, r21, r22, pz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// The DH frames 1..6 (the last: the flange) in the base frame, as the Python `DHParameters.frames`
    /// (a product of the six row matrices).
    #[must_use]
    pub fn frames(&self, q: &[f64; 6]) -> [Mat4; 6] {
        let mut out = [IDENTITY; 6];
        let mut t = IDENTITY;
        for i in 0..6 {
            let row = dh_row(self.d[i], self.a[i], self.alpha[i], q[i] + self.theta[i]);
            t = mul4(&t, &row);
            out[i] = t;
        }
        out
    }
}

fn dh_row(d: f64, a: f64, alpha: f64, theta: f64) -> Mat4 {
    let (ct, st) = (theta.cos(), theta.sin());
    let (ca, sa) = (alpha.cos(), alpha.sin());
    [
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// `a @ b` of two homogeneous transforms (sums in index order).
fn mul4(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            out[i][j] =
                a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] + a[i][3] * b[3][j];
        }
    }
    out
}

/// The geometric Jacobian (linear rows first) of the flange from the DH frames (joint `i` turns about the
/// z axis of frame `i - 1`).
fn jacobian_of(fr: &[Mat4; 6]) -> [[f64; 6]; 6] {
    let mut axes = [[0.0, 0.0, 1.0]; 6];
    let mut origins = [[0.0; 3]; 6];
    for i in 1..6 {
        axes[i] = [fr[i - 1][0][2], fr[i - 1][1][2], fr[i - 1][2][2]];
        origins[i] = [fr[i - 1][0][3], fr[i - 1][1][3], fr[i - 1][2][3]];
    }
    let tip = [fr[5][0][3], fr[5][1][3], fr[5][2][3]];
    let mut jac = [[0.0; 6]; 6];
    for i in 0..6 {
        let z = axes[i];
        let arm = [
            tip[0] - origins[i][0],
            tip[1] - origins[i][1],
            tip[2] - origins[i][2],
        ];
        jac[0][i] = z[1] * arm[2] - z[2] * arm[1];
        jac[1][i] = z[2] * arm[0] - z[0] * arm[2];
        jac[2][i] = z[0] * arm[1] - z[1] * arm[0];
        jac[3][i] = z[0];
        jac[4][i] = z[1];
        jac[5][i] = z[2];
    }
    jac
}

/// `A x = b` by LU with partial pivoting (LAPACK's `dgesv` scheme); None for an exactly singular matrix
/// (where `numpy.linalg.solve` raises).
fn solve6(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> Option<[f64; 6]> {
    for k in 0..6 {
        let mut p = k;
        let mut big = a[k][k].abs();
        for i in k + 1..6 {
            if a[i][k].abs() > big {
                big = a[i][k].abs();
                p = i;
            }
        }
        if a[p][k] == 0.0 {
            return None;
        }
        if p != k {
            a.swap(p, k);
            b.swap(p, k);
        }
        let inv = 1.0 / a[k][k];
        for i in k + 1..6 {
            let f = a[i][k] * inv;
            a[i][k] = f;
            for j in k + 1..6 {
                a[i][j] -= f * a[k][j];
            }
            b[i] -= f * b[k];
        }
    }
    let mut x = [0.0; 6];
    for i in (0..6).rev() {
        let mut s = b[i];
        for j in i + 1..6 {
            s -= a[i][j] * x[j];
        }
        x[i] = s / a[i][i];
    }
    Some(x)
}

/// Unit quaternion `[qx, qy, qz, qw]` (`qw >= 0`) of a rotation matrix (Shepperd's method, as
/// `metadp_deploy.transforms.matrix_to_quat`).
fn quat_from_matrix(m: &Mat3) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
            0.25 * s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[2][1] - m[1][2]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
            (m[0][2] - m[2][0]) / s,
        ]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
            (m[1][0] - m[0][1]) / s,
        ]
    };
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let mut q = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
    if q[3] < 0.0 {
        q = [-q[0], -q[1], -q[2], -q[3]];
    }
    q
}

/// Rotation vector (angle in [0, π]) of a unit quaternion.
fn quat_to_rotvec(q: [f64; 4]) -> [f64; 3] {
    let qq = if q[3] >= 0.0 {
        q
    } else {
        [-q[0], -q[1], -q[2], -q[3]]
    };
    let s = (qq[0] * qq[0] + qq[1] * qq[1] + qq[2] * qq[2]).sqrt();
    if s < 1e-12 {
        return [2.0 * qq[0], 2.0 * qq[1], 2.0 * qq[2]];
    }
    let angle = 2.0 * s.atan2(qq[3]);
    [qq[0] / s * angle, qq[1] / s * angle, qq[2] / s * angle]
}

/// C's `fmod(a, b)` for `b > 0`: exact, so `|a| < 2b` (every call here) takes the exact shortcut
/// (`|a| - b` is exact for `b <= |a| < 2b`, Sterbenz), bit for bit the libm result at a fraction of its cost.
fn fmod(a: f64, b: f64) -> f64 {
    let x = a.abs();
    if x < b {
        a
    } else if x < 2.0 * b {
        (x - b).copysign(a)
    } else {
        a % b
    }
}

/// Python's (and numpy's) float `a % b` for `b > 0`: the sign of `b`.
fn py_mod(a: f64, b: f64) -> f64 {
    let m = fmod(a, b);
    if m == 0.0 {
        0.0_f64.copysign(b)
    } else if (b < 0.0) == (m < 0.0) {
        m
    } else {
        m + b
    }
}

/// Python's `max(-1.0, min(1.0, x))` (a NaN becomes 1.0, as there).
fn py_clip_unit(x: f64) -> f64 {
    let m = if x < 1.0 { x } else { 1.0 };
    if m > -1.0 {
        m
    } else {
        -1.0
    }
}

/// `q` shifted by a multiple of 2π to the equivalent nearest `near`, joint by joint.
fn shift_near(q: &[f64; 6], near: &[f64; 6]) -> [f64; 6] {
    std::array::from_fn(|j| near[j] + py_mod(q[j] - near[j] + PI, TWO_PI) - PI)
}

fn largest_difference(q: &[f64; 6], near: &[f64; 6]) -> f64 {
    let mut m = f64::NEG_INFINITY;
    for j in 0..6 {
        let d = (q[j] - near[j]).abs();
        // numpy's max: a NaN wins
        if d > m || d.is_nan() {
            m = d;
            if d.is_nan() {
                break;
            }
        }
    }
    m
}

fn inside(q: &[f64; 6], lower: &[f64; 6], upper: &[f64; 6]) -> bool {
    (0..6).all(|j| q[j] >= lower[j] - LIMIT_SLACK && q[j] <= upper[j] + LIMIT_SLACK)
}

/// Closed-form solutions of a UR arm (at most 8, each joint in [-π, π)), in the order of the Python
/// `ur_ik_candidates`; the count is 0 when the pose is out of reach. Exact for a nominal table; for a
/// calibrated one they are the seeds of [`refine`].
#[must_use]
pub fn candidates(dh: &DhTable, t: &Mat4) -> ([[f64; 6]; 8], usize) {
    let mut out = [[0.0; 6]; 8];
    let mut n = 0;
    let (d1, a2, a3, d5, d6) = (dh.d[0], dh.a[1], dh.a[2], dh.d[4], dh.d[5]);
    let d4 = dh.d[1] + dh.d[2] + dh.d[3];
    let p5x = t[0][3] - d6 * t[0][2];
    let p5y = t[1][3] - d6 * t[1][2];
    let r = p5x.hypot(p5y);
    if r < d4.abs() - 1e-12 || r < 1e-12 {
        return (out, 0);
    }
    let psi = p5y.atan2(p5x);
    let phi = py_clip_unit(d4 / r).acos();
    let [r00, r01, r02, px] = t[0];
    let [r10, r11, r12, py] = t[1];
    let [r20, r21, r22, pz] = t[2];
    for s1 in [1.0, -1.0] {
        let q1 = psi + s1 * phi + PI / 2.0;
        let (c1, sn1) = (q1.cos(), q1.sin());
        let c5 = (px * sn1 - py * c1 - d4) / d6;
        if c5.abs() > 1.0 + 1e-9 {
            continue;
        }
        let base5 = py_clip_unit(c5).acos();
        for s5 in [1.0, -1.0] {
            let q5 = s5 * base5;
            let (sin5, cos5) = (q5.sin(), q5.cos());
            let q6 = if sin5.abs() < 1e-10 {
                0.0
            } else {
                ((-r01 * sn1 + r11 * c1) / sin5).atan2((r00 * sn1 - r10 * c1) / sin5)
            };
            let (c6, sn6) = (q6.cos(), q6.sin());
            // joints 2-4 are parallel: a planar two-link problem for the origin of frame 3 in frame 1, and
            // the direction of frame 4's x axis there
            let x04x = -sin5 * (r02 * c1 + r12 * sn1)
                - cos5 * (sn6 * (r01 * c1 + r11 * sn1) - c6 * (r00 * c1 + r10 * sn1));
            let x04y = cos5 * (r20 * c6 - r21 * sn6) - r22 * sin5;
            let p13x = d5 * (sn6 * (r00 * c1 + r10 * sn1) + c6 * (r01 * c1 + r11 * sn1))
                - d6 * (r02 * c1 + r12 * sn1)
                + px * c1
                + py * sn1;
            let p13y = pz - d1 - d6 * r22 + d5 * (r21 * c6 + r20 * sn6);
            let c3 = (p13x * p13x + p13y * p13y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3);
            if c3.abs() > 1.0 + 1e-9 {
                continue;
            }
            let base3 = py_clip_unit(c3).acos();
            for s3 in [1.0, -1.0] {
                let q3 = s3 * base3;
                let (k1, k2) = (a2 + a3 * q3.cos(), a3 * q3.sin());
                let q2 = (k1 * p13y - k2 * p13x).atan2(k1 * p13x + k2 * p13y);
                let (c23, s23) = ((q2 + q3).cos(), (q2 + q3).sin());
                let q4 = (c23 * x04y - s23 * x04x).atan2(x04x * c23 + x04y * s23);
                let q = [q1, q2, q3, q4, q5, q6];
                out[n] = std::array::from_fn(|j| py_mod(q[j] - dh.theta[j] + PI, TWO_PI) - PI);
                n += 1;
            }
        }
    }
    (out, n)
}

/// Newton's method on the exact forward kinematics of `dh` from `seed`: the joints whose flange pose is
/// within `tolerance` (metres and rad) of `t`, or None when it does not converge in `max_iterations` or
/// meets an exactly singular Jacobian.
#[must_use]
pub fn refine(
    dh: &DhTable,
    t: &Mat4,
    seed: &[f64; 6],
    tolerance: f64,
    max_iterations: usize,
) -> Option<[f64; 6]> {
    let mut q = *seed;
    for _ in 0..max_iterations {
        let fr = dh.frames(&q);
        let cur = &fr[5];
        // rotation error: T[:3, :3] @ cur[:3, :3]^T
        let rel: Mat3 = std::array::from_fn(|i| {
            std::array::from_fn(|j| t[i][0] * cur[j][0] + t[i][1] * cur[j][1] + t[i][2] * cur[j][2])
        });
        let rv = quat_to_rotvec(quat_from_matrix(&rel));
        let err = [
            t[0][3] - cur[0][3],
            t[1][3] - cur[1][3],
            t[2][3] - cur[2][3],
            rv[0],
            rv[1],
            rv[2],
        ];
        if err.iter().all(|e| e.abs() < tolerance) {
            return Some(q);
        }
        let dq = solve6(jacobian_of(&fr), err)?;
        q = std::array::from_fn(|j| q[j] + dq[j]);
    }
    None
}

/// The joints reaching `t` that lie closest to `near` within `[lower, upper]` (the Python `ur_closest_ik`),
/// or None.
#[must_use]
pub fn closest(
    dh: &DhTable,
    t: &Mat4,
    near: &[f64; 6],
    lower: &[f64; 6],
    upper: &[f64; 6],
) -> Option<[f64; 6]> {
    closest_with(dh, dh.has_nominal_structure(), t, near, lower, upper).0
}

/// [`closest`] for a table whose structure is known, and whether the closed form found any solution.
fn closest_with(
    dh: &DhTable,
    exact: bool,
    t: &Mat4,
    near: &[f64; 6],
    lower: &[f64; 6],
    upper: &[f64; 6],
) -> (Option<[f64; 6]>, bool) {
    let (cands, n) = candidates(dh, t);
    let mut best: Option<[f64; 6]> = None;
    let mut best_d = f64::INFINITY;
    for c in &cands[..n] {
        let c = shift_near(c, near);
        if !inside(&c, lower, upper) {
            continue;
        }
        let d = largest_difference(&c, near);
        // numpy's argmin: the first minimum (a NaN would win; none arises from finite input)
        if best.is_none() || d < best_d || (d.is_nan() && !best_d.is_nan()) {
            best = Some(c);
            best_d = d;
        }
    }
    if let (Some(b), false) = (best, exact) {
        best = refine(dh, t, &b, REFINE_TOLERANCE, REFINE_ITERATIONS)
            .map(|r| shift_near(&r, near))
            .filter(|r| inside(r, lower, upper));
        best_d = best.map_or(f64::INFINITY, |b| largest_difference(&b, near));
    }
    if best.is_none() || best_d > IK_BRANCH_CHECK {
        if let Some(local) = refine(dh, t, near, REFINE_TOLERANCE, REFINE_ITERATIONS) {
            if inside(&local, lower, upper) && largest_difference(&local, near) < best_d {
                best = Some(local);
            }
        }
    }
    (best, n > 0)
}

/// Why a sample has no acceptable solution (the Python `IKError.reason`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    Unreachable,
    JointLimits,
    Singular,
    BranchSwitch,
    JointJump,
}

impl Reason {
    /// The reason's key, as the Python `IKError.reason`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::Unreachable => "unreachable",
            Reason::JointLimits => "joint_limits",
            Reason::Singular => "singular",
            Reason::BranchSwitch => "branch_switch",
            Reason::JointJump => "joint_jump",
        }
    }
}

/// The first sample without an acceptable solution.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    /// Index of the sample in the path.
    pub index: usize,
    pub reason: Reason,
    /// The Python `IKError`'s message for this sample.
    pub message: String,
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "sample {}: {}", self.index, self.message)
    }
}

/// A solved path: the joints of the samples before the first failure (all of them without one).
#[derive(Debug, Clone, PartialEq)]
pub struct PathSolution {
    pub qs: Vec<[f64; 6]>,
    pub failure: Option<Failure>,
}

/// Configuration signs (shoulder, elbow, wrist), 0 where undefined.
type Branch = [i8; 3];

/// The UR solver with its limits, thresholds and transforms (the Python `URKinematics`).
#[derive(Debug, Clone, PartialEq)]
pub struct UrIk {
    dh: DhTable,
    exact: bool,
    lower: [f64; 6],
    upper: [f64; 6],
    max_joint_step: f64,
    wrist_singularity: f64,
    elbow_singularity: f64,
    shoulder_singularity: f64,
    base_world: Mat4,
    tcp_flange: Mat4,
}

/// The thresholds of [`UrIk`] (the Python `URKinematics` arguments of the same names).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Thresholds {
    /// Largest accepted joint change from the previous joints, rad (> 0).
    pub max_joint_step: f64,
    /// Minimum `|sin q5|`.
    pub wrist_singularity: f64,
    /// Minimum `|sin q3|`.
    pub elbow_singularity: f64,
    /// Minimum distance of the wrist centre from the base's z axis, metres.
    pub shoulder_singularity: f64,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds {
            max_joint_step: 0.5,
            wrist_singularity: 0.05,
            elbow_singularity: 0.05,
            shoulder_singularity: 0.03,
        }
    }
}

fn check_transform(name: &str, m: &Mat4) -> Result<(), Error> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(value(format!("{name}: the transform contains NaN or inf")));
    }
    if m[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(value(format!(
            "{name}: the last row must be [0, 0, 0, 1], got {:?}",
            m[3]
        )));
    }
    Ok(())
}

impl UrIk {
    /// A solver on `dh` within `[lower, upper]`. `base_world` is `T_base_world` (the inverse of the
    /// kinematic base's pose in the world frame) and `tcp_flange` is `T_tcp_flange` (the inverse of the tool
    /// transform): a TCP pose `T` in the world frame is the flange pose `base_world @ T @ tcp_flange`.
    pub fn new(
        dh: DhTable,
        lower: [f64; 6],
        upper: [f64; 6],
        thresholds: Thresholds,
        base_world: Mat4,
        tcp_flange: Mat4,
    ) -> Result<Self, Error> {
        let dh = DhTable::new(dh.d, dh.a, dh.alpha, dh.theta)?;
        for j in 0..6 {
            if !(lower[j].is_finite() && upper[j].is_finite()) {
                return Err(value(format!(
                    "limits: joint {j} needs finite limits, got {} .. {}",
                    lower[j], upper[j]
                )));
            }
        }
        let th = thresholds;
        if !(th.max_joint_step.is_finite() && th.max_joint_step > 0.0) {
            return Err(value(format!(
                "max_joint_step: expected a positive number, got {}",
                th.max_joint_step
            )));
        }
        for (name, v) in [
            ("wrist_singularity", th.wrist_singularity),
            ("elbow_singularity", th.elbow_singularity),
            ("shoulder_singularity", th.shoulder_singularity),
        ] {
            if !v.is_finite() {
                return Err(value(format!("{name}: expected a finite number, got {v}")));
            }
        }
        check_transform("T_base_world", &base_world)?;
        check_transform("T_tcp_flange", &tcp_flange)?;
        Ok(UrIk {
            exact: dh.has_nominal_structure(),
            dh,
            lower,
            upper,
            max_joint_step: th.max_joint_step,
            wrist_singularity: th.wrist_singularity,
            elbow_singularity: th.elbow_singularity,
            shoulder_singularity: th.shoulder_singularity,
            base_world,
            tcp_flange,
        })
    }

    /// The flange pose in the base frame of a TCP pose `[x, y, z, qx, qy, qz, qw]` in the world frame (the
    /// quaternion normalised twice, as the Python `check_pose` and `quat_to_matrix` do).
    fn flange_of(&self, pose: &[f64; 7]) -> Mat4 {
        let [px, py, pz, x0, y0, z0, w0] = *pose;
        let n0 = (x0 * x0 + y0 * y0 + z0 * z0 + w0 * w0).sqrt();
        let (x1, y1, z1, w1) = (x0 / n0, y0 / n0, z0 / n0, w0 / n0);
        let n = (x1 * x1 + y1 * y1 + z1 * z1 + w1 * w1).sqrt();
        let (x, y, z, w) = (x1 / n, y1 / n, z1 / n, w1 / n);
        let t = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - z * w),
                2.0 * (x * z + y * w),
                px,
            ],
            [
                2.0 * (x * y + z * w),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - x * w),
                py,
            ],
            [
                2.0 * (x * z - y * w),
                2.0 * (y * z + x * w),
                1.0 - 2.0 * (x * x + y * y),
                pz,
            ],
            [0.0, 0.0, 0.0, 1.0],
        ];
        mul4(&mul4(&self.base_world, &t), &self.tcp_flange)
    }

    /// The wrist centre (origin of DH frame 5) of joints `q`, in the base frame.
    fn wrist_centre(&self, q: &[f64; 6]) -> [f64; 3] {
        let t = self.dh.forward(q);
        let d6 = self.dh.d[5];
        [
            t[0][3] - d6 * t[0][2],
            t[1][3] - d6 * t[1][2],
            t[2][3] - d6 * t[2][2],
        ]
    }

    fn branch_with(&self, q: &[f64; 6], wc: &[f64; 3]) -> Branch {
        let side = wc[0] * q[0].sin() + wc[1] * -q[0].cos();
        let sgn = |v: f64, eps: f64| -> i8 {
            if v.abs() < eps {
                0
            } else if v > 0.0 {
                1
            } else {
                -1
            }
        };
        [
            sgn(side, self.shoulder_singularity),
            sgn(q[2].sin(), self.elbow_singularity),
            sgn(q[4].sin(), self.wrist_singularity),
        ]
    }

    /// Configuration signs `(shoulder, elbow, wrist)` of joints `q` (the Python `URKinematics.branch`).
    #[must_use]
    pub fn branch(&self, q: &[f64; 6]) -> [i8; 3] {
        self.branch_with(q, &self.wrist_centre(q))
    }

    /// One sample: the solution for the flange pose `t` from `near` (whose branch is `want`), with its
    /// branch, or the reason and message of the Python `IKError`.
    fn solve_one(
        &self,
        t: &Mat4,
        near: &[f64; 6],
        want: Branch,
    ) -> Result<([f64; 6], Branch), (Reason, String)> {
        let (best, any) = closest_with(&self.dh, self.exact, t, near, &self.lower, &self.upper);
        let Some(q) = best else {
            return Err(if any {
                (
                    Reason::JointLimits,
                    "every IK solution lies outside the joint limits".to_owned(),
                )
            } else {
                (
                    Reason::Unreachable,
                    "pose is out of the arm's reach (no analytic IK solution)".to_owned(),
                )
            });
        };
        let s5 = q[4].sin().abs();
        if s5 < self.wrist_singularity {
            return Err((
                Reason::Singular,
                format!("wrist singularity: |sin(q5)| = {s5:.4}"),
            ));
        }
        let s3 = q[2].sin().abs();
        if s3 < self.elbow_singularity {
            return Err((
                Reason::Singular,
                format!("elbow singularity: |sin(q3)| = {s3:.4}"),
            ));
        }
        let wc = self.wrist_centre(&q);
        let r = (wc[0] * wc[0] + wc[1] * wc[1]).sqrt();
        if r < self.shoulder_singularity {
            return Err((
                Reason::Singular,
                format!(
                    "shoulder singularity: wrist centre {:.1} mm from the base axis",
                    r * 1000.0
                ),
            ));
        }
        let got = self.branch_with(&q, &wc);
        for (k, name) in ["shoulder", "elbow", "wrist"].iter().enumerate() {
            if want[k] != 0 && got[k] != want[k] {
                return Err((
                    Reason::BranchSwitch,
                    format!(
                        "the closest IK solution flips the {name} configuration ({:+} → {:+})",
                        want[k], got[k]
                    ),
                ));
            }
        }
        // numpy's argmax: the first largest step
        let mut j = 0;
        for i in 1..6 {
            if (q[i] - near[i]).abs() > (q[j] - near[j]).abs() {
                j = i;
            }
        }
        let step = (q[j] - near[j]).abs();
        if step > self.max_joint_step {
            return Err((
                Reason::JointJump,
                format!(
                    "IK solution moves joint {j} by {step:.3} rad from the current joints (limit {:.3} rad)",
                    self.max_joint_step
                ),
            ));
        }
        Ok((q, got))
    }

    fn solve_flanges<I>(&self, flanges: I, len: usize, q_start: &[f64; 6]) -> PathSolution
    where
        I: Iterator<Item = Mat4>,
    {
        let mut qs = Vec::with_capacity(len);
        let mut q = *q_start;
        let mut want = self.branch(&q);
        for (index, t) in flanges.enumerate() {
            match self.solve_one(&t, &q, want) {
                Ok((next, got)) => {
                    qs.push(next);
                    q = next;
                    want = got;
                }
                Err((reason, message)) => {
                    return PathSolution {
                        qs,
                        failure: Some(Failure {
                            index,
                            reason,
                            message,
                        }),
                    }
                }
            }
        }
        PathSolution { qs, failure: None }
    }

    /// The IK of a path of TCP poses in the world frame `(n, 7)` from `q_start`, each sample from the
    /// previous one's solution.
    ///
    /// Errors (before anything is solved): a pose or `q_start` that is not finite, or a quaternion whose
    /// norm differs from 1 by more than 1e-3 (the Python `check_pose`).
    pub fn solve_path(
        &self,
        poses: &[[f64; 7]],
        q_start: &[f64; 6],
    ) -> Result<PathSolution, Error> {
        check_start(q_start)?;
        for (i, p) in poses.iter().enumerate() {
            if let Some(j) = p.iter().position(|v| !v.is_finite()) {
                return Err(value(format!(
                    "poses: sample {i} has a NaN or inf (entry {j}: {})",
                    p[j]
                )));
            }
            let n = (p[3] * p[3] + p[4] * p[4] + p[5] * p[5] + p[6] * p[6]).sqrt();
            if (n - 1.0).abs() > 1e-3 {
                return Err(value(format!(
                    "poses: sample {i}'s quaternion norm must be 1 (±0.001), got {n:.6}"
                )));
            }
        }
        Ok(self.solve_flanges(
            poses.iter().map(|p| self.flange_of(p)),
            poses.len(),
            q_start,
        ))
    }

    /// The IK of a path of flange poses in the kinematic base frame (the transforms are not applied).
    pub fn solve_flange_path(
        &self,
        flanges: &[Mat4],
        q_start: &[f64; 6],
    ) -> Result<PathSolution, Error> {
        check_start(q_start)?;
        if let Some(i) = flanges
            .iter()
            .position(|m| m.iter().flatten().any(|v| !v.is_finite()))
        {
            return Err(value(format!("flanges: sample {i} has a NaN or inf")));
        }
        Ok(self.solve_flanges(flanges.iter().copied(), flanges.len(), q_start))
    }
}

fn check_start(q: &[f64; 6]) -> Result<(), Error> {
    if q.iter().any(|v| !v.is_finite()) {
        return Err(value(format!("q_start: contains NaN or inf: {q:?}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const Q: [f64; 6] = [0.1, -1.2, 1.3, -1.5, -1.4, 0.3];
    const LO: [f64; 6] = [-TWO_PI, -TWO_PI, -PI, -TWO_PI, -TWO_PI, -TWO_PI];
    const HI: [f64; 6] = [TWO_PI, TWO_PI, PI, TWO_PI, TWO_PI, TWO_PI];

    fn calibrated() -> DhTable {
        let mut dh = DhTable::ur3();
        dh.d[1] += 0.002;
        dh.a[0] += 0.001;
        dh.a[1] -= 0.0015;
        dh.alpha[3] += 0.002;
        dh.theta[2] -= 0.003;
        dh.theta[5] += 0.001;
        dh
    }

    fn ik(dh: DhTable) -> UrIk {
        UrIk::new(dh, LO, HI, Thresholds::default(), IDENTITY, IDENTITY).unwrap()
    }

    fn pose_of(t: &Mat4) -> [f64; 7] {
        let rot = [
            [t[0][0], t[0][1], t[0][2]],
            [t[1][0], t[1][1], t[1][2]],
            [t[2][0], t[2][1], t[2][2]],
        ];
        let q = quat_from_matrix(&rot);
        [t[0][3], t[1][3], t[2][3], q[0], q[1], q[2], q[3]]
    }

    fn max_diff(a: &[f64; 6], b: &[f64; 6]) -> f64 {
        largest_difference(a, b)
    }

    #[test]
    fn ur3_forward_matches_the_published_test_vector() {
        let t = DhTable::ur3().forward(&[0.0; 6]);
        assert!((t[0][3] - -0.45690).abs() < 1e-5);
        assert!((t[1][3] - -0.19425).abs() < 1e-5);
        assert!((t[2][3] - 0.06655).abs() < 1e-5);
        let f = DhTable::ur3().frames(&Q)[5];
        let g = DhTable::ur3().forward(&Q);
        for i in 0..4 {
            for j in 0..4 {
                assert!((f[i][j] - g[i][j]).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn the_closed_form_finds_the_configuration_it_came_from() {
        let dh = DhTable::ur3();
        assert!(dh.has_nominal_structure());
        let (c, n) = candidates(&dh, &dh.forward(&Q));
        assert!((1..=8).contains(&n));
        assert!(c[..n].iter().any(|s| max_diff(s, &Q) < 1e-9));
        for s in &c[..n] {
            let f = dh.forward(s);
            let g = dh.forward(&Q);
            for i in 0..3 {
                for j in 0..4 {
                    assert!((f[i][j] - g[i][j]).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn a_calibrated_table_is_solved_on_its_exact_model() {
        let dh = calibrated();
        assert!(!dh.has_nominal_structure());
        let t = dh.forward(&Q);
        let near: [f64; 6] = std::array::from_fn(|j| Q[j] + 0.01);
        let q = closest(&dh, &t, &near, &LO, &HI).unwrap();
        assert!(max_diff(&q, &Q) < 1e-9, "{q:?}");
        // the closed form of the nominal part alone misses the pose by millimetres
        let (c, n) = candidates(&dh, &t);
        let nominal_best = c[..n]
            .iter()
            .map(|s| max_diff(s, &Q))
            .fold(f64::INFINITY, f64::min);
        assert!(nominal_best > 1e-4);
    }

    #[test]
    fn shifts_follow_python_modulo() {
        assert_eq!(py_mod(-1.0, TWO_PI), -1.0 + TWO_PI);
        assert_eq!(py_mod(7.0, TWO_PI), 7.0 % TWO_PI);
        assert_eq!(py_mod(-0.0, TWO_PI).to_bits(), 0.0_f64.to_bits());
        let near = [6.0, -6.0, 0.0, 3.0, -3.0, 0.5];
        let q = [-0.2, 0.2, 0.1, -3.1, 3.1, 0.5 + TWO_PI];
        let s = shift_near(&q, &near);
        for j in 0..6 {
            assert!((s[j] - near[j]).abs() <= PI + 1e-12);
            let k = (s[j] - q[j]) / TWO_PI;
            assert!((k - k.round()).abs() < 1e-12);
        }
        for a in [
            0.0, -0.0, 1e-300, -1e-300, 3.0, -3.0, TWO_PI, -TWO_PI, 7.0, -7.0, 12.5, -12.5, 13.0,
            -13.0, 40.0, -40.0, 1e10, -1e10,
        ] {
            assert_eq!(fmod(a, TWO_PI).to_bits(), (a % TWO_PI).to_bits(), "{a}");
        }
        let mut x = 0.123_456_789_f64;
        for _ in 0..10_000 {
            x = (x * 1.618_033_988_749_895 + 0.377).rem_euclid(30.0) - 15.0;
            assert_eq!(fmod(x, TWO_PI).to_bits(), (x % TWO_PI).to_bits(), "{x}");
        }
        assert!(fmod(f64::NAN, TWO_PI).is_nan() && fmod(f64::INFINITY, TWO_PI).is_nan());
        assert_eq!(py_clip_unit(f64::NAN), 1.0);
        assert_eq!(py_clip_unit(-3.0), -1.0);
    }

    #[test]
    fn lu_solves_and_refuses_a_singular_matrix() {
        let mut a = [[0.0; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                a[i][j] = 1.0 / (1.0 + i as f64 + j as f64) + if i == j { 1.0 } else { 0.0 };
            }
        }
        let x_true = [1.0, -2.0, 0.5, 3.0, -1.5, 0.25];
        let b: [f64; 6] = std::array::from_fn(|i| (0..6).map(|j| a[i][j] * x_true[j]).sum());
        let x = solve6(a, b).unwrap();
        assert!(max_diff(&x, &x_true) < 1e-12);
        a[3] = a[1];
        a[5] = [0.0; 6];
        assert!(solve6(a, b).is_none());
    }

    fn straight_path(dh: &DhTable, q0: &[f64; 6], dp: [f64; 3], n: usize) -> Vec<[f64; 7]> {
        let t0 = dh.forward(q0);
        (1..=n)
            .map(|k| {
                let s = k as f64 / n as f64;
                let mut t = t0;
                for i in 0..3 {
                    t[i][3] += s * dp[i];
                }
                pose_of(&t)
            })
            .collect()
    }

    #[test]
    fn a_straight_line_is_solved_sample_by_sample() {
        for dh in [DhTable::ur3(), calibrated()] {
            let solver = ik(dh);
            let poses = straight_path(&dh, &Q, [0.05, -0.03, 0.04], 40);
            let sol = solver.solve_path(&poses, &Q).unwrap();
            assert!(sol.failure.is_none(), "{:?}", sol.failure);
            assert_eq!(sol.qs.len(), 40);
            let mut prev = Q;
            for (q, p) in sol.qs.iter().zip(&poses) {
                assert!(max_diff(q, &prev) < 0.1);
                let got = pose_of(&dh.forward(q));
                for k in 0..3 {
                    assert!((got[k] - p[k]).abs() < 1e-9);
                }
                prev = *q;
            }
        }
    }

    #[test]
    fn the_path_stops_at_the_first_unreachable_sample() {
        let dh = DhTable::ur3();
        let solver = ik(dh);
        let mut poses = straight_path(&dh, &Q, [0.01, 0.0, 0.0], 5);
        let mut far = poses[4];
        far[0] += 1.5;
        poses.insert(3, far);
        let sol = solver.solve_path(&poses, &Q).unwrap();
        let f = sol.failure.unwrap();
        assert_eq!(f.reason, Reason::Unreachable);
        assert_eq!(f.index, 3);
        assert_eq!(sol.qs.len(), 3);
        assert_eq!(
            f.to_string(),
            "sample 3: pose is out of the arm's reach (no analytic IK solution)"
        );
    }

    #[test]
    fn singular_branch_and_jump_failures_are_named() {
        let dh = DhTable::ur3();
        // wrist: the goal has q5 near 0
        let mut q = Q;
        q[4] = 0.01;
        let solver = ik(dh);
        let f = solver
            .solve_flange_path(&[dh.forward(&q)], &Q)
            .unwrap()
            .failure
            .unwrap();
        assert!(
            matches!(f.reason, Reason::Singular | Reason::JointJump),
            "{f:?}"
        );
        // a jump: a pose far from the start
        let mut far = Q;
        far[0] += 0.8;
        let f = solver
            .solve_flange_path(&[dh.forward(&far)], &Q)
            .unwrap()
            .failure
            .unwrap();
        assert_eq!(f.reason, Reason::JointJump);
        assert!(
            f.message
                .starts_with("IK solution moves joint 0 by 0.800 rad"),
            "{}",
            f.message
        );
        // a branch switch: from a configuration on the other elbow branch
        let loose = UrIk::new(
            dh,
            LO,
            HI,
            Thresholds {
                max_joint_step: 10.0,
                ..Thresholds::default()
            },
            IDENTITY,
            IDENTITY,
        )
        .unwrap();
        let (c, n) = candidates(&dh, &dh.forward(&Q));
        let other = c[..n]
            .iter()
            .find(|s| s[2].sin().signum() != Q[2].sin().signum())
            .unwrap();
        let mut start = *other;
        start[2] = -0.3_f64.copysign(other[2]);
        start[1] += 0.3;
        let sol = loose.solve_flange_path(&[dh.forward(&Q)], &start).unwrap();
        if let Some(f) = sol.failure {
            assert!(
                matches!(f.reason, Reason::BranchSwitch | Reason::Singular),
                "{f:?}"
            );
        }
    }

    #[test]
    fn bad_input_is_refused() {
        let solver = ik(DhTable::ur3());
        let mut p = pose_of(&DhTable::ur3().forward(&Q));
        assert!(solver.solve_path(&[p], &[f64::NAN; 6]).is_err());
        p[6] *= 1.5;
        assert!(solver.solve_path(&[p], &Q).is_err());
        p[6] = f64::NAN;
        assert!(solver.solve_path(&[p], &Q).is_err());
        let mut dh = DhTable::ur3();
        dh.d[0] = f64::INFINITY;
        assert!(UrIk::new(dh, LO, HI, Thresholds::default(), IDENTITY, IDENTITY).is_err());
        let mut bad = IDENTITY;
        bad[3][0] = 1.0;
        assert!(UrIk::new(DhTable::ur3(), LO, HI, Thresholds::default(), bad, IDENTITY).is_err());
        let th = Thresholds {
            max_joint_step: 0.0,
            ..Thresholds::default()
        };
        assert!(UrIk::new(DhTable::ur3(), LO, HI, th, IDENTITY, IDENTITY).is_err());
        assert!(solver.solve_path(&[], &Q).unwrap().qs.is_empty());
    }
}
