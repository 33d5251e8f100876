//! The fuzzer's command line: it lists every loader and runs one briefly without a finding.
//! (Also what makes `cargo test --release --workspace` build the binary that scripts/fuzz.sh
//! runs in CI.)

use std::process::Command;

fn fuzz(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_smirk-fuzz"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn lists_every_loader_and_runs_one() {
    let o = fuzz(&["--list"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let names: Vec<String> = String::from_utf8(o.stdout)
        .unwrap()
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_owned))
        .collect();
    for t in [
        "pickle", "npy", "npz", "torch", "flame", "bundle", "image", "params",
    ] {
        assert!(names.iter().any(|n| n == t), "{t} not in {names:?}");
    }
    let out = std::env::temp_dir().join(format!("smirk-fuzz-cli-{}", std::process::id()));
    let out_s = out.to_string_lossy().into_owned();
    let o = fuzz(&[
        "--target", "params", "--inputs", "2000", "--seed", "1", "--out", &out_s,
    ]);
    let _ = std::fs::remove_dir_all(&out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}
