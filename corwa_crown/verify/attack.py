"""Falsification: projected gradient descent inside boxes, plus cheap point checks.

Everything here only *proposes* counterexamples.  A candidate counts after the
caller re-evaluates it (onnxruntime for ONNX files, float64 torch otherwise);
see :mod:`corwa_crown.verify.confirm`.
"""
from __future__ import annotations

from typing import Callable, Optional, Tuple

import torch

from .deadline import Deadline

Objective = Callable[[torch.Tensor], torch.Tensor]


def _project(x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    return torch.max(torch.min(x, hi), lo)


def corner_and_centre_points(lo: torch.Tensor, hi: torch.Tensor, max_corners: int = 16) -> torch.Tensor:
    """Cheap probe points for each box: centre plus up to ``max_corners`` corners.

    lo, hi: (B, n). Returns (B, K, n) with K = 1 + min(2**n, max_corners); with many
    inputs the corners are a fixed pseudo-random subset (seeded, so reproducible).
    """
    B, n = lo.shape
    centre = (0.5 * (lo + hi)).unsqueeze(1)
    k = min(2 ** n, max_corners) if n < 31 else max_corners
    if 2 ** min(n, 30) <= max_corners:
        bits = torch.arange(2 ** n, device=lo.device).unsqueeze(1)
        signs = ((bits >> torch.arange(n, device=lo.device)) & 1).to(lo.dtype)
    else:
        g = torch.Generator(device="cpu").manual_seed(n)
        signs = torch.randint(0, 2, (k, n), generator=g).to(device=lo.device, dtype=lo.dtype)
    corners = lo.unsqueeze(1) + signs.unsqueeze(0) * (hi - lo).unsqueeze(1)
    return torch.cat([centre, corners], dim=1)


def pgd_minimize(fn: Objective, lo: torch.Tensor, hi: torch.Tensor, steps: int = 30,
                 restarts: int = 4, step_frac: float = 0.1, seed: Optional[int] = 0,
                 early_stop_below: Optional[float] = None,
                 starts: Optional[torch.Tensor] = None,
                 deadline: Optional[Deadline] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Minimise a per-point objective inside each box with signed-gradient PGD.

    fn: maps (N, n) -> (N,) ; lower values are "more violating".
    lo, hi: (B, n) box bounds. Each box gets ``restarts`` starts (the centre plus
    uniform random points), ``steps`` steps of size step_frac * width, decayed.
    Returns (x_best (B, n), f_best (B,)) over all restarts and steps; no gradient
    flows out.  ``early_stop_below``: stop once every box has f_best below it.
    starts: optional (B, R, n) start points (then ``restarts`` is R and no centre start).
    deadline: checked before every step; raises DeadlineExceeded once it has passed
    (the work done is a fixed count of steps otherwise, so results never depend on
    the machine's speed).
    """
    B, n = lo.shape
    R = max(1, int(restarts)) if starts is None else starts.shape[1]
    gen = torch.Generator(device="cpu")
    if seed is not None:
        gen.manual_seed(int(seed))
    lo_r = lo.unsqueeze(1).expand(B, R, n).reshape(B * R, n)
    hi_r = hi.unsqueeze(1).expand(B, R, n).reshape(B * R, n)
    width = hi_r - lo_r
    u = torch.rand((B * R, n), generator=gen, dtype=lo.dtype).to(lo.device)
    x = lo_r + u * width
    if starts is not None:
        x = _project(starts.reshape(B * R, n).to(lo.dtype), lo_r, hi_r)
    else:
        x.view(B, R, n)[:, 0, :] = 0.5 * (lo + hi)  # first restart from the centre
    best_x = x.detach().clone()
    with torch.no_grad():
        best_f = fn(best_x).reshape(-1).detach().clone()
    for t in range(int(steps)):
        if deadline is not None:
            deadline.check()
        x = x.detach().requires_grad_(True)
        f = fn(x).reshape(-1)
        (g,) = torch.autograd.grad(f.sum(), x)
        with torch.no_grad():
            fd = f.detach()
            better = fd < best_f
            best_f = torch.where(better, fd, best_f)
            best_x = torch.where(better.unsqueeze(1), x.detach(), best_x)
            alpha = step_frac * (1.0 - t / max(1, steps))  # linear decay
            x = _project(x.detach() - alpha * width * torch.sign(g), lo_r, hi_r)
        if early_stop_below is not None and bool((best_f.view(B, R).min(1).values < early_stop_below).all()):
            break
    with torch.no_grad():
        fd = fn(x).reshape(-1)
        better = fd < best_f
        best_f = torch.where(better, fd, best_f)
        best_x = torch.where(better.unsqueeze(1), x, best_x)
    f2 = best_f.view(B, R)
    idx = f2.argmin(dim=1)
    xb = best_x.view(B, R, n)[torch.arange(B), idx]
    return xb.detach(), f2[torch.arange(B), idx].detach()


def sample_chunk(model: torch.nn.Module, budget: int = 1 << 22, most: int = 8192,
                 least: int = 64) -> int:
    """Points per sampling chunk so that one chunk costs about ``budget`` multiply-adds
    (parameters x points): the deadline is looked at about every 0.1 s even on wide
    networks.  Depends on the model only, never on the clock."""
    tensors = list(model.parameters()) + list(model.buffers())
    if hasattr(model, "constants"):   # OnnxModule keeps its weights as plain tensors
        tensors += list(model.constants().values())
    n_par = sum(t.numel() for t in tensors) or 1
    return int(min(most, max(least, budget // n_par)))


def sample_starts(fn: Objective, lo: torch.Tensor, hi: torch.Tensor, samples: int, keep: int,
                  seed: int = 0, chunk: int = 8192,
                  deadline: Optional[Deadline] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Evaluate ``samples`` uniform points in one box (1, n) and return the ``keep``
    lowest as PGD starts (1, keep, n) with their values (keep,).

    Violations confined to tiny regions are often missed by a few gradient restarts
    (which settle in a nearby local minimum) but hit by dense sampling.
    deadline: checked before every chunk (raises DeadlineExceeded).  The chunk size
    does not change the samples drawn (one generator stream), only how often the
    deadline is looked at (see :func:`sample_chunk`).
    """
    g = torch.Generator().manual_seed(int(seed))
    n = lo.shape[1]
    best_x = torch.empty((0, n), dtype=lo.dtype)
    best_f = torch.empty((0,), dtype=lo.dtype)
    done = 0
    with torch.no_grad():
        while done < samples:
            if deadline is not None:
                deadline.check()
            m = min(chunk, samples - done)
            x = lo + torch.rand((m, n), generator=g, dtype=lo.dtype) * (hi - lo)
            f = fn(x).reshape(-1)
            best_x = torch.cat([best_x, x])
            best_f = torch.cat([best_f, f])
            k = min(keep, best_f.shape[0])
            idx = torch.topk(best_f, k, largest=False).indices
            best_x, best_f = best_x[idx], best_f[idx]
            done += m
    return best_x.unsqueeze(0), best_f
