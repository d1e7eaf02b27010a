//! The kernels' parallel loop: tasks over rayon's threads, the calling thread among them.
//!
//! A rayon parallel iterator called from outside the pool hands the whole loop to the pool and
//! sleeps until a worker wakes it: on this project's 2-core VM an empty two-task loop costs
//! ~10 us, a third of a small kernel (MVSEC Entropy takes ~30 us). Here the caller takes tasks
//! from a shared counter itself while helpers (`rayon::spawn`, one per other thread of the
//! current pool) join as they wake up: an empty loop costs ~1 us, and 23 tasks of 1.7 us took
//! 22 us instead of 35.

use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicUsize, Ordering};
use std::sync::Arc;

/// A helper's state: not started, taking tasks, finished, or called off by the caller.
const PENDING: u8 = 0;
const RUNNING: u8 = 1;
const DONE: u8 = 2;
const CANCELLED: u8 = 3;

/// What the caller and its helpers share. It is reference-counted because a called-off helper
/// may start after the caller has returned: it then reads its state and nothing else.
struct Shared {
    next: AtomicUsize,
    helpers: Box<[AtomicU8]>,
    panicked: AtomicBool,
}

/// Runs `task(0) .. task(tasks - 1)`, each once, on the calling thread and the other threads of
/// the current rayon pool (the global one, or the one the caller runs in), and returns when all
/// are done. A panicking task makes this panic on the calling thread, after every task that
/// started has finished.
pub(crate) fn for_each_task(tasks: usize, task: impl Fn(usize) + Sync) {
    let helpers = rayon::current_num_threads().min(tasks).saturating_sub(1);
    if helpers == 0 {
        (0..tasks).for_each(task);
        return;
    }
    let shared = Arc::new(Shared {
        next: AtomicUsize::new(0),
        helpers: (0..helpers).map(|_| AtomicU8::new(PENDING)).collect(),
        panicked: AtomicBool::new(false),
    });
    let task: &(dyn Fn(usize) + Sync) = &task;
    // SAFETY: a helper calls `task` only after moving its state from PENDING to RUNNING, and
    // this function does not return (or unwind) before every helper is DONE or was moved from
    // PENDING to CANCELLED here: `task` outlives every call.
    let task_static: &'static (dyn Fn(usize) + Sync) = unsafe { std::mem::transmute(task) };
    for h in 0..helpers {
        let shared = Arc::clone(&shared);
        rayon::spawn(move || {
            let state = &shared.helpers[h];
            if state.compare_exchange(PENDING, RUNNING, Ordering::AcqRel, Ordering::Acquire).is_ok() {
                if panic::catch_unwind(AssertUnwindSafe(|| drain(&shared.next, tasks, task_static))).is_err() {
                    shared.panicked.store(true, Ordering::Relaxed);
                    shared.next.store(tasks, Ordering::Relaxed);
                }
                // Release: the task's writes are visible to the caller that sees DONE.
                state.store(DONE, Ordering::Release);
            }
        });
    }
    let mine = panic::catch_unwind(AssertUnwindSafe(|| drain(&shared.next, tasks, task)));
    if mine.is_err() {
        // No new task starts; the running ones finish.
        shared.next.store(tasks, Ordering::Relaxed);
    }
    for state in shared.helpers.iter() {
        if state.compare_exchange(PENDING, CANCELLED, Ordering::AcqRel, Ordering::Acquire).is_err() {
            let mut spins = 0u32;
            while state.load(Ordering::Acquire) != DONE {
                // A running helper is at most one task from done.
                if spins < 1 << 12 {
                    std::hint::spin_loop();
                    spins += 1;
                } else {
                    std::thread::yield_now();
                }
            }
        }
    }
    if let Err(payload) = mine {
        panic::resume_unwind(payload);
    }
    if shared.panicked.load(Ordering::Relaxed) {
        panic!("a kernel task panicked on a rayon thread");
    }
}

/// `h` rows cut into bands of about `rows` rows (at most `2 rows` with the rounding), as many
/// bands as a multiple of the current pool's threads when there are enough rows: 15 bands of 8
/// rows on 2 threads left one thread a band behind (7 % of a DSEC CostVolumeWarp). Band `b` is
/// rows `b h / n .. (b + 1) h / n` of `n = bands.len()`.
pub(crate) fn row_bands(h: usize, rows: usize) -> RowBands {
    let threads = rayon::current_num_threads().max(1);
    let mut n = (h / rows.max(1)).max(1);
    if n >= threads {
        n -= n % threads;
    }
    RowBands { h, n }
}

/// Bands of rows, from [`row_bands`].
#[derive(Clone, Copy, Debug)]
pub(crate) struct RowBands {
    h: usize,
    n: usize,
}

impl RowBands {
    pub(crate) fn len(self) -> usize {
        self.n
    }

    pub(crate) fn rows(self, band: usize) -> std::ops::Range<usize> {
        band * self.h / self.n..(band + 1) * self.h / self.n
    }

    /// The most rows in a band.
    pub(crate) fn max_rows(self) -> usize {
        self.h.div_ceil(self.n)
    }
}

/// Takes and runs tasks until none is left.
fn drain(next: &AtomicUsize, tasks: usize, task: &(dyn Fn(usize) + Sync)) {
    loop {
        let t = next.fetch_add(1, Ordering::Relaxed);
        if t >= tasks {
            return;
        }
        task(t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    fn counts(tasks: usize) -> Vec<usize> {
        let runs: Vec<AtomicUsize> = (0..tasks).map(|_| AtomicUsize::new(0)).collect();
        for_each_task(tasks, |t| {
            runs[t].fetch_add(1, Ordering::Relaxed);
        });
        runs.into_iter().map(AtomicUsize::into_inner).collect()
    }

    #[test]
    fn every_task_runs_once() {
        for tasks in [0, 1, 2, 3, 17, 1000] {
            for _ in 0..200 {
                assert!(counts(tasks).iter().all(|&n| n == 1), "{tasks} tasks");
            }
        }
    }

    #[test]
    fn runs_inside_a_pool_and_from_its_workers() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        pool.install(|| {
            assert!(counts(50).iter().all(|&n| n == 1));
            // Called from several workers at once, each call its own tasks.
            (0..8).into_par_iter().for_each(|_| assert!(counts(20).iter().all(|&n| n == 1)));
        });
        let single = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        single.install(|| assert!(counts(5).iter().all(|&n| n == 1)));
    }

    #[test]
    fn row_bands_tile_the_rows() {
        for h in [1, 2, 7, 8, 9, 15, 66, 120, 1000] {
            for rows in [1, 8, 16] {
                let bands = row_bands(h, rows);
                let mut next = 0;
                for b in 0..bands.len() {
                    let r = bands.rows(b);
                    assert!(r.start == next && !r.is_empty() && r.len() <= bands.max_rows(), "{h} rows by {rows}: {r:?}");
                    assert!(r.len() <= 2 * rows.max(1) || bands.len() == 1 && h < 2 * rows);
                    next = r.end;
                }
                assert_eq!(next, h);
            }
        }
        // On two threads, 120 rows by 8 are 14 bands (not 15).
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        assert_eq!(two.install(|| row_bands(120, 8).len()), 14);
    }

    #[test]
    fn a_panicking_task_panics_the_caller_after_the_others() {
        for _ in 0..20 {
            let finished = AtomicUsize::new(0);
            let result = panic::catch_unwind(AssertUnwindSafe(|| {
                for_each_task(64, |t| {
                    if t == 40 {
                        panic!("task 40");
                    }
                    std::thread::sleep(std::time::Duration::from_micros(20));
                    finished.fetch_add(1, Ordering::Relaxed);
                })
            }));
            assert!(result.is_err());
            // Nothing runs after the call returned.
            let after = finished.load(Ordering::Relaxed);
            std::thread::sleep(std::time::Duration::from_millis(2));
            assert_eq!(finished.load(Ordering::Relaxed), after);
        }
    }
}
