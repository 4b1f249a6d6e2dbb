//! wgpu runtime: adapter selection, device (own or the host's), pipeline cache, buffer pool, command batching.
