//! CPU references for the conv3d, upsample and matmul kernels: plain loops with f64
//! accumulation. They are test oracles, not fallbacks; this file depends on nothing else
//! in the crate so that test and bench harnesses can include it directly.
//!
//! Layouts match the WGSL kernels: activations [batch, channels, x, y, z] (z fastest),
//! Conv3d weight [c_out, c_in, k, k, k] (PyTorch), matmul row-major.

/// Shape of one Conv3d application (cubic kernel, same stride and padding on every axis).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv3dShape {
    pub batch: usize,
    pub c_in: usize,
    pub c_out: usize,
    /// Input extent along x, y, z.
    pub in_dims: [usize; 3],
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
}

impl Conv3dShape {
    /// Output extent along x, y, z: (in + 2 pad - kernel) / stride + 1.
    pub fn out_dims(&self) -> [usize; 3] {
        self.in_dims
            .map(|n| (n + 2 * self.pad).saturating_sub(self.kernel) / self.stride + 1)
    }

    /// A description of why the shape is unusable, or None when it is valid.
    pub fn problem(&self) -> Option<String> {
        if self.batch == 0 || self.c_in == 0 || self.c_out == 0 {
            return Some(format!("conv3d: empty batch or channels in {self:?}"));
        }
        if self.kernel == 0 || self.stride == 0 {
            return Some(format!(
                "conv3d: kernel and stride must be positive in {self:?}"
            ));
        }
        if self.in_dims.iter().any(|&n| n + 2 * self.pad < self.kernel) {
            return Some(format!(
                "conv3d: padded input smaller than the kernel in {self:?}"
            ));
        }
        None
    }

    pub fn input_len(&self) -> usize {
        self.batch * self.c_in * self.in_dims.iter().product::<usize>()
    }

    pub fn output_len(&self) -> usize {
        self.batch * self.c_out * self.out_dims().iter().product::<usize>()
    }

    pub fn weight_len(&self) -> usize {
        self.c_out * self.c_in * self.kernel.pow(3)
    }

    /// Multiply-adds of the forward pass (each backward pass costs the same).
    pub fn macs(&self) -> u64 {
        self.output_len() as u64 * (self.c_in * self.kernel.pow(3)) as u64
    }

    /// Calls `f(b, co, ci, out_flat, in_flat, w_flat)` for every (output, tap) pair whose
    /// input position lies inside the unpadded input: the one loop all three passes share.
    fn for_each_tap(&self, mut f: impl FnMut(usize, usize, usize, usize, usize, usize)) {
        let [ix_n, iy_n, iz_n] = self.in_dims;
        let [ox_n, oy_n, oz_n] = self.out_dims();
        let k = self.kernel;
        let in_vox = ix_n * iy_n * iz_n;
        let out_vox = ox_n * oy_n * oz_n;
        let inside = |o: usize, t: usize, n: usize| {
            let i = (o * self.stride + t) as isize - self.pad as isize;
            (i >= 0 && (i as usize) < n).then_some(i as usize)
        };
        for b in 0..self.batch {
            for co in 0..self.c_out {
                for ci in 0..self.c_in {
                    for ox in 0..ox_n {
                        for oy in 0..oy_n {
                            for oz in 0..oz_n {
                                let out_flat =
                                    (b * self.c_out + co) * out_vox + (ox * oy_n + oy) * oz_n + oz;
                                for kd in 0..k {
                                    let Some(ix) = inside(ox, kd, ix_n) else {
                                        continue;
                                    };
                                    for kh in 0..k {
                                        let Some(iy) = inside(oy, kh, iy_n) else {
                                            continue;
                                        };
                                        for kw in 0..k {
                                            let Some(iz) = inside(oz, kw, iz_n) else {
                                                continue;
                                            };
                                            let in_flat = (b * self.c_in + ci) * in_vox
                                                + (ix * iy_n + iy) * iz_n
                                                + iz;
                                            let w_flat = ((co * self.c_in + ci) * k + kd) * k * k
                                                + kh * k
                                                + kw;
                                            f(b, co, ci, out_flat, in_flat, w_flat);
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// y = conv3d(x, w) + bias, zero padding.
pub fn conv3d_forward(shape: &Conv3dShape, x: &[f32], w: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    let out_vox: usize = shape.out_dims().iter().product();
    let mut acc = vec![0f64; shape.output_len()];
    shape.for_each_tap(|_, _, _, o, i, wi| acc[o] += x[i] as f64 * w[wi] as f64);
    if let Some(bias) = bias {
        for (n, a) in acc.iter_mut().enumerate() {
            *a += bias[(n / out_vox) % shape.c_out] as f64;
        }
    }
    acc.into_iter().map(|a| a as f32).collect()
}

/// Gradient with respect to x of <conv3d(x, w), gy>: the transposed convolution.
pub fn conv3d_backward_input(shape: &Conv3dShape, gy: &[f32], w: &[f32]) -> Vec<f32> {
    let mut acc = vec![0f64; shape.input_len()];
    shape.for_each_tap(|_, _, _, o, i, wi| acc[i] += gy[o] as f64 * w[wi] as f64);
    acc.into_iter().map(|a| a as f32).collect()
}

/// Gradients with respect to the weight [c_out, c_in, k, k, k] and the bias [c_out].
pub fn conv3d_backward_weight(shape: &Conv3dShape, x: &[f32], gy: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let mut gw = vec![0f64; shape.weight_len()];
    shape.for_each_tap(|_, _, _, o, i, wi| gw[wi] += gy[o] as f64 * x[i] as f64);
    let out_vox: usize = shape.out_dims().iter().product();
    let mut gb = vec![0f64; shape.c_out];
    for (n, g) in gy.iter().enumerate() {
        gb[(n / out_vox) % shape.c_out] += *g as f64;
    }
    (
        gw.into_iter().map(|a| a as f32).collect(),
        gb.into_iter().map(|a| a as f32).collect(),
    )
}

/// Nearest x2 upsampling of `planes` (batch * channels) grids of extent `dims`.
pub fn upsample2_forward(x: &[f32], planes: usize, dims: [usize; 3]) -> Vec<f32> {
    let [nx, ny, nz] = dims;
    let mut y = Vec::with_capacity(planes * 8 * nx * ny * nz);
    for p in 0..planes {
        for fx in 0..2 * nx {
            for fy in 0..2 * ny {
                for fz in 0..2 * nz {
                    y.push(x[((p * nx + fx / 2) * ny + fy / 2) * nz + fz / 2]);
                }
            }
        }
    }
    y
}

/// Adjoint of [`upsample2_forward`]: each coarse voxel sums its 8 children.
pub fn upsample2_backward(gy: &[f32], planes: usize, dims: [usize; 3]) -> Vec<f32> {
    let [nx, ny, nz] = dims;
    let mut acc = vec![0f64; planes * nx * ny * nz];
    let mut n = 0;
    for p in 0..planes {
        for fx in 0..2 * nx {
            for fy in 0..2 * ny {
                for fz in 0..2 * nz {
                    acc[((p * nx + fx / 2) * ny + fy / 2) * nz + fz / 2] += gy[n] as f64;
                    n += 1;
                }
            }
        }
    }
    acc.into_iter().map(|a| a as f32).collect()
}

/// Shape of a batched matmul C[b] = op(A[b]) op(B[b]) (+ bias per column).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MatmulShape {
    pub batch: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    /// A is stored K x M (row-major) and used transposed.
    pub trans_a: bool,
    /// B is stored N x K (row-major) and used transposed.
    pub trans_b: bool,
    /// Elements between consecutive batches of A and B; 0 broadcasts.
    pub a_batch_stride: usize,
    pub b_batch_stride: usize,
}

impl MatmulShape {
    /// Densely packed batches of both operands.
    pub fn dense(batch: usize, m: usize, n: usize, k: usize, trans_a: bool, trans_b: bool) -> Self {
        MatmulShape {
            batch,
            m,
            n,
            k,
            trans_a,
            trans_b,
            a_batch_stride: m * k,
            b_batch_stride: k * n,
        }
    }

    pub fn flops(&self) -> u64 {
        2 * (self.batch * self.m * self.n * self.k) as u64
    }
}

pub fn matmul(shape: &MatmulShape, a: &[f32], b: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    let MatmulShape { batch, m, n, k, .. } = *shape;
    let mut c = Vec::with_capacity(batch * m * n);
    for bt in 0..batch {
        let a0 = bt * shape.a_batch_stride;
        let b0 = bt * shape.b_batch_stride;
        for row in 0..m {
            for col in 0..n {
                let mut s = bias.map_or(0.0, |bias| bias[col] as f64);
                for kk in 0..k {
                    let av = if shape.trans_a {
                        a[a0 + kk * m + row]
                    } else {
                        a[a0 + row * k + kk]
                    };
                    let bv = if shape.trans_b {
                        b[b0 + col * k + kk]
                    } else {
                        b[b0 + kk * n + col]
                    };
                    s += av as f64 * bv as f64;
                }
                c.push(s as f32);
            }
        }
    }
    c
}
