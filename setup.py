"""Build steps pyproject.toml cannot express: the compiled drag callback, and the MAVLink
dialect's Python module generated from rigd/link/dialect/rigd.xml by pymavlink's mavgen."""
import pathlib
import runpy

import mujoco
from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = pathlib.Path(__file__).resolve().parent
MUJOCO_INCLUDE = pathlib.Path(mujoco.__file__).parent / "include"
DIALECT_PY = pathlib.Path("rigd") / "link" / "rigd_mavlink.py"


class BuildWithDialect(build_ext):
    def run(self):
        gen = runpy.run_path(str(ROOT / "rigd" / "link" / "dialect" / "mavgen_dialect.py"))
        gen["generate"]("Python3", ROOT / DIALECT_PY)
        if not self.inplace:  # a wheel: ship the generated module too
            target = pathlib.Path(self.build_lib) / DIALECT_PY
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes((ROOT / DIALECT_PY).read_bytes())
        super().run()


setup(
    cmdclass={"build_ext": BuildWithDialect},
    ext_modules=[
        Extension(
            "rigd.twin._drag",
            sources=["rigd/twin/_drag.c"],
            include_dirs=[str(MUJOCO_INCLUDE)],
            extra_compile_args=["-O2", "-std=c99"],
        )
    ],
)
