"""The twin against the 1977 experiment (issue 17): the physical benchmark preset is closer to
[RA77]'s published tip radii than the ADAMS reproduction, at every Table A.1 speed the table
in the README quotes (`rigd twin experiment`)."""
import pytest

from rigd.twin.experiment import experiment_table, rms_error
from rigd.twin.reference import INCH

PHYS, ADAMS = "russell-anderson-1977-physical", "russell-anderson-1977"


@pytest.fixture(scope="module")
def rows():
    return experiment_table()


def test_the_physical_preset_beats_adams_before_the_jump(rows):
    phys = rms_error(rows, lambda r: r.model_m[PHYS]) / INCH
    adams = rms_error(rows, lambda r: r.adams_m) / INCH
    repro = rms_error(rows, lambda r: r.model_m[ADAMS]) / INCH
    # measured: 0.71 in against ADAMS's 1.16 (the reproduction preset 1.18); the 0.72 at 10 links
    assert phys <= 0.72 and adams == pytest.approx(1.16, abs=0.005) and repro == pytest.approx(adams, abs=0.05)
    over = [r for r in rows if 2.9 <= r.omega_rad_s <= 5.81]
    assert rms_error(over, lambda r: r.model_m[PHYS], [r.omega_rad_s for r in over]) / INCH <= 0.54


def test_past_the_jump_the_physical_narrow_branch_matches_the_experiment(rows):
    at = {round(r.omega_rad_s, 3): r for r in rows}
    narrow = at[8.711]
    assert narrow.model_m[PHYS] / INCH == pytest.approx(5.15, abs=0.05)         # measured 5.18
    assert narrow.model_m[ADAMS] / INCH == pytest.approx(4.42, abs=0.02)        # ADAMS itself 4.53
    # the open question (README): at 12.777 rad/s the experiment saw a steady 2.83 in; the
    # physical narrow branch is unstable there, the ADAMS drag form's is not
    assert not at[12.777].stable[PHYS] and at[12.777].stable[ADAMS]
    assert at[7.163].wide_only[PHYS]          # its lower fold (7.19 rad/s) lies above 7.163
