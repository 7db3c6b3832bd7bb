//! The heap of a long-running process: n x n buffers come and go (snapshot copies, checkpoints,
//! a restore's prior and decoded checkpoint), and glibc's defaults keep what they freed.

/// Keeps glibc from holding freed large buffers: by default its mmap threshold grows past the
/// size of the first large block freed, so later ones come from its per-thread arenas, which
/// keep them after they are freed and fragment. A fixed threshold maps every buffer of 1 MiB or
/// more on its own and unmaps it when it is freed. Changes no result. Called by
/// [`crate::Node::open`], before a process starts any worker thread.
pub fn map_large_buffers() {
    #[cfg(target_env = "gnu")]
    // SAFETY: mallopt only sets an allocator parameter.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 20);
    }
}

/// Hands back to the system what the allocator's arenas keep of freed smaller blocks, after a
/// peak (a plan, a restore, a checkpoint). Changes no result.
pub fn release_freed() {
    #[cfg(target_env = "gnu")]
    // SAFETY: malloc_trim only returns free pages of the allocator's arenas to the kernel.
    unsafe {
        libc::malloc_trim(0);
    }
}
