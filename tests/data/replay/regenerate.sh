#!/usr/bin/env bash
# Regenerates tests/data/replay/: a 3-iteration fiber-EFC run of the HCST-T
# demo (N = 64, the shipped noisy plant) recorded by efc-recorder, keeping
# only what the estimator and controller consume and produce. Run it when a
# deliberate change of the estimator or controller alters their output
# (tests/replay.rs then fails and says so); commit the new files with that
# change and say why in the commit message.
set -euo pipefail
cd "$(dirname "$0")/../../.."
cargo build --release --quiet
bin=target/release
out=tests/data/replay
tag="regen$$"
cfg="$out/config.toml"
sed -e 's/^pupil_samples = 128/pupil_samples = 64/' \
    -e "s/^instance = \"hcst\"/instance = \"$tag\"/" \
    -e "s/^prefix = \"efc_\"/prefix = \"efc${tag}_\"/" \
    config/hcst-t.toml > "$cfg.tmp"
grep -q "^pupil_samples = 64" "$cfg.tmp" && grep -q "instance = \"$tag\"" "$cfg.tmp" || {
  echo "regenerate.sh: config/hcst-t.toml no longer has the keys this script edits" >&2
  exit 1
}
rec=$(mktemp -d)
cleanup() {
  [ -n "${recpid:-}" ] && kill "$recpid" 2>/dev/null || true
  "$bin/efcctl" down --config "$cfg.tmp" >/dev/null 2>&1 || true
  rm -rf "$rec" "$cfg.tmp" /tmp/efc-regen-run-$$
}
trap cleanup EXIT
"$bin/efcctl" up --config "$cfg.tmp"
"$bin/efc-recorder" --config "$cfg.tmp" --dir "$rec" \
  --topics measure/request,photodiode/reading,dm/applied,dm/channel/control,dm/channel/probe,estimate/field,loop/status &
recpid=$!
sleep 1
"$bin/efcctl" run --config "$cfg.tmp" --iterations 3 --out /tmp/efc-regen-run-$$
sleep 0.5
kill -TERM "$recpid"
wait "$recpid"
recpid=
# The stored config names a neutral instance; the test overrides it anyway.
sed -e "s/instance = \"$tag\"/instance = \"replay\"/" -e "s/prefix = \"efc${tag}_\"/prefix = \"efcreplay_\"/" \
  "$cfg.tmp" > "$cfg"
mv "$rec"/*.efcrec "$out/run.efcrec"
ls -l "$out"
