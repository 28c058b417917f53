//! The process's allocator settings for serving.
//!
//! Every request allocates and frees a few MB: its decoded scene, two
//! 224x448 images and their float tensors (2.4 MB). glibc's malloc serves
//! blocks that size with fresh mappings, or trims them off the heap when
//! freed, and the next request faults every page in again: on a real scene
//! that cost more than drawing it (benches/prepare.rs, numbers below). So
//! the server (and the benchmark that stands for it)
//! keeps freed blocks of up to 4 MiB on its heaps for reuse, and gives back
//! free memory beyond 32 MiB at the top of a heap.
//!
//! Both numbers are small on purpose. Blocks above 4 MiB keep their own
//! mappings, returned when freed; and glibc keeps a heap per thread that
//! allocates (tokio's workers, the blocking pool), whose free memory no
//! other heap reuses. With 64 MiB and 256 MiB, 128 half-sent uploads took
//! the server's peak RSS from 171 to 415 MiB, against 165 → 248 MiB with
//! glibc's defaults and 165 → 229 MiB with these (tests/attacks.rs,
//! `half_sent_uploads_and_unread_answers_are_bounded`, whose bound is
//! +200 MiB); prepare and re-rasterize of real-1 took 2.09 ms with these,
//! 2.08 ms with the larger ones and 6.2 ms with the defaults.
//!
//! Not an allocator crate: mimalloc measured no better here (its purging
//! faults pages in again too), and two glibc settings do the job.

/// Blocks below this come from a heap, not from their own mapping.
const MMAP_THRESHOLD: i32 = 4 << 20;
/// Free memory at the top of a heap beyond this is given back.
const TRIM_THRESHOLD: i32 = 32 << 20;

/// Keeps freed blocks of up to 4 MiB for reuse (glibc only; elsewhere a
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
