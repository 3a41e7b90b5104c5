//! `fastreg features`: one cloud's keypoints and self-attended features, written as safetensors.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use fastreg_network::Centres;
use fastreg_network::weights::{Tensor, Weights};

use super::register::load;
use super::weights_path;

pub fn run(cloud: &Path, weights: Option<&Path>, keypoints: Centres, out: &Path) -> Result<()> {
    super::not_an_input(out, &[cloud, &weights_path(weights)?])?;
    let fr = load(weights, keypoints)?;
    let c = super::read_cloud(cloud)?;
    let v = fr.prepare(&c)?;
    let e = fr.encode(&v)?;
    let mut w = Weights::default();
    w.tensors.insert(
        "keypoints".into(),
        Tensor::f32(vec![e.keypoints.len(), 3], e.keypoints.iter().flatten().copied().collect()),
    );
    w.tensors.insert(
        "features".into(),
        Tensor::f32(vec![e.keypoints.len(), e.features.len() / e.keypoints.len().max(1)], e.features.clone()),
    );
    w.metadata = BTreeMap::from([
        ("cloud".to_string(), cloud.display().to_string()),
        ("voxelised_points".to_string(), v.len().to_string()),
        ("stage".to_string(), "encoder + self attention (not normalised)".to_string()),
    ]);
    w.save(out)?;
    println!(
        "{}: {} voxels → {} keypoints × {} features in {:.1} + {:.1} ms → {}",
        cloud.display(),
        v.len(),
        e.keypoints.len(),
        e.features.len() / e.keypoints.len().max(1),
        e.encode_ms,
        e.self_attention_ms,
        out.display()
    );
    Ok(())
}
