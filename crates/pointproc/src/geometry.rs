//! Camera intrinsics, rigid poses and axis-aligned boxes, validated once on construction.

use crate::error::{Error, Result};

/// Pinhole intrinsics in the OpenCV convention (x right, y down, z forward), from a 3×3 `K`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// `K[0][1]`; zero for every common camera.
    pub skew: f64,
}

impl Intrinsics {
    /// Validate a row-major 3×3 `K`: finite, `fx, fy > 0`, last row `[0, 0, 1]`, `K[1][0] == 0`.
    pub fn from_matrix(k: &[f64; 9]) -> Result<Self> {
        if k.iter().any(|v| !v.is_finite()) {
            return Err(Error::value(format!(
                "K: expected finite values, got {k:?}"
            )));
        }
        if k[0] <= 0.0 || k[4] <= 0.0 {
            return Err(Error::value(format!(
                "K: expected positive focal lengths fx=K[0,0] and fy=K[1,1], got fx={} fy={}",
                k[0], k[4]
            )));
        }
        if k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || (k[8] - 1.0).abs() > 1e-9 {
            return Err(Error::value(format!(
                "K: expected a pinhole matrix with K[1,0]=0 and last row [0, 0, 1], got {k:?}"
            )));
        }
        Ok(Intrinsics {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            skew: k[1],
        })
    }
}

/// A rigid transform `p_world = R · p_cam + t` (the camera-to-world pose).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Row-major rotation.
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
}

/// Largest translation component and depth, in metres, the kernels accept. With the ray slopes bounded
/// too ([`MAX_SLOPE`]) every world coordinate stays far inside the `f32` range (below ~1e28), so a
/// valid pixel never turns into an infinite or NaN point.
pub const MAX_COORD: f64 = 1e12;
/// Largest ray slope `|x/z|`, `|y/z|` over an image (a field of view short of 180° by 1e-13 rad).
pub const MAX_SLOPE: f64 = 1e15;

/// Tolerance of the orthonormality test on `R` (max abs entry of `RᵀR − I`, and `|det R − 1|`).
pub const ORTHONORMAL_TOL: f64 = 1e-4;

impl Pose {
    /// Validate a row-major 4×4 homogeneous matrix: finite, orthonormal rotation with det +1, last row
    /// `[0, 0, 0, 1]`, translation within ±[`MAX_COORD`].
    pub fn from_matrix(m: &[f64; 16]) -> Result<Self> {
        if m.iter().any(|v| !v.is_finite()) {
            return Err(Error::value(
                "T_world_cam: expected finite values, got NaN or inf".to_string(),
            ));
        }
        if m[12] != 0.0 || m[13] != 0.0 || m[14] != 0.0 || (m[15] - 1.0).abs() > 1e-9 {
            return Err(Error::value(format!(
                "T_world_cam: expected last row [0, 0, 0, 1], got [{}, {}, {}, {}]",
                m[12], m[13], m[14], m[15]
            )));
        }
        let r = [[m[0], m[1], m[2]], [m[4], m[5], m[6]], [m[8], m[9], m[10]]];
        let mut worst: f64 = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                worst = worst.max((dot - want).abs());
            }
        }
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        if worst > ORTHONORMAL_TOL || (det - 1.0).abs() > ORTHONORMAL_TOL {
            return Err(Error::value(format!(
                "T_world_cam: the rotation block is not orthonormal with det +1 (max |RᵀR−I| = {worst:.3e}, det = {det:.6})"
            )));
        }
        let t = [m[3], m[7], m[11]];
        if t.iter().any(|v| v.abs() > MAX_COORD) {
            return Err(Error::value(format!(
                "T_world_cam: expected a translation within ±{MAX_COORD:e} m, got {t:?}"
            )));
        }
        Ok(Pose { r, t })
    }

    /// The identity pose.
    #[must_use]
    pub fn identity() -> Self {
        Pose {
            r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            t: [0.0; 3],
        }
    }
}

/// An axis-aligned box `lo ≤ p ≤ hi` (inclusive on both faces).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub lo: [f32; 3],
    pub hi: [f32; 3],
}

impl Aabb {
    /// Validate: finite bounds (±inf allowed for an open side), `lo[i] < hi[i]` on every axis.
    pub fn new(lo: [f32; 3], hi: [f32; 3]) -> Result<Self> {
        for i in 0..3 {
            if lo[i].is_nan() || hi[i].is_nan() {
                return Err(Error::value(format!(
                    "box: bounds must not be NaN, got lo={lo:?} hi={hi:?}"
                )));
            }
            if lo[i] >= hi[i] {
                return Err(Error::value(format!(
                    "box: empty on axis {i} (expected lo < hi), got lo={lo:?} hi={hi:?}"
                )));
            }
        }
        Ok(Aabb { lo, hi })
    }

    /// Whether `p` lies inside (faces included). NaN coordinates are outside.
    #[inline(always)]
    #[must_use]
    pub fn contains(&self, x: f32, y: f32, z: f32) -> bool {
        (x >= self.lo[0])
            & (x <= self.hi[0])
            & (y >= self.lo[1])
            & (y <= self.hi[1])
            & (z >= self.lo[2])
            & (z <= self.hi[2])
    }
}
