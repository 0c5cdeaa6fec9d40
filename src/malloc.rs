//! The process's allocator settings: the server calls
//! [`keep_freed_memory`] at its start, and so does `examples/bench_floor.rs`,
//! so that the serde floor it measures runs under the same allocator as the
//! service it is compared with.

/// glibc's allocator keeps what a locate frees for the next one. A locate
/// allocates and frees a few MB (the body, its sample arrays, the grids):
/// by default each such block above glibc's mmap threshold (128 KiB at
/// first, raised as big blocks are freed) is a fresh mapping, and a freed
/// heap top above 128 KiB goes back to the kernel, so the next request
/// faults the same pages in again (about 0.3 ms of a paper capture's
/// locate, most of it in reading the body). Blocks up to 32 MiB now come
/// from the heap, and up to 16 MiB of free heap top is kept per arena (a
/// paper capture's locate uses a few): the server's resident memory stays
/// near its high-water mark instead (bench/run reports it under 16 clients).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub fn keep_freed_memory() {
    const MMAP_THRESHOLD: i32 = 32 << 20; // glibc's largest on 64-bit
    const TRIM_THRESHOLD: i32 = 16 << 20;
    // SAFETY: mallopt only sets the allocator's parameters; it is called
    // at the start of `main` (the server's, or a benchmark's), before any
    // other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}

/// Elsewhere the allocator is left as it is.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub fn keep_freed_memory() {}
