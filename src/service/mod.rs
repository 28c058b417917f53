//! The gRPC service (`air2 serve`), layered like text-embeddings-inference:
//! - front: [`conn`] (accepting connections within bounds), [`front`] (every
//!   call from its headers to its last response byte: one deadline clock,
//!   open calls and request memory bounded, every answer counted), [`grpc`]
//!   (the API, status codes), [`server`] (start-up, health, reflection,
//!   TLS, graceful shutdown), [`telemetry`] (Prometheus metrics, logs);
//! - core: [`pipeline`] (admission control, raster workers, the stages of
//!   docs/method.md §8), [`admission`] (how long a request may wait for a slot) and
//!   [`batcher`] (dynamic batching per model on its own task);
//! - backend: `inference::Backend` (ONNX Runtime sessions).
//!
//! Data flows one way: request -> pipeline -> batcher -> backend, and the
//! outputs back along the same path.

pub mod admission;
pub mod batcher;
pub mod codec;
pub mod config;
pub mod conn;
pub mod front;
pub mod grpc;
pub mod pipeline;
pub mod server;
pub mod telemetry;

/// The server side of `air2.v1.PredictionService` with requests left
/// encoded (build.rs: `raw_request_server`).
#[allow(clippy::all, missing_docs)]
pub mod raw {
    include!(concat!(env!("OUT_DIR"), "/air2.v1.PredictionService.rs"));
}

pub use config::Config;
pub use server::{ModelSources, ServeError, check_health, serve, shutdown_signal};
