//! Read-only tables in memory the kernel may back with 2 MiB pages.
//!
//! The episode lookup reads random places of tables of megabytes. With 4 KiB pages nearly every
//! such read also misses the TLB and pays a page walk (expensive under virtualisation); 2 MiB
//! pages take most of those away. On Linux with transparent huge pages in "madvise" mode (the
//! common default) the kernel only uses them where asked, on 2 MiB-aligned ranges touched after
//! the advice, so tables from 8 MiB up are allocated 2 MiB-aligned, advised, then filled.
//! Elsewhere this is an ordinary allocation.

use std::alloc::{alloc, dealloc, handle_alloc_error, Layout};
use std::mem::MaybeUninit;
use std::ops::Deref;
use std::ptr::NonNull;

const HUGE_PAGE: usize = 2 << 20;
/// Below this the second-level TLB (~2048 entries of 4 KiB) already covers the table, and the
/// rounding up to whole 2 MiB pages would be a large share of it.
const MIN_BYTES: usize = 8 << 20;

/// A `Vec` of `len` uninitialised elements whose pages the kernel may back with 2 MiB pages
/// when it is large. For output columns the sampler fills completely: filling fresh memory
/// costs one page fault per 4 KiB page otherwise (~2 us each in a VM), which can exceed the
/// work of writing the values, and zeroing first (`resize`; `calloc` on reused heap memory)
/// writes every byte twice. Once glibc has seen a column this size freed it serves the next
/// one from its heap, already mapped: no faults and, uninitialised, no zeroing.
pub fn uninit_vec<T>(len: usize) -> Vec<MaybeUninit<T>> {
    let mut v: Vec<MaybeUninit<T>> = Vec::with_capacity(len);
    // SAFETY: MaybeUninit<T> needs no initialisation; the capacity is len.
    unsafe { v.set_len(len) };
    let bytes = len * std::mem::size_of::<T>();
    if bytes >= 2 * HUGE_PAGE {
        // A hint only; it matters for a fresh mapping, before the first touch.
        advise_huge(v.as_ptr() as usize, bytes);
    }
    v
}

/// The `Vec<T>` of a `Vec<MaybeUninit<T>>` whose elements are all initialised.
///
/// # Safety
/// Every element of `v` has been written.
pub unsafe fn assume_init_vec<T>(v: Vec<MaybeUninit<T>>) -> Vec<T> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: MaybeUninit<T> has T's layout, the allocation is handed over whole, and the
    // caller promises every element is initialised.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr() as *mut T, v.len(), v.capacity()) }
}

/// Asks for huge pages on the 2 MiB-aligned part of `[start, start + bytes)`, which must lie in
/// one allocation of the caller's and not be touched yet. Only a hint: failure (THP off, old
/// kernel, not Linux) leaves ordinary pages.
fn advise_huge(start: usize, bytes: usize) {
    let first = start.div_ceil(HUGE_PAGE) * HUGE_PAGE;
    let last = (start + bytes) / HUGE_PAGE * HUGE_PAGE;
    #[cfg(target_os = "linux")]
    if last > first {
        // SAFETY: the range lies inside the caller's allocation; madvise only sets a hint.
        unsafe {
            libc::madvise(
                first as *mut libc::c_void,
                last - first,
                libc::MADV_HUGEPAGE,
            )
        };
    }
    let _ = (first, last);
}

pub struct HugeBuf<T: Copy> {
    ptr: NonNull<T>,
    len: usize,
    layout: Layout,
}

// SAFETY: HugeBuf owns its elements like a Box<[T]> and is never mutated after construction.
unsafe impl<T: Copy + Send> Send for HugeBuf<T> {}
// SAFETY: as above; shared access is read-only.
unsafe impl<T: Copy + Sync> Sync for HugeBuf<T> {}

impl<T: Copy> HugeBuf<T> {
    pub fn from_slice(src: &[T]) -> Self {
        let bytes = std::mem::size_of_val(src);
        if bytes == 0 {
            return Self {
                ptr: NonNull::dangling(),
                len: src.len(),
                layout: Layout::new::<()>(),
            };
        }
        let huge = bytes >= MIN_BYTES;
        let layout = if huge {
            Layout::from_size_align(bytes.div_ceil(HUGE_PAGE) * HUGE_PAGE, HUGE_PAGE)
        } else {
            Layout::array::<T>(src.len())
        }
        .expect("a slice that exists has a valid layout");
        // SAFETY: the layout has a non-zero size.
        let raw = unsafe { alloc(layout) } as *mut T;
        let Some(ptr) = NonNull::new(raw) else {
            handle_alloc_error(layout)
        };
        if huge {
            advise_huge(ptr.as_ptr() as usize, layout.size());
        }
        // SAFETY: the allocation holds src.len() elements and does not overlap src.
        unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), ptr.as_ptr(), src.len()) };
        Self {
            ptr,
            len: src.len(),
            layout,
        }
    }
}

impl<T: Copy> HugeBuf<T> {
    /// Bytes allocated, padding to whole huge pages included.
    pub fn allocated_bytes(&self) -> usize {
        self.layout.size()
    }
}

impl<T: Copy> Deref for HugeBuf<T> {
    type Target = [T];

    fn deref(&self) -> &[T] {
        // SAFETY: ptr holds len initialised elements (or is dangling with len * size 0).
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }
}

impl<T: Copy> Drop for HugeBuf<T> {
    fn drop(&mut self) {
        if self.layout.size() != 0 {
            // SAFETY: allocated in from_slice with this layout.
            unsafe { dealloc(self.ptr.as_ptr() as *mut u8, self.layout) };
        }
    }
}

impl<T: Copy> Clone for HugeBuf<T> {
    fn clone(&self) -> Self {
        Self::from_slice(self)
    }
}

impl<T: Copy + std::fmt::Debug> std::fmt::Debug for HugeBuf<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.iter()).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn copies_small_large_and_empty_slices() {
        for n in [0usize, 1, 1000, (MIN_BYTES / 8) + 3] {
            let src: Vec<u64> = (0..n as u64).map(|x| x * 3 + 1).collect();
            let buf = HugeBuf::from_slice(&src);
            assert_eq!(&*buf, &src[..]);
            assert_eq!(&*buf.clone(), &src[..]);
            if n * 8 >= MIN_BYTES {
                assert_eq!(buf.as_ptr() as usize % HUGE_PAGE, 0);
            }
        }
        let empty: HugeBuf<u32> = HugeBuf::from_slice(&[]);
        assert!(empty.is_empty());
    }
}
