#!/usr/bin/env bash
# Installs prop3d on a vehicle computer: the binary, a pipeline config and the systemd units.
#   deploy/install.sh [CONFIG]   (default: deploy/config/default.toml)
# Then either `systemctl enable --now prop3d` (supervised by prop3d) or
# `systemctl enable --now prop3d-stages.target` and the stage units you need (supervised by systemd).
set -euo pipefail
cd "$(dirname "$0")/.."
config=${1:-deploy/config/default.toml}
scripts/setup-ort
cargo build --release --locked --bin prop3d
install -Dm755 target/release/prop3d /usr/local/bin/prop3d
# ONNX Runtime for the scoring stage: /usr/local/bin/prop3d finds it in ../lib/prop3d/.
install -Dm644 -t /usr/local/lib/prop3d target/onnxruntime/libonnxruntime.so.1.31.1 \
  target/onnxruntime/libonnxruntime_providers_shared.so
install -Dm644 "$config" /etc/prop3d/pipeline.toml
mkdir -p /usr/local/share/prop3d
cp -r deploy/models /usr/local/share/prop3d/
install -Dm644 -t /etc/systemd/system deploy/systemd/*.service deploy/systemd/*.target
systemctl daemon-reload 2>/dev/null || echo "systemd not running here: units installed, not loaded"
echo "installed; relative paths in /etc/prop3d/pipeline.toml resolve against /etc/prop3d"
