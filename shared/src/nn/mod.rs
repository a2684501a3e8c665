//! The neural core: the transformer actor-critic of DESIGN §5 on faer, its gradients, losses,
//! AdamW and safetensors checkpoints.
//!
//! # Overview
//!
//! - [`ModelConfig`]: the architecture (presets `small` and `base`, chunk length k).
//! - [`ActorCritic`]: config + one flat `f32` parameter slab ([`ParamLayout`] names every
//!   tensor) + the observation normaliser ([`ObsNorm`]). Its passes:
//!   - [`ActorCritic::act`]: B observations → B action chunks `[B, k, 8]` (sampled or mean),
//!     log π(chunk | s) and V(s), autoregressive with a KV cache, into an [`InferWorkspace`];
//!   - [`ActorCritic::value`]: V(s) only (encoder + V head);
//!   - [`ActorCritic::forward_train`] → [`Heads`] (μ, log σ per action, V, optionally Q),
//!     teacher-forced in one pass, and [`ActorCritic::backward`] from [`HeadGrads`] into a
//!     gradient slab, both on a [`TrainWorkspace`].
//! - [`loss`]: Gaussian log-prob/entropy and the PPO, value, MSE, expectile and AWR losses,
//!   each adding its gradient into head-gradient buffers ([`HeadGradBuf`]).
//! - [`AdamW`]: per-group learning rates ([`ParamGroup`]: policy path, V head, Q head),
//!   gradient clipping, freeze mask; [`polyak_update`] for target networks.
//! - [`checkpoint`]: safetensors save/load with config, format version and training state;
//!   [`ActorCritic::write_flat`] / [`ActorCritic::load_flat`] for weights over shared memory.
//!
//! ```
//! use shared::nn::{ActMode, ActorCritic, InferWorkspace, ModelConfig};
//! use rand::SeedableRng;
//!
//! let model = ActorCritic::new(ModelConfig::preset("small", 4)?, 7)?;
//! let mut ws = InferWorkspace::new(&model, 2);
//! let obs = vec![0.1f32; 2 * 36];
//! let (mut actions, mut logp, mut value) = (vec![0.0; 2 * 4 * 8], vec![0.0; 2], vec![0.0; 2]);
//! let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
//! model.act(&mut ws, &obs, ActMode::Sample(&mut rng), &mut actions, &mut logp, &mut value)?;
//! assert!(logp.iter().all(|l| l.is_finite()));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # The model
//!
//! Encoder tokens are the 5 observation groups of [`crate::layout::OBS_GROUPS`], each
//! normalised, embedded by its own bias-free linear map and added to a learned type embedding.
//! Pre-LN blocks (LayerNorm → multi-head self-attention → residual, LayerNorm → GELU
//! feed-forward → residual), then a final LayerNorm. The decoder runs over
//! `[start, a₁, …, a_k]` (a learned start vector; action tokens = bias-free linear embedding +
//! learned position embedding) with pre-LN blocks of causal self-attention, cross-attention to
//! the encoder output and feed-forward, then a final LayerNorm. The decoder output at position
//! i − 1 gives a Gaussian over a_i: `μ` and `log σ = lo + (hi − lo)·sigmoid(r)` from one linear
//! head; the output after a_k gives Q(s, a₁..a_k) and encoder token 0 gives V(s), each through a
//! small head `Linear → GELU → Linear`. GELU is the tanh approximation.
//!
//! # Gradients
//!
//! Hand-written backward per layer, llm.c style — no tape. Every op is a `*_forward` /
//! `*_backward` pair ([`ops`], [`attention`]) checked against central finite differences; the
//! model's training forward keeps every activation its backward reads in named, shape-commented
//! buffers of the [`TrainWorkspace`], and the backward walks the layers in reverse,
//! accumulating into a gradient slab with the parameters' layout. The whole-model gradient is
//! checked against finite differences too (`tests.rs`).
//!
//! # Performance
//!
//! Activations are feature-major with token-major rows (see [`ops`]): one token of every sample
//! is a contiguous run, so every linear layer is one faer matmul over all tokens of all samples
//! (e.g. `(B·5)×C · C×3C` for the encoder QKV, `Par::Seq`), and attention over ≤ 17 tokens,
//! LayerNorm and GELU are hand-written loops with 16 samples per SIMD vector ([`attention`]),
//! compiled per instruction set and dispatched at run time (`simd.rs`). Batches are padded to
//! 16 samples and cut into micro-shards of at most [`MICRO_BATCH`] samples in training (48),
//! 112 in inference (L2-sized working sets, matmuls of a few hundred rows). Inference threads
//! run contiguous runs of micro-shards; in training every thread gets as many micro-shards,
//! which are tasks any thread takes, the backward's gradients summed per group in a fixed order
//! (`train.rs`, `Plan`), so a thread that loses its core holds nothing back and the result is
//! the same.
//! Workspaces are sized once; calls do not allocate after warm-up. `liftrl bench policy`
//! measures it.
//!
//! # Checkpoint format
//!
//! The top-level README ("Checkpoints") documents tensor names, shapes, layout and
//! metadata, with a PyTorch loader; `reference_numpy.py` is the same model in numpy, checked
//! against the Rust outputs.

pub mod attention;
pub mod checkpoint;
mod config;
mod infer;
pub mod loss;
mod model;
mod norm;
pub mod ops;
mod optim;
mod params;
pub(crate) mod simd;
mod train;

pub mod gradcheck;
#[cfg(test)]
mod tests;

pub use checkpoint::{Checkpoint, CheckpointError, CheckpointErrorKind, TrainState, FORMAT_VERSION};
pub use config::{ConfigError, ModelConfig, ENC_TOKENS, MAX_CHUNK_LEN};
pub use infer::InferWorkspace;
pub use model::{ActMode, ActorCritic, FlopCount, HeadGradBuf, HeadGrads, Heads, NnError, WeightsError};
pub use norm::ObsNorm;
pub use ops::{LayerNorm, Linear};
pub use optim::{polyak_update, AdamW, AdamWConfig, OptimError, StepStats};
pub use params::{Init, LayoutBuilder, ParamEntry, ParamGroup, ParamLayout};
pub use simd::{simd_l1_rate, simd_level_name, simd_peak};
pub use train::{BackwardScope, ShardLoss, TrainWorkspace, MICRO_BATCH};
