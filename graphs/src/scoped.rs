//! Per-thread switches read while tracing or lowering (the matmul precision, the dot backend):
//! one way to set one for the length of a call.

use std::cell::Cell;
use std::thread::LocalKey;

/// Runs `f` with the thread-local `key` at `value`, restoring its previous value afterwards,
/// also when `f` panics.
pub(crate) fn with_value<T: Copy + 'static, R>(key: &'static LocalKey<Cell<T>>, value: T, f: impl FnOnce() -> R) -> R {
    struct Restore<T: Copy + 'static>(&'static LocalKey<Cell<T>>, T);
    impl<T: Copy + 'static> Drop for Restore<T> {
        fn drop(&mut self) {
            self.0.with(|c| c.set(self.1));
        }
    }
    let _restore = Restore(key, key.with(|c| c.replace(value)));
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    thread_local! {
        static SWITCH: Cell<u8> = const { Cell::new(1) };
    }

    #[test]
    fn the_value_holds_inside_and_comes_back_after_a_return_or_a_panic() {
        assert_eq!(with_value(&SWITCH, 2, || SWITCH.with(|c| c.get())), 2);
        assert_eq!(SWITCH.with(|c| c.get()), 1);
        let panicked = std::panic::catch_unwind(|| with_value(&SWITCH, 3, || panic!("inside")));
        assert!(panicked.is_err());
        assert_eq!(SWITCH.with(|c| c.get()), 1);
    }
}
