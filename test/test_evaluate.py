"""SGBM baseline, visualisation, aggregation/table formatting and an end-to-end stereowide-eval
run."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from stereowide_ros.cli import eval as eval_cli
from stereowide_ros.evaluation import evaluate
from stereowide_ros.evaluation.colorize import (
    ERROR_BAD_RGB,
    ERROR_MISSING_RGB,
    ERROR_OK_RGB,
    colorize_disparity,
    error_image,
    save_png,
    side_by_side,
)
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.evaluation.metrics import bad_pixel_rate, interpolate_background
from stereowide_ros.model.checkpoint import save_checkpoint
from stereowide_ros.model.network import NetworkConfig, StereoNetwork, arithmetic
from stereowide_ros.model.siamese import SiameseConfig
from stereowide_ros.model.sgbm import (
    opencv_recommended,
    recommended_3way,
    SGBMConfig,
    num_disparities_for,
    run_sgbm,
    stereo_image_proc_defaults,
    tuned,
)

NAN = float("nan")


# ---------------------------------------------------------------- SGBM


@pytest.mark.parametrize(
    "d, expected", [(1, 16), (15, 16), (16, 32), (20, 32), (64, 80), (228, 240)]
)
def test_num_disparities_covers_max_disparity(d, expected):
    n = num_disparities_for(d)
    assert n == expected
    assert n % 16 == 0 and n - 1 >= d  # search 0..n-1 includes d


def test_num_disparities_with_min_disparity():
    assert num_disparities_for(20, min_disparity=8) == 16  # 8..23 covers 20
    with pytest.raises(ValueError):
        num_disparities_for(3, min_disparity=8)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError):
        SGBMConfig(num_disparities=20)
    with pytest.raises(ValueError):
        SGBMConfig(block_size=4)
    with pytest.raises(ValueError):
        SGBMConfig(p1=400, p2=200)
    with pytest.raises(ValueError):
        SGBMConfig(mode="nope")


def test_stereo_image_proc_defaults_are_the_nodes_defaults():
    c = stereo_image_proc_defaults()
    assert (c.block_size, c.pre_filter_cap, c.min_disparity, c.num_disparities) == (15, 31, 0, 64)
    assert (c.uniqueness_ratio, c.speckle_window_size, c.speckle_range, c.disp12_max_diff) == (
        15,
        100,
        4,
        0,
    )
    assert (c.p1, c.p2, c.mode) == (200, 400, "sgbm")


def test_tuned_penalties_scale_with_block_size():
    c = tuned(96)
    assert c.num_disparities == 96
    assert c.p1 == 16 * c.block_size**2 and c.p2 == 64 * c.block_size**2
    r = opencv_recommended(96)
    assert r.p1 == 8 * r.block_size**2 and r.p2 == 32 * r.block_size**2 and r.mode == "hh"
    # the "block 5, 3-way" baseline: the same but for the mode
    three = recommended_3way(96)
    assert three.mode == "3way" and replace(three, mode="hh") == r


@pytest.mark.parametrize("seed", [0, 1])
def test_tuned_sgbm_is_accurate_on_synthetic_pair(seed):
    s = make_pair(SyntheticConfig(height=96, width=160, max_disp=24), seed)
    d = run_sgbm(s.left, s.right, tuned(), max_disparity=24)
    assert d.dtype == np.float32 and d.shape == s.disparity.shape
    # the left numDisparities (= 32) columns cannot be searched: SGBM must mark them invalid (NaN)
    assert np.isnan(d[:, :32]).all()
    assert bad_pixel_rate(d, s.disparity, 3.0, s.nonocc) < 25.0
    searchable = s.nonocc.copy()
    searchable[:, :32] = False
    assert bad_pixel_rate(d, s.disparity, 3.0, searchable) < 8.0
    assert bad_pixel_rate(interpolate_background(d), s.disparity, 3.0, s.nonocc) < 15.0
    valid = np.isfinite(d)
    assert d[valid].min() >= 0 and d[valid].max() <= 32


def test_sgbm_rgb_input_is_converted_to_gray():
    s = make_pair(SyntheticConfig(height=48, width=96, max_disp=12), 3)
    gray = run_sgbm(s.left, s.right, tuned(), 12)
    rgb = run_sgbm(
        np.repeat(s.left[..., None], 3, 2), np.repeat(s.right[..., None], 3, 2), tuned(), 12
    )
    np.testing.assert_array_equal(np.isnan(gray), np.isnan(rgb))
    np.testing.assert_array_equal(np.nan_to_num(gray), np.nan_to_num(rgb))
    with pytest.raises(ValueError):
        run_sgbm(s.left.astype(np.float32), s.right, tuned(), 12)
    with pytest.raises(ValueError):
        run_sgbm(s.left, s.right[:, :-1], tuned(), 12)


@pytest.mark.parametrize("width", [20, 31, 32, 48])
def test_sgbm_on_a_frame_no_wider_than_its_search_gives_no_disparity(width):
    """OpenCV 5.1's SGBM fails an assertion on a frame as wide as numDisparities and crashes
    the process (SIGSEGV) on a narrower one: such a frame is all in the band SGBM cannot
    search, so it is all invalid; a wider one is searched as usual.  In a subprocess, so
    that a crash fails the test instead of ending the run."""
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from stereowide_ros.model.sgbm import recommended_3way, run_sgbm\n"
        f"a = np.random.default_rng(0).integers(0, 256, (24, {width}), dtype=np.uint8)\n"
        "d = run_sgbm(a, a, recommended_3way(), 16)\n"  # numDisparities 32
        "print(int(np.isfinite(d).sum()), d.shape)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    n, shape = out.stdout.split(maxsplit=1)
    assert shape.strip() == f"(24, {width})"
    assert (int(n) == 0) if width <= 32 else (int(n) > 0)


# ---------------------------------------------------------------- colorize


def test_colorize_disparity_shape_dtype_and_invalid_black():
    d = np.array([[0.0, 5.0, 10.0, 20.0], [np.nan, -1.0, 2.5, 7.5]], np.float32)
    rgb = colorize_disparity(d, 10.0)
    assert rgb.shape == (2, 4, 3) and rgb.dtype == np.uint8
    assert (rgb[1, 0] == 0).all() and (rgb[1, 1] == 0).all()
    assert (rgb[0].sum(axis=1) > 0).all()  # valid pixels, even d = 0, are not black
    np.testing.assert_array_equal(rgb[0, 2], rgb[0, 3])  # above max_disp is clipped to max_disp
    assert not np.array_equal(rgb[0, 0], rgb[0, 2])
    with pytest.raises(ValueError):
        colorize_disparity(d, 0.0)
    with pytest.raises(ValueError):
        colorize_disparity(np.zeros((2, 2, 3), np.float32), 10.0)


def test_error_image_classes():
    gt = np.array([[10.0, 10.0, 10.0, np.nan]], np.float32)
    pred = np.array([[11.0, 20.0, np.nan, 3.0]], np.float32)
    e = error_image(pred, gt, threshold=3.0)
    assert e.shape == (1, 4, 3) and e.dtype == np.uint8
    assert tuple(e[0, 0]) == ERROR_OK_RGB
    assert tuple(e[0, 1]) == ERROR_BAD_RGB
    assert tuple(e[0, 2]) == ERROR_MISSING_RGB  # a missing prediction is an error (red family)
    assert e[0, 2, 0] > e[0, 2, 1] and e[0, 1, 0] > e[0, 1, 1]
    assert (e[0, 3] == 0).all()  # no GT -> black
    neg = error_image(np.array([[-1.0]], np.float32), np.array([[1.0]], np.float32))
    assert tuple(neg[0, 0]) == ERROR_MISSING_RGB


def test_save_png_round_trip_keeps_rgb_order(tmp_path):
    img = np.zeros((4, 6, 3), np.uint8)
    img[..., 0] = 200  # pure red in RGB
    p = tmp_path / "sub" / "x.png"
    save_png(p, side_by_side(img, np.full((4, 2), 7, np.uint8)))
    back = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
    assert back.shape == (4, 8, 3)
    assert (back[:, :6, 0] == 200).all() and (back[:, :6, 1:] == 0).all()
    assert (back[:, 6:] == 7).all()


# ---------------------------------------------------------------- aggregate / tables


def _metrics(all3: float, noc3: float) -> dict[str, float]:
    return {
        ">2px all": all3 + 1,
        ">2px noc": noc3 + 1 if math.isfinite(noc3) else NAN,
        ">3px all": all3,
        ">3px noc": noc3,
        ">5px all": all3 - 1,
        ">5px noc": noc3 - 1 if math.isfinite(noc3) else NAN,
        "D1 all": all3 / 2,
        "EPE all": 1.0,
        "density": 80.0,
    }


def _records() -> list[dict]:
    return [
        {
            "frame": "a",
            "method": "net",
            "max_disparity": 16,
            "runtime_s": 1.0,
            "raw": _metrics(10.0, 4.0),
            "interp": _metrics(8.0, 2.0),
        },
        {
            "frame": "a",
            "method": "sgbm",
            "max_disparity": 16,
            "runtime_s": 0.1,
            "raw": _metrics(30.0, 20.0),
            "interp": _metrics(12.0, 6.0),
        },
        {
            "frame": "b",
            "method": "net",
            "max_disparity": 32,
            "runtime_s": 3.0,
            "raw": _metrics(20.0, NAN),
            "interp": _metrics(16.0, NAN),
        },
        {
            "frame": "b",
            "method": "sgbm",
            "max_disparity": 32,
            "runtime_s": 0.3,
            "raw": _metrics(50.0, NAN),
            "interp": _metrics(20.0, NAN),
        },
    ]


def test_aggregate_means_and_nonocc_only_over_frames_with_mask():
    agg = evaluate.aggregate(_records())
    assert list(agg) == ["net", "sgbm"]
    net = agg["net"]
    assert net["frames"] == 2 and net["nonocc_frames"] == 1
    assert net["runtime_s"] == pytest.approx(2.0)
    assert net["raw"][">3px all"] == pytest.approx(15.0)
    assert net["raw"][">3px noc"] == pytest.approx(4.0)  # frame b has no mask: not averaged in
    assert net["raw"][">5px noc"] == pytest.approx(3.0)
    assert net["interp"][">3px all"] == pytest.approx(12.0)
    assert agg["sgbm"]["raw"]["D1 all"] == pytest.approx(20.0)
    assert agg["sgbm"]["interp"][">3px noc"] == pytest.approx(6.0)


def test_aggregate_all_nan_stays_nan():
    recs = [r for r in _records() if r["frame"] == "b"]
    agg = evaluate.aggregate(recs)
    assert agg["net"]["nonocc_frames"] == 0
    assert math.isnan(agg["net"]["raw"][">3px noc"])
    assert agg["net"]["raw"][">3px all"] == pytest.approx(20.0)


def test_format_table_layout_and_nan():
    agg = evaluate.aggregate(_records())
    rows = evaluate.table_rows(agg, "raw")
    rows["empty"] = {">3px all": NAN}
    table = evaluate.format_table(rows)
    lines = table.splitlines()
    assert lines[0] == (
        "| method | EPE All (px) | >1px All | >2px Non-Occ | >2px All | >3px Non-Occ | "
        ">3px All | >5px Non-Occ | >5px All | D1 All | density % | runtime (s) |"
    )
    assert lines[1].startswith("|---|") and lines[1].count("---:") == 11
    assert lines[2] == (
        "| net | 1.00 | n/a | 5.00 | 16.00 | 4.00 | 15.00 | 3.00 | 14.00 | 7.50 | 80.00 | 2.000 |"
    )
    assert lines[3].startswith("| sgbm | 1.00 | n/a | 21.00 | 41.00 | 20.00 | 40.00 |")
    assert lines[4] == "| empty | " + " | ".join(["n/a"] * 11) + " |"
    assert len(lines) == 5


def test_format_per_frame():
    t = evaluate.format_per_frame(_records()).splitlines()
    assert t[0] == "| frame | D | net | sgbm |"
    assert t[2] == "| a | 16 | 10.00 / 8.00 | 30.00 / 12.00 |"
    assert t[3] == "| b | 32 | 20.00 / 16.00 | 50.00 / 20.00 |"


def test_format_published_per_frame():
    recs = _records()
    recs[0]["published"] = {"coverage": 80.0, ">3px published": 2.5, ">3px published bottom": 7.0}
    recs[1]["published"] = {"coverage": 70.0, ">3px published": 4.0}  # no bottom band figure
    t = evaluate.format_published_per_frame(recs).splitlines()
    assert t[0] == "| frame | D | net | sgbm |"
    assert t[2] == "| a | 16 | 80.00 / 2.50 / 7.00 | 70.00 / 4.00 / n/a |"
    assert t[3] == "| b | 32 | n/a / n/a / n/a | n/a / n/a / n/a |"


def test_search_ranges_and_checkpoint_specs(tmp_path):
    assert evaluate.search_range("kitti2015/000004") == 228
    assert evaluate.search_range("middlebury/tsukuba") == 16
    assert evaluate.search_range("middlebury/Reindeer") == 128
    assert evaluate.search_range("eth3d/terrace") == 64
    with pytest.raises(ValueError):
        evaluate.search_range("sceneflow/0001")
    assert evaluate.parse_checkpoint_spec("a/b.pt:mine") == (Path("a/b.pt"), "mine")
    assert evaluate.parse_checkpoint_spec("a/b.pt") == (Path("a/b.pt"), None)
    odd = tmp_path / "w:1.pt"  # an existing path is never split at its colon
    odd.write_bytes(b"")
    assert evaluate.parse_checkpoint_spec(str(odd)) == (odd, None)


# ---------------------------------------------------------------- end to end


def _write_middlebury_scene(
    root: Path, scene: str, scale: int, seed: int, with_nonocc: bool
) -> None:
    s = make_pair(
        SyntheticConfig(height=40, width=72, min_disp=2.0, max_disp=14.0, n_objects=2), seed
    )
    d = root / "middlebury" / scene
    d.mkdir(parents=True)
    assert s.max_gt * scale <= 255  # GT must fit the 8-bit PNG encoding
    cv2.imwrite(str(d / "im0.png"), s.left)
    cv2.imwrite(str(d / "im1.png"), s.right)
    cv2.imwrite(
        str(d / "disp0.png"), np.clip(np.round(s.disparity * scale), 1, 255).astype(np.uint8)
    )
    if with_nonocc:
        cv2.imwrite(str(d / "nonocc.png"), np.where(s.nonocc, 255, 0).astype(np.uint8))


@pytest.fixture
def tiny_split(tmp_path) -> tuple[Path, Path]:
    data = tmp_path / "data"
    _write_middlebury_scene(data, "tsukuba", 16, seed=1, with_nonocc=True)
    _write_middlebury_scene(data, "venus", 8, seed=2, with_nonocc=False)
    (data / "splits").mkdir()
    split = data / "splits" / "tiny.txt"
    split.write_text("# two synthetic scenes\nmiddlebury/tsukuba\nmiddlebury/venus\n")
    ckpt = tmp_path / "s4.pt"
    save_checkpoint(
        StereoNetwork(NetworkConfig(siamese=SiameseConfig(variant="S4"))), ckpt, train_max_disp=16
    )
    return split, ckpt


def test_end_to_end(tiny_split, tmp_path, capsys):
    split, ckpt = tiny_split
    out = tmp_path / "eval"
    rc = eval_cli.main(
        [
            "--split",
            str(split),
            "--checkpoint",
            str(ckpt),
            "--checkpoint",
            f"{ckpt}:untrained",
            "--sgbm",
            "both",
            "--out",
            str(out),
            "--no-compile",
            "--refine",
            "none",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    md = (out / "results.md").read_text()
    assert "| method | EPE All (px) | >1px All | >2px Non-Occ |" in printed
    labels = ["S4-learned", "untrained", "SGBM (stereo_image_proc defaults)", "SGBM (tuned)"]
    rows = [ln for ln in md.splitlines() if ln.startswith("| ")]
    for label in labels:
        assert (
            sum(ln.startswith(f"| {label} |") for ln in rows) == 3
        )  # raw, interpolated and published-pixel tables
    assert "1 of 2 frames" in md and "middlebury/venus" in md
    # what the default precision (auto) resolved to, named beside each network
    used = arithmetic("auto", torch.device("cpu"))
    assert f"S4-learned ({ckpt}, {used})" in md
    res = json.loads((out / "results.json").read_text())
    assert res["methods"]["S4-learned"]["arithmetic"] == used
    assert list(res["aggregate"]) == labels
    assert len(res["per_frame"]) == 2 * len(labels)
    assert res["max_disparity"] == {"middlebury/tsukuba": 16, "middlebury/venus": 32}
    for label in labels:
        a = res["aggregate"][label]
        assert a["frames"] == 2 and a["nonocc_frames"] == 1
        assert 0 <= a["raw"][">3px all"] <= 100 and a["runtime_s"] > 0
        assert a["interp"]["density"] >= a["raw"]["density"]
        pub = a["published"]
        assert 0 <= pub["coverage"] <= 100 and 0 <= pub[">3px published"] <= 100
        # among published pixels, holes count neither way: never more wrong than the raw rate
        assert pub[">3px published"] * pub["coverage"] / 100 <= a["raw"][">3px all"] + 1e-6

    # the same checkpoint under two labels: evaluated twice, the same numbers (only the time
    # differs)
    def strip(a):
        return {k: v for k, v in a.items() if k != "runtime_s"}

    assert strip(res["aggregate"]["S4-learned"]) == strip(res["aggregate"]["untrained"])

    def rows_of(label):
        return [
            strip({k: v for k, v in r.items() if k != "method"})
            for r in res["per_frame"]
            if r["method"] == label
        ]

    assert rows_of("S4-learned") == rows_of("untrained") and len(rows_of("S4-learned")) == 2

    # and the same table rows (raw and interpolated) but for the runtime, the last column
    def cells(label):
        return [ln.split(" | ")[1:-1] for ln in rows if ln.startswith(f"| {label} |")]

    assert len(cells("S4-learned")) == 3 and cells("S4-learned") == cells("untrained")
    venus = [r for r in res["per_frame"] if r["frame"] == "middlebury/venus"]
    assert all(r["raw"][">3px noc"] is None for r in venus)  # NaN written as null
    tuned_agg = res["aggregate"]["SGBM (tuned)"]["interp"][">3px all"]
    assert tuned_agg < 30.0  # the baseline works on these scenes
    for slug in ("S4-learned", "untrained", "sgbm_defaults", "sgbm_tuned"):
        for frame in ("middlebury_tsukuba", "middlebury_venus"):
            img = cv2.imread(str(out / slug / f"{frame}.png"))
            assert img is not None and img.shape == (40, 3 * 72, 3)


def test_no_images_and_usage_errors(tiny_split, tmp_path):
    split, _ = tiny_split
    out = tmp_path / "eval"
    assert (
        eval_cli.main(
            [
                "--split",
                str(split),
                "--no-default",
                "--sgbm",
                "tuned",
                "--out",
                str(out),
                "--no-images",
                "--max-disparity",
                "24",
            ]
        )
        == 0
    )
    res = json.loads((out / "results.json").read_text())
    assert list(res["aggregate"]) == ["SGBM (tuned)"]
    assert set(res["max_disparity"].values()) == {24}
    assert not (out / "sgbm_tuned").exists()
    # every SGBM preset, and the 3-way one runs its own setting (not another preset's)
    assert (
        eval_cli.main(
            ["--split", str(split), "--no-default", "--sgbm", "all", "--out", str(out)]
            + ["--no-images", "--max-disparity", "24"]
        )
        == 0
    )
    res = json.loads((out / "results.json").read_text())
    three = "SGBM (recommended, 3-way)"
    assert list(res["aggregate"]) == [
        "SGBM (stereo_image_proc defaults)",
        "SGBM (tuned)",
        three,
    ]
    assert res["methods"][three]["config"]["mode"] == "3way"
    assert res["methods"][three]["config"]["block_size"] == 5
    assert res["aggregate"][three]["raw"] != res["aggregate"]["SGBM (tuned)"]["raw"]
    assert (
        eval_cli.main(["--split", str(split), "--no-default", "--sgbm", "none", "--out", str(out)])
        == 2
    )
    assert (
        eval_cli.main(
            ["--split", str(tmp_path / "missing.txt"), "--sgbm", "tuned", "--out", str(out)]
        )
        == 2
    )
    assert (
        eval_cli.main(
            ["--split", str(split), "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(out)]
        )
        == 2
    )


def test_bad_device_is_a_usage_error_not_a_traceback(capsys):
    with pytest.raises(SystemExit) as exc:
        eval_cli.main(["--device", "gpu"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--device: expected cpu, cuda, cuda:N or auto, got 'gpu'" in err
    assert "Traceback" not in err


def test_the_config_defaults_are_the_flags_defaults():
    """EvalConfig is what the library takes; built from no flags it is EvalConfig's own defaults,
    so code calling evaluation.evaluate.run directly evaluates as the command line does."""
    parsed = eval_cli.config_from_args(eval_cli.build_parser().parse_args(["--split", "s"]))
    assert parsed == evaluate.EvalConfig(split="s")
    with pytest.raises(evaluate.EvalError, match="p2"):
        eval_cli.config_from_args(
            eval_cli.build_parser().parse_args(["--split", "s", "--sgm-p1", "50", "--sgm-p2", "9"])
        )


def test_a_confidence_threshold_publishes_fewer_pixels(tiny_split, tmp_path):
    """--softmax-threshold (the test checkpoint has no trust model) reaches the network's
    readout: fewer GT pixels covered, and the published-pixel table reports it; out of [0, 1] it,
    and --confidence-threshold, is a usage error."""
    split, ckpt = tiny_split
    cover = {}
    for t in ("0", "0.2"):
        out = tmp_path / t
        args = ["--split", str(split), "--checkpoint", str(ckpt), "--sgbm", "none", "--out"]
        rc = eval_cli.main(
            [
                *args,
                str(out),
                "--no-compile",
                "--refine",
                "sgm",
                "--no-images",
                "--softmax-threshold",
                t,
            ]
        )
        assert rc == 0
        res = json.loads((out / "results.json").read_text())
        cover[t] = res["aggregate"]["S4-learned + SGM"]["published"]["coverage"]
        assert f"/ {t} (softmax)" in (out / "results.md").read_text()
    assert cover["0.2"] < cover["0"]
    assert eval_cli.main(["--split", str(split), "--confidence-threshold", "1.5"]) == 2
    assert eval_cli.main(["--split", str(split), "--softmax-threshold", "-1"]) == 2


def test_trust_fit_cli_writes_a_model_the_matcher_loads(tiny_split, capsys):
    """python -m stereowide_ros.training.trust --weights W: the cues of every frame, the 2-fold
    check, and W's trust model beside it, which StereoMatcher.from_checkpoint then uses."""
    from stereowide_ros import StereoMatcher
    from stereowide_ros.model.trust import sidecar
    from stereowide_ros.training import trust as trust_cli

    split, ckpt = tiny_split
    assert StereoMatcher.from_checkpoint(ckpt).trust is None
    rc = trust_cli.main(
        ["--split", str(split), "--data", str(split.parents[1]), "--weights", str(ckpt)]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "2-fold by frame" in out and "calibration on unseen frames" in out
    assert sidecar(ckpt).is_file() and sidecar(ckpt).name == "s4.trust.json"
    m = StereoMatcher.from_checkpoint(ckpt)
    assert m.trust is not None and m.trust.meta["frames"] == 2
    assert m.trust.meta["command"].endswith(f"--weights {ckpt}")
