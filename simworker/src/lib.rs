//! # liftrl-simworker
//!
//! The simulated task every other part of liftrl stands on: Isaac Lab's
//! `Isaac-Lift-Cube-Franka-v0` (DESIGN §3) reproduced on rapier3d, batched, plus the scripted
//! expert that produces demonstrations.
//!
//! Brief overview, bottom up:
//!
//! - [`robot`]: the URDF (`assets/franka_panda.urdf`, embedded; or an override file) parsed and
//!   validated into a [`robot::RobotModel`]; errors name the file and the element.
//! - [`world`]: one env's rapier world — the robot as one multibody with PD drives, gravity
//!   compensation and coupled fingers, the table, the cube; [`contacts`], its narrow phase's
//!   cuboid–cuboid manifolds without parry's per-update allocation.
//! - [`env`]: [`env::LiftEnv`], one env's control step as named, timed stages (apply action →
//!   physics → observe → reward → done → reset), its observation, RNG and episode bookkeeping.
//! - [`reward`]: the reward terms and the curriculum, as pure functions.
//! - [`batch`]: [`batch::BatchEnv`], N envs stepped in parallel with rayon into
//!   struct-of-arrays [`batch::BatchBuffers`], chunked actions, auto-reset.
//! - [`kinematics`] and [`expert`]: the arm's kinematics from the DH parameters and the scripted
//!   [`expert::Expert`] (damped-least-squares IK, friction grasp), which acts from observations
//!   like a policy.
//! - [`process`]: the simworker process — the envs of one worker slot driven chunk by chunk
//!   by the actor over shared memory.
//! - [`snapshot`]: a serialisable [`snapshot::SceneSnapshot`] of one env for visualisation.
//!
//! ```
//! use shared::env_config::EnvConfig;
//! use simworker::{batch::BatchEnv, expert::Expert};
//!
//! let cfg = EnvConfig::default();
//! let mut envs = BatchEnv::new(&cfg, 2, 7).unwrap();
//! let mut expert = Expert::new(&cfg, envs.model(), envs.num_envs(), 7, 0.0);
//! let mut actions = vec![0.0; envs.num_envs() * shared::layout::ACT_DIM];
//! for _ in 0..10 {
//!     expert.act(&envs.buffers().obs, &mut actions);
//!     envs.step(&actions);
//!     for i in 0..envs.num_envs() {
//!         if envs.buffers().done(i) {
//!             expert.episode_ended(i);
//!         }
//!     }
//! }
//! assert_eq!(envs.buffers().obs.len(), 2 * shared::layout::OBS_DIM);
//! ```
//!
//! # Allocation
//!
//! Stepping allocates nothing of its own (buffers are sized at construction; unit tests in
//! `batch` count heap allocations around `BatchEnv::step_chunk`, rapier's step in a bin of its
//! own, and assert zero for ours). rapier (patched, `vendor/README.md`) with parry allocates
//! nothing while the contacts persist, and through resets, grasps and the cube's falling asleep
//! and waking only to grow a buffer past its largest size so far; the cuboid–cuboid manifolds
//! come from [`contacts`], parry's code without its per-update copy to the heap.

#![warn(missing_docs)]

#[cfg(test)]
mod alloc_count;

pub mod batch;
pub mod contacts;
pub mod env;
pub mod error;
pub mod expert;
pub mod kinematics;
pub mod process;
pub mod reward;
pub mod robot;
pub mod snapshot;
pub mod synthetic;
pub mod world;
