"""`rigd report RUN_DIR [RUN_DIR ...] [-o FILE] [--no-branch]`: one self-contained HTML page
of the runs (several: compared by segment index). Every input is checked before any picture
is drawn, so bad input costs nothing; the page is written whole or not at all."""
from __future__ import annotations

import os
import sys
import tempfile
from datetime import datetime
from pathlib import Path

from rigd.config import ConfigError
from rigd.record.run_names import add_run_argument


def add_parser(sub) -> None:
    p = sub.add_parser("report", help="one self-contained HTML page of one or more runs (several: compared)")
    add_run_argument(p, many=True)          # RUN_DIR ...: paths, names or latest (rigd.record.run_names)
    p.add_argument("-o", "--output", default="report.html", help="the HTML file to write")
    p.add_argument("--no-branch", action="store_true",
                   help="leave the twin's branch off the curves against speed (it is traced: tens of "
                        "seconds for the rig's 36-link twin)")
    from rigd.display_units import add_option
    add_option(p)                           # --units: the segment tables and the tether's pictures
    p.set_defaults(func=cmd_report)


def write_whole(out: Path, text: str) -> None:
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"-o {out}: cannot write there ({exc.strerror or exc})") from None


def cmd_report(args) -> int:
    from rigd import __version__
    from rigd.progress import bar
    from rigd.report import facts, page
    from rigd.report.pictures import RUN_PICTURES, Picture, overlay, run_picture
    from rigd.plots.output import check_output
    from rigd.display_units import chosen
    units = chosen(args)
    out = check_output(args.output, "-o", (".html", ".htm"), args.run_dirs)
    runs = [facts.load(d) for d in args.run_dirs]
    for run in runs:
        run.units = units
    several = len(runs) > 1
    pictures: list[dict] = []
    overlaid = None
    with tempfile.TemporaryDirectory(prefix="rigd-report-") as tmp, \
            bar(len(runs) * len(RUN_PICTURES) + several, desc="report", unit="picture") as progress:
        for k, run in enumerate(runs, 1):
            pics = {}
            for name in RUN_PICTURES:
                progress.set_postfix_str(f"run {k}: {name}")
                if run.recording_error:
                    pics[name] = Picture(name, None, "not drawn: the recording could not be read (see What ran)")
                else:
                    pics[name] = run_picture(name, run.data, Path(tmp) / f"run{k}-{name}.png", not args.no_branch,
                                             units)
                progress.update()
            pictures.append(pics)
        if several:
            progress.set_postfix_str("overlay")
            overlaid = overlay([r.data for r in runs], Path(tmp) / "overlay.png")
            progress.update()
        telemetry = [facts.last_telemetry(r.data.path) for r in runs]
        made = (f"Made {datetime.now().astimezone().isoformat(sep=' ', timespec='seconds')} by rigd {__version__} "
                f"(rigd report) from {', '.join(str(r.data.path) for r in runs)}.")
        text = page.report(runs, pictures, telemetry, overlaid, made)   # while the PNGs still exist
    write_whole(out, text)
    drawn = sum(p.png is not None for pics in pictures for p in pics.values()) + bool(overlaid and overlaid.png)
    print(f"{out}: report of {len(runs)} run{'s' if several else ''}, {drawn} pictures, "
          f"{len(text.encode()) / 1e6:.1f} MB", file=sys.stdout)
    return 0
