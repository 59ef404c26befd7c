//! A global allocator that backs the map index's large arrays with transparent huge pages (Linux).
//!
//! The index's look-up arrays (ICP's nearest-point grids, the distance field, the triangle and
//! pair tables: 1-40 MB each) are read at random by every query. With 4 KiB pages nearly every
//! such read also misses the TLB and walks the page table; with 2 MiB pages the whole index is a
//! few dozen TLB entries. Inside [`with_huge_pages`] (around [`MapIndex::build`]), allocations of
//! at least [`MIN_HUGE_BYTES`] get their own anonymous mapping, aligned to 2 MiB and marked
//! `MADV_HUGEPAGE` before it is touched, so the kernel backs it with huge pages from the first
//! fault even where transparent huge pages are enabled only on request (`madvise`, the common
//! default). Everything else goes to the system allocator: a query's own large vectors stay
//! there, where freed blocks are reused warm, instead of each costing fresh pages that the kernel
//! zeroes (a zeroed 2 MiB page evicts much of the L2 cache).
//!
//! The binary installs it (`#[global_allocator]`); a library user may do the same:
//!
//! ```no_run
//! #[global_allocator]
//! static ALLOCATOR: cifloc::huge_pages::HugePageAlloc = cifloc::huge_pages::HugePageAlloc;
//! ```
//!
//! Without it, or elsewhere than Linux, [`with_huge_pages`] changes nothing.
//!
//! Measured 2026-12-18 (one thread, the same answers throughout): the fast path 0.96x on the
//! cases' queries and 0.91-0.92x on the ACES log's (three alternating runs), indexing unchanged.
//! Two earlier forms were slower. Huge pages for every large allocation, a query's too: the
//! hypothesis stage took 1.14x on ACES, its proposal vectors (1-2 MB) each fresh pages the kernel
//! zeroed; and the same without the advice, so it was the fresh pages, not the huge ones. A grown
//! block copied into a fresh mapping instead of moved by `mremap`: keypoints and triangles took
//! 1.2x to index (a fifth of it zeroing pages), 70-120 MB more memory.
//!
//! [`MapIndex::build`]: crate::localizer::MapIndex::build

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Allocations from this size up, inside [`with_huge_pages`], get their own huge-page mapping.
pub const MIN_HUGE_BYTES: usize = 1 << 20;

/// The size of a transparent huge page on x86-64 and most aarch64 kernels.
const HUGE_PAGE_BYTES: usize = 2 << 20;

/// How many mapped blocks can be live at once; allocations beyond go to the system allocator.
/// An index holds a few dozen large arrays.
const SLOTS: usize = 512;

/// The start of each live mapped block (0 for a free slot): `dealloc` and `realloc` find there
/// whether a block was mapped, whatever [`with_huge_pages`] says by then.
static MAPPED: [AtomicUsize; SLOTS] = [const { AtomicUsize::new(0) }; SLOTS];

/// How many [`with_huge_pages`] calls are running (on any thread: an index is built in parallel).
static ACTIVE: AtomicUsize = AtomicUsize::new(0);

/// Runs `build` with large allocations (from any thread) on huge pages, when [`HugePageAlloc`] is
/// the global allocator. For what is built once and then read at random for a long time.
pub fn with_huge_pages<T>(build: impl FnOnce() -> T) -> T {
    struct Active;
    impl Drop for Active {
        fn drop(&mut self) {
            ACTIVE.fetch_sub(1, Ordering::Relaxed);
        }
    }
    ACTIVE.fetch_add(1, Ordering::Relaxed);
    let _active = Active;
    build()
}

/// See the module documentation.
#[derive(Debug, Clone, Copy, Default)]
pub struct HugePageAlloc;

fn wants_huge_pages(layout: &Layout) -> bool {
    cfg!(target_os = "linux")
        && layout.size() >= MIN_HUGE_BYTES
        && layout.align() <= HUGE_PAGE_BYTES
        && ACTIVE.load(Ordering::Relaxed) > 0
}

/// Whether `ptr` is a live mapped block; if so its slot is freed when `release`.
fn is_mapped(ptr: *mut u8, release: bool) -> bool {
    let address = ptr as usize;
    MAPPED.iter().any(|slot| {
        if release {
            slot.compare_exchange(address, 0, Ordering::AcqRel, Ordering::Relaxed)
                .is_ok()
        } else {
            slot.load(Ordering::Acquire) == address
        }
    })
}

#[cfg(target_os = "linux")]
mod linux {
    use super::{HUGE_PAGE_BYTES, MAPPED};
    use std::sync::atomic::Ordering;

    fn page_rounded(size: usize) -> usize {
        size.div_ceil(4096) * 4096
    }

    /// An address range of `length` bytes starting on a huge-page boundary, mapped with `protection`
    /// (anonymous, private); `None` when the system refuses.
    fn reserve_aligned(length: usize, protection: libc::c_int) -> Option<usize> {
        let padded = length.checked_add(HUGE_PAGE_BYTES)?;
        // SAFETY: an anonymous private mapping at an address of the kernel's choice touches no
        // existing memory.
        let base = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                padded,
                protection,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        if base == libc::MAP_FAILED {
            return None;
        }
        let base = base as usize;
        let start = base.next_multiple_of(HUGE_PAGE_BYTES);
        let (head, tail) = (start - base, base + padded - (start + length));
        // SAFETY: the head and tail slack lie inside the mapping just made and are not used.
        unsafe {
            if head > 0 {
                libc::munmap(base as *mut libc::c_void, head);
            }
            if tail > 0 {
                libc::munmap((start + length) as *mut libc::c_void, tail);
            }
        }
        Some(start)
    }

    /// Asks for huge pages over a block. Advice only: where it is refused the block still works,
    /// on small pages.
    fn advise(start: usize, length: usize) {
        // SAFETY: the range is a block of ours; the advice changes no contents.
        unsafe {
            libc::madvise(start as *mut libc::c_void, length, libc::MADV_HUGEPAGE);
        }
    }

    /// A fresh zeroed block of `size` bytes on a huge-page boundary, marked for huge pages and
    /// registered in a slot; null when the system refuses or every slot is taken.
    pub(super) fn map(size: usize) -> *mut u8 {
        let length = page_rounded(size);
        let Some(start) = reserve_aligned(length, libc::PROT_READ | libc::PROT_WRITE) else {
            return std::ptr::null_mut();
        };
        advise(start, length);
        let registered = MAPPED.iter().any(|slot| {
            slot.compare_exchange(0, start, Ordering::AcqRel, Ordering::Relaxed)
                .is_ok()
        });
        if !registered {
            // SAFETY: the block was just mapped and is not handed out.
            unsafe { unmap(start as *mut u8, size) };
            return std::ptr::null_mut();
        }
        start as *mut u8
    }

    /// Resizes a block made by [`map`] without copying: the kernel moves its pages (a growing
    /// vector's doublings would otherwise each take fresh pages, zeroed, then a copy). Null when
    /// the system refuses; the block is then unchanged.
    ///
    /// # Safety
    /// `ptr` and `old_size` are those of a live block from [`map`] or `remap`.
    pub(super) unsafe fn remap(ptr: *mut u8, old_size: usize, new_size: usize) -> *mut u8 {
        let (old_length, new_length) = (page_rounded(old_size), page_rounded(new_size));
        if new_length <= old_length {
            if new_length < old_length {
                // SAFETY: the tail lies inside the block and is past its new end.
                unsafe {
                    libc::munmap(
                        ptr.add(new_length) as *mut libc::c_void,
                        old_length - new_length,
                    );
                }
            }
            return ptr;
        }
        // Moved to a fresh aligned range, so that its huge pages stay whole.
        let Some(start) = reserve_aligned(new_length, libc::PROT_NONE) else {
            return std::ptr::null_mut();
        };
        // SAFETY: the block is ours, and the target range was just reserved for it.
        let moved = unsafe {
            libc::mremap(
                ptr as *mut libc::c_void,
                old_length,
                new_length,
                libc::MREMAP_MAYMOVE | libc::MREMAP_FIXED,
                start as *mut libc::c_void,
            )
        };
        if moved == libc::MAP_FAILED {
            // SAFETY: the reservation is ours and unused.
            unsafe { libc::munmap(start as *mut libc::c_void, new_length) };
            return std::ptr::null_mut();
        }
        advise(start, new_length);
        let address = ptr as usize;
        for slot in &MAPPED {
            if slot
                .compare_exchange(address, start, Ordering::AcqRel, Ordering::Relaxed)
                .is_ok()
            {
                break;
            }
        }
        start as *mut u8
    }

    /// Returns a block made by [`map`] for `size` bytes (its slot already freed).
    ///
    /// # Safety
    /// `ptr` and `size` are those of a block from [`map`], not used after.
    pub(super) unsafe fn unmap(ptr: *mut u8, size: usize) {
        // SAFETY: the caller passes a block that `map` made.
        unsafe {
            libc::munmap(ptr as *mut libc::c_void, page_rounded(size));
        }
    }
}

#[cfg(not(target_os = "linux"))]
mod linux {
    pub(super) fn map(_size: usize) -> *mut u8 {
        std::ptr::null_mut()
    }

    pub(super) unsafe fn unmap(_ptr: *mut u8, _size: usize) {}

    pub(super) unsafe fn remap(_ptr: *mut u8, _old_size: usize, _new_size: usize) -> *mut u8 {
        std::ptr::null_mut()
    }
}

/// A mapped block for `layout` when it wants huge pages and the system gives one, else `system`'s.
fn map_or(layout: &Layout, system: impl FnOnce() -> *mut u8) -> *mut u8 {
    if wants_huge_pages(layout) {
        let ptr = linux::map(layout.size());
        if !ptr.is_null() {
            return ptr;
        }
    }
    system()
}

// SAFETY: every block comes either from the system allocator or from a mapping of at least the
// layout's size aligned to 2 MiB (so to any alignment up to it) that is registered in `MAPPED`
// until it is freed; `dealloc` and `realloc` look a block up there and return it to where it
// came from.
unsafe impl GlobalAlloc for HugePageAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded with the caller's guarantees.
        map_or(&layout, || unsafe { System.alloc(layout) })
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // A fresh mapping is zeroed by the kernel, page by page as it is first touched.
        // SAFETY: forwarded with the caller's guarantees.
        map_or(&layout, || unsafe { System.alloc_zeroed(layout) })
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if layout.size() >= MIN_HUGE_BYTES && is_mapped(ptr, true) {
            // SAFETY: `map` made this block for this layout, and its slot is now free.
            return unsafe { linux::unmap(ptr, layout.size()) };
        }
        // SAFETY: forwarded with the caller's guarantees.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller guarantees that the new layout is valid.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        let mapped = layout.size() >= MIN_HUGE_BYTES && is_mapped(ptr, false);
        if !mapped && !wants_huge_pages(&new_layout) {
            // SAFETY: forwarded with the caller's guarantees.
            return unsafe { System.realloc(ptr, layout, new_size) };
        }
        if mapped && new_size >= MIN_HUGE_BYTES {
            // SAFETY: a live mapped block of this size.
            return unsafe { linux::remap(ptr, layout.size(), new_size) };
        }
        // Into or out of a mapped block: a new block, the contents copied, the old one freed.
        // SAFETY: `new_layout` is valid; both blocks hold at least the copied bytes.
        unsafe {
            let new_ptr = self.alloc(new_layout);
            if !new_ptr.is_null() {
                std::ptr::copy_nonoverlapping(ptr, new_ptr, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
            new_ptr
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Allocates, fills, grows, shrinks and frees blocks of every size class through the
    /// allocator, checking alignment, zeroing and that the contents move with the block.
    fn exercise(allocator: &HugePageAlloc) {
        let sizes = [
            (64, 8),
            (MIN_HUGE_BYTES - 8, 8),
            (MIN_HUGE_BYTES, 64),
            (5 << 20, 4096),
        ];
        for (size, align) in sizes {
            let layout = Layout::from_size_align(size, align).unwrap();
            // SAFETY: the layouts are non-zero, and every block is used within its size and freed
            // once with the layout it has then.
            unsafe {
                let ptr = allocator.alloc_zeroed(layout);
                assert!(!ptr.is_null());
                assert_eq!(ptr as usize % align, 0);
                let block = std::slice::from_raw_parts_mut(ptr, size);
                assert!(block.iter().all(|&b| b == 0));
                for (i, b) in block.iter_mut().enumerate() {
                    *b = (i % 251) as u8;
                }
                let grown = allocator.realloc(ptr, layout, size * 3);
                assert!(!grown.is_null());
                let grown_block = std::slice::from_raw_parts(grown, size);
                assert!(grown_block
                    .iter()
                    .enumerate()
                    .all(|(i, &b)| b == (i % 251) as u8));
                let grown_layout = Layout::from_size_align(size * 3, align).unwrap();
                let shrunk = allocator.realloc(grown, grown_layout, 32);
                assert!(!shrunk.is_null());
                let kept = std::slice::from_raw_parts(shrunk, 32);
                assert!(kept.iter().enumerate().all(|(i, &b)| b == (i % 251) as u8));
                allocator.dealloc(shrunk, Layout::from_size_align(32, align).unwrap());
            }
        }
    }

    #[test]
    fn blocks_inside_and_outside_huge_page_builds_are_aligned_zeroed_and_keep_their_contents() {
        let allocator = HugePageAlloc;
        exercise(&allocator);
        with_huge_pages(|| exercise(&allocator));
        // A block mapped inside and freed outside goes back to where it came from.
        let layout = Layout::from_size_align(3 << 20, 8).unwrap();
        // SAFETY: a non-zero layout, freed once with itself.
        let ptr = with_huge_pages(|| unsafe { allocator.alloc(layout) });
        assert!(cfg!(not(target_os = "linux")) || is_mapped(ptr, false));
        unsafe { allocator.dealloc(ptr, layout) };
        assert!(!is_mapped(ptr, false));
    }
}
