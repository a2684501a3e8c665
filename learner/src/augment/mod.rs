//! Generative trajectory augmentation (seed 2, DESIGN §2): generators of demonstration
//! segments trained on the neural core, and the segment representation they model.
//!
//! - [`mlp`]: the residual MLP both generators are made of.
//! - [`ddpm`]: the diffusion generator (DDPM, ε-prediction, ancestral sampling).
//! - [`realnvp`]: the flow baseline (RealNVP, affine couplings, exact log-likelihood).
//! - [`segment`]: what a sample is (an H-step segment as one vector) and how it is cut from
//!   demonstrations and decoded back.
//! - [`norm`]: the data normaliser and the per-thread shards of a training step.

pub mod ddpm;
pub mod mlp;
pub mod norm;
pub mod realnvp;
pub mod segment;
