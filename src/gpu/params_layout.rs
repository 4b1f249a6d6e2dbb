//! Test support: the Rust params structs are `#[repr(C)]` mirrors, written by hand, of the
//! `params` uniform each WGSL module reads at `@group(0) @binding(0)`. Each kernel file
//! lists its mirrors with [`mirror!`] (field names, offsets and sizes taken from the
//! Rust type), and the test below compares them with naga's layout of the WGSL: a field
//! renamed, moved, resized, added or dropped on either side fails it.
use super::Kernel;

/// One field of a params struct: name, byte offset, byte size.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Field {
    pub name: String,
    pub offset: usize,
    pub size: usize,
}

/// A params struct's layout.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Layout {
    pub size: usize,
    pub fields: Vec<Field>,
}

/// A Rust params struct and the kernel module whose uniform it mirrors.
#[derive(Clone)]
pub(crate) struct Mirror {
    pub kernel: &'static Kernel,
    pub rust: &'static str,
    pub layout: Layout,
}

/// Byte size of the field `get` reads (only its type matters).
pub(crate) fn field_size<T, F>(_get: fn(&T) -> &F) -> usize {
    std::mem::size_of::<F>()
}

/// `mirror!(KERNEL, Params { a, b, c })`: the [`Mirror`] of `Params` for `KERNEL`, with
/// every field listed (the test checks that the fields tile the struct, so one left out
/// shows as a gap).
macro_rules! mirror {
    ($kernel:expr, $ty:ident { $($field:ident),* $(,)? }) => {
        $crate::gpu::params_layout::Mirror {
            kernel: &$kernel,
            rust: stringify!($ty),
            layout: $crate::gpu::params_layout::Layout {
                size: std::mem::size_of::<$ty>(),
                fields: vec![$($crate::gpu::params_layout::Field {
                    name: stringify!($field).to_string(),
                    offset: std::mem::offset_of!($ty, $field),
                    size: $crate::gpu::params_layout::field_size(|p: &$ty| &p.$field),
                }),*],
            },
        }
    };
}
pub(crate) use mirror;

/// `mirror` checked against each of `kernels` (one struct bound by several modules).
pub(crate) fn for_kernels(mirror: Mirror, kernels: &[&'static Kernel]) -> Vec<Mirror> {
    kernels
        .iter()
        .map(|&kernel| Mirror {
            kernel,
            ..mirror.clone()
        })
        .collect()
}

/// The name and layout of the struct bound as the uniform at `@group(0) @binding(0)` in
/// `source`, as naga lays it out.
pub(crate) fn wgsl_params(source: &str) -> std::result::Result<(String, Layout), String> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| e.emit_to_string(source))?;
    let global = module
        .global_variables
        .iter()
        .map(|(_, g)| g)
        .find(|g| {
            g.space == naga::AddressSpace::Uniform
                && g.binding
                    .as_ref()
                    .is_some_and(|b| b.group == 0 && b.binding == 0)
        })
        .ok_or("no uniform at @group(0) @binding(0)")?;
    let ty = &module.types[global.ty];
    let naga::TypeInner::Struct { members, span } = &ty.inner else {
        return Err(format!("the uniform's type {:?} is not a struct", ty.name));
    };
    let fields = members
        .iter()
        .map(|m| Field {
            name: m.name.clone().unwrap_or_default(),
            offset: m.offset as usize,
            size: module.types[m.ty].inner.size(module.to_ctx()) as usize,
        })
        .collect();
    Ok((
        ty.name.clone().unwrap_or_default(),
        Layout {
            size: *span as usize,
            fields,
        },
    ))
}

/// Whether a field only pads the struct (`pad`, `pad0`, `_pad1`, ...): its bytes must lie
/// where the other side has no named field, but its name and split need not match (Rust
/// pads with arrays where WGSL, which has no arrays of scalars in uniforms, lists u32s).
fn is_padding(name: &str) -> bool {
    name.trim_start_matches('_')
        .strip_prefix("pad")
        .is_some_and(|rest| rest.chars().all(|c| c.is_ascii_digit()))
}

/// What differs between a Rust mirror and the WGSL struct (empty: they agree): the named
/// fields in order with their offsets and sizes, and the struct's size; and whether the
/// Rust fields tile the struct without gaps or overlaps (so none is left out of the list).
pub(crate) fn differences(rust: &Layout, wgsl: &Layout) -> Vec<String> {
    let mut out = Vec::new();
    let mut end = 0;
    for f in &rust.fields {
        if f.offset != end {
            out.push(format!(
                "Rust field {} at {} after byte {end}: a field is not listed or overlaps",
                f.name, f.offset
            ));
        }
        end = f.offset + f.size;
    }
    if end != rust.size {
        out.push(format!("Rust fields end at {end} of {} bytes", rust.size));
    }
    if rust.size != wgsl.size {
        out.push(format!(
            "size: Rust {} bytes, WGSL {}",
            rust.size, wgsl.size
        ));
    }
    let named = |l: &Layout| -> Vec<Field> {
        l.fields
            .iter()
            .filter(|f| !is_padding(&f.name))
            .cloned()
            .collect()
    };
    let (r, w) = (named(rust), named(wgsl));
    for i in 0..r.len().max(w.len()) {
        match (r.get(i), w.get(i)) {
            (Some(a), Some(b)) if a == b => {}
            (a, b) => out.push(format!("field {i}: Rust {a:?}, WGSL {b:?}")),
        }
    }
    out
}

/// Every difference between `mirrors` and their WGSL, one line each (empty: all agree).
pub(crate) fn check(mirrors: &[Mirror]) -> Vec<String> {
    let mut failures = Vec::new();
    for m in mirrors {
        match wgsl_params(m.kernel.source) {
            Err(e) => failures.push(format!("{}: {e}", m.kernel.family)),
            Ok((name, wgsl)) => {
                for d in differences(&m.layout, &wgsl) {
                    failures.push(format!(
                        "{} ({} vs WGSL {name}): {d}",
                        m.kernel.family, m.rust
                    ));
                }
            }
        }
    }
    failures
}
