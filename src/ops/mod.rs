//! One file per WGSL kernel family: the forward and backward launchers beside shaders/<family>.wgsl.
