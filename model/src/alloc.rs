//! The allocator setting the binaries use, the process's peak memory and a tensor's bytes (the
//! fused CPU kernels live in `ops`).

/// Keeps freed memory mapped for reuse when the binary's global allocator is mimalloc: without
/// it, the large intermediates of every layer go back to the OS and are faulted in (zeroed) again
/// by the next op. Call first thing in `main`.
pub fn keep_freed_memory() {
    /// `mi_option_purge_delay` in the option enum of the mimalloc that libmimalloc-sys builds
    /// (v3); -1 disables purging.
    const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    // SAFETY: setting an allocator option is thread-safe and only changes when memory is purged.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

/// Lets mimalloc return freed memory to the OS `delay_ms` after it was freed (a long-running
/// service goes back to its idle footprint between requests, while one request's many
/// intermediates are still reused). Overrides [`keep_freed_memory`].
pub fn purge_freed_memory_after(delay_ms: i64) {
    const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    // SAFETY: as in `keep_freed_memory`.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, delay_ms.max(0) as _) };
}

/// Returns the calling thread's freed memory, and that of exited threads, to the OS now (a
/// service calls it periodically while idle).
pub fn collect_freed_memory() {
    // SAFETY: mi_collect only walks the allocator's own free lists.
    unsafe { libmimalloc_sys::mi_collect(true) };
}

/// Bytes of a tensor's elements (what it holds in memory, its storage shared or not).
pub fn tensor_bytes(t: &candle_core::Tensor) -> usize {
    t.elem_count() * t.dtype().size_in_bytes()
}

/// Peak resident set size of this process (VmHWM), in bytes, where /proc exposes it.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
