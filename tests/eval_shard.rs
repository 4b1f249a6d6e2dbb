//! `qemesh eval --shard I/N --partials DIR` and `--merge`: the merged report equals the
//! unsharded one number for number (the shards' matrix entries are the whole run's, bit
//! for bit), and a merge with a shard missing or computed for other settings is refused.
use qemesh::data::synth::Category;
use qemesh::testing::{temp_dir, write_synth_meshes};
use std::path::Path;
use std::process::Command;

fn eval(gen: &Path, refs: &Path, extra: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .args(["eval", "--generated", gen.to_str().unwrap()])
        .args(["--reference", refs.to_str().unwrap()])
        .args([
            "--metrics",
            "cd,emd,lfd,jsd,mesh",
            "--points",
            "128",
            "--no-cache",
        ])
        .args(extra)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

fn report(path: &Path) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let p = v["protocol"].as_object_mut().unwrap();
    // how long it took and where the matrices came from are all that may differ
    p.remove("timings_s");
    p.remove("matrices");
    v
}

#[test]
fn merged_shards_report_what_one_run_reports() {
    let root = temp_dir("eval-shard");
    let (gen, refs, parts) = (root.join("gen"), root.join("ref"), root.join("partials"));
    write_synth_meshes(&gen, Category::Table, "a", 0..4);
    write_synth_meshes(&refs, Category::Chair, "b", 0..3);
    let whole = root.join("whole.json");
    let (ok, text) = eval(&gen, &refs, &["--json", whole.to_str().unwrap()]);
    assert!(ok, "{text}");
    let p = parts.to_str().unwrap();
    for shard in ["0/3", "2/3"] {
        let (ok, text) = eval(&gen, &refs, &["--shard", shard, "--partials", p]);
        assert!(ok, "shard {shard}: {text}");
        assert!(text.contains("wrote"), "{text}");
    }
    // a shard missing: refused, naming it
    let (ok, text) = eval(&gen, &refs, &["--merge", "--partials", p]);
    assert!(!ok && text.contains("shard 1/3 is missing"), "{text}");
    let (ok, text) = eval(&gen, &refs, &["--shard", "1/3", "--partials", p]);
    assert!(ok, "{text}");
    let merged = root.join("merged.json");
    let (ok, text) = eval(
        &gen,
        &refs,
        &[
            "--merge",
            "--partials",
            p,
            "--json",
            merged.to_str().unwrap(),
        ],
    );
    assert!(ok, "{text}");
    let (a, b) = (report(&whole), report(&merged));
    assert!(
        a["mmd_cd"].as_f64().unwrap() > 0.0 && a["mmd_lfd"].as_f64().is_some(),
        "{a}"
    );
    assert_eq!(a, b, "the merged report differs from the unsharded one");

    // partials of other settings are not merged into this evaluation
    let out = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .args(["eval", "--generated", gen.to_str().unwrap()])
        .args(["--reference", refs.to_str().unwrap()])
        .args([
            "--metrics",
            "cd,emd,lfd,jsd,mesh",
            "--points",
            "64",
            "--no-cache",
        ])
        .args(["--merge", "--partials", p])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("another evaluation"),
        "{e}"
    );
}
