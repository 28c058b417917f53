//! air2: the server of AIR² joint motion prediction (Wu & Wu 2021) for two
//! interacting road users, as a library behind the `air2` binary.
//!
//! Layered like a text-embeddings-inference router: a front ([`service`]:
//! connections, calls, admission, the gRPC handlers, metrics, shutdown), a
//! core (`service::pipeline` and `service::batcher`: pre-processing on the
//! blocking pool, a batching queue on its own task, an inference
//! orchestrator with a concurrency limit) and a backend ([`inference`]'s
//! `Backend` trait, implemented with ONNX Runtime, which [`runtime`] finds
//! and loads). What the trainer shares with the server (scenes, rasters,
//! features, anchors, the model contract) is `air2-core`; the metrics are
//! `air2-metrics`. See ARCHITECTURE.md.

pub mod inference;
pub mod proto;
pub mod runtime;
pub mod service;
