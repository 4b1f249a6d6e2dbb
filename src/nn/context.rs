//! The train/eval context every `forward` receives: dropout (the U-Net) and the VAE's
//! reparameterisation noise depend on it, and it is an argument, not hidden layer state.
use crate::gpu::Gpu;
use crate::ops;
use crate::tensor::Tensor;
use crate::{Error, Result};

/// Which rows of a global batch this pass computes (data-parallel training): rows
/// `first .. first + B` of a batch of `global` rows, where B is the pass's own batch.
/// `global == 0` means the pass is the whole batch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BatchPart {
    pub first: usize,
    pub global: usize,
}

/// Train or eval, plus the seed and step that key this forward pass's random streams.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ctx {
    pub train: bool,
    /// Random streams of this pass are `(seed, step · STREAMS + stream)` (Philox offsets),
    /// so a resumed run redraws exactly the noise of the uninterrupted one.
    pub seed: u64,
    pub step: u64,
    /// The rows of the global batch this pass holds: noise drawn per row through
    /// [`Ctx::normal_rows`] / [`Ctx::uniform_rows`] is that of the same rows of the
    /// whole batch, so a rank's share of a step draws what one process would draw.
    pub part: BatchPart,
}

impl Ctx {
    /// Independent random streams a forward pass may use (dropout layers, noise).
    pub const STREAMS: u64 = 1 << 16;

    pub fn train(seed: u64, step: u64) -> Ctx {
        Ctx {
            train: true,
            seed,
            step,
            part: BatchPart::default(),
        }
    }
    /// Eval: dropout off; a deterministic pass (seed only matters for explicit sampling).
    pub fn eval() -> Ctx {
        Ctx {
            train: false,
            seed: 0,
            step: 0,
            part: BatchPart::default(),
        }
    }
    /// This context for rows `first ..` of a global batch of `global` rows.
    pub fn with_part(self, first: usize, global: usize) -> Ctx {
        Ctx {
            part: BatchPart { first, global },
            ..self
        }
    }
    /// The Philox offset of random stream `stream` in this pass.
    pub fn stream(&self, stream: u64) -> u64 {
        self.step
            .wrapping_mul(Ctx::STREAMS)
            .wrapping_add(stream % Ctx::STREAMS)
    }

    /// Standard normal noise of `shape` (axis 0: this pass's rows) from `stream`: the
    /// rows [`Ctx::part`] names of the whole batch's draw.
    pub fn normal_rows(&self, gpu: &Gpu, shape: &[usize], stream: u64) -> Result<Tensor> {
        self.rows(gpu, shape, stream, ops::random::normal)
    }

    /// Uniform `[0, 1)` noise of `shape`, as [`Ctx::normal_rows`].
    pub fn uniform_rows(&self, gpu: &Gpu, shape: &[usize], stream: u64) -> Result<Tensor> {
        self.rows(gpu, shape, stream, ops::random::uniform)
    }

    fn rows(
        &self,
        gpu: &Gpu,
        shape: &[usize],
        stream: u64,
        draw: fn(&Gpu, &[usize], u64, u64) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let offset = self.stream(stream);
        let rows = shape.first().copied().unwrap_or(0);
        let BatchPart { first, global } = self.part;
        if global == 0 || (first == 0 && global == rows) {
            return draw(gpu, shape, self.seed, offset);
        }
        if first + rows > global {
            return Err(Error::shape(format!(
                "a pass of {rows} rows starting at row {first} does not fit a global batch of \
                 {global}"
            )));
        }
        let mut whole = shape.to_vec();
        whole[0] = global;
        draw(gpu, &whole, self.seed, offset)?.narrow(0, first, rows)
    }
}
