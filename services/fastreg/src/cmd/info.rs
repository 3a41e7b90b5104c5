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
        let arg = f.to_string_lossy();
        let bag = fastreg_bag::CloudRef::parse(&arg);
        if let Some(Ok(r)) = &bag
            && r.topic.is_none()
            && arg.ends_with(".mcap")
        {
            match fastreg_bag::read::describe(f) {
                Ok(topics) => bag_info(f, &topics, as_json, &mut out),
                Err(e) => report(f, &e.to_string(), as_json, &mut out, &mut failed),
            }
            continue;
        }
        let read = match bag {
            Some(r) => r.map_err(anyhow::Error::msg).and_then(|r| Ok(r.read()?)).map(|(c, i)| {
                let mut fields = vec!["x".to_string(), "y".into(), "z".into()];
                fields.extend(i.intensity_field.clone());
                let shown = Shown {
                    format: "ros2/PointCloud2".into(),
                    points_in_file: i.points_in_message,
                    dropped_non_finite: i.dropped_non_finite,
                    has_intensity: i.intensity_field.is_some(),
                    fields,
                };
                (c, shown)
            }),
            None => io::read(f)
                .map(|(c, i)| {
                    let shown = Shown {
                        format: i.format.to_string(),
                        points_in_file: i.points_in_file,
                        dropped_non_finite: i.dropped_non_finite,
                        has_intensity: i.has_intensity,
                        fields: i.fields,
                    };
                    (c, shown)
                })
                .map_err(anyhow::Error::from),
        };
        match read {
            Ok((cloud, info)) => {
                let b = cloud.bounds();
                if as_json {
                    out.push(json!({
                        "file": f,
                        "format": info.format,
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
            Err(e) => report(f, &e.to_string(), as_json, &mut out, &mut failed),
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

/// A file that could not be read: an error entry (JSON) or line (text), counted.
fn report(f: &std::path::Path, e: &str, as_json: bool, out: &mut Vec<serde_json::Value>, failed: &mut usize) {
    *failed += 1;
    if as_json {
        out.push(json!({"file": f, "error": e}));
    } else {
        eprintln!("fastreg: error: {e}");
    }
}

/// What `info` prints of one cloud (the fields it read, for a bag's message).
struct Shown {
    format: String,
    points_in_file: usize,
    dropped_non_finite: usize,
    has_intensity: bool,
    fields: Vec<String>,
}

/// A bag's topics: type, encoding, messages, span, and each cloud topic's layout.
fn bag_info(
    f: &std::path::Path,
    topics: &[fastreg_bag::read::TopicSummary],
    as_json: bool,
    out: &mut Vec<serde_json::Value>,
) {
    let secs = |t: &fastreg_bag::read::TopicSummary| t.span_ns.map_or(0.0, |(a, b)| (b - a) as f64 * 1e-9);
    if as_json {
        let v: Vec<serde_json::Value> = topics
            .iter()
            .map(|t| {
                json!({
                    "topic": &*t.topic.channel.topic,
                    "type": &*t.topic.channel.schema,
                    "encoding": &*t.topic.channel.message_encoding,
                    "messages": t.topic.messages,
                    "seconds": secs(t),
                    "layout": t.layout,
                })
            })
            .collect();
        out.push(json!({"file": f, "format": "mcap", "topics": v}));
        return;
    }
    println!("{}", f.display());
    println!("  format   mcap, {} topics", topics.len());
    for t in topics {
        let c = &t.topic.channel;
        println!(
            "  {}  {}  {}  {} messages over {:.2} s",
            c.topic,
            c.schema,
            c.message_encoding,
            t.topic.messages,
            secs(t)
        );
        if let Some(l) = &t.layout {
            println!("      {l}");
        }
    }
}
