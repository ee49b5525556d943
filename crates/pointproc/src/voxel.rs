//! Voxel-grid downsampling: one centroid per occupied voxel, deterministic.

use crate::error::{Error, Result};

/// Centroids (xyz interleaved) of the points in each occupied voxel.
///
/// Voxel `(i, j, l)` holds the points with `floor((p − origin) / voxel_size) = (i, j, l)`, computed in
/// f64. `origin` defaults to the per-axis minimum of the finite points. Non-finite points are ignored.
/// The output is ordered by voxel index (x, then y, then z) and each centroid is summed in input order
/// in f64, so the result does not depend on threads or hashing.
pub fn voxel_downsample(
    points: &[f32],
    voxel_size: f64,
    origin: Option<[f32; 3]>,
) -> Result<Vec<f32>> {
    if !voxel_size.is_finite() || voxel_size <= 0.0 {
        return Err(Error::value(format!(
            "voxel_size: expected a positive finite number, got {voxel_size}"
        )));
    }
    let finite: Vec<usize> = points
        .chunks_exact(3)
        .enumerate()
        .filter(|(_, p)| p.iter().all(|v| v.is_finite()))
        .map(|(i, _)| i)
        .collect();
    if finite.is_empty() {
        return Ok(Vec::new());
    }
    let org: [f64; 3] = match origin {
        Some(o) => {
            if o.iter().any(|v| !v.is_finite()) {
                return Err(Error::value(format!(
                    "origin: expected finite values, got {o:?}"
                )));
            }
            [f64::from(o[0]), f64::from(o[1]), f64::from(o[2])]
        }
        None => {
            let mut lo = [f64::INFINITY; 3];
            for &i in &finite {
                for a in 0..3 {
                    lo[a] = lo[a].min(f64::from(points[3 * i + a]));
                }
            }
            lo
        }
    };
    let mut keyed: Vec<([i64; 3], usize)> = Vec::with_capacity(finite.len());
    for &i in &finite {
        let mut key = [0_i64; 3];
        for a in 0..3 {
            let c = ((f64::from(points[3 * i + a]) - org[a]) / voxel_size).floor();
            if !(-9.0e18..9.0e18).contains(&c) {
                return Err(Error::value(format!(
                    "voxel_size: {voxel_size} is too small for the extent of the cloud (voxel index overflow)"
                )));
            }
            key[a] = c as i64;
        }
        keyed.push((key, i));
    }
    keyed.sort_unstable();
    let mut out = Vec::new();
    let mut g = 0;
    while g < keyed.len() {
        let mut h = g;
        let mut sum = [0.0_f64; 3];
        while h < keyed.len() && keyed[h].0 == keyed[g].0 {
            let i = keyed[h].1;
            for a in 0..3 {
                sum[a] += f64::from(points[3 * i + a]);
            }
            h += 1;
        }
        let cnt = (h - g) as f64;
        out.extend(sum.iter().map(|s| (s / cnt) as f32));
        g = h;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centroids_per_voxel() {
        let pts = [
            0.1,
            0.1,
            0.1,
            0.3,
            0.3,
            0.3,
            1.5,
            0.0,
            0.0,
            f32::NAN,
            0.0,
            0.0,
        ];
        let out = voxel_downsample(&pts, 1.0, Some([0.0; 3])).unwrap();
        assert_eq!(out.len(), 6);
        assert!((out[0] - 0.2).abs() < 1e-6 && (out[3] - 1.5).abs() < 1e-6);
        assert!(voxel_downsample(&pts, 0.0, None).is_err());
        assert!(voxel_downsample(&pts, 1e-300, None).is_err());
    }
}
