"""``verify(model, spec, timeout)``: the in-memory entry point of the verifier.

Sequence: cheap probes and PGD on every case box (most violations are found
here), then branch-and-bound per case.  ``unsat`` needs every case certified
with float64-confirmed bounds; ``sat`` needs a violation reproduced by the
confirmer (onnxruntime on the ONNX file, or the module in float64).
"""
from __future__ import annotations

import copy
from collections import OrderedDict
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Union

import numpy as np
import torch

from ..spec.spec import Spec, SpecError
from .attack import corner_and_centre_points, pgd_minimize, sample_chunk, sample_starts
from .bab import BabConfig, CaseSearch
from .confirm import Confirmer
from .deadline import Deadline, DeadlineExceeded, hard_stop
from .objective import CaseRows
from .result import BUDGET, SAT, TIMEOUT, UNKNOWN, UNSAT, WALL_CAP, VerifyResult
from .threads import torch_threads


@dataclass
class VerifyConfig:
    """Settings of one verification run; ``bab`` holds the search settings."""

    bab: BabConfig = field(default_factory=BabConfig)
    attack_restarts: int = 64      # initial PGD per case box, started from the best samples
    probe_samples: int = 1 << 17   # uniform samples per case box before PGD
    attack_steps: int = 50
    # torch intra-op threads while loading and verifying (the caller's setting is
    # restored afterwards); None = threads.DEFAULT_THREADS = 1.  Ask for more
    # explicitly: two threads in one process crawl when another job holds a core.
    threads: Optional[int] = None
    device: str = "cpu"


class _Lazy:
    """Builds a bounder on first use (the float64 one is often never needed)."""

    def __init__(self, make: Callable[[], object]):
        self._make, self._obj = make, None

    def _get(self):
        if self._obj is None:
            self._obj = self._make()
        return self._obj

    def bound(self, *a, **k):
        return self._get().bound(*a, **k)

    def relu_chain(self):
        return self._get().relu_chain()

    def quad_head(self):
        return self._get().quad_head()

    def quad_bound(self, *a, **k):
        return self._get().quad_bound(*a, **k)


class Verifier:
    """Holds loaded models and their bounders so that a batch job reuses them.

    One instance per process; not thread-safe.
    """

    def __init__(self, config: Optional[VerifyConfig] = None):
        self.config = config or VerifyConfig()
        self._models: "OrderedDict[str, tuple]" = OrderedDict()
        self.max_cached = 16  # networks kept loaded (a batch reuses each for many specs)

    # -- model preparation -------------------------------------------------------
    def _prepare(self, model: Union[torch.nn.Module, str, Path], n_in: int,
                 loaded: Optional[torch.nn.Module] = None, deadline: Optional[Deadline] = None):
        key = str(Path(model).resolve()) if isinstance(model, (str, Path)) else f"module:{id(model)}"
        if key in self._models and not key.startswith("module:"):
            self._models.move_to_end(key)
            return self._models[key]
        dl = deadline or Deadline()
        dl.enter("load")
        from .lirpa_adapter import CrownBounder
        from ..spec.onnx_load import load_onnx
        dl.check()
        if isinstance(model, (str, Path)):
            m32 = loaded if loaded is not None else load_onnx(str(model))
            dl.check()
            onnx_path = str(model)
        else:
            m32 = copy.deepcopy(model)
            onnx_path = None
        # The float32 copy only steers the search.  The float64 bounds that certify and
        # the float64 evaluation that confirms counterexamples must see the model as
        # given: a float64 module rounded to float32 is a different function.
        # (An ONNX file with float64 initializers is reloaded in float64 for the same reason.)
        reference = (copy.deepcopy(model).eval() if onnx_path is None
                     else load_onnx(onnx_path, check=False, dtype=torch.float64))
        dl.check()
        if onnx_path is not None and getattr(m32, "n_in", n_in) != n_in:
            raise SpecError(f"the spec has {n_in} inputs but {onnx_path} takes {m32.n_in}")
        m32 = m32.to(torch.float32).eval()
        for p in m32.parameters():
            p.requires_grad_(False)
        dev = self.config.device
        b32 = CrownBounder(m32, n_in, device=dev, dtype=torch.float32)
        dl.check()
        b64 = _Lazy(lambda: CrownBounder(reference, n_in, device=dev, dtype=torch.float64))
        conf = Confirmer(reference, onnx_path=onnx_path)
        entry = (m32, b32, b64, conf)
        if onnx_path is not None:
            self._models[key] = entry
            while len(self._models) > self.max_cached:
                self._models.popitem(last=False)
        return entry

    def model_for(self, onnx_path: Union[str, Path],
                  deadline: Optional[Deadline] = None) -> torch.nn.Module:
        """The loaded (and cached) float32 module of an ONNX file; has n_in, n_out.

        Runs with the configured thread count; raises DeadlineExceeded (phase "load")
        once ``deadline`` has passed between the steps of loading.
        """
        key = str(Path(onnx_path).resolve())
        if key not in self._models:
            with torch_threads(self.config.threads):
                dl = deadline or Deadline()
                dl.enter("load")
                from ..spec.onnx_load import load_onnx
                m = load_onnx(str(onnx_path))
                self._prepare(onnx_path, m.n_in, loaded=m, deadline=dl)
        return self._models[key][0]

    def forget(self, onnx_path: Union[str, Path]) -> None:
        """Drop a cached network (after a hard stop may have interrupted its bounder)."""
        self._models.pop(str(Path(onnx_path).resolve()), None)

    # -- the run -------------------------------------------------------------------
    def verify(self, model: Union[torch.nn.Module, str, Path], spec: Spec, timeout: float = 60.0,
               progress: Optional[Callable[[float, int], None]] = None,
               deadline: Optional[Deadline] = None) -> VerifyResult:
        """Verify ``spec`` on ``model`` (torch module mapping (N, n_in) -> (N, n_out), or
        an ONNX path).  Raises SpecError/OnnxError for unusable input.

        timeout: wall-clock seconds, a safety cap checked by every phase (load,
        falsification, branch-and-bound, confirmation); ``deadline`` replaces it when
        given (a caller that started the clock earlier).  Deterministic limits come
        from ``config.bab.max_boxes``.
        """
        t0 = time.monotonic()
        dl = deadline if deadline is not None else Deadline(t0 + float(timeout))
        cfg = self.config
        settings = {"method": cfg.bab.method, "branching": cfg.bab.branching,
                    "batch_size": cfg.bab.batch_size, "max_boxes": cfg.bab.max_boxes,
                    # False only on request: then unsat rests on float32 bounds alone
                    "unsat_confirmed_in_float64": cfg.bab.confirm_float64}
        if cfg.bab.alpha_depth is not None:  # absent when off: records stay as before
            settings.update(alpha_depth=cfg.bab.alpha_depth, alpha_iters=cfg.bab.alpha_iters,
                            alpha_gap=cfg.bab.alpha_gap)
        with torch_threads(cfg.threads) as n_threads:
            settings["threads"] = n_threads
            res, stop = None, None
            from .preload import preload_heavy_modules
            preload_heavy_modules()  # an import cut by the hard stop below would break later calls
            try:
                # The phases check the deadline between units of work; on a heavily loaded
                # machine one bound call can take many seconds, so a SIGALRM 0.5 s after
                # the deadline interrupts it (main thread only; not armed when the caller
                # owns SIGALRM or an outer hard stop is armed, e.g. by verify_files).
                with hard_stop(dl, grace_s=0.5) as stop:
                    res = self._run(model, spec, dl, t0, settings, progress)
            except DeadlineExceeded as exc:
                # only reached outside branch-and-bound (which keeps its partial result);
                # an alarm in the instant after the result was made must not replace it
                if res is None:
                    res = VerifyResult(verdict=TIMEOUT, time_s=time.monotonic() - t0,
                                       message=f"{exc} (wall-clock cap)", settings=settings,
                                       stopped_by=WALL_CAP)
            if stop is not None and stop.fired and isinstance(model, (str, Path)):
                self.forget(model)  # the alarm may have cut a bound computation short
            return res

    def _run(self, model, spec: Spec, dl: Deadline, t0: float, settings: dict,
             progress) -> VerifyResult:
        cfg = self.config
        m32, b32, b64, conf = self._prepare(model, spec.n_in, deadline=dl)
        settings["confirmed_by"] = conf.name
        if getattr(m32, "n_in", spec.n_in) != spec.n_in:
            raise SpecError(f"the spec has {spec.n_in} inputs but the network takes {m32.n_in}")
        with torch.no_grad():
            y = m32(torch.zeros(1, spec.n_in))
        if y.dim() != 2 or y.shape[1] != spec.n_out:
            raise SpecError(f"spec has {spec.n_out} outputs but the model gives shape {tuple(y.shape)}")

        def result(verdict, boxes, frac, cex=(), msg="", mlb=None, search_boxes=0, stopped_by=None):
            return VerifyResult(verdict=verdict, time_s=time.monotonic() - t0, boxes=boxes,
                                certified_fraction=frac, counterexamples=list(cex),
                                message=msg, min_lower_bound=mlb, settings=settings,
                                search_boxes=search_boxes, stopped_by=stopped_by)

        # 1. falsification on the whole case boxes
        dl.enter("falsification")
        chunk = sample_chunk(m32)
        for case in spec.cases:
            rows = CaseRows.from_case(case)
            C, d, _ = rows.torch(torch.float32)
            lo = torch.as_tensor(case.lower, dtype=torch.float32).unsqueeze(0)
            hi = torch.as_tensor(case.upper, dtype=torch.float32).unsqueeze(0)

            def obj(x, rows=rows, C=C, d=d):
                return rows.reduce(m32(x) @ C.T - d)

            pts = corner_and_centre_points(lo, hi).reshape(-1, spec.n_in)
            starts, _ = sample_starts(obj, lo, hi, cfg.probe_samples, cfg.attack_restarts,
                                      seed=cfg.bab.seed, chunk=chunk, deadline=dl)
            xs, _ = pgd_minimize(obj, lo, hi, steps=cfg.attack_steps, seed=cfg.bab.seed,
                                 early_stop_below=0.0, starts=starts, deadline=dl)
            cand = torch.cat([pts, starts[0], xs])
            with torch.no_grad():
                f = obj(cand)
            cand = cand[f <= 1e-6 * (1 + f.abs())]
            # The box's corners and centre also go to the confirmer as given (float64):
            # their float32 copies above may round off the box, and a violation exactly
            # on the boundary (an output equal to the threshold, strict reading) is only
            # seen at the exact point.
            exact = corner_and_centre_points(torch.as_tensor(case.lower).unsqueeze(0),
                                             torch.as_tensor(case.upper).unsqueeze(0))
            found = conf.confirm(case, np.concatenate([exact.reshape(-1, spec.n_in).numpy(),
                                                       cand.double().numpy()]), deadline=dl)
            if found:
                return result(SAT, 0, 0.0, found, "counterexample found by falsification")
            dl.check()

        # 2. branch-and-bound, case by case, sharing the query's box budget
        vols = []
        for case in spec.cases:
            w = case.upper - case.lower
            vols.append(float(np.prod(w[w > 0])) if (w > 0).any() else 1.0)
        total_vol = sum(vols)
        boxes, search_boxes, certified, open_msg, mlb = 0, 0, 0.0, "", None
        budget = cfg.bab.max_boxes
        open_stop, any_unknown = None, False
        for k, case in enumerate(spec.cases):
            done_before = certified

            def prog(frac, nb, base=done_before, k=k):
                if progress is not None:
                    progress(base + frac * vols[k] / total_vol, boxes + nb)

            left = None if budget is None else budget - search_boxes
            if left is not None and left < 1:
                return result(UNKNOWN, boxes, certified, msg=f"box budget of {budget} boxes spent "
                              f"before case {k}", mlb=mlb, search_boxes=search_boxes,
                              stopped_by=BUDGET)
            search = CaseSearch(case, m32, b32, b64, conf, cfg.bab, dl, prog, box_budget=left)
            out = search.run()
            if cfg.bab.lp_depth is not None:
                lp = settings.setdefault("lp_finisher", {"boxes": 0, "certified": 0, "note": ""})
                lp["boxes"] += out.lp_boxes
                lp["certified"] += out.lp_certified
                lp["note"] = lp["note"] or out.lp_note
            if cfg.bab.quad_head:
                qh = settings.setdefault("quad_head", {"boxes": 0, "certified": 0, "note": ""})
                qh["boxes"] += out.quad_boxes
                qh["certified"] += out.quad_certified
                qh["note"] = qh["note"] or out.quad_note
            boxes += out.boxes
            search_boxes += out.search_boxes
            certified += out.certified_volume * vols[k] / total_vol
            if out.min_lower_bound is not None:
                mlb = out.min_lower_bound if mlb is None else min(mlb, out.min_lower_bound)
            if out.verdict == SAT:
                return result(SAT, boxes, certified, out.counterexamples,
                              f"counterexample in case {k}", mlb, search_boxes)
            if out.verdict == TIMEOUT:
                return result(TIMEOUT, boxes, certified, msg=f"case {k}: {out.message}", mlb=mlb,
                              search_boxes=search_boxes, stopped_by=out.stopped_by)
            if out.verdict == UNKNOWN:
                if out.stopped_by == BUDGET:
                    return result(UNKNOWN, boxes, certified, msg=f"case {k}: {out.message}", mlb=mlb,
                                  search_boxes=search_boxes, stopped_by=BUDGET)
                any_unknown, open_stop = True, out.stopped_by
                open_msg = f"case {k}: {out.message}"
        if any_unknown:
            return result(UNKNOWN, boxes, certified, msg=open_msg, mlb=mlb,
                          search_boxes=search_boxes, stopped_by=open_stop)
        return result(UNSAT, boxes, 1.0, mlb=mlb, search_boxes=search_boxes)


def verify(model: Union[torch.nn.Module, str, Path], spec: Spec, timeout: float = 60.0,
           config: Optional[VerifyConfig] = None,
           progress: Optional[Callable[[float, int], None]] = None) -> VerifyResult:
    """Verify that no input in ``spec``'s boxes gives a violating output.

    model: torch module mapping (N, n_in) -> (N, n_out), or a path to an ONNX file.
    Returns a :class:`VerifyResult`; ``unsat`` means certified.
    """
    return Verifier(config).verify(model, spec, timeout=timeout, progress=progress)
