//! Awaited readbacks: [`Gpu::read_async`] and [`Gpu::sync_async`], the web build's only
//! way to get results (nothing may block on wasm32). They record and submit exactly what
//! [`Gpu::read`] and [`Gpu::sync`] do; natively they then poll the device, so the same
//! code runs (and is tested) off the web too, where wgpu runs the callbacks inside the poll.
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};

use super::{lock, Gpu, Storage};
use crate::{Error, Result};

/// What a callback hands to an awaiting task: the value, whether the sender is gone, and
/// who to wake.
struct Slot<T> {
    value: Option<T>,
    closed: bool,
    waker: Option<Waker>,
}

/// The callback's end: `send` once; dropped unsent, the receiver gets `None`.
pub(crate) struct Sender<T>(Arc<Mutex<Slot<T>>>);

/// The awaiting end: resolves to the value, or `None` when the sender was dropped.
pub(crate) struct Receiver<T>(Arc<Mutex<Slot<T>>>);

/// A one-value channel from a wgpu callback (`map_async`, `on_submitted_work_done`) to a
/// future.
pub(crate) fn oneshot<T>() -> (Sender<T>, Receiver<T>) {
    let slot = Arc::new(Mutex::new(Slot {
        value: None,
        closed: false,
        waker: None,
    }));
    (Sender(slot.clone()), Receiver(slot))
}

impl<T> Sender<T> {
    pub(crate) fn send(self, value: T) {
        lock(&self.0).value = Some(value);
        // Drop closes and wakes.
    }
}

impl<T> Drop for Sender<T> {
    fn drop(&mut self) {
        let mut s = lock(&self.0);
        s.closed = true;
        if let Some(w) = s.waker.take() {
            w.wake();
        }
    }
}

impl<T> Future for Receiver<T> {
    type Output = Option<T>;
    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<T>> {
        let mut s = lock(&self.0);
        if let Some(v) = s.value.take() {
            return Poll::Ready(Some(v));
        }
        if s.closed {
            return Poll::Ready(None);
        }
        s.waker = Some(cx.waker().clone());
        Poll::Pending
    }
}

impl Gpu {
    /// [`Gpu::read`] without blocking: the first `bytes` bytes of `storage`, once the GPU
    /// has run everything recorded before (submitted now). On wasm32 the wait is the JS
    /// event loop's; a fault of the device (an error scope's answer included) is
    /// reported here.
    pub async fn read_async(&self, storage: &Storage, bytes: u64) -> Result<Vec<u8>> {
        let (staging, padded, copied_by) = self.copy_to_staging(storage, bytes)?;
        let (tx, rx) = oneshot();
        staging
            .buffer()
            .map_async(wgpu::MapMode::Read, 0..padded, move |r| tx.send(r));
        self.wait_natively(Some(copied_by))?;
        let mapped = rx.await;
        self.check_fault()?;
        mapped
            .ok_or_else(|| Error::gpu("the readback's map callback never ran"))?
            .map_err(|e| Error::gpu(format!("mapping the readback buffer: {e}")))?;
        self.copy_out(&staging, padded, bytes)
    }

    /// [`Gpu::sync`] without blocking: submit what is recorded and wait, on the event
    /// loop, until the queue has run it.
    pub async fn sync_async(&self) -> Result<()> {
        let own = {
            let mut rec = lock(&self.0.recording);
            self.submit_locked(&mut rec)
        };
        self.check_fault()?;
        let (tx, rx) = oneshot();
        self.0.queue.on_submitted_work_done(move || tx.send(()));
        self.wait_natively(own)?;
        rx.await
            .ok_or_else(|| Error::gpu("the queue's work-done callback never ran"))?;
        self.check_fault()
    }

    /// Natively: let wgpu finish `index` and run its callbacks (they resolve the futures
    /// awaited next). On wasm32 the browser does that by itself.
    fn wait_natively(&self, index: Option<wgpu::SubmissionIndex>) -> Result<()> {
        #[cfg(not(target_arch = "wasm32"))]
        {
            self.wait_for(index)?;
            // runs the callbacks of work already done (a work-done callback registered
            // when nothing was submitted)
            self.0
                .device
                .poll(wgpu::PollType::Poll)
                .map(|_| ())
                .map_err(|e| Error::gpu(format!("polling the GPU: {e}")))
        }
        #[cfg(target_arch = "wasm32")]
        {
            let _ = index;
            Ok(())
        }
    }
}
