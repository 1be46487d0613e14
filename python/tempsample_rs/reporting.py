"""What the sampler did over a window of training: target vs realised shares, epochs, coverage."""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from tempsample_rs._core import IndexSampler
from tempsample_rs.errors import InvalidArgumentError

__all__ = ["sampling_report", "format_report", "SamplingMonitor"]


def sampling_report(
    sampler: IndexSampler,
    start: int,
    end: int,
    task_names: Optional[Sequence[str]] = None,
) -> Dict[str, Any]:
    """Per-task numbers for global samples ``[start, end)`` of ``sampler``'s stream.

    - ``target_share``: mean of p_i over the window (the probabilities each sample was drawn with);
    - ``realised_share``: the fraction of the window's samples that went to the task (exact:
      the engine replays the window's task draws);
    - ``samples``: draws of the task in the window; ``epochs``: samples / task frames, realised,
      and ``target_epochs`` = target_share * window / frames;
    - ``frames_seen``: distinct frames of the task drawn from sample 0 to ``end`` (exact without
      replacement; the expectation n (1 - (1 - 1/n)^k) with replacement).
    """
    if not 0 <= start <= end:
        raise InvalidArgumentError(f"window [{start}, {end}) is not a range of sample positions")
    window = end - start
    frames = sampler.task_frames.astype(np.float64)
    counts = sampler.task_counts(start, end).astype(np.float64)
    # Mean target probability: the alias tables change once per segment, so sum per segment.
    seg = sampler.segment_size
    target = np.zeros(sampler.num_tasks)
    g = start
    while g < end:
        stop = min(end, (g // seg + 1) * seg)
        target += sampler.probabilities_at(g) * (stop - g)
        g = stop
    target = target / window if window else target
    total = sampler.task_counts(0, end).astype(np.float64)
    if sampler.replacement:
        with np.errstate(divide="ignore", invalid="ignore"):
            seen = np.where(frames > 0, frames * (1 - (1 - 1 / frames) ** total), 0.0)
    else:
        seen = np.minimum(total, frames)
    names = (
        list(task_names)
        if task_names is not None
        else [f"task{i}" for i in range(sampler.num_tasks)]
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        epochs = np.where(frames > 0, counts / frames, 0.0)
        target_epochs = np.where(frames > 0, target * window / frames, 0.0)
    return {
        "start": int(start),
        "end": int(end),
        "task_names": names,
        "task_frames": frames.astype(np.int64),
        "target_share": target,
        "realised_share": counts / window if window else counts,
        "samples": counts.astype(np.int64),
        "epochs": epochs,
        "target_epochs": target_epochs,
        "frames_seen": seen,
    }


def format_report(report: Dict[str, Any]) -> str:
    """The report as a plain-text table."""
    head = ["task", "frames", "target", "realised", "samples", "epochs", "target ep", "seen"]
    rows: List[List[str]] = [head]
    for i, name in enumerate(report["task_names"]):
        rows.append(
            [
                name,
                str(report["task_frames"][i]),
                f"{report['target_share'][i]:.4f}",
                f"{report['realised_share'][i]:.4f}",
                str(report["samples"][i]),
                f"{report['epochs'][i]:.3f}",
                f"{report['target_epochs'][i]:.3f}",
                f"{report['frames_seen'][i] / max(1, report['task_frames'][i]):.1%}",
            ]
        )
    widths = [max(len(r[c]) for r in rows) for c in range(len(head))]
    lines = ["  ".join(cell.rjust(w) for cell, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    title = f"samples [{report['start']}, {report['end']})"
    return title + "\n" + "\n".join(lines)


class SamplingMonitor:
    """Calls ``callback(step, report)`` every ``every`` steps with the sampling report of the
    last ``every`` steps, so a training loop can log it to TensorBoard / W&B (the library does
    not depend on either). Call ``monitor.update(step)`` once per received batch.
    """

    def __init__(self, dataset: Any, callback: Callable[[int, Dict[str, Any]], None], every=100):
        if not isinstance(every, int) or every < 1:
            raise InvalidArgumentError(f"every must be an integer >= 1, got {every!r}")
        self.dataset = dataset
        self.callback = callback
        self.every = every

    def update(self, step: int) -> None:
        done = int(step) + 1
        if done % self.every == 0:
            self.callback(done, self.dataset.sampling_report(done - self.every, done))
