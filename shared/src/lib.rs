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
//! - [`config`]: [`config::RunConfig`], the one config tree of a run (TOML), with its presets;
//!   [`env_config`]: its `[env]` table, every parameter of the lift task, with Isaac Lab's
//!   values as documented defaults.
//! - [`dataset`]: expert demonstrations as MCAP (documented channels and ROS 2 schemas, an
//!   atomic writer and a validating reader) and the chunk-level transitions cut from them.
//! - [`ipc`]: the run's iceoryx2 services (names, settings, inboxes) and the `#[repr(C)]`
//!   payloads that cross them, written and read in place.
//! - [`nn`]: the transformer actor-critic ([`nn::ActorCritic`]) on faer with hand-written
//!   gradients, its losses, AdamW, and safetensors checkpoints.
//! - [`rundir`]: where a run keeps its config, checkpoints, metrics and logs.
//! - [`fsutil`]: atomic file writes.

#![warn(missing_docs)]

pub mod config;
pub mod dataset;
pub mod env_config;
pub mod fsutil;
pub mod ipc;
pub mod layout;
pub mod nn;
pub mod rundir;
