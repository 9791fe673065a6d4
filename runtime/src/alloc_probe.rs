//! Marks the stretches of a tick where tract runs, so a counting allocator (the allocation test,
//! the demo's report) can tell the runtime's own allocations from tract's.
//!
//! Costs one thread-local increment per graph run; nothing here allocates.

use std::cell::Cell;

thread_local! {
    static IN_TRACT: Cell<u32> = const { Cell::new(0) };
}

/// True while the current thread is inside a tract graph run.
pub fn in_tract() -> bool {
    // `try_with` so an allocator calling this during thread teardown never panics.
    IN_TRACT.try_with(|c| c.get() > 0).unwrap_or(false)
}

/// Runs `f` marked as tract's work.
pub fn tract_scope<R>(f: impl FnOnce() -> R) -> R {
    struct Exit;
    impl Drop for Exit {
        fn drop(&mut self) {
            let _ = IN_TRACT.try_with(|c| c.set(c.get().saturating_sub(1)));
        }
    }
    let _ = IN_TRACT.try_with(|c| c.set(c.get() + 1));
    let _exit = Exit;
    f()
}
