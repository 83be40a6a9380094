"""Array namespaces so that one formula serves numpy, CasADi and torch.

Models and constraints in enkmp are written once, as functions of an array
namespace ``xp``; the numpy, CasADi and torch forms of the contract call the same
function with a different namespace. This keeps the three forms of a map equal
by construction rather than by three hand-written copies.

Each namespace offers the elementwise functions the built-in models need,
``stack(parts)``, which joins scalar-per-sample expressions along a new last axis
(numpy, torch) or into a column (CasADi), ``part(q, a, b)``, which takes entries a..b
of a feature block in that same layout, ``join(blocks)``, which joins such blocks, and
``const(values, like)``, a constant vector
that combines elementwise with such a block, in the block's float type.
"""
from __future__ import annotations

import numpy as np


class _Numpy:
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    tan = staticmethod(np.tan)
    arctan = staticmethod(np.arctan)
    sqrt = staticmethod(np.sqrt)
    tanh = staticmethod(np.tanh)

    @staticmethod
    def stack(parts):
        return np.stack(np.broadcast_arrays(*parts), axis=-1)

    @staticmethod
    def part(q, start, stop):
        return q[..., start:stop]

    @staticmethod
    def join(blocks):
        return np.concatenate(blocks, axis=-1)

    @staticmethod
    def const(values, like):
        # in the block's own float type: under NEP 50 (NumPy 2) a float64 constant would
        # promote every float32 product it meets
        dtype = getattr(like, "dtype", None)
        if dtype is None or dtype.kind != "f":
            return np.asarray(values)
        return np.asarray(values, dtype=dtype)


class _Casadi:
    def __init__(self):
        import casadi

        self._ca = casadi
        self.sin, self.cos, self.tan = casadi.sin, casadi.cos, casadi.tan
        self.arctan, self.sqrt, self.tanh = casadi.atan, casadi.sqrt, casadi.tanh

    def stack(self, parts):
        return self._ca.vertcat(*parts)

    @staticmethod
    def part(q, start, stop):
        return q[start:stop]

    def join(self, blocks):
        return self._ca.vertcat(*blocks)

    def const(self, values, like):
        return self._ca.DM(np.asarray(values, dtype=float).reshape(-1, 1))


class _Torch:
    def __init__(self):
        import torch

        self._torch = torch
        self.sin, self.cos, self.tan = torch.sin, torch.cos, torch.tan
        self.arctan, self.sqrt, self.tanh = torch.atan, torch.sqrt, torch.tanh

    def stack(self, parts):
        torch = self._torch
        ref = next(p for p in parts if isinstance(p, torch.Tensor))
        parts = [p if isinstance(p, torch.Tensor) else torch.as_tensor(p, dtype=ref.dtype) for p in parts]
        return torch.stack(torch.broadcast_tensors(*parts), dim=-1)

    @staticmethod
    def part(q, start, stop):
        return q[..., start:stop]

    def join(self, blocks):
        return self._torch.cat(blocks, dim=-1)

    def const(self, values, like):
        return self._torch.as_tensor(np.asarray(values), dtype=like.dtype, device=like.device)


numpy_ops = _Numpy()
_lazy: dict[str, object] = {}


def casadi_ops():
    """The CasADi namespace (imports casadi on first use)."""
    if "casadi" not in _lazy:
        _lazy["casadi"] = _Casadi()
    return _lazy["casadi"]


def torch_ops():
    """The torch namespace (imports torch on first use)."""
    if "torch" not in _lazy:
        _lazy["torch"] = _Torch()
    return _lazy["torch"]


def components(x, xp):
    """Split a state or input into its scalar components, in the layout ``xp`` uses.

    numpy/torch arrays are batched with the component last, ``(..., n)``; CasADi
    symbols are columns ``(n, 1)``.
    """
    if xp is numpy_ops or isinstance(xp, _Torch):
        return [x[..., i] for i in range(x.shape[-1])]
    return [x[i] for i in range(x.shape[0])]
