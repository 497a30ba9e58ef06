"""The README's two commands are the ones that work: CI runs the test command verbatim."""
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _commands():
    text = (ROOT / "README.md").read_text()
    return [line.strip() for line in text.splitlines() if line.startswith("python3 -m venv .venv")]


def test_ci_runs_the_readme_test_command_verbatim():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    test_cmd = [c for c in _commands() if "pytest" in c]
    assert len(test_cmd) == 1
    assert test_cmd[0] in [line.strip() for line in ci]


def test_readme_main_command_runs_a_shipped_schedule_on_the_sim():
    main = [c for c in _commands() if "pytest" not in c]
    assert len(main) == 1 and "--sim" in main[0]
    schedule = [w for w in main[0].split() if w.endswith(".toml")]
    assert schedule and (ROOT / schedule[0]).exists()
