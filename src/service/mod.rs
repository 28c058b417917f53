//! The gRPC service (`air2 serve`), layered like text-embeddings-inference:
//! - front: [`grpc`] (the API, deadlines, status codes), [`server`]
//!   (start-up, health, reflection, TLS, graceful shutdown), [`telemetry`]
//!   (Prometheus metrics, logs);
//! - core: [`pipeline`] (admission control, raster workers, the stages of
//!   DESIGN §8), [`admission`] (how long a request may wait for a slot) and
//!   [`batcher`] (dynamic batching per model on its own task);
//! - backend: `inference::Backend` (ONNX Runtime sessions).
//!
//! Data flows one way: request -> pipeline -> batcher -> backend, and the
//! outputs back along the same path.

pub mod admission;
pub mod batcher;
pub mod codec;
pub mod config;
pub mod grpc;
pub mod pipeline;
pub mod server;
pub mod telemetry;

pub use config::Config;
pub use server::{ModelSources, ServeError, check_health, serve, shutdown_signal};
