//! `fastreg register`: one pair through the pipeline, with its errors against a known transform.

use std::path::Path;

use anyhow::Result;
use fastreg_network::pipeline::FastRegConfig;
use fastreg_network::{Centres, FastReg, Network};
use fastreg_registration::metrics::{OVERLAP_GAMMA, is_success, overlap_ratio, rotation_error_deg, translation_error};
use fastreg_registration::{Pose, transform};
use serde_json::json;

use super::{parse_pose, pose_json, weights_path};
use crate::cli::RegisterArgs;

/// The weights at a density (`--keypoints`), with the paper's pipeline settings.
pub fn load(weights: Option<&Path>, density: Centres) -> Result<FastReg> {
    let p = weights_path(weights)?;
    let net = Network::load(&p)?.with_density(density)?;
    Ok(FastReg::new(net, FastRegConfig::default()))
}

pub fn run(a: &RegisterArgs) -> Result<()> {
    let mut fr = load(a.pipeline.weights.as_deref(), a.pipeline.keypoints)?;
    fr.cfg.matching = a.pipeline.matching;
    fr.cfg.ransac.seed = a.seed;
    fr.cfg.ransac.refit = !a.no_refit;
    let gt = a.gt.as_deref().map(parse_pose).transpose()?;
    let src = thin(super::read_cloud(&a.source)?, a.thin_source.as_deref(), "--thin-source")?;
    let tgt = thin(super::read_cloud(&a.target)?, a.thin_target.as_deref(), "--thin-target")?;
    if let Some(out) = &a.record {
        super::not_an_input(out, &[&a.source, &a.target])?;
    }
    let kept = fr.register_keeping_voxels(&src, &tgt, a.icp)?;
    if let Some(out) = &a.record {
        record(out, &kept, gt.as_ref(), fr.cfg.ransac.max_correspondence_distance)?;
        eprintln!("recorded {} (layout {})", out.display(), fastreg_bag::record::layout_path(out).display());
    }
    let (r, vs, vt) = (&kept.result, &kept.source_voxels, &kept.target_voxels);
    let t = &r.times;
    let errs = gt.map(|g| {
        let (te, re) = (translation_error(&r.target_from_source, &g), rotation_error_deg(&r.target_from_source, &g));
        (te, re, is_success(te, re))
    });
    // overlap ratio under the ground truth, on the voxelised clouds (semantics §6)
    let overlap = gt.as_ref().map(|g| overlap_ratio(&vs.xyz(), &vt.xyz(), g, OVERLAP_GAMMA));
    if a.json {
        let v = json!({
            "target_from_source": pose_json(&r.target_from_source),
            "inliers": r.ransac.inliers,
            "fitness": r.ransac.fitness,
            "ransac_iterations": r.ransac.iterations,
            "converged": r.ransac.converged,
            "icp": r.icp.as_ref().map(|i| json!({"fitness": i.fitness, "rmse": i.rmse, "iterations": i.iterations, "converged": i.converged})),
            "ms": {"voxel": t.voxel, "encode": t.encode, "attention": t.attention, "match": t.matching, "ransac": t.ransac, "icp": t.icp, "total": t.total(), "wall": r.wall_ms},
            "te_m": errs.map(|e| e.0),
            "re_deg": errs.map(|e| e.1),
            "success": errs.map(|e| e.2),
            "overlap": overlap,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("target_from_source:\n{}", transform::format(&r.target_from_source));
        println!(
            "inliers {} / {} (fitness {:.3})  RANSAC iterations {}  converged {}",
            r.ransac.inliers,
            r.matches.len(),
            r.ransac.fitness,
            r.ransac.iterations,
            r.ransac.converged
        );
        if let Some(i) = &r.icp {
            println!("ICP fitness {:.3}  rmse {:.3} m  iterations {}", i.fitness, i.rmse, i.iterations);
        }
        println!(
            "ms: voxel {:.1}  encode {:.1}  attention {:.1}  match {:.1}  ransac {:.1}  icp {:.1}  total {:.1}",
            t.voxel,
            t.encode,
            t.attention,
            t.matching,
            t.ransac,
            t.icp,
            t.total()
        );
        if let Some((te, re, ok)) = errs {
            println!(
                "TE {te:.3} m  RE {re:.3}°  {}  (overlap {:.3})",
                if ok { "success" } else { "FAILURE" },
                overlap.unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}

/// `cloud` thinned to `SENSOR:RINGS` (`hdl64e:16`), or as it is.
fn thin(
    cloud: fastreg_registration::PointCloud,
    spec: Option<&str>,
    flag: &str,
) -> Result<fastreg_registration::PointCloud> {
    let Some(spec) = spec else { return Ok(cloud) };
    let (sensor, rings) =
        spec.split_once(':').ok_or_else(|| anyhow::anyhow!("{flag} {spec}: expected SENSOR:RINGS"))?;
    let sensor: fastreg_datasets::sim::lidar::Sensor = sensor.parse().map_err(|e| anyhow::anyhow!("{flag}: {e}"))?;
    let rings: usize = rings.parse().map_err(|_| anyhow::anyhow!("{flag} {spec}: `{rings}` is not a ring count"))?;
    sensor.model().thin_to_rings(&cloud, rings).map_err(|e| anyhow::anyhow!("{flag} {spec}: {e}"))
}

/// The pair as a recording: target = agent 0 = ego, source = agent 1, stamped now.
fn record(out: &Path, kept: &fastreg_network::KeptPair, gt: Option<&Pose>, kappa: f64) -> Result<()> {
    use fastreg_bag::record::agent_frame;
    use fastreg_bag::ros::{Header, PairEstimate};
    let r = &kept.result;
    let t = fastreg_messages::realtime_ns();
    let mut rec = fastreg_bag::Recorder::create(out)?;
    rec.cloud(0, t, &kept.target_voxels)?;
    rec.cloud(1, t, &kept.source_voxels)?;
    rec.keypoints(0, t, &kept.target_keypoints)?;
    rec.keypoints(1, t, &kept.source_keypoints)?;
    let inliers = r.inlier_pairs(&kept.source_keypoints, &kept.target_keypoints, kappa);
    rec.inliers(1, 0, t, &inliers, gt.unwrap_or(&r.target_from_source))?;
    // the calibrated confidence needs the fleet's verification on the clouds; a lone pair has none
    let status = if r.ransac.converged { "registered" } else { "unknown" };
    rec.pair(&PairEstimate {
        header: Header { stamp_ns: t, frame_id: agent_frame(0) },
        frame: 0,
        source_agent: 1,
        target_agent: 0,
        status: status.into(),
        reason: if r.ransac.converged { String::new() } else { "ransac did not converge".into() },
        confidence: f64::NAN,
        inliers: r.ransac.inliers as u32,
        target_from_source: r.target_from_source,
        ground_truth: gt.copied(),
    })?;
    rec.ego(0, t)?;
    rec.transform(t, 1, &r.target_from_source)?;
    if let Some(g) = gt {
        rec.ground_truth(t, &[(0, Pose::identity()), (1, *g)])?;
    }
    rec.finish()?;
    Ok(())
}
