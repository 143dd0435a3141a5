# Sourced by the set-up scripts: install the Debian packages a fresh machine lacks, and nothing else.
#   libusb-1.0-0  open3d's Python module links against it
#   chromium      the end-to-end browser test (Playwright drives Debian's build; `playwright install` cannot download)
#   g++           the compiled-pipeline test (torch.compile: Inductor builds C++ for the CPU)
#   libllvm19     Mitsuba's LLVM back end for the renderer tests (Debian 12's LLVM 15, which Mesa pulls in,
#                 aborts inside Dr.Jit's JIT; tests/conftest.py points Dr.Jit at this one)
ghost_missing=()
[ -e /usr/lib/x86_64-linux-gnu/libusb-1.0.so.0 ] || ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0 || ghost_missing+=(libusb-1.0-0)
for ghost_pkg in "$@"; do
  case "$ghost_pkg" in
    chromium) [ -x /usr/bin/chromium ] || ghost_missing+=(chromium) ;;
    g++) command -v g++ >/dev/null 2>&1 || ghost_missing+=(g++) ;;
    libllvm19) [ -e /usr/lib/x86_64-linux-gnu/libLLVM-19.so ] || ghost_missing+=(libllvm19) ;;
  esac
done
if [ ${#ghost_missing[@]} -gt 0 ]; then
  echo "installing Debian packages: ${ghost_missing[*]}" >&2
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${ghost_missing[@]}" >/dev/null
fi
