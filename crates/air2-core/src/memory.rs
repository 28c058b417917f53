//! The process's allocator settings for serving.
//!
//! Every request allocates and frees a few MB: its decoded scene, two
//! 224x448 images and their float tensors (2.4 MB). glibc's malloc serves
//! blocks that size with fresh mappings, or trims them off the heap when
//! freed, and the next request faults every page in again: on a real scene
//! that cost more than drawing it (benches/prepare.rs: prepare and
//! re-rasterize of real-1 took 7.9 ms with the defaults, 3.0 ms with the
//! settings below). So the server (and the benchmark that stands for it)
//! keeps freed memory for reuse. The resident size then stays near its
//! peak instead of falling back between bursts; that peak is what the
//! request limits bound (docs/resource-bounds.md).
//!
//! Not an allocator crate: mimalloc measured no better here (its purging
//! faults pages in again too), and two glibc settings do the job.

/// Blocks below this come from the heap, not from their own mapping.
const MMAP_THRESHOLD: i32 = 64 << 20;
/// Free memory at the top of a heap beyond this is given back.
const TRIM_THRESHOLD: i32 = 256 << 20;

/// Keeps freed blocks of up to 64 MiB for reuse (glibc only; elsewhere a
/// no-op, leaving the platform allocator's own policy). Call once, early.
pub fn retain_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before
    // any thread of ours allocates concurrently, and glibc locks anyway.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}
