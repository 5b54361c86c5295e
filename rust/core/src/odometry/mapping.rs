//! Where the mapping work runs: inline on the tracking thread (sequential mapping:
//! deterministic, what the tests use) or on a mapping thread of its own (concurrent mapping:
//! window optimization, marginalization, activation and tracing overlap with the tracking of
//! the next frames, on the second core).
//!
//! The tracking side submits one job per tracked frame: a keyframe, or candidate tracing, in
//! order. By default it keeps at most one keyframe in flight: a frame that asks to become a
//! keyframe while the mapper is still on the previous one waits for it and asks again against
//! the new keyframe, so keyframe decisions are those of sequential mapping and only the frames
//! in between are tracked against the older keyframe. With `Settings::mapping_wait_score` above
//! 1, such a frame is queued as a candidate instead (unless it moved too far); the mapper aligns
//! the newest candidate of a batch on the keyframe it just made and makes it only if the
//! keyframe criterion still asks for it there. No frame is dropped or left untraced. The
//! outcomes (new tracking references) are picked up by the tracking side before its next
//! frame; `drain` waits for the queue to empty.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

use crate::image::Pyramid;
use crate::residual::AffineBrightness;

use super::mapper::{KeyframeJob, Mapper, Outcome};

/// Work for the mapper.
pub(crate) enum Job {
    /// Trace the candidates in a tracked frame.
    Trace { index: usize, pyramid: Arc<Pyramid>, affine: AffineBrightness, exposure: f64 },
    /// Make the frame a keyframe.
    Keyframe(KeyframeJob),
}

fn process(mapper: &mut Mapper, job: &Job) -> Option<Outcome> {
    match job {
        Job::Trace { index, pyramid, affine, exposure } => {
            mapper.trace(*index, pyramid, *affine, *exposure);
            None
        }
        Job::Keyframe(k) => match mapper.requeued_keyframe(k) {
            Some(job) => Some(mapper.make_keyframe(&job)),
            None => {
                mapper.trace(k.index, &k.pyramid, k.affine, k.exposure);
                None
            }
        },
    }
}

/// The queue between the two threads.
#[derive(Default)]
struct Queue {
    jobs: VecDeque<Job>,
    outcomes: Vec<Outcome>,
    busy: bool,
    shutdown: bool,
    /// A panic in the mapping thread (a bug), raised again on the tracking thread.
    failure: Option<String>,
    /// Seconds the mapping thread spent working.
    busy_seconds: f64,
    /// Seconds callers spent waiting for it in [`Mapping::drain`].
    waited_seconds: f64,
}

pub(crate) struct Shared {
    mapper: Mutex<Mapper>,
    queue: Mutex<Queue>,
    /// Signals the mapping thread that jobs arrived (or that it should stop).
    work: Condvar,
    /// Signals waiting callers that the queue ran empty.
    idle: Condvar,
    pool: Option<Arc<rayon::ThreadPool>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The mapping thread's loop.
fn run(shared: Arc<Shared>) {
    loop {
        let batch: Vec<Job> = {
            let mut q = lock(&shared.queue);
            while q.jobs.is_empty() && !q.shutdown {
                q = shared.work.wait(q).unwrap_or_else(|p| p.into_inner());
            }
            if q.jobs.is_empty() {
                return; // shut down with nothing left to do
            }
            q.busy = true;
            q.jobs.drain(..).collect()
        };
        let t0 = Instant::now();
        let batch = plan(batch);
        let done = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let work = || {
                let mut mapper = lock(&shared.mapper);
                batch.iter().filter_map(|j| process(&mut mapper, j)).collect::<Vec<_>>()
            };
            match &shared.pool {
                Some(p) => p.install(work),
                None => work(),
            }
        }));
        let mut q = lock(&shared.queue);
        match done {
            Ok(outcomes) => q.outcomes.extend(outcomes),
            Err(payload) => {
                let msg = payload.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| payload.downcast_ref::<String>().cloned());
                q.failure = Some(msg.unwrap_or_else(|| "unknown panic".into()));
            }
        }
        q.busy_seconds += t0.elapsed().as_secs_f64();
        q.busy = false;
        shared.idle.notify_all();
    }
}

/// What to do with a batch of queued jobs: in order, except that of several keyframe requests
/// (queued candidates, see the module doc) only the newest is kept (the others are traced).
fn plan(batch: Vec<Job>) -> Vec<Job> {
    let last_keyframe = batch.iter().rposition(|j| matches!(j, Job::Keyframe(_)));
    batch
        .into_iter()
        .enumerate()
        .map(|(i, job)| match job {
            Job::Keyframe(k) if Some(i) != last_keyframe => Job::Trace { index: k.index, pyramid: k.pyramid, affine: k.affine, exposure: k.exposure },
            other => other,
        })
        .collect()
}

/// The queued outcomes; a failure of the mapping thread is raised here, on the caller's thread
/// (where the bindings turn it into an error instead of a hang).
fn take_outcomes(q: &mut Queue) -> Vec<Outcome> {
    if let Some(msg) = q.failure.take() {
        q.jobs.clear();
        panic!("the mapping thread failed: {msg}");
    }
    std::mem::take(&mut q.outcomes)
}

/// The mapper, inline or on its thread.
pub(crate) enum Mapping {
    Sequential(Box<Mapper>),
    Concurrent { shared: Arc<Shared>, thread: Option<JoinHandle<()>> },
}

impl Mapping {
    pub fn sequential(mapper: Mapper) -> Self {
        Mapping::Sequential(Box::new(mapper))
    }

    /// A mapper on its own thread, working inside `pool` when given.
    pub fn concurrent(mapper: Mapper, pool: Option<Arc<rayon::ThreadPool>>) -> std::io::Result<Self> {
        let shared = Arc::new(Shared { mapper: Mutex::new(mapper), queue: Mutex::new(Queue::default()), work: Condvar::new(), idle: Condvar::new(), pool });
        let worker = shared.clone();
        let thread = std::thread::Builder::new().name("ddso-mapping".into()).spawn(move || run(worker))?;
        Ok(Mapping::Concurrent { shared, thread: Some(thread) })
    }

    pub fn is_concurrent(&self) -> bool {
        matches!(self, Mapping::Concurrent { .. })
    }

    /// Hand a job to the mapper. Sequential mapping does it now; concurrent mapping queues it
    /// and, with `wait`, waits until everything queued is done. Returns the outcomes ready.
    pub fn submit(&mut self, job: Job, wait: bool) -> Vec<Outcome> {
        match self {
            Mapping::Sequential(m) => process(m, &job).into_iter().collect(),
            Mapping::Concurrent { shared, .. } => {
                {
                    let mut q = lock(&shared.queue);
                    q.jobs.push_back(job);
                    shared.work.notify_one();
                }
                if wait {
                    self.drain()
                } else {
                    self.poll()
                }
            }
        }
    }

    /// The outcomes ready now, without waiting.
    pub fn poll(&mut self) -> Vec<Outcome> {
        match self {
            Mapping::Sequential(_) => Vec::new(),
            Mapping::Concurrent { shared, .. } => take_outcomes(&mut lock(&shared.queue)),
        }
    }

    /// Wait until the mapper has done every queued job; their outcomes.
    pub fn drain(&mut self) -> Vec<Outcome> {
        match self {
            Mapping::Sequential(_) => Vec::new(),
            Mapping::Concurrent { shared, .. } => {
                let t0 = Instant::now();
                let mut q = lock(&shared.queue);
                while (!q.jobs.is_empty() || q.busy) && q.failure.is_none() {
                    q = shared.idle.wait(q).unwrap_or_else(|p| p.into_inner());
                }
                q.waited_seconds += t0.elapsed().as_secs_f64();
                take_outcomes(&mut q)
            }
        }
    }

    /// Run `f` on the mapper (concurrent mapping: after its current job). Call [`Self::drain`]
    /// first when `f` must see every queued frame.
    pub fn with<R>(&mut self, f: impl FnOnce(&mut Mapper) -> R) -> R {
        match self {
            Mapping::Sequential(m) => f(m),
            Mapping::Concurrent { shared, .. } => f(&mut lock(&shared.mapper)),
        }
    }

    /// Read the mapper (concurrent mapping: after its current job).
    pub fn read<R>(&self, f: impl FnOnce(&Mapper) -> R) -> R {
        match self {
            Mapping::Sequential(m) => f(m),
            Mapping::Concurrent { shared, .. } => f(&lock(&shared.mapper)),
        }
    }

    /// Read the mapper if it is not working right now (`None` while a concurrent job runs).
    pub fn try_read<R>(&self, f: impl FnOnce(&Mapper) -> R) -> Option<R> {
        match self {
            Mapping::Sequential(m) => Some(f(m)),
            Mapping::Concurrent { shared, .. } => match shared.mapper.try_lock() {
                Ok(m) => Some(f(&m)),
                Err(std::sync::TryLockError::Poisoned(p)) => Some(f(&p.into_inner())),
                Err(std::sync::TryLockError::WouldBlock) => None,
            },
        }
    }

    /// Seconds the mapping thread has worked (0 in sequential mapping).
    pub fn busy_seconds(&self) -> f64 {
        match self {
            Mapping::Sequential(_) => 0.0,
            Mapping::Concurrent { shared, .. } => lock(&shared.queue).busy_seconds,
        }
    }

    /// Seconds callers have waited for the mapping thread (0 in sequential mapping).
    pub fn waited_seconds(&self) -> f64 {
        match self {
            Mapping::Sequential(_) => 0.0,
            Mapping::Concurrent { shared, .. } => lock(&shared.queue).waited_seconds,
        }
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        if let Mapping::Concurrent { shared, thread } = self {
            {
                let mut q = lock(&shared.queue);
                q.shutdown = true;
                q.jobs.clear();
                shared.work.notify_all();
            }
            if let Some(t) = thread.take() {
                let _ = t.join();
            }
        }
    }
}
