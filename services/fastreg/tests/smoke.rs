//! The binary starts and documents its verbs (also makes `cargo test` build it for `tests/`).

#[test]
fn help_lists_the_verbs() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fastreg")).arg("--help").output().expect("spawn fastreg");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for verb in ["info", "icp", "convert", "register", "features", "bench", "simulate", "dataset-stats"] {
        assert!(text.contains(verb), "--help does not mention `{verb}`:\n{text}");
    }
}
