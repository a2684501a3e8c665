//! `liftrl._liftrl`: the Rust side of the `liftrl` Python package.
//!
//! Thin classes: [`Envs`] steps a `simworker::BatchEnv` into numpy arrays the Python side
//! allocated once (`liftrl/vector.py` wraps it as a gymnasium `VectorEnv`), [`Policy`] runs a
//! checkpoint's actor-critic on numpy observations, and [`attach::Attached`] is a Python
//! learner's seat in a running pipeline (`liftrl/attach.py`). Every call checks its arrays'
//! shapes and values and raises a Python exception naming the argument; the GIL is released
//! while the physics or the model runs.

mod attach;

use std::path::PathBuf;

use numpy::{PyArray1, PyReadonlyArray2, PyReadwriteArray1, PyReadwriteArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use rand::SeedableRng;
use shared::config::RunConfig;
use shared::env_config::EnvConfig;
use shared::ipc::payload::StepLayout;
use shared::layout::{ACT_DIM, OBS_DIM};
use shared::nn::{checkpoint, ActMode, ActorCritic, InferWorkspace};
use simworker::batch::BatchEnv;

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// `[rows, cols]` or a ValueError naming `what`.
fn check_shape(what: &str, shape: &[usize], rows: usize, cols: usize) -> PyResult<()> {
    if shape == [rows, cols] {
        Ok(())
    } else {
        Err(PyValueError::new_err(format!("{what} must have shape ({rows}, {cols}), not {shape:?}")))
    }
}

fn check_len(what: &str, len: usize, n: usize) -> PyResult<()> {
    if len == n {
        Ok(())
    } else {
        Err(PyValueError::new_err(format!("{what} must have {n} elements, not {len}")))
    }
}

/// The task's config the way the CLI builds it: the default preset, then a TOML file (a run's
/// `config.toml` or any file with an `[env]` table), then `section.key=value` overrides.
fn resolve_env(config_file: Option<PathBuf>, overrides: &[String]) -> PyResult<EnvConfig> {
    RunConfig::resolve("default", config_file.as_deref(), overrides).map(|c| c.env).map_err(value_error)
}

fn pool(threads: usize) -> PyResult<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("liftrl-sim-{i}"))
        .build()
        .map_err(|e| PyRuntimeError::new_err(format!("cannot start the thread pool: {e}")))
}

/// `num_envs` envs built on a pool of `threads` threads that lives as long as the building.
fn build(cfg: &EnvConfig, num_envs: usize, seed: u64, threads: usize) -> PyResult<BatchEnv> {
    pool(threads)?.install(|| BatchEnv::new(cfg, num_envs, seed)).map_err(value_error)
}

/// A batch of lift envs stepped one control step at a time (see the module docs).
#[pyclass(module = "liftrl._liftrl")]
struct Envs {
    env: BatchEnv,
    cfg: EnvConfig,
    threads: usize,
    /// `threads − 1` threads that play one shard of the envs each while the calling thread
    /// plays the first (`BatchEnv::step_chunk_into_here`); none for one thread.
    helpers: Option<rayon::ThreadPool>,
    /// One step sample's floats: the envs write their outcome here, then into the caller's
    /// typed arrays (the observation goes straight into the caller's array).
    scratch: Vec<f32>,
    layout: StepLayout,
}

#[pymethods]
impl Envs {
    /// `num_envs` envs seeded with `seed`, stepping on `threads` rayon threads. `config_file`
    /// and `overrides` (`env.key=value`, as `liftrl train --set`) configure the task.
    #[new]
    #[pyo3(signature = (num_envs, seed, threads, config_file=None, overrides=Vec::new()))]
    fn new(num_envs: usize, seed: u64, threads: usize, config_file: Option<PathBuf>, overrides: Vec<String>) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        if threads == 0 {
            return Err(PyValueError::new_err("threads must be at least 1"));
        }
        let cfg = resolve_env(config_file, &overrides)?;
        let helpers = (threads > 1).then(|| pool(threads - 1)).transpose()?;
        let env = build(&cfg, num_envs, seed, threads).map_err(value_error)?;
        let layout = StepLayout::new(num_envs);
        Ok(Self { env, cfg, threads, helpers, scratch: vec![0.0; layout.len()], layout })
    }

    /// Envs in the batch.
    #[getter]
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    /// Control steps per episode (the truncation limit).
    #[getter]
    fn max_episode_steps(&self) -> u32 {
        self.cfg.max_episode_steps()
    }

    /// Seconds of simulated time per control step.
    #[getter]
    fn control_dt(&self) -> f32 {
        self.cfg.control_dt()
    }

    /// The task's resolved config as JSON.
    #[getter]
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.cfg).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Starts a new episode in every env, re-seeding them with `seed` if given, and writes the
    /// first observations into `obs` `(num_envs, 36)`.
    #[pyo3(signature = (obs, seed=None))]
    fn reset(&mut self, py: Python<'_>, mut obs: PyReadwriteArray2<'_, f32>, seed: Option<u64>) -> PyResult<()> {
        let n = self.env.num_envs();
        check_shape("obs", obs.shape(), n, OBS_DIM)?;
        let out = obs.as_slice_mut().map_err(value_error)?;
        let (env, cfg, threads) = (&mut self.env, &self.cfg, self.threads);
        py.detach(|| {
            match seed {
                Some(s) => *env = build(cfg, n, s, threads)?,
                None => (0..n).for_each(|i| env.env_mut(i).reset()),
            }
            env.observe_into(out);
            Ok::<(), PyErr>(())
        })
    }

    /// One control step of every env with `actions` `(num_envs, 8)` float32, finite. Writes
    /// the next observations (the new episode's first where one ended), rewards, the
    /// terminated/truncated flags, and for the envs whose episode ended its statistics and
    /// final observation; other rows of those arrays are left as they were.
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArray2<'_, f32>,
        mut obs: PyReadwriteArray2<'_, f32>,
        mut reward: PyReadwriteArray1<'_, f32>,
        mut terminated: PyReadwriteArray1<'_, bool>,
        mut truncated: PyReadwriteArray1<'_, bool>,
        mut ep_return: PyReadwriteArray1<'_, f32>,
        mut ep_length: PyReadwriteArray1<'_, i32>,
        mut ep_success: PyReadwriteArray1<'_, bool>,
        mut ep_lifted: PyReadwriteArray1<'_, bool>,
        mut final_obs: PyReadwriteArray2<'_, f32>,
    ) -> PyResult<()> {
        let n = self.env.num_envs();
        check_shape("actions", actions.shape(), n, ACT_DIM)?;
        check_shape("obs", obs.shape(), n, OBS_DIM)?;
        check_shape("final_obs", final_obs.shape(), n, OBS_DIM)?;
        let a = actions.as_slice().map_err(value_error)?;
        if let Some(i) = a.iter().position(|v| !v.is_finite()) {
            return Err(PyValueError::new_err(format!(
                "actions[{}, {}] is {}: actions must be finite (each in [-1, 1]; larger values are clipped)",
                i / ACT_DIM,
                i % ACT_DIM,
                a[i]
            )));
        }
        let outs = [
            ("reward", reward.len()),
            ("terminated", terminated.len()),
            ("truncated", truncated.len()),
            ("ep_return", ep_return.len()),
            ("ep_length", ep_length.len()),
            ("ep_success", ep_success.len()),
            ("ep_lifted", ep_lifted.len()),
        ];
        for (what, len) in outs {
            check_len(what, len, n)?;
        }
        let obs = obs.as_slice_mut().map_err(value_error)?;
        let (env, helpers, layout, scratch) = (&mut self.env, self.helpers.as_ref(), self.layout, &mut self.scratch);
        py.detach(|| {
            let mut view = layout.view_mut(scratch);
            // The observation goes straight into the caller's array.
            view.obs = &mut *obs;
            env.step_chunk_into_here(a, 1, 1.0, view, helpers);
        });
        let v = self.layout.view(&self.scratch);
        let (reward, terminated, truncated) = (
            reward.as_slice_mut().map_err(value_error)?,
            terminated.as_slice_mut().map_err(value_error)?,
            truncated.as_slice_mut().map_err(value_error)?,
        );
        let (ep_return, ep_length) = (ep_return.as_slice_mut().map_err(value_error)?, ep_length.as_slice_mut().map_err(value_error)?);
        let (ep_success, ep_lifted) = (ep_success.as_slice_mut().map_err(value_error)?, ep_lifted.as_slice_mut().map_err(value_error)?);
        let final_obs = final_obs.as_slice_mut().map_err(value_error)?;
        reward.copy_from_slice(v.reward);
        for i in 0..n {
            (terminated[i], truncated[i]) = (v.terminated[i] > 0.5, v.truncated[i] > 0.5);
            if terminated[i] || truncated[i] {
                ep_return[i] = v.ep_return[i];
                ep_length[i] = v.ep_length[i] as i32;
                ep_success[i] = v.ep_success[i] > 0.5;
                ep_lifted[i] = v.ep_lifted[i] > 0.5;
                final_obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(self.env.env(i).final_observation());
            }
        }
        Ok(())
    }
}

/// A new 1-D float32 numpy array.
type F32s<'py> = Bound<'py, PyArray1<f32>>;

/// A checkpoint's actor-critic (see the module docs).
#[pyclass(module = "liftrl._liftrl")]
struct Policy {
    model: ActorCritic,
    ws: InferWorkspace,
    cap: usize,
    threads: usize,
    rng: rand_pcg::Pcg64,
}

#[pymethods]
impl Policy {
    /// Loads `path` (a `.safetensors` checkpoint of `liftrl train` or `pretrain`); `seed` seeds
    /// the sampling, `threads` the inference.
    #[new]
    #[pyo3(signature = (path, seed=0, threads=1))]
    fn new(path: PathBuf, seed: u64, threads: usize) -> PyResult<Self> {
        if threads == 0 {
            return Err(PyValueError::new_err("threads must be at least 1"));
        }
        let model = checkpoint::load_model(&path, None).map_err(value_error)?;
        let cap = 64;
        let ws = InferWorkspace::with_threads(&model, cap, threads);
        Ok(Self { model, ws, cap, threads, rng: rand_pcg::Pcg64::seed_from_u64(seed) })
    }

    /// Actions per chunk (k).
    #[getter]
    fn chunk_len(&self) -> usize {
        self.model.config().chunk_len
    }

    /// The model's config as JSON.
    #[getter]
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(self.model.config()).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// The model's fingerprint (what the pipeline checks weights against).
    #[getter]
    fn fingerprint(&self) -> u64 {
        self.model.fingerprint()
    }

    /// One chunk per observation of `obs` `(B, 36)`: returns actions `(B, k, 8)`, log π of
    /// each chunk `(B,)` and V(s) `(B,)`, all float32. `mean=True` takes each action's mean
    /// (fed back autoregressively, as `liftrl record --mean-action`); otherwise actions are
    /// sampled from the policy's generator.
    #[pyo3(signature = (obs, mean=false))]
    fn act<'py>(&mut self, py: Python<'py>, obs: PyReadonlyArray2<'py, f32>, mean: bool) -> PyResult<(F32s<'py>, F32s<'py>, F32s<'py>)> {
        let b = obs.shape()[0];
        check_shape("obs", obs.shape(), b, OBS_DIM)?;
        let o = obs.as_slice().map_err(value_error)?;
        if let Some(i) = o.iter().position(|v| !v.is_finite()) {
            return Err(PyValueError::new_err(format!("obs[{}, {}] is {}: observations must be finite", i / OBS_DIM, i % OBS_DIM, o[i])));
        }
        let k = self.model.config().chunk_len;
        let (mut actions, mut logp, mut value) = (vec![0.0f32; b * k * ACT_DIM], vec![0.0f32; b], vec![0.0f32; b]);
        if b > self.cap {
            self.cap = b.next_power_of_two();
            self.ws = InferWorkspace::with_threads(&self.model, self.cap, self.threads);
        }
        let (model, ws, rng) = (&self.model, &mut self.ws, &mut self.rng);
        py.detach(|| {
            let mode = if mean { ActMode::Mean } else { ActMode::Sample(rng) };
            model.act(ws, o, mode, &mut actions, &mut logp, &mut value)
        })
        .map_err(value_error)?;
        Ok((PyArray1::from_vec(py, actions), PyArray1::from_vec(py, logp), PyArray1::from_vec(py, value)))
    }
}

/// The Rust core of the `liftrl` package.
#[pymodule]
fn _liftrl(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Envs>()?;
    m.add_class::<Policy>()?;
    m.add_class::<attach::Attached>()?;
    m.add_class::<attach::Segment>()?;
    m.add("UPDATE_STATS", learner::ppo::UpdateStats::COLUMNS.to_vec())?;
    m.add("OBS_DIM", OBS_DIM)?;
    m.add("ACT_DIM", ACT_DIM)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
