//! The fleet description (`deploy/fleet.toml`) and its supervisor: `fastreg fleet up FILE` starts every
//! process, restarts one that dies (reaping it, so iceoryx2 sees it dead, notes §5), and stops them
//! all with SIGTERM on Ctrl-C.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde::Deserialize;

/// A deployment: its iceoryx2 prefix, weights and processes. Unknown keys are refused.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FleetFile {
    /// iceoryx2 prefix of this deployment (processes of other prefixes never see it).
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// Weights for the encoder and matcher (relative to the file; default: the shipped model).
    pub weights: Option<PathBuf>,
    #[serde(rename = "process")]
    pub processes: Vec<ProcessSpec>,
}

fn default_prefix() -> String {
    "fastreg_".into()
}

/// One supervised process.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessSpec {
    /// Unique name (logs, restarts).
    pub name: String,
    /// A binary of the workspace (`fastreg-ingest`, `fastreg-encoder`, …) or a path.
    pub binary: String,
    #[serde(default)]
    pub args: Vec<String>,
    #[serde(default)]
    pub restart: Restart,
    /// Seconds to wait after starting this process before starting the next.
    #[serde(default)]
    pub start_delay_s: f64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// Restart whenever it exits.
    Always,
    /// Restart when it fails (non-zero exit or a signal); a clean exit is final.
    #[default]
    OnFailure,
    Never,
}

impl FleetFile {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_toml(path, &text)
    }

    /// A fleet description's text; `path` names it in errors and anchors its relative paths.
    pub fn from_toml(path: &Path, text: &str) -> Result<Self> {
        let mut f: Self = toml::from_str(text).with_context(|| format!("{}", path.display()))?;
        if let Some(w) = &f.weights
            && w.is_relative()
        {
            f.weights = Some(path.parent().unwrap_or(Path::new(".")).join(w));
        }
        fastreg_messages::ipc::config_with_prefix(&f.prefix)
            .with_context(|| format!("{}: prefix `{}`", path.display(), f.prefix))?;
        let mut names = std::collections::BTreeSet::new();
        for p in &f.processes {
            if !names.insert(&p.name) {
                bail!("{}: two processes are named `{}`", path.display(), p.name);
            }
        }
        Ok(f)
    }
}

/// How to start a fleet binary: a path as given; `fastreg-<process>` as `fastreg <process>` of the
/// running executable (the same code as the separate binary, always the same build); anything else
/// from PATH.
pub fn command(name: &str) -> Command {
    let p = Path::new(name);
    if p.components().count() > 1 {
        return Command::new(p);
    }
    match (name.strip_prefix("fastreg-"), std::env::current_exe().ok()) {
        (Some(sub @ ("ingest" | "encoder" | "matcher" | "fusion" | "link" | "recorder")), Some(exe)) => {
            let mut c = Command::new(exe);
            c.arg(sub);
            c
        }
        _ => Command::new(name),
    }
}

/// The child gets SIGTERM when this process dies, however it dies (`PR_SET_PDEATHSIG`, Linux), so
/// a `kill -9` of the supervisor leaves no fleet behind. The signal follows the thread that spawned
/// the child: the supervisor spawns from the thread that runs it for its lifetime.
fn die_with_parent(c: &mut Command) {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: getpid(2) is async-signal-safe.
        let parent = unsafe { libc::getpid() };
        // SAFETY: the hook runs in the child between fork and exec and only calls the
        // async-signal-safe prctl(2) and getppid(2).
        unsafe {
            c.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // the parent died before the signal was armed
                if libc::getppid() != parent {
                    return Err(std::io::Error::other("the supervisor exited while starting it"));
                }
                Ok(())
            });
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = c;
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Routes SIGINT/SIGTERM to a flag the supervisor polls.
pub fn catch_signals() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

struct Running {
    spec: ProcessSpec,
    child: Option<Child>,
    restarts: u32,
    /// Exited cleanly and is not restarted.
    done: bool,
    /// Exited with a failure and is not restarted (its status).
    failed: Option<String>,
    started: Instant,
    /// Failures in a row, each within [`STABLE`] of its start (the backoff's exponent).
    failures: u32,
    /// When a failed process is started again.
    restart_at: Option<Instant>,
}

/// A process that ran this long before failing is restarted at once (its backoff starts over).
const STABLE: Duration = Duration::from_secs(10);
/// The first restart delay after a quick failure, doubled at each further one, up to [`MAX_BACKOFF`].
const FIRST_BACKOFF: Duration = Duration::from_millis(250);
const MAX_BACKOFF: Duration = Duration::from_secs(30);

/// The restart delay after `failures` quick failures in a row.
pub fn backoff(failures: u32) -> Duration {
    if failures == 0 {
        return Duration::ZERO;
    }
    FIRST_BACKOFF.saturating_mul(1u32 << (failures - 1).min(16)).min(MAX_BACKOFF)
}

/// Running processes of one fleet.
#[allow(missing_debug_implementations)] // holds child processes
pub struct Supervisor {
    procs: Vec<Running>,
    /// The deployment's token ([`fastreg_messages::ipc::TOKEN_ENV`]): this process's own when it has
    /// one (a watcher that joined first), else a fresh one.
    pub token: String,
    env: Vec<(String, String)>,
    log_dir: Option<PathBuf>,
}

impl Supervisor {
    /// Starts every process in order.
    pub fn start(f: &FleetFile, log_dir: Option<&Path>) -> Result<Self> {
        use fastreg_messages::ipc;
        let token = std::env::var(ipc::TOKEN_ENV).unwrap_or_else(|_| ipc::new_token());
        ipc::deployment(&f.prefix, Some(&token))?;
        ipc::write_token(&f.prefix, &token)
            .with_context(|| format!("writing {}", ipc::token_file(&f.prefix).display()))?;
        let mut env =
            vec![(ipc::PREFIX_ENV.to_string(), f.prefix.clone()), (ipc::TOKEN_ENV.to_string(), token.clone())];
        if let Some(w) = &f.weights {
            env.push(("FASTREG_WEIGHTS".into(), w.display().to_string()));
        }
        let mut s = Self { procs: Vec::new(), token, env, log_dir: log_dir.map(Path::to_path_buf) };
        if let Some(d) = &s.log_dir {
            std::fs::create_dir_all(d)?;
        }
        for spec in &f.processes {
            let child = s.spawn(spec)?;
            s.procs.push(Running {
                spec: spec.clone(),
                child: Some(child),
                restarts: 0,
                done: false,
                failed: None,
                started: Instant::now(),
                failures: 0,
                restart_at: None,
            });
            std::thread::sleep(Duration::from_secs_f64(spec.start_delay_s.max(0.0)));
        }
        Ok(s)
    }

    fn spawn(&self, spec: &ProcessSpec) -> Result<Child> {
        let mut c = command(&spec.binary);
        c.args(&spec.args).envs(self.env.iter().map(|(k, v)| (k, v)));
        if let Some(d) = &self.log_dir {
            let log =
                std::fs::OpenOptions::new().create(true).append(true).open(d.join(format!("{}.log", spec.name)))?;
            c.stderr(log.try_clone()?).stdout(log);
        }
        die_with_parent(&mut c);
        c.spawn().with_context(|| format!("starting {} ({})", spec.name, spec.binary))
    }

    /// Reaps exited children and restarts them by policy, a quick failure after an exponential
    /// backoff; returns the names restarted. A process that exits with a configuration error
    /// ([`fastreg_messages::EXIT_CONFIG`]) is not restarted: that is an error of the whole fleet.
    pub fn poll(&mut self) -> Result<Vec<String>> {
        let mut restarted = Vec::new();
        for i in 0..self.procs.len() {
            if let Some(at) = self.procs[i].restart_at
                && Instant::now() >= at
                && !stop_requested()
            {
                let spec = self.procs[i].spec.clone();
                let child = self.spawn(&spec).with_context(|| format!("{} cannot be restarted", spec.name))?;
                let p = &mut self.procs[i];
                (p.child, p.restart_at, p.started) = (Some(child), None, Instant::now());
                p.restarts += 1;
                restarted.push(spec.name);
                continue;
            }
            let status = match self.procs[i].child.as_mut().map(Child::try_wait) {
                Some(Ok(Some(st))) => st,
                _ => continue,
            };
            self.procs[i].child = None;
            let p = &mut self.procs[i];
            if status.code() == Some(i32::from(fastreg_messages::EXIT_CONFIG)) {
                p.failed = Some(status.to_string());
                let log = self
                    .log_dir
                    .as_ref()
                    .map_or(String::new(), |d| format!(": {}", d.join(format!("{}.log", p.spec.name)).display()));
                // the fleet's own exit status says the same, so that its service manager does not restart it
                return Err(fastreg_messages::ConfigError(format!(
                    "{} stopped on a configuration error ({status}); its log says why{log}",
                    p.spec.name
                ))
                .into());
            }
            let again = match p.spec.restart {
                Restart::Always => true,
                Restart::OnFailure => !status.success(),
                Restart::Never => false,
            };
            if again && !stop_requested() {
                p.failures = if p.started.elapsed() >= STABLE { 1 } else { p.failures + 1 };
                let wait = if status.success() { Duration::ZERO } else { backoff(p.failures) };
                eprintln!("fleet: {} exited ({status}); restarting in {:.2} s", p.spec.name, wait.as_secs_f64());
                p.restart_at = Some(Instant::now() + wait);
            } else {
                p.done = status.success();
                if !status.success() {
                    p.failed = Some(status.to_string());
                    eprintln!("fleet: {} exited ({status}); not restarted", p.spec.name);
                }
            }
        }
        Ok(restarted)
    }

    /// The named process's failure, when it exited with one and is not restarted.
    pub fn failed(&self, name: &str) -> Option<&str> {
        self.procs.iter().find(|p| p.spec.name == name).and_then(|p| p.failed.as_deref())
    }

    /// Whether the named process has exited cleanly (and is not restarted).
    pub fn finished(&self, name: &str) -> bool {
        self.procs.iter().any(|p| p.spec.name == name && p.done)
    }

    pub fn pid(&self, name: &str) -> Option<u32> {
        self.procs.iter().find(|p| p.spec.name == name).and_then(|p| p.child.as_ref().map(Child::id))
    }

    pub fn restarts(&self) -> Vec<(String, u32)> {
        self.procs.iter().map(|p| (p.spec.name.clone(), p.restarts)).collect()
    }

    /// SIGTERM to every running process, SIGKILL after `grace`; every child is reaped.
    pub fn stop(&mut self, grace: Duration) {
        for p in &self.procs {
            if let Some(c) = &p.child {
                // SAFETY: kill(2) on our own child's pid.
                unsafe {
                    libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
                }
            }
        }
        let t = Instant::now();
        while t.elapsed() < grace
            && self.procs.iter_mut().any(|p| p.child.as_mut().is_some_and(|c| matches!(c.try_wait(), Ok(None))))
        {
            std::thread::sleep(Duration::from_millis(20));
        }
        for p in &mut self.procs {
            if let Some(mut c) = p.child.take() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(2));
    }
}

/// `fastreg fleet up FILE`: runs until Ctrl-C (or until every process has finished).
pub fn up(file: &Path, log_dir: Option<&Path>, record: Option<&Path>) -> Result<()> {
    let mut f = FleetFile::load(file).map_err(|e| fastreg_messages::ConfigError(format!("{e:#}")))?;
    if let Some(out) = record {
        let out = std::path::absolute(out).with_context(|| format!("--record {}", out.display()))?;
        f.processes.insert(0, recorder_spec(&out, ego_of(&f)));
    }
    catch_signals();
    let mut sup = Supervisor::start(&f, log_dir)?;
    eprintln!("fleet: {} processes up (prefix {}); Ctrl-C stops them", f.processes.len(), f.prefix);
    let mut outcome = Ok(());
    while !stop_requested() {
        if let Err(e) = sup.poll() {
            outcome = Err(e);
            break;
        }
        // the fleet is done when its processes are (the recorder then writes its summary and stops)
        if f.processes
            .iter()
            .filter(|p| p.binary != "fastreg-recorder")
            .all(|p| sup.finished(&p.name) || sup.failed(&p.name).is_some())
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    sup.stop(Duration::from_secs(3));
    let failed: Vec<String> =
        f.processes.iter().filter_map(|p| sup.failed(&p.name).map(|s| format!("{} ({s})", p.name))).collect();
    if outcome.is_ok() && !failed.is_empty() {
        outcome = Err(anyhow::anyhow!("not restarted after a failure: {}", failed.join(", ")));
    }
    for (name, n) in sup.restarts() {
        if n > 0 {
            eprintln!("fleet: {name} was restarted {n} times");
        }
    }
    drop(sup);
    // what killed processes left, then the deployment's last files, once no process of it is left
    if let Ok(c) = fastreg_messages::ipc::observe(&f.prefix) {
        fastreg_messages::ipc::tidy(&c, &f.prefix);
    }
    outcome
}

/// The recorder process of `--record OUT` (started first, so that it sees the first messages).
pub fn recorder_spec(out: &Path, ego: u32) -> ProcessSpec {
    ProcessSpec {
        name: "recorder".into(),
        binary: "fastreg-recorder".into(),
        args: vec!["--out".into(), out.display().to_string(), "--ego".into(), ego.to_string()],
        restart: Restart::Never,
        start_delay_s: 0.3,
    }
}

/// The ego agent of a fleet description: the fusion process's `--ego` (0 when not given).
fn ego_of(f: &FleetFile) -> u32 {
    f.processes
        .iter()
        .filter(|p| p.binary == "fastreg-fusion")
        .find_map(|p| p.args.iter().skip_while(|a| *a != "--ego").nth(1).and_then(|e| e.parse().ok()))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::{FleetFile, MAX_BACKOFF, backoff};
    use std::path::Path;
    use std::time::Duration;

    /// Quick failures wait 0.25, 0.5, 1, … s, never more than the cap.
    #[test]
    fn restart_backoff_doubles_up_to_its_cap() {
        assert_eq!(backoff(0), Duration::ZERO);
        assert_eq!(backoff(1), Duration::from_millis(250));
        assert_eq!(backoff(2), Duration::from_millis(500));
        assert_eq!(backoff(4), Duration::from_secs(2));
        assert_eq!(backoff(8), MAX_BACKOFF);
        assert_eq!(backoff(u32::MAX), MAX_BACKOFF);
    }

    fn deploy() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy")
    }

    /// Every fleet description the project ships parses, names known processes, and the two-vehicle
    /// example's links agree with each other: what one vehicle exports, the other maps.
    #[test]
    fn shipped_fleet_files_and_links_are_consistent() {
        let known = [
            "fastreg-ingest",
            "fastreg-encoder",
            "fastreg-matcher",
            "fastreg-fusion",
            "fastreg-link",
            "fastreg-recorder",
        ];
        let d = deploy();
        let mut links = Vec::new();
        for f in
            [d.join("fleet.toml"), d.join("two-vehicles/veh-a/fleet.toml"), d.join("two-vehicles/veh-b/fleet.toml")]
        {
            let fleet = FleetFile::load(&f).unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
            assert!(fleet.weights.as_ref().is_some_and(|w| w.is_file()), "{}: weights", f.display());
            for p in &fleet.processes {
                assert!(known.contains(&p.binary.as_str()), "{}: {}", f.display(), p.binary);
                if p.binary == "fastreg-link" {
                    let cfg = p.args.iter().skip_while(|a| *a != "--config").nth(1).expect("--config");
                    let path = d.join("..").join(cfg);
                    links.push(fastreg_link::config::LinkConfig::load(&path).unwrap_or_else(|e| panic!("{e:#}")));
                }
            }
        }
        assert_eq!(links.len(), 2);
        for (a, b) in [(&links[0], &links[1]), (&links[1], &links[0])] {
            for &agent in &a.export {
                assert!(b.local_agent(&a.vehicle, agent).is_some(), "{} maps {}'s agent {agent}", b.vehicle, a.vehicle);
            }
        }
    }
}
