//! Differential fuzzing of farthest point sampling: on any cloud, including raw `f32` bit patterns (NaN,
//! ±inf, subnormals, ±3e38) and lattices full of ties, the bucket method returns exactly what the vanilla
//! reference returns (the same indices, or the same error), and neither panics.
//!
//! Input: 4 header bytes (k, start, flags), then the coordinates: raw little-endian `f32`s, or (flag bit 1)
//! one byte per coordinate mapped onto a small lattice.
#![no_main]

use _pointproc::fps::{farthest_point_sampling, Method};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((head, body)) = data.split_first_chunk::<4>() else {
        return;
    };
    let points: Vec<f32> = if head[3] & 2 != 0 {
        body.iter().map(|&b| f32::from(b % 8) * 0.25).collect()
    } else {
        body.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    let n = points.len() / 3;
    // Mostly valid arguments (to reach the sampling), sometimes not (to reach the checks).
    let k = usize::from(u16::from_le_bytes([head[0], head[1]])) % (n + 2);
    let start = usize::from(head[2]) % (n + 1);
    let skip = head[3] & 1 != 0;
    let bucket = farthest_point_sampling(&points, k, start, Method::Bucket, skip);
    let vanilla = farthest_point_sampling(&points, k, start, Method::Vanilla, skip);
    assert_eq!(bucket, vanilla, "n={n} k={k} start={start} skip={skip}");
});
