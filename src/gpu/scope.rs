//! Settling a popped wgpu error scope. Natively the answer is waited for, so the call that
//! made the object fails at once. On wasm32 nothing may block: the answer comes from a JS
//! promise, so it is awaited on the JS event loop and an error becomes the device's fault,
//! which the next awaited readback or sync reports as `Error::Gpu`.
use std::future::Future;
use std::sync::{Arc, Mutex};

#[cfg(not(target_arch = "wasm32"))]
use crate::Error;
use crate::{GpuError, Result};

/// Where a fault waits for the next flush or readback (`Shared::fault`).
pub(crate) type FaultSlot = Arc<Mutex<Option<(GpuError, String)>>>;

/// `popped` is `ErrorScopeGuard::pop()` of the scope around the work `what` names.
#[cfg(not(target_arch = "wasm32"))]
pub(crate) fn settle(
    popped: impl Future<Output = Option<wgpu::Error>>,
    _fault: &FaultSlot,
    what: &str,
) -> Result<()> {
    match pollster::block_on(popped) {
        Some(e) => Err(Error::from_wgpu(what, &e)),
        None => Ok(()),
    }
}

/// `popped` is `ErrorScopeGuard::pop()` of the scope around the work `what` names.
#[cfg(target_arch = "wasm32")]
pub(crate) fn settle(
    popped: impl Future<Output = Option<wgpu::Error>> + 'static,
    fault: &FaultSlot,
    what: &str,
) -> Result<()> {
    let (fault, what) = (fault.clone(), what.to_string());
    wasm_bindgen_futures::spawn_local(async move {
        if let Some(e) = popped.await {
            let mut slot = super::lock(&fault);
            slot.get_or_insert((GpuError::of(&e), format!("{what}: {e}")));
        }
    });
    Ok(())
}
