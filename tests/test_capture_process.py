"""A real-time camera's capture, detection and JPEG encoding in a process of its own
(rigd.camera.capture_process, issue 22 item 3): a replayed image folder read by a child
process, its results in rigd's queue, its ends reported as CaptureThread reports them."""
import math
import os
import signal
import time

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from rigd.camera.capture import CaptureThread
from rigd.camera.capture_process import CaptureProcess, FrameInfo, source_spec
from rigd.camera.detect import DetectSettings
from rigd.camera.frames import Frame
from rigd.camera.sources import ReplayCamera, V4L2Camera, open_source

FPS = 30


def frames(folder, n=45):
    """A plain backdrop, a line and a red bead, moving (as tests/test_camera_run.py makes them)."""
    folder.mkdir()
    for k in range(n):
        img = np.full((480, 640, 3), 228, np.uint8)
        x = 320 + 120 * math.cos(0.3 * k)
        cv2.line(img, (330, 60), (int(x), 300), (40, 40, 40), 2, cv2.LINE_AA)
        cv2.circle(img, (int(x), 300), 5, (30, 30, 220), -1, cv2.LINE_AA)
        cv2.imwrite(str(folder / f"f{k:03d}.png"), img)
    return folder


def wait_for(cond, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def gone(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_a_replayed_folder_is_read_detected_and_encoded_in_a_child_process(tmp_path):
    n = 45                                                     # 1.5 s at 30 fps, then it ends
    source = open_source("c", str(frames(tmp_path / "cam", n)))
    stops, items = [], []
    cap = CaptureProcess(source, DetectSettings(), image_period=0.5, queue_size=n + 1, on_stop=stops.append)
    wait_for(lambda: cap.pid is not None)
    pid = cap.pid
    # the work is another process's, a child of this one
    assert pid != os.getpid()
    ppid = next(int(line.split()[1]) for line in open(f"/proc/{pid}/status") if line.startswith("PPid:"))
    assert ppid == os.getpid()
    wait_for(lambda: not cap.alive)
    items = cap.get_all()
    assert stops == ["camera c ended (end of its source)"] and cap.error == stops[0]
    # every frame, in order, with its detection: the bead found where it was drawn
    assert [f.index for f, _ in items] == list(range(n))
    assert all(isinstance(f, FrameInfo) and f.image_shape == (480, 640, 3) for f, _ in items)
    for k, (f, (det, _)) in enumerate(items):
        assert det.found and det.tip_from == "bead"
        assert det.tip_px[0] == pytest.approx(320 + 120 * math.cos(0.3 * k), abs=1.5)
    stamps = [f.host_s for f, _ in items]
    assert all(b > a for a, b in zip(stamps, stamps[1:])) and stamps[0] <= time.monotonic()
    # one JPEG a half second by the frames' own times (1.47 s of them at 30 fps: at 0, 0.5 and
    # 1.0; a loaded machine's child, at nice 10, may read them slower): the first frame at or
    # past each half second
    jpegs = [(f.host_s, r[1]) for f, r in items if r[1] is not None]
    gap = max(b - a for a, b in zip(stamps, stamps[1:]))
    due, want = -math.inf, []
    for t in stamps:
        if t - due >= 0.5:
            due = t
            want.append(t)
    print(f"{len(jpegs)} JPEGs over {stamps[-1] - stamps[0]:.2f} s of frames (largest frame gap {gap * 1e3:.0f} ms)")
    assert [t for t, _ in jpegs] == want and len(want) >= 3
    image = cv2.imdecode(np.frombuffer(jpegs[0][1], np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (480, 640, 3)
    s = cap.stats()
    print(f"capture process: {s}")
    assert (s["frames"], s["dropped"], s["skipped"], s["queued"], s["alive"]) == (n, 0, 0, 0, False)
    assert s["pid"] == pid and s["process_errors"] == 0 and s["process_error"] is None
    assert 0 < s["process_ms"] < 500 and 1 < s["fps"] <= FPS * 1.05
    assert s["error"] == stops[0] and cap.images == len(jpegs)
    cap.stop()
    assert gone(pid) and cap.exitcode == 0 and stops == [stops[0]]


def test_stop_ends_the_child_and_is_not_an_event_and_a_failing_detection_is_counted(tmp_path):
    # a looping replay never ends by itself; settings detect() cannot use make every frame fail
    source = ReplayCamera("c", frames(tmp_path / "cam", 10), realtime=True, loop=True)
    stops = []
    cap = CaptureProcess(source, "not settings", queue_size=3, on_stop=stops.append)
    wait_for(lambda: cap.frames >= 8)
    pid = cap.pid
    os.kill(pid, signal.SIGINT)                     # Ctrl-C at a terminal: rigd's, not the child's
    n = cap.frames
    wait_for(lambda: cap.frames >= n + 3)
    t = time.monotonic()
    cap.stop()
    took = time.monotonic() - t
    assert not cap.alive and gone(pid) and stops == [] and cap.error is None and took < 2.5
    s = cap.stats()
    assert s["queued"] == 3 and s["dropped"] == s["frames"] - 3          # the oldest dropped when full
    assert s["process_errors"] == s["frames"] > 10 and "AttributeError" in s["process_error"]
    assert [r for _, r in cap.get_all()] == [None] * 3


def test_a_child_that_dies_is_the_cameras_stop_said_so(tmp_path):
    source = ReplayCamera("c", frames(tmp_path / "cam", 5), realtime=True, loop=True)
    stops = []
    cap = CaptureProcess(source, DetectSettings(), on_stop=stops.append)
    wait_for(lambda: cap.frames >= 3)
    os.kill(cap.pid, signal.SIGKILL)
    wait_for(lambda: not cap.alive, 10)
    assert stops == ["camera c stopped: its capture process ended unexpectedly (killed by signal 9)"]
    cap.stop()
    assert gone(cap.pid)


class FakeV4L2:
    opened = True

    def __init__(self, device, api=None):
        pass

    def isOpened(self):
        return True

    def set(self, prop, value):
        return True

    def get(self, prop):
        return 30.0 if prop == cv2.CAP_PROP_FPS else 0.0

    def grab(self):
        return True

    def retrieve(self):
        return True, np.zeros((480, 640, 3), np.uint8)

    def release(self):
        pass


def test_a_v4l2_camera_is_released_here_and_opened_again_in_the_child(tmp_path, monkeypatch):
    node = tmp_path / "video7"                     # here a fake VideoCapture opens it; the
    node.write_text("")                            # child's real one cannot: its own words come back
    monkeypatch.setattr(cv2, "VideoCapture", FakeV4L2)
    cam = V4L2Camera("left", str(node), width=320, height=240, fps=15)
    assert source_spec(cam) == ("v4l2", {"name": "left", "device": str(node), "width": 320, "height": 240,
                                         "fps": 15.0})
    stops = []
    cap = CaptureProcess(cam, DetectSettings(), on_stop=stops.append)
    wait_for(lambda: not cap.alive)
    assert cam._closed                              # this process's copy released before the child opened it
    assert len(stops) == 1 and stops[0].startswith(f"camera left: {node} exists but does not open"), stops
    cap.stop()


def test_a_real_time_camera_run_captures_in_a_process_and_a_fake_source_in_a_thread(tmp_path):
    from rigd.camera.run import CameraChannel, CameraRun

    class Fake:
        name, width, height, fps = "fake", 4, 4, 30.0

        def __init__(self):
            self.n = 0

        def read(self):
            time.sleep(0.01)
            self.n += 1
            return Frame(np.zeros((4, 4, 3), np.uint8), time.monotonic(), self.n)

        def close(self):
            pass

    replay = open_source("c", str(frames(tmp_path / "cam", 10)))
    assert source_spec(Fake()) is None and source_spec(replay)[0] == "replay"
    run = CameraRun([CameraChannel("c", replay, None), CameraChannel("fake", Fake(), None)], realtime=True)
    run.start()
    try:
        assert isinstance(run.channels[0].capture, CaptureProcess)
        assert isinstance(run.channels[1].capture, CaptureThread)
        wait_for(lambda: run.channels[0].capture.frames >= 1)
    finally:
        out = run.close()
    assert out["c"]["pid"] not in (None, os.getpid()) and gone(out["c"]["pid"])
