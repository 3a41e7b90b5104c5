use std::path::PathBuf;

use anyhow::{Result, bail};
use fastreg_registration::io;
use serde_json::json;

/// The machine the kernels run on: CPU model, the vector features that matter, the SIMD level in
/// use and how it was chosen (what `fastreg info` prints without files, and `bench` with its table).
pub fn runtime() -> serde_json::Value {
    let sel = fastreg_simd::selection();
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        cpuinfo.lines().find(|l| l.starts_with(name)).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string())
    };
    let model = field("model name").or_else(|| field("CPU part").map(|p| format!("CPU part {p}")));
    let flags = field("flags").or_else(|| field("Features")).unwrap_or_default();
    let wanted = ["avx512f", "avx512dq", "avx512vl", "avx512bw", "avx2", "fma", "asimd", "neon", "sve"];
    let vector: Vec<&str> = flags.split_whitespace().filter(|f| wanted.contains(f)).collect();
    json!({
        "cpu": model,
        "arch": std::env::consts::ARCH,
        "vector_flags": vector,
        "threads": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "simd": {
            "active": sel.active.name(),
            "detected": sel.detected.name(),
            "available": fastreg_simd::available().iter().map(|l| l.name()).collect::<Vec<_>>(),
            "requested": sel.requested,
            "capped": sel.capped(),
        },
    })
}

/// One line for the runtime (the text form).
pub fn runtime_line() -> String {
    let r = runtime();
    let s = &r["simd"];
    let req = match s["requested"].as_str() {
        Some(q) if s["capped"].as_bool() == Some(true) => {
            format!("{}={q}, capped to what the CPU runs", fastreg_simd::ENV)
        }
        Some(q) => format!("{}={q}", fastreg_simd::ENV),
        None => format!("{} unset", fastreg_simd::ENV),
    };
    format!(
        "cpu {} ({}; {}), simd {} (detected {}, {req})",
        r["cpu"].as_str().unwrap_or("unknown"),
        r["arch"].as_str().unwrap_or("?"),
        r["vector_flags"]
            .as_array()
            .map(|f| f.iter().filter_map(|v| v.as_str()).collect::<Vec<_>>().join(" "))
            .unwrap_or_default(),
        s["active"].as_str().unwrap_or("?"),
        s["detected"].as_str().unwrap_or("?"),
    )
}

pub fn run(files: &[PathBuf], as_json: bool) -> Result<()> {
    if files.is_empty() {
        if as_json {
            println!("{}", serde_json::to_string_pretty(&runtime())?);
        } else {
            println!("{}", runtime_line());
        }
        return Ok(());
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
