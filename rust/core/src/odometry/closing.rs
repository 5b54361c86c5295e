//! Where loop closure runs: inline in the mapper (sequential mapping: deterministic) or on a
//! thread of its own (concurrent mapping), so that describing each keyframe that leaves the
//! window, verifying its candidates and solving the pose graph do not hold up the mapping
//! thread, which is what tracking waits for when keyframes come every other frame.
//!
//! The mapper hands over each marginalized keyframe (its pyramid and map points) in order; the
//! loop side describes it, looks for a revisit and, when one is accepted, writes the new
//! corrections into the trajectory store (see [`crate::loops`]). Keyframes of the segment that
//! are not in the pose graph yet (the window's, and those the loop thread has not reached)
//! take the correction of the keyframe that closed the loop, as do the keyframes to come.
//! [`LoopClosing::wait`] waits until everything handed over is done (`flush`, refinement).

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, RwLock};
use std::thread::JoinHandle;
use std::time::Instant;

use crate::camera::PinholeCamera;
use crate::geometry::{Se3, Sim3};
use crate::image::Pyramid;
use crate::loops::{LoopCloser, LoopEvent, Place};

use super::store::TrajectoryStore;

/// A keyframe that left the window, to be described and checked for a revisit.
pub(crate) struct LeftWindow {
    pub id: usize,
    pub segment: usize,
    pub pyramid: Arc<Pyramid>,
    /// Its map points: level-0 pixel and inverse depth.
    pub points: Vec<([f64; 2], f64)>,
}

enum LoopJob {
    Add(LeftWindow),
    /// A new map segment starts: forget the places of the last one.
    Clear,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Describe the keyframe, look for a revisit and apply the correction it brings.
fn close(closer: &mut LoopCloser, store: &RwLock<TrajectoryStore>, camera: &PinholeCamera, kf: LeftWindow) {
    let t0 = Instant::now();
    let t_kw = store.read().unwrap_or_else(|poisoned| poisoned.into_inner()).keyframe_poses[kf.id];
    closer.keyframes.push(kf.id);
    if !closer.is_new_place(kf.id, &t_kw, &kf.points, camera) {
        return;
    }
    let place = Place::new(kf.id, kf.segment, &kf.pyramid, &kf.points);
    let described = t0.elapsed().as_secs_f64();
    let found = closer.add(place, &t_kw, camera);
    if crate::diagnostics::enabled() {
        eprintln!("place kf {}: {} points, described in {:.2} ms, candidates checked in {:.2} ms", kf.id, kf.points.len(), 1e3 * described, 1e3 * (t0.elapsed().as_secs_f64() - described));
    }
    let Some(found) = found else { return };
    let mut ids = closer.keyframes.clone();
    ids.sort_unstable();
    // The nodes are keyframes that left the window: their poses no longer change, so the graph
    // is solved without holding the store (tracking reads it meanwhile).
    let nodes: Vec<(usize, Se3, Sim3)> = {
        let store = store.read().unwrap_or_else(|poisoned| poisoned.into_inner());
        ids.iter().map(|&id| (id, store.keyframe_poses[id], store.keyframe_corrections[id])).collect()
    };
    let Ok(Some(corrections)) = closer.correct(found, &nodes) else { return };
    let mut store = store.write().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(event) = closer.loops.last_mut() {
        event.query_frame = store.keyframe_frames[event.query];
        event.candidate_frame = store.keyframe_frames[event.candidate];
    }
    for (&id, w) in ids.iter().zip(&corrections) {
        store.keyframe_corrections[id] = *w;
    }
    // The segment's other keyframes (in the window, or not described yet) and the ones to come
    // follow the keyframe that closed the loop.
    let at_query = corrections[ids.binary_search(&found.query).expect("the query is a node")];
    for id in 0..store.keyframe_corrections.len() {
        let segment = store.frames.get(store.keyframe_frames[id]).map(|r| r.segment);
        if segment == Some(kf.segment) && ids.binary_search(&id).is_err() {
            store.keyframe_corrections[id] = at_query;
        }
    }
    store.current_correction = at_query;
}

#[derive(Default)]
struct Queue {
    jobs: VecDeque<LoopJob>,
    busy: bool,
    shutdown: bool,
    failure: Option<String>,
    seconds: f64,
}

pub(crate) struct Shared {
    closer: Mutex<LoopCloser>,
    queue: Mutex<Queue>,
    work: Condvar,
    idle: Condvar,
    store: Arc<RwLock<TrajectoryStore>>,
    camera: PinholeCamera,
}

/// Give the calling thread the lowest scheduling priority (nice 19), so that where a core is
/// idle the loop work takes that one and otherwise yields to tracking and mapping. (That is not
/// free on every machine: on the 2-core VMs the benchmarks ran on, an idle-priority busy loop
/// beside a run halved its frames per second, so the loop work is also kept small in itself.)
/// Corrections are reported when done, and `wait` (flush) lets the work finish. Best effort:
/// where the system refuses, nothing changes.
fn run_in_idle_time() {
    #[cfg(target_os = "linux")]
    // SAFETY: plain system calls on the calling thread; a refused `setpriority` only leaves the
    // priority as it was.
    unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 19);
    }
}

fn run(shared: Arc<Shared>) {
    run_in_idle_time();
    loop {
        let job = {
            let mut q = lock(&shared.queue);
            while q.jobs.is_empty() && !q.shutdown {
                q = shared.work.wait(q).unwrap_or_else(|p| p.into_inner());
            }
            let Some(job) = q.jobs.pop_front() else { return };
            q.busy = true;
            job
        };
        let t0 = Instant::now();
        let done = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let mut closer = lock(&shared.closer);
            match job {
                LoopJob::Add(kf) => close(&mut closer, &shared.store, &shared.camera, kf),
                LoopJob::Clear => closer.clear(),
            }
        }));
        let mut q = lock(&shared.queue);
        if let Err(payload) = done {
            let msg = payload.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| payload.downcast_ref::<String>().cloned());
            q.failure = Some(msg.unwrap_or_else(|| "unknown panic".into()));
            q.jobs.clear();
        }
        q.seconds += t0.elapsed().as_secs_f64();
        q.busy = false;
        shared.idle.notify_all();
    }
}

/// Loop closure, inline or on its thread.
pub(crate) enum LoopClosing {
    Inline { closer: Box<LoopCloser>, store: Arc<RwLock<TrajectoryStore>>, camera: PinholeCamera, seconds: f64 },
    Threaded { shared: Arc<Shared>, thread: Option<JoinHandle<()>> },
}

impl LoopClosing {
    pub fn inline(closer: LoopCloser, store: Arc<RwLock<TrajectoryStore>>, camera: PinholeCamera) -> Self {
        LoopClosing::Inline { closer: Box::new(closer), store, camera, seconds: 0.0 }
    }

    /// A loop thread.
    pub fn threaded(closer: LoopCloser, store: Arc<RwLock<TrajectoryStore>>, camera: PinholeCamera) -> std::io::Result<Self> {
        let shared = Arc::new(Shared {
            closer: Mutex::new(closer),
            queue: Mutex::new(Queue::default()),
            work: Condvar::new(),
            idle: Condvar::new(),
            store,
            camera,
        });
        let worker = shared.clone();
        let thread = std::thread::Builder::new().name("ddso-loops".into()).spawn(move || run(worker))?;
        Ok(LoopClosing::Threaded { shared, thread: Some(thread) })
    }

    fn submit(&mut self, job: LoopJob) {
        match self {
            LoopClosing::Inline { closer, store, camera, seconds } => {
                let t0 = Instant::now();
                match job {
                    LoopJob::Add(kf) => close(closer, store, camera, kf),
                    LoopJob::Clear => closer.clear(),
                }
                *seconds += t0.elapsed().as_secs_f64();
            }
            LoopClosing::Threaded { shared, .. } => {
                lock(&shared.queue).jobs.push_back(job);
                shared.work.notify_one();
            }
        }
    }

    /// A keyframe left the window.
    pub fn add(&mut self, keyframe: LeftWindow) {
        self.submit(LoopJob::Add(keyframe));
    }

    /// A new map segment starts.
    pub fn clear(&mut self) {
        self.submit(LoopJob::Clear);
    }

    /// Wait until every keyframe handed over is done. A panic of the loop thread (a bug) is
    /// raised here, on the caller's thread.
    pub fn wait(&self) {
        if let LoopClosing::Threaded { shared, .. } = self {
            let mut q = lock(&shared.queue);
            while (!q.jobs.is_empty() || q.busy) && q.failure.is_none() {
                q = shared.idle.wait(q).unwrap_or_else(|p| p.into_inner());
            }
            if let Some(msg) = q.failure.take() {
                panic!("the loop-closure thread failed: {msg}");
            }
        }
    }

    /// The loops closed so far and the candidates refused (after the work in progress).
    pub fn events(&self) -> (Vec<LoopEvent>, usize) {
        let read = |c: &LoopCloser| (c.loops.clone(), c.refused);
        match self {
            LoopClosing::Inline { closer, .. } => read(closer),
            LoopClosing::Threaded { shared, .. } => read(&lock(&shared.closer)),
        }
    }

    /// Seconds spent on loop closure inline (on the mapper's thread; 0 on a thread of its own).
    pub fn inline_seconds(&self) -> f64 {
        match self {
            LoopClosing::Inline { seconds, .. } => *seconds,
            LoopClosing::Threaded { .. } => 0.0,
        }
    }

    /// Seconds spent on loop closure.
    pub fn seconds(&self) -> f64 {
        match self {
            LoopClosing::Inline { seconds, .. } => *seconds,
            LoopClosing::Threaded { shared, .. } => lock(&shared.queue).seconds,
        }
    }
}

impl Drop for LoopClosing {
    fn drop(&mut self) {
        if let LoopClosing::Threaded { shared, thread } = self {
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
