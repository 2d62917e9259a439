"""The published-pixel policy's threshold rule (benchmarks/sparsification.py): the largest
threshold at most as often wrong as SGBM at 5 points more coverage, none when none is; and which
thresholds keep the filled figures of the previous default."""

from benchmarks.sparsification import choose, filled_not_worse

SGBM = {"coverage": 70.0, "err3": 5.0}
PREVIOUS = {"filled_err3": 9.5, "filled_epe": 3.1}


def _row(coverage, err3, filled_err3=9.0, filled_epe=3.0):
    return {
        "coverage": coverage,
        "err3": err3,
        "filled_err3": filled_err3,
        "filled_epe": filled_epe,
    }


def test_the_largest_threshold_meeting_the_policy():
    curve = {
        0.0: _row(90.0, 6.0),  # more often wrong than SGBM
        0.5: _row(86.0, 4.5),
        0.8: _row(81.0, 3.0, filled_err3=9.9),
        0.9: _row(74.0, 2.0),  # not 5 points denser than SGBM
    }
    assert choose(curve, SGBM, 5.0) == 0.8
    assert choose(curve, SGBM, 12.0) == 0.5
    assert choose(curve, SGBM, 20.0) is None


def test_the_thresholds_that_keep_the_filled_figures():
    curve = {
        0.0: _row(90.0, 6.0),
        0.5: _row(86.0, 4.5, filled_epe=3.2),  # the EPE got worse
        0.8: _row(81.0, 3.0, filled_err3=9.9),  # the > 3 px got worse
        0.9: _row(74.0, 2.0, filled_err3=9.5, filled_epe=3.1),  # equal is not worse
    }
    assert filled_not_worse(curve, PREVIOUS) == [0.0, 0.9]
