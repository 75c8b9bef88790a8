"""Goal query in modal coordinates that uses the learned part of V
(``certificate.goal_form: reach``).

GoalInclusion (conditions.py) asks the whole parallelogram {|y_k| <= c_hat_k} to lie
inside the goal box; it ignores V's network part rest_k >= 0, so a learned V cannot
help it.  GoalReach asks, for every y in that parallelogram (split into orthant
boxes, as every modal query),

    max( min_d (x_d(y) - lo_d, hi_d - x_d(y)) - m_goal ,  max_k (V_k(x(y)) - c_hat_k) - m_goal )  >  0,

i.e. x(y) lies in the open goal box *or* some component of V exceeds its goal level
there.  Why this is what part (4) of the theorem (docs/theory.md section 4) needs:
outside the parallelogram some |y_k| > c_hat_k and V_k >= |y_k|, so the statement
gives {V_i <= c_hat_i componentwise} inside int G_i; the output is continuous and
> 0 on the compact parallelogram, hence > some mu' > 0 there and (uniform
continuity) > mu'/2 on a slightly larger parallelogram, so {V_i < c_hat_i + mu}
lies in int G_i for mu = min(that enlargement, mu'/2): the same conclusion as
GoalInclusion, from a weaker hypothesis wherever rest_k > 0.
One output (N, 1); written with ReLUs only (max(a, b) = b + relu(a - b)).

Component k of V is taken as V @ e_k (a constant one-hot column), not as the slice
V[:, k:k+1]: with the slice, auto_LiRPA 0.3's CROWN bound of max(V_1 - c_1, V_2 - c_2)
came out as the bound of the smaller term (measured on a trained goal_3: lower bound
-0.51 where every value is >= 0.14, the same on boxes 8x smaller, so branch-and-bound
never closed); the matmul form gives 0.136 on the same box.
"""
from __future__ import annotations

import torch

from ..nets.mlp import frozen
from ..systems.base import Box
from .conditions import ConditionModule


def _min(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a - torch.relu(a - b)


def _max(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return b + torch.relu(a - b)


class GoalReach(ConditionModule):
    n_out = 1

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        box: Box = self.system.goal_box(self.i)
        self.lo = [float(v) for v in box.lo]
        self.hi = [float(v) for v in box.hi]
        eye = torch.eye(self.m)
        self.unit = torch.nn.ParameterList([frozen(eye[:, a:a + 1]) for a in range(self.m)])

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        x = self.col(z, "x")
        inside = None
        for d in range(len(self.lo)):
            for t in (x[:, d:d + 1] - self.lo[d], self.hi[d] - x[:, d:d + 1]):
                inside = t if inside is None else _min(inside, t)
        v = self.Vv(self.i, x, self.col(z, "w") if self.V_nbhd else None)
        C, i, m = self._coef(), self.i, self.m
        excess = None
        for a in range(m):
            t = v @ self.unit[a] - self.coeffs.scalar(C["c"][i * m + a])
            excess = t if excess is None else _max(excess, t)
        return _max(inside, excess) - self.margins.goal
