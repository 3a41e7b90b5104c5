//! The network's parameters in inference form: every conv + eval-mode BN folded into one affine map,
//! `W' = W·γ/√(σ² + ε)`, `b' = β − μ·γ/√(σ² + ε)` (computed in f64), ε = 1e-5 (semantics §1).

use crate::names;
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::aligned::AlignedF32;
use crate::weights::{FEATURE_DIM, FP_CHANNELS, SA_LAYERS, Weights};

pub const BN_EPS: f64 = 1e-5;

/// `y = W x + b` with `W` `[out×in]` row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    pub inp: usize,
    pub out: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    /// `Wᵀ` (`[in × out]` row-major), packed once for the fused dense kernel (`dense`), on 64-byte
    /// boundaries.
    pub wt: AlignedF32,
}

impl Linear {
    pub fn new(inp: usize, out: usize, w: Vec<f32>, b: Vec<f32>) -> Self {
        let mut wt = AlignedF32::default();
        if w.len() == inp * out {
            wt = AlignedF32::zeros(inp * out);
            transpose(&w, inp, &mut wt);
        }
        Self { inp, out, w, b, wt }
    }
}

/// `dst[inp × out] = srcᵀ` for `src` `[out × inp]` row-major, in 16 × 16 blocks so both sides stay
/// in cache lines.
pub(crate) fn transpose(src: &[f32], inp: usize, dst: &mut [f32]) {
    let out = src.len() / inp.max(1);
    const B: usize = 16;
    for o0 in (0..out).step_by(B) {
        for i0 in (0..inp).step_by(B) {
            for o in o0..(o0 + B).min(out) {
                for i in i0..(i0 + B).min(inp) {
                    dst[i * out + o] = src[o * inp + i];
                }
            }
        }
    }
}

/// Eval-mode BatchNorm as `y = x·scale + shift`.
#[derive(Clone, Debug, PartialEq)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct SetAbstraction {
    pub npoint: usize,
    pub radius: f32,
    pub nsample: usize,
    /// conv + BN + ReLU layers; the first takes `[Δxyz (3), features]`.
    pub mlp: Vec<Linear>,
}

/// CGConv (PyG 1.7.2): `msg = σ(lin_f [x_i‖x_j]) ⊙ softplus(lin_s [x_i‖x_j])`, max aggregation,
/// `out = BN(aggr) + x_i` (semantics §2).
#[derive(Clone, Debug, PartialEq)]
pub struct CgConv {
    pub lin_f: Linear,
    pub lin_s: Linear,
    pub bn: Affine,
    /// `[x_i ‖ x_j] Wᵀ = x_i W_topᵀ + x_j W_botᵀ` (semantics §2): the per-node maps `[f_top + b_f, f_bot,
    /// s_top + b_s, s_bot]`, built at load.
    pub split: [Linear; 4],
}

impl CgConv {
    pub fn new(lin_f: Linear, lin_s: Linear, bn: Affine) -> Self {
        let half = |l: &Linear, top: bool, bias: bool| {
            let (d, h) = (l.out, l.inp / 2);
            let w = (0..d).flat_map(|o| {
                let s = o * l.inp + if top { 0 } else { h };
                l.w.get(s..s + h).unwrap_or(&[]).iter().copied()
            });
            let b = if bias { l.b.clone() } else { vec![0.0; d] };
            Linear::new(h, d, w.collect(), b)
        };
        let split = [
            half(&lin_f, true, true),
            half(&lin_f, false, false),
            half(&lin_s, true, true),
            half(&lin_s, false, false),
        ];
        Self { lin_f, lin_s, bn, split }
    }
}

/// Which attention layers run (issue 5 variants).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AttentionMode {
    /// The official wiring: self attention, then cross attention from cloud 0 to cloud 1 only.
    #[default]
    OneWay,
    /// Cross attention in both directions (both clouds receive messages).
    Symmetric,
    /// "FastReg − Att": encoder features only.
    None,
}

impl AttentionMode {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::OneWay => "one-way",
            Self::Symmetric => "symmetric",
            Self::None => "none",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        [Self::OneWay, Self::Symmetric, Self::None].into_iter().find(|m| m.as_str() == s)
    }
    /// The wiring that weights record in their `fastreg.attention` metadata (absent: one-way).
    pub fn of_weights(w: &Weights) -> Result<Self> {
        match w.metadata.get("fastreg.attention") {
            None => Ok(Self::OneWay),
            Some(s) => Self::parse(s).ok_or_else(|| {
                crate::Error::tensor("<metadata fastreg.attention>", format!("unknown attention mode `{s}`"))
            }),
        }
    }
}

/// The whole network, inference form.
#[derive(Clone, Debug, PartialEq)]
pub struct Network {
    pub sa: Vec<SetAbstraction>,
    pub fp: Vec<Linear>,
    pub conv1: CgConv,
    pub conv2: CgConv,
    /// Which attention layers run; weights record it in their `fastreg.attention` metadata (absent:
    /// the official one-way wiring).
    pub attention: AttentionMode,
}

fn bn_affine(w: &Weights, prefix: &str, c: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    let [g, b] = names::AFFINE.map(|p| w.get(&names::part(prefix, p), &[c]));
    let [m, v] = names::RUNNING.map(|p| w.get(&names::part(prefix, p), &[c]));
    let (g, b, m, v) = (g?, b?, m?, v?);
    if let Some(i) = v.iter().position(|x| *x < 0.0) {
        return Err(crate::Error::tensor(names::part(prefix, names::RUNNING[1]), format!("element {i} is negative")));
    }
    let scale: Vec<f64> = (0..c).map(|i| f64::from(g[i]) / (f64::from(v[i]) + BN_EPS).sqrt()).collect();
    let shift = (0..c).map(|i| f64::from(b[i]) - f64::from(m[i]) * scale[i]).collect();
    Ok((scale, shift))
}

fn conv_bn(w: &Weights, prefix: &str, cin: usize, cout: usize) -> Result<Linear> {
    let k = w.get(&names::conv_weight(prefix), &[cout, cin, 1, 1])?;
    let (scale, shift) = bn_affine(w, &names::conv_bn(prefix), cout)?;
    let wf = (0..cout * cin).map(|i| (f64::from(k[i]) * scale[i / cin]) as f32).collect();
    Ok(Linear::new(cin, cout, wf, shift.into_iter().map(|x| x as f32).collect()))
}

fn linear(w: &Weights, prefix: &str, cin: usize, cout: usize) -> Result<Linear> {
    Ok(Linear::new(
        cin,
        cout,
        w.get(&names::part(prefix, names::AFFINE[0]), &[cout, cin])?.to_vec(),
        w.get(&names::part(prefix, names::AFFINE[1]), &[cout])?.to_vec(),
    ))
}

fn cgconv(w: &Weights, prefix: &str) -> Result<CgConv> {
    let d = FEATURE_DIM;
    let (scale, shift) = bn_affine(w, &names::cgconv_bn(prefix), d)?;
    let [lin_f, lin_s] = names::CGCONV_LINEARS.map(|l| names::part(prefix, l));
    Ok(CgConv::new(
        linear(w, &lin_f, 2 * d, d)?,
        linear(w, &lin_s, 2 * d, d)?,
        Affine {
            scale: scale.into_iter().map(|x| x as f32).collect(),
            shift: shift.into_iter().map(|x| x as f32).collect(),
        },
    ))
}

impl Network {
    /// Builds the inference network from official-named weights; a missing tensor, a wrong shape or a
    /// non-finite value is an error naming the tensor.
    pub fn from_weights(w: &Weights) -> Result<Self> {
        let mut sa = Vec::new();
        for (l, (npoint, radius, nsample, ch)) in SA_LAYERS.iter().enumerate() {
            let mlp = (0..ch.len() - 1)
                .map(|k| conv_bn(w, &names::sa_layer(l, k), ch[k], ch[k + 1]))
                .collect::<Result<Vec<_>>>()?;
            sa.push(SetAbstraction { npoint: *npoint, radius: *radius, nsample: *nsample, mlp });
        }
        let fp = (0..2)
            .map(|k| conv_bn(w, &names::fp_layer(k), FP_CHANNELS[k], FP_CHANNELS[k + 1]))
            .collect::<Result<Vec<_>>>()?;
        let attention = AttentionMode::of_weights(w)?;
        let (conv1, conv2) = (cgconv(w, &names::cgconv(1))?, cgconv(w, &names::cgconv(2))?);
        Ok(Self { sa, fp, conv1, conv2, attention })
    }

    pub fn load(path: impl AsRef<std::path::Path>) -> Result<Self> {
        Self::from_weights(&Weights::load(path)?)
    }

    /// The keypoints per cloud: SA3's centre count (512 as built, semantics §1).
    pub fn keypoints(&self) -> usize {
        self.sa.get(2).map_or(0, |l| l.npoint)
    }

    /// The same weights run at `k` keypoints: SA3 draws `k` centres, SA4 `k / 2` and SA2
    /// `max(2048, 2k)`, so every level keeps the official ratio to the next; `k = 512` is the
    /// official network. The layers are point-count agnostic; denser keypoints shrink the matching's
    /// quantisation (docs/RESULTS.md, "The cost frontier").
    pub fn with_keypoints(self, k: usize) -> Result<Self> {
        self.with_density(Centres::preset(k)?)
    }
}

/// The centre counts of SA2, SA3 and SA4: the network's density setting (SA1 always draws 6000). SA3's
/// count is the keypoint count. What `--keypoints` sets: a count `K` means the preset
/// `[max(2048, 2K), K, K/2]` ([`Network::with_keypoints`]), `SA2,SA3,SA4` the counts themselves.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Centres(pub [usize; 3]);

impl Centres {
    /// The preset for `k` keypoints: every level keeps the official ratio to the next.
    pub fn preset(k: usize) -> Result<Self> {
        check_keypoints(k)?;
        Ok(Self([SA_LAYERS[1].0.max(2 * k), k, k / 2]))
    }

    /// Checked counts.
    pub fn new(c: [usize; 3]) -> Result<Self> {
        check_centres(c).map(|()| Self(c))
    }

    /// Keypoints per cloud (SA3's centres).
    pub fn keypoints(self) -> usize {
        self.0[1]
    }
}

impl std::fmt::Display for Centres {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [a, b, c] = self.0;
        write!(f, "{a},{b},{c}")
    }
}

impl std::str::FromStr for Centres {
    type Err = crate::Error;

    fn from_str(s: &str) -> Result<Self> {
        if s.contains(',') {
            let v: Vec<usize> = s
                .split(',')
                .map(|x| x.trim().parse::<usize>().map_err(|e| crate::Error::Input(format!("centres: `{x}`: {e}"))))
                .collect::<Result<_>>()?;
            let c: [usize; 3] =
                v.try_into().map_err(|_| crate::Error::Input(format!("centres: `{s}`: expected SA2,SA3,SA4")))?;
            Self::new(c)
        } else {
            let k = s.trim().parse::<usize>().map_err(|e| crate::Error::Input(format!("keypoints: `{s}`: {e}")))?;
            Self::preset(k)
        }
    }
}

/// The density the CLI and the services run at unless told otherwise: 2048 keypoints, with SA2 and
/// SA4 at the official network's 2048 and 256 centres. Chosen on the two validation sets over the
/// preset `[4096, 2048, 1024]`: 278 / 278 pairs at overlap > 0.4 for both and 599 / 600 against 597 /
/// 600 over all overlaps, with 38 % fewer encoder multiply-adds (docs/RESULTS.md, "The cost frontier").
pub const DEFAULT_CENTRES: Centres = Centres([2048, 2048, 256]);

impl Network {
    /// The same weights at a density setting.
    pub fn with_density(self, c: Centres) -> Result<Self> {
        self.with_centres(c.0)
    }

    /// The same weights with SA2, SA3 and SA4 drawing `centres` (SA3's count is the keypoint count).
    pub fn with_centres(mut self, centres: [usize; 3]) -> Result<Self> {
        check_centres(centres)?;
        for (l, n) in self.sa[1..].iter_mut().zip(centres) {
            l.npoint = n;
        }
        Ok(self)
    }
}

/// Whether SA2, SA3, SA4 can draw `[sa2, sa3, sa4]` centres: SA3 a keypoint count
/// ([`check_keypoints`]), each level at most its input (SA1's 6000 for SA2), and SA4 at least the 3
/// centres feature propagation interpolates from.
pub fn check_centres([sa2, sa3, sa4]: [usize; 3]) -> Result<()> {
    check_keypoints(sa3)?;
    if (3..=sa3).contains(&sa4) && (sa3..=SA_LAYERS[0].0).contains(&sa2) {
        Ok(())
    } else {
        Err(crate::Error::Input(format!(
            "centres: SA2 {sa2}, SA3 {sa3}, SA4 {sa4}: need 3 ≤ SA4 ≤ SA3 ≤ SA2 ≤ {}",
            SA_LAYERS[0].0
        )))
    }
}

/// `--keypoints` as every command line parses it: `K` (a preset) or `SA2,SA3,SA4`, refused by name
/// before anything loads when the network cannot run it.
pub fn parse_density(s: &str) -> std::result::Result<Centres, String> {
    s.parse::<Centres>().map_err(|e| e.to_string())
}

/// Keypoints per cloud the CLI and the services run at unless told otherwise ([`DEFAULT_CENTRES`]'s).
/// The shipped weights were trained at the official 512; at 2048 they register 278 of 278 validation
/// pairs at overlap > 0.4 against 251 at 512 (models/README.md, "Evaluation").
pub const DEFAULT_KEYPOINTS: usize = DEFAULT_CENTRES.0[1];
/// The range `Network::with_keypoints` accepts: above the attention's 32 neighbours, and SA2's
/// `2k` centres within SA1's 6000 (the wire types are sized for the maximum).
pub const MIN_KEYPOINTS: usize = 64;
pub const MAX_KEYPOINTS: usize = 2048;

/// Whether `k` keypoints per cloud can run: an even count in `MIN_KEYPOINTS..=MAX_KEYPOINTS`.
pub fn check_keypoints(k: usize) -> Result<()> {
    if (MIN_KEYPOINTS..=MAX_KEYPOINTS).contains(&k) && k.is_multiple_of(2) {
        Ok(())
    } else {
        Err(crate::Error::Input(format!("keypoints: {k} is not an even count in {MIN_KEYPOINTS}..={MAX_KEYPOINTS}")))
    }
}
