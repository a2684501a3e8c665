//! The policies an episode can be recorded with: uniform random actions, the scripted expert, or
//! a trained checkpoint.
//!
//! [`PolicySpec`] is what the command line names (`random`, `expert` or a checkpoint path);
//! [`Policy`] is the loaded, seeded thing that acts, one control step at a time. A checkpoint's
//! model acts in chunks of k actions (DESIGN §6): [`Policy::act`] plans a chunk from the current
//! observation, then plays it open-loop, step by step, and plans again when it is used up or the
//! episode ended ([`Policy::episode_ended`]) — the same chunk-level loop the actors run.

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use rand::Rng;
use rand_pcg::Pcg64;
use shared::env_config::EnvConfig;
use shared::layout::ACT_DIM;
use shared::nn::{checkpoint, ActMode, ActorCritic, InferWorkspace};
use simworker::expert::Expert;
use simworker::robot::RobotModel;

/// Which policy to record, as named on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PolicySpec {
    /// Actions uniform in `[-1, 1]`, independently each step.
    Random,
    /// The scripted expert ([`simworker::expert`]), without action noise.
    Expert,
    /// A trained model from a safetensors checkpoint.
    Checkpoint(PathBuf),
}

impl PolicySpec {
    /// `random`, `expert`, or the path of an existing checkpoint file. Anything else is an error
    /// that lists the choices.
    pub fn parse(s: &str) -> anyhow::Result<Self> {
        match s {
            "random" => Ok(Self::Random),
            "expert" => Ok(Self::Expert),
            _ => {
                let path = Path::new(s);
                if path.is_file() {
                    Ok(Self::Checkpoint(path.to_path_buf()))
                } else if path.exists() {
                    bail!("policy `{s}` is not a file (expected `random`, `expert` or a checkpoint .safetensors file)")
                } else {
                    bail!("unknown policy `{s}`: expected `random`, `expert` or the path of a checkpoint .safetensors file (no such file)")
                }
            }
        }
    }
}

impl fmt::Display for PolicySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Random => f.write_str("random"),
            Self::Expert => f.write_str("expert"),
            Self::Checkpoint(p) => write!(f, "{}", p.display()),
        }
    }
}

/// How a checkpoint's model picks its actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionChoice {
    /// Sample from the policy's Gaussian (as in training).
    Sample,
    /// Take its mean (evaluation "without sampling").
    Mean,
}

impl ActionChoice {
    /// From the `--mean-action` flag, which only means something for a checkpoint.
    pub fn from_flag(policy: &PolicySpec, mean_action: bool) -> anyhow::Result<Self> {
        match (policy, mean_action) {
            (PolicySpec::Checkpoint(_), true) => Ok(Self::Mean),
            (_, false) => Ok(Self::Sample),
            (_, true) => bail!("--mean-action applies to a checkpoint policy, not to `{policy}`"),
        }
    }
}

/// A loaded policy acting in one env. See the module docs.
pub struct Policy {
    kind: Kind,
}

enum Kind {
    Random(Pcg64),
    Expert(Box<Expert>),
    Model(Box<ModelPolicy>),
}

/// A checkpoint's model with its workspace and the chunk it is playing.
struct ModelPolicy {
    model: ActorCritic,
    ws: InferWorkspace,
    choice: ActionChoice,
    rng: Pcg64,
    /// The current chunk, `k × 8`.
    chunk: Vec<f32>,
    /// Next action of `chunk` to play; `k` = plan a new chunk.
    next: usize,
}

/// RNG stream of the random policy and of the model's sampling (distinct from the env's and the
/// expert's streams).
const POLICY_STREAM: u128 = 0x7f_u128 << 64;

impl Policy {
    /// Loads `spec` for one env of `cfg`/`robot`, seeded with `seed`. A checkpoint is read and
    /// validated here: an unreadable or incompatible file fails before anything runs.
    /// `choice` only applies to a checkpoint.
    pub fn load(spec: &PolicySpec, cfg: &EnvConfig, robot: &RobotModel, seed: u64, choice: ActionChoice) -> anyhow::Result<Self> {
        let rng = Pcg64::new(seed as u128, POLICY_STREAM);
        let kind = match spec {
            PolicySpec::Random => Kind::Random(rng),
            PolicySpec::Expert => Kind::Expert(Box::new(Expert::new(cfg, robot, 1, seed, 0.0))),
            PolicySpec::Checkpoint(path) => {
                let model =
                    checkpoint::load_model(path, None).with_context(|| format!("cannot use policy checkpoint `{}`", path.display()))?;
                let ws = InferWorkspace::with_threads(&model, 1, 1);
                let k = model.config().chunk_len;
                Kind::Model(Box::new(ModelPolicy { model, ws, choice, rng, chunk: vec![0.0; k * ACT_DIM], next: k }))
            }
        };
        Ok(Self { kind })
    }

    /// The action for observation `obs` (36 floats) into `out`.
    pub fn act(&mut self, obs: &[f32], out: &mut [f32; ACT_DIM]) -> anyhow::Result<()> {
        match &mut self.kind {
            Kind::Random(rng) => out.iter_mut().for_each(|a| *a = rng.random_range(-1.0..=1.0)),
            Kind::Expert(expert) => expert.act(obs, out),
            Kind::Model(m) => m.act(obs, out)?,
        }
        Ok(())
    }

    /// Tells the policy the episode ended: the expert restarts its script, a model drops the
    /// rest of its chunk.
    pub fn episode_ended(&mut self) {
        match &mut self.kind {
            Kind::Random(_) => {}
            Kind::Expert(expert) => expert.episode_ended(0),
            Kind::Model(m) => m.next = m.model.config().chunk_len,
        }
    }
}

impl ModelPolicy {
    fn act(&mut self, obs: &[f32], out: &mut [f32; ACT_DIM]) -> anyhow::Result<()> {
        let k = self.model.config().chunk_len;
        if self.next == k {
            let (mut logp, mut value) = ([0.0], [0.0]);
            let mode = match self.choice {
                ActionChoice::Sample => ActMode::Sample(&mut self.rng),
                ActionChoice::Mean => ActMode::Mean,
            };
            self.model.act(&mut self.ws, obs, mode, &mut self.chunk, &mut logp, &mut value).context("running the policy model")?;
            self.next = 0;
        }
        out.copy_from_slice(&self.chunk[self.next * ACT_DIM..(self.next + 1) * ACT_DIM]);
        self.next += 1;
        Ok(())
    }
}
