//! Host batch collation and the background loader, on a small dataset prepared here
//! with the library (five synthetic shapes at 16³).
use qemesh::data::batch::{BatchOptions, HostBatch, Loader, LoaderPosition, SplitData};
use qemesh::data::dataset::ShapeRecord;
use qemesh::data::prepare::{run, PrepareOptions, RunOptions};
use qemesh::data::synth::{generate, Category};
use qemesh::data::targets::TargetOptions;
use qemesh::geometry::io::save_mesh;
use qemesh::geometry::Grid;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

/// The train split, as `prepare` writes it (sorted by id).
const TRAIN: [&str; 5] = ["car_2", "chair_0", "chair_3", "rifle_4", "table_1"];

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qemesh-data-batch-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn prepare_opts(input: &Path, out: &Path, resolution: usize, lists: &Path) -> RunOptions {
    RunOptions {
        input: input.to_path_buf(),
        out: out.to_path_buf(),
        category: None,
        shard: (0, 1),
        jobs: 2,
        prepare: PrepareOptions {
            resolution,
            // wider than the model's ±4h band, so that the input clamping shows
            truncation_cells: 6.0,
            samples: Some(3000),
            targets: TargetOptions {
                k: 2,
                occupancy_points: 600,
                ..Default::default()
            },
            ..Default::default()
        },
        split_lists: Some(lists.to_path_buf()),
        progress: false,
    }
}

/// The shapes as OBJ files, the split lists (five in train, one in test, val empty) and
/// the prepared 16³ dataset; made once per test process.
fn dataset() -> &'static (PathBuf, PathBuf, PathBuf) {
    static DATA: OnceLock<(PathBuf, PathBuf, PathBuf)> = OnceLock::new();
    DATA.get_or_init(|| {
        let input = scratch("shapes");
        let cats = [
            Category::Chair,
            Category::Table,
            Category::Car,
            Category::Chair,
            Category::Rifle,
            Category::Airplane,
        ];
        for (s, cat) in cats.iter().enumerate() {
            save_mesh(
                &input.join(format!("{cat}_{s}.obj")),
                &generate(*cat, s as u64),
            )
            .unwrap();
        }
        let lists = scratch("lists");
        std::fs::write(lists.join("train.txt"), TRAIN.join("\n")).unwrap();
        std::fs::write(lists.join("test.txt"), "airplane_5\n").unwrap();
        let out = scratch("ds16");
        let s = run(&prepare_opts(&input, &out, 16, &lists)).unwrap();
        assert_eq!(s.prepared, 6, "{:?}", s.failures);
        (input, lists, out)
    })
}

fn open_train() -> Arc<SplitData> {
    Arc::new(SplitData::open(&dataset().2, "train").unwrap())
}

fn opts(batch: usize, shuffle: bool, drop_last: bool) -> BatchOptions {
    BatchOptions {
        batch,
        surface_samples: 700,
        occupancy_points: 250,
        seed: 11,
        shuffle,
        drop_last,
        occupancy_at_centres: false,
    }
}

fn pos(epoch: u64, batch_in_epoch: u64) -> LoaderPosition {
    LoaderPosition {
        epoch,
        batch_in_epoch,
    }
}

/// Checks one batch against the records it was drawn from.
fn check_against_records(data: &SplitData, o: &BatchOptions, hb: &HostBatch) {
    let n = data.grid_n();
    let grid = Grid::new(n);
    let band = 4.0 * grid.h();
    let corners = (n + 1).pow(3);
    assert_eq!(hb.sdf.len(), hb.batch * corners);
    assert_eq!(hb.occupancy.len(), hb.batch * n * n * n);
    assert_eq!(hb.occ_points.len(), hb.batch * o.occupancy_points * 3);
    assert_eq!(hb.occ_targets.len(), hb.batch * o.occupancy_points);
    assert_eq!(hb.sample_points.len(), hb.sample_normals.len());
    // cells: ordered by (b, cell), contiguous, covering every drawn sample exactly once
    let mut next_first = 0u32;
    for w in hb.cells.windows(2) {
        assert!((w[0][0], w[0][1]) < (w[1][0], w[1][1]), "{:?}", w);
    }
    for c in &hb.cells {
        assert_eq!(c[2], next_first);
        assert!(c[3] > 0);
        next_first += c[3];
    }
    assert_eq!(next_first as usize, hb.sample_points.len());
    for (b, id) in hb.shape_ids.iter().enumerate() {
        let rec: &ShapeRecord = data
            .records()
            .iter()
            .find(|r| &r.meta.shape_id == id)
            .unwrap();
        // SDF: clamped to ±4h, divided by 4h
        let sdf = &hb.sdf[b * corners..(b + 1) * corners];
        let mut clamped = 0;
        for (&got, &raw) in sdf.iter().zip(&rec.sdf) {
            let want = (raw as f64).clamp(-band, band) / band;
            assert!((got as f64 - want).abs() < 1e-6, "{got} vs {want}");
            assert!(got.abs() <= 1.0);
            clamped += (raw.abs() as f64 > band * 1.01) as usize;
        }
        assert!(clamped > 0, "the 6-cell file has values beyond 4h");
        for (&got, &o) in hb.occupancy[b * n * n * n..(b + 1) * n * n * n]
            .iter()
            .zip(&rec.occupancy)
        {
            assert_eq!(got, o as f32);
        }
        // samples: each lies in its cell, is one of that cell's stored samples, none twice
        let mine: Vec<&[u32; 4]> = hb.cells.iter().filter(|c| c[0] == b as u32).collect();
        let drawn: u32 = mine.iter().map(|c| c[3]).sum();
        assert_eq!(
            drawn as usize,
            o.surface_samples.min(rec.sample_points.len())
        );
        let mut used = HashSet::new();
        for c in mine {
            let coords = grid.cell_coords(c[1] as usize);
            let slot = rec.cells.binary_search(&c[1]).expect("an active cell");
            let stored = rec.cell_offsets[slot] as usize..rec.cell_offsets[slot + 1] as usize;
            for s in c[2]..c[2] + c[3] {
                let p = hb.sample_points[s as usize];
                let wide = glam::DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                assert_eq!(grid.cell_of(wide).unwrap(), coords, "sample {s} at {wide}");
                let hit = stored
                    .clone()
                    .find(|&r| {
                        !used.contains(&r)
                            && rec.sample_normals[r] == hb.sample_normals[s as usize]
                            && (0..3).all(|a| (rec.sample_points[r][a] - p[a]).abs() < 1e-6)
                    })
                    .unwrap_or_else(|| panic!("sample {s} is not a stored sample of its cell"));
                used.insert(hit);
            }
        }
        // occupancy points: distinct stored rows with their targets
        let p = o.occupancy_points;
        let mut rows = HashSet::new();
        for q in 0..p {
            let at = (b * p + q) * 3;
            let pt = [
                hb.occ_points[at],
                hb.occ_points[at + 1],
                hb.occ_points[at + 2],
            ];
            let r = rec
                .occ_points
                .iter()
                .enumerate()
                .position(|(r, x)| *x == pt && !rows.contains(&r))
                .expect("a stored occupancy point");
            rows.insert(r);
            assert_eq!(hb.occ_targets[b * p + q], rec.occ_targets[r] as f32);
        }
    }
}

#[test]
fn a_batch_is_the_records_subsampled_and_scaled() {
    let data = open_train();
    assert_eq!((data.len(), data.grid_n(), data.k()), (5, 16, 2));
    let ids: Vec<&str> = data
        .records()
        .iter()
        .map(|r| r.meta.shape_id.as_str())
        .collect();
    assert_eq!(ids, TRAIN, "records follow the split list's order");
    let o = opts(3, false, false);
    let hb = data.collate(&o, pos(0, 0)).unwrap();
    assert_eq!(
        (hb.batch, hb.grid_n, hb.k, hb.occ_per_shape),
        (3, 16, 2, 250)
    );
    assert_eq!(hb.shape_ids, &TRAIN[..3], "no shuffle: the list's order");
    check_against_records(&data, &o, &hb);
    // a shuffled batch, and the last, partial batch
    let o = opts(3, true, false);
    let last = data.collate(&o, pos(2, 1)).unwrap();
    assert_eq!(last.batch, 2);
    check_against_records(&data, &o, &last);
    // more samples asked than stored: every stored sample, in the file's order
    let all = BatchOptions {
        surface_samples: 1 << 20,
        ..opts(1, false, true)
    };
    let hb = data.collate(&all, pos(0, 1)).unwrap();
    let rec = &data.records()[1];
    assert_eq!(hb.shape_ids, [TRAIN[1]]);
    assert_eq!(hb.sample_points.len(), rec.sample_points.len());
    assert_eq!(hb.cells.len(), rec.cells.len());
    for (c, cell) in hb.cells.iter().enumerate() {
        assert_eq!(
            [cell[1], cell[2], cell[3]],
            [
                rec.cells[c],
                rec.cell_offsets[c],
                rec.cell_offsets[c + 1] - rec.cell_offsets[c]
            ]
        );
    }
    check_against_records(&data, &all, &hb);
}

#[test]
fn occupancy_queries_can_sit_at_their_cell_centres() {
    // The same draw as without the option, each point moved to its cell's centre, the
    // targets untouched (the target is the cell's).
    let data = open_train();
    let plain = opts(2, true, false);
    let centred = BatchOptions {
        occupancy_at_centres: true,
        ..plain.clone()
    };
    let a = data.collate(&plain, pos(1, 0)).unwrap();
    let b = data.collate(&centred, pos(1, 0)).unwrap();
    assert_eq!(a.occ_targets, b.occ_targets);
    assert_eq!(a.sample_points, b.sample_points);
    let n = data.grid_n();
    let h = 2.0 / n as f64;
    let mut moved = 0;
    for (p, q) in a.occ_points.chunks(3).zip(b.occ_points.chunks(3)) {
        for axis in 0..3 {
            let cell = (((p[axis] as f64 + 1.0) / h).floor().max(0.0) as usize).min(n - 1);
            let centre = -1.0 + (cell as f64 + 0.5) * h;
            assert!(
                (q[axis] as f64 - centre).abs() < 1e-6,
                "point {p:?} -> {q:?}: axis {axis} is not the centre {centre} of cell {cell}"
            );
            moved += (p[axis] != q[axis]) as usize;
        }
    }
    assert!(
        moved > a.occ_points.len() / 2,
        "the option moved only {moved} coordinates"
    );
}

#[test]
fn batches_are_deterministic_by_position_and_reshuffled_per_epoch() {
    let data = open_train();
    let o = opts(2, true, true);
    assert_eq!(data.batches_per_epoch(&o), 2);
    assert_eq!(data.batches_per_epoch(&opts(2, true, false)), 3);
    let a = data.collate(&o, pos(3, 1)).unwrap();
    let _ = data.collate(&o, pos(0, 0)).unwrap();
    assert_eq!(a, data.collate(&o, pos(3, 1)).unwrap());
    // the loader gives the same stream, with drop_last: 2 batches per epoch
    let mut loader = Loader::new(data.clone(), o.clone(), pos(0, 0), 2);
    let mut seen = Vec::new();
    for want in [pos(0, 0), pos(0, 1), pos(1, 0), pos(1, 1), pos(2, 0)] {
        let hb = loader.next().unwrap();
        assert_eq!(hb.position, want);
        assert_eq!(hb, data.collate(&o, want).unwrap());
        seen.push(hb);
    }
    assert_eq!(loader.position(), pos(2, 1));
    drop(loader);
    // resuming at a saved position continues exactly, inline (prefetch 0) too
    for prefetch in [0, 3] {
        let mut resumed = Loader::new(data.clone(), o.clone(), pos(1, 1), prefetch);
        assert_eq!(resumed.next().unwrap(), seen[3]);
        assert_eq!(resumed.next().unwrap(), seen[4]);
    }
    // every epoch visits each shape once in some order, and the orders change
    let full = opts(5, true, false);
    let mut orders = HashSet::new();
    for e in 0..6 {
        let hb = data.collate(&full, pos(e, 0)).unwrap();
        let mut sorted = hb.shape_ids.clone();
        sorted.sort();
        let mut want: Vec<String> = TRAIN.iter().map(|s| s.to_string()).collect();
        want.sort();
        assert_eq!(sorted, want);
        orders.insert(hb.shape_ids);
    }
    assert!(orders.len() >= 4, "{} distinct orders of 6", orders.len());
    // a shape's draws change with the epoch, without shuffling too
    let fixed = opts(5, false, false);
    let (e0, e1) = (
        data.collate(&fixed, pos(0, 0)).unwrap(),
        data.collate(&fixed, pos(1, 0)).unwrap(),
    );
    assert_eq!(e0.shape_ids, e1.shape_ids);
    assert_eq!(e0.sdf, e1.sdf);
    assert_ne!(e0.sample_points, e1.sample_points);
    assert_ne!(e0.occ_points, e1.occ_points);
    // and with the seed
    let other = BatchOptions { seed: 12, ..fixed };
    assert_ne!(
        data.collate(&other, pos(0, 0)).unwrap().sample_points,
        e0.sample_points
    );
    // without drop_last the last batch holds the remainder
    let mut loader = Loader::new(data.clone(), opts(2, true, false), pos(0, 0), 1);
    let sizes: Vec<usize> = (0..4).map(|_| loader.next().unwrap().batch).collect();
    assert_eq!(sizes, [2, 2, 1, 2]);
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

fn open_err(dir: &Path, split: &str) -> String {
    SplitData::open(dir, split).unwrap_err().to_string()
}

#[test]
fn errors_name_the_file_and_the_problem() {
    let (input, lists, ds) = dataset();
    let has = |e: &str, parts: &[&str]| {
        for p in parts {
            assert!(e.contains(p), "'{e}' lacks '{p}'");
        }
    };
    let nowhere = std::env::temp_dir().join("qemesh-data-batch-no-such-folder");
    has(
        &open_err(&nowhere, "train"),
        &["no-such-folder", "not found"],
    );
    has(&open_err(ds, "training"), &["unknown split 'training'"]);
    has(&open_err(ds, "val"), &["val.txt", "split 'val' is empty"]);
    let dir = scratch("broken");
    copy_dir(ds, &dir);
    std::fs::remove_file(dir.join("test.txt")).unwrap();
    has(
        &open_err(&dir, "test"),
        &["test.txt", "no 'test' split list"],
    );
    // a shape file of another resolution among the 16³ ones
    let ds8 = scratch("ds8");
    let mut o8 = prepare_opts(input, &ds8, 8, lists);
    o8.prepare.samples = Some(500);
    run(&o8).unwrap();
    std::fs::copy(ds8.join("car_2.safetensors"), dir.join("car_2.safetensors")).unwrap();
    has(
        &open_err(&dir, "train"),
        &["car_2.safetensors", "resolution 8", "mixed resolutions"],
    );
    // a shape the manifest does not know
    std::fs::write(dir.join("train.txt"), "chair_0\nsofa_9\n").unwrap();
    has(&open_err(&dir, "train"), &["train.txt", "'sofa_9'"]);
    // a manifest of an older format
    let manifest = dir.join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let v = qemesh::data::dataset::FORMAT_VERSION;
    std::fs::write(
        &manifest,
        text.replacen(
            &format!("\"format_version\": {v}"),
            "\"format_version\": 1",
            1,
        ),
    )
    .unwrap();
    has(
        &open_err(&dir, "train"),
        &[
            "manifest.json",
            "format version 1",
            "prepare the dataset again",
        ],
    );
    std::fs::remove_file(&manifest).unwrap();
    has(
        &open_err(&dir, "train"),
        &["manifest.json", "no manifest.json"],
    );
    // options the split cannot serve come out of the loader, which then stays stopped
    let data = open_train();
    let mut o = opts(6, true, true);
    let mut loader = Loader::new(data.clone(), o.clone(), pos(0, 0), 2);
    has(
        &loader.next().unwrap_err().to_string(),
        &["5 shapes", "fewer than one batch of 6"],
    );
    assert!(loader.next().is_err());
    o = BatchOptions {
        occupancy_points: 601,
        ..opts(2, true, true)
    };
    has(
        &data.collate(&o, pos(0, 0)).unwrap_err().to_string(),
        &["601 occupancy points", "only 600"],
    );
    has(
        &data
            .collate(&opts(2, true, true), pos(0, 2))
            .unwrap_err()
            .to_string(),
        &["past the end of an epoch (2 batches)"],
    );
}
