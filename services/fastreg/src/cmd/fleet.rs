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
        let mut f: Self = toml::from_str(&text).with_context(|| format!("{}", path.display()))?;
        if let Some(w) = &f.weights
            && w.is_relative()
        {
            f.weights = Some(path.parent().unwrap_or(Path::new(".")).join(w));
        }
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
        (Some(sub @ ("ingest" | "encoder" | "matcher" | "fusion" | "link")), Some(exe)) => {
            let mut c = Command::new(exe);
            c.arg(sub);
            c
        }
        _ => Command::new(name),
    }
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
}

/// Running processes of one fleet.
pub struct Supervisor {
    procs: Vec<Running>,
    env: Vec<(String, String)>,
    log_dir: Option<PathBuf>,
}

impl Supervisor {
    /// Starts every process in order.
    pub fn start(f: &FleetFile, log_dir: Option<&Path>) -> Result<Self> {
        let mut env = vec![(fastreg_messages::ipc::PREFIX_ENV.to_string(), f.prefix.clone())];
        if let Some(w) = &f.weights {
            env.push(("FASTREG_WEIGHTS".into(), w.display().to_string()));
        }
        let mut s = Self { procs: Vec::new(), env, log_dir: log_dir.map(Path::to_path_buf) };
        if let Some(d) = &s.log_dir {
            std::fs::create_dir_all(d)?;
        }
        for spec in &f.processes {
            let child = s.spawn(spec)?;
            s.procs.push(Running { spec: spec.clone(), child: Some(child), restarts: 0, done: false });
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
        c.spawn().with_context(|| format!("starting {} ({})", spec.name, spec.binary))
    }

    /// Reaps exited children and restarts them by policy; returns the names restarted.
    pub fn poll(&mut self) -> Result<Vec<String>> {
        let mut restarted = Vec::new();
        for i in 0..self.procs.len() {
            let status = match self.procs[i].child.as_mut().map(Child::try_wait) {
                Some(Ok(Some(st))) => st,
                _ => continue,
            };
            self.procs[i].child = None;
            let p = &self.procs[i];
            let again = match p.spec.restart {
                Restart::Always => true,
                Restart::OnFailure => !status.success(),
                Restart::Never => false,
            };
            if again && !stop_requested() {
                eprintln!("fleet: {} exited ({status}); restarting", p.spec.name);
                let child = self.spawn(&p.spec.clone())?;
                let p = &mut self.procs[i];
                p.child = Some(child);
                p.restarts += 1;
                restarted.push(p.spec.name.clone());
            } else {
                self.procs[i].done = status.success();
                if !status.success() {
                    eprintln!("fleet: {} exited ({status}); not restarted", self.procs[i].spec.name);
                }
            }
        }
        Ok(restarted)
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
pub fn up(file: &Path, log_dir: Option<&Path>) -> Result<()> {
    let f = FleetFile::load(file)?;
    catch_signals();
    let mut sup = Supervisor::start(&f, log_dir)?;
    eprintln!("fleet: {} processes up (prefix {}); Ctrl-C stops them", f.processes.len(), f.prefix);
    while !stop_requested() {
        sup.poll()?;
        if f.processes.iter().all(|p| sup.finished(&p.name)) {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    sup.stop(Duration::from_secs(3));
    for (name, n) in sup.restarts() {
        if n > 0 {
            eprintln!("fleet: {name} was restarted {n} times");
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::FleetFile;
    use std::path::Path;

    fn deploy() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy")
    }

    /// Every fleet description the project ships parses, names known processes, and the two-vehicle
    /// example's links agree with each other: what one vehicle exports, the other maps.
    #[test]
    fn shipped_fleet_files_and_links_are_consistent() {
        let known = ["fastreg-ingest", "fastreg-encoder", "fastreg-matcher", "fastreg-fusion", "fastreg-link"];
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
