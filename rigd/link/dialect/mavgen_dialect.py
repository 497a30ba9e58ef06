"""Generate the rigd dialect with pymavlink's mavgen (C headers or the Python module).

Used by the firmware's Makefile (C) and by setup.py at install (Python); needs only
pymavlink. minimal.xml is taken from the installed pymavlink, so nothing is copied by hand.
  python rigd/link/dialect/mavgen_dialect.py --lang C --out firmware/build/mavlink
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
XML = HERE / "rigd.xml"


def generate(lang: str, out: Path) -> None:
    import pymavlink
    from pymavlink.generator import mavgen
    minimal = Path(pymavlink.__file__).parent / "dialects" / "v20" / "minimal.xml"
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copy(XML, Path(tmp) / "rigd.xml")
        shutil.copy(minimal, Path(tmp) / "minimal.xml")
        opts = mavgen.Opts(str(out), wire_protocol="2.0", language=lang, validate=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        if not mavgen.mavgen(opts, [str(Path(tmp) / "rigd.xml")]):
            raise SystemExit(f"mavgen failed on {XML}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--lang", choices=["C", "Python3"], required=True)
    ap.add_argument("--out", required=True, help="C: a folder; Python3: the .py file")
    args = ap.parse_args()
    generate(args.lang, Path(args.out))


if __name__ == "__main__":
    os.environ.setdefault("MAVLINK20", "1")
    main()
