//! A trained generator of segments, whichever kind, and its trainer in the offline loop.

use std::collections::BTreeMap;
use std::path::Path;

use rand::Rng;
use shared::nn::checkpoint::{CheckpointError, CheckpointErrorKind, ModelFile};

use super::ddpm::{self, Ddpm, DdpmTrainer};
use super::norm::DataNorm;
use super::realnvp::{self, FlowTrainer, RealNvp};
use super::segment::{SegmentSpec, KEY_SEGMENT};
use crate::offline::{BoxError, OfflineTrainer};

/// A generator of segment vectors.
#[derive(Clone, Debug)]
pub enum Generator {
    /// DDPM.
    Diffusion(Ddpm),
    /// RealNVP.
    Flow(RealNvp),
}

impl Generator {
    /// Its checkpoint kind (`ddpm`, `realnvp`).
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Diffusion(_) => ddpm::KIND,
            Self::Flow(_) => realnvp::KIND,
        }
    }

    /// Parameters.
    pub fn num_params(&self) -> usize {
        match self {
            Self::Diffusion(m) => m.num_params(),
            Self::Flow(m) => m.num_params(),
        }
    }

    /// Dimensions of a sample.
    pub fn dim(&self) -> usize {
        self.norm().dim()
    }

    /// The data normaliser.
    pub fn norm(&self) -> &DataNorm {
        match self {
            Self::Diffusion(m) => m.norm(),
            Self::Flow(m) => m.norm(),
        }
    }

    /// `n` samples `[n, dim]` in data units, a function of `seed` only.
    pub fn sample(&self, n: usize, seed: u64) -> Vec<f32> {
        match self {
            Self::Diffusion(m) => m.sample(n, seed),
            Self::Flow(m) => m.sample(n, seed),
        }
    }

    /// Saves atomically, with the segment layout it models in the metadata.
    pub fn save(&self, path: &Path, spec: &SegmentSpec, provenance: Option<&str>) -> Result<(), CheckpointError> {
        let extra = BTreeMap::from([(KEY_SEGMENT.to_string(), serde_json::to_string(spec).expect("the spec serialises"))]);
        match self {
            Self::Diffusion(m) => m.save(path, &extra, provenance),
            Self::Flow(m) => m.save(path, &extra, provenance),
        }
    }

    /// Loads a `ddpm` or `realnvp` checkpoint and the segment layout it models; any other kind
    /// is refused, naming it.
    pub fn load(path: &Path) -> Result<(Self, SegmentSpec), CheckpointError> {
        let (kind, f) = ModelFile::load_any(path)?;
        let (g, meta) = match kind.as_str() {
            ddpm::KIND => Ddpm::from_file(f, path).map(|(m, meta)| (Self::Diffusion(m), meta))?,
            realnvp::KIND => RealNvp::from_file(f, path).map(|(m, meta)| (Self::Flow(m), meta))?,
            other => {
                return Err(CheckpointError {
                    path: Some(path.to_path_buf()),
                    kind: CheckpointErrorKind::Metadata {
                        key: "liftrl.kind",
                        reason: format!("the file holds a {other:?} model, this command needs a generator (\"ddpm\" or \"realnvp\")"),
                    },
                })
            }
        };
        let bad = |reason: String| CheckpointError {
            path: Some(path.to_path_buf()),
            kind: CheckpointErrorKind::Metadata { key: KEY_SEGMENT, reason },
        };
        let spec: SegmentSpec =
            serde_json::from_str(meta.get(KEY_SEGMENT).ok_or_else(|| bad("missing".into()))?).map_err(|e| bad(e.to_string()))?;
        spec.validate().map_err(bad)?;
        if spec.dim() != g.dim() {
            return Err(bad(format!("{} floats per segment, the model generates {}", spec.dim(), g.dim())));
        }
        Ok((g, spec))
    }
}

/// The trainer of either generator.
pub enum GenTrainerKind {
    /// DDPM.
    Diffusion(Box<DdpmTrainer>),
    /// RealNVP.
    Flow(Box<FlowTrainer>),
}

/// A generator's trainer in the offline loop: minibatches drawn uniformly with replacement
/// from the normalised training rows, AdamW with the learning rate decayed along a cosine from
/// `lr` to `lr/10` over the run.
pub struct GenTrainer {
    kind: GenTrainerKind,
    data: Vec<f32>,
    dim: usize,
    batch: Vec<f32>,
    lr: f32,
    total: u64,
    done: u64,
}

/// The metrics of a [`GenTrainer`] step.
pub const GEN_COLUMNS: &[&str] = &["loss", "grad_norm", "lr"];

impl GenTrainer {
    /// Trains `kind` on `rows` (`[n, dim]` in data units; normalised here with the model's
    /// normaliser) for `total` steps of `batch` rows.
    pub fn new(kind: GenTrainerKind, rows: &[f32], batch: usize, lr: f32, total: u64) -> Self {
        let norm = match &kind {
            GenTrainerKind::Diffusion(t) => t.model().norm().clone(),
            GenTrainerKind::Flow(t) => t.model().norm().clone(),
        };
        let dim = norm.dim();
        let mut data = rows.to_vec();
        norm.normalise(&mut data);
        Self { kind, data, dim, batch: vec![0.0; batch * dim], lr, total: total.max(1), done: 0 }
    }

    /// The generator as trained so far.
    pub fn generator(&self) -> Generator {
        match &self.kind {
            GenTrainerKind::Diffusion(t) => Generator::Diffusion(t.model().clone()),
            GenTrainerKind::Flow(t) => Generator::Flow(t.model().clone()),
        }
    }
}

impl OfflineTrainer for GenTrainer {
    fn columns(&self) -> &'static [&'static str] {
        GEN_COLUMNS
    }

    fn step(&mut self, rng: &mut rand_pcg::Pcg64, m: &mut [f64]) -> Result<(), BoxError> {
        let (d, n) = (self.dim, self.data.len() / self.dim);
        for row in self.batch.chunks_exact_mut(d) {
            let i = rng.random_range(0..n);
            row.copy_from_slice(&self.data[i * d..(i + 1) * d]);
        }
        let frac = (self.done as f64 / self.total as f64).min(1.0);
        let lr = self.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * frac).cos())) as f32;
        let (loss, grad_norm) = match &mut self.kind {
            GenTrainerKind::Diffusion(t) => {
                t.set_lr(lr);
                let s = t.step(&self.batch)?;
                (s.loss, s.grad_norm)
            }
            GenTrainerKind::Flow(t) => {
                t.set_lr(lr);
                let s = t.step(&self.batch)?;
                (s.nll, s.grad_norm)
            }
        };
        self.done += 1;
        (m[0], m[1], m[2]) = (loss, grad_norm, lr as f64);
        Ok(())
    }
}
