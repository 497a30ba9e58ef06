"""Building what rigd runs from its source tree: the firmware (with this very interpreter,
so mavgen finds pymavlink) and the simavr harness of the firmware-in-the-loop.

An installed wheel has no source tree: the commands that need one say so (SourceTreeNeeded)."""
from __future__ import annotations

import fcntl
import logging
import re
import shutil
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

from rigd.config import ConfigError

log = logging.getLogger("rigd.build")

REPO = Path(__file__).resolve().parents[1]
FIRMWARE = REPO / "firmware"
FIL = REPO / "sim" / "fil"
TOOLCHAIN = ("avr-gcc", "avr-objcopy", "avr-size")
AVR_PACKAGES = "gcc-avr binutils-avr avr-libc"
SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")


class BuildError(ConfigError):
    """A build step failed or cannot run; the message says what to install or run."""


class SourceTreeNeeded(BuildError):
    pass


def source_tree() -> Path | None:
    """The rigd checkout rigd runs from (an editable install), or None (an installed wheel)."""
    if (FIRMWARE / "Makefile").is_file() and (FIRMWARE / "src" / "rig_config.h").is_file():
        return REPO
    return None


def need_source_tree(what: str) -> Path:
    root = source_tree()
    if root is None:
        raise SourceTreeNeeded(f"{what} needs rigd's source tree (firmware/ and sim/fil/), which an installed "
                               "wheel does not carry: clone the repository and `pip install -e .` from it")
    return root


def firmware_hex() -> Path:
    return FIRMWARE / "build" / "rig.hex"


def firmware_elf() -> Path:
    return FIRMWARE / "build" / "rig.elf"


def libfil() -> Path:
    return FIL / "build" / "libfil.so"


def firmware_source_version() -> tuple[tuple[int, int, int], int] | None:
    """((major, minor, patch), dialect) as firmware/src/rig_config.h declares them."""
    path = FIRMWARE / "src" / "rig_config.h"
    try:
        text = path.read_text()
    except OSError:
        return None
    got = dict(re.findall(r"#define\s+RIG_(FW_MAJOR|FW_MINOR|FW_PATCH|DIALECT)\s+(\d+)", text))
    try:
        return (int(got["FW_MAJOR"]), int(got["FW_MINOR"]), int(got["FW_PATCH"])), int(got["DIALECT"])
    except KeyError:
        return None


@contextmanager
def _locked(folder: Path):
    """One build at a time per folder (two `rigd sim --fil` started together)."""
    (folder / "build").mkdir(parents=True, exist_ok=True)
    with open(folder / "build" / ".rigd-build.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


def _make(folder: Path, *extra: str, what: str) -> str:
    if shutil.which("make") is None:
        raise BuildError(f"building {what} needs make: sudo apt-get install make")
    with _locked(folder):
        r = subprocess.run(["make", "-C", str(folder), *extra], capture_output=True, text=True)
    if r.returncode:
        tail = "; ".join(line.strip() for line in (r.stderr or r.stdout).strip().splitlines()[-3:])
        raise BuildError(f"building {what} failed (make -C {folder}): {tail}")
    return r.stdout


def build_firmware() -> Path:
    """Build firmware/build/rig.hex if it is missing or stale (make decides); returns it."""
    need_source_tree("building the firmware")
    missing = [t for t in TOOLCHAIN if shutil.which(t) is None]
    if missing:
        raise BuildError(f"building the firmware needs {', '.join(missing)}: sudo apt-get install {AVR_PACKAGES}")
    out = _make(FIRMWARE, f"PYTHON={sys.executable}", what="the firmware")
    for line in out.splitlines():
        if line.startswith("flash "):
            log.info("firmware: %s", line)
    return firmware_hex()


def build_fil_harness() -> Path:
    """Build sim/fil/build/libfil.so if it is missing or stale; returns it."""
    need_source_tree("the firmware in the loop (--fil)")
    if not SIMAVR_HEADER.is_file():
        raise BuildError(f"the firmware in the loop needs simavr's headers ({SIMAVR_HEADER}): "
                         "sudo apt-get install simavr libsimavr-dev")
    _make(FIL, what="the simavr harness")
    return libfil()


def prepare_fil(elf_given: bool) -> None:
    """Before a --fil command: the harness, and the firmware unless --elf names one."""
    build_fil_harness()
    if not elf_given:
        build_firmware()
