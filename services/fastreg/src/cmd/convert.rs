//! `fastreg convert`: official (or our) weights validated and written as safetensors with the
//! official state-dict names.

use std::path::Path;

use anyhow::{Context, Result};
use fastreg_network::weights::Weights;

pub fn run(src: &Path, dst: &Path) -> Result<()> {
    super::not_an_input(dst, &[src])?;
    let mut w = Weights::load(src)?;
    w.validate().with_context(|| format!("{} is not a FastReg checkpoint", src.display()))?;
    w.metadata.insert("source".into(), src.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default());
    w.metadata.insert("format".into(), "fastreg official state-dict names".into());
    w.save(dst)?;
    println!("{} tensors, {} trainable parameters → {}", w.tensors.len(), w.trainable_parameters(), dst.display());
    Ok(())
}
