//! Layer structs over the parameter store: each is built by `new(path, ..)` with the
//! field names of the PyTorch reference (so `conv.weight`, `norm1.bias`, ...) and run by
//! `forward`. Blocks of docs/model.md: Conv3d, GroupNorm, Linear, Down, Up,
//! ResBlock, Head.
use std::sync::Arc;

use super::context::Ctx;
use super::store::{Init, Var, VarPath};
use crate::ops;
use crate::tensor::Tensor;
use crate::Result;

/// The shape of a 3D convolution: `c_in → c_out` channels, a cubic `kernel`, `stride` and
/// zero `padding` on every side. The named constructors are the three the networks use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvSpec {
    pub c_in: usize,
    pub c_out: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvSpec {
    /// k3, stride 1, pad 1: keeps the side.
    pub fn same3(c_in: usize, c_out: usize) -> ConvSpec {
        ConvSpec {
            c_in,
            c_out,
            kernel: 3,
            stride: 1,
            padding: 1,
        }
    }
    /// k3, stride 2, pad 1: halves the side.
    pub fn halve3(c_in: usize, c_out: usize) -> ConvSpec {
        ConvSpec {
            c_in,
            c_out,
            kernel: 3,
            stride: 2,
            padding: 1,
        }
    }
    /// k1: a per-voxel linear map of the channels.
    pub fn pointwise(c_in: usize, c_out: usize) -> ConvSpec {
        ConvSpec {
            c_in,
            c_out,
            kernel: 1,
            stride: 1,
            padding: 0,
        }
    }
    fn weight_shape(&self) -> [usize; 5] {
        let k = self.kernel;
        [self.c_out, self.c_in, k, k, k]
    }
}

/// `Conv3d(spec)` with bias, PyTorch's default init.
#[derive(Debug)]
pub struct Conv3d {
    pub weight: Arc<Var>,
    pub bias: Option<Arc<Var>>,
    pub stride: usize,
    pub padding: usize,
}

impl Conv3d {
    pub fn new(p: &VarPath, spec: ConvSpec) -> Result<Conv3d> {
        let fan_in = spec.c_in * spec.kernel.pow(3);
        Conv3d::with_init(p, spec, Init::KaimingUniform { fan_in })
    }
    /// The same layer with weight and bias zero-initialised (the last conv of a residual
    /// branch, so a fresh block is the identity).
    pub fn zeros(p: &VarPath, spec: ConvSpec) -> Result<Conv3d> {
        Conv3d::with_init(p, spec, Init::ZEROS)
    }
    fn with_init(p: &VarPath, spec: ConvSpec, init: Init) -> Result<Conv3d> {
        Ok(Conv3d {
            weight: p.var("weight", &spec.weight_shape(), init)?,
            bias: Some(p.var("bias", &[spec.c_out], init)?),
            stride: spec.stride,
            padding: spec.padding,
        })
    }

    pub fn c_out(&self) -> usize {
        self.weight.shape()[0]
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let b = self.bias.as_ref().map(|b| b.tensor());
        ops::conv3d(
            x,
            &self.weight.tensor(),
            b.as_ref(),
            self.stride,
            self.padding,
        )
    }
}

/// GroupNorm with affine weight (ones) and bias (zeros), eps 1e-5 (PyTorch's defaults).
#[derive(Debug)]
pub struct GroupNorm {
    pub weight: Arc<Var>,
    pub bias: Arc<Var>,
    pub groups: usize,
    pub eps: f32,
}

/// docs/model.md: C/4 groups, at most 32, at least 1.
pub fn groups_for(channels: usize) -> usize {
    (channels / 4).clamp(1, 32)
}

impl GroupNorm {
    pub fn new(p: &VarPath, groups: usize, channels: usize) -> Result<GroupNorm> {
        if groups == 0 || channels % groups != 0 {
            return Err(crate::Error::config(format!(
                "{}: GroupNorm of {channels} channels in {groups} groups",
                p.prefix()
            )));
        }
        Ok(GroupNorm {
            weight: p.var("weight", &[channels], Init::ONES)?,
            bias: p.var("bias", &[channels], Init::ZEROS)?,
            groups,
            eps: 1e-5,
        })
    }
    /// The model's default grouping ([`groups_for`]).
    pub fn for_channels(p: &VarPath, channels: usize) -> Result<GroupNorm> {
        GroupNorm::new(p, groups_for(channels), channels)
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ops::group_norm(
            x,
            self.groups,
            Some(&self.weight.tensor()),
            Some(&self.bias.tensor()),
            self.eps,
        )
    }
    /// SiLU(GroupNorm(x)), the pre-activation of every block.
    pub fn forward_silu(&self, x: &Tensor) -> Result<Tensor> {
        ops::group_norm_silu(
            x,
            self.groups,
            Some(&self.weight.tensor()),
            Some(&self.bias.tensor()),
            self.eps,
        )
    }
}

/// `Linear(in → out)`, weight `[out, in]`, PyTorch's default init.
#[derive(Debug)]
pub struct Linear {
    pub weight: Arc<Var>,
    pub bias: Option<Arc<Var>>,
}

impl Linear {
    pub fn new(p: &VarPath, in_f: usize, out_f: usize) -> Result<Linear> {
        let init = Init::KaimingUniform { fan_in: in_f };
        Ok(Linear {
            weight: p.var("weight", &[out_f, in_f], init)?,
            bias: Some(p.var("bias", &[out_f], init)?),
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let b = self.bias.as_ref().map(|b| b.tensor());
        ops::linear(x, &self.weight.tensor(), b.as_ref())
    }
    /// `forward(x).leaky_relu(slope)` as one op: the activation runs in the product's
    /// epilogue where the kernel has one (`ops::matmul::linear_leaky_relu`).
    pub fn forward_leaky_relu(&self, x: &Tensor, slope: f32) -> Result<Tensor> {
        let b = self.bias.as_ref().map(|b| b.tensor());
        ops::matmul::linear_leaky_relu(x, &self.weight.tensor(), b.as_ref(), slope)
    }
}

/// `Down(ci → co)`: Conv3d k3, stride 2, pad 1 (halves each side).
#[derive(Debug)]
pub struct Down {
    pub conv: Conv3d,
}

impl Down {
    pub fn new(p: &VarPath, c_in: usize, c_out: usize) -> Result<Down> {
        Ok(Down {
            conv: Conv3d::new(&p.pp("conv"), ConvSpec::halve3(c_in, c_out))?,
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(x)
    }
}

/// `Up(ci → co)`: nearest ×2, then Conv3d k3 pad 1.
#[derive(Debug)]
pub struct Up {
    pub conv: Conv3d,
}

impl Up {
    pub fn new(p: &VarPath, c_in: usize, c_out: usize) -> Result<Up> {
        Ok(Up {
            conv: Conv3d::new(&p.pp("conv"), ConvSpec::same3(c_in, c_out))?,
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(&ops::upsample_nearest2(x)?)
    }
}

/// `ResBlock(C)`: h = Conv3(SiLU(GN(x))); h = Conv3(SiLU(GN(h))); x + h, the second conv
/// zero-initialised.
#[derive(Debug)]
pub struct ResBlock {
    pub norm1: GroupNorm,
    pub conv1: Conv3d,
    pub norm2: GroupNorm,
    pub conv2: Conv3d,
}

impl ResBlock {
    pub fn new(p: &VarPath, channels: usize) -> Result<ResBlock> {
        Ok(ResBlock {
            norm1: GroupNorm::for_channels(&p.pp("norm1"), channels)?,
            conv1: Conv3d::new(&p.pp("conv1"), ConvSpec::same3(channels, channels))?,
            norm2: GroupNorm::for_channels(&p.pp("norm2"), channels)?,
            conv2: Conv3d::zeros(&p.pp("conv2"), ConvSpec::same3(channels, channels))?,
        })
    }
    pub fn forward(&self, x: &Tensor, _ctx: &Ctx) -> Result<Tensor> {
        let h = self.conv1.forward(&self.norm1.forward_silu(x)?)?;
        let h = self.conv2.forward(&self.norm2.forward_silu(&h)?)?;
        x.add(&h)
    }
}

/// `Head(ci → co)` at every cell: GN, SiLU, Conv1(ci → 2ci), SiLU, Conv1(2ci → co).
#[derive(Debug)]
pub struct Head {
    pub norm: GroupNorm,
    pub conv1: Conv3d,
    pub conv2: Conv3d,
}

impl Head {
    pub fn new(p: &VarPath, c_in: usize, c_out: usize) -> Result<Head> {
        Ok(Head {
            norm: GroupNorm::for_channels(&p.pp("norm"), c_in)?,
            conv1: Conv3d::new(&p.pp("conv1"), ConvSpec::pointwise(c_in, 2 * c_in))?,
            conv2: Conv3d::new(&p.pp("conv2"), ConvSpec::pointwise(2 * c_in, c_out))?,
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.conv1.forward(&self.norm.forward_silu(x)?)?.silu()?;
        self.conv2.forward(&h)
    }
}
