//! The official state dict's tensor names, built in one place (semantics §1): the encoder's
//! conv + BN layers `enc.sa{1..4}.mlps.0.layer{k}` and `enc.fp1.mlp.layer{k}`, each with
//! `.conv.weight` and the BN `.bn.bn.{weight,bias,running_mean,running_var,num_batches_tracked}`,
//! and the two CGConv layers `gnn.conv{1,2}` with `.lin_f`, `.lin_s` and `.bn`.

/// An SA layer's (0-based `l`) `k`-th conv + BN layer.
pub fn sa_layer(l: usize, k: usize) -> String {
    format!("enc.sa{}.mlps.0.layer{k}", l + 1)
}

/// The FP layer's `k`-th conv + BN layer.
pub fn fp_layer(k: usize) -> String {
    format!("enc.fp1.mlp.layer{k}")
}

/// CGConv layer `c` (1: self attention, 2: cross attention).
pub fn cgconv(c: usize) -> String {
    format!("gnn.conv{c}")
}

/// The CGConv layers' two linears.
pub const CGCONV_LINEARS: [&str; 2] = ["lin_f", "lin_s"];

/// A conv + BN layer's convolution weight.
pub fn conv_weight(layer: &str) -> String {
    format!("{layer}.conv.weight")
}

/// A conv + BN layer's BatchNorm.
pub fn conv_bn(layer: &str) -> String {
    format!("{layer}.bn.bn")
}

/// A CGConv layer's BatchNorm.
pub fn cgconv_bn(conv: &str) -> String {
    format!("{conv}.bn")
}

/// A BatchNorm's (or a linear's) learned affine tensors.
pub const AFFINE: [&str; 2] = ["weight", "bias"];
/// A BatchNorm's running statistics and its batch counter.
pub const RUNNING: [&str; 2] = ["running_mean", "running_var"];
pub const BATCHES_TRACKED: &str = "num_batches_tracked";

/// `{prefix}.weight` and `{prefix}.bias`: a linear's or a BatchNorm's.
pub fn weight(prefix: &str) -> String {
    part(prefix, AFFINE[0])
}
pub fn bias(prefix: &str) -> String {
    part(prefix, AFFINE[1])
}

/// `{prefix}.{part}`.
pub fn part(prefix: &str, part: &str) -> String {
    format!("{prefix}.{part}")
}

/// Every conv + BN layer of an encoder with these SA channel lists (each including its inputs) and
/// FP channels: `(name, input channels, output channels)` in state-dict order.
pub fn encoder_layers<'a>(sa: impl IntoIterator<Item = &'a [usize]>, fp: &[usize]) -> Vec<(String, usize, usize)> {
    let mut v = Vec::new();
    for (l, ch) in sa.into_iter().enumerate() {
        v.extend(ch.windows(2).enumerate().map(|(k, w)| (sa_layer(l, k), w[0], w[1])));
    }
    v.extend(fp.windows(2).enumerate().map(|(k, w)| (fp_layer(k), w[0], w[1])));
    v
}
