"""MAVLink 2 framing as the firmware does it, before pymavlink decodes a frame.

pymavlink's parser trusts a frame's length byte: one garbled length (up to 255) makes it
swallow the next ~267 bytes, a dozen commands or five telemetry frames, before it finds the
next frame. The firmware (mavlink_helpers.h with MAVLINK_MAX_PAYLOAD_LEN 40) refuses a
length it cannot hold, and unknown incompatibility flags, at the header, costing one byte;
a length it can hold but that is wrong costs that frame's bytes (its CRC fails). The virtual
rig frames exactly so (`split_frames`). The host does better: a frame whose CRC fails is
scanned again from the byte after its magic (`RigLink._feed` puts it back), so a garbled
length costs one byte there.
"""
from __future__ import annotations

from rigd.link import rigd_mavlink as mav

MAGIC = 0xFD
HEADER, CRC = 10, 2
FIRMWARE_MAX_PAYLOAD = 40            # rig_config.h MAVLINK_MAX_PAYLOAD_LEN
# the longest payload any message of the dialect has: nothing longer is a frame of ours
DIALECT_MAX_PAYLOAD = max(c.unpacker.size for c in mav.mavlink_map.values())


def split_frames(buf: bytearray, max_payload: int, limit: int | None = None) -> list[bytes]:
    """Remove and return the whole frames at the front of `buf` (at most `limit`); bytes
    that cannot start a frame are skipped, an incomplete frame stays for the next call."""
    frames, i, n = [], 0, len(buf)
    while limit is None or len(frames) < limit:
        j = buf.find(MAGIC, i)
        if j < 0:
            i = n
            break
        if j + 3 > n:
            i = j
            break
        length, incompat = buf[j + 1], buf[j + 2]
        if length > max_payload or incompat != 0:     # not a frame: skip the magic only
            i = j + 1
            continue
        end = j + HEADER + length + CRC
        if end > n:
            i = j
            break
        frames.append(bytes(buf[j:end]))
        i = end
    del buf[:i]
    return frames
