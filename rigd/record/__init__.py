"""Recordings: Rerun streams of the rig and the twin (entities documented in README.md)."""
