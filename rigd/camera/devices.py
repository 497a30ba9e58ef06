"""`rigd camera list`: the V4L2 devices (from sysfs) with their modes (from `v4l2-ctl`).

No cv2 here: the parser is built from this module, and listing must work where OpenCV would
have to open (and so lock) each device to ask."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

NO_V4L2_CTL = "modes: install v4l-utils for the list"
METADATA = "metadata node (no video capture): not a camera, skip it"


def list_devices(sysfs_root: str = "/sys/class/video4linux", v4l2_ctl: str = "v4l2-ctl",
                 dev_root: str = "/dev") -> list[dict]:
    """One dict per /dev/videoN: `device`, `name` (the driver's card name from sysfs),
    `driver` (the kernel module, where sysfs links it), `index` (sysfs: 0 is a device's
    capture node; a UVC webcam adds a metadata node with index 1), `by_id` (stable
    /dev/v4l/by-id links to it), `capture` (True, False for a metadata node, None when unknown),
    `modes` (list of {format, description, sizes: [{width, height, fps: [...]}]}, or None
    without v4l2-ctl) and `note`."""
    root = Path(sysfs_root)
    if not root.is_dir():
        return []
    tool = shutil.which(v4l2_ctl)
    by_id = _by_id_links(Path(dev_root) / "v4l" / "by-id")
    out = []
    for entry in sorted(root.iterdir(), key=_natural):
        if not entry.name.startswith("video"):
            continue                        # v4l-subdevN, radioN, vbiN: not cameras
        device = str(Path(dev_root) / entry.name)
        index = _read_int(entry / "index")
        d = {"device": device, "name": _read(entry / "name") or "?", "driver": _driver(entry),
             "index": index, "by_id": by_id.get(entry.name, []), "capture": None, "modes": None, "note": ""}
        if tool is None:
            # without the tool only sysfs's hint is left: a second node of the same device
            if index not in (None, 0):
                d["capture"] = False
                d["note"] = f"probably a {METADATA}"
            else:
                d["note"] = NO_V4L2_CTL
        else:
            try:
                r = subprocess.run([tool, "--device", device, "--list-formats-ext"],
                                   capture_output=True, text=True, timeout=5)
            except (OSError, subprocess.TimeoutExpired) as exc:
                d["note"] = f"v4l2-ctl failed: {exc}"
            else:
                if r.returncode != 0:
                    msg = (r.stderr.strip() or r.stdout.strip() or f"exit {r.returncode}").splitlines()[-1]
                    d["note"] = f"v4l2-ctl: {msg}" + (" (busy: another program has it open?)"
                                                       if "busy" in msg.lower() else "")
                else:
                    kind, modes = parse_formats(r.stdout)
                    d["modes"] = modes
                    d["capture"] = bool(modes)
                    if not modes:
                        d["note"] = METADATA if (kind or "").startswith("Metadata") or index else \
                            "no video capture formats: not a camera"
        out.append(d)
    return out


def parse_formats(text: str) -> tuple[str | None, list[dict]]:
    """`v4l2-ctl --list-formats-ext` -> (the first buffer type it names, the video capture
    formats). Discrete sizes and intervals become numbers; stepwise and continuous ones are
    kept as their text (`range`), as the tool wrote them."""
    kind = None
    capture = False
    modes: list[dict] = []
    fmt = size = None
    for raw in text.splitlines():
        line = raw.strip()
        if line.startswith("Type:"):
            t = line[5:].strip()
            kind = kind or t
            capture = t.startswith("Video Capture")
            fmt = size = None
            continue
        if not capture:
            continue
        m = re.match(r"\[\d+\]:\s*'([^']*)'\s*(?:\((.*)\))?", line)
        if m:
            fmt = {"format": m.group(1).strip(), "description": (m.group(2) or "").strip(), "sizes": []}
            modes.append(fmt)
            size = None
            continue
        if fmt is None:
            continue
        m = re.match(r"Size:\s*Discrete\s+(\d+)x(\d+)", line)
        if m:
            size = {"width": int(m.group(1)), "height": int(m.group(2)), "fps": []}
            fmt["sizes"].append(size)
            continue
        if line.startswith("Size:"):
            size = {"range": line[5:].strip(), "fps": []}
            fmt["sizes"].append(size)
            continue
        if line.startswith("Interval:") and size is not None:
            m = re.search(r"\(([\d.]+) fps\)", line)
            if "Discrete" in line and m:
                size["fps"].append(float(m.group(1)))
            else:
                size.setdefault("fps_range", line[9:].strip())
    return kind, modes


def format_table(devices: list[dict]) -> str:
    if not devices:
        return ("No V4L2 cameras found (nothing under /sys/class/video4linux): plug one in, "
                "or check `dmesg` for its driver.")
    lines = []
    for d in devices:
        head = f"{d['device']}  {d['name']}"
        if d.get("driver"):
            head += f"  [{d['driver']}]"
        lines.append(head)
        for link in d.get("by_id") or []:
            lines.append(f"    stable name: {link}")
        for f in d.get("modes") or []:
            sizes = []
            for s in f["sizes"]:
                dims = f"{s['width']}x{s['height']}" if "width" in s else s["range"]
                rates = ", ".join(f"{r:g}" for r in s["fps"]) or s.get("fps_range", "")
                sizes.append(f"{dims} @ {rates} fps" if s["fps"] else f"{dims} {rates}".rstrip())
            desc = f" ({f['description']})" if f["description"] else ""
            lines.append(f"    {f['format']}{desc}: " + "; ".join(sizes))
        if d.get("note"):
            lines.append(f"    {d['note']}")
    return "\n".join(lines)


def register(csub) -> None:
    p = csub.add_parser("list", help="the V4L2 cameras (devices and their modes)")
    p.add_argument("--json", action="store_true", help="print the list as JSON")
    p.set_defaults(func=cmd_list)


def cmd_list(args) -> int:
    devices = list_devices()
    print(json.dumps(devices, indent=2) if args.json else format_table(devices))
    return 0


def _natural(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def _read(p: Path) -> str:
    try:
        return p.read_text().strip()
    except OSError:
        return ""


def _read_int(p: Path) -> int | None:
    try:
        return int(_read(p))
    except ValueError:
        return None


def _driver(entry: Path) -> str:
    link = entry / "device" / "driver"
    try:
        return os.path.basename(os.readlink(link))
    except OSError:
        return ""


def _by_id_links(folder: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    try:
        links = sorted(folder.iterdir())
    except OSError:
        return out
    for link in links:
        try:
            out.setdefault(os.path.basename(os.path.realpath(link)), []).append(str(link))
        except OSError:
            continue
    return out
