//! Earth Mover's Distance between two equal-size clouds by the auction algorithm.

pub mod cpu;
pub mod exact;
