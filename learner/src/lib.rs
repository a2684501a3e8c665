//! # liftrl-learner
//!
//! The learner process: it trains the transformer actor-critic and publishes its weights.
//!
//! - [`rollout`]: the storage — every worker's step and action samples, held in shared memory
//!   and cut into segments (T chunk steps each).
//!
//! The learner depends on `shared` only; it talks to the simworkers and the actor over iceoryx2.

#![warn(missing_docs)]

pub mod rollout;
