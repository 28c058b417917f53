//! air2-core: everything the trainer and the server must agree on, once.
//!
//! The scene model and its validation, the WOMD reader, the rasterizer and
//! its geometry, agent features, anchors, the B-spline and the model
//! contract (the metadata an exported model carries and the server checks).
//! The trainer (`air2-train`) and the server (`air2 serve`) call the same
//! functions, so what a model saw in training is what it sees in production.
//!
//! Data flows one way: bytes ([`tfrecord`], [`proto`]) -> a validated
//! [`scene::Scene`] -> images ([`raster`]) and features ([`features`]) ->
//! the network, whose outputs decode through [`anchors`] and [`spline`].
//! Nothing here knows ONNX Runtime or gRPC.

pub mod anchors;
pub mod cancel;
pub mod contract;
pub mod features;
#[cfg(any(test, feature = "fixtures"))]
pub mod fixture;
pub mod frame;
#[cfg(feature = "fuzzing")]
pub mod fuzz_checks;
pub mod geometry;
pub mod memory;
pub mod prepare;
pub mod proto;
pub mod raster;
pub mod scene;
pub mod spline;
pub mod tensors;
pub mod tfrecord;
pub mod threads;
