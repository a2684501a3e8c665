//! # liftrl-shared
//!
//! Everything two liftrl processes must agree on, and nothing that only one of them does.
//! This crate depends on no other liftrl crate; `simworker`, `actor` and `learner` depend on it
//! and never on each other.
//!
//! Brief overview:
//!
//! - [`layout`]: the task's data contract — observation (36 floats, five token groups) and action
//!   (8 floats) layouts, shared by the simulator, the model and every payload.
//!
//! - [`nn`]: the transformer actor-critic ([`nn::ActorCritic`]) on faer with hand-written
//!   gradients, its losses, AdamW, and safetensors checkpoints.
//!
//! (Further modules — config, IPC payloads, the transformer model, checkpoints, datasets — are
//! listed here as they land.)

#![warn(missing_docs)]

pub mod layout;
pub mod nn;
