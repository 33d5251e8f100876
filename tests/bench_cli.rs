//! `smirk bench`: one JSON line with the documented fields, clear errors for bad arguments.
//! No timing assertions: the numbers depend on the machine.

use std::process::{Command, Output};

fn smirk(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_smirk"))
        .arg("bench")
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn random_translator_prints_one_json_line() {
    let o = smirk(&[
        "--component",
        "translator",
        "--random",
        "6,3,2,1",
        "--iters",
        "2",
        "--warmup",
        "0",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8(o.stdout).unwrap();
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "{stdout}");
    let v: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
    for k in [
        "component",
        "median_ms",
        "min_ms",
        "mean_ms",
        "batch",
        "resolution",
        "backend",
        "threads",
        "iters",
        "first_ms",
    ] {
        assert!(v.get(k).is_some(), "no {k} in {v}");
    }
    assert_eq!(v["component"], "translator");
    assert_eq!(
        (v["batch"].as_u64(), v["resolution"].as_u64()),
        (Some(1), Some(224))
    );
    assert_eq!(v["iters"], 2);
    assert_eq!(v["config"]["F"], 2);
    assert!(v["min_ms"].as_f64().unwrap() <= v["median_ms"].as_f64().unwrap());
}

#[test]
fn translator_layers_are_its_stages() {
    let o = smirk(&[
        "--component",
        "translator",
        "--random",
        "6,3,2,2",
        "--iters",
        "2",
        "--warmup",
        "0",
        "--layers",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let layers = v["stages_median_ms"].as_object().expect("stages_median_ms");
    let mut want: Vec<String> = [
        "bottleneck.conv1",
        "bottleneck.conv2",
        "resnet_blocks",
        "conv",
    ]
    .map(String::from)
    .into();
    for level in 1..=4 {
        want.extend([format!("pool{level}"), format!("upconv{level}")]);
        for part in ["encoder", "decoder"] {
            want.extend(["conv1", "conv2"].map(|c| format!("{part}{level}.{c}")));
        }
    }
    let mut got: Vec<String> = layers.keys().cloned().collect();
    got.sort_unstable();
    want.sort_unstable();
    assert_eq!(got, want);
    assert!(
        layers
            .values()
            .all(|t| t.as_f64().is_some_and(|t| t >= 0.0))
    );
    // Each call's laps cover the network: the layers' medians add up to no more than about
    // the slowest call (a sum of medians is not a median, so only a loose bound).
    let sum: f64 = layers.values().filter_map(|t| t.as_f64()).sum();
    let slowest = v["median_ms"].as_f64().unwrap() * 2.0;
    assert!(
        sum <= slowest,
        "layers {sum} ms against calls of {slowest} ms"
    );
}

#[test]
fn bad_arguments_are_errors_not_panics() {
    for (args, says) in [
        (
            &[
                "--component",
                "translator",
                "--random",
                "6,3",
                "--iters",
                "1",
            ][..],
            "in,out,F,R",
        ),
        (&["--component", "encoder", "--iters", "1"], "needs weights"),
        (&["--component", "flame", "--iters", "1"], "--bundle"),
        (
            &["--component", "encoder", "--random", "--iters", "0"],
            "at least 1",
        ),
        (&["--component", "nope"], "possible values"),
        (
            &["--component", "translator", "--random", "6,x,8,2"],
            "not a non-negative integer",
        ),
        (
            &["--component", "encoder", "--checkpoint", "/nonexistent.pt"],
            "/nonexistent.pt",
        ),
        (
            &["--component", "encoder", "--random", "", "--layers"],
            "--layers times the translator's layers",
        ),
        (
            &[
                "--component",
                "translator",
                "--random",
                "6,3,2,1",
                "--iters",
                "1",
                "--layers",
                "--burn-kernels",
            ],
            "--layers needs the translator on the CPU kernels",
        ),
    ] {
        let o = smirk(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

/// Every core by default; `--threads N` (before or after the subcommand) and
/// `RAYON_NUM_THREADS` set the pool the JSON line reports.
#[test]
fn threads_default_to_every_core_and_follow_the_flag() {
    let threads = |pre: &[&str], env: Option<&str>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_smirk"));
        c.args(pre).arg("bench");
        c.args(["--component", "translator", "--random", "6,3,2,1"]);
        c.args(["--iters", "1", "--warmup", "0"]);
        c.env_remove("RAYON_NUM_THREADS");
        if let Some(n) = env {
            c.env("RAYON_NUM_THREADS", n);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v["threads"].as_u64().unwrap()
    };
    let cores = std::thread::available_parallelism().unwrap().get() as u64;
    assert_eq!(threads(&[], None), cores);
    assert_eq!(threads(&["--threads", "3"], None), 3);
    assert_eq!(threads(&[], Some("2")), 2);
    assert_eq!(threads(&["--threads", "1"], Some("2")), 1);
}
