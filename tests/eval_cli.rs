//! The `qemesh eval` binary: prints the paper-style table, writes the JSON, rejects bad flags.
use qemesh::data::synth::Category;
use qemesh::testing::{temp_dir, write_synth_meshes};
use std::process::Command;

#[test]
fn eval_prints_the_table_and_writes_json() {
    let root = temp_dir("eval-cli");
    let (gen, refs) = (root.join("gen"), root.join("ref"));
    write_synth_meshes(&gen, Category::Table, "a", 0..3);
    write_synth_meshes(&refs, Category::Table, "b", 10..13);
    let json = root.join("report.json");
    let out = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .args([
            "eval",
            "--generated",
            gen.to_str().unwrap(),
            "--reference",
            refs.to_str().unwrap(),
        ])
        .args([
            "--metrics",
            "cd,emd,jsd,mesh",
            "--points",
            "128",
            "--no-cache",
            "--json",
            json.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for row in [
        "MMD",
        "COV",
        "1-NNA",
        "JSD",
        "Watertight",
        "Self-intersection",
    ] {
        assert!(stdout.contains(row), "missing {row} in\n{stdout}");
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert!(report["mmd_cd"].as_f64().unwrap() > 0.0);
    assert!(report["mmd_lfd"].is_null(), "not asked for");
    assert_eq!(report["protocol"]["points"], 128);
    assert!(
        !gen.join(".qemesh-eval-cache").exists(),
        "--no-cache writes no cache"
    );

    let bad = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .args([
            "eval",
            "--generated",
            gen.to_str().unwrap(),
            "--reference",
            refs.to_str().unwrap(),
            "--metrics",
            "cd,fid",
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown metric \"fid\""));
    std::fs::remove_dir_all(&root).unwrap();
}
