//! Axis-aligned box crop of a point list.

use rayon::prelude::*;

use crate::geometry::Aabb;
use crate::pool;

/// `mask[i]` is true when point `i` (of `points`, xyz interleaved) lies inside `bbox` (faces included).
#[must_use]
pub fn crop_box(points: &[f32], bbox: &Aabb) -> Vec<bool> {
    let n = points.len() / 3;
    let mut mask = vec![false; n];
    pool::install(|| {
        mask.par_chunks_mut(65_536)
            .zip(points.par_chunks(3 * 65_536))
            .for_each(|(m, p)| {
                for (mi, q) in m.iter_mut().zip(p.chunks_exact(3)) {
                    *mi = bbox.contains(q[0], q[1], q[2]);
                }
            });
    });
    mask
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faces_are_inside_and_nan_is_outside() {
        let b = Aabb::new([0.0; 3], [1.0; 3]).unwrap();
        let pts = [
            0.0,
            0.0,
            0.0,
            1.0,
            1.0,
            1.0,
            1.01,
            0.5,
            0.5,
            f32::NAN,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
        ];
        assert_eq!(crop_box(&pts, &b), vec![true, true, false, false, true]);
    }
}
