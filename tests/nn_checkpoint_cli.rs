//! `qemesh checkpoint-info`: lists config, metadata and tensors, counts non-finite values,
//! and fails with the file named for a broken checkpoint.
use std::collections::BTreeMap;
use std::process::Command;

use qemesh::nn::checkpoint;

fn run(args: &[&std::ffi::OsStr]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .arg("checkpoint-info")
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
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
