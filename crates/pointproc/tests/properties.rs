//! Property tests on the pure core: the fast FPS equals the reference path, and no input makes any
//! kernel panic (every failure is an `Err` with a message).

use _pointproc::depth::{self, DepthFrame, DepthImage, Filter};
use _pointproc::fps::{farthest_point_sampling, Method};
use _pointproc::geometry::{Aabb, Intrinsics, Pose};
use _pointproc::voxel::voxel_downsample;
use proptest::prelude::*;

fn cloud(max: usize) -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(prop::array::uniform3(-100.0_f32..100.0), 1..max).prop_map(|v| v.concat())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn bucket_equals_vanilla(pts in cloud(3000), k_frac in 0.0_f64..1.0, start_frac in 0.0_f64..1.0) {
        let n = pts.len() / 3;
        let k = 1 + ((n - 1) as f64 * k_frac) as usize;
        let start = ((n - 1) as f64 * start_frac) as usize;
        let a = farthest_point_sampling(&pts, k, start, Method::Bucket, false).unwrap();
        let b = farthest_point_sampling(&pts, k, start, Method::Vanilla, false).unwrap();
        prop_assert_eq!(a, b);
    }

    #[test]
    fn quantised_clouds_with_ties(raw in prop::collection::vec(prop::array::uniform3(0_u8..6), 1..400), k in 1_usize..400) {
        let pts: Vec<f32> = raw.iter().flat_map(|p| p.map(f32::from)).collect();
        let k = k.min(raw.len());
        let a = farthest_point_sampling(&pts, k, 0, Method::Bucket, false).unwrap();
        let b = farthest_point_sampling(&pts, k, 0, Method::Vanilla, false).unwrap();
        prop_assert_eq!(a, b);
    }

    #[test]
    fn fps_never_panics(pts in prop::collection::vec(any::<f32>(), 0..90), k in 0_usize..40, start in 0_usize..40, skip in any::<bool>()) {
        let _ = farthest_point_sampling(&pts, k, start, Method::Bucket, skip);
        let _ = farthest_point_sampling(&pts, k, start, Method::Vanilla, skip);
    }

    #[test]
    fn depth_never_panics(
        d in prop::collection::vec(any::<u16>(), 0..64),
        w in 0_usize..10,
        k in prop::array::uniform9(any::<f64>()),
        t in prop::array::uniform16(-5.0_f64..5.0),
        lo in prop::array::uniform3(any::<f32>()),
        hi in prop::array::uniform3(any::<f32>()),
        range in (any::<f64>(), any::<f64>()),
    ) {
        let h = d.len().checked_div(w).unwrap_or(0);
        let Ok(intr) = Intrinsics::from_matrix(&k) else { return Ok(()) };
        let Ok(pose) = Pose::from_matrix(&t) else { return Ok(()) };
        let Ok(frame) = DepthFrame::new(DepthImage::U16(&d[..w * h]), w, h, intr, pose, 0.001) else { return Ok(()) };
        let bbox = Aabb::new(lo, hi).ok();
        let Ok(filter) = Filter::new(range.0, range.1, bbox) else { return Ok(()) };
        let mut out = vec![0.0; 3 * w * h];
        depth::organized(&frame, &filter, &mut out).unwrap();
        let c = depth::compact(&[frame], &filter);
        prop_assert_eq!(c.points.len(), 3 * c.pixels.len());
    }

    #[test]
    fn voxel_never_panics(pts in prop::collection::vec(any::<f32>(), 0..60), size in any::<f64>()) {
        let n = pts.len() / 3 * 3;
        let _ = voxel_downsample(&pts[..n], size, None);
    }
}

#[test]
fn identity_pose_is_valid() {
    assert!(Pose::from_matrix(&[
        1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0
    ])
    .is_ok());
}

mod feature_fps {
    use _pointproc::feature_fps::{farthest_point_sampling_features, Lanes, Shape};
    use _pointproc::isa::{self, Level};
    use proptest::prelude::*;

    /// The same call at the best kernel level and on the portable baseline code.
    fn both_levels(f: &[f32], s: Shape, k: usize, valid: Option<&[bool]>) -> (Vec<i64>, Vec<i64>) {
        let best = farthest_point_sampling_features(f, s, k, valid, Lanes::Eight).unwrap();
        isa::set_max_level(Level::Baseline);
        let base = farthest_point_sampling_features(f, s, k, valid, Lanes::Eight);
        isa::set_max_level(Level::Avx512);
        (best, base.unwrap())
    }

    fn tokens() -> impl Strategy<Value = (usize, usize, usize, Vec<f32>, Vec<bool>)> {
        (1_usize..3, 1_usize..120, 1_usize..70).prop_flat_map(|(b, n, d)| {
            (
                Just(b),
                Just(n),
                Just(d),
                prop::collection::vec(-50.0_f32..50.0, b * n * d),
                prop::collection::vec(prop::bool::weighted(0.8), b * n),
            )
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn vector_kernel_equals_portable_code((b, n, d, f, mut valid) in tokens(), k_frac in 0.0_f64..1.0) {
            let k = 1 + ((n - 1) as f64 * k_frac) as usize;
            for i in 0..b {
                valid[i * n] |= !valid[i * n..(i + 1) * n].iter().any(|&v| v);
            }
            let s = Shape { b, n, d };
            let (a, c) = both_levels(&f, s, k, None);
            prop_assert_eq!(a, c);
            let (a, c) = both_levels(&f, s, k, Some(&valid));
            prop_assert_eq!(&a, &c);
            for i in 0..b {
                prop_assert!(a[i * k..(i + 1) * k].iter().all(|&t| valid[i * n + t as usize]));
            }
            // Small integers: exact sums, ties everywhere.
            let q: Vec<f32> = f.iter().map(|x| (x / 25.0).round()).collect();
            let (a, c) = both_levels(&q, s, k, Some(&valid));
            prop_assert_eq!(a, c);
        }

        #[test]
        fn feature_fps_never_panics(
            f in prop::collection::vec(any::<f32>(), 0..200),
            b in 0_usize..3, n in 0_usize..20, d in 0_usize..12, k in 0_usize..25,
            valid in prop::option::of(prop::collection::vec(any::<bool>(), 0..40)),
            wide in any::<bool>(),
        ) {
            let lanes = if wide { Lanes::Sixteen } else { Lanes::Eight };
            let _ = farthest_point_sampling_features(&f, Shape { b, n, d }, k, valid.as_deref(), lanes);
        }
    }
}

mod preprocess_props {
    use _pointproc::depth::{self, DepthFrame, DepthImage, Filter};
    use _pointproc::geometry::{Intrinsics, Pose};
    use _pointproc::preprocess::{
        nearest_index, preprocess, CameraFrame, Fit, Geometry, Preprocess, Workspace,
    };
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// A resize equals the organized map of the whole frame, then the nearest gather, transposed,
        /// bit for bit (and RGB × float32(1/255)).
        #[test]
        fn resize_equals_organized_then_gather(
            w in 1_usize..24, h in 1_usize..24, ow in 1_usize..24, oh in 1_usize..24,
            seed in any::<u64>(), fx in 50.0_f64..900.0, cx in -5.0_f64..30.0, cy in -5.0_f64..30.0,
        ) {
            let mut s = seed;
            let mut next = || { s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407); (s >> 33) as u32 };
            let d: Vec<u16> = (0..w * h).map(|_| (next() % 4000) as u16).collect();
            let rgb: Vec<u8> = (0..3 * w * h).map(|_| (next() % 256) as u8).collect();
            let k = Intrinsics::from_matrix(&[fx, 0.0, cx, 0.0, fx * 1.1, cy, 0.0, 0.0, 1.0]).unwrap();
            let pose = Pose::from_matrix(&[0.0, 0.0, 1.0, 0.3, -1.0, 0.0, 0.0, 0.1, 0.0, -1.0, 0.0, 0.7, 0.0, 0.0, 0.0, 1.0]).unwrap();
            let frame = DepthFrame::new(DepthImage::U16(&d), w, h, k, pose, 0.001).unwrap();
            let cam = CameraFrame::new(&rgb, w, h, Geometry::Depth(frame)).unwrap();
            let p = Preprocess::new(oh, ow, Fit::Resize, 0.2, 3.0, None).unwrap();
            let mut rgb_o = vec![0.0; 3 * ow * oh];
            let mut xyz_o = vec![0.0; 3 * ow * oh];
            preprocess(&[cam], &p, &mut rgb_o, &mut xyz_o).unwrap();
            let mut full = vec![0.0; 3 * w * h];
            depth::organized(&frame, &Filter::new(0.2, 3.0, None).unwrap(), &mut full).unwrap();
            let (rows, cols) = (nearest_index(h, oh), nearest_index(w, ow));
            let inv = (1.0_f64 / 255.0) as f32;
            for r in 0..oh {
                for c in 0..ow {
                    let src = rows[r] * w + cols[c];
                    for a in 0..3 {
                        let o = a * ow * oh + r * ow + c;
                        prop_assert_eq!(xyz_o[o].to_bits(), full[3 * src + a].to_bits());
                        prop_assert_eq!(rgb_o[o], f32::from(rgb[3 * src + a]) * inv);
                    }
                }
            }
        }

        /// No input makes the preprocessing panic: every problem is an `Err`.
        #[test]
        fn preprocess_never_panics(
            w in 1_usize..12, h in 1_usize..12, ow in 0_usize..14, oh in 0_usize..14,
            crop in any::<bool>(), points in any::<bool>(),
            vals in prop::collection::vec(any::<f32>(), 0..500),
            lo in prop::array::uniform3(any::<f32>()), hi in prop::array::uniform3(any::<f32>()),
            range in (any::<f64>(), any::<f64>()),
        ) {
            let rgb = vec![7_u8; 3 * w * h];
            let geometry = if points {
                Geometry::Points(&vals[..vals.len().min(3 * w * h)])
            } else {
                let k = Intrinsics::from_matrix(&[300.0, 0.0, 4.0, 0.0, 300.0, 4.0, 0.0, 0.0, 1.0]).unwrap();
                let n = vals.len().min(w * h);
                let Ok(f) = DepthFrame::new(DepthImage::F32(&vals[..n]), w, h, k, Pose::identity(), 1.0) else { return Ok(()) };
                Geometry::Depth(f)
            };
            let Ok(cam) = CameraFrame::new(&rgb, w, h, geometry) else { return Ok(()) };
            let ws = Workspace::new(lo, hi).ok();
            let fit = if crop { Fit::Crop } else { Fit::Resize };
            let Ok(p) = Preprocess::new(oh, ow, fit, range.0, range.1, ws) else { return Ok(()) };
            let mut a = vec![0.0; 3 * ow * oh];
            let mut b = vec![0.0; 3 * ow * oh];
            let _ = preprocess(&[cam, cam], &p, &mut a, &mut b);
            let mut a2 = vec![0.0; 6 * ow * oh];
            let mut b2 = vec![0.0; 6 * ow * oh];
            let _ = preprocess(&[cam, cam], &p, &mut a2, &mut b2);
        }
    }
}
