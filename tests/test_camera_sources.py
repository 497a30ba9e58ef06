"""Camera sources, listing and capture without a camera: a fake sysfs tree and v4l2-ctl, a
fake cv2.VideoCapture for the V4L2 paths, small generated videos and image folders."""
import argparse
import json
import os
import time

import cv2
import numpy as np
import pytest

from rigd.camera import devices
from rigd.camera.capture import CaptureThread
from rigd.camera.frames import CameraError, Frame
from rigd.camera.sources import ReplayCamera, V4L2Camera, open_source

W, H = 64, 48


def image(i, w=W, h=H):
    img = np.full((h, w, 3), 200, np.uint8)
    cv2.circle(img, (10 + 4 * i, 20), 4, (0, 0, 255), -1)
    return img


def write_video(path, n=12, fps=30):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert vw.isOpened()
    for i in range(n):
        vw.write(image(i))
    vw.release()
    return path


def write_folder(folder, n=5, odd=None):
    folder.mkdir()
    for i in range(n):
        cv2.imwrite(str(folder / f"f{i}.png"), image(i, *(odd if i == n - 1 and odd else (W, H))))
    return folder


# -- rigd camera list ---------------------------------------------------------------------------
FORMATS = """ioctl: VIDIOC_ENUM_FMT
\tType: Video Capture

\t[0]: 'MJPG' (Motion-JPEG, compressed)
\t\tSize: Discrete 1280x720
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\t\tInterval: Discrete 0.067s (15.000 fps)
\t\tSize: Discrete 640x480
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t[1]: 'YUYV' (YUYV 4:2:2)
\t\tSize: Stepwise 32x32 - 1920x1080 with step 2/2
\t\t\tInterval: Continuous 0.033s - 1.000s (1.000-30.000 fps)
"""
META = """ioctl: VIDIOC_ENUM_FMT
\tType: Metadata Capture

\t[0]: 'UVCH' (UVC Payload Header Metadata)
"""


def fake_sysfs(tmp_path):
    root = tmp_path / "sys"
    for n, (name, index) in enumerate([("HD Webcam: HD Webcam", 0), ("HD Webcam: HD Webcam", 1)]):
        d = root / f"video{n}"
        d.mkdir(parents=True)
        (d / "name").write_text(name + "\n")
        (d / "index").write_text(f"{index}\n")
        drv = tmp_path / "drivers" / "uvcvideo"
        drv.mkdir(parents=True, exist_ok=True)
        (d / "device").mkdir()
        os.symlink(drv, d / "device" / "driver")
    (root / "v4l-subdev0").mkdir()
    return root


def fake_tool(tmp_path):
    (tmp_path / "meta.txt").write_text(META)
    (tmp_path / "fmt.txt").write_text(FORMATS)
    tool = tmp_path / "bin" / "v4l2-ctl"
    tool.parent.mkdir()
    tool.write_text(f"""#!/bin/sh
case "$2" in
  */video1) cat {tmp_path}/meta.txt ;;
  *) cat {tmp_path}/fmt.txt ;;
esac
""")
    tool.chmod(0o755)
    return tool


def test_list_with_v4l2_ctl_on_path(tmp_path, monkeypatch):
    root = fake_sysfs(tmp_path)
    monkeypatch.setenv("PATH", f"{fake_tool(tmp_path).parent}{os.pathsep}{os.environ['PATH']}")
    devs = devices.list_devices(sysfs_root=str(root), dev_root=str(tmp_path / "dev"))
    assert [d["device"][-6:] for d in devs] == ["video0", "video1"]
    cam, meta = devs
    assert cam["name"] == "HD Webcam: HD Webcam" and cam["driver"] == "uvcvideo" and cam["capture"]
    mjpg, yuyv = cam["modes"]
    assert mjpg["format"] == "MJPG" and mjpg["sizes"][0] == {"width": 1280, "height": 720, "fps": [30.0, 15.0]}
    assert yuyv["sizes"][0]["range"].startswith("Stepwise 32x32 - 1920x1080")
    assert meta["capture"] is False and "metadata" in meta["note"]
    table = devices.format_table(devs)
    assert "MJPG (Motion-JPEG, compressed): 1280x720 @ 30, 15 fps; 640x480 @ 30 fps" in table
    assert "metadata node" in table


def test_list_without_v4l2_ctl(tmp_path):
    devs = devices.list_devices(sysfs_root=str(fake_sysfs(tmp_path)), v4l2_ctl="no-such-v4l2-ctl")
    assert devs[0]["modes"] is None and devs[0]["note"] == devices.NO_V4L2_CTL
    assert devs[1]["capture"] is False
    assert devices.NO_V4L2_CTL in devices.format_table(devs)


def test_camera_list_command(tmp_path, monkeypatch, capsys):
    real = devices.list_devices
    parser = argparse.ArgumentParser()
    devices.register(parser.add_subparsers(dest="c"))
    monkeypatch.setattr(devices, "list_devices", lambda: [])
    args = parser.parse_args(["list"])
    assert args.func(args) == 0
    assert capsys.readouterr().out.startswith("No V4L2 cameras found")
    root = fake_sysfs(tmp_path)
    monkeypatch.setattr(devices, "list_devices", lambda: real(str(root), "none-here"))
    args = parser.parse_args(["list", "--json"])
    assert args.func(args) == 0
    assert json.loads(capsys.readouterr().out)[0]["name"] == "HD Webcam: HD Webcam"


# -- V4L2 through a fake VideoCapture -----------------------------------------------------------
class FakeCap:
    opened, grabs, mode = True, 10 ** 6, (640, 480, 30.0)

    def __init__(self, device, api=None):
        self.props, self.n, self.ms = {}, 0, 1000.0

    def isOpened(self):
        return self.opened

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def get(self, prop):
        w, h, fps = self.mode
        return {cv2.CAP_PROP_FPS: fps, cv2.CAP_PROP_POS_MSEC: self.ms}.get(prop, 0.0)

    def grab(self):
        self.n += 1
        self.ms += 1000.0 / self.mode[2] * (3 if self.n == 4 else 1)   # the driver lost 2 frames
        return self.n <= self.grabs

    def retrieve(self):
        w, h, _ = self.mode
        return True, np.zeros((h, w, 3), np.uint8)

    def release(self):
        pass


@pytest.fixture
def node(tmp_path, monkeypatch):
    monkeypatch.setattr(cv2, "VideoCapture", FakeCap)
    p = tmp_path / "video7"
    p.write_text("")
    return str(p)


def test_v4l2_missing_device():
    with pytest.raises(CameraError, match=r"camera left: no device /dev/video97 .*rigd camera list"):
        V4L2Camera("left", 97)


def test_v4l2_busy(node, monkeypatch):
    monkeypatch.setattr(FakeCap, "opened", False)
    with pytest.raises(CameraError, match="camera left: .* busy"):
        V4L2Camera("left", node)
    monkeypatch.setattr(FakeCap, "opened", True)
    monkeypatch.setattr(FakeCap, "grabs", 0)
    with pytest.raises(CameraError, match="opens but gives no frames: busy"):
        V4L2Camera("left", node)


def test_v4l2_granted_mode_stamps_gaps_and_stop(node, monkeypatch):
    monkeypatch.setattr(FakeCap, "mode", (320, 240, 15.0))       # the driver refused 640x480@30
    monkeypatch.setattr(FakeCap, "grabs", 5)
    cam = V4L2Camera("left", node)
    assert cam.granted == (320, 240, 15.0) and (cam.width, cam.height) == (320, 240)
    t = time.monotonic()
    frames = [cam.read() for _ in range(5)]
    assert [f.index for f in frames] == [0, 1, 2, 5, 6]
    assert all(f.host_s >= t for f in frames[1:]) and frames[-1].host_s <= time.monotonic()
    with pytest.raises(CameraError, match=r"^camera left stopped: "):
        cam.read()
    cam.close()
    cam.close()


# -- replay -------------------------------------------------------------------------------------
def test_replay_video_realtime_paced(tmp_path):
    cam = ReplayCamera("r", write_video(tmp_path / "v.avi", n=6), fps=60)
    assert (cam.width, cam.height, cam.fps) == (W, H, 60)
    frames = [cam.read() for _ in range(6)]
    assert cam.read() is None
    span = frames[-1].host_s - frames[0].host_s
    assert 5 / 60 - 0.002 <= span < 5 / 60 + 0.03
    assert [f.index for f in frames] == list(range(6))
    cam.close()


def test_replay_folder_loop_and_file_time(tmp_path):
    cam = ReplayCamera("r", write_folder(tmp_path / "imgs", n=3), realtime=False, loop=True)
    frames = [cam.read() for _ in range(7)]
    assert [f.index for f in frames] == list(range(7))
    assert frames[3].host_s == pytest.approx(3 / 30)
    assert np.array_equal(frames[0].image, frames[3].image)


def test_replay_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraError, match="no images .* in folder .*empty"):
        ReplayCamera("r", tmp_path / "empty")
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video at all" * 10)
    with pytest.raises(CameraError, match="bad.avi"):
        ReplayCamera("r", bad)
    cam = ReplayCamera("r", write_folder(tmp_path / "mixed", n=3, odd=(32, 24)), realtime=False)
    cam.read(), cam.read()
    with pytest.raises(CameraError, match=r"f2.png is 32x24, the folder's first is 64x48"):
        cam.read()


def test_open_source_forms(tmp_path, monkeypatch):
    assert isinstance(open_source("a", str(write_video(tmp_path / "v.avi"))), ReplayCamera)
    assert isinstance(open_source("a", str(write_folder(tmp_path / "imgs"))), ReplayCamera)
    with pytest.raises(CameraError, match="no device /dev/video99"):
        open_source("a", "99")
    with pytest.raises(CameraError, match="no device /dev/video98"):
        open_source("a", "/dev/video98")
    with pytest.raises(CameraError, match=r"camera a: 'webcam' is not a camera; .*/dev/videoN.*render:POSE"):
        open_source("a", "webcam")
    with pytest.raises(CameraError, match="no such file or folder"):
        open_source("a", "missing/clip.avi")
    monkeypatch.setattr(cv2, "VideoCapture", FakeCap)
    monkeypatch.setattr(os.path, "exists", lambda p: True)
    monkeypatch.setattr(os, "access", lambda p, mode: True)
    cam = open_source("a", "/dev/video0", 640, 480, 30)
    assert isinstance(cam, V4L2Camera) and cam.requested == (640, 480, 30.0)


# -- capture ------------------------------------------------------------------------------------
class ListSource:
    name, width, height, fps = "fake", 4, 4, 1000.0

    def __init__(self, indices, fail=None, delay=0.0):
        self.indices, self.fail, self.delay, self.closed = list(indices), fail, delay, 0

    def read(self):
        time.sleep(self.delay)
        if not self.indices:
            if self.fail:
                raise CameraError(self.fail)
            return None
        return Frame(np.zeros((4, 4, 3), np.uint8), time.monotonic(), self.indices.pop(0))

    def close(self):
        self.closed += 1


def test_capture_counts_drops_gaps_and_stops_once():
    stops = []
    src = ListSource([0, 1, 2, 5, 6, 7, 8, 9], fail="camera fake stopped: unplugged")
    cap = CaptureThread(src, process=lambda f: f.index * 2, queue_size=3, on_stop=stops.append, cv_threads=None)
    cap._thread.join(2)
    assert stops == ["camera fake stopped: unplugged"] and cap.error == stops[0]
    got = cap.get_all()
    assert [(f.index, r) for f, r in got] == [(7, 14), (8, 16), (9, 18)]
    s = cap.stats()
    assert (s["frames"], s["dropped"], s["skipped"], s["alive"]) == (8, 5, 2, False)
    assert cap.get_all() == [] and src.closed == 1
    cap.stop()
    assert src.closed == 1 and stops == [stops[0]]


def test_capture_end_of_source_and_a_failing_detection():
    def process(f):
        if f.index == 1:
            raise ValueError("no line")
        return "ok"
    stops = []
    cap = CaptureThread(ListSource(range(3)), process=process, on_stop=stops.append, cv_threads=None)
    cap._thread.join(2)
    assert "ended" in stops[0] and cap.process_errors == 1 and "no line" in cap.process_error
    assert [r for _, r in cap.get_all()] == ["ok", None, "ok"]


def test_capture_stop_is_not_an_event():
    stops = []
    src = ListSource(range(10 ** 6), delay=0.001)
    cap = CaptureThread(src, on_stop=stops.append, cv_threads=None)
    deadline = time.monotonic() + 30                  # frames flowing (a loaded machine: slower)
    while cap.frames <= 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    cap.stop()
    assert not cap.alive and stops == [] and cap.error is None and src.closed == 1
    assert cap.frames > 5
