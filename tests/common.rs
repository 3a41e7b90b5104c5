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
    fastreg_registration::reference_or_skip()
}

pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fastreg-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}
