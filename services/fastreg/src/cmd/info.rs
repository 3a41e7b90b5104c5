use std::path::PathBuf;

use anyhow::{Result, bail};
use fastreg_registration::io;
use serde_json::json;

pub fn run(files: &[PathBuf], as_json: bool) -> Result<()> {
    if files.is_empty() {
        bail!("no files given");
    }
    let mut out = Vec::new();
    let mut failed = 0;
    for f in files {
        match io::read(f) {
            Ok((cloud, info)) => {
                let b = cloud.bounds();
                if as_json {
                    out.push(json!({
                        "file": f,
                        "format": info.format.to_string(),
                        "points": cloud.len(),
                        "points_in_file": info.points_in_file,
                        "dropped_non_finite": info.dropped_non_finite,
                        "has_intensity": info.has_intensity,
                        "fields": info.fields,
                        "bounds": b.map(|b| json!({"min": b.min, "max": b.max})),
                    }));
                } else {
                    println!("{}", f.display());
                    println!("  format   {}", info.format);
                    println!(
                        "  points   {} ({} in file, {} non-finite dropped)",
                        cloud.len(),
                        info.points_in_file,
                        info.dropped_non_finite
                    );
                    println!("  fields   {}", info.fields.join(" "));
                    if let Some(b) = b {
                        println!("  min      {:>10.3} {:>10.3} {:>10.3}", b.min[0], b.min[1], b.min[2]);
                        println!("  max      {:>10.3} {:>10.3} {:>10.3}", b.max[0], b.max[1], b.max[2]);
                    }
                }
            }
            Err(e) => {
                failed += 1;
                if as_json {
                    out.push(json!({"file": f, "error": e.to_string()}));
                } else {
                    eprintln!("fastreg: error: {e}");
                }
            }
        }
    }
    if as_json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    if failed > 0 {
        bail!("{failed} of {} files could not be read", files.len());
    }
    Ok(())
}
