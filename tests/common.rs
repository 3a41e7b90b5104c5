//! Helpers shared by the cross-process tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

/// A binary of the workspace, next to this test executable's folder (`target/<profile>/`).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target/<profile> folder");
    let p = dir.join(name);
    assert!(p.is_file(), "{} is not built: run `cargo test --workspace` (or `cargo build -p {name}`)", p.display());
    p
}

pub fn run(name: &str, args: &[&str]) -> Output {
    Command::new(bin(name)).args(args).output().expect("spawn")
}

/// The reference folder (`FASTREG_REFERENCE`); `None` (with a note) outside CI when it is not set.
pub fn reference() -> Option<PathBuf> {
    let dir = fastreg_registration::reference_dir();
    if dir.is_none() {
        assert!(std::env::var_os("CI").is_none(), "FASTREG_REFERENCE is not set: CI must point it at ../shared");
        eprintln!("skipped: FASTREG_REFERENCE is not set (point it at the reference folder ../shared)");
    }
    dir
}

pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fastreg-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}
