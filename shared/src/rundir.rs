//! The run directory: everything a run leaves on disk, at fixed places.
//!
//! ```text
//! runs/<name>/
//!   config.toml          the resolved config every process reads
//!   metrics.csv          one row per learner iteration (appended on --resume)
//!   segments.csv         one row per rollout segment received (trained, dropped or lost)
//!   checkpoints/
//!     iter_000050.safetensors   periodic; `latest` is the highest iteration
//!     final.safetensors          written when the run stops
//!   logs/<role>.log      stdout+stderr of each process (appended across restarts)
//!   recordings/          evaluation episodes (`--record-every`)
//!   processes.json       role → pid and incarnation of every live process
//!   run_id               (another host's workers only) the id of the run they serve
//! ```

use std::path::{Path, PathBuf};

use crate::ipc::RunId;

/// Paths of one run directory.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// The run living in `root` (not created).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The run id its services are named under: the one in `run_id` if the folder has that
    /// file (a host that serves another host's run, `liftrl workers --connect`), else derived
    /// from the folder's path.
    pub fn run_id(&self) -> RunId {
        std::fs::read_to_string(self.run_id_file())
            .ok()
            .and_then(|t| RunId::parse(t.trim()).ok())
            .unwrap_or_else(|| RunId::for_run_dir(&self.root))
    }

    /// `run_id`: the id of a run served from another host.
    pub fn run_id_file(&self) -> PathBuf {
        self.root.join("run_id")
    }

    /// Creates the folder and its subfolders.
    pub fn create(&self) -> std::io::Result<()> {
        for d in [self.checkpoints(), self.logs(), self.recordings()] {
            std::fs::create_dir_all(d)?;
        }
        Ok(())
    }

    /// `config.toml`.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    /// `metrics.csv`.
    pub fn metrics(&self) -> PathBuf {
        self.root.join("metrics.csv")
    }

    /// `segments.csv`: every rollout segment the learner received and what became of it.
    pub fn segments(&self) -> PathBuf {
        self.root.join("segments.csv")
    }

    /// TensorBoard event files: `tb/` (by iteration) and `tb/time/` (by seconds).
    pub fn tensorboard(&self) -> PathBuf {
        self.root.join("tb")
    }

    /// `checkpoints/`.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }

    /// `logs/`.
    pub fn logs(&self) -> PathBuf {
        self.root.join("logs")
    }

    /// `recordings/`.
    pub fn recordings(&self) -> PathBuf {
        self.root.join("recordings")
    }

    /// `processes.json`: role → pid and incarnation of each live process.
    pub fn processes(&self) -> PathBuf {
        self.root.join("processes.json")
    }

    /// Takes `<run>/lock`: an exclusive OS file lock that the launcher of a run holds while it
    /// runs, released when the returned file is dropped or the process dies (so a crash never
    /// leaves a stale lock). `Ok(None)`: another process holds it, i.e. the run is in use and
    /// starting it again would make two sets of processes share its services and files.
    pub fn lock(&self) -> std::io::Result<Option<std::fs::File>> {
        let file = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(self.root.join("lock"))?;
        match file.try_lock() {
            Ok(()) => Ok(Some(file)),
            Err(std::fs::TryLockError::WouldBlock) => Ok(None),
            Err(std::fs::TryLockError::Error(e)) => Err(e),
        }
    }

    /// Log file of `role` (`learner`, `actor`, `worker-0`, …).
    pub fn log(&self, role: &str) -> PathBuf {
        self.logs().join(format!("{role}.log"))
    }

    /// The periodic checkpoint of `iteration`.
    pub fn checkpoint(&self, iteration: u64) -> PathBuf {
        self.checkpoints().join(format!("iter_{iteration:06}.safetensors"))
    }

    /// The checkpoint written when the run stops.
    pub fn final_checkpoint(&self) -> PathBuf {
        self.checkpoints().join("final.safetensors")
    }

    /// The checkpoint a resume continues from: the one trained furthest — the highest
    /// [`ITERATION_COUNTER`] in its training state — and `final.safetensors` when it ties with a
    /// periodic one (they hold the same state). Not the newest file: copying a run (`cp -r`,
    /// an archive, a sync) gives its files new modification times in any order, and a resume
    /// from an older checkpoint would drop the log rows and overwrite the checkpoints after it.
    /// Files whose header cannot be read are passed over (loading them would fail).
    pub fn latest_checkpoint(&self) -> Option<PathBuf> {
        let entries = std::fs::read_dir(self.checkpoints()).ok()?;
        let fin = self.final_checkpoint();
        entries
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
            .filter_map(|p| {
                let iteration = crate::nn::checkpoint::read_counters(&p).ok()?.get(ITERATION_COUNTER).copied().unwrap_or(0);
                Some(((iteration, p == fin), p))
            })
            .max()
            .map(|(_, p)| p)
    }
}

/// The training-state counter of a checkpoint that holds its PPO iteration (written by the
/// learner).
pub const ITERATION_COUNTER: &str = "ppo.iteration";

#[cfg(test)]
mod tests {
    use super::*;

    /// A checkpoint of the tiny model with `iteration` in its training state.
    fn write_checkpoint(path: &Path, iteration: u64) {
        let cfg = crate::nn::ModelConfig { d_model: 8, n_heads: 2, d_ff: 16, head_hidden: 8, ..Default::default() };
        let model = crate::nn::ActorCritic::new(cfg, 1).unwrap();
        let mut train = crate::nn::TrainState::default();
        train.counters.insert(ITERATION_COUNTER.into(), iteration);
        crate::nn::checkpoint::save(path, &model, Some(&train)).unwrap();
    }

    #[test]
    fn latest_checkpoint_is_the_one_trained_furthest_whatever_the_file_times() {
        let dir = std::env::temp_dir().join(format!("liftrl-rundir-{}", std::process::id()));
        let rd = RunDir::new(&dir);
        rd.create().unwrap();
        assert_eq!(rd.latest_checkpoint(), None);
        // A copied run: the files' modification times in another order than their iterations.
        write_checkpoint(&rd.checkpoint(450), 450);
        write_checkpoint(&rd.final_checkpoint(), 450);
        write_checkpoint(&rd.checkpoint(250), 250);
        write_checkpoint(&rd.checkpoint(50), 50);
        assert_eq!(rd.latest_checkpoint(), Some(rd.final_checkpoint()), "the final checkpoint ties with iter 450 and wins");
        // A resumed run that wrote periodic checkpoints past its old final one.
        write_checkpoint(&rd.final_checkpoint(), 200);
        assert_eq!(rd.latest_checkpoint(), Some(rd.checkpoint(450)));
        // An unreadable file is passed over.
        std::fs::write(rd.checkpoint(900), b"not a checkpoint").unwrap();
        assert_eq!(rd.latest_checkpoint(), Some(rd.checkpoint(450)));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
