#!/usr/bin/env bash
# The GPU measurements of issue 12 item 5 as one script for a device session (the device
# tool's `run`, 15 minutes of device time in all): the adapter, the kernels bench (both conv
# variants on every layer, the matmuls, the memory lines), and sampling by batch with its
# per-step profile. The release binaries are built here and travel in .device/ (ignored),
# the Vulkan loader in .gl/ (the device README's recipe).
#
# Here, once per session:
#   cargo build --release && cargo bench --no-run --bench kernels --bench sample
#   bash benches/gpu_check.sh --prepare        # copies the three binaries into .device/
#   (the .gl/ download of the device README, if .gl/ is not there yet)
# There: run with command "bash benches/gpu_check.sh", carry [".device", ".gl"],
# timeout_s 540. It writes gpu.txt, devices.txt, kernels.txt and sample.txt under $OUT (or
# ./gpu-check); QEMESH_BENCH_ONLY, if set, narrows the kernels bench as usual. Record the
# figures with the card's name and its fp32 peak from its spec sheet (H100 SXM / H200: 67
# TFLOP/s without tensor cores; H100 PCIe: 51).
set -u
if [ "${1:-}" = "--prepare" ]; then
    mkdir -p .device
    cp target/release/qemesh .device/
    for b in kernels sample; do
        bin=$(ls -t target/release/deps/"$b"-* | grep -v '\.d$' | head -1)
        [ -n "$bin" ] || { echo "no $b bench binary: cargo bench --no-run --bench $b" >&2; exit 1; }
        cp "$bin" .device/"$b"
    done
    grep -qx '/.device/' .git/info/exclude 2>/dev/null || echo /.device/ >> .git/info/exclude
    du -sh .device
    exit 0
fi
for b in qemesh kernels sample; do
    [ -x .device/"$b" ] || { echo ".device/$b is missing: run bash benches/gpu_check.sh --prepare here and carry .device" >&2; exit 1; }
done
out=${OUT:-gpu-check}
mkdir -p "$out"
if [ -d .gl ]; then
    for f in .gl/*.deb; do dpkg -x "$f" /; done
    ldconfig
fi
icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
if [ -f "$icd" ] && [ -z "${VK_DRIVER_FILES:-}" ]; then
    export VK_DRIVER_FILES=$icd
fi
{ nvidia-smi --query-gpu=name,clocks.max.sm,memory.total --format=csv || echo "no nvidia-smi"; } > "$out/gpu.txt" 2>&1
.device/qemesh devices > "$out/devices.txt" 2>&1 || { cat "$out/devices.txt"; exit 1; }
cat "$out/gpu.txt" "$out/devices.txt"
QEMESH_BENCH_REPS=${QEMESH_BENCH_REPS:-3} timeout 330 .device/kernels --bench > "$out/kernels.txt" 2>&1
echo "kernels bench: exit $?"
timeout 150 .device/sample --bench --batches 1,4,16 --count 16 --profile > "$out/sample.txt" 2>&1
echo "sample bench: exit $?"
grep -E "ceiling|conv3d forward 32->32|GFLOP" "$out/kernels.txt" | head -40
grep -E "^\| DDIM|profiled" "$out/sample.txt"
