//! Buffer pool: storage buffers are reused by size class, so a repeated training step
//! allocates nothing new from wgpu after its first run.
//!
//! Why reusing a buffer as soon as its last tensor drops is safe: every command goes to the
//! one queue, in recording order. A recycled buffer is first written by a dispatch recorded
//! *after* every dispatch that read its old contents — in the same not-yet-submitted encoder
//! (commands execute in order; wgpu inserts the barriers between dispatches of a pass) or in a
//! later submission (submissions execute in order). The one operation that jumps the queue is
//! `queue.write_buffer`, which runs at the start of the next submit; `Gpu::write` therefore
//! submits pending work before writing, and params uniforms are never reused within a batch.
use std::any::Any;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use super::lock;
use crate::Result;

/// Counters of the pool (bytes are size-class bytes, i.e. what wgpu actually holds).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Total bytes ever allocated from wgpu (buffers go back to wgpu only through
    /// [`super::Gpu::release_cached`]).
    pub bytes_allocated: u64,
    /// Bytes currently held by live storages.
    pub bytes_in_use: u64,
    /// Bytes of free buffers the pool keeps for reuse (what `release_cached` would drop).
    pub bytes_cached: u64,
    /// Total bytes handed back to wgpu by `release_cached`.
    pub bytes_released: u64,
    /// Number of `create_buffer` calls made (storage, readback staging, params slots).
    pub allocations: u64,
}

#[derive(Clone, Copy, Hash, PartialEq, Eq)]
enum Kind {
    Storage,
    Staging,
}

#[derive(Default)]
pub(crate) struct Pool {
    free: HashMap<(Kind, u64), Vec<wgpu::Buffer>>,
    pub(crate) stats: PoolStats,
}

impl Pool {
    pub(crate) fn count_fixed(&mut self, bytes: u64) {
        self.stats.allocations += 1;
        self.stats.bytes_allocated += bytes;
    }

    /// Drop every free buffer (wgpu frees each once no submitted command uses it);
    /// returns the bytes released. Live storages are untouched.
    pub(crate) fn release_free(&mut self) -> u64 {
        let released: u64 = self
            .free
            .drain()
            .map(|((_, class), buffers)| class * buffers.len() as u64)
            .sum();
        self.stats.bytes_cached -= released;
        self.stats.bytes_released += released;
        released
    }
}

/// A pooled GPU buffer; it returns to the pool when dropped. Tensors share it through `Arc`.
pub struct Storage {
    buffer: Option<wgpu::Buffer>,
    bytes: u64,
    class: u64,
    kind: Kind,
    pool: Arc<Mutex<Pool>>,
    /// Values computed from the contents (conv3d's weight repacks), each under its key;
    /// emptied whenever the contents change ([`Storage::mark_written`]).
    derived: Mutex<Vec<(DerivedKey, Arc<dyn Any + Send + Sync>)>>,
    /// How many times the contents were changed: what `set_derived` checks a value's
    /// computation against (a write recorded meanwhile makes it stale).
    writes: AtomicU64,
}

/// What a derived value is (a repack's kind and the shape it was made for).
pub type DerivedKey = (&'static str, [usize; 4]);

impl Storage {
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buffer
            .as_ref()
            .expect("a live Storage always holds its buffer")
    }
    /// Bytes requested; the buffer itself may be larger (its size class).
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
    /// The range bound to a kernel: the requested bytes rounded up to whole vec4s (16
    /// bytes) where the buffer has them, which it has below the binding cap (size classes
    /// are multiples of 16), so that a vec4 view of a tensor whose length is not a multiple
    /// of 4 still reaches its last floats (conv3d's unaligned z windows).
    pub fn binding_bytes(&self) -> u64 {
        self.bytes.max(4).next_multiple_of(16).min(self.class)
    }
    /// Whether a vec4 view of the bound range reaches every float of the tensor.
    pub fn vec4_view_covers(&self) -> bool {
        self.binding_bytes() >= self.bytes.next_multiple_of(16)
    }

    /// Record that the contents change: every dispatch that binds this buffer read-write
    /// and every `Gpu::write` calls it as it is recorded, before any later dispatch can read
    /// the new contents, so a derived value is dropped before it could go stale.
    pub(crate) fn mark_written(&self) {
        self.writes.fetch_add(1, Ordering::Relaxed);
        self.clear_derived();
    }

    /// Drop the derived values (their buffers go back to the pool); they are computed
    /// again when next needed.
    pub fn clear_derived(&self) {
        let derived = std::mem::take(&mut *lock(&self.derived));
        drop(derived);
    }

    /// How many recorded dispatches or writes changed the contents so far.
    pub fn writes(&self) -> u64 {
        self.writes.load(Ordering::Relaxed)
    }

    /// The value derived from the current contents under `key`, if one was stored since
    /// they last changed.
    pub fn derived<T: Any + Send + Sync + Clone>(&self, key: &DerivedKey) -> Option<T> {
        lock(&self.derived)
            .iter()
            .find(|(k, _)| k == key)
            .and_then(|(_, v)| v.downcast_ref::<T>().cloned())
    }

    /// Keep `value` under `key` until the contents change: a value computed by dispatches
    /// recorded when [`Storage::writes`] was `writes`. If a write was recorded since (by
    /// another thread), the value may be of the old contents and is not kept.
    pub fn set_derived<T: Any + Send + Sync>(&self, key: DerivedKey, value: T, writes: u64) {
        let mut d = lock(&self.derived);
        // Under the lock that `mark_written` clears through, after it counted the write.
        if self.writes() != writes {
            return;
        }
        d.retain(|(k, _)| *k != key);
        d.push((key, Arc::new(value)));
    }
}

impl Drop for Storage {
    fn drop(&mut self) {
        if let Some(buffer) = self.buffer.take() {
            let mut pool = lock(&self.pool);
            pool.stats.bytes_in_use -= self.class;
            pool.stats.bytes_cached += self.class;
            pool.free
                .entry((self.kind, self.class))
                .or_default()
                .push(buffer);
        }
    }
}

/// Four size classes per power of two: at most 25 % waste, few distinct classes.
fn size_class(bytes: u64) -> u64 {
    let bytes = bytes.max(16);
    let p = 63 - (bytes - 1).leading_zeros() as u64; // 2^p < bytes <= 2^(p+1)
    let step = (1u64 << p) / 4;
    // whole vec4s, so that every binding below the cap can be rounded up to them
    (bytes.div_ceil(step.max(1)) * step.max(1)).next_multiple_of(16)
}

fn take_kind(
    pool: &Arc<Mutex<Pool>>,
    device: &wgpu::Device,
    fault: &super::scope::FaultSlot,
    bytes: u64,
    cap: u64,
    kind: Kind,
) -> Result<Storage> {
    let class = size_class(bytes).min(cap.max(bytes)).next_multiple_of(4);
    let reused = {
        let mut p = lock(pool);
        let b = p.free.get_mut(&(kind, class)).and_then(|v| v.pop());
        if b.is_some() {
            p.stats.bytes_in_use += class;
            p.stats.bytes_cached -= class;
        }
        b
    };
    let buffer = match reused {
        Some(b) => b,
        None => {
            let usage = match kind {
                Kind::Storage => {
                    wgpu::BufferUsages::STORAGE
                        | wgpu::BufferUsages::COPY_SRC
                        | wgpu::BufferUsages::COPY_DST
                }
                Kind::Staging => wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            };
            let scope = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
            let b = device.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size: class,
                usage,
                mapped_at_creation: false,
            });
            super::scope::settle(
                scope.pop(),
                fault,
                &format!("allocating a {class}-byte buffer"),
            )?;
            let mut p = lock(pool);
            p.count_fixed(class);
            p.stats.bytes_in_use += class;
            b
        }
    };
    Ok(Storage {
        buffer: Some(buffer),
        bytes,
        class,
        kind,
        pool: pool.clone(),
        derived: Mutex::new(Vec::new()),
        writes: AtomicU64::new(0),
    })
}

pub(crate) fn take(
    pool: &Arc<Mutex<Pool>>,
    device: &wgpu::Device,
    fault: &super::scope::FaultSlot,
    bytes: u64,
    cap: u64,
) -> Result<Storage> {
    take_kind(pool, device, fault, bytes, cap, Kind::Storage)
}

pub(crate) fn take_staging(
    pool: &Arc<Mutex<Pool>>,
    device: &wgpu::Device,
    fault: &super::scope::FaultSlot,
    bytes: u64,
) -> Result<Storage> {
    take_kind(pool, device, fault, bytes, u64::MAX, Kind::Staging)
}

#[cfg(test)]
mod tests {
    use super::size_class;
    #[test]
    fn size_classes_cover_and_waste_little() {
        for bytes in [1u64, 4, 15, 16, 17, 100, 1000, 4097, 1 << 20, (1 << 20) + 1] {
            let c = size_class(bytes);
            assert!(c >= bytes, "{bytes} -> {c}");
            assert!(c.is_multiple_of(16), "{bytes} -> {c}");
            assert!(
                c as f64 <= (bytes.max(16) as f64) * 1.25 + 16.0,
                "{bytes} -> {c}"
            );
        }
    }
}
