"""Finding a quadratic head (quad_head.QuadHead) in an auto_LiRPA BoundedModule.

Reads node objects only (their kind by class name, inputs, shapes and forward passes), so
this module does not import auto_LiRPA; lirpa_adapter calls it.
"""
from __future__ import annotations

from typing import List, Tuple

import torch

from .quad_head import HeadTerm, QuadHead


# Node kinds that are affine in their perturbed inputs jointly (with the conditions in
# _affine_node); a Mul of two perturbed inputs is a product term, anything else a leaf.
_AFFINE = {"BoundReshape", "BoundFlatten", "BoundUnsqueeze", "BoundSqueeze", "BoundSub",
           "BoundAdd", "BoundMul", "BoundDiv", "BoundMatMul", "BoundLinear", "BoundNeg",
           "BoundReduceSum", "BoundConcat", "BoundSlice", "BoundGather", "BoundTranspose"}


def _perturbed(node) -> list:
    return [i for i in node.inputs if getattr(i, "from_input", False)]


def _affine_node(node) -> bool:
    kind, pin = type(node).__name__, _perturbed(node)
    if kind not in _AFFINE or not pin:
        return False
    if kind in ("BoundMul", "BoundMatMul", "BoundLinear"):
        # one perturbed factor (Linear: the data, not its weights); two is a product
        return len(pin) == 1 and (kind != "BoundLinear" or node.inputs[0] is pin[0])
    if kind in ("BoundAdd", "BoundSub", "BoundConcat"):
        return True                                      # a sum / stacking of perturbed inputs
    # the rest act on their first input only: a constant divisor, indices, shape or axes
    return len(pin) == 1 and node.inputs[0] is pin[0]


def find_head(lirpa, n_in: int, dtype: torch.dtype) -> Tuple[object, str]:
    """(QuadHead, "") for a BoundedModule whose output is affine in products of two
    perturbed tensors, or (None, why not).

    Walks back from the output through affine nodes; a Mul of two perturbed tensors ends
    the walk as a product term (its inputs become leaves), any other node as a linear
    leaf.  The head's map is read numerically (its nodes applied to 0 and to unit vectors
    of the terms' values), then checked against ``model`` (float64) on random inputs.
    The BoundedModule must have run a forward pass on a (1, n_in) input."""
    final = lirpa[lirpa.final_name]
    head, prods, lins, stack = {}, {}, {}, [final]
    while stack:
        node = stack.pop()
        if node.name in head or node.name in prods or node.name in lins:
            continue
        pin = _perturbed(node)
        if type(node).__name__ == "BoundMul" and len(pin) == 2:
            prods[node.name] = node
        elif _affine_node(node):
            head[node.name] = node
            stack.extend(pin)
        else:
            lins[node.name] = node
    if not prods:
        return None, "the output is not affine in a product of two perturbed tensors"
    for p in prods.values():
        shapes = {tuple(i.output_shape[1:]) for i in p.inputs} | {tuple(p.output_shape[1:])}
        if len(shapes) != 1:
            return None, f"product {p.name} broadcasts (shapes {sorted(shapes)})"
    leaves: List[str] = []
    nodes_of = {}
    for p in prods.values():
        for i in p.inputs:
            if i.name not in nodes_of:
                nodes_of[i.name] = i
                leaves.append(i.name)
    for z in lins.values():
        if z.name not in nodes_of:
            nodes_of[z.name] = z
            leaves.append(z.name)
    var_nodes = list(prods.values()) + list(lins.values())
    sizes = [int(torch.tensor(v.output_shape[1:]).prod()) for v in var_nodes]
    terms, off = [], 0
    for v, k in zip(var_nodes, sizes):
        if v.name in prods:
            a, b = v.inputs[0].name, v.inputs[1].name
            terms.append(HeadTerm("product", leaves.index(a), leaves.index(b), off, k))
        else:
            terms.append(HeadTerm("linear", leaves.index(v.name), -1, off, k))
        off += k
    K = off
    order = [n for n in lirpa._modules.values() if n.name in head]
    try:
        with torch.no_grad():
            basis = torch.cat([torch.zeros(1, K), torch.eye(K)]).to(torch.float64)
            val = {}
            for v, t in zip(var_nodes, terms):
                val[v.name] = basis[:, t.offset:t.offset + t.size].reshape(K + 1, *v.output_shape[1:])
            for node in order:
                args = [val[i.name].to(i.forward_value.dtype) if i.name in val else i.forward_value
                        for i in node.inputs]
                val[node.name] = node.forward(*args)
            out = val[final.name].reshape(K + 1, -1).to(torch.float64)
            W, c0 = out[1:] - out[0], out[0]
            # the check: at random inputs, the head applied to the terms' values is the model
            g = torch.Generator().manual_seed(0)
            x = (torch.rand(32, n_in, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
            want = lirpa(x).reshape(32, -1).to(torch.float64)
            vals = []
            for v in var_nodes:
                vals.append(v.forward_value.reshape(32, -1).to(torch.float64))
            got = torch.cat(vals, dim=1) @ W + c0
            lirpa(torch.zeros(1, n_in, dtype=dtype))   # restore batch-1 stored values
    except Exception as exc:  # noqa: BLE001 - any surprise means: no head, not a crash
        return None, f"head map not readable ({type(exc).__name__}: {exc})"
    err = float((got - want).abs().max() / (1.0 + want.abs().max()))
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    if not err <= tol:
        return None, f"head map differs from the model (relative error {err:.2g})"
    return QuadHead(leaves=leaves, leaf_sizes=[int(torch.tensor(nodes_of[n].output_shape[1:]).prod())
                                               for n in leaves],
                    terms=terms, W=W, c0=c0), ""
