"""Recordings: Rerun streams of the rig and the twin (entities documented in README.md)."""
import os

# Rerun's Rust logger prints its file writer's errors to stderr (several lines with colour
# codes, read once when rerun is imported); rigd names those faults itself in one line
# (rigd.record.storage). Set before any rigd.record module imports rerun; a RUST_LOG the
# user set wins.
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd=off,re_sdk::recording_stream=off")
