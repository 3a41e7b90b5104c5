//! Helpers shared by the cross-process tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};
use std::sync::{PoisonError, RwLock, RwLockReadGuard, RwLockWriteGuard};

/// A binary of the workspace, next to this test executable's folder (`target/<profile>/`).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target/<profile> folder");
    let p = dir.join(name);
    assert!(p.is_file(), "{} is not built: run `cargo test --workspace` (or `cargo build -p {name}`)", p.display());
    p
}

/// Fleet tests of one binary run on threads side by side, and a fleet needs the machine's cores to
/// keep its deadlines. A test whose assertions depend on real time (frames paired in time, recovery
/// within seconds) holds [`alone`]; any other test that starts fleet processes holds [`beside`], so
/// that it runs beside the others but never beside a timed one.
static FLEET: RwLock<()> = RwLock::new(());

/// Runs this test with no other fleet test of the binary beside it.
pub fn alone() -> RwLockWriteGuard<'static, ()> {
    // a failed test poisons the lock; the next one still runs
    FLEET.write().unwrap_or_else(PoisonError::into_inner)
}

/// Runs this test beside other untimed fleet tests, never beside a timed one.
pub fn beside() -> RwLockReadGuard<'static, ()> {
    FLEET.read().unwrap_or_else(PoisonError::into_inner)
}

pub fn run(name: &str, args: &[&str]) -> Output {
    Command::new(bin(name)).args(args).output().expect("spawn")
}

/// The reference folder (`FASTREG_REFERENCE`); `None` (with a note) outside CI when it is not set.
pub fn reference() -> Option<PathBuf> {
    fastreg_testkit::reference_or_skip()
}

pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fastreg-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// Removes what the deployments of these prefixes leave in `/dev/shm` when dropped, also when the
/// test fails: declare it before the test's iceoryx2 ports so that it drops after them.
pub struct Leftovers(pub Vec<String>);

impl Drop for Leftovers {
    fn drop(&mut self) {
        for p in &self.0 {
            fastreg_messages::ipc::remove_leftovers(p);
            // the prefixes are the test's own (pid-unique): also drop what a kill -9'd process left
            if let Ok(dir) = std::fs::read_dir("/dev/shm") {
                for e in dir.flatten() {
                    if e.file_name().to_string_lossy().starts_with(p.as_str()) {
                        let _ = std::fs::remove_file(e.path());
                    }
                }
            }
        }
    }
}

/// The pids of `parent`'s children whose command line holds `word`.
pub fn children_named(parent: u32, word: &str) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
        // pid (comm) state ppid …: the fields after the last ')'
        let ppid =
            stat.rsplit_once(')').and_then(|(_, r)| r.split_whitespace().nth(1)).and_then(|p| p.parse::<u32>().ok());
        let cmd = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        if ppid == Some(parent) && String::from_utf8_lossy(&cmd).split('\0').any(|a| a == word) {
            out.push(pid);
        }
    }
    out
}

/// Files of the deployment `prefix` in `/dev/shm` and `/tmp/iceoryx2`.
pub fn deployment_files(prefix: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut walk = vec![PathBuf::from("/dev/shm"), PathBuf::from("/tmp/iceoryx2")];
    while let Some(d) = walk.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                walk.push(e.path());
            } else if name.starts_with(prefix) {
                out.push(e.path().display().to_string());
            }
        }
    }
    out
}

/// `fastreg fleet up FILE --logs LOGS [EXTRA…]` with the deployment's `token`, so that the test's
/// own nodes (opened with `ipc::deployment(prefix, Some(token))`) join the fleet before it starts.
pub fn fleet_up(
    file: &std::path::Path,
    logs: &std::path::Path,
    token: &str,
    extra: &[&std::ffi::OsStr],
) -> std::process::Child {
    Command::new(bin("fastreg"))
        .env(fastreg_messages::ipc::TOKEN_ENV, token)
        .args(["fleet", "up"])
        .arg(file)
        .arg("--logs")
        .arg(logs)
        .args(extra)
        .spawn()
        .expect("fleet up")
}

/// A fleet description for a test: the prefix, the weights, then processes in start order.
#[derive(Debug)]
pub struct FleetToml(String);

impl FleetToml {
    pub fn new(prefix: &str, weights: &std::path::Path) -> Self {
        Self(format!("prefix = {prefix:?}\nweights = {:?}\n", weights.display().to_string()))
    }

    /// A process `name` running `binary` with `args`.
    pub fn process(mut self, name: &str, binary: &str, args: &[&str]) -> Self {
        let args: Vec<String> = args.iter().map(|a| format!("{a:?}")).collect();
        self.0 += &format!("\n[[process]]\nname = {name:?}\nbinary = {binary:?}\nargs = [{}]\n", args.join(", "));
        self
    }

    /// The last process's `start_delay_s`.
    pub fn delay(mut self, s: f64) -> Self {
        self.0 += &format!("start_delay_s = {s:?}\n");
        self
    }

    /// The last process's restart policy (`never`, `always`, `on-failure`).
    pub fn restart(mut self, policy: &str) -> Self {
        self.0 += &format!("restart = {policy:?}\n");
        self
    }

    /// Writes the description to `path`.
    pub fn write(&self, path: &std::path::Path) {
        std::fs::write(path, &self.0).expect("fleet file");
    }
}
