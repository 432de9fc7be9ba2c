#!/usr/bin/env bash
# Re-makes the regression recordings in this directory (issue 10): runs each
# lab below on a bus of its own (fusion + simulated drivers) and records
# 1.5 s of it with `trackbus record`. tests/tests/record.rs replays them.
# Needs the debug binaries: cargo build -p trackbus -p trackbus_fusion -p trackbus_sim
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
bin=${TRACKBUS_BIN_DIR:-$here/../../../target/debug}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

make_one() { # name devices...
    local name=$1; shift
    local bus="mk-$name-$$"
    local dir="$work/$name"
    mkdir -p "$dir"
    cat > "$dir/lab.toml"
    [ -f "$work/$name.registration" ] && cp "$work/$name.registration" "$dir/registration.toml"
    (cd "$dir" && exec "$bin/trackbus-fusion" --bus "$bus" --config lab.toml 2>/dev/null) &
    local pids=($!)
    for d in "$@"; do
        (cd "$dir" && exec "$bin/trackbus-sim" --bus "$bus" --config lab.toml --device-id "$d" 2>/dev/null) &
        pids+=($!)
    done
    sleep 2
    (cd "$dir" && "$bin/trackbus" record "$here/$name.mcap" --bus "$bus" --config lab.toml --duration 1500ms --overwrite)
    kill "${pids[@]}"; wait "${pids[@]}" 2>/dev/null || true
}

# Two trackers of the demo lab at lower rates: a head tracker with its own
# frame, a glasses mount and 4 ms latency; a wand with 2 % dropouts.
cat > "$work/sim-two-trackers.registration" <<'REG'
format = 1
interocular_m = 0.063

[systems.head-tracker]
display_from_tracker = [
  [0.0, 1.0, 0.0, 0.40],
  [-1.0, 0.0, 0.0, 0.25],
  [0.0, 0.0, 1.0, -0.10],
  [0.0, 0.0, 0.0, 1.0],
]
method = "manual"

[systems.wand-tracker]
display_from_tracker = [
  [1.0, 0.0, 0.0, 0.5],
  [0.0, -1.0, 0.0, 0.2],
  [0.0, 0.0, -1.0, 1.0],
  [0.0, 0.0, 0.0, 1.0],
]
method = "manual"

[targets.head]
sensor_from_target = [
  [1.0, 0.0, 0.0, 0.0],
  [0.0, 0.0, -1.0, -0.07],
  [0.0, 1.0, 0.0, 0.02],
  [0.0, 0.0, 0.0, 1.0],
]
method = "manual"
REG
make_one sim-two-trackers head-tracker wand-tracker <<'LAB'
# Regression recording (tests/data/record/make.sh): two simulated trackers.
[lab]
name = "regression-two-trackers"
registration = "registration.toml"

[devices.head-tracker]
driver = "sim"
rate_hz = 120
[devices.head-tracker.sim]
seed = 11
tracker_from_display = { translation_m = [0.25, -0.40, 0.10], rotation_deg = [0, 0, 90] }
position_noise_m = 0.0003
orientation_noise_deg = 0.05
latency_ms = 4
sensors = [
  { trajectory = "figure-eight", center_m = [0.0, 0.0, 0.6], radius_m = 0.08, period_s = 6, mount = { translation_m = [0.0, -0.07, 0.02], rotation_deg = [90, 0, 0] } },
]

[devices.wand-tracker]
driver = "sim"
rate_hz = 100
[devices.wand-tracker.sim]
seed = 12
tracker_from_display = { translation_m = [-0.5, 0.2, 1.0], rotation_deg = [180, 0, 0] }
position_noise_m = 0.0005
orientation_noise_deg = 0.1
dropout = 0.02
sensors = [
  { trajectory = "circle", center_m = [0.1, -0.1, 0.4], radius_m = 0.2, period_s = 3 },
]

[targets.head]
device = "head-tracker"
sensor = 0
glasses = true

[targets.wand]
device = "wand-tracker"
sensor = 0
LAB

# One tracker in display coordinates that sends a NaN every 25th sample and
# a non-unit quaternion every 40th: the fusion service refuses both.
printf 'format = 1\n' > "$work/sim-faults.registration"
make_one sim-faults faulty <<'LAB'
# Regression recording (tests/data/record/make.sh): a tracker with faults.
[lab]
name = "regression-faults"
registration = "registration.toml"

[devices.faulty]
driver = "sim"
rate_hz = 150
[devices.faulty.sim]
seed = 13
position_noise_m = 0.001
quantization_m = 0.0005
nan_every = 25
non_unit_every = 40
sensors = [
  { trajectory = "random-walk", center_m = [-0.2, 0.1, 0.3], radius_m = 0.05, period_s = 2 },
]

[targets.prop]
device = "faulty"
sensor = 0
LAB
ls -la "$here"
