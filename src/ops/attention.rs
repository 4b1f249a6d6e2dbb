//! Multi-head scaled dot-product self-attention (shaders/attention.wgsl), differentiable in
//! q, k and v.
//!
//! Layout: q, k, v and the output are `[B, T, E]` (T tokens, e.g. the 8³ = 512 voxels of a
//! latent, E channels) with E = H · Dh; head h is the channel slice `[h·Dh, (h+1)·Dh)`. This
//! is what the caller's q/k/v projections (`[B·T, E] × [E, E]` matmuls) produce, and the
//! output feeds the output projection directly: no permutes on either side.
//!
//! `out_i = Σ_j softmax_j(scale · q_i·k_j) v_j` per head, scale = 1/√Dh by default, two ways
//! ([`AttentionImpl`]). The fused kernels compute the softmax online (running max and sum,
//! flash-style), so logits of any size are safe; the forward keeps the per-row log-sum-exp
//! and the backward recomputes the probabilities from it (no T×T matrix is ever stored). On
//! CPU adapters, where the T×T logits fit, it runs as matmuls and a softmax instead.
use bytemuck::{Pod, Zeroable};

use super::policy::ATTENTION_MATMUL_LOGITS_MAX_BYTES;
use crate::gpu::{Arg, Kernel, Launch, Workgroups};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "attention",
    source: include_str!("../../shaders/attention.wgsl"),
};

/// Largest workgroup: one (b, h)'s row blocks per workgroup, fewer where T is small.
const MAX_WG: usize = 64;
/// Largest head dim (the WGSL `DMAX`).
pub const MAX_HEAD_DIM: usize = 64;
/// Largest rows per invocation (the WGSL `RMAX`).
const MAX_ROWS: usize = 4;

/// Mirrors `AttentionParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct AttentionParams {
    batch: u32,
    tokens: u32,
    heads: u32,
    blocks: u32,
    scale: f32,
    groups: u32,
    pad1: u32,
    pad2: u32,
}

#[derive(Clone, Copy)]
struct Plan {
    params: AttentionParams,
    head_dim: usize,
    rows: usize,
    workgroup: usize,
}

impl Plan {
    /// The same attention blocked for a kernel that keeps `arrays` row arrays (q, outputs,
    /// ...) per row in registers: as many rows per invocation as fit about 128 floats, so
    /// each row read from a tile feeds several rows' FMAs without spilling. Measured here:
    /// the forward (2 arrays) runs 1.6–1.8× faster at 4 rows than at 2 for Dh = 16–32, the
    /// backward kernels (3 and 4 arrays) slow down at 4.
    fn blocked(&self, arrays: usize) -> Plan {
        let mut plan = *self;
        let tokens = self.params.tokens as usize;
        let rows = (128 / (arrays * self.head_dim))
            .clamp(1, MAX_ROWS)
            .min(tokens);
        let blocks = tokens.div_ceil(rows);
        // A power of two of at least 8 lanes (lavapipe's SIMD width), no wider than the
        // blocks need: idle lanes of a workgroup still run the loop.
        plan.workgroup = blocks.next_power_of_two().clamp(8, MAX_WG);
        plan.rows = rows;
        plan.params.blocks = blocks as u32;
        plan.params.groups = blocks.div_ceil(plan.workgroup) as u32;
        plan
    }

    fn constants(&self) -> [(&'static str, f64); 3] {
        [
            ("WG", self.workgroup as f64),
            ("DH", self.head_dim as f64),
            ("QB", self.rows as f64),
        ]
    }
    /// Every workgroup serves one (b, h): the k/v (or q/dO) tiles it stages are shared by
    /// all of its invocations.
    fn workgroups(&self) -> Workgroups {
        let p = &self.params;
        Workgroups::Linear(p.batch * p.heads * p.groups)
    }
}

/// How [`attention_scaled`] computes attention.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionImpl {
    /// shaders/attention.wgsl: flash-style, no T×T matrix stored (GPUs, and wherever the
    /// logits would not fit a storage binding).
    Fused,
    /// S = scale · Q Kᵀ on the matmul kernels, [`super::softmax`], P V, differentiable
    /// through those ops, which keep the T×T logits and probabilities for the backward
    /// (134 MB per call at B16 T512 H4). On lavapipe forward + backward 1.3× faster at
    /// T512 E32 H4 and T64 E128, 2.0× at B16 T512 E64, 3.8× at T512 E128
    /// (`QEMESH_ATTENTION=fused|matmul cargo bench --bench ops`, docs/benchmarks.md): the
    /// fused kernels recompute an exp per (query, key) pair in both backward kernels and
    /// read their tiles lane by lane, while the products run on the subgroup matmuls.
    Matmul,
}

impl AttentionImpl {
    /// `QEMESH_ATTENTION=fused|matmul`, else: the matmul path where a backward will follow
    /// (`backward`) on CPU adapters (the register kernel variant) and the logits fit a
    /// storage binding and [`ATTENTION_MATMUL_LOGITS_MAX_BYTES`], the fused kernels otherwise. The
    /// fused forward alone is as fast or faster at the U-Net's sampling shapes (DDIM-50 at
    /// batch 1: 3.6-3.7 s of denoising per shape fused, 4.6-4.7 as matmuls) and keeps no
    /// T×T matrix.
    pub fn for_shape(
        gpu: &crate::gpu::Gpu,
        batch: usize,
        heads: usize,
        tokens: usize,
        backward: bool,
    ) -> Result<Self> {
        match super::policy::attention_from_env()? {
            Some(true) => return Ok(AttentionImpl::Fused),
            Some(false) => return Ok(AttentionImpl::Matmul),
            None => {}
        }
        let logits = (batch * heads) as u64 * (tokens as u64).pow(2) * 4;
        let fits = logits <= ATTENTION_MATMUL_LOGITS_MAX_BYTES.min(gpu.max_tensor_bytes());
        Ok(if backward && !gpu.tiled_kernels() && fits {
            AttentionImpl::Matmul
        } else {
            AttentionImpl::Fused
        })
    }
}

/// Self-attention of `heads` heads with the default scale 1/√Dh.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize) -> Result<Tensor> {
    let e = q.shape().last().copied().unwrap_or(0);
    let head_dim = e.checked_div(heads).unwrap_or(0);
    attention_scaled(q, k, v, heads, 1.0 / (head_dim.max(1) as f32).sqrt())
}

/// Self-attention with an explicit logit scale.
pub fn attention_scaled(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f32,
) -> Result<Tensor> {
    let p = plan(q, k, v, heads, scale)?.params;
    let backward = crate::tensor::grad_enabled()
        && (q.requires_grad() || k.requires_grad() || v.requires_grad());
    let how = AttentionImpl::for_shape(
        q.gpu(),
        p.batch as usize,
        heads,
        p.tokens as usize,
        backward,
    )?;
    attention_with(q, k, v, heads, scale, how)
}

/// Self-attention computed as `how` says ([`attention_scaled`] picks with
/// [`AttentionImpl::for_shape`]).
pub fn attention_with(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f32,
    how: AttentionImpl,
) -> Result<Tensor> {
    let plan = plan(q, k, v, heads, scale)?;
    if how == AttentionImpl::Matmul {
        return attention_on_matmuls(q, k, v, &plan);
    }
    let fw = plan.blocked(2); // q and the output accumulators
    let gpu = q.gpu();
    let p = &fw.params;
    let out = Tensor::empty(gpu, q.shape())?;
    let lse = Tensor::empty(
        gpu,
        &[p.batch as usize, p.heads as usize, p.tokens as usize],
    )?;
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: "attn_forward",
        constants: &fw.constants(),
        params: bytemuck::bytes_of(p),
        args: &[
            Arg::write(out.storage()),
            Arg::write(lse.storage()),
            Arg::read(q.storage()),
            Arg::read(k.storage()),
            Arg::read(v.storage()),
        ],
        workgroups: fw.workgroups(),
    })?;
    // The closure keeps the log-sum-exp (not the output, which it is given).
    Ok(Tensor::from_op(
        out,
        "attention",
        &[q, k, v],
        move |inputs, output, g| backward(&plan, inputs, output, g, &lse),
    ))
}

/// [`AttentionImpl::Matmul`]: heads split out to [B·H, T, Dh], S = (scale · Q) Kᵀ,
/// P = softmax(S), O = P V, heads merged back; the autograd of those ops is the backward.
fn attention_on_matmuls(q: &Tensor, k: &Tensor, v: &Tensor, plan: &Plan) -> Result<Tensor> {
    let p = &plan.params;
    let (b, t, h, dh) = (
        p.batch as usize,
        p.tokens as usize,
        p.heads as usize,
        plan.head_dim,
    );
    // [B, T, E] -> [B, H, T, Dh], and for k straight to [B, H, Dh, T] (one gather)
    let heads_of =
        |x: &Tensor, perm: &[usize]| super::permute(&super::reshape(x, &[b, t, h, dh])?, perm);
    let split = |x: &Tensor| heads_of(x, &[0, 2, 1, 3]);
    let qh = super::elementwise::mul_scalar(&split(q)?, p.scale)?;
    let kt = heads_of(k, &[0, 2, 3, 1])?;
    let probs = super::softmax(&super::matmul(&qh, &kt)?)?;
    let o = super::matmul(&probs, &split(v)?)?;
    super::reshape(&super::permute(&o, &[0, 2, 1, 3])?, &[b, t, h * dh])
}

fn plan(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize, scale: f32) -> Result<Plan> {
    let s = q.shape();
    if s.len() != 3 || k.shape() != s || v.shape() != s {
        return Err(Error::shape(format!(
            "attention: q {s:?}, k {:?}, v {:?} must all be [B, T, E]",
            k.shape(),
            v.shape()
        )));
    }
    let (batch, tokens, e) = (s[0], s[1], s[2]);
    if heads == 0 || e % heads != 0 {
        return Err(Error::shape(format!(
            "attention: {heads} heads do not divide the {e} channels of {s:?}"
        )));
    }
    let head_dim = e / heads;
    if head_dim > MAX_HEAD_DIM {
        return Err(Error::shape(format!(
            "attention: head dim {head_dim} ({e} channels / {heads} heads) exceeds the \
             supported {MAX_HEAD_DIM}"
        )));
    }
    if batch == 0 || tokens == 0 {
        return Err(Error::shape(format!("attention: empty input {s:?}")));
    }
    if u32::try_from(q.numel()).is_err() {
        return Err(Error::shape(format!("attention: {s:?} is too large")));
    }
    if !scale.is_finite() {
        return Err(Error::input(format!(
            "attention: scale {scale} is not finite"
        )));
    }
    // Any blocking dispatches fewer than batch · heads · tokens workgroups (one row per
    // invocation, at least 8 invocations per workgroup), so their count fits in 32 bits.
    if u32::try_from(batch * heads * tokens).is_err() {
        return Err(Error::shape(format!("attention: {s:?} is too large")));
    }
    Ok(Plan {
        params: AttentionParams {
            batch: batch as u32,
            tokens: tokens as u32,
            heads: heads as u32,
            blocks: 0,
            scale,
            groups: 0,
            pad1: 0,
            pad2: 0,
        },
        head_dim,
        rows: 0,
        workgroup: 0,
    })
}

fn backward(
    plan: &Plan,
    inputs: &[Tensor],
    output: &Tensor,
    g: &Tensor,
    lse: &Tensor,
) -> Result<Vec<Option<Tensor>>> {
    let (q, k, v) = (&inputs[0], &inputs[1], &inputs[2]);
    let gpu = q.gpu();
    let gq = plan.blocked(3); // q, dO and dq
    let dq = Tensor::empty(gpu, q.shape())?;
    let delta = Tensor::empty(gpu, lse.shape())?;
    // dq's kernel also produces D = rowsum(dO ∘ O), which dk/dv need, so it always runs.
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: "attn_grad_q",
        constants: &gq.constants(),
        params: bytemuck::bytes_of(&gq.params),
        args: &[
            Arg::write(dq.storage()),
            Arg::write(delta.storage()),
            Arg::read(q.storage()),
            Arg::read(k.storage()),
            Arg::read(v.storage()),
            Arg::read(g.storage()),
            Arg::read(lse.storage()),
            Arg::read(output.storage()),
        ],
        workgroups: gq.workgroups(),
    })?;
    let (dk, dv) = if k.requires_grad() || v.requires_grad() {
        let dk = Tensor::empty(gpu, k.shape())?;
        let dv = Tensor::empty(gpu, v.shape())?;
        let gkv = plan.blocked(4); // k, v, dk and dv
        gpu.launch(&Launch {
            kernel: &KERNEL,
            entry: "attn_grad_kv",
            constants: &gkv.constants(),
            params: bytemuck::bytes_of(&gkv.params),
            args: &[
                Arg::write(dk.storage()),
                Arg::write(dv.storage()),
                Arg::read(q.storage()),
                Arg::read(k.storage()),
                Arg::read(v.storage()),
                Arg::read(g.storage()),
                Arg::read(lse.storage()),
                Arg::read(delta.storage()),
            ],
            workgroups: gkv.workgroups(),
        })?;
        (Some(dk), Some(dv))
    } else {
        (None, None)
    };
    Ok(vec![q.requires_grad().then_some(dq), dk, dv])
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        AttentionParams {
            batch,
            tokens,
            heads,
            blocks,
            scale,
            groups,
            pad1,
            pad2
        }
    )]
}
