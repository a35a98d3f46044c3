#!/usr/bin/env bash
# Podman on a Debian machine without a container registry (what `make deploy-test` needs), as root:
#   1. the Debian packages podman, debootstrap, runc;
#   2. /etc/containers/containers.conf: runc and cgroupfs, no default ulimits (crun refuses this
#      host's cgroup layout and its rlimits);
#   3. a local base image, localhost/debian-base:bookworm, from debootstrap (no registry to pull
#      from; bookworm's python3 is 3.11).
# Idempotent: each step is skipped when already done, so a second run takes about a second.
# Exits 3 (and says why) when podman cannot be set up here (not root, no apt-get), so that callers
# can skip the deploy test instead of failing.
set -euo pipefail
BASE_IMAGE=${PROSE_BASE_IMAGE:-localhost/debian-base:bookworm}
SUITE=${PROSE_BASE_SUITE:-bookworm}

missing=()
for cmd in podman debootstrap runc; do
  command -v "$cmd" >/dev/null 2>&1 || missing+=("$cmd")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "podman setup: missing ${missing[*]}; install as root with: apt-get install podman debootstrap runc" >&2
    exit 3
  fi
  echo "podman setup: installing ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq podman debootstrap runc >/dev/null
fi

conf=/etc/containers/containers.conf
if ! grep -q '^cgroup_manager = "cgroupfs"' "$conf" 2>/dev/null; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "podman setup: $conf needs runc/cgroupfs (run this script as root)" >&2
    exit 3
  fi
  echo "podman setup: writing $conf"
  mkdir -p /etc/containers
  cat >"$conf" <<'CONF'
# Written by PROSE scripts/podman_setup.sh: crun refuses this host's cgroup layout and rlimits.
[containers]
default_ulimits = []

[engine]
cgroup_manager = "cgroupfs"
runtime = "runc"
CONF
fi

if ! podman image exists "$BASE_IMAGE"; then
  rootfs=$(mktemp -d /tmp/prose-rootfs.XXXXXX)
  trap 'rm -rf "$rootfs"' EXIT
  echo "podman setup: debootstrap $SUITE into $rootfs (about a minute)"
  debootstrap --variant=minbase "$SUITE" "$rootfs" >/tmp/prose-debootstrap.log 2>&1 \
    || { tail -20 /tmp/prose-debootstrap.log >&2; exit 1; }
  # Lean: no apt lists, no docs, no caches in the base.
  rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/*
  tar -C "$rootfs" -c . | podman import - "$BASE_IMAGE" >/dev/null
  echo "podman setup: imported $BASE_IMAGE"
fi

# Containers must really start (runtime, cgroups, storage): else the caller skips the deploy test.
if ! podman run --rm --network host "$BASE_IMAGE" true >/tmp/prose-podman-probe.log 2>&1; then
  echo "podman setup: podman cannot run a container here:" >&2
  tail -5 /tmp/prose-podman-probe.log >&2
  exit 3
fi
