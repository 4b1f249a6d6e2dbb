//! `qemesh devices`: lists the adapter with its backend, limits and features, and fails with
//! the driver-install hint when no adapter is visible.
use std::process::Command;

#[test]
fn devices_lists_adapters() {
    let out = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .arg("devices")
        .env_remove("QEMESH_ADAPTER")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for key in [
        "[0] ",
        "backend:",
        "type:",
        "driver:",
        "storage binding",
        "kernel features:",
        "kernel variants: ",
    ] {
        assert!(text.contains(key), "missing {key:?} in:\n{text}");
    }
}

#[test]
fn devices_without_adapters_names_the_driver_package() {
    // No Metal on Linux/Windows CI machines: the backend filter leaves no adapter.
    if cfg!(target_os = "macos") {
        return;
    }
    let out = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .arg("devices")
        .env("WGPU_BACKEND", "metal")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("mesa-vulkan-drivers") && err.contains("WGPU_BACKEND"),
        "{err}"
    );
}

/// `qemesh devices` with `var` set to `value`.
fn devices_with(var: &str, value: &str) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .arg("devices")
        .env(var, value)
        .output()
        .unwrap()
}

#[test]
fn kernel_variant_override_is_shown_and_checked() {
    let run = |value: &str| devices_with("QEMESH_KERNELS", value);
    let out = run("tiled");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("kernel variants: workgroup-tiled")
            && text.contains("forced by QEMESH_KERNELS"),
        "{text}"
    );
    let out = run("fast");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("QEMESH_KERNELS") && err.contains("auto, register or tiled"),
        "{err}"
    );
}

#[test]
fn subgroup_switch_is_shown_and_checked() {
    let run = |value: &str| devices_with("QEMESH_SUBGROUPS", value);
    let out = run("off");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("subgroup kernels: off (QEMESH_SUBGROUPS=off)"),
        "{text}"
    );
    let out = run("yes");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("QEMESH_SUBGROUPS") && err.contains("on or off"),
        "{err}"
    );
}
