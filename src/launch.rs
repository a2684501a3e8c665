//! Starting, watching, restarting and stopping the processes of a run.
//!
//! `liftrl train` (and `serve`, `bench pipeline`) re-executes this same binary once per role:
//! `liftrl learner|actor|simworker --run-dir <dir> …`. Each child's stdout and stderr go to
//! `<run>/logs/<role>.log`; each child dies with its launcher (`PR_SET_PDEATHSIG`), so a killed
//! launcher never leaves orphans behind. A simworker or the actor that dies is started again
//! (a new *incarnation*); the learner is not, since its state is the run's state — a learner
//! failure ends the run, and `--resume` continues from its last checkpoint.

use std::collections::VecDeque;
use std::ffi::OsString;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{bail, Context};
use shared::config::RunConfig;
use shared::ipc::payload::IterationMetrics;
use shared::ipc::{event, stream_subscriber, NodeLiveness, RunServices};
use shared::rundir::RunDir;

/// A process role.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// The learner (PPO updates, weights, checkpoints, metrics).
    Learner,
    /// The actor (inference for every worker).
    Actor,
    /// Simworker slot `w`.
    Worker(usize),
    /// One side of the bridge to another host.
    Bridge,
}

impl Role {
    /// Name used for logs and messages: `learner`, `actor`, `worker-3`.
    pub fn name(self) -> String {
        match self {
            Role::Learner => "learner".into(),
            Role::Actor => "actor".into(),
            Role::Worker(w) => format!("worker-{w}"),
            Role::Bridge => "bridge".into(),
        }
    }

    /// The role's inbox name on the run's services.
    pub fn inbox(self) -> String {
        match self {
            Role::Learner => "learner".into(),
            Role::Actor => "actor".into(),
            Role::Worker(w) => format!("worker/{w}"),
            Role::Bridge => "bridge".into(),
        }
    }

    fn subcommand(self) -> &'static str {
        match self {
            Role::Learner => "learner",
            Role::Actor => "actor",
            Role::Worker(_) => "simworker",
            Role::Bridge => "bridge",
        }
    }

    /// Whether a dead process of this role is started again.
    fn restartable(self) -> bool {
        !matches!(self, Role::Learner)
    }
}

/// Something the supervisor saw happen.
#[derive(Debug)]
pub enum Happened {
    /// A process ended on its own with this status.
    Exited(Role, ExitStatus),
    /// A process died and was started again as this incarnation.
    Restarted(Role, u32, ExitStatus),
}

struct Slot {
    role: Role,
    extra: Vec<OsString>,
    child: Option<Child>,
    incarnation: u32,
    recent_restarts: VecDeque<Instant>,
}

/// The run's lock, or an error if another `liftrl train`/`serve` is running it.
pub fn lock_run(run: &RunDir) -> anyhow::Result<std::fs::File> {
    match run.lock().with_context(|| format!("cannot open the lock file in {}", run.root().display()))? {
        Some(f) => Ok(f),
        None => bail!(
            "run {} is in use by another liftrl process (its launcher holds {}/lock); stop that one first (its pids are in processes.json)",
            run.root().display(),
            run.root().display()
        ),
    }
}

/// Owns the child processes of one run.
pub struct Supervisor {
    exe: PathBuf,
    run: RunDir,
    slots: Vec<Slot>,
    /// Total restarts so far, all roles.
    pub restarts: u64,
}

/// At most this many restarts of one slot within [`RESTART_WINDOW`]; more means the process
/// cannot run at all, and the run stops with its log's tail.
const MAX_RESTARTS: usize = 5;
const RESTART_WINDOW: Duration = Duration::from_secs(60);

impl Supervisor {
    /// A supervisor for the run in `run` (whose `config.toml` must already exist).
    pub fn new(run: &RunDir) -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("cannot find the liftrl executable to start the roles")?;
        Ok(Self { exe, run: run.clone(), slots: Vec::new(), restarts: 0 })
    }

    /// Starts `role` with extra arguments after `--run-dir <dir> --incarnation <n>`.
    pub fn spawn(&mut self, role: Role, extra: Vec<OsString>) -> anyhow::Result<()> {
        let mut slot = Slot { role, extra, child: None, incarnation: 0, recent_restarts: VecDeque::new() };
        slot.child = Some(self.start(&slot)?);
        self.slots.push(slot);
        self.write_pids();
        Ok(())
    }

    /// Writes `<run>/processes.json` (role → pid of the live process, incarnation), so users
    /// and tests can find a role's process.
    fn write_pids(&self) {
        let map: serde_json::Map<String, serde_json::Value> = self
            .slots
            .iter()
            .filter_map(|s| {
                let pid = s.child.as_ref()?.id();
                Some((s.role.name(), serde_json::json!({ "pid": pid, "incarnation": s.incarnation })))
            })
            .collect();
        let text = serde_json::to_string_pretty(&map).unwrap_or_default();
        let _ = shared::fsutil::write_atomic(&self.run.processes(), text.as_bytes());
    }

    fn start(&self, slot: &Slot) -> anyhow::Result<Child> {
        let log_path = self.run.log(&slot.role.name());
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("cannot open log file {}", log_path.display()))?;
        let mut cmd = Command::new(&self.exe);
        cmd.arg(slot.role.subcommand()).arg("--run-dir").arg(self.run.root()).arg("--incarnation").arg(slot.incarnation.to_string());
        if let Role::Worker(w) = slot.role {
            cmd.arg("--worker").arg(w.to_string());
        }
        cmd.args(&slot.extra).stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
        // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        cmd.spawn().with_context(|| format!("cannot start the {} process", slot.role.name()))
    }

    /// Reaps processes that ended, restarts the restartable ones, reports both.
    pub fn check(&mut self) -> anyhow::Result<Vec<Happened>> {
        let mut seen = Vec::new();
        for i in 0..self.slots.len() {
            let Some(child) = self.slots[i].child.as_mut() else { continue };
            let Some(status) = child.try_wait()? else { continue };
            self.slots[i].child = None;
            let role = self.slots[i].role;
            if !role.restartable() || status.success() {
                seen.push(Happened::Exited(role, status));
                continue;
            }
            let now = Instant::now();
            let slot = &mut self.slots[i];
            slot.recent_restarts.retain(|t| now.duration_since(*t) < RESTART_WINDOW);
            if slot.recent_restarts.len() >= MAX_RESTARTS {
                anyhow::bail!(
                    "the {} process died {} times within {} s (last: {status}); see {}",
                    role.name(),
                    MAX_RESTARTS + 1,
                    RESTART_WINDOW.as_secs(),
                    self.run.log(&role.name()).display()
                );
            }
            slot.recent_restarts.push_back(now);
            slot.incarnation += 1;
            let child = self.start(&self.slots[i])?;
            self.slots[i].child = Some(child);
            self.restarts += 1;
            self.write_pids();
            seen.push(Happened::Restarted(role, self.slots[i].incarnation, status));
        }
        Ok(seen)
    }

    /// Asks every live process to stop (SIGTERM; they also get a STOP on their inbox from the
    /// caller), waits up to `grace` for `first` (the learner, writing its final checkpoint)
    /// and then a few seconds for the rest, and kills what is left.
    pub fn stop_all(&mut self, first: Option<Role>, grace: Duration) {
        let term = |c: &Child| unsafe {
            libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
        };
        if let Some(first) = first {
            if let Some(c) = self.slots.iter().find(|s| s.role == first).and_then(|s| s.child.as_ref()) {
                term(c);
            }
            self.wait_for(|r| r == first, grace);
        }
        for s in &self.slots {
            if let Some(c) = s.child.as_ref() {
                term(c);
            }
        }
        self.wait_for(|_| true, Duration::from_secs(10));
        for s in &mut self.slots {
            if let Some(mut c) = s.child.take() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }

    fn wait_for(&mut self, which: impl Fn(Role) -> bool, limit: Duration) {
        let t0 = Instant::now();
        loop {
            let mut pending = false;
            for s in &mut self.slots {
                if !which(s.role) {
                    continue;
                }
                if let Some(c) = s.child.as_mut() {
                    match c.try_wait() {
                        Ok(Some(_)) | Err(_) => s.child = None,
                        Ok(None) => pending = true,
                    }
                }
            }
            if !pending || t0.elapsed() > limit {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        for s in &mut self.slots {
            if let Some(mut c) = s.child.take() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

/// The learner of a run.
pub enum Learner {
    /// The `liftrl learner` process, started with these extra arguments.
    Process(Vec<OsString>),
    /// A learner started by the user that attaches to the run (`liftrl.attach` in Python):
    /// the launcher waits for it, watches its liveness and stops the run when it is done.
    External,
    /// No learner (serve).
    None,
}

/// Which roles a run has, with their extra arguments.
pub struct Topology {
    /// The learner.
    pub learner: Learner,
    /// The actor's arguments.
    pub actor: Vec<OsString>,
}

/// A started run: the supervisor, the launcher's own view of the services, and what it needs
/// to stop the run cleanly.
pub struct Launched {
    /// The child processes.
    pub sup: Supervisor,
    run: RunDir,
    svc: RunServices,
    inbox: shared::ipc::Inbox,
    workers: usize,
    with_learner: bool,
    external: bool,
    /// The external learner said it is done.
    external_done: bool,
}

/// How long the learner and the actor may take to come up.
const START_TIMEOUT: Duration = Duration::from_secs(120);

impl Launched {
    /// Starts the learner (if the topology has one), the actor and the workers, in that
    /// order, each after the previous ones announced they are ready. `None` when `stop` was
    /// set (SIGINT/SIGTERM) or a starting child exited cleanly — a signal to the whole group —
    /// before the run was up: what had started is stopped again (a learner that was up writes
    /// its final checkpoint as in any stop).
    pub fn start(run: &RunDir, cfg: &RunConfig, topology: Topology, stop: &AtomicBool) -> anyhow::Result<Option<Self>> {
        shared::ipc::init_logging();
        let svc = RunServices::new(run.run_id(), cfg.transport_limits(), "launcher")?;
        let stale = svc.cleanup_dead_nodes();
        if stale > 0 {
            eprintln!("liftrl: removed the shared-memory leftovers of {stale} dead process(es)");
        }
        let inbox = svc.inbox("launcher")?;
        let sup = Supervisor::new(run)?;
        let with_learner = !matches!(topology.learner, Learner::None);
        let external = matches!(topology.learner, Learner::External);
        let no_learner: Vec<OsString> = if with_learner { Vec::new() } else { vec!["--no-learner".into()] };
        let mut started =
            Self { sup, run: run.clone(), svc, inbox, workers: cfg.pipeline.workers, with_learner, external, external_done: false };
        let mut stages = Vec::new();
        match topology.learner {
            Learner::Process(args) => stages.push((Role::Learner, args, event::LEARNER_READY)),
            Learner::External => {
                if !started.wait_external_learner(stop)? {
                    started.shutdown();
                    return Ok(None);
                }
            }
            Learner::None => {}
        }
        let mut actor_args = topology.actor;
        actor_args.extend(no_learner.iter().cloned());
        stages.push((Role::Actor, actor_args, event::ACTOR_READY));
        for (role, args, ready) in stages {
            started.sup.spawn(role, args)?;
            if !wait_ready(&started.inbox, &mut started.sup, ready, role, run, stop)? {
                stop.store(true, Ordering::Relaxed);
                started.shutdown();
                return Ok(None);
            }
        }
        let remote = bridge::remote_slots(cfg);
        if !remote.is_empty() && !with_learner {
            bail!("pipeline.remote_workers = {}: workers on another host serve training runs only (`liftrl train`)", remote.len());
        }
        if !remote.is_empty() {
            let mut args: Vec<OsString> = vec!["--side".into(), "a".into()];
            args.extend(no_learner.iter().cloned());
            started.sup.spawn(Role::Bridge, args)?;
            eprintln!(
                "liftrl: worker slots {}..{} are on another host: there, run `liftrl workers --connect {}` (this host's address for {})",
                remote.start,
                remote.end,
                cfg.pipeline.remote_listen.replace("0.0.0.0", "<this host>"),
                cfg.pipeline.remote_listen
            );
        }
        for w in 0..remote.start {
            started.sup.spawn(Role::Worker(w), no_learner.clone())?;
        }
        Ok(Some(started))
    }

    /// Watches the run until the learner finishes, a role fails for good, `stop` is set or
    /// `done()` says so; calls `on_metrics` with every iteration's metrics.
    pub fn watch(
        &mut self,
        stop: &std::sync::atomic::AtomicBool,
        mut done: impl FnMut() -> bool,
        mut on_metrics: impl FnMut(&IterationMetrics),
    ) -> anyhow::Result<()> {
        let metrics = stream_subscriber(&self.svc.metrics()?, 4)?;
        let mut liveness_checked = Instant::now();
        loop {
            if stop.load(Ordering::Relaxed) || done() {
                return Ok(());
            }
            let ev = self.inbox.wait(Duration::from_millis(200))?;
            while let Some(m) = metrics.receive()? {
                on_metrics(m.user_header());
            }
            if self.external {
                if ev.has(event::LEARNER_DONE) {
                    self.external_done = true;
                    return Ok(());
                }
                if liveness_checked.elapsed() >= Duration::from_secs(1) {
                    liveness_checked = Instant::now();
                    let state = self.svc.node_liveness(&Role::Learner.inbox());
                    if state != NodeLiveness::Alive {
                        // Its last metrics may have raced the check.
                        while let Some(m) = metrics.receive()? {
                            on_metrics(m.user_header());
                        }
                        bail!(
                            "the external learner {} without finishing its iterations; the run stops. Continue with `liftrl train --learner external --resume {}` and attach again: it continues from {}",
                            if state == NodeLiveness::Dead { "died (its process is gone)" } else { "detached" },
                            self.run.root().display(),
                            self.run.latest_checkpoint().map_or("nothing: no checkpoint was saved, so start a new run".into(), |p| p.display().to_string())
                        );
                    }
                }
            }
            for h in self.sup.check()? {
                match h {
                    Happened::Exited(Role::Learner, status) if status.success() => return Ok(()),
                    // A child exits with status 0 only when asked to stop. A signal to the whole
                    // process group (a terminal's Ctrl-C, `timeout`, a job scheduler) reaches the
                    // children as well as this process, and one may end before this loop has
                    // seen the flag: that exit is part of the stop, not a failure.
                    Happened::Exited(role, status) if status.success() || stop.load(Ordering::Relaxed) => {
                        if !stop.swap(true, Ordering::Relaxed) {
                            eprintln!("liftrl: the {} process stopped ({status}); stopping the run", role.name());
                        }
                        return Ok(());
                    }
                    Happened::Exited(role, status) => {
                        bail!("the {} process ended ({status}):\n{}", role.name(), log_tail(&self.run.log(&role.name())))
                    }
                    Happened::Restarted(role, inc, status) => {
                        eprintln!("liftrl: the {} process died ({status}); started it again (incarnation {inc})", role.name())
                    }
                }
            }
        }
    }

    /// Stops the run: STOP to every inbox, SIGTERM, the learner first (its final checkpoint),
    /// then the rest.
    pub fn shutdown(&mut self) {
        let mut roles = vec![Role::Actor];
        roles.extend((0..self.workers).map(Role::Worker));
        if self.with_learner {
            roles.insert(0, Role::Learner);
        }
        for r in &roles {
            if let Ok(bell) = self.svc.doorbell(&r.inbox()) {
                let _ = bell.ring(event::STOP);
            }
        }
        if self.external && !self.external_done {
            self.wait_external_stop(Duration::from_secs(120));
        }
        let first = (self.with_learner && !self.external).then_some(Role::Learner);
        self.sup.stop_all(first, Duration::from_secs(120));
    }

    /// Waits until an external learner attached to the run (its READY, after it published its
    /// first weights): `false` if the launcher is asked to stop first. There is no time limit:
    /// the user starts the learner when they like; a line says how.
    fn wait_external_learner(&mut self, stop: &AtomicBool) -> anyhow::Result<bool> {
        if self.svc.node_liveness(&Role::Learner.inbox()) == NodeLiveness::Alive {
            bail!("a learner is already attached to {} (another liftrl.attach?); stop it first", self.run.root().display());
        }
        eprintln!(
            "liftrl: waiting for an external learner; in Python: `run = liftrl.attach(\"{}\")` (python/examples/ppo.py is one)",
            self.run.root().display()
        );
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(false);
            }
            if self.inbox.wait(Duration::from_millis(200))?.has(event::LEARNER_READY) {
                eprintln!("liftrl: the external learner attached");
                return Ok(true);
            }
        }
    }

    /// After a STOP to an external learner: waits up to `grace` for it to write its final
    /// checkpoint (its DONE) or go away.
    fn wait_external_stop(&mut self, grace: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < grace {
            match self.inbox.wait(Duration::from_millis(200)) {
                Ok(ev) if ev.has(event::LEARNER_DONE) => return,
                Err(_) => return,
                Ok(_) => {}
            }
            if self.svc.node_liveness(&Role::Learner.inbox()) != NodeLiveness::Alive {
                return;
            }
        }
        eprintln!("liftrl: the external learner did not stop within {} s", grace.as_secs());
    }
}

/// Waits for `role`'s READY on the launcher's inbox: `true` once it is ready, `false` if the
/// start-up is being stopped (`stop` set, or a child exited with status 0, which it does only
/// when told to stop); fails with the tail of its log if it dies or takes too long.
fn wait_ready(
    inbox: &shared::ipc::Inbox,
    sup: &mut Supervisor,
    id: usize,
    role: Role,
    run: &RunDir,
    stop: &AtomicBool,
) -> anyhow::Result<bool> {
    let t0 = Instant::now();
    loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(false);
        }
        if inbox.wait(Duration::from_millis(100))?.has(id) {
            return Ok(true);
        }
        for h in sup.check()? {
            let (Happened::Exited(r, status) | Happened::Restarted(r, _, status)) = h;
            if status.success() || stop.load(Ordering::Relaxed) {
                return Ok(false);
            }
            if r == role {
                bail!("the {} process failed to start ({status}):\n{}", role.name(), log_tail(&run.log(&role.name())));
            }
        }
        if t0.elapsed() > START_TIMEOUT {
            bail!(
                "the {} process did not become ready within {} s:\n{}",
                role.name(),
                START_TIMEOUT.as_secs(),
                log_tail(&run.log(&role.name()))
            );
        }
    }
}

/// The last lines of a log file, for error messages.
pub fn log_tail(path: &std::path::Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    let tail = lines[lines.len().saturating_sub(15)..].join("\n");
    format!("--- {} (last lines) ---\n{tail}", path.display())
}

/// The stop flag a process's loops watch: set by SIGINT or SIGTERM.
pub fn stop_flag() -> anyhow::Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, flag.clone()).context("cannot install the signal handler")?;
    }
    Ok(flag)
}
