#!/usr/bin/env bash
# Run the socketcan-specific tests on a real vcan0 inside an emulated Debian kernel
# (this machine's kernel has no CAN). Boots qemu
# via virtme-ng (TCG, no KVM), sees the host's root file system read-only, and uses
# the repo's .venv. Results come back through a shared writable directory. qemu re-opens
# a regular-file stdout/stderr (truncating it), so everything it prints goes through a pipe.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
if ! command -v qemu-system-x86_64 >/dev/null || ! ls /boot/vmlinuz-* >/dev/null 2>&1; then
  DEBIAN_FRONTEND=noninteractive INITRD=No apt-get install -y -q qemu-system-x86 linux-image-amd64 busybox-static can-utils >/dev/null
fi
if [ ! -x .ci-vng/bin/vng ]; then
  python3 -m venv .ci-vng && .ci-vng/bin/pip install -q 'virtme-ng>=1.30,<2'
fi
export PATH="$repo/.ci-vng/bin:$PATH"
kernel=$(ls /boot/vmlinuz-* | sort -V | tail -n 1)
out=$(mktemp -d)
inside="$out/inside.sh"
cat > "$inside" <<INNER
#!/bin/sh
modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0 || { echo 97 > $out/rc; exit 0; }
cd $repo
PYTHONDONTWRITEBYTECODE=1 PATHTRACKD_VCAN=vcan0 timeout 900 $repo/.venv/bin/python -m pytest -q -p no:cacheprovider \
  tests/test_socketcan.py > $out/socketcan.log 2>&1
echo \$? > $out/rc
INNER
chmod +x "$inside"
timeout 1200 vng --run "$kernel" --disable-kvm --cpus 2 --memory 1024M --rwdir="$out" \
  --append "modprobe.blacklist=kvm,kvm_amd,kvm_intel,ahci,libata" --exec "$inside" </dev/null 2>&1 | cat
status=${PIPESTATUS[0]}
cat "$out/socketcan.log" 2>/dev/null || true
rc=$(cat "$out/rc" 2>/dev/null || echo 98)
echo "vcan guest: vng exit $status, tests exit $rc"
[ "$rc" = "0" ]
