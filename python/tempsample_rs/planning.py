"""What a mixture will do over training: per-task probabilities and expected epochs."""

from __future__ import annotations

from typing import Dict, List, Sequence

import numpy as np

from tempsample_rs._core import TaskMixture

__all__ = ["PROGRESS_POINTS", "plan", "format_plan"]

PROGRESS_POINTS = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0)


def plan(
    sizes: Sequence[float],
    mixture: TaskMixture,
    total_samples: int,
    points: Sequence[float] = PROGRESS_POINTS,
    segments: int = 1000,
) -> Dict[str, np.ndarray]:
    """Probabilities p_i(t) and expected epochs E_i(t) = (samples of task i up to t) / n_i.

    Samples are integrated over ``segments`` equal segments evaluated at their midpoints, as the
    sampler does, so the numbers are what a run of ``total_samples`` will see in expectation.
    Returns ``progress`` [P], ``probabilities`` [P, T], ``epochs`` [P, T], ``samples`` [P, T].
    """
    sizes_arr = np.asarray(sizes, dtype=np.float64)
    seg = max(1, -(-int(total_samples) // segments))
    n_seg = -(-int(total_samples) // seg)
    mids = np.minimum((np.arange(n_seg) + 0.5) * seg / total_samples, 1.0)
    probs_seg = np.stack([mixture.probabilities(float(t)) for t in mids])
    lengths = np.full(n_seg, float(seg))
    lengths[-1] = total_samples - seg * (n_seg - 1)
    cum = np.vstack([np.zeros(len(sizes_arr)), np.cumsum(probs_seg * lengths[:, None], axis=0)])
    points_arr = np.asarray(points, dtype=np.float64)
    samples = []
    for t in points_arr:
        g = t * total_samples
        k = min(int(g // seg), n_seg - 1) if g < total_samples else n_seg
        partial = cum[k] + (probs_seg[k] * (g - k * seg) if k < n_seg else 0.0)
        samples.append(partial)
    samples_arr = np.array(samples)
    with np.errstate(divide="ignore", invalid="ignore"):
        epochs = np.where(sizes_arr > 0, samples_arr / sizes_arr, 0.0)
    return {
        "progress": points_arr,
        "probabilities": np.stack([mixture.probabilities(float(t)) for t in points_arr]),
        "epochs": epochs,
        "samples": samples_arr,
    }


def format_plan(result: Dict[str, np.ndarray], names: List[str], sizes: Sequence[float]) -> str:
    """A plain-text table: one row per task, p(t) and cumulative epochs at each point."""
    pts = result["progress"]
    head = ["task", "size"] + [f"p@{t:g}" for t in pts] + [f"ep@{t:g}" for t in pts[1:]]
    rows = [head]
    for i, name in enumerate(names):
        row = [name, f"{sizes[i]:g}"]
        row += [f"{p:.3f}" for p in result["probabilities"][:, i]]
        row += [f"{e:.2f}" for e in result["epochs"][1:, i]]
        rows.append(row)
    widths = [max(len(r[c]) for r in rows) for c in range(len(head))]
    lines = ["  ".join(cell.rjust(w) for cell, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
