//! A bounded pool of filter threads shared by many scenarios, fair by
//! round-robin.
//!
//! A scenario's filter is a [`Task`]: a state that takes one *turn* at a
//! time, doing a bounded amount of work (its queued samples up to a time
//! slice, or a poll when a deadline is due), and says whether it has more
//! work now, only at a later time, or is finished. The pool keeps
//!
//! - a **run queue** of the tasks that have work, in FIFO order: a worker
//!   takes the task at the head, runs one turn, and puts it back at the
//!   tail if it still has work, so every task with work gets a turn before
//!   any gets a second one (a heavy scenario cannot starve a light one: the
//!   light one waits at most one turn of each other task with work);
//! - a **timer heap** of the tasks waiting for a time (a tick timeout, a
//!   checkpoint, a health refresh): due ones join the run queue's tail;
//! - a **notification** ([`Waker::notify`]) that work arrived: an idle task
//!   joins the run queue, a running one goes back to it after its turn
//!   instead of waiting for its timer (no lost wake-up).
//!
//! A task is never run by two workers at once: it is out of the pool's
//! hands while it runs. The pool decides only *when* a task runs, never
//! what it computes: a task sees its inputs in its own order whatever the
//! number of workers, so a scenario's estimates do not depend on the pool
//! (`tests/multi_scenario.rs` checks them against the offline twin with
//! one thread and two).
//!
//! The scheduling itself is [`Sched`], a state machine without threads or
//! clock (the caller passes the time), unit-tested deterministically; the
//! [`Pool`] runs it behind one mutex and a condition variable on its
//! worker threads.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

/// What a task said at the end of a turn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    /// It has more work now: back to the run queue's tail.
    Ready,
    /// Nothing to do until this time (or a notification); `None`: until a
    /// notification only.
    Wait(Option<Instant>),
    /// Finished: it is dropped and never runs again.
    Done,
}

/// One schedulable unit of work (a scenario's filter).
pub trait Task: Send + 'static {
    /// Do at most a bounded amount of work and say what is next.
    fn turn(&mut self, now: Instant) -> Turn;

    /// The turn panicked with `payload`; the task is dropped after this
    /// (default: dropped at once). The pool's worker survives.
    fn panicked(&mut self, payload: Box<dyn std::any::Any + Send>) {
        drop(payload);
    }
}

/// A task's handle in the pool.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TaskId(u64);

/// Where a task is.
#[derive(Debug)]
struct Slot<T> {
    /// `None` while a worker runs it.
    task: Option<T>,
    /// In the run queue.
    queued: bool,
    /// Notified while it ran: back to the run queue after its turn.
    notified: bool,
    /// The time it waits for, if any (a timer heap entry with another time
    /// is stale).
    wake: Option<Instant>,
}

/// The scheduling state: run queue, timers, notifications. No threads, no
/// clock.
#[derive(Debug)]
pub struct Sched<T> {
    next_id: u64,
    slots: HashMap<TaskId, Slot<T>>,
    run: VecDeque<TaskId>,
    timers: BinaryHeap<Reverse<(Instant, TaskId)>>,
}

impl<T> Default for Sched<T> {
    fn default() -> Self {
        Self {
            next_id: 0,
            slots: HashMap::new(),
            run: VecDeque::new(),
            timers: BinaryHeap::new(),
        }
    }
}

impl<T> Sched<T> {
    /// Add `task`; it is queued at once (its first turn starts it).
    pub fn add(&mut self, task: T) -> TaskId {
        let id = TaskId(self.next_id);
        self.next_id += 1;
        self.slots.insert(
            id,
            Slot {
                task: Some(task),
                queued: true,
                notified: false,
                wake: None,
            },
        );
        self.run.push_back(id);
        id
    }

    /// Work arrived for `id`: queue it unless it is queued already; if it
    /// is running, it is queued again after its turn. Returns whether the
    /// run queue grew (a worker should wake).
    pub fn notify(&mut self, id: TaskId) -> bool {
        let Some(slot) = self.slots.get_mut(&id) else {
            return false;
        };
        if slot.task.is_none() {
            slot.notified = true;
            false
        } else if slot.queued {
            false
        } else {
            slot.queued = true;
            slot.wake = None;
            self.run.push_back(id);
            true
        }
    }

    /// Queue the tasks whose time is due at `now`, earliest first.
    pub fn fire_timers(&mut self, now: Instant) {
        while let Some(Reverse((at, id))) = self.timers.peek().copied() {
            if at > now {
                break;
            }
            self.timers.pop();
            let Some(slot) = self.slots.get_mut(&id) else {
                continue;
            };
            // stale: it was notified, rescheduled or is running since
            if slot.wake != Some(at) || slot.queued || slot.task.is_none() {
                continue;
            }
            slot.wake = None;
            slot.queued = true;
            self.run.push_back(id);
        }
    }

    /// The earliest time a waiting task is due (stale entries included:
    /// waking for one costs a look at the heap).
    pub fn next_timer(&self) -> Option<Instant> {
        self.timers.peek().map(|Reverse((at, _))| *at)
    }

    /// The task at the head of the run queue, taken out to be run.
    pub fn take(&mut self) -> Option<(TaskId, T)> {
        while let Some(id) = self.run.pop_front() {
            let Some(slot) = self.slots.get_mut(&id) else {
                continue;
            };
            slot.queued = false;
            slot.notified = false;
            if let Some(task) = slot.task.take() {
                return Some((id, task));
            }
        }
        None
    }

    /// Hand back a task after its turn, which said `turn`. Returns whether
    /// the run queue grew.
    pub fn put_back(&mut self, id: TaskId, task: T, turn: Turn) -> bool {
        if turn == Turn::Done {
            self.slots.remove(&id);
            return false;
        }
        let Some(slot) = self.slots.get_mut(&id) else {
            return false;
        };
        slot.task = Some(task);
        match turn {
            Turn::Wait(wake) if !slot.notified => {
                slot.wake = wake;
                if let Some(at) = wake {
                    self.timers.push(Reverse((at, id)));
                }
                false
            }
            _ => {
                slot.notified = false;
                slot.queued = true;
                self.run.push_back(id);
                true
            }
        }
    }

    /// Drop a task that panicked (it is out, being run).
    pub fn remove(&mut self, id: TaskId) {
        self.slots.remove(&id);
    }

    /// Tasks in the pool (running ones included).
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }
}

struct Inner<T> {
    sched: Mutex<State<T>>,
    work: Condvar,
}

struct State<T> {
    sched: Sched<T>,
    stopping: bool,
}

impl<T> Inner<T> {
    fn lock(&self) -> MutexGuard<'_, State<T>> {
        self.sched.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Worker threads running [`Task`]s round-robin. Dropping the pool stops
/// its workers after their current turns (tasks still in it are dropped).
pub struct Pool<T: Task> {
    inner: Arc<Inner<T>>,
    workers: Vec<JoinHandle<()>>,
}

/// Tells the pool that a task has work (see [`Sched::notify`]).
pub struct Waker<T: Task> {
    inner: Arc<Inner<T>>,
    id: TaskId,
}

impl<T: Task> Clone for Waker<T> {
    fn clone(&self) -> Self {
        Self {
            inner: self.inner.clone(),
            id: self.id,
        }
    }
}

impl<T: Task> Waker<T> {
    /// The task has work (a sample queued, its input closed): it runs soon.
    /// Cheap: one uncontended lock, no allocation.
    pub fn notify(&self) {
        if self.inner.lock().sched.notify(self.id) {
            self.inner.work.notify_one();
        }
    }
}

impl<T: Task> Pool<T> {
    /// Start `threads` workers (at least one), named `name-<i>`.
    ///
    /// # Errors
    /// The I/O error of spawning a thread (the ones started are stopped).
    pub fn new(threads: usize, name: &str) -> std::io::Result<Self> {
        let inner = Arc::new(Inner {
            sched: Mutex::new(State {
                sched: Sched::default(),
                stopping: false,
            }),
            work: Condvar::new(),
        });
        let mut pool = Self {
            inner,
            workers: Vec::new(),
        };
        for i in 0..threads.max(1) {
            let inner = pool.inner.clone();
            let w = std::thread::Builder::new()
                .name(format!("{name}-{i}"))
                .spawn(move || worker(&inner))?;
            pool.workers.push(w);
        }
        Ok(pool)
    }

    /// Worker threads.
    pub fn threads(&self) -> usize {
        self.workers.len()
    }

    /// Add `task`; its first turn comes soon.
    pub fn spawn(&self, task: T) -> Waker<T> {
        let id = self.inner.lock().sched.add(task);
        self.inner.work.notify_one();
        Waker {
            inner: self.inner.clone(),
            id,
        }
    }

    /// Tasks in the pool.
    pub fn tasks(&self) -> usize {
        self.inner.lock().sched.len()
    }
}

impl<T: Task> Drop for Pool<T> {
    fn drop(&mut self) {
        self.inner.lock().stopping = true;
        self.inner.work.notify_all();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

fn worker<T: Task>(inner: &Inner<T>) {
    let mut st = inner.lock();
    loop {
        if st.stopping {
            return;
        }
        let now = Instant::now();
        st.sched.fire_timers(now);
        if let Some((id, mut task)) = st.sched.take() {
            // more queued than this worker takes: wake another one
            if !st.sched.run.is_empty() {
                inner.work.notify_one();
            }
            drop(st);
            let turn = catch_unwind(AssertUnwindSafe(|| task.turn(Instant::now())));
            let turn = match turn {
                Ok(t) => Ok(t),
                Err(payload) => {
                    task.panicked(payload);
                    Err(())
                }
            };
            st = inner.lock();
            match turn {
                Ok(t) => {
                    st.sched.put_back(id, task, t);
                }
                Err(()) => {
                    st.sched.remove(id);
                    drop(task);
                }
            }
            continue;
        }
        st = match st.sched.next_timer() {
            Some(at) => {
                let wait = at.saturating_duration_since(now);
                inner.work.wait_timeout(st, wait).unwrap_or_else(|p| p.into_inner()).0
            }
            None => inner.work.wait(st).unwrap_or_else(|p| p.into_inner()),
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::time::Duration;

    /// Run turns on `sched` until `turns` have been taken; each task's turn
    /// is `f(name, turn_of_that_task)`. Returns the names in turn order.
    fn drive(sched: &mut Sched<&'static str>, turns: usize, mut f: impl FnMut(&str, usize) -> Turn) -> Vec<String> {
        let mut seen: HashMap<&str, usize> = HashMap::new();
        let mut order = Vec::new();
        let now = Instant::now();
        while order.len() < turns {
            sched.fire_timers(now);
            let Some((id, name)) = sched.take() else { break };
            let n = seen.entry(name).or_default();
            let t = f(name, *n);
            *n += 1;
            order.push(name.to_string());
            sched.put_back(id, name, t);
        }
        order
    }

    #[test]
    fn a_task_that_always_has_work_does_not_starve_one_that_sometimes_has() {
        let mut s = Sched::default();
        let _heavy = s.add("heavy");
        let light = s.add("light");
        // the light task has work at its first turn, then only when
        // notified; the heavy one always has work
        let order = drive(
            &mut s,
            4,
            |name, _| if name == "heavy" { Turn::Ready } else { Turn::Wait(None) },
        );
        assert_eq!(order, ["heavy", "light", "heavy", "heavy"]);
        assert!(s.notify(light), "an idle task is queued on notification");
        // it gets the very next turn after the heavy one's current turn
        let order = drive(
            &mut s,
            3,
            |name, _| if name == "heavy" { Turn::Ready } else { Turn::Wait(None) },
        );
        assert_eq!(order, ["heavy", "light", "heavy"]);
    }

    #[test]
    fn turns_are_round_robin_among_tasks_with_work() {
        let mut s = Sched::default();
        for name in ["a", "b", "c"] {
            s.add(name);
        }
        let order = drive(&mut s, 9, |_, _| Turn::Ready);
        assert_eq!(order, ["a", "b", "c", "a", "b", "c", "a", "b", "c"]);
    }

    #[test]
    fn a_notification_while_running_requeues_after_the_turn() {
        let mut s = Sched::default();
        let id = s.add("x");
        let (got, task) = s.take().unwrap();
        assert_eq!(got, id);
        // work arrives while it runs: not queued twice, not lost
        assert!(!s.notify(id));
        assert!(!s.notify(id));
        assert!(s.take().is_none(), "never run by two workers at once");
        assert!(s.put_back(id, task, Turn::Wait(None)), "its Wait is overridden");
        assert!(s.take().is_some());
        assert!(s.take().is_none(), "queued once");
    }

    #[test]
    fn timers_wake_tasks_in_time_order_and_stale_ones_are_skipped() {
        let mut s = Sched::default();
        let t0 = Instant::now();
        let a = s.add("a");
        let b = s.add("b");
        let (ia, ta) = s.take().unwrap();
        let (ib, tb) = s.take().unwrap();
        s.put_back(ia, ta, Turn::Wait(Some(t0 + Duration::from_millis(20))));
        s.put_back(ib, tb, Turn::Wait(Some(t0 + Duration::from_millis(10))));
        assert_eq!(s.next_timer(), Some(t0 + Duration::from_millis(10)));
        s.fire_timers(t0 + Duration::from_millis(5));
        assert!(s.take().is_none(), "nothing due yet");
        s.fire_timers(t0 + Duration::from_millis(30));
        assert_eq!(s.take().map(|(id, _)| id), Some(b));
        assert_eq!(s.take().map(|(id, _)| id), Some(a));
        // a notified task's old timer is stale: it does not run twice
        let mut s = Sched::default();
        let c = s.add("c");
        let (ic, tc) = s.take().unwrap();
        s.put_back(ic, tc, Turn::Wait(Some(t0 + Duration::from_millis(10))));
        s.notify(c);
        let (ic, tc) = s.take().unwrap();
        s.put_back(ic, tc, Turn::Wait(None));
        s.fire_timers(t0 + Duration::from_secs(1));
        assert!(s.take().is_none(), "a stale timer ran the task");
    }

    #[test]
    fn done_tasks_leave() {
        let mut s = Sched::default();
        let id = s.add("x");
        let (_, t) = s.take().unwrap();
        s.put_back(id, t, Turn::Done);
        assert!(s.is_empty());
        assert!(!s.notify(id), "notifying a finished task is a no-op");
    }

    /// A task of the threaded tests: counts its turns, checks it is never
    /// run twice at once, busy for `work` per turn.
    struct Probe {
        turns: Arc<AtomicUsize>,
        running: Arc<AtomicBool>,
        overlap: Arc<AtomicBool>,
        work: Duration,
        /// Always has work (a hog), or only when notified.
        hog: bool,
        until: usize,
    }

    impl Task for Probe {
        fn turn(&mut self, _: Instant) -> Turn {
            if self.running.swap(true, Ordering::AcqRel) {
                self.overlap.store(true, Ordering::Release);
            }
            let t0 = Instant::now();
            while t0.elapsed() < self.work {
                std::hint::spin_loop();
            }
            self.running.store(false, Ordering::Release);
            let n = self.turns.fetch_add(1, Ordering::AcqRel) + 1;
            if n >= self.until {
                Turn::Done
            } else if self.hog {
                Turn::Ready
            } else {
                Turn::Wait(None)
            }
        }
    }

    fn probe(hog: bool, work: Duration, until: usize) -> (Probe, Arc<AtomicUsize>, Arc<AtomicBool>) {
        let turns = Arc::new(AtomicUsize::new(0));
        let overlap = Arc::new(AtomicBool::new(false));
        let p = Probe {
            turns: turns.clone(),
            running: Arc::new(AtomicBool::new(false)),
            overlap: overlap.clone(),
            work,
            hog,
            until,
        };
        (p, turns, overlap)
    }

    #[test]
    fn on_one_thread_a_notified_task_runs_while_hogs_always_have_work() {
        let pool = Pool::new(1, "test-pool").unwrap();
        let mut hogs = Vec::new();
        for _ in 0..3 {
            let (p, turns, _) = probe(true, Duration::from_micros(200), usize::MAX);
            pool.spawn(p);
            hogs.push(turns);
        }
        let (light, light_turns, _) = probe(false, Duration::ZERO, usize::MAX);
        let waker = pool.spawn(light);
        let t0 = Instant::now();
        while light_turns.load(Ordering::Acquire) < 1 {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the light task's first turn starved"
            );
            std::thread::sleep(Duration::from_millis(1));
        }
        for i in 1..=20 {
            waker.notify();
            // each notification gets its turn, whatever the hogs do
            let t0 = Instant::now();
            while light_turns.load(Ordering::Acquire) < i + 1 {
                assert!(t0.elapsed() < Duration::from_secs(10), "the light task starved");
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        assert!(hogs.iter().all(|h| h.load(Ordering::Acquire) > 0));
    }

    #[test]
    fn a_task_is_never_run_by_two_workers_at_once() {
        let pool = Pool::new(4, "test-pool").unwrap();
        let (p, turns, overlap) = probe(true, Duration::from_micros(50), 2000);
        let waker = pool.spawn(p);
        let t0 = Instant::now();
        while turns.load(Ordering::Acquire) < 2000 {
            waker.notify(); // notifications while it runs must not double-run it
            assert!(t0.elapsed() < Duration::from_secs(20), "the task did not finish");
            std::thread::yield_now();
        }
        assert!(!overlap.load(Ordering::Acquire), "two workers ran one task at once");
        let t0 = Instant::now();
        while pool.tasks() > 0 {
            assert!(t0.elapsed() < Duration::from_secs(5), "a done task stayed in the pool");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn a_panicking_task_leaves_and_the_worker_goes_on() {
        struct Boom;
        impl Task for Boom {
            fn turn(&mut self, _: Instant) -> Turn {
                panic!("boom")
            }
        }
        // both task types in one pool: an enum
        enum Either {
            Boom(Boom),
            Probe(Probe),
        }
        impl Task for Either {
            fn turn(&mut self, now: Instant) -> Turn {
                match self {
                    Either::Boom(b) => b.turn(now),
                    Either::Probe(p) => p.turn(now),
                }
            }
        }
        let pool = Pool::new(1, "test-pool").unwrap();
        pool.spawn(Either::Boom(Boom));
        let (p, turns, _) = probe(true, Duration::ZERO, 10);
        pool.spawn(Either::Probe(p));
        let t0 = Instant::now();
        while turns.load(Ordering::Acquire) < 10 {
            assert!(t0.elapsed() < Duration::from_secs(5), "the worker died with the panic");
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}
