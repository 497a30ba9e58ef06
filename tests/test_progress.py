"""Long commands show a progress bar on a terminal (tqdm, stderr), and nothing in pipes or
--json output (issue 13). RIGD_PROGRESS=1 stands in for the terminal here."""
import os
import subprocess
import sys


def rigd(*args, progress: bool):
    env = {**os.environ, "RIGD_PROGRESS": "1" if progress else "0"}
    return subprocess.run([sys.executable, "-m", "rigd.cli", *args], capture_output=True, text=True,
                          timeout=120, env=env)


def test_a_long_twin_run_shows_its_simulated_seconds():
    args = ("twin", "run", "--preset", "russell-anderson-1977", "--omega", "5", "--duration", "2", "--json")
    p = rigd(*args, progress=True)
    assert p.returncode == 0, p.stderr
    assert "twin run: 100%" in p.stderr and "2.0/2.0" in p.stderr and "sim s" in p.stderr
    q = rigd(*args, progress=False)                  # no terminal: no bar, and stdout is the JSON
    assert q.returncode == 0 and "%|" not in q.stderr
    assert q.stdout.lstrip().startswith("{")


def test_steady_counts_its_speeds():
    p = rigd("twin", "steady", "--preset", "russell-anderson-1977", "--omega", "1,2", "--spinup-s", "1",
             "--max-time-s", "20", "--json", progress=True)
    assert p.returncode == 0, p.stderr
    assert "steady: 100%" in p.stderr and "2/2" in p.stderr


def test_the_last_state_is_drawn_when_jobs_end_together(monkeypatch, capsys):
    # two cores finish their jobs within tqdm's redraw interval: the bar still ends at 100 %
    from rigd.progress import bar
    monkeypatch.setenv("RIGD_PROGRESS", "1")
    b = bar(total=2, desc="steady", unit="job")
    b.update(1)
    b.update(1)
    b.close()
    assert "steady: 100%" in capsys.readouterr().err
