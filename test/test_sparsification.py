"""The published-pixel policy's threshold rule (benchmarks/sparsification.py): the largest
threshold at most as often wrong as every SGBM setting at 5 points more coverage than every one
whose filled figures are no worse than the dense output's (threshold 0), none when none is."""

from benchmarks.sparsification import choose, filled_not_worse, targets

SGBM = {"one": {"coverage": 70.0, "err3": 5.0}}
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
        0.0: _row(90.0, 6.0, filled_err3=9.5),  # more often wrong than SGBM
        0.5: _row(86.0, 4.5),
        0.7: _row(83.0, 3.5, filled_epe=3.0),  # as good as the dense output when filled
        0.8: _row(81.0, 3.0, filled_err3=9.9),  # its holes cost the filled > 3 px
        0.9: _row(74.0, 2.0),  # not 5 points denser than SGBM
    }
    assert choose(curve, SGBM, 5.0) == 0.7
    assert choose(curve, SGBM, 14.0) == 0.5
    assert choose(curve, SGBM, 20.0) is None
    # a dense output whose filled > 3 px is worse than 0.8's lets 0.8 through
    worse_dense = {**curve, 0.0: _row(90.0, 6.0, filled_err3=10.0)}
    assert choose(worse_dense, SGBM, 5.0) == 0.8


def test_the_thresholds_that_keep_the_filled_figures():
    curve = {
        0.0: _row(90.0, 6.0),
        0.5: _row(86.0, 4.5, filled_epe=3.2),  # the EPE got worse
        0.8: _row(81.0, 3.0, filled_err3=9.9),  # the > 3 px got worse
        0.9: _row(74.0, 2.0, filled_err3=9.5, filled_epe=3.1),  # equal is not worse
    }
    assert filled_not_worse(curve, PREVIOUS) == [0.0, 0.9]


def test_the_goal_holds_against_every_sgbm_setting():
    """The least wrong setting sets the error, the densest one the coverage: here no single
    setting is both, and each alone would allow a threshold the other rules out."""
    sgbm = {
        "strong": {"coverage": 70.0, "err3": 4.0},
        "dense": {"coverage": 75.0, "err3": 5.0},
    }
    assert targets(sgbm, 5.0) == (4.0, 80.0)
    curve = {
        0.0: _row(90.0, 6.0),
        0.5: _row(86.0, 4.5),  # within 5 points of "dense" but more often wrong than "strong"
        0.8: _row(81.0, 3.0),
        0.9: _row(77.0, 2.0),  # 5 points denser than "strong", not than "dense"
    }
    assert choose(curve, sgbm, 5.0) == 0.8
    assert choose(curve, {"strong": sgbm["strong"]}, 5.0) == 0.9
    assert choose(curve, {"dense": sgbm["dense"]}, 5.0) == 0.8
    assert choose({t: curve[t] for t in (0.0, 0.5, 0.9)}, sgbm, 5.0) is None
