#!/usr/bin/env bash
# `make demo`: the main job on its embedded default. The emulated rig behind a pseudo-terminal,
# the shipped DLSTM swinging it up with an LQR handover through --target hw (the serial protocol,
# in real time), recorded to demo.rrd; then the classical energy+lqr swing-up in simulation.
set -euo pipefail
BIN=${BIN:-.venv/bin}
LINK=${LINK:-.demo-rig}
# The DLSTM runs through ONNX Runtime (its step in a quarter to half torch's time), exported once
# to the user's cache, where -o runtime=onnx finds it (about 30 s of CPU, the first time only); the
# loop runs at real-time priority where the system allows it (priority=10): on a busy machine
# the steps over the 4 ms period were steps preempted by other processes. It streams
# (-o streaming=true: one LSTM step on the new tokens, the state carried): this checkpoint was
# trained on windows, but streaming returns what its window returns on the same 30 starts (5.161
# both ways, `ctrlbox grid probe experiments/pretrained.toml --only dlstm --seed 0`), and its step
# is ~0.3 ms where the window's is 1-2.5 ms (a 2-core AMD VM's window step missed 3-35 of 1,500
# deadlines; streaming 0).
POLICY=swingup-dlstm
ONNX=$("$BIN/python" -c "from ctrlbox.learned.pretrained import onnx_cache_path, resolve
from ctrlbox.learned.checkpoint import checkpoint_info
print(onnx_cache_path('$POLICY', checkpoint_info(resolve('pretrained:$POLICY'))['weights_sha256']))")
[[ -e $ONNX ]] || "$BIN/ctrlbox" export --checkpoint "pretrained:$POLICY" --onnx "$ONNX"

"$BIN/ctrlbox" emulate --link "$LINK" --initial hanging > /dev/null &
emulator=$!
trap 'kill "$emulator" 2>/dev/null || true; wait "$emulator" 2>/dev/null || true' EXIT
for _ in $(seq 100); do [[ -e $LINK ]] && break; sleep 0.1; done
[[ -e $LINK ]] || { echo "error: the emulator did not start (no $LINK)" >&2; exit 1; }

echo "== learned: the shipped DLSTM swings the emulated rig up, LQR holds it (--target hw) =="
"$BIN/ctrlbox" run --controller dlstm --checkpoint "pretrained:$POLICY" -o runtime=onnx -o streaming=true \
  --handover lqr --task swingup --target hw --port "$LINK" --target-option tlog=none \
  --target-option priority=10 --record demo.rrd
kill "$emulator" 2>/dev/null || true
wait "$emulator" 2>/dev/null || true
trap - EXIT

echo "== classical: energy swing-up with an LQR handover, 3 episodes in simulation =="
"$BIN/ctrlbox" run --controller energy --handover lqr --task swingup --episodes 3 \
  --record demo-classical.rrd
echo "open them with: $BIN/ctrlbox replay demo.rrd   (and demo-classical.rrd)"
