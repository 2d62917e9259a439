import math

import numpy as np
import pytest

from stereowide_ros.evaluation.metrics import (
    BAND_ROWS,
    bad_pixel_rate,
    border_bands,
    coverage,
    d1_error,
    density,
    epe,
    evaluate_frame,
    interpolate_background,
    published_error,
    published_metrics,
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


def test_published_error_counts_only_predicted_gt_pixels():
    gt = np.array([[10.0, 10.0, 10.0, np.nan], [10.0, 10.0, 10.0, 10.0]], np.float32)
    pred = np.array([[10.5, 20.0, np.nan, 10.0], [-1.0, 10.0, 14.0, 9.0]], np.float32)
    # GT pixels: 7; predicted among them: 5 (NaN and -1 are holes); wrong (> 3 px): 20 and 14
    assert coverage(pred, gt) == pytest.approx(100.0 * 5 / 7)
    assert published_error(pred, gt, 3.0) == pytest.approx(100.0 * 2 / 5)
    # the same holes are errors for bad_pixel_rate, which is what filling hides
    assert bad_pixel_rate(pred, gt, 3.0) == pytest.approx(100.0 * 4 / 7)
    assert math.isnan(published_error(np.full_like(gt, np.nan), gt, 3.0))
    mask = np.zeros_like(gt, bool)
    mask[1] = True
    assert published_error(pred, gt, 3.0, mask) == pytest.approx(100.0 / 3)


def test_border_bands():
    bands = border_bands((40, 50), 20)
    assert bands["top"][:BAND_ROWS].all() and not bands["top"][BAND_ROWS:].any()
    assert bands["bottom"][-BAND_ROWS:].all() and not bands["bottom"][:-BAND_ROWS].any()
    assert bands["left"][:, :20].all() and not bands["left"][:, 20:].any()
    # a search range wider than the image: the whole width
    assert border_bands((8, 10), 64)["left"].all()


def test_published_metrics_per_band():
    gt = np.full((40, 60), 12.0, np.float32)
    pred = gt.copy()
    pred[-BAND_ROWS:, :30] = 40.0  # wrong in the bottom band's left half
    pred[:5] = np.nan  # holes at the top
    m = published_metrics(pred, gt, 10)
    assert m[">3px published bottom"] == pytest.approx(50.0)
    assert m[">3px published top"] == 0.0
    assert m["coverage top"] == pytest.approx(100.0 * 11 / 16)
    assert m["coverage"] == pytest.approx(100.0 * 35 / 40)
    assert m[">3px published"] == pytest.approx(100.0 * (16 * 30) / (35 * 60))
