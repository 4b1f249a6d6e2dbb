//! The params structs of ops/ against naga's layout of their WGSL
//! ([`crate::gpu::params_layout`]).
use crate::gpu::params_layout::{check, differences, wgsl_params, Mirror};

/// Every params mirror of the kernel families.
fn all() -> Vec<Mirror> {
    let mut m = Vec::new();
    m.extend(super::matmul_plan::params_mirrors());
    m.extend(super::conv3d_plan::params_mirrors());
    m.extend(super::conv3d_tiled::params_mirrors());
    m.extend(super::attention::params_mirrors());
    m.extend(super::diffusion::params_mirrors());
    m.extend(super::elementwise::params_mirrors());
    m.extend(super::loss::params_mirrors());
    m.extend(super::norm::params_mirrors());
    m.extend(super::optim::params_mirrors());
    m.extend(super::ponq_head::params_mirrors());
    m.extend(super::qem_loss::params_mirrors());
    m.extend(super::random::params_mirrors());
    m.extend(super::reduce::params_mirrors());
    m.extend(super::shape::params_mirrors());
    m.extend(super::softmax::params_mirrors());
    m.extend(super::trilinear::params_mirrors());
    m.extend(super::upsample::params_mirrors());
    m
}

#[test]
fn every_params_struct_matches_its_wgsl() {
    let mirrors = all();
    let failures = check(&mirrors);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    // every kernel module of ops/ (the subgroup modules of matmul and conv3d included)
    assert_eq!(mirrors.len(), 19);
}

#[test]
fn a_params_mismatch_is_caught() {
    let m = super::matmul_plan::params_mirrors().remove(0);
    let (_, wgsl) = wgsl_params(m.kernel.source).unwrap();
    assert!(differences(&m.layout, &wgsl).is_empty());
    // a Rust field at the wrong offset
    let mut moved = m.layout.clone();
    moved.fields[2].offset += 4;
    assert!(!differences(&moved, &wgsl).is_empty());
    // two fields swapped (the same bytes under other names)
    let mut swapped = m.layout.clone();
    let (a, b) = (
        swapped.fields[0].name.clone(),
        swapped.fields[1].name.clone(),
    );
    swapped.fields[0].name = b;
    swapped.fields[1].name = a;
    assert!(!differences(&swapped, &wgsl).is_empty());
    // a field left out of the list
    let mut short = m.layout.clone();
    short.fields.remove(3);
    assert!(!differences(&short, &wgsl).is_empty());
    // a field resized
    let mut wide = m.layout.clone();
    wide.fields[7].size = 8;
    wide.size += 4;
    assert!(!differences(&wide, &wgsl).is_empty());
    // padding may differ in name and split, but not cover a named field
    let conv = super::conv3d_plan::params_mirrors().remove(0);
    let (_, conv_wgsl) = wgsl_params(conv.kernel.source).unwrap();
    assert!(differences(&conv.layout, &conv_wgsl).is_empty());
    let mut padded = conv.layout.clone();
    padded.fields[13].name = "pad".into();
    assert!(!differences(&padded, &conv_wgsl).is_empty());
    // the WGSL side: a field inserted in the struct moves every later offset
    let source =
        m.kernel
            .source
            .replacen("k_per_split: u32", "extra: u32,\n    k_per_split: u32", 1);
    assert_ne!(
        source, m.kernel.source,
        "the WGSL field to change was not found"
    );
    let (_, changed) = wgsl_params(&source).unwrap();
    assert!(!differences(&m.layout, &changed).is_empty());
}
