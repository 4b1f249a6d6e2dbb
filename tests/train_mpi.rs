//! Data-parallel training over MPI (docs/distributed.md): `mpiexec -n 2 qemesh train vae`
//! at 2 shapes per rank against one process at batch 4 (every step's losses within 1e-4
//! relative, the final weights within 1e-5 of the largest weight), a split batch (3 ranks
//! at batch 4: shares of 2, 1 and 1 shapes), resume under 2 ranks and at another world
//! size, the diffusion trainer under 2 ranks, the refusal of a batch smaller than the
//! world, and a killed or stopped rank ending the job instead of hanging it. Built only
//! with the feature `mpi` (Cargo.toml's `required-features`); it needs `mpiexec`
//! (MPICH's or Open MPI's; `QEMESH_MPIEXEC` names another launcher).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use qemesh::data::synth::Category;
use qemesh::testing::{prepare_synth_dataset, temp_dir, MICRO_VAE_CONFIG};

const BIN: &str = env!("CARGO_BIN_EXE_qemesh");

/// Six shapes in train (an epoch of one batch of 4 and a reshuffle every step), one in test.
fn dataset() -> &'static PathBuf {
    static DATA: OnceLock<PathBuf> = OnceLock::new();
    DATA.get_or_init(|| {
        prepare_synth_dataset(
            "train-mpi",
            &[(Category::Chair, 5), (Category::Table, 2)],
            &[
                "chair_0", "chair_1", "chair_2", "chair_3", "table_0", "table_1",
            ],
            &["chair_4"],
            16,
            4000,
            800,
        )
    })
}

/// The micro VAE at batch 4 for 10 steps, checkpoints every 5.
fn config(dir: &Path) -> PathBuf {
    let mut cfg: serde_json::Value = serde_json::from_str(MICRO_VAE_CONFIG).unwrap();
    let t = &mut cfg["train"];
    t["batch"] = 4.into();
    t["max_steps"] = 10.into();
    t["checkpoint_every"] = 5.into();
    let path = dir.join("micro_b4.json");
    std::fs::write(&path, cfg.to_string()).unwrap();
    path
}

fn mpiexec() -> String {
    std::env::var("QEMESH_MPIEXEC").unwrap_or_else(|_| "mpiexec".into())
}

/// `qemesh train vae` on `ranks` ranks (0: one process, no launcher); stdout and stderr.
fn train(ranks: usize, cfg: &Path, out: &Path, extra: &[&str]) -> (bool, String) {
    let data = dataset();
    let mut args: Vec<String> = [
        "train",
        "vae",
        "--data",
        data.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--seed",
        "5",
        "--val-every",
        "1000",
        "--no-progress",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(extra.iter().map(|s| s.to_string()));
    let mut cmd = match ranks {
        0 => Command::new(BIN),
        n => {
            let mut c = Command::new(mpiexec());
            c.args(["-n", &n.to_string(), BIN]);
            c
        }
    };
    let o = cmd.args(&args).output().unwrap_or_else(|e| {
        panic!(
            "cannot run {} ({e}): this test needs an MPI launcher (apt-get install mpich; \
             QEMESH_MPIEXEC names another)",
            mpiexec()
        )
    });
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    (o.status.success(), text)
}

fn train_ok(ranks: usize, cfg: &Path, out: &Path, extra: &[&str]) {
    let (ok, text) = train(ranks, cfg, out, extra);
    assert!(
        ok,
        "train on {ranks} ranks into {} failed:\n{text}",
        out.display()
    );
}

/// log.csv as (step, every loss column) rows; the header's loss columns are 2..=8.
fn losses(run: &Path) -> Vec<(u64, Vec<f64>)> {
    columns(run, 1..8)
}

fn columns(run: &Path, cols: std::ops::Range<usize>) -> Vec<(u64, Vec<f64>)> {
    let text = std::fs::read_to_string(run.join("log.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let v = f[cols.clone()].iter().map(|x| x.parse().unwrap()).collect();
            (f[0].parse().unwrap(), v)
        })
        .collect()
}

fn weights(file: &Path) -> BTreeMap<String, Vec<f32>> {
    let ck = qemesh::nn::Checkpoint::read(file).unwrap();
    ck.tensors.into_iter().map(|(n, t)| (n, t.data)).collect()
}

/// Every step of `got` matches `want`'s step of the same number, each loss term within
/// 1e-4 relative (1e-9 absolute for terms near 0).
fn assert_same_losses(got: &[(u64, Vec<f64>)], want: &[(u64, Vec<f64>)], what: &str) {
    assert!(!got.is_empty(), "{what}: no steps logged");
    for (step, g) in got {
        let (_, w) = want
            .iter()
            .find(|(s, _)| s == step)
            .unwrap_or_else(|| panic!("{what}: step {step} is not in the reference"));
        for (i, (a, b)) in g.iter().zip(w).enumerate() {
            let tol = 1e-4 * b.abs() + 1e-9;
            assert!(
                (a - b).abs() <= tol,
                "{what}: step {step}, loss column {i}: {a} vs one process's {b}"
            );
        }
    }
}

/// Every tensor of the runs' `file` within 1e-5 of the largest weight's magnitude.
fn assert_same_weights(got: &Path, want: &Path, what: &str) {
    assert_same_tensors(got, want, "vae.safetensors", what)
}

fn assert_same_tensors(got: &Path, want: &Path, file: &str, what: &str) {
    let (g, w) = (weights(&got.join(file)), weights(&want.join(file)));
    assert_eq!(
        g.keys().collect::<Vec<_>>(),
        w.keys().collect::<Vec<_>>(),
        "{what}: names"
    );
    let largest = w.values().flatten().fold(0f32, |m, v| m.max(v.abs()));
    let mut worst = (0f32, String::new());
    for (name, a) in &g {
        let d = a
            .iter()
            .zip(&w[name])
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        if d > worst.0 {
            worst = (d, name.clone());
        }
    }
    assert!(
        worst.0 <= 1e-5 * largest,
        "{what}: {} differs by {} (largest weight {largest})",
        worst.1,
        worst.0
    );
}

#[test]
fn two_ranks_train_the_vae_as_one_process_does_and_resume() {
    let dir = temp_dir("train-mpi");
    let cfg = config(&dir);
    let single = dir.join("single");
    train_ok(0, &cfg, &single, &[]);
    let want = losses(&single);
    assert_eq!(want.len(), 10, "one process logged {want:?}");

    // 2 ranks at 2 shapes each: the same steps, rank 0 alone writing the run folder
    let dual = dir.join("dual");
    train_ok(2, &cfg, &dual, &[]);
    let got = losses(&dual);
    assert_eq!(
        got.len(),
        10,
        "2 ranks logged {} rows (one writer?)",
        got.len()
    );
    assert_same_losses(&got, &want, "2 ranks");
    assert_same_weights(&dual, &single, "2 ranks");
    let exchange = std::fs::read_to_string(dual.join("dist.csv")).unwrap();
    let rows: Vec<&str> = exchange.lines().skip(1).collect();
    assert_eq!(rows.len(), 10, "dist.csv: {exchange}");
    assert!(
        rows.iter().all(|r| r.split(',').nth(1) == Some("2")),
        "{exchange}"
    );
    let ck = qemesh::nn::Checkpoint::read(dual.join("checkpoints/last.safetensors")).unwrap();
    assert_eq!(ck.metadata.get("world_size").map(String::as_str), Some("2"));

    // stopped at step 5 and resumed on 2 ranks: steps 6..10 as the uninterrupted run
    let split = dir.join("split");
    train_ok(2, &cfg, &split, &["--stop-at", "5"]);
    let at5 = dir.join("split-at-5");
    copy_dir(&split, &at5);
    train_ok(2, &cfg, &split, &["--resume"]);
    let resumed = losses(&split);
    assert_eq!(resumed.len(), 10);
    assert_same_losses(&resumed, &want, "2 ranks, resumed at 5");
    assert_same_weights(&split, &single, "2 ranks, resumed at 5");

    // the data order and noise do not depend on the world size: one process continues
    // the 2-rank checkpoint as the uninterrupted run
    train_ok(0, &cfg, &at5, &["--resume"]);
    assert_same_losses(&losses(&at5), &want, "2 ranks to step 5, then one process");
    assert_same_weights(&at5, &single, "2 ranks to step 5, then one process");
}

#[test]
fn unequal_shares_are_weighted_exactly_and_a_batch_smaller_than_the_world_is_refused() {
    let dir = temp_dir("train-mpi-shares");
    let cfg = config(&dir);
    let single = dir.join("single");
    train_ok(0, &cfg, &single, &["--stop-at", "3"]);
    // 3 ranks at batch 4: shares of 2, 1 and 1 shapes, whose active-cell counts differ
    let three = dir.join("three");
    train_ok(3, &cfg, &three, &["--stop-at", "3"]);
    assert_same_losses(&losses(&three), &losses(&single), "3 ranks at batch 4");
    assert_same_weights(&three, &single, "3 ranks at batch 4");

    let (ok, text) = train(3, &cfg, &dir.join("small"), &["--batch", "2"]);
    assert!(!ok, "3 ranks at batch 2 were not refused:\n{text}");
    assert!(
        text.contains("--batch 2") && text.contains("3 ranks"),
        "the refusal does not say why:\n{text}"
    );
}

/// Eight seeded random latents of 4 × 4³ in two categories, as `train diffusion --latents`
/// reads them.
fn latent_cache(dir: &Path) -> PathBuf {
    use qemesh::model::latents::{file_hash, LatentCache, LatentStats};
    let (c, n, rows) = (4usize, 4usize, 8usize);
    let data = qemesh::testing::random_vec(23, rows * c * n * n * n, -1.0, 1.0);
    let stand_in = dir.join("vae-stand-in.txt");
    std::fs::write(&stand_in, "the latents' VAE").unwrap();
    let mut cache = LatentCache {
        path: Default::default(),
        channels: c,
        side: n,
        stats: LatentStats::of(&data, rows, c).unwrap(),
        data,
        shape_ids: (0..rows).map(|i| format!("shape_{i}")).collect(),
        categories: (0..rows)
            .map(|i| Some(["chair", "table"][i % 2].to_string()))
            .collect(),
        vae_hash: file_hash(&stand_in).unwrap(),
    };
    let out = dir.join("latents");
    cache.save(&out).unwrap();
    out
}

#[test]
fn two_ranks_train_the_conditional_unet_as_one_process_does() {
    let dir = temp_dir("train-mpi-unet");
    let latents = latent_cache(&dir);
    let mut cfg: serde_json::Value =
        serde_json::from_str(qemesh::testing::MICRO_UNET_CONFIG).unwrap();
    cfg["train"]["batch"] = 4.into();
    cfg["train"]["max_steps"] = 6.into();
    cfg["train"]["checkpoint_every"] = 6.into();
    let cfg_path = dir.join("unet_b4.json");
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let run = |ranks: usize, out: &Path| {
        let args = [
            "train",
            "diffusion",
            "--latents",
            latents.to_str().unwrap(),
            "--config",
            cfg_path.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--seed",
            "4",
            "--conditional",
            "--no-progress",
        ];
        let mut cmd = match ranks {
            0 => Command::new(BIN),
            n => {
                let mut c = Command::new(mpiexec());
                c.args(["-n", &n.to_string(), BIN]);
                c
            }
        };
        let o = cmd.args(args).output().unwrap();
        assert!(
            o.status.success(),
            "train diffusion on {ranks} ranks: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    };
    let (single, dual) = (dir.join("single"), dir.join("dual"));
    run(0, &single);
    run(2, &dual);
    let want = columns(&single, 1..2);
    assert_eq!(want.len(), 6);
    assert_same_losses(&columns(&dual, 1..2), &want, "U-Net on 2 ranks");
    // the live weights (with dropout, timesteps, labels and noise drawn per row) and the
    // weight average
    let last = "checkpoints/last.safetensors";
    assert_same_tensors(&dual, &single, last, "U-Net on 2 ranks");
    assert_same_tensors(
        &dual,
        &single,
        "diffusion.safetensors",
        "U-Net average, 2 ranks",
    );
}

/// The pid of rank `rank` of a job training into `out` (MPICH's PMI_RANK, Open MPI's
/// OMPI_COMM_WORLD_RANK), found in /proc.
fn rank_pid(out: &Path, rank: usize) -> Option<u32> {
    let out = out.to_str().unwrap();
    let marks = [
        format!("PMI_RANK={rank}"),
        format!("OMPI_COMM_WORLD_RANK={rank}"),
    ];
    std::fs::read_dir("/proc").ok()?.find_map(|e| {
        let pid: u32 = e.ok()?.file_name().to_str()?.parse().ok()?;
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
        let cmd = String::from_utf8_lossy(&cmd);
        if !cmd.contains(out) || !cmd.contains("train") || cmd.contains("mpiexec") {
            return None;
        }
        let env = std::fs::read(format!("/proc/{pid}/environ")).ok()?;
        let env = String::from_utf8_lossy(&env);
        env.split('\0')
            .any(|v| marks.iter().any(|m| v == m))
            .then_some(pid)
    })
}

/// Start a long 2-rank run into `out`, wait for its second step, send `signal` to rank 1
/// and return how the job ended (it must end within a minute): (success, stderr).
fn signal_rank_one(dir: &Path, out: &Path, signal: &str) -> (bool, String) {
    let mut cfg: serde_json::Value = serde_json::from_str(MICRO_VAE_CONFIG).unwrap();
    cfg["train"]["batch"] = 4.into();
    cfg["train"]["max_steps"] = 100_000.into();
    cfg["train"]["checkpoint_every"] = 100_000.into();
    let cfg_path = dir.join(format!("long-{signal}.json"));
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let mut child = Command::new(mpiexec())
        .args([
            "-n",
            "2",
            BIN,
            "train",
            "vae",
            "--data",
            dataset().to_str().unwrap(),
        ])
        .args([
            "--config",
            cfg_path.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .args(["--val-every", "1000000", "--no-progress"])
        // long enough that two ranks compiling their pipelines on a loaded 2-core machine
        // do not drift apart by that much before step 2, short enough to keep the test quick
        .env("QEMESH_MPI_TIMEOUT", "15")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    let steps = || {
        std::fs::read_to_string(out.join("log.csv"))
            .map_or(0, |t| t.lines().count().saturating_sub(1))
    };
    while steps() < 2 {
        assert!(
            started.elapsed().as_secs() < 180 && child.try_wait().unwrap().is_none(),
            "the 2-rank run did not reach step 2"
        );
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    let pid = rank_pid(out, 1).expect("rank 1's process");
    let sent = Command::new("kill")
        .args([&format!("-{signal}"), &pid.to_string()])
        .status();
    assert!(sent.unwrap().success(), "kill -{signal} {pid}");
    let signalled = std::time::Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if signalled.elapsed().as_secs() > 60 {
            let _ = child.kill();
            let _ = Command::new("kill")
                .args(["-KILL", &pid.to_string()])
                .status();
            panic!("the job still runs 60 s after rank 1 got SIG{signal}: a hang");
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    (status.success(), err)
}

#[test]
fn a_dead_or_stuck_rank_ends_the_job_instead_of_hanging_it() {
    let dir = temp_dir("train-mpi-fail");
    // killed: the launcher ends the other rank
    let (ok, err) = signal_rank_one(&dir, &dir.join("killed"), "KILL");
    assert!(!ok, "the job succeeded after rank 1 was killed:\n{err}");
    // stopped (a hang): rank 0's watchdog gives up after QEMESH_MPI_TIMEOUT and says why
    let (ok, err) = signal_rank_one(&dir, &dir.join("stopped"), "STOP");
    assert!(!ok, "the job succeeded with rank 1 stopped:\n{err}");
    assert!(
        err.contains("did not join the gradient sum within 15 s"),
        "no watchdog message:\n{err}"
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}
