"""A plain (non-editable) install from a built wheel, outside the source tree: the commands
that need no source tree work, the ones that do say so, and the simulated rigs are not a
top-level `sim` module. (.ci/run also installs the wheel into a clean venv with its
dependencies and runs the main job and `rigd twin steady` from it.)"""
from __future__ import annotations

import os
import site
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_package_list_covers_every_package_folder():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "rigd").rglob("__init__.py")}
    found |= {".".join(("rigd._sim",) + p.parent.relative_to(ROOT / "sim").parts).rstrip(".")
              for p in (ROOT / "sim").rglob("__init__.py")}
    assert {f for f in found if "__pycache__" not in f} == listed


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """The wheel, built from a copy of the tracked files (no build/ in the checkout)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, files):
        if (ROOT / name).is_file() and not name.startswith(("tests/", "bench/", "firmware/test/")):
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            (src / name).write_bytes((ROOT / name).read_bytes())
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    (whl,) = (tmp / "dist").glob("rigd-*.whl")
    return whl


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory):
    """A fresh venv with the wheel installed (--no-deps); the dependencies come from this
    environment's site-packages through a .pth (appended: the venv's own rigd comes first,
    and this environment's editable rigd is not on that path)."""
    v = tmp_path_factory.mktemp("venv") / "v"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(v)], check=True)
    (pure,) = (v / "lib").glob("python3*/site-packages")
    (pure / "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(v / "bin" / "python"), "install", "-q",
                        "--no-deps", "--no-index", str(wheel)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return v


def run(venv, *args, cwd, env=None):
    env = dict(env or os.environ)
    env.pop("PYTHONPATH", None) if env is os.environ else None
    return subprocess.run([str(venv / "bin" / "rigd"), *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=300)


def test_the_wheel_has_no_top_level_sim(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert "sim" not in tops and tops <= {"rigd", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    for need in ("rigd/_sim/virtual_rig.py", "rigd/_sim/fil/harness.py", "rigd/link/rigd_mavlink.py",
                 "rigd/link/dialect/rigd.xml", "rigd/twin/presets/russell-anderson-1977.toml"):
        assert need in names
    assert any(n.startswith("rigd/twin/_drag") and n.endswith(".so") for n in names)


def test_installed_rigd_runs_a_sim_schedule_outside_the_tree(venv, tmp_path):
    (tmp_path / "sim").mkdir()                    # a foreign `sim` package where rigd runs
    (tmp_path / "sim" / "__init__.py").write_text("raise ImportError('the wrong sim')\n")
    schedule = tmp_path / "s.toml"
    schedule.write_text('name = "short"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = 3\n')
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    r = run(venv, "run", str(schedule), "--sim", "--no-record", "--json", cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    assert '"mean_rad_s"' in r.stdout
    r = subprocess.run([str(venv / "bin" / "python"), "-c", "import rigd.cli, importlib.util as u; "
                        "print(u.find_spec('sim'))"], capture_output=True, text=True, cwd="/")
    assert r.stdout.strip() == "None", "a top-level sim module is installed"


def test_installed_rigd_twin_steady_runs(venv, tmp_path):
    r = run(venv, "twin", "steady", "--preset", "russell-anderson-1977", "--omega", "0.968", "--json",
            cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "tip_radius" in r.stdout


def test_commands_that_need_the_source_tree_say_so(venv, tmp_path):
    r = run(venv, "sim", "--fil", "--link", str(tmp_path / "x"), cwd=tmp_path)
    assert r.returncode == 2 and "needs rigd's source tree" in r.stderr and "Traceback" not in r.stderr
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "avrdude").write_text("#!/bin/sh\nexit 0\n")
    (bin_dir / "avrdude").chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    r = run(venv, "flash", "--port", "/dev/null", cwd=tmp_path, env=env)
    assert r.returncode == 2 and "give --hex FILE" in r.stderr and "Traceback" not in r.stderr
    r = run(venv, "doctor", "--port", str(tmp_path / "none"), cwd=tmp_path)
    assert "simavr harness" in r.stdout and "no source tree" in r.stdout and "Traceback" not in r.stderr


def test_a_missing_optional_dependency_names_its_extra(monkeypatch, capsys):
    import argparse

    import rigd.cli as cli

    def needs_plots(args):
        raise ModuleNotFoundError("No module named 'dask'", name="dask")
    parser = argparse.ArgumentParser()
    parser.set_defaults(func=needs_plots)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    assert cli.main([]) == 2
    assert "needs the optional dependency dask: pip install 'rigd[dask]'" in capsys.readouterr().err
