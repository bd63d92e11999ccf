#!/usr/bin/env bash
# Debian packages the Python wheels need at run time: libusb (Open3D), EGL/GL (MuJoCo offscreen
# rendering), libgomp (OpenMP), FFmpeg's shared libraries (torchcodec, LeRobot's default video decoder;
# without them LeRobot decodes RGB with PyAV too and warns at every start). Installs only what is
# missing; needs root (or sudo) to install.
set -euo pipefail
need=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib "libusb-1.0.so.0" || need+=(libusb-1.0-0)
have_lib "libEGL.so.1" || need+=(libegl1)
have_lib "libGL.so.1" || need+=(libgl1)
have_lib "libgomp.so.1" || need+=(libgomp1)
have_lib "libavcodec.so" || need+=(ffmpeg)
if [ ${#need[@]} -eq 0 ]; then
  exit 0
fi
echo "installing system packages: ${need[*]}"
sudo_cmd=""
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || { echo "need root to install: ${need[*]} (apt-get install ${need[*]})" >&2; exit 1; }
  sudo_cmd="sudo"
fi
$sudo_cmd apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
