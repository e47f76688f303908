//! The memory guard: a global allocator that watches the single largest
//! allocation request each fuzz input makes.
//!
//! A reader that trusts a length field asks for whatever the field says
//! (`Vec::with_capacity(len)`, `vec![0; len]`) before it finds out that the
//! file is shorter. Each fuzz input runs with a bound on any one request,
//! far above what its few kilobytes could need; the harness reports an input
//! whose largest request passed the bound. Requests beyond
//! [`REFUSE_ABOVE`] are refused outright (Rust then aborts the process), after
//! naming the input that asked, since the machine could not serve them anyway.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, RefCell};
use std::path::PathBuf;

/// The largest single request served while a bound is set.
pub const REFUSE_ABOVE: usize = 1 << 31;

pub struct GuardedAllocator;

thread_local! {
    /// The bound of the input this thread runs (`usize::MAX`: none).
    static BOUND: Cell<usize> = const { Cell::new(usize::MAX) };
    /// The largest request since the bound was set.
    static LARGEST: Cell<usize> = const { Cell::new(0) };
    /// Where the input lies, and where to save it when a request is refused.
    static INPUT: RefCell<Option<(PathBuf, PathBuf)>> = const { RefCell::new(None) };
}

/// Watches this thread's requests against `bound` until [`unwatch`]; a
/// refused request copies `input` to `save_as` first.
pub fn watch(bound: usize, input: PathBuf, save_as: PathBuf) {
    LARGEST.set(0);
    INPUT.replace(Some((input, save_as)));
    BOUND.set(bound);
}

/// Stops watching; returns the largest request made meanwhile.
pub fn unwatch() -> usize {
    BOUND.set(usize::MAX);
    LARGEST.get()
}

/// Records `size`; false if it must be refused.
fn admit(size: usize) -> bool {
    let Ok(bound) = BOUND.try_with(Cell::get) else {
        return true;
    };
    if bound == usize::MAX {
        return true;
    }
    if size > LARGEST.get() {
        LARGEST.set(size);
    }
    if size <= REFUSE_ABOVE {
        return true;
    }
    // Save the input before Rust aborts on the refusal. That allocates a
    // little: lift the bound so that it is not watched itself.
    BOUND.set(usize::MAX);
    INPUT.with_borrow(|input| {
        if let Some((input, save_as)) = input {
            let saved = std::fs::create_dir_all(save_as.parent().unwrap_or(save_as))
                .and_then(|()| std::fs::copy(input, save_as));
            eprintln!(
                "fuzz memory guard: refused a request of {size} bytes while reading {}; \
                 the input is saved as {} ({saved:?})",
                input.display(),
                save_as.display()
            );
        }
    });
    false
}

unsafe impl GlobalAlloc for GuardedAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !admit(layout.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !admit(layout.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if !admit(new_size) {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}
