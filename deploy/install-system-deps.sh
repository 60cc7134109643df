#!/usr/bin/env bash
# Makes sure the system library that Open3D needs (libusb-1.0) is present.
# As root on Debian/Ubuntu it installs it with apt-get; otherwise it stops and says what to install.
set -euo pipefail
have_libusb() { ldconfig -p 2>/dev/null | grep 'libusb-1\.0\.so\.0' >/dev/null; }  # no grep -q: with pipefail, an early exit would fail the pipe
have_libusb && exit 0
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "dualtrack: installing libusb-1.0-0 (needed by Open3D) with apt-get" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y --no-install-recommends libusb-1.0-0 >/dev/null 2>&1 \
        || { apt-get update -qq && apt-get install -y --no-install-recommends libusb-1.0-0 >/dev/null; }
    have_libusb && exit 0
fi
cat >&2 <<'MSG'
dualtrack: Open3D needs the system library libusb-1.0, which is not installed.
  Debian/Ubuntu:  sudo apt-get install libusb-1.0-0
  Fedora:         sudo dnf install libusb1
  Arch:           sudo pacman -S libusb
Then run the make command again.
MSG
exit 1
