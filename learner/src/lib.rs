//! # liftrl-learner
//!
//! The learner process: it trains the transformer actor-critic and publishes its weights.
//!
//! - [`rollout`]: the storage — every worker's step and action samples, held in shared memory
//!   and cut into segments (T chunk steps each).
//! - [`ppo`]: the algorithm — chunk-level GAE, clipped surrogate, value loss, entropy, AdamW,
//!   adaptive KL, actor freeze and learning-rate ramp.
//! - [`session`]: the learner's seat in a running pipeline — collect, bound the policy lag,
//!   publish, log; shared by the PPO loop and an external (Python) learner.
//! - [`runner`]: the process loop — session, PPO update, checkpoints, stop.
//! - [`external`]: the learner's part when the algorithm runs elsewhere (a Python learner
//!   attached with `liftrl.attach`).
//! - [`metrics`]: the metrics CSV.
//! - [`offline`]: the offline training loop (steps, metric means, evaluations, CSV) and its
//!   trainer of BC and ArCHer on demonstration chunks.
//! - [`bc`]: offline behaviour cloning on demonstration chunks (MSE of the means, or NLL).
//! - [`augment`]: seed 2's generators (DDPM, RealNVP) of demonstration segments.
//! - [`archer`]: offline ArCHer (IQL flavour): Q by chunk-level TD, V by expectile regression,
//!   the actor by clipped advantage-weighted regression, a Polyak target.
//!
//! The learner depends on `shared` only; it talks to the simworkers and the actor over iceoryx2.

#![warn(missing_docs)]

pub mod archer;
pub mod augment;
pub mod bc;
pub mod external;
pub mod metrics;
pub mod offline;
pub mod ppo;
pub mod rollout;
pub mod runner;
pub mod session;
pub mod tensorboard;
