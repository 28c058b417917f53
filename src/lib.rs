//! air2: joint motion prediction for two interacting road users (AIR², Wu &
//! Wu 2021), as a library shared by the gRPC service and the offline trainer.
//!
//! Everything both sides must agree on lives here, once: the scene model and
//! its validation, the WOMD reader, the rasterizer and its geometry, and the
//! ONNX Runtime loader. The trainer (`trainer/`) and the server (`air2 serve`)
//! call the same functions, so what a model saw in training is what it sees
//! in production.
//!
//! Data flows one way: bytes ([`tfrecord`], [`proto`]) -> a validated
//! [`scene::Scene`] -> images ([`raster`]) -> the network ([`runtime`]).
//! Offline, [`motion_metrics`] scores joint predictions against recorded
//! scenes with the official WOMD interaction metrics, and [`picture`] draws
//! a joint prediction over its scene for people to look at.

pub mod anchors;
pub mod cancel;
pub mod contract;
pub mod features;
pub mod fixture;
pub mod frame;
pub mod fuzz_checks;
pub mod inference;
pub mod loadtest;
pub mod motion_metrics;
pub mod onnx;
pub mod picture;
pub mod proto;
pub mod raster;
pub mod runtime;
pub mod scene;
pub mod service;
pub mod spline;
pub mod tfrecord;
