//! `qemesh check` exit status (0 valid solid, 2 not, 1 error) and a closed stdout pipe
//! (`qemesh check M | head`) ending quietly instead of panicking.
use std::path::PathBuf;
use std::process::{Command, Stdio};

fn qemesh() -> Command {
    Command::new(env!("CARGO_BIN_EXE_qemesh"))
}

fn write_obj(name: &str, faces: &[[u32; 3]]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qemesh-ponq-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    let mut s = String::from("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n");
    for f in faces {
        s += &format!("f {} {} {}\n", f[0], f[1], f[2]);
    }
    std::fs::write(&path, s).unwrap();
    path
}

// outward tetrahedron (1-based OBJ indices)
const CLOSED: [[u32; 3]; 4] = [[1, 3, 2], [1, 2, 4], [2, 3, 4], [1, 4, 3]];

#[test]
fn check_exit_status_says_whether_the_mesh_is_a_valid_solid() {
    let closed = write_obj("closed.obj", &CLOSED);
    let open = write_obj("open.obj", &CLOSED[..3]);
    let inverted: Vec<[u32; 3]> = CLOSED.iter().map(|f| [f[0], f[2], f[1]]).collect();
    let inverted = write_obj("inverted.obj", &inverted);
    let status = |p: &PathBuf, json: bool| {
        let mut c = qemesh();
        c.arg("check").arg(p).stdout(Stdio::null());
        if json {
            c.arg("--json");
        }
        c.status().unwrap().code()
    };
    assert_eq!(status(&closed, false), Some(0));
    assert_eq!(status(&closed, true), Some(0));
    assert_eq!(status(&open, false), Some(3));
    assert_eq!(status(&open, true), Some(3));
    assert_eq!(status(&inverted, false), Some(3));
    let missing = closed.with_file_name("missing.obj");
    assert_eq!(status(&missing, false), Some(1));
    // a usage error is clap's 2, apart from "not a valid solid"
    let usage = qemesh()
        .arg("check")
        .arg(&closed)
        .arg("--no-such-flag")
        .stderr(Stdio::null())
        .status()
        .unwrap()
        .code();
    assert_eq!(usage, Some(2));
}

#[test]
fn check_into_a_closed_pipe_exits_cleanly() {
    let open = write_obj("open_pipe.obj", &CLOSED[..3]);
    for json in [false, true] {
        let mut c = qemesh();
        c.arg("check")
            .arg(&open)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if json {
            c.arg("--json");
        }
        let mut child = c.spawn().unwrap();
        // close the read end before the child writes (what `| head -0` does)
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!stderr.contains("panicked"), "stderr: {stderr}");
        // the verdict still comes through the status
        assert_eq!(out.status.code(), Some(3), "stderr: {stderr}");
    }
}
