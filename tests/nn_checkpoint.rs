//! safetensors checkpoints: round trip with config and metadata, PyTorch-convention files
//! built byte by byte, and a clear error (naming file and tensor) for each broken input.
use std::collections::BTreeMap;
use std::path::PathBuf;

use qemesh::nn::checkpoint::{self, Checkpoint};
use qemesh::tensor::{Parameter, Tensor};
use qemesh::testing::{gpu, random_vec};
use qemesh::Error;

fn scratch_dir(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qemesh-ckpt-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A tiny model in PyTorch layouts: Conv3d(3→4, k3) weight [out, in, kd, kh, kw] and bias,
/// Linear(7→5) weight [out, in] and bias.
const MODEL: [(&str, &[usize]); 4] = [
    ("enc.conv.weight", &[4, 3, 3, 3, 3]),
    ("enc.conv.bias", &[4]),
    ("head.fc.weight", &[5, 7]),
    ("head.fc.bias", &[5]),
];

fn model(seed: u64) -> Vec<Parameter> {
    MODEL
        .iter()
        .enumerate()
        .map(|(i, (name, shape))| {
            let n = shape.iter().product();
            Parameter::new(
                gpu(),
                *name,
                shape,
                &random_vec(seed + i as u64, n, -1.0, 1.0),
            )
            .unwrap()
        })
        .collect()
}

fn zeros_model() -> Vec<Parameter> {
    MODEL
        .iter()
        .map(|(name, shape)| {
            let n: usize = shape.iter().product();
            Parameter::new(gpu(), *name, shape, &vec![0.0; n]).unwrap()
        })
        .collect()
}

fn refs(ps: &[Parameter]) -> Vec<&Parameter> {
    ps.iter().collect()
}

fn metadata() -> BTreeMap<String, String> {
    BTreeMap::from([
        ("step".to_string(), "1234".to_string()),
        ("latent_min".to_string(), "[-1.5, -2.0]".to_string()),
    ])
}

const CONFIG: &str = r#"{"name": "tiny", "grid_n": 32, "k": 2}"#;

fn saved_model(dir: &std::path::Path) -> (PathBuf, Vec<Parameter>) {
    let path = dir.join("model.safetensors");
    let ps = model(10);
    checkpoint::save_parameters(&path, &refs(&ps), CONFIG, &metadata()).unwrap();
    (path, ps)
}

/// The error message, asserting it is a BadFile naming `path`.
fn bad_file_message(err: Error, path: &std::path::Path) -> String {
    let msg = err.to_string();
    match &err {
        Error::BadFile { path: p, .. } => assert_eq!(p, path, "{msg}"),
        other => panic!("expected a BadFile error, got {other:?}"),
    }
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    msg
}

#[test]
fn round_trip_keeps_values_shapes_config_and_metadata() {
    let dir = scratch_dir("roundtrip");
    let (path, ps) = saved_model(&dir);
    let ck = Checkpoint::read(&path).unwrap();
    assert_eq!(ck.config.as_deref(), Some(CONFIG));
    assert_eq!(ck.config_json().unwrap()["grid_n"], 32);
    assert_eq!(ck.metadata, metadata());
    for p in &ps {
        let t = &ck.tensors[p.name()];
        assert_eq!(t.shape, p.shape());
        assert_eq!(t.dtype, "F32");
        assert_eq!(t.data, p.tensor().to_vec().unwrap(), "{}", p.name());
    }
    let fresh = zeros_model();
    let unused = ck.load_parameters(&refs(&fresh), true).unwrap();
    assert!(unused.is_empty());
    for (a, b) in ps.iter().zip(&fresh) {
        assert_eq!(a.tensor().to_vec().unwrap(), b.tensor().to_vec().unwrap());
    }
    // Overwriting goes through a temporary file and leaves nothing else behind.
    checkpoint::save_parameters(&path, &refs(&fresh), CONFIG, &metadata()).unwrap();
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("model.safetensors")]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn extra_tensors_are_returned_or_rejected_with_strict() {
    let dir = scratch_dir("extra");
    let (path, _) = saved_model(&dir);
    // A model that has only the head: the encoder's tensors are extra.
    let head: Vec<Parameter> = zeros_model().into_iter().skip(2).collect();
    let ck = Checkpoint::read(&path).unwrap();
    let unused = ck.load_parameters(&refs(&head), false).unwrap();
    assert_eq!(unused, vec!["enc.conv.bias", "enc.conv.weight"]);
    let msg = bad_file_message(ck.load_parameters(&refs(&head), true).unwrap_err(), &path);
    assert!(
        msg.contains("enc.conv.weight") && msg.contains("does not have"),
        "{msg}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_tensor_and_wrong_shape_are_named_and_nothing_is_written() {
    let dir = scratch_dir("shape");
    let (path, _) = saved_model(&dir);
    let ck = Checkpoint::read(&path).unwrap();
    let g = gpu();
    // head.fc.weight is [5, 7] in the file; this model wants [5, 8].
    let bias = Parameter::new(g, "enc.conv.bias", &[4], &[9.0; 4]).unwrap();
    let wide = Parameter::new(g, "head.fc.weight", &[5, 8], &[0.0; 40]).unwrap();
    let msg = bad_file_message(
        ck.load_parameters(&[&bias, &wide], false).unwrap_err(),
        &path,
    );
    assert!(
        msg.contains("head.fc.weight") && msg.contains("[5, 7]") && msg.contains("[5, 8]"),
        "{msg}"
    );
    assert_eq!(
        bias.tensor().to_vec().unwrap(),
        vec![9.0; 4],
        "a failed load wrote data"
    );
    let extra = Parameter::new(g, "head.fc2.weight", &[2], &[0.0; 2]).unwrap();
    let msg = bad_file_message(ck.load_parameters(&[&extra], false).unwrap_err(), &path);
    assert!(msg.contains("missing tensor head.fc2.weight"), "{msg}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn truncated_files_are_reported_as_truncated() {
    let dir = scratch_dir("truncated");
    let (path, _) = saved_model(&dir);
    let bytes = std::fs::read(&path).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let cut = dir.join("cut.safetensors");
    // In the data, at the end of the header, inside the header, inside the length.
    for keep in [
        bytes.len() - 1,
        8 + header_len + 100,
        8 + header_len,
        8 + header_len / 2,
        5,
        0,
    ] {
        std::fs::write(&cut, &bytes[..keep]).unwrap();
        let msg = bad_file_message(Checkpoint::read(&cut).unwrap_err(), &cut);
        let expected = if keep < 8 {
            "not a safetensors file"
        } else {
            "truncated"
        };
        assert!(msg.contains(expected), "kept {keep} bytes: {msg}");
        let model = zeros_model();
        assert!(checkpoint::load_parameters(&cut, &refs(&model), true).is_err());
    }
    // Trailing garbage is an error too.
    let mut longer = bytes.clone();
    longer.extend_from_slice(b"junk");
    std::fs::write(&cut, &longer).unwrap();
    let msg = bad_file_message(Checkpoint::read(&cut).unwrap_err(), &cut);
    assert!(msg.contains("4 unexpected bytes"), "{msg}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn corrupted_headers_are_not_safetensors_files() {
    let dir = scratch_dir("corrupt");
    let (path, _) = saved_model(&dir);
    let bytes = std::fs::read(&path).unwrap();
    let bad = dir.join("bad.safetensors");
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = String::from_utf8(bytes[8..8 + header_len].to_vec()).unwrap();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("JSON broken", {
            let mut b = bytes.clone();
            b[8] = b'x';
            b
        }),
        ("a huge header length", {
            let mut b = bytes.clone();
            b[..8].copy_from_slice(&u64::MAX.to_le_bytes());
            b
        }),
        ("non-UTF-8 header", {
            let mut b = bytes.clone();
            b[10] = 0xff;
            b
        }),
        (
            "an OBJ file",
            b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".to_vec(),
        ),
        ("offsets overlapping", {
            // Same length header, one tensor's offsets moved onto another's.
            let start = header.find("\"data_offsets\":[").unwrap() + 16;
            let end = start + header[start..].find(']').unwrap();
            let span = &header[start..end];
            let replacement = format!("{:<width$}", "0,4", width = span.len());
            let mut h = header.clone();
            h.replace_range(start..end, &replacement);
            let mut b = bytes[..8].to_vec();
            b.extend_from_slice(h.as_bytes());
            b.extend_from_slice(&bytes[8 + header_len..]);
            b
        }),
    ];
    for (what, b) in cases {
        std::fs::write(&bad, &b).unwrap();
        let msg = bad_file_message(Checkpoint::read(&bad).unwrap_err(), &bad);
        eprintln!("{what}: {msg}");
        assert!(
            msg.contains("not a safetensors file")
                || msg.contains("data offsets")
                || msg.contains("need")
                || msg.contains("invalid safetensors")
                || msg.contains("unexpected bytes")
                || msg.contains("truncated"),
            "{what}: {msg}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A safetensors file built by hand: u64 LE header length, JSON header, data.
fn handmade(entries: &[(&str, &str, &[usize], Vec<u8>)], meta: &str) -> Vec<u8> {
    let mut header = String::from("{");
    let mut data = Vec::new();
    for (name, dtype, shape, bytes) in entries {
        let shape: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        header.push_str(&format!(
            "\"{name}\":{{\"dtype\":\"{dtype}\",\"shape\":[{}],\"data_offsets\":[{},{}]}},",
            shape.join(","),
            data.len(),
            data.len() + bytes.len()
        ));
        data.extend_from_slice(bytes);
    }
    header.push_str(&format!("\"__metadata__\":{meta}}}"));
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&data);
    out
}

#[test]
fn pytorch_convention_file_built_by_hand_loads() {
    let dir = scratch_dir("handmade");
    let path = dir.join("torch.safetensors");
    // conv.weight[o, i, d, h, w] = 10000 o + 1000 i + 100 d + 10 h + w: row-major,
    // w fastest, as torch.nn.Conv3d(3, 2, kernel_size=(2, 3, 4)).weight is laid out.
    let mut conv = Vec::new();
    for o in 0..2 {
        for i in 0..3 {
            for d in 0..2 {
                for h in 0..3 {
                    for w in 0..4 {
                        conv.push((10000 * o + 1000 * i + 100 * d + 10 * h + w) as f32);
                    }
                }
            }
        }
    }
    let f32_bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    // Linear(2 → 3) weight [out, in] as F16, bias as BF16, a scale as F64.
    let fc = [1.0f32, -2.0, 0.5, 0.25, 65504.0, -0.0];
    let fc_f16: Vec<u8> = [0x3c00u16, 0xc000, 0x3800, 0x3400, 0x7bff, 0x8000]
        .iter()
        .flat_map(|h| h.to_le_bytes())
        .collect();
    let bias = [1.5f32, -3.0, 0.007_812_5];
    let bias_bf16: Vec<u8> = bias
        .iter()
        .flat_map(|x| ((x.to_bits() >> 16) as u16).to_le_bytes())
        .collect();
    let scale: Vec<u8> = 0.1f64.to_le_bytes().to_vec();
    let bytes = handmade(
        &[
            ("conv.weight", "F32", &[2, 3, 2, 3, 4], f32_bytes(&conv)),
            ("fc.weight", "F16", &[3, 2], fc_f16),
            ("fc.bias", "BF16", &[3], bias_bf16),
            ("scale", "F64", &[1], scale),
        ],
        r#"{"config":"{\"name\":\"tiny\"}","step":"42","format":"pt"}"#,
    );
    std::fs::write(&path, &bytes).unwrap();
    let g = gpu();
    let conv_p = Parameter::new(g, "conv.weight", &[2, 3, 2, 3, 4], &[0.0; 144]).unwrap();
    let fc_p = Parameter::new(g, "fc.weight", &[3, 2], &[0.0; 6]).unwrap();
    let bias_p = Parameter::new(g, "fc.bias", &[3], &[0.0; 3]).unwrap();
    let scale_t = Tensor::zeros(g, &[1]).unwrap();
    let ck = checkpoint::load_parameters(&path, &[&conv_p, &fc_p, &bias_p], false).unwrap();
    assert_eq!(ck.config.as_deref(), Some(r#"{"name":"tiny"}"#));
    assert_eq!(ck.metadata["step"], "42");
    assert_eq!(ck.metadata["format"], "pt");
    let w = conv_p.tensor().to_vec().unwrap();
    // Element [1, 2, 1, 2, 3] sits at ((((1·3 + 2)·2 + 1)·3 + 2)·4 + 3).
    assert_eq!(w[(((3 + 2) * 2 + 1) * 3 + 2) * 4 + 3], 12123.0);
    assert_eq!(w, conv);
    assert_eq!(fc_p.tensor().to_vec().unwrap(), fc);
    assert_eq!(bias_p.tensor().to_vec().unwrap(), bias);
    ck.load_tensors(&[("scale", &scale_t)], false).unwrap();
    assert_eq!(scale_t.to_vec().unwrap(), vec![0.1f64 as f32]);
    assert_eq!(ck.tensors["fc.weight"].dtype, "F16");

    // Integer tensors are refused, naming the tensor and the dtype.
    let ints = dir.join("ints.safetensors");
    let bytes = handmade(
        &[("step_count", "I64", &[1], 7i64.to_le_bytes().to_vec())],
        "{}",
    );
    std::fs::write(&ints, &bytes).unwrap();
    let msg = bad_file_message(Checkpoint::read(&ints).unwrap_err(), &ints);
    assert!(msg.contains("step_count") && msg.contains("I64"), "{msg}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn saving_checks_config_names_and_paths() {
    let dir = scratch_dir("save");
    let ps = model(3);
    let path = dir.join("m.safetensors");
    let err = checkpoint::save_parameters(&path, &refs(&ps), "{not json", &metadata());
    assert!(err.unwrap_err().to_string().contains("not valid JSON"));
    let mut meta = metadata();
    meta.insert("config".into(), "{}".into());
    let err = checkpoint::save_parameters(&path, &refs(&ps), CONFIG, &meta).unwrap_err();
    assert!(err.to_string().contains("reserved"), "{err}");
    let t = ps[0].tensor();
    let err = checkpoint::save(&path, &[("a", &t), ("a", &t)], CONFIG, &metadata()).unwrap_err();
    assert!(err.to_string().contains("twice"), "{err}");
    assert!(!path.exists(), "a failed save must not create the file");
    let missing_dir = dir.join("no/such/dir/m.safetensors");
    let err = checkpoint::save_parameters(&missing_dir, &refs(&ps), CONFIG, &metadata());
    assert!(err.unwrap_err().to_string().contains("no/such/dir"));
    let err = Checkpoint::read(dir.join("absent.safetensors")).unwrap_err();
    assert!(matches!(err, Error::Io { .. }), "{err:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Gradients Σ p ⊙ c_step for every parameter (a deterministic stand-in for a loss).
fn set_grads(ps: &[&Parameter], step: u64) {
    let g = gpu();
    let mut loss: Option<Tensor> = None;
    for (i, p) in ps.iter().enumerate() {
        let n = p.tensor().numel();
        let c = Tensor::from_slice(
            g,
            p.shape(),
            &random_vec(77 * step + i as u64, n, -1.0, 1.0),
        )
        .unwrap();
        let term = qemesh::ops::sum_all(&qemesh::ops::mul(&p.tensor(), &c).unwrap()).unwrap();
        loss = Some(match loss {
            Some(l) => qemesh::ops::add(&l, &term).unwrap(),
            None => term,
        });
    }
    let grads = loss.unwrap().backward().unwrap();
    for p in ps {
        p.zero_grad();
        p.accumulate_grad(&grads).unwrap();
    }
}

#[test]
fn resuming_from_weights_and_optimizer_state_continues_exactly() {
    use qemesh::nn::AdamW;
    let dir = scratch_dir("resume");
    let path = dir.join("train.safetensors");
    // Uninterrupted: 4 steps.
    let straight = model(40);
    let sr = refs(&straight);
    let mut opt = AdamW::new(&sr).unwrap();
    for step in 1..=4 {
        set_grads(&sr, step);
        opt.step(&sr).unwrap();
    }
    // Interrupted after 2 steps: weights, moments and step counts go to one file.
    let first = model(40);
    let fr = refs(&first);
    let mut opt1 = AdamW::new(&fr).unwrap();
    for step in 1..=2 {
        set_grads(&fr, step);
        opt1.step(&fr).unwrap();
    }
    let state = opt1.state_tensors();
    let mut named: Vec<(&str, &Tensor)> = Vec::new();
    let values: Vec<Tensor> = first.iter().map(|p| p.tensor()).collect();
    for (p, v) in first.iter().zip(&values) {
        named.push((p.name(), v));
    }
    for (name, t) in &state {
        named.push((name.as_str(), t));
    }
    let mut meta = BTreeMap::from([("step".to_string(), opt1.step.to_string())]);
    for (name, steps) in opt1.parameter_steps() {
        meta.insert(format!("optim.step.{name}"), steps.to_string());
    }
    checkpoint::save(&path, &named, CONFIG, &meta).unwrap();
    drop((opt1, first));
    // Resume into a fresh model and optimizer.
    let resumed = zeros_model();
    let rr = refs(&resumed);
    let mut opt2 = AdamW::new(&rr).unwrap();
    let ck = Checkpoint::read(&path).unwrap();
    let unused = ck.load_parameters(&rr, false).unwrap();
    let state2 = opt2.state_tensors();
    let targets: Vec<(&str, &Tensor)> = state2.iter().map(|(n, t)| (n.as_str(), t)).collect();
    // Each load leaves exactly the other group unused.
    assert_eq!(unused.len(), targets.len());
    assert_eq!(
        ck.load_tensors(&targets, false).unwrap().len(),
        resumed.len()
    );
    opt2.step = ck.metadata["step"].parse().unwrap();
    for p in &resumed {
        let steps = ck.metadata[&format!("optim.step.{}", p.name())]
            .parse()
            .unwrap();
        opt2.set_parameter_step(p.name(), steps).unwrap();
    }
    for step in 3..=4 {
        set_grads(&rr, step);
        opt2.step(&rr).unwrap();
    }
    for (a, b) in straight.iter().zip(&resumed) {
        assert_eq!(
            a.tensor().to_vec().unwrap(),
            b.tensor().to_vec().unwrap(),
            "{}: resumed training diverged",
            a.name()
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
