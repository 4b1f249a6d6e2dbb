//! Layers (Conv3d, GroupNorm, Linear, Attention, ResBlock), AdamW, and safetensors checkpoints.
