//! Named weight tensors with the official state-dict names (semantics §7), read from safetensors or a
//! PyTorch `.pth`, checked against the architecture, and written as safetensors.

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use crate::{Error, Result};

#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

/// A dense row-major tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: TensorData,
}

impl Tensor {
    pub fn f32(shape: Vec<usize>, data: Vec<f32>) -> Self {
        Self { shape, data: TensorData::F32(data) }
    }
    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            TensorData::F32(v) => Some(v),
            TensorData::I64(_) => None,
        }
    }
    pub fn as_i64(&self) -> Option<&[i64]> {
        match &self.data {
            TensorData::I64(v) => Some(v),
            TensorData::F32(_) => None,
        }
    }
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// The SA layers' (npoint, radius m, nsample, conv channel list incl. the 3 relative-xyz inputs), semantics §1.
pub const SA_LAYERS: [(usize, f32, usize, &[usize]); 4] = [
    (6000, 1.6, 48, &[4, 16, 32, 64]),
    (2048, 3.2, 32, &[67, 64, 64]),
    (512, 6.4, 32, &[67, 128, 128]),
    (256, 10.0, 16, &[131, 128, 256, 256]),
];
/// The FP layer's channels: `[interp 256 ‖ f3 128] → 256 → 128`.
pub const FP_CHANNELS: [usize; 3] = [384, 256, 128];
/// Feature width D and keypoint count N.
pub const FEATURE_DIM: usize = 128;
pub const KEYPOINTS: usize = 512;

/// Every tensor of the official state dict with its shape, in state-dict order.
pub fn official_shapes() -> Vec<(String, Vec<usize>)> {
    use crate::names::{self, AFFINE, BATCHES_TRACKED, CGCONV_LINEARS, RUNNING, part};
    let mut v = Vec::new();
    for (layer, cin, cout) in names::encoder_layers(SA_LAYERS.iter().map(|l| l.3), &FP_CHANNELS) {
        v.push((names::conv_weight(&layer), vec![cout, cin, 1, 1]));
        let bn = names::conv_bn(&layer);
        v.extend(AFFINE.iter().chain(&RUNNING).map(|p| (part(&bn, p), vec![cout])));
        v.push((part(&bn, BATCHES_TRACKED), vec![]));
    }
    for c in 1..=2 {
        let conv = names::cgconv(c);
        for lin in CGCONV_LINEARS {
            let lin = part(&conv, lin);
            v.push((part(&lin, AFFINE[0]), vec![FEATURE_DIM, 2 * FEATURE_DIM]));
            v.push((part(&lin, AFFINE[1]), vec![FEATURE_DIM]));
        }
        let bn = names::cgconv_bn(&conv);
        v.extend(AFFINE.iter().chain(&RUNNING).map(|p| (part(&bn, p), vec![FEATURE_DIM])));
        v.push((part(&bn, BATCHES_TRACKED), vec![]));
    }
    v
}

/// Freshly initialised weights with the official initialisation (semantics §1-2): conv weights
/// Kaiming-normal (fan-in, gain √2), BN γ = 1, β = 0, running mean 0 and variance 1; CGConv linears
/// U(±1/√fan_in) for weight and bias. Deterministic for a seed.
pub fn init_official(seed: u64) -> Weights {
    let mut rng = fastreg_registration::rng::SplitMix::new(seed);
    let mut w = Weights::default();
    for (name, shape) in official_shapes() {
        let n: usize = shape.iter().product();
        let t = if name.ends_with("num_batches_tracked") {
            Tensor { shape, data: TensorData::I64(vec![0]) }
        } else if name.ends_with("conv.weight") {
            let std = (2.0 / shape[1] as f64).sqrt();
            Tensor::f32(shape, (0..n).map(|_| (rng.normal() * std) as f32).collect())
        } else if name.contains(".lin_") {
            let bound = 1.0 / (2.0 * FEATURE_DIM as f64).sqrt();
            Tensor::f32(shape, (0..n).map(|_| ((rng.unit() * 2.0 - 1.0) * bound) as f32).collect())
        } else if name.ends_with("running_var") || (name.ends_with(".weight") && name.contains("bn")) {
            Tensor::f32(shape, vec![1.0; n])
        } else {
            Tensor::f32(shape, vec![0.0; n])
        };
        w.tensors.insert(name, t);
    }
    w
}

/// A set of named tensors.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Weights {
    pub tensors: BTreeMap<String, Tensor>,
    /// Free-form provenance written into safetensors metadata.
    pub metadata: BTreeMap<String, String>,
}

impl Weights {
    /// Reads `.safetensors` or `.pth` (by extension; other names are tried as safetensors, then .pth).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or_default();
        if ext == "pth" || ext == "pt" {
            let tensors = crate::pth::read_pth(path)?.into_iter().collect();
            return Ok(Self { tensors, metadata: BTreeMap::new() });
        }
        let bytes = std::fs::read(path).map_err(|e| Error::Io { path: path.into(), source: e })?;
        Self::from_safetensors(&bytes).map_err(|e| match e {
            Error::File { what, .. } => Error::file(path, what),
            other => other,
        })
    }

    pub fn from_safetensors(bytes: &[u8]) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| Error::file("<safetensors>", format!("not a valid safetensors file: {e}")))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.iter() {
            let shape = view.shape().to_vec();
            let b = view.data();
            let data = match view.dtype() {
                Dtype::F32 => {
                    TensorData::F32(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
                }
                Dtype::F16 => TensorData::F32(
                    b.chunks_exact(2).map(|c| crate::pth::f16_to_f32(u16::from_le_bytes([c[0], c[1]]))).collect(),
                ),
                Dtype::U8 => TensorData::I64(b.iter().map(|&x| i64::from(x)).collect()),
                Dtype::I64 => TensorData::I64(
                    b.chunks_exact(8).map(|c| i64::from_le_bytes(std::array::from_fn(|i| c[i]))).collect(),
                ),
                other => return Err(Error::tensor(name, format!("unsupported dtype {other:?}"))),
            };
            tensors.insert(name.to_string(), Tensor { shape, data });
        }
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| Error::file("<safetensors>", e.to_string()))?;
        let metadata = meta.metadata().clone().unwrap_or_default().into_iter().collect();
        Ok(Self { tensors, metadata })
    }

    /// The safetensors bytes, written in one pass with `safetensors::serialize`'s layout (the data of
    /// 8-byte dtypes first, then by name) and a header of sorted keys, so that the same weights and
    /// metadata always give the same bytes (`serialize` takes the metadata as a `HashMap`, whose order
    /// changes from run to run).
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let mut order: Vec<(&String, &Tensor)> = self.tensors.iter().collect();
        // stable: names stay sorted within each dtype
        order.sort_by_key(|(_, t)| matches!(t.data, TensorData::F32(_)));
        let mut header: BTreeMap<String, serde_json::Value> = BTreeMap::new();
        if !self.metadata.is_empty() {
            header.insert("__metadata__".into(), serde_json::json!(self.metadata));
        }
        let mut offset = 0usize;
        for (name, t) in &order {
            let (len, dtype, size) = match &t.data {
                TensorData::F32(v) => (v.len(), "F32", 4),
                TensorData::I64(v) => (v.len(), "I64", 8),
            };
            if t.shape.iter().product::<usize>() != len {
                return Err(Error::tensor(*name, format!("shape {:?} does not hold its {len} elements", t.shape)));
            }
            let bytes = len * size;
            let entry = serde_json::json!({"data_offsets": [offset, offset + bytes], "dtype": dtype, "shape": t.shape});
            header.insert((*name).clone(), entry);
            offset += bytes;
        }
        let mut json = serde_json::to_vec(&header).map_err(|e| Error::tensor("<header>", e.to_string()))?;
        // the format aligns the data to 8 bytes with trailing spaces in the header
        json.resize(json.len().div_ceil(8) * 8, b' ');
        let mut out = Vec::with_capacity(8 + json.len() + offset);
        out.extend((json.len() as u64).to_le_bytes());
        out.extend(json);
        for (_, t) in &order {
            match &t.data {
                TensorData::F32(v) => v.iter().for_each(|x| out.extend(x.to_le_bytes())),
                TensorData::I64(v) => v.iter().for_each(|x| out.extend(x.to_le_bytes())),
            }
        }
        Ok(out)
    }

    /// Writes beside `path` and renames, so that a reader (a watcher, a second process) never sees a
    /// half-written file.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = self.to_safetensors()?;
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".part");
        let tmp = std::path::PathBuf::from(tmp);
        std::fs::write(&tmp, bytes).map_err(|e| Error::Io { path: tmp.clone(), source: e })?;
        std::fs::rename(&tmp, path).map_err(|e| Error::Io { path: path.into(), source: e })
    }

    /// A float tensor of exactly `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        let t = self.tensors.get(name).ok_or_else(|| Error::tensor(name, "missing"))?;
        if t.shape != shape {
            return Err(Error::tensor(name, format!("has shape {:?}, expected {shape:?}", t.shape)));
        }
        match &t.data {
            TensorData::F32(v) => {
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return Err(Error::tensor(name, format!("element {i} is not finite")));
                }
                Ok(v)
            }
            TensorData::I64(_) => Err(Error::tensor(name, "is an integer tensor, expected float")),
        }
    }

    /// Checks that every official float tensor is present with its shape.
    pub fn validate(&self) -> Result<()> {
        for (name, shape) in official_shapes() {
            if name.ends_with("num_batches_tracked") {
                continue;
            }
            self.get(&name, &shape)?;
        }
        Ok(())
    }

    /// The element-wise mean of several weight sets (stochastic weight averaging, Izmailov et al. 2018):
    /// float tensors, BatchNorm running statistics included, are averaged; integer tensors
    /// (`num_batches_tracked`) take the largest. Every set must have the same tensor names and shapes;
    /// the metadata is the last set's.
    pub fn average(sets: &[Weights]) -> Result<Weights> {
        let (first, rest) = sets.split_first().ok_or_else(|| Error::Input("average: no weights given".into()))?;
        let mut sum = first.tensors.clone();
        for (k, w) in rest.iter().enumerate() {
            let which = format!("weight set {}", k + 2);
            if w.tensors.len() != sum.len() {
                return Err(Error::Input(format!(
                    "average: {which} has {} tensors, the first has {}",
                    w.tensors.len(),
                    sum.len()
                )));
            }
            for (name, acc) in &mut sum {
                let t = w.tensors.get(name).ok_or_else(|| Error::tensor(name, format!("missing in {which}")))?;
                if t.shape != acc.shape {
                    return Err(Error::tensor(
                        name,
                        format!("has shape {:?} in {which}, {:?} in the first", t.shape, acc.shape),
                    ));
                }
                match (&mut acc.data, &t.data) {
                    (TensorData::F32(a), TensorData::F32(b)) => a.iter_mut().zip(b).for_each(|(x, y)| *x += y),
                    (TensorData::I64(a), TensorData::I64(b)) => {
                        a.iter_mut().zip(b).for_each(|(x, y)| *x = (*x).max(*y))
                    }
                    _ => return Err(Error::tensor(name, format!("has a different dtype in {which}"))),
                }
            }
        }
        let n = sets.len() as f32;
        for (name, t) in &mut sum {
            if let TensorData::F32(v) = &mut t.data {
                v.iter_mut().for_each(|x| *x /= n);
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return Err(Error::tensor(name, format!("element {i} of the average is not finite")));
                }
            }
        }
        let metadata = sets.last().map(|w| w.metadata.clone()).unwrap_or_default();
        Ok(Weights { tensors: sum, metadata })
    }

    /// Trainable parameters (conv and linear weights and biases, BN affine), semantics §8: 417 248.
    pub fn trainable_parameters(&self) -> usize {
        self.tensors
            .iter()
            .filter(|(n, _)| !n.contains("running_") && !n.ends_with("num_batches_tracked"))
            .map(|(_, t)| t.numel())
            .sum()
    }
}

/// The shipped model's file name.
pub const SHIPPED: &str = "fastreg-sim.safetensors";

/// The shipped model of an install or a build, found from the executable's place: `ROOT/models/`
/// (a checkout) or `ROOT/share/fastreg/` (an install, as `deploy/systemd` lays it out) for an
/// executable at `ROOT/bin/x`, `ROOT/target/release/x` or `ROOT/target/<triple>/release/x` (the
/// first of its 4 nearest ancestors that has one).
pub fn shipped_beside(exe: &Path) -> Option<std::path::PathBuf> {
    exe.ancestors()
        .skip(1)
        .take(4)
        .flat_map(|root| [root.join("models").join(SHIPPED), root.join("share/fastreg").join(SHIPPED)])
        .find(|p| p.is_file())
}

/// The weights a tool uses: the given path, else `FASTREG_WEIGHTS`, else the shipped model beside
/// the running executable ([`shipped_beside`]).
pub fn resolve(flag: Option<&Path>) -> Result<std::path::PathBuf> {
    if let Some(p) = flag {
        return Ok(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os("FASTREG_WEIGHTS") {
        return Ok(p.into());
    }
    if let Some(p) = std::env::current_exe().ok().and_then(|e| shipped_beside(&e)) {
        return Ok(p);
    }
    Err(Error::Input(format!(
        "no weights: pass --weights FILE (.safetensors or .pth), set FASTREG_WEIGHTS, or install {SHIPPED} as ROOT/share/fastreg/{SHIPPED} beside ROOT/bin"
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(scale: f32, tracked: i64) -> Weights {
        let mut w = init_official(3);
        for t in w.tensors.values_mut() {
            match &mut t.data {
                TensorData::F32(v) => v.iter_mut().for_each(|x| *x = *x * scale + scale),
                TensorData::I64(v) => v.iter_mut().for_each(|x| *x = tracked),
            }
        }
        w.metadata.insert("fastreg.batches".into(), tracked.to_string());
        w
    }

    #[test]
    fn average_is_the_element_wise_mean() -> Result<()> {
        let (a, b, c) = (set(1.0, 10), set(2.0, 30), set(6.0, 20));
        let m = Weights::average(&[a.clone(), b.clone(), c.clone()])?;
        m.validate()?;
        assert_eq!(m.metadata.get("fastreg.batches").map(String::as_str), Some("20"));
        for (name, t) in &m.tensors {
            match &t.data {
                TensorData::F32(v) => {
                    let (x, y, z) = (a.tensors[name].as_f32(), b.tensors[name].as_f32(), c.tensors[name].as_f32());
                    let (Some(x), Some(y), Some(z)) = (x, y, z) else { panic!("{name}: not float in an input") };
                    for i in 0..v.len() {
                        let want = (x[i] + y[i] + z[i]) / 3.0;
                        assert!((v[i] - want).abs() <= 1e-6 * want.abs().max(1.0), "{name}[{i}]: {} vs {want}", v[i]);
                    }
                }
                TensorData::I64(v) => assert!(v.iter().all(|&k| k == 30), "{name}: {v:?}"),
            }
        }
        // one set averages to itself
        assert_eq!(Weights::average(std::slice::from_ref(&a))?.tensors, a.tensors);
        Ok(())
    }

    #[test]
    fn the_same_weights_give_the_same_bytes() -> Result<()> {
        let mut w = set(1.0, 5);
        for k in 0..12 {
            w.metadata.insert(format!("fastreg.key{k}"), format!("value {k}"));
        }
        let first = w.to_safetensors()?;
        // each serialisation hashes the metadata with a fresh random state
        for _ in 0..8 {
            assert!(w.to_safetensors()? == first, "metadata order changed between two writes");
        }
        let n = u64::from_le_bytes(first[..8].try_into().map_err(|_| Error::tensor("<header>", "short"))?) as usize;
        assert_eq!(n % 8, 0);
        let header = String::from_utf8_lossy(&first[8..8 + n]);
        // in the header, the keys appear in their sorted order (BTreeMap order)
        let at: Vec<usize> = w.metadata.keys().filter_map(|k| header.find(&format!("\"{k}\""))).collect();
        assert_eq!(at.len(), w.metadata.len());
        assert!(at.windows(2).all(|p| p[0] < p[1]), "{header}");
        let back = Weights::from_safetensors(&first)?;
        assert_eq!((back.tensors, back.metadata), (w.tensors, w.metadata));
        Ok(())
    }

    /// A safetensors file's parsed header and its data bytes.
    fn split(f: &[u8]) -> Result<(serde_json::Value, Vec<u8>)> {
        let n = u64::from_le_bytes(f[..8].try_into().map_err(|_| Error::tensor("<header>", "short"))?) as usize;
        let h = serde_json::from_slice(&f[8..8 + n]).map_err(|e| Error::tensor("<header>", e.to_string()))?;
        Ok((h, f[8 + n..].to_vec()))
    }

    #[test]
    fn the_layout_is_safetensors_serialize_s() -> Result<()> {
        // integer and float tensors, and a float tensor of odd length before an 8-byte one
        let mut w = set(1.5, 3);
        w.tensors.insert("a.odd".into(), Tensor::f32(vec![3], vec![1.0, 2.0, 3.0]));
        w.tensors.insert("z.int".into(), Tensor { shape: vec![2], data: TensorData::I64(vec![-4, 9]) });
        let ours = w.to_safetensors()?;
        let raw: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = w
            .tensors
            .iter()
            .map(|(n, t)| match &t.data {
                TensorData::F32(v) => {
                    (n.clone(), Dtype::F32, t.shape.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
                TensorData::I64(v) => {
                    (n.clone(), Dtype::I64, t.shape.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
            })
            .collect();
        let views = raw
            .iter()
            .map(|(n, d, s, b)| safetensors::tensor::TensorView::new(*d, s.clone(), b).map(|v| (n.clone(), v)))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| Error::tensor("<all>", e.to_string()))?;
        let meta: std::collections::HashMap<String, String> = w.metadata.clone().into_iter().collect();
        let theirs = safetensors::serialize(views, Some(meta)).map_err(|e| Error::tensor("<all>", e.to_string()))?;
        let ((h1, d1), (h2, d2)) = (split(&ours)?, split(&theirs)?);
        assert_eq!(h1, h2, "the same header entries");
        assert!(d1 == d2, "the same data bytes in the same order");
        SafeTensors::deserialize(&ours).map_err(|e| Error::tensor("<all>", e.to_string()))?;
        // a shape that does not hold the data is refused, by name
        w.tensors.insert("bad".into(), Tensor::f32(vec![2, 2], vec![0.0; 3]));
        let e = w.to_safetensors().err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("bad") && e.contains("[2, 2]"), "{e}");
        Ok(())
    }

    /// The shipped file was written by `safetensors::serialize` before headers were sorted: read
    /// and written again, its header entries and its data bytes are the same.
    #[test]
    fn the_shipped_weights_are_rewritten_to_the_same_layout() -> Result<()> {
        let path = fastreg_testkit::shipped_weights();
        let bytes = std::fs::read(&path).map_err(|e| Error::Io { path: path.clone(), source: e })?;
        let again = Weights::from_safetensors(&bytes)?.to_safetensors()?;
        let ((h1, d1), (h2, d2)) = (split(&again)?, split(&bytes)?);
        assert_eq!(h1, h2);
        assert!(d1 == d2, "the same data bytes in the same order");
        Ok(())
    }

    #[test]
    fn the_shipped_model_is_found_beside_an_install_or_a_build() {
        let root = std::env::temp_dir().join(format!("fastreg-shipped-{}", std::process::id()));
        let models = root.join("models");
        std::fs::create_dir_all(&models).expect("models");
        std::fs::write(models.join(SHIPPED), b"x").expect("model");
        for exe in ["bin/fastreg", "target/release/fastreg", "target/aarch64-unknown-linux-gnu/release/fastreg"] {
            assert_eq!(shipped_beside(&root.join(exe)), Some(models.join(SHIPPED)), "{exe}");
        }
        assert_eq!(shipped_beside(&root.join("a/b/c/d/e/fastreg")), None, "too far from the root");
        let share = root.join("usr/share/fastreg");
        std::fs::create_dir_all(&share).expect("share");
        std::fs::write(share.join(SHIPPED), b"x").expect("installed model");
        assert_eq!(shipped_beside(&root.join("usr/bin/fastreg-encoder")), Some(share.join(SHIPPED)), "an install");
        std::fs::remove_dir_all(&root).expect("remove");
    }

    #[test]
    fn save_replaces_the_file_and_leaves_no_partial_one() -> Result<()> {
        let dir = std::env::temp_dir().join(format!("fastreg-weights-save-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| Error::Io { path: dir.clone(), source: e })?;
        let path = dir.join("w.safetensors");
        set(1.0, 5).save(&path)?;
        let w = set(2.0, 7);
        w.save(&path)?;
        let back = Weights::load(&path)?;
        assert_eq!((back.tensors, back.metadata), (w.tensors, w.metadata));
        let names: Vec<_> = std::fs::read_dir(&dir)
            .map_err(|e| Error::Io { path: dir.clone(), source: e })?
            .filter_map(|e| e.ok().map(|e| e.file_name()))
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("w.safetensors")]);
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    #[test]
    fn attention_mode_comes_from_the_metadata() -> Result<()> {
        use crate::model::AttentionMode;
        let mut w = set(1.0, 1);
        assert_eq!(AttentionMode::of_weights(&w)?, AttentionMode::OneWay);
        w.metadata.insert("fastreg.attention".into(), "symmetric".into());
        assert_eq!(AttentionMode::of_weights(&w)?, AttentionMode::Symmetric);
        w.metadata.insert("fastreg.attention".into(), "two-way".into());
        let e = AttentionMode::of_weights(&w).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("fastreg.attention") && e.contains("two-way"), "{e}");
        Ok(())
    }

    #[test]
    fn average_names_what_does_not_match() {
        assert!(Weights::average(&[]).is_err());
        let a = set(1.0, 1);
        let mut b = set(1.0, 1);
        let name = "enc.sa1.mlps.0.layer0.conv.weight";
        if let Some(t) = b.tensors.get_mut(name) {
            t.shape = vec![1, t.numel()];
        }
        let e = Weights::average(&[a.clone(), b]).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains(name) && e.contains("weight set 2"), "{e}");
        let mut c = set(1.0, 1);
        c.tensors.remove(name);
        let e = Weights::average(&[a.clone(), c]).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("tensors"), "{e}");
        let mut d = set(1.0, 1);
        if let Some(TensorData::F32(v)) = d.tensors.get_mut(name).map(|t| &mut t.data) {
            v[0] = f32::NAN;
        }
        let e = Weights::average(&[a, d]).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains(name) && e.contains("not finite"), "{e}");
    }
}
