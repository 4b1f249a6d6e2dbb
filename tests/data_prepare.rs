//! The prepare runner and the CLI: folders, a ShapeNet-style root, resumption, failures,
//! shards and their merge, splits, and `qemesh data synth` / `prepare` / `inspect`.
use qemesh::data::dataset::{read_meta_checked, ShapeRecord};
use qemesh::data::prepare::{hash_split, merge, run, PrepareOptions, RunOptions};
use qemesh::data::source::discover;
use qemesh::data::synth::{generate, Category};
use qemesh::data::targets::TargetOptions;
use qemesh::geometry::io::save_mesh;
use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("qemesh-data-prepare-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn opts(input: &Path, out: &Path) -> RunOptions {
    RunOptions {
        input: input.to_path_buf(),
        out: out.to_path_buf(),
        category: None,
        shard: (0, 1),
        jobs: 2,
        prepare: PrepareOptions {
            resolution: 16,
            samples: Some(4000),
            targets: TargetOptions {
                k: 2,
                occupancy_points: 500,
                ..Default::default()
            },
            ..Default::default()
        },
        split_lists: None,
        progress: false,
    }
}

fn lines(p: &Path) -> Vec<String> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(String::from)
        .collect()
}

#[test]
fn folder_resume_failures_and_splits() {
    let input = scratch("folder-in");
    let out = scratch("folder-out");
    std::fs::create_dir_all(input.join("sub")).unwrap();
    for s in 0..4 {
        save_mesh(
            &input.join(format!("sub/chair_{s}.obj")),
            &generate(Category::Chair, s),
        )
        .unwrap();
    }
    save_mesh(&input.join("table_0.ply"), &generate(Category::Table, 0)).unwrap();
    std::fs::write(
        input.join("broken.obj"),
        b"v 0 0 0\nv nan 1 0\nv 0 1 0\nf 1 2 3\n",
    )
    .unwrap();
    let o = opts(&input, &out);
    let first = run(&o).unwrap();
    assert_eq!((first.total, first.prepared, first.skipped), (6, 5, 0));
    assert_eq!(first.failures.len(), 1);
    assert!(
        first.failures[0].reason.contains("broken.obj")
            && first.failures[0].reason.contains("non-finite")
    );
    let rec = ShapeRecord::load(&out.join("sub__chair_2.safetensors")).unwrap();
    assert_eq!(rec.meta.shape_id, "sub/chair_2");
    assert_eq!(rec.meta.category.as_deref(), Some("chair"));
    assert_eq!(rec.sdf.len(), 17 * 17 * 17);
    // resuming skips finished shapes; a truncated file is redone
    let again = run(&o).unwrap();
    assert_eq!((again.prepared, again.skipped), (0, 5));
    let victim = out.join("sub__chair_1.safetensors");
    let bytes = std::fs::read(&victim).unwrap();
    std::fs::write(&victim, &bytes[..bytes.len() / 2]).unwrap();
    assert!(read_meta_checked(&victim).is_err());
    let third = run(&o).unwrap();
    assert_eq!((third.prepared, third.skipped), (1, 4));
    assert_eq!(
        ShapeRecord::load(&victim).unwrap(),
        ShapeRecord::load(&victim).unwrap()
    );
    assert_eq!(
        std::fs::read(&victim).unwrap(),
        bytes,
        "a redone shape is bit-identical (seeded by id)"
    );
    // changed settings are not skipped
    let mut o32 = o.clone();
    o32.prepare.resolution = 8;
    assert_eq!(run(&o32).unwrap().prepared, 5);
    // splits: every prepared shape in exactly one split, as the hash says
    let mut all = Vec::new();
    for split in ["train", "test", "val"] {
        for id in lines(&out.join(format!("{split}.txt"))) {
            assert_eq!(hash_split(&id), split);
            all.push(id);
        }
    }
    all.sort();
    assert_eq!(
        all,
        [
            "sub/chair_0",
            "sub/chair_1",
            "sub/chair_2",
            "sub/chair_3",
            "table_0"
        ]
    );
    // user split lists
    let lists = scratch("lists");
    std::fs::write(lists.join("train.txt"), "sub/chair_0\nchair_1\n").unwrap();
    std::fs::write(lists.join("test.txt"), "table_0\n").unwrap();
    let mut ol = o32.clone();
    ol.split_lists = Some(lists);
    run(&ol).unwrap();
    assert_eq!(
        lines(&out.join("train.txt")),
        ["sub/chair_0", "sub/chair_1"]
    );
    assert_eq!(lines(&out.join("test.txt")), ["table_0"]);
    assert!(lines(&out.join("val.txt")).is_empty());
}

#[test]
fn shapenet_root_category_filter_and_shards_merge() {
    let root = scratch("shapenet");
    let models = [
        ("03001627", "1a2b", Category::Chair),
        ("03001627", "3c4d", Category::Chair),
        ("03001627", "5e6f", Category::Chair),
        ("02691156", "7a8b", Category::Airplane),
    ];
    for (i, (synset, id, cat)) in models.iter().enumerate() {
        // the last one in the ShapeNet v2 layout
        let dir = if i == 3 {
            root.join(synset).join(id).join("models")
        } else {
            root.join(synset).join(id)
        };
        std::fs::create_dir_all(&dir).unwrap();
        let mut text = String::from("mtllib model.mtl\n"); // ShapeNet v1 style; the .mtl is absent
        text.push_str(&qemesh::geometry::io::obj_bytes(&generate(*cat, i as u64)));
        std::fs::write(
            dir.join(if i == 3 {
                "model_normalized.obj"
            } else {
                "model.obj"
            }),
            text,
        )
        .unwrap();
    }
    let chairs = discover(&root, Some(Category::Chair)).unwrap();
    assert_eq!(
        chairs.iter().map(|s| s.id.as_str()).collect::<Vec<_>>(),
        ["03001627/1a2b", "03001627/3c4d", "03001627/5e6f"]
    );
    assert_eq!(discover(&root, None).unwrap().len(), 4);
    let out = scratch("shapenet-out");
    let mut o = opts(&root, &out);
    o.category = Some(Category::Chair);
    o.jobs = 1;
    for i in 0..2 {
        o.shard = (i, 2);
        let s = run(&o).unwrap();
        assert_eq!(
            s.total,
            if i == 0 { 2 } else { 1 },
            "shape i goes to shard i mod 2"
        );
        assert!(out.join(format!("manifest.shard-{i}-of-2.json")).is_file());
        if i == 0 {
            let e = merge(&out, None).unwrap_err().to_string();
            assert!(e.contains("[1]"), "merge must name the missing shard: {e}");
        }
    }
    let (merged, shards) = merge(&out, None).unwrap();
    assert_eq!(shards, 2);
    assert_eq!(
        merged
            .shapes
            .iter()
            .map(|s| s.id.as_str())
            .collect::<Vec<_>>(),
        ["03001627/1a2b", "03001627/3c4d", "03001627/5e6f"]
    );
    let rec = ShapeRecord::load(&out.join("03001627__3c4d.safetensors")).unwrap();
    assert_eq!(rec.meta.category.as_deref(), Some("chair"));
    let n_split: usize = ["train", "test", "val"]
        .iter()
        .map(|s| lines(&out.join(format!("{s}.txt"))).len())
        .sum();
    assert_eq!(n_split, 3);
}

#[test]
fn cli_synth_prepare_inspect() {
    let exe = env!("CARGO_BIN_EXE_qemesh");
    let dir = scratch("cli");
    let shapes = dir.join("shapes");
    let st = std::process::Command::new(exe)
        .args([
            "data",
            "synth",
            "--category",
            "rifle",
            "--count",
            "2",
            "--seed",
            "5",
            "--out",
        ])
        .arg(&shapes)
        .status()
        .unwrap();
    assert!(st.success());
    let out = dir.join("ds");
    let res = std::process::Command::new(exe)
        .args([
            "prepare",
            "--resolution",
            "16",
            "--samples",
            "3000",
            "--occupancy-points",
            "300",
            "--k",
            "2",
            "--jobs",
            "2",
            "--input",
        ])
        .arg(&shapes)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(res.status.success(), "{err}");
    assert!(err.contains("2 prepared"), "{err}");
    let file = out.join("rifle_000005.safetensors");
    let res = std::process::Command::new(exe)
        .arg("inspect")
        .arg(&file)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&res.stdout);
    assert!(res.status.success());
    for needle in [
        "rifle_000005",
        "sdf              F32 [17, 17, 17]",
        "ponq.quadric_a",
        "cells.offsets",
    ] {
        assert!(
            text.contains(needle),
            "inspect output lacks '{needle}':\n{text}"
        );
    }
    // a bad category is a clear error, not a panic
    let res = std::process::Command::new(exe)
        .args(["data", "synth", "--category", "sofa", "--out"])
        .arg(&shapes)
        .output()
        .unwrap();
    assert!(
        !res.status.success() && String::from_utf8_lossy(&res.stderr).contains("unknown category")
    );
}
