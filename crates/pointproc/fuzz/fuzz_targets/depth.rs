//! Fuzzing of depth → world points: any depth image, intrinsics, camera pose, depth range and box either is
//! refused with an error or gives an organized map and a compact cloud that agree (the compact points are
//! the organized map's non-NaN pixels, bit for bit and in pixel order), and nothing panics.
//!
//! Input: 1 byte width, then little-endian `f32`s: fx fy cx cy, a quaternion (made a rotation; zero or
//! non-finite: identity), a translation, min/max depth, the box's lo and hi; then `u16` depths.
#![no_main]

use _pointproc::depth::{self, DepthFrame, DepthImage, Filter};
use _pointproc::geometry::{Aabb, Intrinsics, Pose};
use libfuzzer_sys::fuzz_target;

const FLOATS: usize = 4 + 4 + 3 + 2 + 6;

/// The 4×4 camera-to-world matrix of a (normalised) quaternion and a translation.
fn pose(q: [f64; 4], t: [f64; 3]) -> [f64; 16] {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [w, x, y, z] = if norm.is_finite() && norm > 1e-6 {
        q.map(|v| v / norm)
    } else {
        [1.0, 0.0, 0.0, 0.0]
    };
    [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        t[0],
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        t[1],
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
        t[2],
        0.0,
        0.0,
        0.0,
        1.0,
    ]
}

fuzz_target!(|data: &[u8]| {
    let Some((&width, rest)) = data.split_first() else {
        return;
    };
    if rest.len() < 4 * FLOATS {
        return;
    }
    let (head, body) = rest.split_at(4 * FLOATS);
    let v: Vec<f64> = head
        .chunks_exact(4)
        .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
        .collect();
    let depths: Vec<u16> = body
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    let w = usize::from(width % 32);
    let h = depths.len().checked_div(w).unwrap_or(0);
    let k = [v[0], 0.0, v[2], 0.0, v[1], v[3], 0.0, 0.0, 1.0];
    let t = pose([v[4], v[5], v[6], v[7]], [v[8], v[9], v[10]]);
    let (Ok(intr), Ok(pose)) = (Intrinsics::from_matrix(&k), Pose::from_matrix(&t)) else {
        return;
    };
    let Ok(frame) = DepthFrame::new(DepthImage::U16(&depths[..w * h]), w, h, intr, pose, 0.001) else {
        return;
    };
    let f = |i: usize| v[i] as f32;
    let bbox = Aabb::new([f(13), f(14), f(15)], [f(16), f(17), f(18)]).ok();
    let Ok(filter) = Filter::new(v[11], v[12], bbox) else {
        return;
    };
    let mut map = vec![0.0_f32; 3 * w * h];
    depth::organized(&frame, &filter, &mut map).expect("a valid frame gives a map");
    let cloud = depth::compact(&[frame], &filter);
    let kept: Vec<u32> = map
        .chunks_exact(3)
        .filter(|p| !p[0].is_nan())
        .flatten()
        .map(|v| v.to_bits())
        .collect();
    assert_eq!(cloud.points.len(), 3 * cloud.pixels.len());
    let got: Vec<u32> = cloud.points.iter().map(|v| v.to_bits()).collect();
    assert_eq!(got, kept);
});
