//! f32 GPU tensors with reverse-mode autograd.
//!
//! Tensors are **contiguous only** (row-major, last axis fastest; no strides): every op
//! writes a fresh contiguous output, except `ops::shape::reshape`, which shares the
//! buffer. A [`Tensor`] is an `Arc`, so `clone()` is cheap and never copies data.
//!
//! The graph: a tensor made by a differentiable op while grad mode is on and some input
//! requires grad records a node: its inputs plus a backward closure
//! `(inputs, output, grad_output) -> one Option<grad> per input`. [`Tensor::backward`] on a
//! scalar walks the nodes in reverse topological order and returns [`Grads`] for the leaves
//! that require grad. This layer launches no kernel itself: filling a tensor
//! (`Tensor::full`, `zeros`, `ones`), the backward pass's seed and its gradient sums
//! come from the ops layer (ops/autograd.rs). Backward closures launch GPU ops themselves (no CPU math), run with
//! grad mode off (no higher-order gradients), and must not capture their own output (it is
//! passed in, which avoids reference cycles).
mod param;

pub use param::Parameter;

use std::cell::Cell;
use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use crate::gpu::{Gpu, Storage};
use crate::{Error, Result};

/// The sum of two tensors of one shape, as a kernel computes it.
pub(crate) type AddFn = fn(&Tensor, &Tensor) -> Result<Tensor>;

/// The two kernels the backward pass needs, which this layer does not hold: a seed
/// gradient of ones and the sum of two gradients. The ops layer supplies them
/// (`Tensor::backward` and `Tensor::full` are defined in ops/autograd.rs).
pub(crate) struct GradKernels {
    pub ones: fn(&Gpu, &[usize]) -> Result<Tensor>,
    pub add: AddFn,
}

/// Unique per tensor value (a reshape gets a new id; clones share it).
pub type TensorId = u64;

/// Backward of one op: `(inputs, output, grad_output)` → a gradient (shaped like the input)
/// or `None` for each input, in order.
pub type BackwardFn =
    dyn Fn(&[Tensor], &Tensor, &Tensor) -> Result<Vec<Option<Tensor>>> + Send + Sync;

struct Node {
    op: &'static str,
    inputs: Vec<Tensor>,
    backward: Box<BackwardFn>,
}

struct Inner {
    id: TensorId,
    shape: Vec<usize>,
    storage: Arc<Storage>,
    gpu: Gpu,
    requires_grad: bool,
    node: Option<Node>,
}

impl Drop for Inner {
    // Drop long graphs iteratively: the default recursive drop overflows a test thread's
    // stack on a deep chain of nodes.
    fn drop(&mut self) {
        let Some(node) = self.node.take() else { return };
        let mut stack = node.inputs;
        while let Some(t) = stack.pop() {
            if let Ok(mut inner) = Arc::try_unwrap(t.0) {
                if let Some(n) = inner.node.take() {
                    stack.extend(n.inputs);
                }
            }
        }
    }
}

/// An f32 tensor on the GPU. Cheap to clone.
#[derive(Clone)]
pub struct Tensor(Arc<Inner>);

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor#{}{:?}", self.0.id, self.0.shape)?;
        if let Some(n) = &self.0.node {
            write!(f, " from {}", n.op)?;
        }
        Ok(())
    }
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);
thread_local! {
    static NO_GRAD_DEPTH: Cell<usize> = const { Cell::new(0) };
}

/// Guard of no-grad mode: while it lives, ops on this thread record no graph.
pub struct NoGradGuard(());

impl Drop for NoGradGuard {
    fn drop(&mut self) {
        NO_GRAD_DEPTH.with(|d| d.set(d.get() - 1));
    }
}

/// Enter no-grad mode for this thread: `let _g = tensor::no_grad();` (nests).
pub fn no_grad() -> NoGradGuard {
    NO_GRAD_DEPTH.with(|d| d.set(d.get() + 1));
    NoGradGuard(())
}

/// True unless a [`no_grad`] guard is alive on this thread.
pub fn grad_enabled() -> bool {
    NO_GRAD_DEPTH.with(|d| d.get() == 0)
}

fn numel_of(shape: &[usize]) -> usize {
    shape.iter().product()
}

fn describe(shape: &[usize]) -> String {
    format!("tensor of shape {shape:?}")
}

impl Tensor {
    /// An uninitialized tensor (contents are whatever the pooled buffer held): kernel outputs.
    pub fn empty(gpu: &Gpu, shape: &[usize]) -> Result<Tensor> {
        let bytes = (numel_of(shape) as u64) * 4;
        let storage = gpu.alloc(bytes, &describe(shape))?;
        Ok(Tensor::from_storage(gpu, shape, Arc::new(storage)))
    }

    fn from_storage(gpu: &Gpu, shape: &[usize], storage: Arc<Storage>) -> Tensor {
        Tensor(Arc::new(Inner {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            shape: shape.to_vec(),
            storage,
            gpu: gpu.clone(),
            requires_grad: false,
            node: None,
        }))
    }

    /// Upload `data` (row-major) as a tensor of `shape`.
    pub fn from_slice(gpu: &Gpu, shape: &[usize], data: &[f32]) -> Result<Tensor> {
        if data.len() != numel_of(shape) {
            return Err(Error::shape(format!(
                "{} values given for shape {shape:?} ({} elements)",
                data.len(),
                numel_of(shape)
            )));
        }
        let t = Tensor::empty(gpu, shape)?;
        gpu.write(t.storage(), bytemuck::cast_slice(data))?;
        Ok(t)
    }

    pub fn from_vec(gpu: &Gpu, shape: &[usize], data: Vec<f32>) -> Result<Tensor> {
        Tensor::from_slice(gpu, shape, &data)
    }

    /// Download to the CPU (submits pending work and waits).
    pub fn to_vec(&self) -> Result<Vec<f32>> {
        let bytes = self.gpu().read(self.storage(), self.numel() as u64 * 4)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    /// [`Tensor::to_vec`] without blocking (awaited; the web build's download).
    pub async fn to_vec_async(&self) -> Result<Vec<f32>> {
        let bytes = self
            .gpu()
            .read_async(self.storage(), self.numel() as u64 * 4)
            .await?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    /// The value of a one-element tensor.
    pub fn item(&self) -> Result<f32> {
        if self.numel() != 1 {
            return Err(Error::shape(format!(
                "item() of a tensor of shape {:?}",
                self.shape()
            )));
        }
        Ok(self.to_vec()?[0])
    }

    pub fn id(&self) -> TensorId {
        self.0.id
    }
    pub fn shape(&self) -> &[usize] {
        &self.0.shape
    }
    pub fn rank(&self) -> usize {
        self.0.shape.len()
    }
    pub fn numel(&self) -> usize {
        numel_of(&self.0.shape)
    }
    pub fn gpu(&self) -> &Gpu {
        &self.0.gpu
    }
    /// The buffer, for binding in a launch (`Arg::read(t.storage())`).
    pub fn storage(&self) -> &Storage {
        &self.0.storage
    }
    pub fn requires_grad(&self) -> bool {
        self.0.requires_grad
    }
    /// Made by no recorded op.
    pub fn is_leaf(&self) -> bool {
        self.0.node.is_none()
    }
    /// Name of the op that made this tensor, if recorded.
    pub fn op_name(&self) -> Option<&'static str> {
        self.0.node.as_ref().map(|n| n.op)
    }

    /// A leaf that requires grad, sharing this tensor's buffer (new id).
    pub fn requires_grad_leaf(&self) -> Tensor {
        let mut t = Tensor::from_storage(self.gpu(), self.shape(), self.0.storage.clone());
        Arc::get_mut(&mut t.0).expect("fresh tensor").requires_grad = true;
        t
    }

    /// The same data cut off from the graph (new id, no grad).
    pub fn detach(&self) -> Tensor {
        Tensor::from_storage(self.gpu(), self.shape(), self.0.storage.clone())
    }

    /// The same buffer under another shape with the same element count (new id, no node).
    pub(crate) fn view_as(&self, shape: &[usize]) -> Tensor {
        Tensor::from_storage(self.gpu(), shape, self.0.storage.clone())
    }

    /// Attach an op node to a freshly computed `output` of `inputs`. Records nothing (returns
    /// `output` as is) in no-grad mode or when no input requires grad. This is the one call
    /// a differentiable op makes after launching its forward kernel.
    pub fn from_op(
        output: Tensor,
        op: &'static str,
        inputs: &[&Tensor],
        backward: impl Fn(&[Tensor], &Tensor, &Tensor) -> Result<Vec<Option<Tensor>>>
            + Send
            + Sync
            + 'static,
    ) -> Tensor {
        if !grad_enabled() || !inputs.iter().any(|t| t.requires_grad()) {
            return output;
        }
        let node = Node {
            op,
            inputs: inputs.iter().map(|t| (*t).clone()).collect(),
            backward: Box::new(backward),
        };
        Tensor(Arc::new(Inner {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            shape: output.0.shape.clone(),
            storage: output.0.storage.clone(),
            gpu: output.0.gpu.clone(),
            requires_grad: true,
            node: Some(node),
        }))
    }

    /// Reverse-mode autograd from this one-element tensor with the seed gradient and the
    /// gradient sums of `k` (`Tensor::backward`, in ops, supplies the kernels).
    pub(crate) fn backward_with(&self, k: &GradKernels) -> Result<Grads> {
        let mut grads = Grads::default();
        if !self.requires_grad() {
            return Ok(grads);
        }
        let _guard = no_grad();
        let order = self.topological_order();
        let mut pending: HashMap<TensorId, Tensor> = HashMap::new();
        pending.insert(self.id(), (k.ones)(self.gpu(), self.shape())?);
        for t in order.iter().rev() {
            let Some(g) = pending.remove(&t.id()) else {
                continue;
            };
            let Some(node) = &t.0.node else {
                grads.accumulate(t, g, k.add)?;
                continue;
            };
            let input_grads = (node.backward)(&node.inputs, t, &g)?;
            if input_grads.len() != node.inputs.len() {
                return Err(Error::gpu(format!(
                    "backward of {} returned {} gradients for {} inputs",
                    node.op,
                    input_grads.len(),
                    node.inputs.len()
                )));
            }
            for (input, gi) in node.inputs.iter().zip(input_grads) {
                let Some(gi) = gi else { continue };
                if !input.requires_grad() {
                    continue;
                }
                if gi.shape() != input.shape() {
                    return Err(Error::shape(format!(
                        "backward of {} gave a gradient of shape {:?} for an input of shape {:?}",
                        node.op,
                        gi.shape(),
                        input.shape()
                    )));
                }
                let sum = match pending.remove(&input.id()) {
                    Some(prev) => (k.add)(&prev, &gi)?,
                    None => gi,
                };
                pending.insert(input.id(), sum);
            }
        }
        Ok(grads)
    }

    /// Tensors reachable through nodes, each before every tensor computed from it.
    fn topological_order(&self) -> Vec<Tensor> {
        let mut order = Vec::new();
        let mut seen = HashSet::new();
        // Iterative post-order DFS: (tensor, children pushed?)
        let mut stack = vec![(self.clone(), false)];
        while let Some((t, expanded)) = stack.pop() {
            if expanded {
                order.push(t);
                continue;
            }
            if !seen.insert(t.id()) {
                continue;
            }
            stack.push((t.clone(), true));
            if let Some(node) = &t.0.node {
                for input in &node.inputs {
                    if input.requires_grad() && !seen.contains(&input.id()) {
                        stack.push((input.clone(), false));
                    }
                }
            }
        }
        order
    }
}

/// Gradients keyed by tensor id, returned by [`Tensor::backward`].
#[derive(Default)]
pub struct Grads {
    map: HashMap<TensorId, Tensor>,
}

impl Grads {
    /// The gradient of `t` (a leaf that requires grad), if it was reached.
    pub fn get(&self, t: &Tensor) -> Option<&Tensor> {
        self.map.get(&t.id())
    }
    pub fn remove(&mut self, t: &Tensor) -> Option<Tensor> {
        self.map.remove(&t.id())
    }
    pub fn len(&self) -> usize {
        self.map.len()
    }
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }
    fn accumulate(&mut self, t: &Tensor, g: Tensor, add: AddFn) -> Result<()> {
        let sum = match self.map.remove(&t.id()) {
            Some(prev) => add(&prev, &g)?,
            None => g,
        };
        self.map.insert(t.id(), sum);
        Ok(())
    }
}
