"""``stereowide-adapt``: fine-tune the weights on a robot's own unlabeled stereo frames.

    stereowide-adapt recording/ --out adapted.pt --max-disparity 128 --minutes 20
    stereowide-node --ros-args -p weights:=adapted.pt          # the node loads the result

SRC is a rosbag2 bag (topics and pairing as ``stereowide-bag process``) or a folder with
``left/`` and ``right/`` holding same-named images.  Recipe (after Tonioni et al., ICCV 2017):

  1. pseudo-labels from the node's own computation: ``refine: sgm`` with its left-right check, no
     filled pixels, only pixels whose confidence reaches ``--confidence`` (chosen on the train
     split, docs/adaptation.md);
  2. the trainer's patch loss on those labels (training/train.py: fast head, ``--strip``
     patches per crop), BatchNorm statistics frozen by default;
  3. optionally, self-training rounds: labels recomputed by the adapting model every
     ``--refresh-every`` steps;
  4. a guard: a share of SRC's frames is held out and scored without GT (self_score.py) every
     ``--eval-every`` steps and at the end; the last weights are written only if a guard rule
     whose precision was measured (guard.py: >= 95 % of the models it accepted really better)
     accepts them.  No rule has earned that yet, so by default nothing is run or written (exit
     code 1, the measurement in the message); ``--force`` adapts and writes anyway.

The state is kept in ``<out>.resume`` while the run lasts (``--resume`` continues it); the written
checkpoint records its starting weights, the source and the recipe (``python -m
stereowide_ros.cli.checkpoint info adapted.pt``).  Usage errors: one line, exit code 2, nothing
written.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..data.datasets import StereoSample
from ..data.patches import DEFAULT_PATCH, PatchConfig, PatchSampler
from ..model.checkpoint import (
    CheckpointError,
    default_weights_path,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from ..model.matcher import StereoMatcher
from ..model.network import InferenceConfig, cpu_has_bf16
from .adapt_source import SourceFrame, source_digest
from .pseudo_labels import LabelCache, NodeOutput, cached_node_output, labels_from, node_output
from ..model.sgm import PRECISIONS
from ..pipeline.flags import flag
from .guard import REQUIRED_PRECISION, GuardRule, best_measured, default_rule
from .self_score import frame_score, mean_score
from .loop import progress_bar, restore_sampler, run_steps, sampler_state
from .train import TrainingForward, params_digest

log = logging.getLogger("stereowide.adapt")

# chosen on the train split (docs/adaptation.md, "Choosing the threshold")
DEFAULT_CONFIDENCE = 0.3
SCORE_KEY = "confirmed"  # the guard's figure (higher is better), see self_score


class AdaptError(ValueError):
    """A usage problem: one line, exit code 2, nothing written."""


@dataclass(frozen=True)
class AdaptConfig:
    """One adaptation run; each field is a ``stereowide-adapt`` flag (flags.py)."""

    out: str = flag("", "adapted checkpoint to write (must not exist)", required=True)
    weights: str | None = flag(
        None, "starting checkpoint (default: the shipped S7 + learned)", metavar="CKPT"
    )
    # wall-clock budget of the whole run (labels, steps, checks)
    minutes: float = flag(20.0, "time budget in minutes (default 20)", type=float)
    max_steps: int | None = flag(None, "stop after this many steps", type=int)
    lr: float = flag(1e-4, "learning rate (default 1e-4)", type=float)
    # sgd: a converged network's weights move only along informative gradients (a fresh Adam moves
    # every weight by about lr per step, whatever its gradient)
    optimizer: str = flag("adam", "adam, or sgd (momentum 0.9)", choices=("adam", "sgd"))
    batch: int = flag(16, "patches per step (default 16)", type=int)
    strip: int = flag(4, "patches side by side per crop (default 4)", type=int)
    confidence: float = flag(
        DEFAULT_CONFIDENCE,
        f"pseudo-label confidence threshold (default {DEFAULT_CONFIDENCE:g}, chosen on the "
        "train split)",
        type=float,
    )
    holdout: float = flag(0.2, "share of the frames held out for the guard (0.2)", type=float)
    # each check runs the node on them
    max_holdout: int = flag(8, "at most this many held-out frames (8)", type=int)
    eval_every: int = flag(100, "steps between held-out checks (100)", type=int)
    refresh_every: int = flag(
        0,
        "steps between label refreshes by the adapting model (self-training; 0 = off)",
        type=int,
    )
    # labels above it are not used
    train_disp: int = flag(
        128, "training D (default 128)", flag="--train-disparity", type=int, metavar="D"
    )
    # "frozen": BatchNorm keeps its statistics; "train": batch statistics
    bn: str = flag("frozen", "BatchNorm statistics", choices=("frozen", "train"))
    seed: int = flag(0, "random seed", type=int)
    precision: str = flag(
        "auto",
        "arithmetic of the node computation that makes labels and scores",
        choices=PRECISIONS,
    )
    cache_dir: str | None = flag(
        "runs/adapt/cache",
        "pseudo-label cache (default runs/adapt/cache; '' for none)",
        parse=lambda v: v or None,
    )
    resume: bool = flag(False, "continue an interrupted run", action="store_true")
    threads: int | None = flag(None, "torch intra-op threads", type=int)
    progress: bool = flag(True, "no progress bar", flag="--no-progress", action="store_false")
    # write the weights whatever the guard says (the last step's)
    force: bool = flag(
        False,
        "write the adapted weights even when no guard can show they are better "
        "(docs/adaptation.md: what the guard's decisions are worth)",
        action="store_true",
    )

    def __post_init__(self) -> None:
        problems = [
            (self.minutes > 0, f"--minutes must be > 0, got {self.minutes}"),
            (self.max_steps is None or self.max_steps >= 1, "--max-steps must be >= 1"),
            (self.lr > 0, f"--lr must be > 0, got {self.lr}"),
            (self.batch >= 1 and self.strip >= 1, "--batch and --strip must be >= 1"),
            (self.batch % self.strip == 0, "--batch must be a multiple of --strip"),
            (0.0 <= self.confidence <= 1.0, "--confidence must be in [0, 1]"),
            (0.0 < self.holdout < 1.0, "--holdout must be in (0, 1)"),
            (self.max_holdout >= 1, "--max-holdout must be >= 1"),
            (self.eval_every >= 1, "--eval-every must be >= 1"),
            (self.refresh_every >= 0, "--refresh-every must be >= 0"),
            (1 <= self.train_disp <= 1024, "--train-disparity must be in 1..1024"),
            (self.bn in ("frozen", "train"), "--bn must be frozen or train"),
            (self.optimizer in ("adam", "sgd"), "--optimizer must be adam or sgd"),
            (self.threads is None or self.threads >= 1, "--threads must be >= 1"),
        ]
        for ok, text in problems:
            if not ok:
                raise AdaptError(text)

    def recipe(self) -> dict:
        """What decides the result (a resumed run must have the same)."""
        d = asdict(self)
        for k in (
            "out",
            "minutes",
            "max_steps",
            "cache_dir",
            "resume",
            "threads",
            "progress",
            "force",
        ):
            d.pop(k)
        return d


@dataclass
class AdaptResult:
    written: bool
    out: str
    start_score: dict  # the held-out frames' mean GT-free scores, starting weights
    final_score: dict  # the same for the last weights (the ones written, if any)
    steps: int
    held_out: list[str]
    history: list[dict] = field(default_factory=list)
    message: str = ""
    accepted_by: str = ""  # the guard rule that accepted, "--force", or "" (not written)


def split_frames(n: int, share: float, cap: int) -> list[int]:
    """Indices of the held-out frames: round(share * n) of them (>= 1, <= cap, leaving >= 1 to
    adapt on), evenly spread over the source (a bag's frames are in time order)."""
    if n < 2:
        raise AdaptError(
            f"the source has {n} usable frame(s): adaptation needs at least 2 "
            "(frames to adapt on and frames held out to guard against drift)"
        )
    k = min(max(1, round(share * n)), cap, n - 1)
    return sorted({int((i + 0.5) * n / k) for i in range(k)})


def _matcher(net, precision: str) -> StereoMatcher:
    # a copy: StereoMatcher moves its model to channels_last and eval mode
    return StereoMatcher(
        copy.deepcopy(net), "cpu", InferenceConfig(use_compile=False, precision=precision)
    )


def _outputs(matcher, frames, cache: LabelCache | None, digest: str) -> list[NodeOutput]:
    if cache is None:
        return [node_output(matcher, f.left, f.right, f.max_disp) for f in frames]
    return [
        cached_node_output(matcher, cache, digest, f.left, f.right, f.max_disp) for f in frames
    ]


def _frame_scores(frames, outs) -> list[dict]:
    return [frame_score(f.left, f.right, o.disparity) for f, o in zip(frames, outs)]


def _score(frames, outs) -> dict:
    return mean_score(_frame_scores(frames, outs))


def guard_refusal(rule: GuardRule | None) -> str:
    """Why nothing is run by default while no guard rule is trusted (what was measured)."""
    said = rule.measured() if rule else "no rule measured"
    return (
        f"not run, nothing written: no GT-free guard has been shown to pick better models "
        f"(needed: >= {REQUIRED_PRECISION:g} % of the models it accepts really better; the "
        f"closest, {said}; docs/adaptation.md); --force adapts and writes without one"
    )


def _sampler(frames, labels, pcfg: PatchConfig, seed: int) -> PatchSampler:
    samples = [StereoSample(f.name, f.left, f.right, lab, None) for f, lab in zip(frames, labels)]
    return PatchSampler(samples, pcfg, seed)


def _density(labels) -> float:
    return 100.0 * float(np.mean([np.isfinite(lab).mean() for lab in labels]))


def resume_path(out: str | os.PathLike) -> Path:
    out = Path(out)
    return out.with_name(out.name + ".resume")


def _resume_state(cfg: AdaptConfig, state_file: Path, src_digest: str) -> dict | None:
    """The interrupted run --resume continues (None without --resume), checked against this
    source and recipe; a leftover state file without --resume is refused."""
    if not cfg.resume:
        if state_file.exists():
            raise AdaptError(
                f"{state_file} holds an interrupted run: continue it with --resume or remove it"
            )
        return None
    if not state_file.is_file():
        raise AdaptError(f"--resume: no interrupted run to continue ({state_file} not found)")
    try:
        state = read_checkpoint(state_file)["extra"]
    except CheckpointError as exc:
        raise AdaptError(f"--resume: {exc}") from exc
    if state.get("source_digest") != src_digest:
        raise AdaptError(f"--resume: {state_file} was made from another source")
    if "start_frames" not in state:
        raise AdaptError(
            f"--resume: {state_file} was made by an older stereowide-adapt; start again"
        )
    if state.get("recipe") != json.loads(json.dumps(cfg.recipe())):
        raise AdaptError(f"--resume: {state_file} was made with another recipe")
    return state


@dataclass
class _Run:
    """What an adaptation carries from step to step (its resume file holds all but the loss
    window): the labels and their sampler, the guard's scores and best weights, the history."""

    labels: list[np.ndarray]
    start_frames: list[dict]  # each held-out frame's GT-free scores, starting weights
    history: list[dict]
    rnd: int  # label rounds so far (self-training refreshes)
    elapsed0: float  # seconds of the runs this one resumes
    sampler: PatchSampler | None = None
    run_loss: float = 0.0
    run_n: int = 0


def _fresh_run(outs: list[NodeOutput], held: list[int], hold_f, confidence: float) -> _Run:
    """A new run: labels from the starting weights' node outputs, their held-out score."""
    labels = [labels_from(o, confidence) for i, o in enumerate(outs) if i not in held]
    return _Run(labels, _frame_scores(hold_f, [outs[i] for i in held]), [], 0, 0.0)


def _postfix(bar, run: _Run) -> None:
    bar.set_postfix(
        labels=f"{_density(run.labels):.1f}%",
        held=f"{run.history[-1]['score'][SCORE_KEY]:.2f}" if run.history else "-",
        start=f"{mean_score(run.start_frames)[SCORE_KEY]:.2f}",
    )


def _resumed_run(state: dict) -> _Run:
    return _Run(
        [t.numpy() for t in state["labels"]],
        state["start_frames"],
        state["history"],
        state["round"],
        state["elapsed_s"],
    )


def _check(run: _Run, step: int, net, cfg: AdaptConfig, hold_f, train_f, pcfg) -> None:
    """The held-out check after ``step`` (the trend, for the bar and the history); refresh the
    labels with the adapting model when due."""
    net.eval()
    m = _matcher(net, cfg.precision)
    sc = _score(hold_f, _outputs(m, hold_f, None, ""))
    run.history.append({"step": step, "loss": run.run_loss / run.run_n, "score": sc})
    run.run_loss, run.run_n = 0.0, 0
    if cfg.refresh_every and step % cfg.refresh_every == 0:
        run.rnd += 1
        run.labels = [labels_from(o, cfg.confidence) for o in _outputs(m, train_f, None, "")]
        run.sampler = _sampler(train_f, run.labels, pcfg, cfg.seed * 7919 + run.rnd)


def _save_state(
    run: _Run, step: int, elapsed: float, net, opt, cfg: AdaptConfig, state_file, src_digest
) -> None:
    extra = {
        "step": step,
        "elapsed_s": elapsed,
        "optimizer": opt.state_dict(),
        "labels": [torch.from_numpy(np.ascontiguousarray(lab)) for lab in run.labels],
        "start_frames": run.start_frames,
        "history": run.history,
        "round": run.rnd,
        "sampler_state": sampler_state(run.sampler),
        "source_digest": src_digest,
        "recipe": cfg.recipe(),
    }
    save_checkpoint(net, state_file, cfg.train_disp, extra)


def _provenance(
    run: _Run, cfg: AdaptConfig, source, start_path, start_digest, ck, frames, result, seconds
) -> dict:
    """What the written checkpoint records of its making (``source``: its digest, frame count)."""
    src_digest, n_frames = frames
    return {
        "step": result.steps,
        "adaptation": {
            "start_weights": str(start_path),
            "start_weights_sha256": start_digest,
            "start_train_config": ck.get("extra", {}).get("train_config"),
            "source": str(source),
            "source_sha256": src_digest,
            "frames": n_frames,
            "held_out": result.held_out,
            "recipe": cfg.recipe(),
            "start_score": result.start_score,
            "final_score": result.final_score,
            "accepted_by": result.accepted_by,
            "steps": result.steps,
            "seconds": seconds,
            "history": run.history,
        },
    }


def _decide(
    result: AdaptResult,
    rule: GuardRule | None,
    start_frames: list[dict],
    final_frames: list[dict],
    force: bool,
    write: Callable[[], None],
    seconds: float,
) -> None:
    """The guard's decision on the last weights: ``write()`` them when the trusted rule accepts
    or ``force`` asks; ``result``'s message says which, or why not."""
    before, after = result.start_score[SCORE_KEY], result.final_score[SCORE_KEY]
    n = len(final_frames)
    scores = f"held-out {SCORE_KEY} {before:.2f} % -> {after:.2f} % on {n} frame(s)"
    if rule is not None and rule.accepts(start_frames, final_frames):
        result.accepted_by = rule.name
        how = f"the guard {rule.name} accepts ({rule.measured()})"
    elif force:
        result.accepted_by = "--force"
        how = "--force: no guard decided; docs/adaptation.md says what these scores are worth"
    else:
        result.message = (
            f"not written: the guard ({rule.name if rule else 'none'}) does not accept the "
            f"adapted weights ({scores}, {result.steps} steps)"
        )
        return
    write()
    result.written = True
    result.message = (
        f"wrote {result.out}: {scores} ({result.steps} steps, {seconds / 60:.1f} min); {how}"
    )


def adapt(
    frames: list[SourceFrame],
    cfg: AdaptConfig,
    source: str = "",
    on_step: Callable[[int], None] | None = None,
) -> AdaptResult:
    """Adapt the starting weights to ``frames`` (see the module doc).  ``on_step(step)`` is called
    after every step (tests interrupt a run through it)."""
    t_start = time.perf_counter()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    held = split_frames(len(frames), cfg.holdout, cfg.max_holdout)
    train_f = [f for i, f in enumerate(frames) if i not in held]
    hold_f = [frames[i] for i in held]
    start_path = Path(cfg.weights) if cfg.weights else default_weights_path()
    try:
        net, ck = load_checkpoint(start_path)
    except CheckpointError as exc:
        raise AdaptError(str(exc)) from exc
    variant = net.config.siamese.variant
    pcfg = PatchConfig(DEFAULT_PATCH[variant], cfg.train_disp, 12, 64, True, strip=cfg.strip)
    state_file = resume_path(cfg.out)
    src_digest = source_digest(frames)
    state = _resume_state(cfg, state_file, src_digest)
    rule = default_rule()
    if rule is None and not cfg.force:
        # hours of CPU for a model nobody could tell from a worse one: say so before them
        return AdaptResult(
            False, cfg.out, {}, {}, 0, [f.name for f in hold_f], [], guard_refusal(best_measured())
        )
    if rule is not None and len(hold_f) < rule.min_held_out and not cfg.force:
        raise AdaptError(
            f"{len(hold_f)} held-out frame(s) of {len(frames)}: the guard decides on at least "
            f"{rule.min_held_out} ({rule.measured()}); give more frames or --holdout / "
            "--max-holdout"
        )
    cache = LabelCache(cfg.cache_dir) if cfg.cache_dir else None
    start_digest = params_digest(net)
    start_matcher = _matcher(net, cfg.precision)
    bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and cpu_has_bf16())
    fwd = TrainingForward(
        net, cfg.train_disp, bf16, slice(pcfg.context, pcfg.context + pcfg.patch)
    )
    opt = (
        torch.optim.Adam(net.parameters(), lr=cfg.lr)
        if cfg.optimizer == "adam"
        else torch.optim.SGD(net.parameters(), lr=cfg.lr, momentum=0.9)
    )

    if state is None:
        outs = _outputs(start_matcher, frames, cache, start_digest)
        run, step = _fresh_run(outs, held, hold_f, cfg.confidence), 0
    else:
        net.load_state_dict(read_checkpoint(state_file)["state_dict"])
        opt.load_state_dict(state["optimizer"])
        run, step = _resumed_run(state), state["step"]
        log.info("resumed %s at step %d", state_file, step)
    if not any(np.isfinite(lab).any() for lab in run.labels):
        raise AdaptError(
            f"no pseudo-label in the frames to adapt on (no pixel passed the left-right check "
            f"with confidence >= {cfg.confidence})"
        )
    try:
        run.sampler = _sampler(train_f, run.labels, pcfg, cfg.seed * 7919 + run.rnd)
    except ValueError as exc:
        raise AdaptError(f"no usable pseudo-label: {exc}") from exc
    if state is not None:
        restore_sampler(run.sampler, state["sampler_state"])

    budget = cfg.minutes * 60.0

    def spent() -> float:
        """Seconds of this run so far, with those of the runs it resumes."""
        return run.elapsed0 + time.perf_counter() - t_start

    bar = progress_bar(
        cfg.max_steps, step, desc="adapt", unit="step", disable=None if cfg.progress else True
    )

    def prepare(step: int):
        net.train(cfg.bn == "train")
        return run.sampler.sample(cfg.batch // cfg.strip)

    def after(step: int, loss: float, bad) -> None:
        run.run_loss += loss
        run.run_n += 1
        if step % cfg.eval_every == 0:
            _check(run, step, net, cfg, hold_f, train_f, pcfg)
            _postfix(bar, run)
            _save_state(run, step, spent(), net, opt, cfg, state_file, src_digest)
        if on_step is not None:
            on_step(step)

    def done(step: int) -> bool:
        return spent() >= budget or (cfg.max_steps is not None and step >= cfg.max_steps)

    _postfix(bar, run)
    step = run_steps(step, bar, fwd, opt, True, torch.device("cpu"), done, prepare, after)
    net.eval()
    final_frames = _frame_scores(hold_f, _outputs(_matcher(net, cfg.precision), hold_f, None, ""))
    result = AdaptResult(
        False,
        cfg.out,
        mean_score(run.start_frames),
        mean_score(final_frames),
        step,
        [f.name for f in hold_f],
        run.history,
    )

    def write() -> None:
        origin = (src_digest, len(frames))
        extra = _provenance(
            run, cfg, source, start_path, start_digest, ck, origin, result, spent()
        )
        save_checkpoint(net, cfg.out, ck.get("train_max_disp", cfg.train_disp), extra)

    _decide(result, rule, run.start_frames, final_frames, cfg.force, write, spent())
    state_file.unlink(missing_ok=True)
    return result
