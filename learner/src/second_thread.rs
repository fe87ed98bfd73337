//! A second thread that waits for work by spinning: the hand-off of the two-thread product split.
//!
//! Why not rayon: `ThreadPool::join` called from a thread outside the pool sends both halves to
//! the pool and puts the caller to sleep on a lock, so every product paid two wake-ups. On the
//! Zen 5 machine of session 41 that cost about 18 us per product (128x400x13: 10.2 us on one
//! thread, 28.6 us split), more than the split saves on most of the update's products. Here the
//! caller runs its own half and the helper, spinning, picks its half up without a wake-up: on a
//! Zen 3 machine the split 128x400x13 product went from 33.4-43.8 us with rayon to 21.0-29.0 us
//! (docs/learner.md, session 42). After [`SPIN`] without work the helper sleeps, so an idle
//! engine leaves the core to others (a training run's rollout worker, for one).

use std::any::Any;
use std::cell::UnsafeCell;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

/// How long the helper spins for its next job before it sleeps: long enough to stay awake
/// between the joins of one update, whose single-thread stretches are elementwise passes and
/// small products, short enough to sleep soon after the update ends. A longer gap costs one
/// wake-up, never a wrong result.
const SPIN: Duration = Duration::from_micros(500);

const IDLE: u8 = 0;
const POSTED: u8 = 1;
const DONE: u8 = 2;
const STOP: u8 = 3;

/// A job lent to the helper: a closure on the caller's stack, erased to a pointer and the
/// function that knows its type.
#[derive(Clone, Copy)]
struct Job {
    call: unsafe fn(*mut ()),
    data: *mut (),
}

/// Runs the `Option<F>` at `data` once.
///
/// # Safety
/// `data` points to a live `Option<F>` that no one else touches during the call.
unsafe fn call_once<F: FnOnce()>(data: *mut ()) {
    // SAFETY: the caller's contract.
    let f = unsafe { &mut *(data as *mut Option<F>) };
    if let Some(f) = f.take() {
        f();
    }
}

struct Shared {
    state: AtomicU8,
    /// Written by the caller before `POSTED`, read by the helper after it.
    job: UnsafeCell<Option<Job>>,
    /// Written by the helper before `DONE`, read by the caller after it.
    panic: UnsafeCell<Option<Box<dyn Any + Send>>>,
}

// SAFETY: `job` and `panic` are only touched by one side at a time, handed over by the
// release/acquire pairs on `state` (see `SecondThread::join` and `serve`); the job's pointers
// are only followed while its closure, `Send` by `join`'s bound, is alive.
unsafe impl Sync for Shared {}
// SAFETY: as above.
unsafe impl Send for Shared {}

/// A helper thread that runs one closure at a time beside the caller.
pub struct SecondThread {
    shared: Arc<Shared>,
    handle: Option<JoinHandle<()>>,
}

impl SecondThread {
    /// Starts the helper; `None` where the system refuses a thread.
    pub fn spawn() -> Option<Self> {
        let shared = Arc::new(Shared { state: AtomicU8::new(IDLE), job: UnsafeCell::new(None), panic: UnsafeCell::new(None) });
        let theirs = Arc::clone(&shared);
        let handle = thread::Builder::new().name("crl-matmul".into()).spawn(move || serve(&theirs)).ok()?;
        Some(Self { shared, handle: Some(handle) })
    }

    /// Runs `helper` on the second thread and `here` on this one, and returns when both are
    /// done. A panic in either is raised here, after both have finished.
    pub fn join<A: FnOnce() + Send, B: FnOnce()>(&mut self, helper: A, here: B) {
        let mut helper = Some(helper);
        let shared = &*self.shared;
        // SAFETY: the helper is idle (every join waits for it), so this thread alone touches
        // the slots until `POSTED` below.
        unsafe {
            *shared.panic.get() = None;
            *shared.job.get() = Some(Job { call: call_once::<A>, data: &mut helper as *mut Option<A> as *mut () });
        }
        shared.state.store(POSTED, Ordering::Release);
        if let Some(handle) = &self.handle {
            // Cheap where the helper is spinning: it wakes only a sleeping thread.
            handle.thread().unpark();
        }
        // `helper` lives on this stack, so this function must not return, or unwind past it,
        // before the helper is done with it: the guard waits even when `here` panics.
        struct WaitForHelper<'s>(&'s Shared);
        impl Drop for WaitForHelper<'_> {
            fn drop(&mut self) {
                let mut spins = 0u32;
                while self.0.state.load(Ordering::Acquire) != DONE {
                    spins = spins.wrapping_add(1);
                    // On a busy machine the helper may be off its core; let it on.
                    if spins.is_multiple_of(1024) {
                        thread::yield_now();
                    } else {
                        std::hint::spin_loop();
                    }
                }
                self.0.state.store(IDLE, Ordering::Relaxed);
            }
        }
        let wait = WaitForHelper(shared);
        here();
        drop(wait);
        // SAFETY: the helper wrote `panic` before `DONE`, which `wait` saw.
        if let Some(payload) = unsafe { (*shared.panic.get()).take() } {
            resume_unwind(payload);
        }
    }
}

impl Drop for SecondThread {
    fn drop(&mut self) {
        self.shared.state.store(STOP, Ordering::Release);
        if let Some(handle) = self.handle.take() {
            handle.thread().unpark();
            let _ = handle.join();
        }
    }
}

/// The helper's loop: spin for a job, sleep after [`SPIN`] of none, run it, report done.
fn serve(shared: &Shared) {
    loop {
        let idle_since = Instant::now();
        let mut spins = 0u32;
        loop {
            match shared.state.load(Ordering::Acquire) {
                POSTED => break,
                STOP => return,
                _ => {}
            }
            spins = spins.wrapping_add(1);
            // `park` may return early; the loop looks again. A job posted before the park
            // has unparked it already, so the park returns at once.
            if spins.is_multiple_of(64) && idle_since.elapsed() > SPIN {
                thread::park();
            } else {
                std::hint::spin_loop();
            }
        }
        // SAFETY: `POSTED` (acquired above) hands `job` to this thread, and the caller keeps
        // the closure alive and untouched until it sees `DONE`.
        let outcome = unsafe {
            let job = (*shared.job.get()).take().expect("a posted job");
            catch_unwind(AssertUnwindSafe(|| (job.call)(job.data)))
        };
        if let Err(payload) = outcome {
            // SAFETY: the caller reads `panic` only after `DONE`, stored below.
            unsafe { *shared.panic.get() = Some(payload) };
        }
        shared.state.store(DONE, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_halves_run_and_write_their_own_data() {
        let mut second = SecondThread::spawn().expect("a thread");
        for round in 0..1000u32 {
            let (mut left, mut right) = (vec![0u32; 64], vec![0u32; 64]);
            second.join(|| left.iter_mut().enumerate().for_each(|(i, v)| *v = round + i as u32), || right.fill(round));
            assert!(left.iter().enumerate().all(|(i, v)| *v == round + i as u32) && right.iter().all(|v| *v == round));
        }
        // After a sleep (past the spin) the helper still answers.
        thread::sleep(SPIN * 4);
        let mut seen = 0;
        second.join(|| seen = 7, || {});
        assert_eq!(seen, 7);
    }

    #[test]
    fn a_panic_on_either_side_reaches_the_caller_and_the_thread_goes_on() {
        let mut second = SecondThread::spawn().expect("a thread");
        let helper = catch_unwind(AssertUnwindSafe(|| second.join(|| panic!("helper half"), || {})));
        assert_eq!(helper.unwrap_err().downcast_ref::<&str>(), Some(&"helper half"));
        let mut done = false;
        let here = catch_unwind(AssertUnwindSafe(|| second.join(|| done = true, || panic!("caller half"))));
        assert_eq!(here.unwrap_err().downcast_ref::<&str>(), Some(&"caller half"));
        assert!(done, "the helper's half ran to its end before the caller's panic went on");
        let mut after = 0;
        second.join(|| after = 1, || {});
        assert_eq!(after, 1, "the helper serves after both panics");
    }
}
