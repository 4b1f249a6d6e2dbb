//! `qemesh sample --shard I/N`: the shards of a `--count` run together write the unsharded
//! run's meshes, byte for byte and under the same names (the micro bundle, conditional on
//! two categories that cycle by sample id; a few DDIM steps keep it to seconds), and a
//! shard that would hold no sample is refused.
use std::collections::BTreeMap;
use std::path::Path;

use clap::Parser;
use qemesh::cli::{sample, Cli, Command};
use qemesh::testing::{gpu, micro_bundle, temp_dir};

fn args(bundle: &Path, out: &Path, extra: &[&str]) -> sample::SampleArgs {
    let mut argv: Vec<String> = [
        "qemesh",
        "sample",
        "--weights",
        bundle.to_str().unwrap(),
        "--count",
        "5",
        "--batch",
        "2",
        "--steps",
        "3",
        "--seed",
        "9",
        "--no-progress",
        "--no-contact-sheet",
        "--out",
        out.to_str().unwrap(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    argv.extend(extra.iter().map(|s| s.to_string()));
    match Cli::try_parse_from(argv).unwrap().command {
        Command::Sample(a) => a,
        other => panic!("parsed as {other:?}"),
    }
}

/// Every mesh file of `dir` by name.
fn meshes(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "obj"))
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            (name, std::fs::read(&p).unwrap())
        })
        .collect()
}

#[test]
fn the_union_of_shards_is_the_unsharded_run_byte_for_byte() {
    let bundle = micro_bundle("sample-shard", &["chair", "table"]);
    let dir = temp_dir("sample-shard-out");
    let (whole, shards) = (dir.join("whole"), dir.join("shards"));
    let all = sample::run_with(gpu(), &args(&bundle, &whole, &[])).unwrap();
    assert_eq!(all.samples.len(), 5);
    let mut ids = Vec::new();
    for shard in ["0/3", "1/3", "2/3"] {
        let r = sample::run_with(gpu(), &args(&bundle, &shards, &["--shard", shard])).unwrap();
        let (i, _) = shard.split_once('/').unwrap();
        let i: u64 = i.parse().unwrap();
        assert!(
            r.samples.iter().all(|s| s.stats.id % 3 == i),
            "shard {shard}"
        );
        ids.extend(r.samples.iter().map(|s| s.stats.id));
        let json = shards.join(format!("samples.shard-{i}-of-3.json"));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(v["shard"]["of_count"], 5, "{json:?}");
        // the category of a sample is that of its id, as in the unsharded run
        for row in v["samples"].as_array().unwrap() {
            let id = row["id"].as_u64().unwrap() as usize;
            let want = serde_json::to_value(&all.samples[id].stats).unwrap();
            assert_eq!(row["category"], want["category"], "sample {id}");
        }
    }
    ids.sort();
    assert_eq!(ids, vec![0, 1, 2, 3, 4]);
    let (a, b) = (meshes(&whole), meshes(&shards));
    assert!(!a.is_empty(), "the unsharded run wrote no mesh");
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "the shards wrote other files than the unsharded run"
    );
    for (name, bytes) in &a {
        assert!(
            bytes == &b[name],
            "{name} differs between the shards and the whole run"
        );
    }
    assert!(
        !shards.join("samples.json").exists(),
        "a shard wrote the run's samples.json"
    );

    let e = sample::run_with(
        gpu(),
        &args(&bundle, &dir.join("empty"), &["--shard", "5/6"]),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("--shard 5/6") && e.contains("--count 5"), "{e}");
}
