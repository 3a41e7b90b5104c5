//! Training building blocks: every differentiable operation of the network with a hand-written
//! backward pass (`../shared/spec/ml-stack-measurements.md`: about 3× faster than burn and 7-9× faster
//! than candle on this machine for these layers). Each op is generic over f32 (training) and f64 (the
//! finite-difference checks in the tests).

pub mod ops;

pub mod adam;
pub mod config;
pub mod model;
pub mod stack;
#[cfg(test)]
mod tests;
