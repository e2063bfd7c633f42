//! The allocator setting the binaries use (the fused CPU kernels live in `ops`).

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
