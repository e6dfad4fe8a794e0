//! Arrays owned by Rust and read (or, for the actions, written) by numpy in place: one heap
//! allocation each, made when a [`crate::vec::VecCore`] is built and freed when it is dropped, so
//! that stepping allocates nothing and copies nothing into Python.
//!
//! The address stays the same for the buffer's life. Python sees it through an object with
//! `__array_interface__` that holds the owner, so a numpy view never outlives the memory. Rust
//! reaches the memory only through the raw pointer, as slices that live for one method call
//! (while the owner is borrowed mutably, which pyo3 makes exclusive), never through a reference
//! kept across calls.

use std::ptr::NonNull;

/// A fixed-size heap array addressed by a raw pointer.
pub struct RawBuf<T> {
    ptr: NonNull<T>,
    len: usize,
}

// The buffer owns its elements as a `Box<[T]>` would.
unsafe impl<T: Send> Send for RawBuf<T> {}
unsafe impl<T: Sync> Sync for RawBuf<T> {}

impl<T: Copy> RawBuf<T> {
    /// `len` copies of `x`.
    pub fn new(len: usize, x: T) -> Self {
        let b: Box<[T]> = vec![x; len].into_boxed_slice();
        // A `Box<[T]>` pointer is never null (a dangling, aligned one when empty).
        let ptr = NonNull::new(Box::into_raw(b).cast::<T>()).unwrap_or(NonNull::dangling());
        RawBuf { ptr, len }
    }
}

impl<T> RawBuf<T> {
    /// The elements, for the length of a borrow of the owner.
    pub fn as_mut(&mut self) -> &mut [T] {
        // SAFETY: `ptr` is the start of a live allocation of `len` elements that this value
        // owns; the slice lives no longer than `&mut self`, and no other Rust reference to the
        // memory exists while it does.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.len) }
    }

    /// The elements, read-only.
    pub fn as_ref(&self) -> &[T] {
        // SAFETY: as in `as_mut`, shared.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }

    /// Address of the first element, for numpy.
    pub fn addr(&self) -> usize {
        self.ptr.as_ptr() as usize
    }
}

impl<T> Drop for RawBuf<T> {
    fn drop(&mut self) {
        // SAFETY: `ptr` and `len` came from `Box::into_raw` of a `Box<[T]>` of this length and
        // are freed once, here.
        unsafe {
            drop(Box::from_raw(std::ptr::slice_from_raw_parts_mut(
                self.ptr.as_ptr(),
                self.len,
            )));
        }
    }
}
