import math

import numpy as np
import pytest

from stereowide_ros.evaluation.metrics import (
    bad_pixel_rate,
    d1_error,
    density,
    epe,
    evaluate_frame,
    interpolate_background,
)

NAN = np.nan


def test_bad_pixel_rate_by_hand():
    gt = np.array([[10.0, 10.0, NAN, 10.0]])
    pred = np.array([[10.5, 13.5, 0.0, 12.0]])
    # errors 0.5, 3.5, (no GT), 2.0 -> >2: 1 of 3; >3: 1 of 3; >0.4: 3 of 3
    assert bad_pixel_rate(pred, gt, 2) == pytest.approx(100 / 3)
    assert bad_pixel_rate(pred, gt, 3) == pytest.approx(100 / 3)
    assert bad_pixel_rate(pred, gt, 0.4) == pytest.approx(100.0)
    # a mask restricts the evaluated pixels
    assert bad_pixel_rate(pred, gt, 2, mask=np.array([[True, False, True, True]])) == 0.0


def test_missing_predictions_count_as_errors():
    gt = np.array([[5.0, 5.0]])
    assert bad_pixel_rate(np.array([[NAN, 5.0]]), gt, 3) == 50.0
    assert bad_pixel_rate(np.array([[-1.0, 5.0]]), gt, 3) == 50.0
    assert epe(np.array([[NAN, 6.0]]), gt) == 1.0
    assert density(np.array([[NAN, 6.0, -1.0, 0.0]])) == 50.0


def test_d1_five_percent_clause():
    gt = np.array([[100.0, 100.0, 20.0, 20.0]])
    pred = np.array([[104.0, 106.0, 24.0, 22.0]])
    # 4 px at 100 is > 3 px but only 4 % -> ok; 6 px > 5 % -> bad; 4 px at 20 = 20 % -> bad; 2 px
    # ok
    assert d1_error(pred, gt) == pytest.approx(50.0)


def test_empty_masks_give_nan():
    gt = np.full((2, 2), NAN)
    pred = np.zeros((2, 2))
    assert math.isnan(bad_pixel_rate(pred, gt, 3))
    assert math.isnan(d1_error(pred, gt))
    assert math.isnan(epe(pred, gt))
    gt2 = np.ones((2, 2))
    assert math.isnan(bad_pixel_rate(pred, gt2, 3, mask=np.zeros((2, 2), bool)))
    r = evaluate_frame(pred, gt2, None)
    assert math.isnan(r[">3px noc"]) and r[">3px all"] == 0.0


def test_interpolation_takes_background():
    pred = np.array([[NAN, 5.0, NAN, NAN, 9.0, -1.0], [NAN] * 6], dtype=np.float32)
    out = interpolate_background(pred)
    assert out[0].tolist() == [5.0, 5.0, 5.0, 5.0, 9.0, 9.0]
    assert np.isnan(out[1]).all()
    assert np.isnan(pred[0, 0])  # input untouched


def test_shape_mismatch():
    with pytest.raises(ValueError, match="shape"):
        bad_pixel_rate(np.zeros((2, 3)), np.zeros((2, 2)), 3)
