//! The parameter store: owns a model's parameters in creation order under PyTorch
//! state-dict names, initialises them on the GPU, saves and loads them, freezes them, and
//! hands the optimizer and the EMA their parameter list once.
//!
//! Layers never spell a full name: they get a [`VarPath`] (`vs.root().pp("encoder").pp(0)`)
//! and ask it for `"weight"` with a shape and an [`Init`]; the store records
//! `encoder.0.weight`. The initial values are a function of the store seed and the full
//! name only (Philox stream keyed by FNV-1a of the name), so the same name gets the same
//! values whatever order the layers are built in.
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use crate::gpu::{lock, Gpu};
use crate::nn::checkpoint::{self, Checkpoint};
use crate::nn::{AdamW, Ema};
use crate::ops::random::fill_uniform;
use crate::tensor::{Grads, Parameter, Tensor};
use crate::{Error, Result};

/// How a parameter starts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// PyTorch's default for Conv and Linear weights and biases
    /// (`kaiming_uniform_(a = √5)` and the bias rule): uniform in ±1/√fan_in.
    KaimingUniform {
        fan_in: usize,
    },
    Uniform {
        lo: f32,
        hi: f32,
    },
    Const(f32),
}

impl Init {
    pub const ZEROS: Init = Init::Const(0.0);
    pub const ONES: Init = Init::Const(1.0);
}

/// FNV-1a 64 of a parameter name: its initialisation stream.
fn name_hash(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// One parameter of a store, shared by the store and the layer that uses it.
pub struct Var {
    param: Parameter,
    frozen: AtomicBool,
}

impl std::fmt::Debug for Var {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Var({:?}, {:?}", self.param.name(), self.param.shape())?;
        if self.is_frozen() {
            write!(f, ", frozen")?;
        }
        write!(f, ")")
    }
}

impl Var {
    /// The value for a forward pass: the trainable leaf, or a detached copy of it (no
    /// gradient recorded) while frozen.
    pub fn tensor(&self) -> Tensor {
        if self.is_frozen() {
            self.param.tensor().detach()
        } else {
            self.param.tensor()
        }
    }
    pub fn name(&self) -> &str {
        self.param.name()
    }
    pub fn shape(&self) -> &[usize] {
        self.param.shape()
    }
    pub fn parameter(&self) -> &Parameter {
        &self.param
    }
    pub fn is_frozen(&self) -> bool {
        self.frozen.load(Ordering::Relaxed)
    }
}

struct StoreInner {
    vars: Vec<Arc<Var>>,
    by_name: HashMap<String, usize>,
}

/// A model's parameters (cheap to clone: an `Arc`).
#[derive(Clone)]
pub struct VarStore {
    gpu: Gpu,
    seed: u64,
    inner: Arc<Mutex<StoreInner>>,
}

impl std::fmt::Debug for VarStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "VarStore({} parameters, {} values)",
            self.len(),
            self.num_values()
        )
    }
}

impl VarStore {
    /// An empty store whose initial values derive from `seed`.
    pub fn new(gpu: &Gpu, seed: u64) -> VarStore {
        VarStore {
            gpu: gpu.clone(),
            seed,
            inner: Arc::new(Mutex::new(StoreInner {
                vars: Vec::new(),
                by_name: HashMap::new(),
            })),
        }
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// The path with no prefix.
    pub fn root(&self) -> VarPath<'_> {
        VarPath {
            store: self,
            prefix: String::new(),
        }
    }

    /// Every parameter in creation order.
    pub fn vars(&self) -> Vec<Arc<Var>> {
        lock(&self.inner).vars.clone()
    }

    /// The parameters that are not frozen, in creation order.
    pub fn trainable(&self) -> Vec<Arc<Var>> {
        self.vars().into_iter().filter(|v| !v.is_frozen()).collect()
    }

    pub fn get(&self, name: &str) -> Option<Arc<Var>> {
        let inner = lock(&self.inner);
        inner.by_name.get(name).map(|&i| inner.vars[i].clone())
    }

    pub fn len(&self) -> usize {
        lock(&self.inner).vars.len()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Scalar values over all parameters.
    pub fn num_values(&self) -> usize {
        self.vars().iter().map(|v| v.param.tensor().numel()).sum()
    }
    /// Scalar values of the parameters whose name starts with `prefix`.
    pub fn num_values_under(&self, prefix: &str) -> usize {
        self.vars()
            .iter()
            .filter(|v| v.name().starts_with(prefix))
            .map(|v| v.param.tensor().numel())
            .sum()
    }

    /// Freeze (or unfreeze) every parameter whose name starts with `prefix`; returns how
    /// many matched. A frozen parameter gets no gradient and is left out of optimizers
    /// and EMAs built afterwards.
    pub fn set_frozen(&self, prefix: &str, frozen: bool) -> usize {
        let vars = self.vars();
        let mut n = 0;
        for v in vars.iter().filter(|v| v.name().starts_with(prefix)) {
            v.frozen.store(frozen, Ordering::Relaxed);
            n += 1;
        }
        n
    }

    fn create(&self, name: String, shape: &[usize], init: Init) -> Result<Arc<Var>> {
        if lock(&self.inner).by_name.contains_key(&name) {
            return Err(Error::config(format!(
                "parameter {name} is created twice (two layers under one path?)"
            )));
        }
        let t = Tensor::empty(&self.gpu, shape)?;
        match init {
            Init::KaimingUniform { fan_in } => {
                if fan_in == 0 {
                    return Err(Error::config(format!("parameter {name}: fan_in is 0")));
                }
                let b = 1.0 / (fan_in as f32).sqrt();
                fill_uniform(&t, self.seed ^ name_hash(&name), 0, -b, b)?;
            }
            Init::Uniform { lo, hi } => fill_uniform(&t, self.seed ^ name_hash(&name), 0, lo, hi)?,
            Init::Const(c) => crate::ops::elementwise::fill_into(&t, c)?,
        }
        let var = Arc::new(Var {
            param: Parameter::from_tensor(name.clone(), &t),
            frozen: AtomicBool::new(false),
        });
        let mut inner = lock(&self.inner);
        let i = inner.vars.len();
        inner.vars.push(var.clone());
        inner.by_name.insert(name, i);
        Ok(var)
    }

    /// `(name, tensor)` of every parameter, for saving beside other tensors.
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        self.vars()
            .iter()
            .map(|v| (v.name().to_string(), v.param.tensor()))
            .collect()
    }

    /// Save every parameter (atomic write) with `config` (JSON) and `metadata`.
    pub fn save(
        &self,
        path: impl AsRef<Path>,
        config: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<()> {
        let vars = self.vars();
        let params: Vec<&Parameter> = vars.iter().map(|v| &v.param).collect();
        checkpoint::save_parameters(path, &params, config, metadata)
    }

    /// Load every parameter from `ck` (all must be present with their shapes; nothing is
    /// written unless all are). Returns the file's other tensors' names; with `strict` any
    /// other tensor is an error.
    pub fn load_from(&self, ck: &Checkpoint, strict: bool) -> Result<Vec<String>> {
        let vars = self.vars();
        let params: Vec<&Parameter> = vars.iter().map(|v| &v.param).collect();
        ck.load_parameters(&params, strict)
    }

    /// Copy every parameter of `other` (same names and shapes) into this store's.
    pub fn copy_from(&self, other: &VarStore) -> Result<()> {
        for v in self.vars() {
            let theirs = other.get(v.name()).ok_or_else(|| {
                Error::config(format!("copying weights: the source has no {}", v.name()))
            })?;
            crate::ops::optim::copy_into(&v.param.tensor(), &theirs.param.tensor())?;
        }
        Ok(())
    }

    /// Add the gradients in `grads` to every trainable parameter's accumulated gradient.
    pub fn accumulate_grads(&self, grads: &Grads) -> Result<()> {
        for v in self.trainable() {
            v.param.accumulate_grad(grads)?;
        }
        Ok(())
    }

    /// Drop every parameter's accumulated gradient.
    pub fn zero_grad(&self) {
        for v in self.vars() {
            v.param.zero_grad();
        }
    }

    /// AdamW over the trainable parameters, with `max_grad_norm` clipping.
    pub fn adamw(&self, hp: &AdamWConfig) -> Result<StoreAdamW> {
        let vars = self.trainable();
        let params: Vec<&Parameter> = vars.iter().map(|v| &v.param).collect();
        let inner = AdamW::with(
            &params,
            hp.lr,
            hp.betas,
            hp.eps,
            hp.weight_decay,
            hp.max_grad_norm,
        )?;
        Ok(StoreAdamW { vars, inner })
    }

    /// An EMA of the trainable parameters.
    pub fn ema(&self, decay: f32) -> Result<StoreEma> {
        let vars = self.trainable();
        let params: Vec<&Parameter> = vars.iter().map(|v| &v.param).collect();
        Ok(StoreEma {
            inner: Ema::new(&params, decay)?,
            vars,
        })
    }
}

/// AdamW hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWConfig {
    pub lr: f32,
    pub betas: (f32, f32),
    pub eps: f32,
    pub weight_decay: f32,
    pub max_grad_norm: Option<f32>,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig {
            lr: 1e-4,
            betas: (0.9, 0.999),
            eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: Some(1.0),
        }
    }
}

/// [`AdamW`] bound to a store's trainable parameters: `step()` takes no list.
pub struct StoreAdamW {
    vars: Vec<Arc<Var>>,
    pub inner: AdamW,
}

impl StoreAdamW {
    fn params(&self) -> Vec<&Parameter> {
        self.vars.iter().map(|v| &v.param).collect()
    }
    /// One step from the accumulated gradients (does not zero them).
    pub fn step(&mut self) -> Result<()> {
        let vars = self.vars.clone();
        let params: Vec<&Parameter> = vars.iter().map(|v| &v.param).collect();
        self.inner.step(&params)
    }
    pub fn zero_grad(&self) {
        self.inner.zero_grad(&self.params());
    }
    pub fn set_lr(&mut self, lr: f32) {
        self.inner.lr = lr;
    }
    /// Optimizer state for a resumable checkpoint: the moments as tensors and each
    /// parameter's step count as metadata (`adamw.steps`, JSON).
    pub fn state(&self) -> (Vec<(String, Tensor)>, String) {
        let steps: BTreeMap<String, u64> = self.inner.parameter_steps().into_iter().collect();
        let json = serde_json::to_string(&(self.inner.step, steps)).expect("plain JSON");
        (
            self.inner
                .state_tensors()
                .into_iter()
                .map(|(n, t)| (format!("adamw.{n}"), t))
                .collect(),
            json,
        )
    }
    /// Restore [`StoreAdamW::state`] from a checkpoint.
    pub fn load_state(&mut self, ck: &Checkpoint, steps_json: &str) -> Result<()> {
        let named: Vec<(String, Tensor)> = self
            .inner
            .state_tensors()
            .into_iter()
            .map(|(n, t)| (format!("adamw.{n}"), t))
            .collect();
        let targets: Vec<(&str, &Tensor)> = named.iter().map(|(n, t)| (n.as_str(), t)).collect();
        ck.load_tensors(&targets, false)?;
        let (step, steps): (u64, BTreeMap<String, u64>) = serde_json::from_str(steps_json)
            .map_err(|e| Error::bad_file(&ck.path, format!("optimizer steps: {e}")))?;
        self.inner.step = step;
        for (name, s) in steps {
            self.inner
                .set_parameter_step(&name, s)
                .map_err(|e| Error::bad_file(&ck.path, e.to_string()))?;
        }
        Ok(())
    }
}

/// [`Ema`] bound to a store's trainable parameters.
pub struct StoreEma {
    vars: Vec<Arc<Var>>,
    pub inner: Ema,
}

impl StoreEma {
    /// The same average with its decay warmed up ([`Ema::warmup`]).
    pub fn with_warmup(mut self) -> StoreEma {
        self.inner.warmup = true;
        self
    }
    pub fn update(&mut self) -> Result<()> {
        let params: Vec<&Parameter> = self.vars.iter().map(|v| &v.param).collect();
        self.inner.update(&params)
    }
    /// Write the shadows into the same-named parameters of `store` (a second copy of the
    /// network, kept for evaluation while training goes on with the live weights).
    pub fn copy_into(&self, store: &VarStore) -> Result<()> {
        for (name, t) in self.named_tensors() {
            let v = store
                .get(&name)
                .ok_or_else(|| Error::config(format!("EMA tensor {name} has no parameter")))?;
            crate::ops::optim::copy_into(&v.parameter().tensor(), &t)?;
        }
        Ok(())
    }
    /// Whether `ck` holds a shadow for every parameter (a checkpoint of a run without an
    /// average, or from before it had one, holds none).
    pub fn in_checkpoint(&self, ck: &Checkpoint) -> bool {
        self.state().iter().all(|(n, _)| ck.tensors.contains_key(n))
    }
    /// The shadows under `ema.<name>`, for a training checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.inner
            .named_tensors()
            .into_iter()
            .map(|(n, t)| (format!("ema.{n}"), t))
            .collect()
    }
    /// The shadows under the parameters' own names (a file that loads into the model).
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        self.inner.named_tensors()
    }
    pub fn load_state(&mut self, ck: &Checkpoint) -> Result<()> {
        let named = self.state();
        let targets: Vec<(&str, &Tensor)> = named.iter().map(|(n, t)| (n.as_str(), t)).collect();
        ck.load_tensors(&targets, false)?;
        Ok(())
    }
}

/// A name prefix inside a store (`encoder.down.0`), from which layers create parameters.
#[derive(Clone)]
pub struct VarPath<'a> {
    store: &'a VarStore,
    prefix: String,
}

impl<'a> VarPath<'a> {
    /// The sub-path `self.name` (numbers for list items: `pp(0)`).
    pub fn pp(&self, name: impl std::fmt::Display) -> VarPath<'a> {
        let name = name.to_string();
        VarPath {
            store: self.store,
            prefix: if self.prefix.is_empty() {
                name
            } else {
                format!("{}.{name}", self.prefix)
            },
        }
    }
    /// The full name of `name` under this path.
    pub fn full_name(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }
    pub fn prefix(&self) -> &str {
        &self.prefix
    }
    pub fn gpu(&self) -> &Gpu {
        &self.store.gpu
    }
    pub fn store(&self) -> &VarStore {
        self.store
    }
    /// Create the parameter `name` under this path.
    pub fn var(&self, name: &str, shape: &[usize], init: Init) -> Result<Arc<Var>> {
        self.store.create(self.full_name(name), shape, init)
    }
}
