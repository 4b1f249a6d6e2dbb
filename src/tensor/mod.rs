//! GPU tensors (f32) and the reverse-mode autograd tape.
