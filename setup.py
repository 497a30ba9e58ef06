"""Only the compiled drag callback needs setup.py; everything else is in pyproject.toml."""
import pathlib

import mujoco
from setuptools import Extension, setup

MUJOCO_INCLUDE = pathlib.Path(mujoco.__file__).parent / "include"

setup(
    ext_modules=[
        Extension(
            "rigd.twin._drag",
            sources=["rigd/twin/_drag.c"],
            include_dirs=[str(MUJOCO_INCLUDE)],
            extra_compile_args=["-O2", "-std=c99"],
        )
    ]
)
