#!/usr/bin/env bash
# Install the real-simulator extra: Mesa's Vulkan lavapipe from bookworm-backports (SAPIEN/ManiSkill3 need
# Mesa >= 23 for a CPU Vulkan device; Debian 12's 22.3 reports none) and `pip install -e ".[sims]"`.
# Needs root for apt. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v apt-get >/dev/null 2>&1; then
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    cat > /etc/apt/sources.list.d/robosteer-backports.sources <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1 >/dev/null
fi
bash scripts/setup.sh .  # installs the CPU torch first, so mani-skill does not pull a CUDA build
bash scripts/setup.sh ".[sims]"
