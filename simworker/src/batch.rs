//! N independent lift envs stepped in parallel, with struct-of-arrays output buffers.
//!
//! [`BatchEnv::step_chunk`] plays a chunk of `k` actions per env open-loop (the chunk-level MDP
//! of DESIGN §6): env `i` plays `actions[i·k·8 ..][.. k·8]` step by step; if its episode ends
//! inside the chunk, the rest of its chunk is skipped and it auto-resets. Envs run in parallel on
//! the rayon pool the call is made from (`ThreadPool::install` chooses it); each env is its own
//! rapier world with its own RNG, so results do not depend on the thread count or on the other
//! envs.
//!
//! After each call, [`BatchBuffers`] holds per env: the observation after the chunk, the
//! discounted chunk reward, the steps played, how the episode ended (if it did) and its
//! statistics. The buffers are sized once in [`BatchEnv::new`]; stepping allocates nothing (a
//! unit test counts allocations; rapier itself still allocates a few small buffers per physics
//! step, see the crate docs).
//!
//! The curriculum is driven by the common step counter ([`BatchEnv::common_step_counter`]):
//! `+k` per chunk, like Isaac Lab's `common_step_counter` (control steps per env). A restarted
//! worker restores it with [`BatchEnv::set_common_step_counter`].

use std::path::Path;
use std::sync::Arc;

use rayon::prelude::*;
use shared::env_config::EnvConfig;
use shared::ipc::payload::StepViewMut;
use shared::layout::{ACT_DIM, OBS_DIM};

use crate::env::{EpisodeEnd, LiftEnv, StageTimes};
use crate::error::EnvError;
use crate::reward::{RewardTerms, RewardWeights, NUM_REWARD_TERMS};
use crate::robot::RobotModel;
use crate::snapshot::SceneSnapshot;

/// Per-env outputs of the last [`BatchEnv::step_chunk`], struct of arrays (`N` = envs).
/// This is the layout that will live in shared memory.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchBuffers {
    /// `N×36`: observation after the chunk (the new episode's first if the episode ended).
    pub obs: Vec<f32>,
    /// `N`: `Σ_j γ^j r_j` over the control steps played in the chunk.
    pub reward: Vec<f32>,
    /// `N`: control steps actually played (`1..=k`).
    pub steps: Vec<u32>,
    /// `N`: 1 if the episode ended by failure (the cube fell) in this chunk.
    pub terminated: Vec<u8>,
    /// `N`: 1 if the episode ended by time-out in this chunk (also set for the rare
    /// `bad_action`/`bad_state` ends). Never both flags at once.
    pub truncated: Vec<u8>,
    /// `N`: undiscounted return of the episode that just ended (valid where it ended).
    pub ep_return: Vec<f32>,
    /// `N`: length (control steps) of the episode that just ended.
    pub ep_length: Vec<u32>,
    /// `N`: 1 if the episode that just ended succeeded (cube within the threshold of the goal
    /// at its time-out).
    pub ep_success: Vec<u8>,
    /// `N`: 1 if the cube was held up (`lift_hold_steps` in a row) in the episode that just ended.
    pub ep_lifted: Vec<u8>,
    /// `N`: 1 if the cube rose above the lift height at some step of the episode that just ended.
    pub ep_raised: Vec<u8>,
    /// `N`: 1 if the episode ended because an action was NaN/inf (not applied; env reset).
    pub bad_action: Vec<u8>,
    /// `N`: 1 if the episode ended because the physics state became non-finite (env rebuilt).
    pub bad_state: Vec<u8>,
    /// `N×6`: unweighted reward terms of the last control step played (reach, lift, goal,
    /// precise, action_rate, joint_vel).
    pub reward_terms: Vec<f32>,
}

impl BatchBuffers {
    fn new(n: usize) -> Self {
        Self {
            obs: vec![0.0; n * OBS_DIM],
            reward: vec![0.0; n],
            steps: vec![0; n],
            terminated: vec![0; n],
            truncated: vec![0; n],
            ep_return: vec![0.0; n],
            ep_length: vec![0; n],
            ep_success: vec![0; n],
            ep_lifted: vec![0; n],
            ep_raised: vec![0; n],
            bad_action: vec![0; n],
            bad_state: vec![0; n],
            reward_terms: vec![0.0; n * NUM_REWARD_TERMS],
        }
    }

    /// Whether env `i`'s episode ended in the last chunk.
    pub fn done(&self, i: usize) -> bool {
        self.terminated[i] != 0 || self.truncated[i] != 0
    }
}

/// What one env's chunk produced (scratch, scattered into the SoA buffers).
#[derive(Clone, Copy, Debug, Default)]
struct ChunkOut {
    reward: f32,
    steps: u32,
    terms: RewardTerms,
    /// Each weighted term summed over the steps played ([`RewardTerms::weighted`]).
    weighted: [f32; NUM_REWARD_TERMS],
    end: Option<EpisodeEnd>,
    /// Bytes the observation copied unchanged from the env's state ([`LiftEnv::observe`]).
    obs_copied: usize,
}

/// N lift envs. See the module docs.
pub struct BatchEnv {
    cfg: Arc<EnvConfig>,
    model: Arc<RobotModel>,
    envs: Vec<LiftEnv>,
    out: Vec<ChunkOut>,
    buffers: BatchBuffers,
    common_step_counter: u64,
    /// Each weighted reward term of the last chunk, summed over envs and steps.
    chunk_terms: [f64; NUM_REWARD_TERMS],
    bad_action_resets: u64,
    bad_state_resets: u64,
    /// Bytes copied into callers' step slices ([`step_chunk_into`](Self::step_chunk_into),
    /// [`observe_into`](Self::observe_into)) since the last [`take_copied_bytes`](Self::take_copied_bytes).
    copied_bytes: u64,
}

impl BatchEnv {
    /// `num_envs` envs of the embedded Franka URDF; env `i` is seeded from `(seed, i)`.
    pub fn new(cfg: &EnvConfig, num_envs: usize, seed: u64) -> Result<Self, EnvError> {
        Self::with_robot(cfg, Arc::new(RobotModel::embedded()?), num_envs, seed)
    }

    /// Like [`BatchEnv::new`] with the robot loaded from a URDF file.
    pub fn with_urdf(cfg: &EnvConfig, urdf: &Path, num_envs: usize, seed: u64) -> Result<Self, EnvError> {
        Self::with_robot(cfg, Arc::new(RobotModel::from_file(urdf)?), num_envs, seed)
    }

    /// Like [`BatchEnv::new`] with an already loaded robot.
    pub fn with_robot(cfg: &EnvConfig, model: Arc<RobotModel>, num_envs: usize, seed: u64) -> Result<Self, EnvError> {
        if num_envs == 0 {
            return Err(EnvError::NoEnvs);
        }
        cfg.validate()?;
        let cfg = Arc::new(cfg.clone());
        let envs =
            (0..num_envs).into_par_iter().map(|i| LiftEnv::new(cfg.clone(), model.clone(), seed, i)).collect::<Result<Vec<_>, _>>()?;
        let mut batch = Self {
            cfg,
            model,
            envs,
            out: vec![ChunkOut::default(); num_envs],
            buffers: BatchBuffers::new(num_envs),
            common_step_counter: 0,
            chunk_terms: [0.0; NUM_REWARD_TERMS],
            bad_action_resets: 0,
            bad_state_resets: 0,
            copied_bytes: 0,
        };
        for (env, obs) in batch.envs.iter().zip(batch.buffers.obs.chunks_mut(OBS_DIM)) {
            env.observe(obs);
        }
        Ok(batch)
    }

    /// Number of envs.
    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Plays `k` actions per env (`actions`: `N×k×8`, env-major then step), each env's chunk
    /// discounted by `gamma`, and fills [`BatchEnv::buffers`]. See the module docs.
    pub fn step_chunk(&mut self, actions: &[f32], k: usize, gamma: f32) {
        let mut obs = std::mem::take(&mut self.buffers.obs);
        self.play(actions, k, gamma, &mut obs, Runner::Rayon);
        self.buffers.obs = obs;
        let b = &mut self.buffers;
        for (i, o) in self.out.iter().enumerate() {
            b.reward[i] = o.reward;
            b.steps[i] = o.steps;
            b.reward_terms[i * NUM_REWARD_TERMS..(i + 1) * NUM_REWARD_TERMS].copy_from_slice(&o.terms.to_array());
            let e = o.end.unwrap_or_default();
            b.terminated[i] = e.terminated as u8;
            b.truncated[i] = e.truncated as u8;
            b.ep_return[i] = e.ep_return;
            b.ep_length[i] = e.ep_length;
            b.ep_success[i] = e.success as u8;
            b.ep_lifted[i] = e.lifted as u8;
            b.ep_raised[i] = e.raised as u8;
            b.bad_action[i] = e.bad_action as u8;
            b.bad_state[i] = e.bad_state as u8;
        }
    }

    /// [`step_chunk`](Self::step_chunk) writing its outputs straight into a step sample's
    /// slices (a loaned shared-memory sample: nothing is copied afterwards) instead of
    /// [`BatchEnv::buffers`], which it leaves as they were. Flags and counts are written as
    /// `0.0`/`1.0` and whole numbers. Returns the control steps played, summed over envs.
    ///
    /// # Panics
    /// If the view was laid out for another number of envs.
    pub fn step_chunk_into(&mut self, actions: &[f32], k: usize, gamma: f32, out: StepViewMut<'_>) -> u64 {
        assert_eq!(out.reward.len(), self.envs.len(), "the step view has another number of envs");
        self.play(actions, k, gamma, out.obs, Runner::Rayon);
        self.write_outcome(out)
    }

    /// [`step_chunk_into`](Self::step_chunk_into) for a caller outside any rayon pool (a Python
    /// thread): the calling thread plays one contiguous shard of the envs itself and each
    /// thread of `helpers` one more, instead of handing the whole batch to a pool and sleeping
    /// until it is done (two thread wake-ups per call). `None`: all envs on the calling thread.
    /// Results are the same as `step_chunk_into`'s, bit for bit.
    pub fn step_chunk_into_here(
        &mut self,
        actions: &[f32],
        k: usize,
        gamma: f32,
        out: StepViewMut<'_>,
        helpers: Option<&rayon::ThreadPool>,
    ) -> u64 {
        assert_eq!(out.reward.len(), self.envs.len(), "the step view has another number of envs");
        self.play(actions, k, gamma, out.obs, Runner::Here(helpers));
        self.write_outcome(out)
    }

    fn write_outcome(&mut self, out: StepViewMut<'_>) -> u64 {
        let mut steps = 0u64;
        for (i, o) in self.out.iter().enumerate() {
            let e = o.end.unwrap_or_default();
            out.reward[i] = o.reward;
            out.steps[i] = o.steps as f32;
            out.terminated[i] = f32::from(u8::from(e.terminated));
            out.truncated[i] = f32::from(u8::from(e.truncated));
            out.ep_return[i] = e.ep_return;
            out.ep_length[i] = e.ep_length as f32;
            out.ep_success[i] = f32::from(u8::from(e.success));
            out.ep_lifted[i] = f32::from(u8::from(e.lifted));
            out.ep_raised[i] = f32::from(u8::from(e.raised));
            steps += u64::from(o.steps);
            // The nine scalars above come from the chunk's scratch record, the observation's
            // copied parts from the env's state.
            self.copied_bytes += (o.obs_copied + 9 * 4) as u64;
        }
        steps
    }

    /// Starts every env's current episode at a step drawn uniformly from the episode length
    /// (deterministic in `seed` and the env index), so episode ends spread out over time
    /// instead of coming all at once (rsl_rl's `init_at_random_ep_len`).
    pub fn spread_episode_ends(&mut self, seed: u64) {
        let max = self.cfg.max_episode_steps();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let x = (seed ^ 0x5851_f42d_4c95_7f2d).wrapping_add(i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            env.set_step_in_episode(((x >> 33) % u64::from(max)) as u32);
        }
    }

    /// Writes every env's current observation into `obs` (`N×36`): the first observation of a
    /// run, or the current one again.
    pub fn observe_into(&mut self, obs: &mut [f32]) {
        assert_eq!(obs.len(), self.envs.len() * OBS_DIM, "obs must be num_envs × {OBS_DIM}");
        for (env, o) in self.envs.iter().zip(obs.chunks_mut(OBS_DIM)) {
            self.copied_bytes += env.observe(o) as u64;
        }
    }

    /// Bytes copied unchanged into callers' step slices (the observation's copied parts and
    /// the eight per-env scalars of [`step_chunk_into`](Self::step_chunk_into), written from
    /// the envs' own state) since the last call; resets the count.
    pub fn take_copied_bytes(&mut self) -> u64 {
        std::mem::take(&mut self.copied_bytes)
    }

    /// The parallel part of a chunk: every env plays its actions and writes its observation
    /// into its row of `obs`; per-env results land in `self.out`.
    fn play(&mut self, actions: &[f32], k: usize, gamma: f32, obs: &mut [f32], runner: Runner<'_>) {
        let n = self.envs.len();
        assert!(k >= 1, "a chunk has at least one action");
        assert_eq!(actions.len(), n * k * ACT_DIM, "actions must be num_envs × k × {ACT_DIM}");
        assert_eq!(obs.len(), n * OBS_DIM, "obs must be num_envs × {OBS_DIM}");
        let weights = RewardWeights::at_step(&self.cfg.reward, self.common_step_counter);
        let one = |env: &mut LiftEnv, chunk: &[f32], obs: &mut [f32], out: &mut ChunkOut| {
            *out = play_chunk(env, chunk, &weights, gamma);
            out.obs_copied = env.observe(obs);
        };
        match runner {
            Runner::Rayon => self
                .envs
                .par_iter_mut()
                .zip(actions.par_chunks(k * ACT_DIM))
                .zip(obs.par_chunks_mut(OBS_DIM))
                .zip(self.out.par_iter_mut())
                .for_each(|(((env, chunk), obs), out)| one(env, chunk, obs, out)),
            Runner::Here(helpers) => {
                let shards = 1 + helpers.map_or(0, |p| p.current_num_threads());
                let per = n.div_ceil(shards).max(1);
                let shard = |(((envs, acts), obs), outs): Shard<'_>| {
                    for (((env, chunk), obs), out) in envs.iter_mut().zip(acts.chunks(k * ACT_DIM)).zip(obs.chunks_mut(OBS_DIM)).zip(outs) {
                        one(env, chunk, obs, out);
                    }
                };
                let mut parts = self
                    .envs
                    .chunks_mut(per)
                    .zip(actions.chunks(per * k * ACT_DIM))
                    .zip(obs.chunks_mut(per * OBS_DIM))
                    .zip(self.out.chunks_mut(per));
                let mine = parts.next().expect("at least one env");
                match helpers {
                    None => shard(mine),
                    Some(pool) => pool.in_place_scope(|s| {
                        for part in parts {
                            s.spawn(move |_| shard(part));
                        }
                        shard(mine);
                    }),
                }
            }
        }
        self.common_step_counter += k as u64;
        self.chunk_terms = [0.0; NUM_REWARD_TERMS];
        for o in &self.out {
            for (s, &w) in self.chunk_terms.iter_mut().zip(&o.weighted) {
                *s += f64::from(w);
            }
            let e = o.end.unwrap_or_default();
            self.bad_action_resets += e.bad_action as u64;
            self.bad_state_resets += e.bad_state as u64;
        }
    }

    /// Each weighted reward term ([`RewardTerms::weighted`]) of the last chunk, summed over the
    /// envs and the control steps they played, undiscounted: the six add up to the chunk's
    /// undiscounted reward summed over envs.
    pub fn chunk_reward_terms(&self) -> [f64; NUM_REWARD_TERMS] {
        self.chunk_terms
    }

    /// One control step per env (`actions`: `N×8`): `step_chunk(actions, 1, 1.0)`.
    pub fn step(&mut self, actions: &[f32]) {
        self.step_chunk(actions, 1, 1.0);
    }

    /// Outputs of the last step.
    pub fn buffers(&self) -> &BatchBuffers {
        &self.buffers
    }

    /// Control steps played per env so far (drives the reward curriculum).
    pub fn common_step_counter(&self) -> u64 {
        self.common_step_counter
    }

    /// Restores the counter (a restarted worker continues the curriculum where it was).
    pub fn set_common_step_counter(&mut self, n: u64) {
        self.common_step_counter = n;
    }

    /// Episodes ended (and envs reset) because of a non-finite action, since creation.
    pub fn bad_action_resets(&self) -> u64 {
        self.bad_action_resets
    }

    /// Episodes ended (and worlds rebuilt) because of a non-finite physics state, since creation.
    pub fn bad_state_resets(&self) -> u64 {
        self.bad_state_resets
    }

    /// Env `i`.
    pub fn env(&self, i: usize) -> &LiftEnv {
        &self.envs[i]
    }

    /// Env `i`, mutably (tests and tools: place the cube, reset).
    pub fn env_mut(&mut self, i: usize) -> &mut LiftEnv {
        &mut self.envs[i]
    }

    /// Scene snapshot of env `i` (poses and shapes, for visualisation).
    pub fn snapshot(&self, i: usize) -> SceneSnapshot {
        self.envs[i].snapshot()
    }

    /// The config the envs run.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The robot the envs simulate.
    pub fn model(&self) -> &Arc<RobotModel> {
        &self.model
    }

    /// Stage times summed over all envs since the last call (CPU time, so with several threads
    /// the sum exceeds the wall time), and resets them.
    pub fn take_stage_times(&mut self) -> StageTimes {
        let mut total = StageTimes::default();
        for env in &mut self.envs {
            total.add(&env.times_mut().take());
        }
        total
    }
}

/// One contiguous shard of a batch: envs, their chunks, their observation rows, their results.
type Shard<'a> = (((&'a mut [LiftEnv], &'a [f32]), &'a mut [f32]), &'a mut [ChunkOut]);

/// Who plays a chunk's envs ([`BatchEnv::step_chunk_into_here`]).
#[derive(Clone, Copy)]
enum Runner<'p> {
    /// `par_iter` on the current rayon pool.
    Rayon,
    /// The calling thread one shard, each thread of the pool (if any) one more.
    Here(Option<&'p rayon::ThreadPool>),
}

/// Plays one env's chunk; stops at the end of an episode.
fn play_chunk(env: &mut LiftEnv, chunk: &[f32], weights: &RewardWeights, gamma: f32) -> ChunkOut {
    let mut out = ChunkOut::default();
    let mut discount = 1.0;
    for a in chunk.chunks_exact(ACT_DIM) {
        let a: &[f32; ACT_DIM] = a.try_into().expect("chunks of ACT_DIM");
        let r = env.step(a, weights);
        out.reward += discount * r.reward;
        discount *= gamma;
        out.steps += 1;
        out.terms = r.terms;
        for (s, w) in out.weighted.iter_mut().zip(r.terms.weighted(weights)) {
            *s += w;
        }
        if r.end.is_some() {
            out.end = r.end;
            break;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::alloc_count;

    fn random_actions(n: usize, k: usize, step: u64) -> Vec<f32> {
        // A cheap deterministic sequence in [-1, 1], with the gripper sign flipping.
        (0..n * k * ACT_DIM)
            .map(|i| {
                let x = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(step.wrapping_mul(0xD1B5_4A32_D192_ED03));
                ((x >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// Steps `batch` for `warm_up` chunks, then counts the allocations of `measured` chunks:
    /// `(ours, rapier's and parry's, physics steps)`. `act(chunk, batch, actions)` fills one
    /// chunk of `k` actions per env.
    fn count_allocations(
        batch: &mut BatchEnv,
        pool: &rayon::ThreadPool,
        k: usize,
        (warm_up, measured): (usize, usize),
        mut act: impl FnMut(usize, &BatchEnv, &mut [f32]),
    ) -> (u64, u64, u64) {
        let mut actions = vec![0.0f32; batch.num_envs() * k * ACT_DIM];
        let mut run = |batch: &mut BatchEnv, chunks: std::ops::Range<usize>| {
            for c in chunks {
                act(c, batch, &mut actions);
                pool.install(|| batch.step_chunk(&actions, k, 0.99));
            }
        };
        run(batch, 0..warm_up);
        let before = alloc_count::counts();
        run(batch, warm_up..warm_up + measured);
        let after = alloc_count::counts();
        let physics_steps = (measured * batch.num_envs() * k) as u64 * batch.config().decimation as u64;
        (after.0 - before.0, after.1 - before.1, physics_steps)
    }

    /// Through episode resets and contacts that begin and end (random actions, 10-step
    /// episodes): nothing of ours allocates, and rapier with parry allocates less than once per
    /// 1,000 physics steps — only to grow a buffer past its largest size so far (its pool of
    /// retired contact pairs, a collider's pair list, parry's tree-optimisation queue). Before
    /// 2026-12-23 it allocated 0.4 times per physics step: parry's cuboid–cuboid manifold cloned
    /// its points on every full update (`contacts`), rapier built its list of touch transitions
    /// and of new broad-phase pairs afresh whenever it had one. The growth dies out: counted in
    /// consecutive windows of 300 chunks after the first 100, 11, 2, 1, 0, 0 (7, 1, 1, 1, 0 with
    /// semi-implicit velocity forces), hence the warm-up of 400 chunks.
    #[test]
    fn stepping_allocates_only_to_grow_rapiers_buffers_through_resets() {
        let cfg = EnvConfig { episode_length_s: 0.2, ..EnvConfig::default() }; // resets every 10 steps
        let (_one_at_a_time, pool) = alloc_count::measured_pool(2);
        let mut batch = pool.install(|| BatchEnv::new(&cfg, 8, 3)).unwrap();
        // Warm-up: rapier's buffers and rayon's queues reach their usual sizes.
        let (ours, rapier, physics_steps) =
            count_allocations(&mut batch, &pool, 2, (400, 300), |c, _, a| a.copy_from_slice(&random_actions(8, 2, c as u64)));
        eprintln!("allocations in 300 chunks: ours {ours}, rapier's {rapier} in {physics_steps} physics steps");
        assert!(batch.buffers().truncated.iter().any(|&t| t != 0), "the window must include resets");
        assert_eq!(ours, 0, "BatchEnv::step_chunk allocated outside rapier");
        assert!(rapier * 1000 < physics_steps, "rapier allocated {rapier} times in {physics_steps} physics steps");
    }

    /// Through the expert's grasps and lifts, where the pads' and the cube's boxes shift
    /// against each other while they touch (full updates of cuboid–cuboid manifolds, 1.1
    /// allocations per physics step before `contacts`), with the cube kept awake: less than once
    /// per 100 physics steps (growing buffers, most of them the arm's contact jacobians as more
    /// pad contacts appear). With the cube allowed to sleep (the default) the same window counts
    /// ~113 (537 before 2026-12-23, when rapier's island manager allocated whenever the cube fell
    /// asleep and the pads woke it): more buffers growing, which the next test lets reach their
    /// sizes first.
    #[test]
    fn stepping_allocates_only_to_grow_rapiers_buffers_through_grasps() {
        let mut cfg = EnvConfig { episode_length_s: 3.0, ..EnvConfig::default() };
        cfg.scene.cube_can_sleep = false;
        let (_one_at_a_time, pool) = alloc_count::measured_pool(2);
        let mut batch = pool.install(|| BatchEnv::new(&cfg, 8, 4)).unwrap();
        let mut expert = crate::expert::Expert::new(&cfg, batch.model(), 8, 4, 0.1);
        let mut holding = 0u64;
        // Warm-up: one episode; then three.
        let (ours, rapier, physics_steps) = count_allocations(&mut batch, &pool, 1, (150, 450), |_, b, a| {
            for i in (0..8).filter(|&i| b.buffers().done(i)) {
                expert.episode_ended(i);
            }
            holding +=
                (0..8).filter(|&i| matches!(expert.phase(i), crate::expert::Phase::Lift | crate::expert::Phase::Carry)).count() as u64;
            expert.act(&b.buffers().obs, a);
        });
        eprintln!("allocations in 450 steps: ours {ours}, rapier's {rapier} in {physics_steps} physics steps; {holding} env-steps holding the cube");
        assert!(holding > 450, "the window must include lifts ({holding} env-steps holding the cube)");
        assert_eq!(ours, 0, "BatchEnv::step_chunk allocated outside rapier");
        assert!(rapier * 100 < physics_steps, "rapier allocated {rapier} times in {physics_steps} physics steps");
    }

    /// The same with the cube allowed to sleep (the default): it falls asleep whenever it rests
    /// on the table long enough, the pads (or a reset) wake it, and rapier's island manager moves
    /// it out of and back into the awake island each time. Once the manager's lists and its pools
    /// of retired islands reached their sizes that allocates nothing: what is left are buffers
    /// growing to a new largest size, as with the cube kept awake, after more episodes of warm-up
    /// (each world's first island splits size the split's workspace). Under 1 per 100 physics
    /// steps and under one per sleep or wake-up (47 for 80 of each); before 2026-12-23, 11–13
    /// per sleep and wake-up (1,049 here, 537 in the window of the grasp test above).
    #[test]
    fn stepping_allocates_only_to_grow_rapiers_buffers_through_sleep_and_wake_up() {
        let cfg = EnvConfig { episode_length_s: 3.0, ..EnvConfig::default() };
        assert!(cfg.scene.cube_can_sleep);
        let (_one_at_a_time, pool) = alloc_count::measured_pool(2);
        let mut batch = pool.install(|| BatchEnv::new(&cfg, 8, 4)).unwrap();
        let mut expert = crate::expert::Expert::new(&cfg, batch.model(), 8, 4, 0.1);
        let (mut asleep, mut fell_asleep, mut woken, mut holding) = ([false; 8], 0u64, 0u64, 0u64);
        // Warm-up: four episodes; then six.
        let warm_up = 600;
        let (ours, rapier, physics_steps) = count_allocations(&mut batch, &pool, 1, (warm_up, 900), |c, b, a| {
            for i in (0..8).filter(|_| c >= warm_up) {
                let sleeping = b.env(i).cube_is_sleeping();
                fell_asleep += (sleeping && !asleep[i]) as u64;
                woken += (!sleeping && asleep[i]) as u64;
                asleep[i] = sleeping;
                holding += matches!(expert.phase(i), crate::expert::Phase::Lift | crate::expert::Phase::Carry) as u64;
            }
            for i in (0..8).filter(|&i| b.buffers().done(i)) {
                expert.episode_ended(i);
            }
            expert.act(&b.buffers().obs, a);
        });
        eprintln!(
            "allocations in 900 steps: ours {ours}, rapier's {rapier} in {physics_steps} physics steps; the cube fell \
             asleep {fell_asleep} times and was woken {woken} times; {holding} env-steps holding it"
        );
        assert!(fell_asleep >= 16 && woken >= 16, "the cube fell asleep {fell_asleep} times and was woken {woken} times");
        assert!(holding > 900, "the window must include lifts ({holding} env-steps holding the cube)");
        assert_eq!(ours, 0, "BatchEnv::step_chunk allocated outside rapier");
        assert!(rapier * 100 < physics_steps, "rapier allocated {rapier} times in {physics_steps} physics steps");
        assert!(rapier < fell_asleep + woken, "rapier allocated {rapier} times for {} sleeps and wake-ups", fell_asleep + woken);
    }

    /// While no contact begins (zero actions: the arm holds its pose, the cube rests on the
    /// table; no episode ends), a physics step allocates nothing at all, rapier's included.
    #[test]
    fn steps_allocate_nothing_while_the_contacts_persist() {
        let cfg = EnvConfig { episode_length_s: 100.0, ..EnvConfig::default() };
        let (_one_at_a_time, pool) = alloc_count::measured_pool(2);
        let mut batch = pool.install(|| BatchEnv::new(&cfg, 8, 3)).unwrap();
        let hold = vec![0.0f32; 8 * 2 * ACT_DIM];
        // Warm up: the cube settles on the table, the buffers reach their sizes.
        pool.install(|| (0..100).for_each(|_| batch.step_chunk(&hold, 2, 0.99)));
        let before = alloc_count::counts();
        pool.install(|| (0..100).for_each(|_| batch.step_chunk(&hold, 2, 0.99)));
        let after = alloc_count::counts();
        assert!(batch.buffers().truncated.iter().all(|&t| t == 0) && batch.buffers().terminated.iter().all(|&t| t == 0));
        let physics_steps = 100 * 8 * 2 * cfg.decimation as u64;
        assert_eq!((after.0 - before.0, after.1 - before.1), (0, 0), "(ours, rapier's) allocations in {physics_steps} physics steps");
    }

    /// `step_chunk(k)` equals `k` single steps of the same env (same seed and index) with the
    /// discounted sum, cut at the episode end; and it does not depend on the other envs.
    #[test]
    fn chunk_is_discounted_and_stops_at_the_episode_end() {
        let cfg = EnvConfig { episode_length_s: 0.1, ..EnvConfig::default() }; // 5 control steps
        let (n, k, gamma) = (3, 4, 0.9f32);
        let mut batch = BatchEnv::new(&cfg, n, 11).unwrap();
        let cfg_arc = Arc::new(cfg.clone());
        let mut singles: Vec<LiftEnv> = (0..n).map(|i| LiftEnv::new(cfg_arc.clone(), batch.model().clone(), 11, i).unwrap()).collect();
        let weights = RewardWeights::at_step(&cfg.reward, 0);
        let mut short_chunks = 0;
        for c in 0..4u64 {
            let actions = random_actions(n, k, c);
            batch.step_chunk(&actions, k, gamma);
            let b = batch.buffers();
            // The chunk's weighted terms, summed over envs and steps, undiscounted.
            let (mut undiscounted, mut reach) = (0.0f64, 0.0f64);
            for (i, env) in singles.iter_mut().enumerate() {
                let (mut reward, mut discount, mut steps, mut ended) = (0.0f32, 1.0f32, 0u32, false);
                for a in actions[i * k * ACT_DIM..(i + 1) * k * ACT_DIM].chunks_exact(ACT_DIM) {
                    let r = env.step(a.try_into().unwrap(), &weights);
                    undiscounted += f64::from(r.reward);
                    reach += f64::from(weights.scale * weights.reach * r.terms.reach);
                    reward += discount * r.reward;
                    discount *= gamma;
                    steps += 1;
                    if r.end.is_some() {
                        ended = true;
                        break;
                    }
                }
                assert_eq!(b.steps[i], steps, "env {i} chunk {c}");
                assert_eq!(b.reward[i].to_bits(), reward.to_bits(), "env {i} chunk {c}");
                assert_eq!(b.done(i), ended);
                let mut obs = [0.0; OBS_DIM];
                env.observe(&mut obs);
                assert_eq!(&b.obs[i * OBS_DIM..(i + 1) * OBS_DIM], &obs[..]);
                short_chunks += (steps < k as u32) as u32;
            }
            let terms = batch.chunk_reward_terms();
            let sum: f64 = terms.iter().sum();
            assert!(
                (sum - undiscounted).abs() <= 1e-5 * undiscounted.abs().max(1.0),
                "chunk {c}: terms add up to {sum}, the rewards to {undiscounted}"
            );
            assert!((terms[0] - reach).abs() <= 1e-6 * reach.abs().max(1.0), "chunk {c}: reach {} vs {reach}", terms[0]);
            assert!(
                terms[0] > 0.0 && terms[4] <= 0.0 && terms[5] <= 0.0,
                "reach is a reward, action rate and joint velocity penalties: {terms:?}"
            );
        }
        assert!(short_chunks > 0, "5-step episodes must cut some 4-step chunks short");
    }

    /// Playing the envs on the calling thread (alone or with helper threads, shards of uneven
    /// size) gives exactly what the rayon pool gives.
    #[test]
    fn stepping_here_matches_stepping_on_the_pool_bit_for_bit() {
        use shared::ipc::payload::StepLayout;
        let cfg = EnvConfig { episode_length_s: 0.1, ..EnvConfig::default() };
        let (n, k) = (5, 3);
        let layout = StepLayout::new(n);
        let helpers = [
            None,
            Some(rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap()),
            Some(rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap()),
        ];
        let mut reference = BatchEnv::new(&cfg, n, 8).unwrap();
        let mut here: Vec<BatchEnv> = helpers.iter().map(|_| BatchEnv::new(&cfg, n, 8).unwrap()).collect();
        for c in 0..6u64 {
            let actions = random_actions(n, k, c);
            let mut want = vec![0.0; layout.len()];
            let steps = reference.step_chunk_into(&actions, k, 0.9, layout.view_mut(&mut want));
            for (env, pool) in here.iter_mut().zip(&helpers) {
                let mut got = vec![f32::NAN; layout.len()];
                assert_eq!(env.step_chunk_into_here(&actions, k, 0.9, layout.view_mut(&mut got), pool.as_ref()), steps);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "chunk {c}, {:?} helper threads", pool.as_ref().map(|p| p.current_num_threads()));
                assert_eq!(env.chunk_reward_terms(), reference.chunk_reward_terms());
            }
        }
    }

    /// The final observation is the state the ending step reached: the same as an env with a
    /// longer episode (same seed, same actions) observes after that step, not the reset one.
    #[test]
    fn final_observation_is_the_ending_state_not_the_reset_one() {
        let short = Arc::new(EnvConfig { episode_length_s: 0.1, ..EnvConfig::default() }); // 5 steps
        let long = Arc::new(EnvConfig { episode_length_s: 1.0, ..EnvConfig::default() });
        let model = Arc::new(crate::robot::RobotModel::embedded().unwrap());
        let mut a = LiftEnv::new(short.clone(), model.clone(), 4, 0).unwrap();
        let mut b = LiftEnv::new(long, model, 4, 0).unwrap();
        let weights = RewardWeights::at_step(&short.reward, 0);
        let actions = random_actions(1, 5, 9);
        for (t, act) in actions.chunks_exact(ACT_DIM).enumerate() {
            let act: &[f32; ACT_DIM] = act.try_into().unwrap();
            let ended = a.step(act, &weights).end.is_some();
            assert!(b.step(act, &weights).end.is_none());
            assert_eq!(ended, t == 4, "the short episode ends at its 5th step");
        }
        let mut reached = [0.0; OBS_DIM];
        b.observe(&mut reached);
        assert_eq!(a.final_observation(), &reached, "the final observation is the state after the ending step");
        let mut first = [0.0; OBS_DIM];
        a.observe(&mut first);
        assert_ne!(first, reached, "the env itself is already in its next episode");
        assert_eq!(&first[28..36], &[0.0; ACT_DIM], "the next episode starts with no last action");
    }

    /// Writing into a step sample's layout gives exactly what `step_chunk` puts in the
    /// buffers, flags as 0/1 floats.
    #[test]
    fn step_chunk_into_writes_what_step_chunk_buffers() {
        use shared::ipc::payload::StepLayout;
        let cfg = EnvConfig { episode_length_s: 0.1, ..EnvConfig::default() };
        let (n, k) = (3, 4);
        let mut a = BatchEnv::new(&cfg, n, 5).unwrap();
        let mut b = BatchEnv::new(&cfg, n, 5).unwrap();
        let layout = StepLayout::new(n);
        let mut slice = vec![f32::NAN; layout.len()];
        b.observe_into(layout.view_mut(&mut slice).obs);
        assert_eq!(layout.view(&slice).obs, &a.buffers().obs[..]);
        for c in 0..4u64 {
            let actions = random_actions(n, k, c);
            a.step_chunk(&actions, k, 0.9);
            let steps = b.step_chunk_into(&actions, k, 0.9, layout.view_mut(&mut slice));
            let (x, v) = (a.buffers(), layout.view(&slice));
            assert_eq!(v.obs, &x.obs[..]);
            assert_eq!(steps, x.steps.iter().map(|&s| u64::from(s)).sum::<u64>());
            for i in 0..n {
                assert_eq!(v.reward[i].to_bits(), x.reward[i].to_bits());
                assert_eq!(v.steps[i], x.steps[i] as f32);
                assert_eq!(v.terminated[i], f32::from(x.terminated[i]));
                assert_eq!(v.truncated[i], f32::from(x.truncated[i]));
                assert_eq!(v.ep_return[i].to_bits(), x.ep_return[i].to_bits());
                assert_eq!(v.ep_length[i], x.ep_length[i] as f32);
                assert_eq!(v.ep_success[i], f32::from(x.ep_success[i]));
                assert_eq!(v.ep_lifted[i], f32::from(x.ep_lifted[i]));
                assert_eq!(v.ep_raised[i], f32::from(x.ep_raised[i]));
            }
        }
        assert_eq!(a.common_step_counter(), b.common_step_counter());
    }
}
