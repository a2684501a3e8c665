//! Generative trajectory augmentation (seed 2, DESIGN §2): generators of demonstration
//! segments trained on the neural core, the segment representation they model, and the
//! value-guided filter.
//!
//! - [`segment`]: what a sample is (an H-step segment as one vector) and how it is cut from
//!   demonstrations and decoded back.
//! - [`mlp`]: the residual MLP both generators are made of.
//! - [`ddpm`]: the diffusion generator (DDPM, ε-prediction, ancestral sampling).
//! - [`realnvp`]: the flow baseline (RealNVP, affine couplings, exact log-likelihood).
//! - [`generator`]: either generator, loaded by its checkpoint kind, and its trainer in the
//!   offline loop ([`crate::offline`]).
//! - [`vg`]: value-guided filtering by the critic's n-step advantage.
//! - [`norm`]: the data normaliser and the per-thread shards of a training step.
//!
//! The env's side — validity filters and the rewards of a generated segment — is
//! `simworker::synthetic`; `liftrl augment` wires the two.

pub mod ddpm;
pub mod generator;
pub mod mlp;
pub mod norm;
pub mod realnvp;
pub mod segment;
pub mod vg;
