"""Validation of client replies before aggregation: a bad reply is excluded, never averaged in.

A reply is checked for the expected array names, shapes and dtypes, finite values, a summary of the
expected length that is finite and non-zero (eq 9 divides by its norm), a non-negative example count,
and optionally an L2 bound on its distance from the last global encoder
(``federation.update_norm_bound``). ``validate_reply`` returns the list of problems (empty = valid)
so that the server can log every reason.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from fdrl.federation.protocol import ClientReply


@dataclass(frozen=True)
class ReplySpec:
    """What a valid reply looks like: array names -> shape, one dtype, summary length, norm bound."""

    shapes: dict[str, tuple[int, ...]]
    dtype: str
    summary_dim: int
    norm_bound: float = 0.0

    @staticmethod
    def from_params(params: Mapping[str, np.ndarray], summary_dim: int, norm_bound: float = 0.0) -> ReplySpec:
        """The spec of replies that carry arrays shaped like ``params`` (e.g. the global encoder)."""
        dtypes = {np.asarray(a).dtype.str for a in params.values()}
        if len(dtypes) != 1:
            raise ValueError(f"parameters of mixed dtypes {sorted(dtypes)}")
        return ReplySpec({k: tuple(np.shape(a)) for k, a in params.items()}, dtypes.pop(), summary_dim, norm_bound)


def update_distance(arrays: Mapping[str, np.ndarray], reference: Mapping[str, np.ndarray]) -> float:
    """L2 norm of (arrays - reference) over all names of ``reference``, as one flattened vector."""
    total = 0.0
    for name, ref in reference.items():
        diff = np.asarray(arrays[name], np.float64) - np.asarray(ref, np.float64)
        total += float(np.sum(diff * diff))
    return float(np.sqrt(total))


def validate_reply(reply: ClientReply, spec: ReplySpec, reference: Mapping[str, np.ndarray] | None = None) -> list[str]:
    """Every problem with ``reply`` as one short phrase each; an empty list means the reply is valid.

    ``reference`` is the global encoder the client started from; with ``spec.norm_bound > 0`` a reply
    farther than the bound from it is rejected.
    """
    problems = []
    arrays = reply.arrays if isinstance(reply.arrays, Mapping) else {}
    missing = sorted(set(spec.shapes) - set(arrays))
    extra = sorted(set(arrays) - set(spec.shapes))
    if missing:
        problems.append(f"missing arrays {missing}")
    if extra:
        problems.append(f"unexpected arrays {extra}")
    for name, shape in spec.shapes.items():
        if name not in arrays:
            continue
        array = arrays[name]
        if not isinstance(array, np.ndarray):
            problems.append(f"{name} is a {type(array).__name__}, not an array")
            continue
        if array.shape != shape:
            problems.append(f"{name} has shape {array.shape}, expected {shape}")
        if array.dtype.str != spec.dtype:
            problems.append(f"{name} has dtype {array.dtype}, expected {np.dtype(spec.dtype)}")
        elif not np.all(np.isfinite(array)):
            problems.append(f"{name} holds NaN or inf")
    summary = np.asarray(reply.summary) if isinstance(reply.summary, (np.ndarray, list, tuple)) else None
    if summary is None or summary.ndim != 1 or summary.shape[0] != spec.summary_dim:
        shape = None if summary is None else summary.shape
        problems.append(f"summary has shape {shape}, expected ({spec.summary_dim},)")
    elif not np.issubdtype(summary.dtype, np.floating) or not np.all(np.isfinite(summary)):
        problems.append("summary is not a finite float vector")
    elif not np.linalg.norm(summary) > 0:
        problems.append("summary is all zeros (eq 9 divides by its norm)")
    if not isinstance(reply.num_examples, (int, np.integer)) or reply.num_examples < 0:
        problems.append(f"num_examples is {reply.num_examples!r}, expected a non-negative integer")
    if not problems and spec.norm_bound > 0 and reference is not None:
        distance = update_distance(arrays, reference)
        if not distance <= spec.norm_bound:
            problems.append(f"update distance {distance:.4g} from the global encoder exceeds the bound "
                            f"{spec.norm_bound:.4g} (federation.update_norm_bound)")
    return problems
