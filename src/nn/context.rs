//! The train/eval context every `forward` receives: dropout (the U-Net) and the VAE's
//! reparameterisation noise depend on it, and it is an argument, not hidden layer state.

/// Train or eval, plus the seed and step that key this forward pass's random streams.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ctx {
    pub train: bool,
    /// Random streams of this pass are `(seed, step · STREAMS + stream)` (Philox offsets),
    /// so a resumed run redraws exactly the noise of the uninterrupted one.
    pub seed: u64,
    pub step: u64,
}

impl Ctx {
    /// Independent random streams a forward pass may use (dropout layers, noise).
    pub const STREAMS: u64 = 1 << 16;

    pub fn train(seed: u64, step: u64) -> Ctx {
        Ctx {
            train: true,
            seed,
            step,
        }
    }
    /// Eval: dropout off; a deterministic pass (seed only matters for explicit sampling).
    pub fn eval() -> Ctx {
        Ctx {
            train: false,
            seed: 0,
            step: 0,
        }
    }
    /// The Philox offset of random stream `stream` in this pass.
    pub fn stream(&self, stream: u64) -> u64 {
        self.step
            .wrapping_mul(Ctx::STREAMS)
            .wrapping_add(stream % Ctx::STREAMS)
    }
}
