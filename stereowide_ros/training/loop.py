"""The optimisation loop that ``stereowide-train`` and ``stereowide-adapt`` share.

Both fine-tune a network on patches with the same loss (masked_loss) and continue an
interrupted run bit for bit (test_train and test_adapt compare the weights): the step count,
the optimizer and the samplers' random state go into the checkpoint, and a resumed run draws the
patches the uninterrupted one would have drawn.  What differs between them (what a step
prepares, when the run stops, what is logged, scored and saved after a step) is passed in."""

from __future__ import annotations

import json
from collections.abc import Callable

import torch
from tqdm import tqdm

from ..data.patches import PatchBatch, PatchSampler, soft_targets


def masked_loss(
    scores: torch.Tensor, batch: PatchBatch, smooth: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy over the allowed disparities (d <= x in the image), and the >3 px errors."""
    d = torch.arange(scores.shape[1], device=scores.device)
    allowed = d[None, :] <= batch.x_image.to(scores.device)[:, None]
    s = scores.masked_fill(~allowed, float("-inf"))
    logp = torch.log_softmax(s, 1).masked_fill(~allowed, 0.0)
    t = soft_targets(batch.disparity, scores.shape[1], smooth).to(scores.device) * allowed
    t = t / t.sum(1, keepdim=True).clamp_min(1e-12)
    loss = -(t * logp).sum(1).mean()
    bad = (s.argmax(1).float() - batch.disparity.to(scores.device)).abs() > 3.0
    return loss, bad


def sampler_state(sampler: PatchSampler) -> str:
    """The sampler's random state as the checkpoints hold it (JSON text)."""
    return json.dumps(sampler.rng.bit_generator.state)


def restore_sampler(sampler: PatchSampler, state: str) -> None:
    sampler.rng.bit_generator.state = json.loads(state)


def progress_bar(total: int | None, step: int, **kwargs) -> tqdm:
    """The run's progress bar, from the step it starts (or resumes) at."""
    return tqdm(total=total, initial=step, mininterval=2.0, **kwargs)


def gradient_step(
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    batch: PatchBatch,
    smooth_targets: bool,
    device: torch.device,
) -> tuple[float, torch.Tensor]:
    """One optimizer step on ``batch``'s patch loss: (the loss, the > 3 px mask of its pixels).
    The scores and the loss die with this frame: nothing of the step's graph (which under DDP
    leads to the wrapper's reducer) outlives it."""
    scores = model(
        batch.left.to(device),
        batch.right.to(device),
        batch.bi.to(device),
        batch.yi.to(device),
        batch.xi.to(device),
    )
    loss, bad = masked_loss(scores, batch, smooth_targets)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach()), bad


def run_steps(
    step: int,
    bar: tqdm,
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    smooth_targets: bool,
    device: torch.device,
    done: Callable[[int], bool],
    prepare: Callable[[int], PatchBatch],
    after: Callable[[int, float, torch.Tensor], None],
) -> int:
    """Gradient steps of ``model`` from ``step`` until ``done(step)``: ``prepare(step)`` sets the
    network up for the step and draws its batch, ``after(step, loss, bad)`` gets the new step
    count, the step's loss and its > 3 px mask (logging, checks, checkpoints).  Returns the last
    step count, with the bar closed."""
    while not done(step):
        loss, bad = gradient_step(model, opt, prepare(step), smooth_targets, device)
        step += 1
        bar.update(1)
        after(step, loss, bad)
    bar.close()
    return step
