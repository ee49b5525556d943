//! pointproc: camera frames → model inputs (preprocess), depth → world point maps, workspace cropping,
//! exact fast farthest point sampling, voxel downsampling. The kernels are pure Rust (`cargo test` needs
//! no Python); the Python binding lives in `py.rs` behind the `python` feature and is imported as
//! `metadp_deploy._pointproc`.

pub mod alloc;
pub mod crop;
pub mod depth;
pub mod error;
pub mod feature_fps;
pub mod fps;
pub mod geometry;
pub mod isa;
pub mod pool;
pub mod preprocess;
pub mod voxel;

#[cfg(feature = "python")]
mod py;
#[cfg(feature = "python")]
mod py_ik;
#[cfg(feature = "python")]
mod py_servo;

pub use error::{Error, Result};
