//! Training machinery and layers on the GPU: the parameter store ([`store`]: named
//! parameters, GPU initialisation, save/load, freezing, the optimizer and EMA built from
//! it), the layer structs of docs/model.md ([`layers`]), the train/eval
//! [`context`], AdamW with gradient-norm clipping, the weight EMA, and safetensors
//! checkpoints in PyTorch layouts.
pub mod checkpoint;
pub mod context;
pub mod ema;
pub mod layers;
pub mod optim;
pub mod store;
pub mod streams;

pub use checkpoint::Checkpoint;
pub use context::Ctx;
pub use ema::Ema;
pub use layers::{Conv3d, Down, GroupNorm, Head, Linear, ResBlock, Up};
pub use optim::AdamW;
pub use store::{AdamWConfig, Init, Var, VarPath, VarStore};
