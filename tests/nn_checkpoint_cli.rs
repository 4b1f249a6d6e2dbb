//! `qemesh checkpoint-info`: lists config, metadata and tensors, counts non-finite values,
//! and fails with the file named for a broken checkpoint. `qemesh model-info`: costs a VAE
//! config with its U-Net, or a U-Net config alone.
use std::collections::BTreeMap;
use std::process::Command;

use qemesh::nn::checkpoint;

/// `qemesh SUBCOMMAND ARGS`: (success, stdout, stderr).
fn qemesh<S: AsRef<std::ffi::OsStr>>(subcommand: &str, args: &[S]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .arg(subcommand)
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn run(args: &[&std::ffi::OsStr]) -> (bool, String, String) {
    qemesh("checkpoint-info", args)
}

#[test]
fn checkpoint_info_describes_a_file_and_rejects_a_broken_one() {
    let dir = std::env::temp_dir().join(format!("qemesh-ckinfo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    let meta = BTreeMap::from([("step".to_string(), "250".to_string())]);
    let bytes = checkpoint::to_bytes(
        &[
            ("fc.weight", &[2, 3], &[1.0, -2.0, 3.0, 0.5, f32::NAN, 0.0]),
            ("fc.bias", &[2], &[0.25, 0.75]),
        ],
        r#"{"name":"tiny"}"#,
        &meta,
    )
    .unwrap();
    std::fs::write(&path, &bytes).unwrap();

    let (ok, text, err) = run(&[path.as_os_str()]);
    assert!(ok, "{text}\n{err}");
    for key in [
        r#"config: {"name":"tiny"}"#,
        "step: 250",
        "2 tensors, 8 values",
        "fc.weight",
        "[2, 3]",
        "1 NON-FINITE",
    ] {
        assert!(text.contains(key), "missing {key:?} in:\n{text}");
    }

    let (ok, text, err) = run(&[path.as_os_str(), "--json".as_ref()]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["parameters"], 8);
    assert_eq!(v["metadata"]["step"], "250");
    assert_eq!(v["tensors"]["fc.weight"]["non_finite"], 1);
    assert_eq!(v["tensors"]["fc.bias"]["max"], 0.75);

    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() - 3]).unwrap();
    let (ok, _, err) = run(&[cut.as_os_str()]);
    assert!(!ok);
    assert!(
        err.contains("cut.safetensors") && err.contains("truncated"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn model_info(args: &[&str]) -> (bool, String, String) {
    qemesh("model-info", args)
}

fn rows(text: &str) -> Vec<serde_json::Value> {
    serde_json::from_str::<serde_json::Value>(text)
        .unwrap()
        .as_array()
        .unwrap()
        .clone()
}

#[test]
fn model_info_costs_a_unet_config_alone_and_names_what_it_refuses() {
    // the U-Net row of a VAE config is the U-Net config's own, on the same latent
    let (ok, text, err) = model_info(&["tiny", "--json"]);
    assert!(ok, "{err}");
    let paired = rows(&text).last().unwrap().clone();
    let (ok, text, err) = model_info(&["unet_tiny", "--json"]);
    assert!(ok, "{err}");
    let alone = rows(&text);
    assert_eq!(alone.len(), 1);
    assert_eq!(alone[0]["parameters"], paired["parameters"]);
    assert_eq!(alone[0]["gflop_per_shape"], paired["gflop_per_shape"]);

    // a JSON file of the schema, wider: more parameters, and the table names it
    let dir = std::env::temp_dir().join(format!("qemesh-modelinfo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut cfg: serde_json::Value =
        serde_json::from_str(qemesh::testing::MICRO_UNET_CONFIG).unwrap();
    cfg["name"] = "unet_wide".into();
    let narrow = dir.join("narrow.json");
    std::fs::write(&narrow, cfg.to_string()).unwrap();
    let base = cfg["base_channels"].as_u64().unwrap();
    cfg["base_channels"] = (2 * base).into();
    let wide = dir.join("wide.json");
    std::fs::write(&wide, cfg.to_string()).unwrap();
    let count = |p: &std::path::Path| {
        let (ok, text, err) = model_info(&[p.to_str().unwrap(), "--latent", "4x4", "--json"]);
        assert!(ok, "{err}");
        rows(&text)[0]["parameters"].as_u64().unwrap()
    };
    assert!(count(&wide) > 3 * count(&narrow));
    let (ok, text, err) = model_info(&[wide.to_str().unwrap(), "--latent", "4x4"]);
    assert!(ok, "{err}");
    assert!(
        text.contains("U-Net config unet_wide on a 4 × 4³ latent"),
        "{text}"
    );

    // a latent the levels cannot halve, a bad --latent, a name that is neither kind
    let (ok, _, err) = model_info(&["unet_paper", "--latent", "8x6"]);
    assert!(!ok && err.contains("does not halve"), "{err}");
    let (ok, _, err) = model_info(&["unet_tiny", "--latent", "8x"]);
    assert!(!ok && err.contains("CHANNELSxSIDE"), "{err}");
    let (ok, _, err) = model_info(&["no-such-config"]);
    assert!(
        !ok && err.contains("neither a VAE config") && err.contains("nor a U-Net config"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
