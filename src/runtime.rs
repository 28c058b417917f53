//! ONNX Runtime: finding the pinned shared library and creating the one
//! process-wide environment that sessions are built from.
//!
//! `ort` is built with `load-dynamic`, so nothing is linked at build time; the
//! library is loaded here, once. Where it is looked for, in order:
//! 1. `ORT_DYLIB_PATH`, set by the user to use their own build;
//! 2. next to the executable, and in `../lib` from it (the container's
//!    layout: `/usr/local/bin/air2` and `/usr/local/lib/`);
//! 3. where build.rs put the pinned PyPI wheel's library when this binary
//!    was built (cargo's `OUT_DIR`, under `target/`), which is what
//!    `cargo run` and `cargo test` use.
//!
//! Every failure is an error that says what was tried and how to fix it.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::Session;

/// The ONNX Runtime version the project pins (the `onnxruntime` PyPI wheel;
/// build.rs is where it is written).
pub const ORT_VERSION: &str = env!("AIR2_ORT_VERSION");
/// Environment variable that overrides where the library is loaded from.
pub const DYLIB_ENV: &str = "ORT_DYLIB_PATH";
const LIB_NAME: &str = concat!("libonnxruntime.so.", env!("AIR2_ORT_VERSION"));
/// Where build.rs extracted the library (absent when it could not, or was
/// told not to with `AIR2_ORT_FETCH=0`).
const BUILT_LIB: Option<&str> = option_env!("AIR2_ORT_DYLIB");

#[derive(Debug, Clone, thiserror::Error)]
pub enum RuntimeError {
    #[error(
        "ONNX Runtime {ORT_VERSION} not found (looked at: {tried}); build the project once with network access to PyPI \
         (build.rs fetches it into target/), or set {DYLIB_ENV} to a {LIB_NAME}"
    )]
    NotFound { tried: String },
    #[error("{DYLIB_ENV}={path}: no such file; point it at a {LIB_NAME} or unset it")]
    EnvPathMissing { path: String },
    #[error("loading ONNX Runtime from {path}: {reason}")]
    Load { path: String, reason: String },
    #[error("ONNX Runtime: {0}")]
    Ort(String),
}

/// Finds the shared library without loading it.
pub fn locate() -> Result<PathBuf, RuntimeError> {
    let exe_dir = std::env::current_exe().ok().and_then(|e| e.parent().map(Path::to_path_buf));
    locate_from(std::env::var_os(DYLIB_ENV), exe_dir, BUILT_LIB.map(Path::new))
}

/// [`locate`] with its inputs explicit: the override variable's value, the
/// executable's folder and the library build.rs fetched.
pub fn locate_from(
    env_value: Option<std::ffi::OsString>,
    exe_dir: Option<PathBuf>,
    built: Option<&Path>,
) -> Result<PathBuf, RuntimeError> {
    if let Some(p) = env_value.filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        return if p.is_file() { Ok(p) } else { Err(RuntimeError::EnvPathMissing { path: p.display().to_string() }) };
    }
    let mut candidates = Vec::new();
    if let Some(dir) = exe_dir {
        candidates.push(dir.join(LIB_NAME));
        candidates.push(dir.join("../lib").join(LIB_NAME));
    }
    candidates.extend(built.map(Path::to_path_buf));
    candidates.iter().find(|p| p.is_file()).cloned().ok_or_else(|| RuntimeError::NotFound {
        tried: candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
    })
}

static ENVIRONMENT: OnceLock<Result<Environment, RuntimeError>> = OnceLock::new();

/// The process-wide ONNX Runtime environment, loading the library on first
/// use. Later calls return the same environment (or the same error).
pub fn environment() -> Result<Environment, RuntimeError> {
    ENVIRONMENT
        .get_or_init(|| {
            let path = locate()?;
            let load_err = |reason: String| RuntimeError::Load { path: path.display().to_string(), reason };
            let builder = ort::init_from(&path).map_err(|e| load_err(e.to_string()))?;
            builder.with_name("air2").build().map_err(|e| load_err(e.to_string()))
        })
        .clone()
}

/// Session options the service and the trainer set.
#[derive(Clone, Debug)]
pub struct SessionOptions {
    /// Intra-op threads (ONNX Runtime's own pool for one session).
    pub intra_threads: usize,
    /// Whether idle intra-op threads spin; off avoids stealing cores from
    /// the rest of the process when several sessions share few cores.
    pub spinning: bool,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self { intra_threads: 1, spinning: false }
    }
}

/// Builds a session from an in-memory ONNX model.
pub fn session_from_memory(model: &[u8], opts: &SessionOptions) -> Result<Session, RuntimeError> {
    let env = environment()?;
    let err = |e: &dyn std::fmt::Display| RuntimeError::Ort(e.to_string());
    Session::builder(&env)
        .map_err(|e| err(&e))?
        .with_intra_threads(opts.intra_threads)
        .map_err(|e| err(&e))?
        .with_intra_op_spinning(opts.spinning)
        .map_err(|e| err(&e))?
        .commit_from_memory(model)
        .map_err(|e| err(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wrong_override_is_reported_as_such() {
        let err =
            locate_from(Some("/nonexistent/libonnxruntime.so".into()), None, Some(Path::new("/nowhere"))).unwrap_err();
        assert!(matches!(err, RuntimeError::EnvPathMissing { .. }));
        assert!(err.to_string().contains("ORT_DYLIB_PATH=/nonexistent/libonnxruntime.so"), "{err}");
    }

    #[test]
    fn a_missing_library_lists_every_place_tried() {
        let built = Path::new("/build/out/onnxruntime").join(LIB_NAME);
        let err = locate_from(None, Some("/opt/air2/bin".into()), Some(&built)).unwrap_err();
        let msg = err.to_string();
        let next_to_exe = format!("/opt/air2/bin/{LIB_NAME}");
        for p in [next_to_exe.as_str(), "/opt/air2/bin/../lib/", built.to_str().unwrap()] {
            assert!(msg.contains(p), "{msg} lacks {p}");
        }
        assert!(msg.contains("ORT_DYLIB_PATH"), "{msg}");
    }

    #[test]
    fn the_library_is_found_next_to_the_executable() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(LIB_NAME), b"").unwrap();
        assert_eq!(locate_from(None, Some(dir.path().into()), None).unwrap(), dir.path().join(LIB_NAME));
    }

    #[test]
    fn a_file_that_is_not_onnx_runtime_is_a_load_error() {
        // Loading happens once per process, so the loader is checked on the
        // error type here and end to end in tests/ort_runtime.rs.
        let dir = tempfile::tempdir().unwrap();
        let fake = dir.path().join(LIB_NAME);
        std::fs::write(&fake, b"not a shared library").unwrap();
        let err = ort::init_from(&fake).err().expect("a text file is not a library");
        assert!(!err.to_string().is_empty());
    }
}
