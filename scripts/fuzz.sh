#!/usr/bin/env bash
# Fuzzes every loader (fuzz/, docs/fuzzing.md) for SMIRK_FUZZ_SECONDS each (default 30),
# seeded from the shared fixtures ($SMIRK_SHARED, else ../shared) and assets/. Fails on any
# finding: a panic, an input over 1 s, an allocation or live total over 1 GiB. Findings are
# saved under fuzz/findings/ with the command that replays them.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-rs/target}"
seconds="${SMIRK_FUZZ_SECONDS:-30}"

# The fuzz profile: release code with overflow checks and debug assertions (Cargo.toml); its
# first build compiles every dependency again (~20 min on 2 cores). SMIRK_FUZZ_PROFILE=release
# (what CI uses) takes the binary `cargo test --release --workspace` has just built (the same
# command again is a no-op; any other would resolve features differently and rebuild burn):
# panics, hangs and allocations are caught the same, arithmetic overflow wraps unnoticed.
profile="${SMIRK_FUZZ_PROFILE:-fuzz}"
case "$profile" in
  fuzz)
    cargo build --profile fuzz -p smirk-fuzz
    bin="$CARGO_TARGET_DIR/fuzz/smirk-fuzz"
    ;;
  release)
    cargo test --release --workspace --no-run
    bin="$CARGO_TARGET_DIR/release/smirk-fuzz"
    ;;
  *)
    echo "error: SMIRK_FUZZ_PROFILE=$profile: expected fuzz or release" >&2
    exit 1
    ;;
esac
failed=()
for target in $("$bin" --list | cut -d' ' -f1); do
  if ! "$bin" --target "$target" --seconds "$seconds"; then
    failed+=("$target")
  fi
done
if ((${#failed[@]})); then
  echo "fuzz: findings in ${failed[*]} (inputs saved under fuzz/findings/)" >&2
  exit 1
fi
echo "fuzz: every target ran ${seconds} s without a finding"
