//! Training machinery on the GPU: AdamW with gradient-norm clipping, the weight EMA, and
//! safetensors checkpoints in PyTorch layouts. (The layers, Conv3d, GroupNorm, Linear,
//! Attention, ResBlock, come with the model; the ops they wrap are in `ops`.)
pub mod checkpoint;
pub mod ema;
pub mod optim;

pub use checkpoint::Checkpoint;
pub use ema::Ema;
pub use optim::AdamW;
