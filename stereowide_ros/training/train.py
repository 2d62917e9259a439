"""``stereowide-train``: patch-based training of S4/S7/S9 + inner product / learned correlation.

    stereowide-train --variant S7 --correlation learned \
        --train-split ../shared/data/splits/train.txt --iterations 20000 --out runs/s7_learned
    torchrun --nproc_per_node 2 -m stereowide_ros.cli.train ...     # DistributedDataParallel

Softmax cross-entropy over the D+1 disparities (Luo et al.'s smoothed target by default), Adam (lr
1e-3, the paper's), checkpoints written atomically every ``--checkpoint-every`` steps and at the
end, ``--resume`` continues from ``<out>/last.pt`` with its step count, optimizer and sampler
state.

The learned correlation trains through learned_sparse_train (the same function as
model.correlation.learned_sparse, computed where the loss needs it); ``--strip K`` puts K patches
side by side in one crop; ``--init`` fine-tunes a checkpoint; scale / jitter / photometric /
hard-pixel / per-frame-weight options of the sampler are described in docs/training.md, with the
measurements behind them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from ..data.datasets import DatasetError, StereoSample, load_entry, read_split
from ..data.patches import DEFAULT_PATCH, PatchBatch, PatchConfig, PatchSampler
from ..data.synthetic import SyntheticConfig, make_dataset
from ..model.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from ..model.correlation import combine_taps, head_weights, projection_weights
from ..model.matcher import resolve_device
from ..model.network import NetworkConfig, StereoNetwork, cpu_has_bf16
from ..model.siamese import SiameseConfig
from ..pipeline.flags import (
    each_value,
    flag,
    flag_name,
    float_min,
    fraction,
    int_min,
    optional,
    shown,
)
from .loop import masked_loss, progress_bar, restore_sampler, run_steps, sampler_state

log = logging.getLogger("stereowide.train")


class ConfigError(ValueError):
    """A ``TrainConfig`` value out of range, named by its ``stereowide-train`` flag."""


class TrainError(RuntimeError):
    """A run that cannot start: ``--resume`` without a checkpoint, an ``--out`` that cannot be
    created, a checkpoint that does not fit."""


def _on(value: str) -> bool:
    return value == "on"


def _scale_range(v: tuple[float, float]) -> str | None:
    lo, hi = v
    if math.isfinite(hi) and 0 < lo <= hi:
        return None
    return "must be MIN MAX with 0 < MIN <= MAX"


def _device(v: str) -> str | None:
    return (
        None if re.fullmatch(r"auto|cpu|cuda(:\d+)?", v) else "must be cpu, cuda, cuda:N or auto"
    )


def _frame_weights_problem(v: str) -> str | None:
    try:
        parse_frame_weights(v)
    except ValueError:
        return "must be PREFIX=W,... with finite weights W >= 0"
    return None


@dataclass
class TrainConfig:
    variant: str = flag("S7", "siamese architecture", choices=["S4", "S7", "S9"])
    correlation: str = flag("learned", "correlation layer", choices=["inner", "learned"])
    # None: the paper's size for the variant
    patch: int | None = flag(
        None,
        "left patch size (default: 10/28/56 for S4/S7/S9)",
        type=int,
        check=optional(int_min(1)),
    )
    # slimmer towers and head for the fast profiles: the FLOPs of the convolutions scale with
    # channels**2, the learned correlation's with theta (docs/performance.md, "Profiles")
    channels: int = flag(64, "width of the siamese conv layers", type=int, check=int_min(1))
    theta: int = flag(
        64, "feature dimension (the learned head is 2*theta wide)", type=int, check=int_min(1)
    )
    # training D (inference may use any D)
    max_disp: int = flag(128, "training max disparity D", type=int, check=int_min(1))
    context: int = flag(12, "real-image margin around each crop (px)", type=int, check=int_min(0))
    pixels_per_patch: int = flag(64, "GT pixels per patch in the loss", type=int, check=int_min(1))
    batch: int = flag(16, "patches per step (per process)", type=int, check=int_min(1))
    iterations: int = flag(1000, "training steps", type=int, check=int_min(1))
    lr: float = flag(
        1e-3, "Adam learning rate (paper: 1e-3)", type=float, check=float_min(0, strict=True)
    )
    lr_drops: tuple[float, ...] = flag(
        (0.6, 0.85),
        "fractions of the run at which the lr is divided by 5",
        parse=tuple,
        check=each_value(fraction),
        type=float,
        nargs="*",
    )
    seed: int = flag(0, "random seed", type=int, check=int_min(0))
    data_root: str | None = flag(
        None, "dataset root (default: the split file's parent folder's parent)"
    )
    train_split: str | None = flag(None, "split file of training frames (e.g. splits/train.txt)")
    val_split: str | None = flag(None, "split file for periodic validation (monitoring only)")
    synthetic: int = flag(
        0, "number of synthetic pairs to generate and mix in", type=int, check=int_min(0)
    )
    # 1.0 if there is no real data
    synthetic_fraction: float = flag(
        0.0, "share of each batch from synthetic pairs", type=float, check=fraction
    )
    val_every: int = flag(500, "validate every N steps", type=int, check=int_min(1))
    val_batches: int = flag(8, "validation batches (fixed crops)", type=int, check=int_min(1))
    checkpoint_every: int = flag(500, "checkpoint every N steps", type=int, check=int_min(1))
    out: str = flag("runs/train", "output folder (last.pt, history.json, curves.png)")
    resume: bool = flag(False, "continue from <out>/last.pt", action="store_true")
    device: str = flag("auto", "cpu, cuda, cuda:N or auto", check=_device)
    bf16: str = flag("auto", "bf16 autocast of the siamese pass", choices=["auto", "on", "off"])
    threads: int | None = flag(
        None, "torch intra-op threads", type=int, check=optional(int_min(1))
    )
    augment: bool = flag(
        True, "disable photometric/flip augmentation", flag="--no-augment", action="store_false"
    )
    smooth_targets: bool = flag(
        True,
        "one-hot targets instead of Luo et al.'s smoothed ones",
        flag="--hard-targets",
        action="store_false",
    )
    # towers from this checkpoint, the head starts fresh
    init_features: str | None = flag(
        None,
        "start the siamese towers from this checkpoint (same variant; e.g. an inner-product run)",
        metavar="CKPT",
    )
    # towers frozen meanwhile
    head_warmup: int = flag(
        0,
        "train only the correlation head for the first N steps (with --init-features)",
        type=int,
        metavar="N",
        check=int_min(0),
    )
    init: str | None = flag(
        None,
        "start the whole network from this checkpoint (fine-tuning; same variant and correlation)",
        metavar="CKPT",
    )
    # learned correlation through learned_sparse_train (same function, faster)
    fast_head: bool = flag(
        True,
        "the original learned-correlation training path (model.correlation.learned_sparse)",
        flag="--slow-head",
        action="store_false",
    )
    bf16_head: bool = flag(
        False,
        "with bf16 on: the correlation head's projection GEMMs in bf16 as well (measured no "
        "faster: the fp32 hidden layer dominates)",
        parse=_on,
        cli_default="off",
        choices=["on", "off"],
    )
    # batch still counts patches; 4: 2.6x the patches per CPU second of 1 and as accurate at
    # equal CPU time (docs/training.md, "Strip 4 against strip 1")
    strip: int = flag(
        4,
        "patches side by side per crop, sharing context and range (default 4; 1: one per crop)",
        type=int,
        check=int_min(1),
    )
    scale: tuple[float, float] = flag(
        (1.0, 1.0),
        "scale augmentation range (both views and the GT disparity), e.g. 0.5 1.2",
        parse=tuple,
        check=_scale_range,
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
    )
    scale_prob: float = flag(
        1.0, "share of crops drawn at a random scale", type=float, check=fraction
    )
    v_jitter: float = flag(
        0.0, "max vertical shift of the right view (px)", type=float, check=float_min(0)
    )
    # asymmetric: each view independently
    photometric: str = flag(
        "basic",
        "per-view photometric augmentation; strong adds a brightness ramp and blur",
        choices=["basic", "strong"],
    )
    hard_fraction: float = flag(
        0.0,
        "share of crops centred on textureless, large-disparity or x < D pixels",
        type=float,
        check=fraction,
    )
    # the last matching prefix wins, 1 where none matches
    frame_weights: str = flag(
        "",
        "sampling weights of frames by name prefix, e.g. flyingthings3d=0.3",
        metavar="PREFIX=W,...",
        check=_frame_weights_problem,
    )

    def __post_init__(self) -> None:
        """Every field by its flag's check, then the rules between fields (ConfigError, naming
        the flags)."""
        for f in fields(self):
            check = f.metadata.get("check")
            problem = check(getattr(self, f.name)) if check is not None else None
            if problem:
                raise ConfigError(f"{flag_name(f)} {problem}, got {shown(getattr(self, f.name))}")
        if self.patch is None:
            self.patch = DEFAULT_PATCH[SiameseConfig(variant=self.variant).variant]
        if self.train_split is None and self.synthetic == 0:
            raise ConfigError(
                "nothing to train on: give --train-split FILE and/or --synthetic N (N >= 1)"
            )
        if self.batch % self.strip:
            raise ConfigError(
                f"--batch must be a multiple of --strip ({self.strip}), got {self.batch}"
            )
        if self.init and self.init_features:
            raise ConfigError(
                "--init and --init-features exclude each other (--init loads the towers too)"
            )


def parse_frame_weights(spec: str) -> list[tuple[str, float]]:
    """ "flyingthings3d=0.3,middlebury=2" -> [("flyingthings3d", 0.3), ("middlebury", 2.0)]."""
    out = []
    for part in filter(None, (p.strip() for p in spec.split(","))):
        name, sep, w = part.partition("=")
        try:
            val = float(w)
        except ValueError:
            val = -1.0
        if not sep or not name or not math.isfinite(val) or val < 0:
            raise ValueError(f"bad frame weight {part!r}: expected prefix=weight (weight >= 0)")
        out.append((name, val))
    return out


def frame_weights(names: list[str], spec: str) -> list[float] | None:
    """Per-frame sampling weights: the last matching prefix wins, 1 where none matches."""
    rules = parse_frame_weights(spec)
    if not rules:
        return None
    ws = []
    for n in names:
        w = 1.0
        for prefix, val in rules:
            if n.startswith(prefix):
                w = val
        ws.append(w)
    return ws


@dataclass
class TrainResult:
    step: int
    history: list[dict] = field(default_factory=list)
    checkpoint: str = ""


class _SparseHidden(torch.autograd.Function):
    """g (N, D+1, 3) = relu(a[:, None] + c[win]) @ v.T, in chunks of pixels, never storing the
    (N, D+1, Hd) hidden layer: the backward recomputes it chunk by chunk from a and c (cache-sized
    chunks; autograd's version wrote and re-read ~70 MB per 1024 pixels through a dozen passes).

    a: (N, Hd) left term with b1 folded in; c: (M, Hd) right term rows; win: (N, D+1) rows of c per
    pixel (i-order, as in model.correlation); v: (3, Hd) output taps."""

    @staticmethod
    def forward(ctx, a, c, win, v, chunk: int):
        n, nd = win.shape
        hd = a.shape[1]
        g = a.new_empty((n, nd, 3))
        vt = v.t().contiguous()
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            h = c.index_select(0, win[s:e].reshape(-1)).view(e - s, nd, hd)
            h += a[s:e, None]
            h.relu_()
            torch.mm(h.view(-1, hd), vt, out=g[s:e].view(-1, 3))
        ctx.save_for_backward(a, c, win, v)
        ctx.chunk = chunk
        return g

    @staticmethod
    def backward(ctx, dg):
        a, c, win, v = ctx.saved_tensors
        n, nd = win.shape
        hd = a.shape[1]
        dg = dg.contiguous()
        da, dc, dv = torch.empty_like(a), torch.zeros_like(c), torch.zeros_like(v)
        for s in range(0, n, ctx.chunk):
            e = min(n, s + ctx.chunk)
            idx = win[s:e].reshape(-1)
            h = c.index_select(0, idx).view(e - s, nd, hd)
            h += a[s:e, None]
            h.relu_()
            gs = dg[s:e].view(-1, 3)
            dv.addmm_(gs.t(), h.view(-1, hd))
            # relu's backward as one vectorised pass (masked_fill_ with a bool mask ran ~5x slower)
            dh = torch.ops.aten.threshold_backward(torch.mm(gs, v), h.view(-1, hd), 0.0)
            torch.sum(dh.view(e - s, nd, hd), 1, out=da[s:e])
            dc.index_add_(0, idx, dh)
        return da, dc, None, dv, None


class _RightTerm(torch.autograd.Function):
    """c(j) = e_-1(j + 1) + e_0(j) + e_+1(j - 1) with e_k = WB_k psi_r (zero outside the crop), per
    row: one GEMM for the three taps, c accumulated in fp32.  The backward is two GEMMs over the
    shifted gradient; autograd's slices of the GEMM output each zero-filled a full-size gradient.

    x: (R, Wr, C) right features (any float dtype; bf16 runs the GEMMs on AMX), wb: (3Hd, C) taps
    -1, 0, +1 in the same dtype.  Returns (R, Wr, Hd) float32."""

    @staticmethod
    def forward(ctx, x, wb):
        hd = wb.shape[0] // 3
        e = x @ wb.t()  # (R, Wr, 3Hd)
        c = e[..., hd : 2 * hd].to(torch.promote_types(e.dtype, torch.float32))
        c[:, :-1] += e[:, 1:, :hd]
        c[:, 1:] += e[:, :-1, 2 * hd :]
        ctx.save_for_backward(x, wb)
        return c

    @staticmethod
    def backward(ctx, dc):
        x, wb = ctx.saved_tensors
        r, wr, hd = dc.shape
        de = x.new_empty((r, wr, 3 * hd))
        de[..., hd : 2 * hd] = dc
        de[:, 1:, :hd] = dc[:, :-1]
        de[:, 0, :hd] = 0
        de[:, :-1, 2 * hd :] = dc[:, 1:]
        de[:, -1, 2 * hd :] = 0
        de2 = de.view(-1, 3 * hd)
        dx = (de2 @ wb).view_as(x) if ctx.needs_input_grad[0] else None
        dwb = de2.t() @ x.reshape(-1, x.shape[-1]) if ctx.needs_input_grad[1] else None
        return dx, dwb


def learned_sparse_train(
    net: StereoNetwork,
    fl: torch.Tensor,
    fr: torch.Tensor,
    max_disp: int,
    bi: torch.Tensor,
    yi: torch.Tensor,
    xi: torch.Tensor,
    chunk: int = 32,
) -> torch.Tensor:
    """learned_sparse(..., offset=max_disp) for training crops (the right crop is D columns wider
    than the left one), the same function to float rounding, computed where the loss needs it:

      * the left projections only at the loss pixels (not at every crop pixel);
      * the right projections once per right pixel of the given rows, the three taps as one GEMM,
        c(j) = e_-1(j + 1) + e_0(j) + e_+1(j - 1) by slicing (no pads, whose backward zero-fills);
      * the hidden layer through _SparseHidden (chunked, recomputed in the backward).

    fl (B, C, H, W), fr (B, C, H, W + D) features of the rows that hold loss pixels (yi indexes
    them)."""
    corr = net.corr
    b, c_in, h, w = fl.shape
    D = max_disp
    if fr.shape[-1] != w + D:
        raise ValueError(
            f"right features must be D = {D} columns wider than the left ones: {fr.shape} vs "
            f"{fl.shape}"
        )
    hd = corr.hidden.out_channels
    WA, WB = projection_weights(corr, c_in)
    b1, v, b2 = head_weights(corr)
    wr = w + D
    ft = torch.promote_types(fr.dtype, torch.float32)  # the hidden layer's dtype
    left = fl.permute(0, 2, 3, 1)[bi, yi, xi]  # (N, C)
    a_mid, a_0, a_D = (left @ WA.t().to(left.dtype)).split(hd, 1)
    frp = fr.permute(0, 2, 3, 1).reshape(b * h, wr, c_in)
    c = _RightTerm.apply(frp, WB.to(fr.dtype)).view(-1, hd)  # rows of the flat (B H Wr) layout
    rowpix = (bi * h + yi) * wr + xi  # j = x in that layout
    win = rowpix[:, None] + torch.arange(D + 1, device=xi.device)[None, :]
    g = _SparseHidden.apply((a_mid.to(ft) + b1).contiguous(), c, win, v.to(ft), chunk)
    # the edges, where one tap is invalid: c_0 = e_0(x + D) + e_+1(x + D - 1) (d = 0), c_D = e_-1(x
    # + 1) + e_0(x) (d = D); one gather of the four psi_r columns, four small projections
    n = len(xi)
    r = frp.reshape(-1, c_in).index_select(
        0, torch.cat([rowpix + D, rowpix + D - 1, rowpix + 1, rowpix])
    )
    WB, a_0, a_D = WB.to(r.dtype), a_0.to(ft), a_D.to(ft)
    c_0 = r[:n] @ WB[hd : 2 * hd].t() + r[n : 2 * n] @ WB[2 * hd :].t()
    c_D = r[2 * n : 3 * n] @ WB[:hd].t() + r[3 * n :] @ WB[hd : 2 * hd].t()
    g0 = torch.relu(a_0 + c_0.to(ft) + b1) @ v.t()
    gd = torch.relu(a_D + c_D.to(ft) + b1) @ v.t()
    return combine_taps(g, g0, gd, b2)


class TrainingForward(torch.nn.Module):
    """The training forward as a module, so DistributedDataParallel sees it (its hooks need it).

    ``fast`` (default): the correlation through learned_sparse_train (same function, see there);
    off: the original path (model.correlation.learned_sparse on the patch rows), kept for the
    benchmark's side-by-side and as a fallback.  ``bf16_head``: the head's projections under the
    same autocast as the towers (the hidden layer stays fp32)."""

    def __init__(
        self,
        net: StereoNetwork,
        max_disp: int,
        bf16: bool,
        rows: slice,
        fast: bool = True,
        bf16_head: bool = False,
    ) -> None:
        super().__init__()
        self.net, self.max_disp, self.bf16, self.rows = net, max_disp, bf16, rows
        self.fast, self.bf16_head = fast, bf16_head

    def forward(self, left, right, bi, yi, xi):
        ctx = (
            torch.autocast(left.device.type, dtype=torch.bfloat16) if self.bf16 else nullcontext()
        )
        with ctx:
            # two passes: the left crop is D columns narrower, so sharing one pass would waste most
            # of the left's compute; channels_last is what oneDNN's convolutions prefer
            fl = self.net.features(left.contiguous(memory_format=torch.channels_last))
            fr = self.net.features(right.contiguous(memory_format=torch.channels_last))
        # only the patch rows carry targets: project just those (the context rows fed the convs)
        fl, fr = fl[:, :, self.rows], fr[:, :, self.rows]
        if self.fast and self.net.corr is not None:
            hctx = (
                torch.autocast(left.device.type, dtype=torch.bfloat16)
                if self.bf16 and self.bf16_head
                else nullcontext()
            )
            with hctx:
                return learned_sparse_train(
                    self.net,
                    fl if self.bf16_head else fl.float(),
                    fr if self.bf16_head else fr.float(),
                    self.max_disp,
                    bi,
                    yi - self.rows.start,
                    xi,
                ).float()
        fl, fr = fl.float(), fr.float()
        return self.net.sparse_scores(
            fl, fr, self.max_disp, bi, yi - self.rows.start, xi, offset=self.max_disp
        )


def _merge(batches: list[PatchBatch]) -> PatchBatch:
    if len(batches) == 1:
        return batches[0]
    n = [b.batch_size for b in batches]
    offs = np.cumsum([0] + n[:-1])
    return PatchBatch(
        torch.cat([b.left for b in batches]),
        torch.cat([b.right for b in batches]),
        torch.cat([b.bi + o for b, o in zip(batches, offs)]),
        torch.cat([b.yi for b in batches]),
        torch.cat([b.xi for b in batches]),
        torch.cat([b.x_image for b in batches]),
        torch.cat([b.y_image for b in batches]),
        torch.cat([b.disparity for b in batches]),
    )


def _use_bf16(cfg: TrainConfig, device: torch.device) -> bool:
    if cfg.bf16 != "auto":
        return cfg.bf16 == "on"
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    # on CPUs bf16 only pays off with native bf16 matrix units (AMX / AVX512-BF16); the flags as
    # inference reads them (a forced STEREOWIDE_ISA variant below the CPU's hides them too)
    return cpu_has_bf16()


def params_digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _lr_at(cfg: TrainConfig, step: int) -> float:
    return cfg.lr * (0.2 ** sum(step >= f * cfg.iterations for f in cfg.lr_drops))


def init_features_from(net: StereoNetwork, path: str | os.PathLike) -> int:
    """Copy the siamese towers of another checkpoint (same variant, any correlation) into ``net``;
    returns the number of tensors copied.  Lets a learned-correlation run start from towers an
    inner-product run already trained, so only the head starts from scratch."""
    ck = read_checkpoint(path)
    want = asdict(net.config.siamese)
    got = ck["config"].get("siamese", {})
    diffs = [
        f"{k}: checkpoint has {got.get(k)!r}, this run has {v!r}"
        for k, v in want.items()
        if got.get(k) != v
    ]
    if diffs:
        raise CheckpointError(f"{path}: towers do not fit this run: " + "; ".join(diffs))
    towers = {
        k[len("features.") :]: v for k, v in ck["state_dict"].items() if k.startswith("features.")
    }
    try:
        net.features.load_state_dict(towers, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(
            f"{path}: towers do not fit this run: {str(exc).splitlines()[0]}"
        ) from exc
    return len(towers)


def _plot(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    steps = [h["step"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    ax[0].plot(steps, [h["loss"] for h in history], label="train loss")
    ax[0].set_xlabel("step"), ax[0].set_ylabel("cross-entropy"), ax[0].legend()
    ax[1].plot(steps, [h["err3"] for h in history], label="train >3px %")
    v = [(h["step"], h["val_err3"]) for h in history if "val_err3" in h]
    if v:
        ax[1].plot(*zip(*v), "o-", label="val >3px %")
    ax[1].set_xlabel("step"), ax[1].set_ylabel(">3 px error (%)"), ax[1].legend()
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def _split_samples(split: str, data_root: str | None, patch: int) -> list[StereoSample]:
    """A split file's frames (load_split's data-root rule), each error naming the split file and
    its entry, and frames smaller than a patch refused."""
    path = Path(split)
    root = Path(data_root) if data_root is not None else path.parent.parent
    samples = []
    for entry in read_split(path):
        try:
            s = load_entry(root, entry)
        except DatasetError as exc:
            raise DatasetError(f"{path}: entry {entry!r}: {exc}") from exc
        h, w = s.disparity.shape
        if min(h, w) < patch:
            raise DatasetError(
                f"{path}: entry {entry!r}: frame is {w}x{h} px, smaller than the {patch} px patch"
            )
        samples.append(s)
    return samples


def _samples(
    cfg: TrainConfig,
) -> tuple[list[StereoSample], list[StereoSample], list[StereoSample]]:
    real = _split_samples(cfg.train_split, cfg.data_root, cfg.patch) if cfg.train_split else []
    val = _split_samples(cfg.val_split, cfg.data_root, cfg.patch) if cfg.val_split else []
    syn = []
    if cfg.synthetic:
        scfg = SyntheticConfig(height=160, width=320, max_disp=min(float(cfg.max_disp), 100.0))
        syn = make_dataset(cfg.synthetic, scfg, seed=cfg.seed + 1)
    return real, val, syn


def _sampler(
    samples: list[StereoSample], pcfg: PatchConfig, seed: int, split: str | None, weights=None
) -> PatchSampler:
    try:
        return PatchSampler(samples, pcfg, seed, weights)
    except ValueError as exc:  # no frame with GT in range (or all weights 0)
        raise DatasetError(f"{split or 'synthetic pairs'}: {exc}") from exc


def _checkpoint_for(path: str | os.PathLike, cfg: TrainConfig) -> dict:
    """A checkpoint to continue or fine-tune from, refused unless of this run's architecture."""
    ck = read_checkpoint(path)
    sia = ck["config"].get("siamese", {})
    variant = sia.get("variant")
    correlation = ck["config"].get("correlation", cfg.correlation)
    if (variant, correlation) != (cfg.variant, cfg.correlation):
        raise CheckpointError(
            f"{path}: an {variant}-{correlation} checkpoint, this run is {cfg.variant}-"
            f"{cfg.correlation} (--variant / --correlation)"
        )
    width = (sia.get("channels", 64), sia.get("theta", 64))
    if width != (cfg.channels, cfg.theta):
        raise CheckpointError(
            f"{path}: channels {width[0]}, theta {width[1]}; this run has channels "
            f"{cfg.channels}, theta {cfg.theta} (--channels / --theta)"
        )
    return ck


def _resumed(cfg: TrainConfig, last: Path) -> dict | None:
    """The checkpoint --resume continues from (None without --resume), checked."""
    if not cfg.resume:
        return None
    if not last.is_file():
        # a mistyped --out must not restart a long run from step 0
        raise TrainError(f"--resume: no checkpoint {last} to continue from")
    resumed = _checkpoint_for(last, cfg)
    if not {"step", "optimizer"} <= resumed["extra"].keys():
        raise TrainError(
            f"--resume: {last} holds no training state (a release file?); --init CKPT "
            "fine-tunes from one"
        )
    return resumed


def _train_samplers(
    cfg: TrainConfig, real: list[StereoSample], syn: list[StereoSample], rank: int
) -> list[tuple[PatchSampler, int]]:
    """(sampler, crops per step) of the real frames and of the synthetic pairs."""
    pcfg = PatchConfig(
        cfg.patch,
        cfg.max_disp,
        cfg.context,
        cfg.pixels_per_patch,
        cfg.augment,
        strip=cfg.strip,
        scale=tuple(cfg.scale),
        scale_prob=cfg.scale_prob,
        v_jitter=cfg.v_jitter,
        photometric=cfg.photometric,
        hard_fraction=cfg.hard_fraction,
    )
    seed = cfg.seed * 7919 + 1000 * rank
    samplers: list[tuple[PatchSampler, int]] = []
    frac = cfg.synthetic_fraction if real else 1.0
    crops = cfg.batch // cfg.strip
    n_syn = int(round(crops * frac)) if syn else 0
    if real and crops - n_syn > 0:
        weights = frame_weights([s.name for s in real], cfg.frame_weights)
        samplers.append((_sampler(real, pcfg, seed, cfg.train_split, weights), crops - n_syn))
    if n_syn:
        samplers.append((_sampler(syn, pcfg, seed + 1, None), n_syn))
    return samplers


def _val_batches(cfg: TrainConfig, val: list[StereoSample]) -> list[PatchBatch]:
    """The fixed monitoring crops (the same for every run of a split: seed 12345)."""
    if not val:
        return []
    vs = _sampler(
        val,
        PatchConfig(cfg.patch, cfg.max_disp, cfg.context, cfg.pixels_per_patch, False),
        12345,
        cfg.val_split,
    )
    return [vs.sample(cfg.batch) for _ in range(cfg.val_batches)]


def _network(
    cfg: TrainConfig, device: torch.device
) -> tuple[StereoNetwork, bool, TrainingForward]:
    """(the network, bf16 features or not, its training forward)."""
    net = StereoNetwork(
        NetworkConfig(SiameseConfig(cfg.variant, cfg.channels, cfg.theta), cfg.correlation)
    ).to(device)
    net = net.to(memory_format=torch.channels_last)
    bf16 = _use_bf16(cfg, device)
    fwd = TrainingForward(
        net,
        cfg.max_disp,
        bf16,
        slice(cfg.context, cfg.context + cfg.patch),
        fast=cfg.fast_head,
        bf16_head=cfg.bf16_head,
    )
    return net, bf16, fwd


def _restore(
    resumed: dict,
    net: StereoNetwork,
    opt: torch.optim.Optimizer,
    samplers: list[tuple[PatchSampler, int]],
) -> tuple[int, list[dict]]:
    """Load --resume's weights, optimizer and (when they fit: a run of one process) sampler
    states; returns (step, history)."""
    net.load_state_dict(resumed["state_dict"])
    ex = resumed["extra"]
    opt.load_state_dict(ex["optimizer"])
    states = ex.get("sampler_states", [])
    if samplers and len(states) == len(samplers):
        for (s, _), st in zip(samplers, states):
            restore_sampler(s, st)
    return int(ex["step"]), list(ex.get("history", []))


def _start_weights(net: StereoNetwork, cfg: TrainConfig, rank: int) -> None:
    """--init (the whole network) or --init-features (the towers) of a run that does not resume."""
    if cfg.init:
        try:
            net.load_state_dict(_checkpoint_for(cfg.init, cfg)["state_dict"])
        except CheckpointError as exc:
            raise CheckpointError(f"--init: {exc}") from exc
        if rank == 0:
            log.info("network initialised from %s (fine-tuning)", cfg.init)
    elif cfg.init_features:
        try:
            n = init_features_from(net, cfg.init_features)
        except CheckpointError as exc:
            raise CheckpointError(f"--init-features: {exc}") from exc
        if rank == 0:
            log.info(
                "siamese towers initialised from %s (%d tensors); correlation head starts fresh",
                cfg.init_features,
                n,
            )


class _Window:
    """The training loss and > 3 px error over the steps since the last log record."""

    def __init__(self) -> None:
        self._restart()

    def _restart(self) -> None:
        self.loss, self.bad, self.n = 0.0, 0, 0
        self.t0 = time.perf_counter()

    def add(self, loss: float, bad: torch.Tensor) -> None:
        self.loss += loss * len(bad)
        self.bad += int(bad.sum())
        self.n += len(bad)

    def record(self, step: int, lr: float) -> dict:
        """The log record of the window (50 steps), which then starts again."""
        rec = {
            "step": step,
            "loss": self.loss / self.n,
            "err3": 100.0 * self.bad / self.n,
            "lr": lr,
            "s_per_step": (time.perf_counter() - self.t0) / 50,
        }
        self._restart()
        return rec


def _save(
    net: StereoNetwork,
    opt: torch.optim.Optimizer,
    cfg: TrainConfig,
    step: int,
    history: list[dict],
    samplers: list[tuple[PatchSampler, int]],
    bf16: bool,
) -> None:
    """<out>/last.pt with the state --resume continues from, the history and its curves."""
    out = Path(cfg.out)
    extra = {
        "step": step,
        "optimizer": opt.state_dict(),
        "history": history,
        "train_config": _jsonable(cfg),
        "sampler_states": [sampler_state(s) for s, _ in samplers],
        "bf16_features": bf16,
    }
    save_checkpoint(net, out / "last.pt", cfg.max_disp, extra)
    (out / "history.json").write_text(json.dumps(history))
    _plot(history, out / "curves.png")


def train(cfg: TrainConfig) -> TrainResult:
    """Train as ``cfg`` says.  Everything a run starts from (the resumed checkpoint, the data,
    the checkpoints of --init / --init-features) is read and checked before anything is written
    to ``cfg.out`` and before the ranks of a torchrun launch meet: bad input raises ConfigError,
    DatasetError, CheckpointError or TrainError on every rank alike, with ``cfg.out`` untouched."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = resolve_device(cfg.device)
    if world > 1 and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    last = out / "last.pt"
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out {out} is a file, not a folder")
    resumed = _resumed(cfg, last)
    real, val, syn = _samples(cfg)
    samplers = _train_samplers(cfg, real, syn, rank)
    val_batches = _val_batches(cfg, val)

    net, bf16, fwd = _network(cfg, device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    step, history = 0, []
    if resumed is not None:
        step, history = _restore(resumed, net, opt, samplers if world == 1 else [])
        if rank == 0:
            log.info("resumed from %s at step %d", last, step)
    else:
        _start_weights(net, cfg, rank)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TrainError(f"--out {out}: cannot create the folder: {exc.strerror}") from exc
    if world > 1:
        import torch.distributed as dist

        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    model = fwd
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        model = DDP(fwd, device_ids=[device.index] if device.type == "cuda" else None)

    bar = progress_bar(
        cfg.iterations, step, disable=rank != 0, desc=f"{cfg.variant}-{cfg.correlation}"
    )
    window = _Window()
    towers_frozen = False

    def prepare(step: int) -> PatchBatch:
        nonlocal towers_frozen
        net.train()
        for g in opt.param_groups:
            g["lr"] = _lr_at(cfg, step)
        if (step < cfg.head_warmup) != towers_frozen:
            # a random head's first gradients would scramble towers that were already trained; a
            # frozen tower also skips its backward, so the warm-up steps are cheaper
            towers_frozen = step < cfg.head_warmup
            for prm in net.features.parameters():
                prm.requires_grad_(not towers_frozen)
        return _merge([s.sample(n) for s, n in samplers])

    def after(step: int, loss: float, bad: torch.Tensor) -> None:
        window.add(loss, bad)
        if step % 50 == 0 or step == cfg.iterations:
            rec = window.record(step, _lr_at(cfg, step - 1))
            if val_batches and (step % cfg.val_every == 0 or step == cfg.iterations):
                rec["val_err3"] = validate(net, val_batches, cfg.max_disp, device)
            history.append(rec)
            bar.set_postfix(
                loss=f"{rec['loss']:.3f}",
                err3=f"{rec['err3']:.1f}%",
                **({"val3": f"{rec['val_err3']:.1f}%"} if "val_err3" in rec else {}),
            )
        if rank == 0 and (step % cfg.checkpoint_every == 0 or step == cfg.iterations):
            _save(net, opt, cfg, step, history, samplers, bf16)

    step = run_steps(
        step,
        bar,
        model,
        opt,
        cfg.smooth_targets,
        device,
        lambda step: step >= cfg.iterations,
        prepare,
        after,
    )
    if world > 1:
        # DDP syncs gradients, but each rank's BN running statistics follow its own batches: hand
        # every rank rank 0's (the ones its checkpoint holds)
        import torch.distributed as dist

        for buf in net.buffers():
            dist.broadcast(buf, 0)
    digest = params_digest(net)
    print(f"rank {rank} weights sha256 {digest}", flush=True)
    if world > 1:
        # the wrapper's reducer must not be the process group's last owner: freed from there the
        # group's destructor joins Gloo's worker threads holding the GIL, while a worker still
        # needs the GIL to free the tensors of the last collective (a deadlock, both ranks hung
        # after their checkpoint); freed by destroy_process_group the group lets the GIL go.
        # The last step's scores and loss, which lead to it too, died with loop.gradient_step.
        model = None
        _leave_process_group()
    return TrainResult(step, history, str(last))


def _leave_process_group() -> None:
    """Destroy the default process group once nothing else holds it (see the caller)."""
    import gc

    import torch.distributed as dist

    gc.collect()
    dist.barrier()
    dist.destroy_process_group()


@torch.no_grad()
def validate(
    net: StereoNetwork, batches: list[PatchBatch], max_disp: int, device: torch.device
) -> float:
    """>3 px error (%) on fixed validation crops, BN in eval mode as at inference."""
    was = net.training
    net.eval()
    bad = n = 0
    for b in batches:
        fl, fr = net.features(b.left.to(device)), net.features(b.right.to(device))
        s = net.sparse_scores(
            fl, fr, max_disp, b.bi.to(device), b.yi.to(device), b.xi.to(device), offset=max_disp
        )
        _, e = masked_loss(s, b, False)
        bad += int(e.sum())
        n += len(e)
    net.train(was)
    return 100.0 * bad / max(n, 1)


def _jsonable(cfg: TrainConfig) -> dict:
    d = asdict(cfg)
    d["lr_drops"] = list(d["lr_drops"])
    d["scale"] = list(d["scale"])
    return d
