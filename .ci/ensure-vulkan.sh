#!/usr/bin/env bash
# Makes sure a Vulkan driver is present; installs Mesa's CPU driver (lavapipe) if not.
set -euo pipefail
have_driver() {
    # No early-exiting pipes here: with pipefail a SIGPIPE would read as "missing".
    local libs
    libs=$(ldconfig -p 2>/dev/null || true)
    compgen -G "/usr/share/vulkan/icd.d/*.json" >/dev/null || compgen -G "/etc/vulkan/icd.d/*.json" >/dev/null || return 1
    [[ "$libs" == *libvulkan.so.1* ]]
}
if have_driver; then
    exit 0
fi
echo "no Vulkan driver found: installing lavapipe (mesa-vulkan-drivers, libvulkan1)" >&2
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
have_driver || { echo "error: Vulkan driver still missing after install" >&2; exit 1; }
