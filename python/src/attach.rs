//! `liftrl.attach`: a Python learner in a running pipeline (`liftrl train --learner external`).
//!
//! [`Attached`] is `learner::external::External` for Python: it collects each iteration's
//! segments and hands them over as [`Segment`] objects whose arrays are numpy views of the
//! shared-memory samples themselves (read-only, no copy). A segment's samples go back to the
//! workers when the segment and every array taken from it are gone (CPython frees them as soon
//! as the last reference goes); until then the workers' queues fill and the workers wait, so a
//! slow learner slows the run and loses nothing. `push_weights` publishes new weights after the
//! actor's own checks.
//!
//! Both classes hold iceoryx2 ports and samples, which belong to the thread that made them
//! (`unsendable`: using them from another thread raises). The GIL is released while waiting.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use learner::external::{External, PushError};
use learner::ppo::UpdateStats;
use learner::rollout::Segment as HeldSegment;
use learner::session::Poll;
use numpy::ndarray::{ArrayView, IxDyn};
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArray1, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyTimeoutError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use shared::ipc::payload::{ActionLayout, StepLayout};
use shared::layout::{ACT_DIM, OBS_DIM};
use shared::rundir::RunDir;

/// Lets a closure that holds this thread's own (non-`Send`) objects run with the GIL released.
/// Sound because `Python::detach` runs the closure on the calling thread; nothing crosses.
struct SameThread<T>(T);
// SAFETY: see above — the value never leaves the thread that owns it.
unsafe impl<T> Send for SameThread<T> {}
// SAFETY: as above.
unsafe impl<T> Sync for SameThread<T> {}

fn runtime_error(e: impl std::fmt::Display) -> PyErr {
    PyRuntimeError::new_err(e.to_string())
}

fn push_error(e: PushError) -> PyErr {
    match e {
        PushError::Weights(w) => PyValueError::new_err(format!("push_weights: {w}")),
        PushError::NotCollected { .. } | PushError::Learner(_) => runtime_error(e),
    }
}

/// The learner of a run started with `liftrl train --learner external` (see the module docs).
#[pyclass(module = "liftrl._liftrl", unsendable)]
pub struct Attached {
    ext: External,
    step_layout: StepLayout,
    action_layout: ActionLayout,
}

#[pymethods]
impl Attached {
    /// Joins the run in `run_dir`: publishes the weights it starts from (the run's latest
    /// checkpoint, or a fresh model) and tells the launcher, which then starts the actor and
    /// the workers.
    #[new]
    fn new(py: Python<'_>, run_dir: PathBuf) -> PyResult<Self> {
        shared::ipc::init_logging();
        let run = RunDir::new(&run_dir);
        let ext = py.detach(|| External::open(&run, None).map(SameThread).map_err(|e| e.to_string())).map_err(PyRuntimeError::new_err)?.0;
        let p = &ext.config().pipeline;
        let (envs, k) = (p.envs_per_worker, ext.config().model.chunk_len);
        Ok(Self { step_layout: StepLayout::new(envs), action_layout: ActionLayout::new(envs, k), ext })
    }

    /// The run's resolved config as JSON.
    #[getter]
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(self.ext.config()).map_err(runtime_error)
    }

    /// The model's config as JSON (a checkpoint's `liftrl.model_config`).
    #[getter]
    fn model_config_json(&self) -> PyResult<String> {
        serde_json::to_string(self.ext.model().config()).map_err(runtime_error)
    }

    /// `(name, offset, shape)` of every tensor in the flat weights, in order; the
    /// normaliser's `obs_norm.mean` and `obs_norm.var` come last.
    fn layout(&self) -> Vec<(String, usize, Vec<usize>)> {
        let model = self.ext.model();
        let mut v: Vec<(String, usize, Vec<usize>)> =
            model.layout().entries().iter().map(|e| (e.name.clone(), e.offset, e.shape.clone())).collect();
        let np = model.num_params();
        v.push(("obs_norm.mean".into(), np, vec![OBS_DIM]));
        v.push(("obs_norm.var".into(), np + OBS_DIM, vec![OBS_DIM]));
        v
    }

    /// Floats of the flat weights.
    #[getter]
    fn n_floats(&self) -> usize {
        self.ext.model().flat_len()
    }

    /// The iteration being collected (= version of the weights the actor acts with).
    #[getter]
    fn iteration(&self) -> u64 {
        self.ext.iteration()
    }

    /// Iterations of the run (`run.iterations`).
    #[getter]
    fn iterations(&self) -> u64 {
        self.ext.config().run.iterations
    }

    /// Env steps collected so far.
    #[getter]
    fn env_steps(&self) -> u64 {
        self.ext.env_steps()
    }

    /// Whether the run's iterations are done.
    #[getter]
    fn finished(&self) -> bool {
        self.ext.finished()
    }

    /// A copy of the current weights, flat float32.
    fn weights<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        PyArray1::from_vec(py, self.ext.weights())
    }

    /// Waits for the current iteration's segments (one per live worker) and returns them;
    /// `None` when the run is being stopped. Raises `TimeoutError` after `timeout` seconds.
    #[pyo3(signature = (timeout=None))]
    fn collect(slf: Bound<'_, Self>, timeout: Option<f64>) -> PyResult<Option<Vec<Py<Segment>>>> {
        let py = slf.py();
        let t0 = Instant::now();
        let data = loop {
            let polled = {
                let mut me = slf.borrow_mut();
                let ext = SameThread(&mut me.ext);
                py.detach(move || {
                    let ext = ext;
                    ext.0.poll_collect(Duration::from_millis(100)).map(SameThread)
                })
            };
            match polled.map_err(push_error)?.0 {
                Poll::Ready(c) => break c,
                Poll::Stop => return Ok(None),
                Poll::Pending => {}
            }
            py.check_signals()?;
            if let Some(limit) = timeout {
                if t0.elapsed().as_secs_f64() > limit {
                    return Err(PyTimeoutError::new_err(format!(
                        "collect: the segments of iteration {} did not arrive within {limit} s",
                        slf.borrow().ext.iteration()
                    )));
                }
            }
        };
        let me = slf.borrow();
        data.segments
            .into_iter()
            .map(|held| Py::new(py, Segment { held, step_layout: me.step_layout, action_layout: me.action_layout }))
            .collect::<PyResult<Vec<_>>>()
            .map(Some)
    }

    /// Receives what is waiting without blocking: call it now and then in a long update so the
    /// workers collecting the next segment do not wait.
    fn pump(&mut self) -> PyResult<()> {
        self.ext.pump().map_err(runtime_error)
    }

    /// Publishes `weights` (flat float32, `n_floats` long, the layout of `layout()`) as the
    /// next version; the actor hot-swaps them. Refused with `ValueError` (and the run goes on)
    /// on a wrong length or dtype or a non-finite value. `stats` fills the metrics CSV's
    /// update columns (`loss/policy`, `loss/value`, …; see `STATS`). Returns the new version.
    #[pyo3(signature = (weights, stats=None))]
    fn push_weights(&mut self, weights: &Bound<'_, PyAny>, stats: Option<&Bound<'_, PyDict>>) -> PyResult<u64> {
        let arr = weights
            .cast::<PyArray1<f32>>()
            .map_err(|_| PyValueError::new_err(describe_not_f32_vector(weights, self.ext.model().flat_len())))?;
        let ro: PyReadonlyArray1<'_, f32> = arr.readonly();
        let flat = ro.as_slice().map_err(|_| PyValueError::new_err("push_weights: weights must be a contiguous array"))?;
        let mut s = UpdateStats::not_measured();
        if let Some(d) = stats {
            for (k, v) in d.iter() {
                let key: String = k.extract()?;
                let value: f64 =
                    v.extract().map_err(|_| PyValueError::new_err(format!("push_weights: stats[{key:?}] must be a number")))?;
                if !s.set(&key, value) {
                    return Err(PyValueError::new_err(format!(
                        "push_weights: unknown stat {key:?}; known: {}",
                        UpdateStats::COLUMNS.join(", ")
                    )));
                }
            }
        }
        self.ext.push(flat, &s).map_err(push_error)
    }

    /// Saves the current weights as a checkpoint (atomically) at `path`.
    fn save(&self, path: PathBuf) -> PyResult<()> {
        self.ext.save(&path).map_err(runtime_error)
    }

    /// Writes the final checkpoint and tells the launcher the learner is done (it stops the
    /// run). Returns the checkpoint's path.
    fn close(&self) -> PyResult<PathBuf> {
        self.ext.close().map_err(runtime_error)
    }
}

/// What is wrong with `weights` for `push_weights`, in words.
fn describe_not_f32_vector(weights: &Bound<'_, PyAny>, n: usize) -> String {
    match weights.cast::<numpy::PyUntypedArray>() {
        Ok(a) => format!("push_weights: weights must be a float32 array of shape ({n},), not {} of shape {:?}", a.dtype(), a.shape()),
        Err(_) => format!("push_weights: weights must be a numpy float32 array of shape ({n},), not {}", weights.get_type()),
    }
}

/// One worker's rollout segment, T chunk steps, viewed in shared memory (see the module docs).
#[pyclass(module = "liftrl._liftrl", unsendable)]
pub struct Segment {
    held: HeldSegment,
    step_layout: StepLayout,
    action_layout: ActionLayout,
}

/// A read-only numpy view of `data` (shape `shape`) that keeps `owner` alive.
fn view<'py>(owner: &Bound<'py, Segment>, data: &[f32], shape: &[usize]) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let v = ArrayView::from_shape(IxDyn(shape), data).map_err(runtime_error)?;
    // SAFETY: `data` lies in a sample the segment holds; the array keeps the segment alive
    // (its base object), and the segment never releases or moves its samples while alive.
    let arr = unsafe { PyArrayDyn::borrow_from_array(&v, owner.clone().into_any()) };
    arr.getattr("flags")?.setattr("writeable", false)?;
    Ok(arr)
}

/// Picks one field out of a step payload.
type StepField = for<'a> fn(&StepLayout, &'a [f32]) -> &'a [f32];
/// Picks one field out of an action payload.
type ActionField = for<'a> fn(&ActionLayout, &'a [f32]) -> &'a [f32];

impl Segment {
    /// One view per step sample `t ∈ range`, of the field `pick` selects.
    fn step_views<'py>(
        slf: &Bound<'py, Self>,
        range: std::ops::Range<usize>,
        shape: &[usize],
        pick: StepField,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let me = slf.borrow();
        let views = range.map(|t| view(slf, pick(&me.step_layout, me.held.steps[t].payload()), shape)).collect::<PyResult<Vec<_>>>()?;
        PyTuple::new(slf.py(), views)
    }

    /// T views `(E,)` of a per-env outcome of each chunk (its rewards, steps, ends): the field
    /// `pick` selects in the step samples that follow the chunks.
    fn chunk_outcome<'py>(slf: &Bound<'py, Self>, pick: StepField) -> PyResult<Bound<'py, PyTuple>> {
        let (n, e) = (slf.borrow().held.steps.len(), slf.borrow().envs());
        Self::step_views(slf, 1..n, &[e], pick)
    }

    /// One view per action sample, of the field `pick` selects.
    fn action_views<'py>(slf: &Bound<'py, Self>, shape: &[usize], pick: ActionField) -> PyResult<Bound<'py, PyTuple>> {
        let me = slf.borrow();
        let views = me.held.actions.iter().map(|a| view(slf, pick(&me.action_layout, a.payload()), shape)).collect::<PyResult<Vec<_>>>()?;
        PyTuple::new(slf.py(), views)
    }

    fn envs(&self) -> usize {
        self.step_layout.envs
    }
}

#[pymethods]
impl Segment {
    /// Worker slot.
    #[getter]
    fn worker(&self) -> usize {
        self.held.worker
    }

    /// Segment index (= the iteration it was collected for).
    #[getter]
    fn index(&self) -> u64 {
        self.held.index
    }

    /// The worker's incarnation (restarts before the process that made it).
    #[getter]
    fn incarnation(&self) -> u32 {
        self.held.steps[0].user_header().incarnation
    }

    /// Chunk steps T.
    fn __len__(&self) -> usize {
        self.held.len()
    }

    /// Sequence numbers of the T + 1 step samples (the last one is the next segment's first).
    #[getter]
    fn seqs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u64>> {
        let v: Vec<u64> = self.held.steps.iter().map(|s| s.user_header().seq).collect();
        PyArray1::from_vec(py, v)
    }

    /// Policy version that produced each of the T chunks.
    #[getter]
    fn versions<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u64>> {
        let v: Vec<u64> = self.held.actions.iter().map(|a| a.user_header().version).collect();
        PyArray1::from_vec(py, v)
    }

    /// T + 1 views `(E, 36)`: the observation each chunk starts from, then the one after the
    /// last chunk (the bootstrap state).
    #[getter]
    fn obs<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let (n, e) = (slf.borrow().held.steps.len(), slf.borrow().envs());
        Self::step_views(slf, 0..n, &[e, OBS_DIM], |l, p| &p[l.obs()])
    }

    /// T views `(E,)`: each chunk's reward, `Σⱼ γʲ rⱼ` over its control steps.
    #[getter]
    fn rewards<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        Self::chunk_outcome(slf, |l, p| l.view(p).reward)
    }

    /// T views `(E,)`: control steps each chunk ran (k, fewer if the episode ended inside).
    #[getter]
    fn env_steps<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        Self::chunk_outcome(slf, |l, p| l.view(p).steps)
    }

    /// T views `(E,)`: 1.0 where the episode terminated inside the chunk (cube dropped …).
    #[getter]
    fn terminated<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        Self::chunk_outcome(slf, |l, p| l.view(p).terminated)
    }

    /// T views `(E,)`: 1.0 where the episode hit its time limit inside the chunk.
    #[getter]
    fn truncated<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        Self::chunk_outcome(slf, |l, p| l.view(p).truncated)
    }

    /// T views `(E, k, 8)`: the chunk of actions the actor sampled.
    #[getter]
    fn actions<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let (e, k) = (slf.borrow().envs(), slf.borrow().action_layout.chunk_len);
        Self::action_views(slf, &[e, k, ACT_DIM], |l, p| l.view(p).actions)
    }

    /// T views `(E,)`: log π of each chunk under the policy that sampled it.
    #[getter]
    fn logp<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let e = slf.borrow().envs();
        Self::action_views(slf, &[e], |l, p| l.view(p).logp)
    }

    /// T views `(E,)`: V(s) of each chunk's start state, as the actor computed it.
    #[getter]
    fn values<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let e = slf.borrow().envs();
        Self::action_views(slf, &[e], |l, p| l.view(p).value)
    }
}
