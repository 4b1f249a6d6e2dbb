//! Layers (Conv3d, GroupNorm, Linear, Attention, ResBlock), AdamW, and safetensors checkpoints.
pub mod checkpoint;
pub mod ema;
pub mod optim;

pub use checkpoint::Checkpoint;
pub use ema::Ema;
pub use optim::AdamW;
