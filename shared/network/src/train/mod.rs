//! Training building blocks: every differentiable operation of the network with a hand-written
//! backward pass (measured before this crate was written: about 3× faster than burn and 7-9× faster
//! than candle on a 2-core machine for these layers). Each op is generic over f32 (training) and f64 (the
//! finite-difference checks in the tests).

pub mod ops;

pub mod adam;
pub mod config;
pub mod model;
pub mod stack;
#[cfg(test)]
mod tests;
