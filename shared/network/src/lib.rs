//! The learned half of FastReg (Arnold et al., RA-L 2022), inference: a PointNet++ encoder
//! (4 SA + 1 FP, 512 keypoints × 128 features), CGConv graph attention (one self layer over spatial
//! neighbours, one cross layer over cosine-nearest features), L2 normalisation and argmax matching,
//! with the official code's exact semantics (`docs/semantics.md` §1-3, cited as "semantics §n").

pub mod aligned;
pub mod attention;
mod dense;
pub mod encoder;
pub mod error;
pub mod fastmath;
pub mod fine;
mod gemm;
pub mod matching;
pub mod model;
pub mod names;
pub mod pipeline;
pub mod pth;
mod scratch;
pub mod train;
pub mod weights;

pub use error::{Error, Result};
/// The SIMD layer the kernels run on (for binaries that report or check the level).
pub use fastreg_simd as simd;
pub use model::{
    Centres, DEFAULT_CENTRES, DEFAULT_KEYPOINTS, MAX_KEYPOINTS, MIN_KEYPOINTS, Network, check_centres, check_keypoints,
    parse_density,
};
pub use pipeline::{EncodedCloud, FastReg, KeptPair, PairResult, StageTimes};
pub use weights::Weights;
