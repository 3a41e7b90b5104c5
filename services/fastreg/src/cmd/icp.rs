use std::time::Instant;

use anyhow::{Context, Result};
use fastreg_registration::icp::{IcpConfig, IcpMethod, icp};
use fastreg_registration::metrics::{rotation_error_deg, translation_error};
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{KdIndex, Pose, transform};
use serde_json::json;

use super::{parse_pose, pose_json};
use crate::cli::{IcpArgs, IcpMethodArg};

pub fn run(a: &IcpArgs) -> Result<()> {
    let init = a.init.as_deref().map(parse_pose).transpose()?.unwrap_or_else(Pose::identity);
    let gt = a.gt.as_deref().map(parse_pose).transpose()?;
    let src = super::read_cloud(&a.source)?;
    let tgt = super::read_cloud(&a.target)?;
    // within the search's range before anything else (voxel keys of 1e30 are meaningless)
    src.check_registrable(1).with_context(|| format!("source {}", a.source.display()))?;
    tgt.check_registrable(1).with_context(|| format!("target {}", a.target.display()))?;
    let t0 = Instant::now();
    let (src, tgt) =
        if a.voxel > 0.0 { (voxel_downsample(&src, a.voxel)?, voxel_downsample(&tgt, a.voxel)?) } else { (src, tgt) };
    let voxel_ms = t0.elapsed().as_secs_f64() * 1e3;
    // ICP needs a handful of points that span more than a line, within the search's range
    src.check_registrable(10).with_context(|| format!("source {}", a.source.display()))?;
    tgt.check_registrable(10).with_context(|| format!("target {}", a.target.display()))?;
    let cfg = IcpConfig {
        method: match a.method {
            IcpMethodArg::PointToPoint => IcpMethod::PointToPoint,
            IcpMethodArg::PointToPlane => IcpMethod::PointToPlane,
        },
        max_correspondence_distance: a.max_distance,
        max_iterations: a.max_iterations,
        relative_fitness: a.relative_fitness,
        relative_rmse: a.relative_rmse,
        ..Default::default()
    };
    let t1 = Instant::now();
    let index = KdIndex::new(&tgt.xyz());
    let r = icp(&src.xyz(), &index, &init, &cfg)?;
    let icp_ms = t1.elapsed().as_secs_f64() * 1e3;
    let errs =
        gt.map(|g| (translation_error(&r.target_from_source, &g), rotation_error_deg(&r.target_from_source, &g)));
    if a.json {
        let info: Vec<Vec<f64>> = (0..6).map(|i| (0..6).map(|j| r.information[(i, j)]).collect()).collect();
        let v = json!({
            "target_from_source": pose_json(&r.target_from_source),
            "fitness": r.fitness,
            "rmse": r.rmse,
            "correspondences": r.correspondences,
            "iterations": r.iterations,
            "converged": r.converged,
            "information": info,
            "source_points": src.len(),
            "target_points": tgt.len(),
            "ms": {"voxel": voxel_ms, "icp": icp_ms},
            "te_m": errs.map(|e| e.0),
            "re_deg": errs.map(|e| e.1),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("target_from_source:\n{}", transform::format(&r.target_from_source));
        println!(
            "fitness {:.4}  rmse {:.4} m  correspondences {}  iterations {}  converged {}",
            r.fitness, r.rmse, r.correspondences, r.iterations, r.converged
        );
        println!("voxel {voxel_ms:.1} ms  icp {icp_ms:.1} ms  ({} → {} points)", src.len(), tgt.len());
        if let Some((te, re)) = errs {
            println!("TE {te:.4} m  RE {re:.4}°");
        }
    }
    Ok(())
}
