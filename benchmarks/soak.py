"""Soak under overload with parameter churn: stereo pairs at ``--overload`` times the rate the node
sustains, while a second client changes one parameter every ``--churn-period`` seconds and the
camera_info changes focal length and baseline every ``--info-period`` seconds.

    AMENT_PREFIX_PATH=.venv python -m benchmarks.soak --seconds 600 --plot runs/soak_rss.png

The node runs as the installed executable (a separate process, real DDS). This process holds two
clients: the camera (pairs + camera_info, the consumer of every output and of /diagnostics) and the
operator (set_parameters). It reports, and with ``--json`` writes:

* the books: pairs matched = disparity published + stale + rejected (+ in progress), images
  received = 2 x pairs + unmatched + waiting + rejected images, from the node's last /diagnostics
  after the stream stopped, and the camera's own counts (pairs sent, disparities received);
* consistency: every disparity message against the parameters and camera_info in force when its
  pair was sent (f, t, max_disparity, delta_d, image size; depth / points present iff asked for);
  a pair sent within ``--margin`` seconds before a change was answered may follow either side;
* latency (camera publish -> disparity received) p50 / p99 against 2 x the model time + one frame;
* node RSS once a second (``--plot`` draws it), and the idle RSS with the start parameters after
  the warm-up and at the end (growth);
* the node's log: exceptions, errors, its exit code after SIGINT.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import psutil

from stereowide_ros.camera.image_msgs import numpy_to_image
from stereowide_ros.pipeline.params import NodeParams, with_values
from stereowide_ros.ros.node_process import NodeProcess, StereoClient
from stereowide_ros.ros.ros_env import apply_dds_profile, use_local_discovery

NODE_NAME = "/stereowide"
# every churned parameter visits every value; approximate_sync pairs exact stamps too
CHURN = [
    ("max_disparity", 192),
    ("refine", "none"),
    ("downscale", 2),
    ("precision", "fp32"),
    ("publish_points", True),
    ("publish_depth", True),
    ("approximate_sync", True),
    ("max_disparity", 64),
    ("refine", "sgm"),
    ("precision", "bf16"),
    ("publish_points", False),
    ("downscale", 1),
    ("approximate_sync", False),
    ("publish_depth", False),
    ("max_disparity", 128),
    ("precision", "auto"),
]
INFOS = [(500.0, 0.12), (620.0, 0.12), (620.0, 0.09), (500.0, 0.15)]  # (f px, baseline m)


@dataclass
class Change:
    name: str
    value: object
    t_request: float
    t_response: float = math.inf
    ok: bool = False
    reason: str = ""


@dataclass
class Sent:
    stamp: int
    t: float
    f: float
    baseline: float


@dataclass
class Result:
    seconds: float
    width: int
    height: int
    period_s: float
    sustainable_s: float
    first_frame_s: float
    sent: int = 0
    received: int = 0
    changes: int = 0
    changes_refused: int = 0
    info_changes: int = 0
    books: dict = field(default_factory=dict)
    books_ok: bool = False
    consistency_checked: int = 0
    consistency_ambiguous: int = 0
    inconsistent: list = field(default_factory=list)
    outputs_3d_missing: list = field(default_factory=list)
    latency_p50_s: float = math.nan
    latency_p99_s: float = math.nan
    latency_max_s: float = math.nan
    model_p50_s: float = math.nan
    model_p99_s: float = math.nan
    latency_bound_s: float = math.nan
    over_frame_bound: int = 0
    rss_warm_mb: float = math.nan
    rss_end_mb: float = math.nan
    rss_growth_mb: float = math.nan
    rss_max_mb: float = math.nan
    rss_samples: list = field(default_factory=list)
    log_problems: list = field(default_factory=list)
    exit_code: int | None = None


class Camera(StereoClient):
    """Camera driver and consumer: pairs with camera_info of the same stamp; collects every
    output with its arrival time."""

    def __init__(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import Image, PointCloud2
        from stereo_msgs.msg import DisparityImage

        super().__init__("soak_camera", input_qos=QoSProfile(depth=5))
        self.lock = threading.Lock()
        self.disparity: list[tuple[float, object]] = []
        self.depth: dict[int, int] = {}
        self.points: dict[int, int] = {}
        self.diag: list[dict[str, str]] = []
        deep = QoSProfile(depth=100)  # reliable, deep: the consumer must not lose outputs

        def on_disp(m):
            with self.lock:
                self.disparity.append((time.monotonic(), m))

        def counter(d):
            def cb(m):
                with self.lock:
                    d[m.header.stamp.sec] = d.get(m.header.stamp.sec, 0) + 1

            return cb

        def on_diag(arr):
            for st in arr.status:
                if st.name.endswith("stereo matching"):
                    with self.lock:
                        self.diag.append({kv.key: kv.value for kv in st.values})

        self.node.create_subscription(DisparityImage, "stereo/disparity", on_disp, deep)
        self.node.create_subscription(Image, "stereo/depth", counter(self.depth), deep)
        self.node.create_subscription(PointCloud2, "stereo/points2", counter(self.points), deep)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, deep)
        self.start_spinning()

    def publish(self, left, right, stamp: int, f: float, baseline: float) -> None:
        from sensor_msgs.msg import CameraInfo

        h, w = left.shape[:2]
        for side in ("left", "right"):
            m = CameraInfo()
            m.header.stamp.sec, m.header.frame_id = stamp, f"soak_{side}_optical"
            m.width, m.height = w, h
            m.k = [f, 0.0, w / 2, 0.0, f, h / 2, 0.0, 0.0, 1.0]
            tx = -f * baseline if side == "right" else 0.0
            m.p = [f, 0.0, w / 2, tx, 0.0, f, h / 2, 0.0, 0.0, 0.0, 1.0, 0.0]
            self.pub[f"{side}/camera_info"].publish(m)
        for side, img in (("left", left), ("right", right)):
            m = numpy_to_image(img, "mono8")
            m.header.stamp.sec, m.header.frame_id = stamp, f"soak_{side}_optical"
            self.pub[f"{side}/image_rect"].publish(m)

    def last_diag(self) -> dict[str, str]:
        with self.lock:
            return dict(self.diag[-1]) if self.diag else {}

    def n_received(self) -> int:
        with self.lock:
            return len(self.disparity)


class Operator(StereoClient):
    """The second client: one parameter change at a time through the node's set_parameters."""

    def __init__(self) -> None:
        from rcl_interfaces.srv import SetParameters

        super().__init__("soak_operator")
        self.cli = self.node.create_client(SetParameters, f"{NODE_NAME}/set_parameters")
        self.start_spinning()
        if not self.cli.wait_for_service(timeout_sec=60):
            raise RuntimeError("the node's set_parameters service did not appear")

    def set(self, name: str, value) -> Change:
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        if isinstance(value, bool):
            v = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
        elif isinstance(value, int):
            v = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
        elif isinstance(value, float):
            v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        else:
            v = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
        ch = Change(name, value, time.monotonic())
        fut = self.cli.call_async(
            SetParameters.Request(parameters=[Parameter(name=name, value=v)])
        )
        end = time.monotonic() + 30
        while not fut.done() and time.monotonic() < end:
            time.sleep(0.01)
        if fut.done():
            ch.t_response = time.monotonic()
            res = fut.result().results[0]
            ch.ok, ch.reason = res.successful, res.reason
        else:
            ch.reason = "no answer within 30 s"
        return ch


def candidates(start: NodeParams, changes: list[Change], t: float, margin: float):
    """The parameter sets a pair sent at ``t`` may have been computed with: the one in force, or
    both sides of a change answered after ``t`` but requested less than ``margin`` later."""
    p = start
    for ch in changes:
        if not ch.ok:
            continue
        new = with_values(p, {ch.name: ch.value})
        if ch.t_response <= t:
            p = new
        elif ch.t_request - margin <= t:
            return [p, new]
        else:
            break
    return [p]


def expected_fields(p: NodeParams, s: Sent, w: int, h: int) -> dict:
    ds = p.downscale
    return {
        "f": s.f,
        "t": s.baseline,
        "max_disparity": float(math.ceil(p.max_disparity / ds) * ds),
        "delta_d": (1.0 / 16 if p.subpixel else 1.0) * ds,
        "size": (w, h),
        "depth": p.publish_depth,
        "points": p.publish_points,
    }


def message_fields(m, depth: dict, points: dict) -> dict:
    st = m.header.stamp.sec
    return {
        "f": m.f,
        "t": m.t,
        "max_disparity": m.max_disparity,
        "delta_d": m.delta_d,
        "size": (m.image.width, m.image.height),
        "depth": depth.get(st, 0) > 0,
        "points": points.get(st, 0) > 0,
    }


def same(a: dict, b: dict) -> bool:
    for k, v in a.items():
        if isinstance(v, float):
            if not math.isclose(v, b[k], rel_tol=1e-6, abs_tol=1e-9):
                return False
        elif v != b[k]:
            return False
    return True


def books(d: dict[str, str]) -> tuple[dict, bool]:
    """The node's own accounting from one /diagnostics status."""
    n = {k: int(d.get(k, "0")) for k in BOOK_KEYS}
    pairs_ok = n["pairs matched"] == (
        n["disparity published"]
        + n["dropped stale pairs"]
        + n["rejected pairs"]
        + n["pairs waiting or in progress"]
    )
    images_ok = n["left images received"] + n["right images received"] == (
        2 * n["pairs matched"]
        + n["dropped unmatched images"]
        + n["images waiting for a partner"]
        + n["rejected images"]
    )
    return n, pairs_ok and images_ok


BOOK_KEYS = (
    "left images received",
    "right images received",
    "pairs matched",
    "disparity published",
    "dropped stale pairs",
    "rejected pairs",
    "pairs waiting or in progress",
    "dropped unmatched images",
    "images waiting for a partner",
    "rejected images",
    "depth published",
    "points published",
    "3D outputs failed",
)


def wait_quiet(cam: Camera, settle_s: float, timeout: float) -> None:
    """Until the node holds no pair and a fresh /diagnostics said so (``settle_s`` without a new
    disparity)."""
    end = time.monotonic() + timeout
    last_n, last_change = cam.n_received(), time.monotonic()
    while time.monotonic() < end:
        time.sleep(0.2)
        n = cam.n_received()
        if n != last_n:
            last_n, last_change = n, time.monotonic()
        d = cam.last_diag()
        if (
            time.monotonic() - last_change >= settle_s
            and d.get("pairs waiting or in progress") == "0"
            and d.get("disparity published") == str(n)
        ):
            return
    raise TimeoutError("the node did not become idle")


def round_trip(cam: Camera, left, right, stamp: int, info, timeout: float) -> float:
    n = cam.n_received()
    t0 = time.monotonic()
    cam.publish(left, right, stamp, *info)
    while cam.n_received() == n:
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(f"no disparity for pair {stamp} within {timeout:g} s")
        time.sleep(0.02)
    return time.monotonic() - t0


def scene(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (h, w), dtype=np.uint8)
    return left, np.roll(left, -8, axis=1)


def run(a: argparse.Namespace) -> Result:
    use_local_discovery(a.domain)  # DDS stays on this machine, in a domain of its own
    apply_dds_profile()  # the camera side publishes large images too
    params = {
        "max_disparity": 128,
        "refine": "sgm",
        "approximate_sync_tolerance_seconds": 0.005,  # lets approximate_sync be switched on
    }
    if a.weights:
        params["weights"] = a.weights
    if a.no_compile:
        params["use_compile"] = False
    start = with_values(NodeParams(), params)
    node = NodeProcess(params).start()
    cam = op = None
    samples: list[tuple[float, float]] = []
    stop_sampling = threading.Event()
    try:
        cam = Camera()
        cam.wait_for_node(timeout=120, node=node)
        op = Operator()
        proc = psutil.Process(node.proc.pid)
        t_origin = time.monotonic()

        def sample():
            while not stop_sampling.wait(1.0):
                try:
                    samples.append((time.monotonic() - t_origin, proc.memory_info().rss / 2**20))
                except psutil.Error:
                    return

        threading.Thread(target=sample, daemon=True).start()
        left, right = scene(a.width, a.height)
        stamp = 1
        first = round_trip(cam, left, right, stamp, INFOS[0], timeout=a.frame_timeout)
        trips = []
        for _ in range(2):  # the sustainable rate: one pair at a time, start parameters
            stamp += 1
            trips.append(round_trip(cam, left, right, stamp, INFOS[0], timeout=a.frame_timeout))
        sustainable = statistics.median(trips)
        period = sustainable / a.overload
        res = Result(a.seconds, a.width, a.height, period, sustainable, first)
        print(
            f"first frame {first:.2f} s, then {', '.join(f'{t:.2f}' for t in trips)} s: "
            f"sending a pair every {period:.2f} s ({a.overload:g}x overload)",
            flush=True,
        )
        sent: list[Sent] = []
        changes: list[Change] = []
        stop_churn = threading.Event()

        def churn():
            i = 0
            while not stop_churn.wait(a.churn_period):
                name, value = CHURN[i % len(CHURN)]
                changes.append(op.set(name, value))
                i += 1

        def stream(seconds: float) -> None:
            nonlocal stamp
            t_end = time.monotonic() + seconds
            next_t = time.monotonic()
            while time.monotonic() < t_end:
                stamp += 1
                t = time.monotonic()
                k = int((t - t_origin) // a.info_period) % len(INFOS)
                f, b = INFOS[k]
                cam.publish(left, right, stamp, f, b)
                sent.append(Sent(stamp, t, f, b))
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))

        def reset_and_idle() -> float:
            """Start parameters, one pair, idle: the RSS to compare (like with like)."""
            nonlocal stamp
            wait_quiet(cam, 1.0, a.frame_timeout * 3)
            for name in dict.fromkeys(n for n, _ in CHURN):
                changes.append(op.set(name, getattr(start, name)))
            stamp += 1
            round_trip(cam, left, right, stamp, INFOS[0], timeout=a.frame_timeout)
            wait_quiet(cam, 2.5, a.frame_timeout * 2)  # > the node's 1 s idle trim
            return proc.memory_info().rss / 2**20

        churner = threading.Thread(target=churn, daemon=True)
        churner.start()
        warm = a.seconds * a.warmup_fraction
        stream(warm)
        stop_churn.set()
        churner.join()
        res.rss_warm_mb = reset_and_idle()
        print(f"warm-up {warm:.0f} s done: idle RSS {res.rss_warm_mb:.0f} MB", flush=True)
        stop_churn.clear()
        churner = threading.Thread(target=churn, daemon=True)
        churner.start()
        stream(a.seconds - warm)
        stop_churn.set()
        churner.join()
        res.rss_end_mb = reset_and_idle()
        wait_quiet(cam, 1.0, a.frame_timeout * 2)
        time.sleep(2.5)  # a /diagnostics published after the last counter moved
        final = cam.last_diag()
    finally:
        stop_sampling.set()
        res_code = node.stop(timeout=60)
        for c in (op, cam):
            if c is not None:
                c.close()
    res.exit_code = res_code
    res.rss_samples = samples
    res.rss_growth_mb = res.rss_end_mb - res.rss_warm_mb
    res.rss_max_mb = max((r for _, r in samples), default=math.nan)
    res.sent = stamp  # every stamp 1..stamp was sent once
    res.changes = sum(1 for c in changes if c.ok)
    res.changes_refused = sum(1 for c in changes if not c.ok)
    res.info_changes = sum(
        1 for x, y in zip(sent, sent[1:]) if (x.f, x.baseline) != (y.f, y.baseline)
    )

    # ---- books: the node's, then the camera's against the node's
    n, ok = books(final)
    with cam.lock:
        got = list(cam.disparity)
        depth, points = dict(cam.depth), dict(cam.points)
    res.received = len(got)
    n["camera: pairs sent"] = res.sent
    n["camera: disparity received"] = len(got)
    n["camera: depth received"] = sum(depth.values())
    n["camera: points received"] = sum(points.values())
    n["lost in transport (pairs)"] = res.sent - min(
        n["left images received"], n["right images received"]
    )
    ok = (
        ok
        and n["disparity published"] == len(got)
        and n["depth published"] == sum(depth.values())
        and n["points published"] == sum(points.values())
        and n["3D outputs failed"] == 0
    )
    res.books, res.books_ok = n, ok

    # ---- consistency of every message streamed under churn (warm-up and reset pairs excluded)
    by_stamp = {s.stamp: s for s in sent}
    lat = []
    for t_rx, m in got:
        s = by_stamp.get(m.header.stamp.sec)
        if s is None:
            continue
        lat.append(t_rx - s.t)
        cands = candidates(start, changes, s.t, a.margin)
        have = message_fields(m, depth, points)
        exp = [expected_fields(p, s, a.width, a.height) for p in cands]
        res.consistency_checked += 1
        res.consistency_ambiguous += len(cands) > 1
        if not any(
            same({k: v for k, v in e.items() if k not in ("depth", "points")}, have) for e in exp
        ):
            res.inconsistent.append({"stamp": s.stamp, "got": have, "expected": exp})
        elif len(cands) == 1 and (have["depth"], have["points"]) != (
            exp[0]["depth"],
            exp[0]["points"],
        ):
            res.outputs_3d_missing.append({"stamp": s.stamp, "got": have, "expected": exp[0]})

    # ---- latency against the model time (per frame, from /diagnostics)
    model = {}
    for d in cam.diag:
        if d.get("model time (ms)", "nan") != "nan":
            model[int(d["disparity published"])] = float(d["model time (ms)"]) / 1e3
    if lat:
        q = np.quantile(lat, [0.5, 0.99])
        res.latency_p50_s, res.latency_p99_s, res.latency_max_s = (
            float(q[0]),
            float(q[1]),
            max(lat),
        )
        ms = list(model.values())
        res.model_p50_s = float(np.quantile(ms, 0.5))
        res.model_p99_s = float(np.quantile(ms, 0.99))
        res.latency_bound_s = 2 * res.model_p99_s + period
        # frame k (k-th disparity published) waited at most for frame k-1 and then ran itself
        idx = {id(m): k + 1 for k, (_, m) in enumerate(got)}
        for t_rx, m in got:
            s = by_stamp.get(m.header.stamp.sec)
            k = idx[id(m)]
            if s is None or k not in model or k - 1 not in model:
                continue
            if t_rx - s.t > model[k] + model[k - 1] + period:
                res.over_frame_bound += 1

    # ---- the node's log
    for line in node.output.splitlines():
        if any(
            w in line for w in ("Traceback", "Exception", "skipped after", "[ERROR]", "Error:")
        ):
            res.log_problems.append(line.strip())
    return res


def plot(res: Result, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    t = [s[0] for s in res.rss_samples]
    r = [s[1] for s in res.rss_samples]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, r, lw=0.8, label="node RSS (1 s samples)")
    ax.axhline(res.rss_warm_mb, color="g", ls="--", lw=0.8, label="idle after warm-up")
    ax.axhline(res.rss_end_mb, color="r", ls=":", lw=0.8, label="idle at the end")
    ax.set_xlabel("s since the node was up")
    ax.set_ylabel("MB")
    ax.set_title(
        f"{res.width}x{res.height} at {1 / res.period_s:.2f} Hz "
        f"({res.sustainable_s / res.period_s:.1f}x overload), a parameter change every few s"
    )
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def report(res: Result) -> bool:
    b = res.books
    print(
        f"sent {res.sent} pairs of {res.width}x{res.height} over {res.seconds:.0f} s "
        f"(every {res.period_s:.2f} s; one at a time took {res.sustainable_s:.2f} s, the first "
        f"{res.first_frame_s:.2f} s); {res.changes} parameter changes ({res.changes_refused} "
        f"refused), {res.info_changes} camera_info changes"
    )
    print("books (node /diagnostics, camera):", json.dumps(b))
    print(f"books balance: {'yes' if res.books_ok else 'NO'}")
    print(
        f"consistency: {res.consistency_checked} messages checked "
        f"({res.consistency_ambiguous} sent around a change), {len(res.inconsistent)} "
        f"inconsistent, {len(res.outputs_3d_missing)} with depth / points not as asked"
    )
    for bad in res.inconsistent[:5] + res.outputs_3d_missing[:5]:
        print("  ", bad)
    print(
        f"latency p50 {res.latency_p50_s:.2f} s, p99 {res.latency_p99_s:.2f} s, max "
        f"{res.latency_max_s:.2f} s; model time p50 {res.model_p50_s:.2f} s, p99 "
        f"{res.model_p99_s:.2f} s; bound 2 x model p99 + one frame = {res.latency_bound_s:.2f} s; "
        f"{res.over_frame_bound} frame(s) over their own bound (previous + own model time + one "
        "frame)"
    )
    print(
        f"node RSS idle after warm-up {res.rss_warm_mb:.0f} MB, at the end {res.rss_end_mb:.0f} "
        f"MB, growth {res.rss_growth_mb:+.1f} MB; max {res.rss_max_mb:.0f} MB"
    )
    print(f"log problems: {len(res.log_problems)}; exit code {res.exit_code}")
    for line in res.log_problems[:10]:
        print("  ", line)
    good = (
        res.books_ok
        and not res.inconsistent
        and not res.outputs_3d_missing
        and not res.log_problems
        and res.exit_code == 0
        and res.changes_refused == 0
        and res.rss_growth_mb <= 50
        and res.latency_p99_s <= res.latency_bound_s
    )
    print(f"goal met: {'yes' if good else 'NO'}")
    return good


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=600.0, help="duration of the load")
    ap.add_argument("--overload", type=float, default=2.0, help="input rate / sustainable rate")
    ap.add_argument("--churn-period", type=float, default=5.0, help="s between parameter changes")
    ap.add_argument(
        "--info-period", type=float, default=60.0, help="s between camera_info changes"
    )
    ap.add_argument("--width", type=int, default=640, help="image width")
    ap.add_argument("--height", type=int, default=480, help="image height")
    ap.add_argument("--weights", default="", help="checkpoint (default: shipped weights)")
    ap.add_argument("--no-compile", action="store_true", help="node use_compile: false")
    ap.add_argument(
        "--warmup-fraction", type=float, default=0.2, help="share of --seconds before the RSS base"
    )
    ap.add_argument(
        "--margin",
        type=float,
        default=1.0,
        help="a pair sent this long before a change was requested may follow either side",
    )
    ap.add_argument(
        "--frame-timeout", type=float, default=180.0, help="s to wait for one frame at most"
    )
    ap.add_argument("--domain", type=int, default=91, help="ROS_DOMAIN_ID unless set")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of the node's RSS over time")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = ap.parse_args()
    res = run(a)
    good = report(res)
    if a.plot:
        plot(res, a.plot)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({**asdict(res), "goal_met": good}, indent=1))
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
