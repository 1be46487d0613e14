"""Pages of the Panda comparison on the placing suite (``tempsample experiment panda``).

:func:`write_page` writes ``<out>/<name>.md`` with the command, wall time and machine at the top,
the calibration gate, the setup, per-task success (mean over seeds, seed range), the paired
endpoints with the training seed as the unit (:mod:`~tempsample_rs.experiments.panda_stats`),
Wilson intervals per task per seed, and two PNGs: success per task over training (25 / 50 / 75 /
100%) and the held-out BC loss per task. :func:`write_calibration_page` and
:func:`write_imbalance_page` write the calibration search and the imbalance ablation. The
reading at the end of each page is generated from the numbers.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from tempsample_rs.experiments import panda_stats

__all__ = [
    "NI_MARGIN",
    "endpoints",
    "write_page",
    "calibration_table",
    "write_calibration_page",
    "write_imbalance_page",
]

#: Non-inferiority margin of the high-resource mean (cosine warming vs random), as a rate.
NI_MARGIN = 0.10
_BOOTSTRAP = 10_000


def _groups(cfg: Mapping[str, Any]) -> Tuple[List[str], List[str]]:
    low = [t for t in cfg["tasks"] if t in cfg["low_tasks"]]
    return [t for t in cfg["tasks"] if t not in low], low


def _runs(results: Mapping[str, Any], sampler: str) -> Dict[int, Mapping[str, Any]]:
    return {r["seed"]: r for r in results["runs"] if r["sampler"] == sampler}


def _mean_rate(run: Mapping[str, Any], tasks: Sequence[str]) -> float:
    return float(np.mean([run["per_task"][t]["rate"] for t in tasks]))


def _counts(
    runs: Mapping[int, Mapping[str, Any]], seeds: Sequence[int], tasks: Sequence[str]
) -> Tuple[np.ndarray, np.ndarray]:
    k = np.array([[runs[s]["per_task"][t]["successes"] for t in tasks] for s in seeds])
    n = np.array([[runs[s]["per_task"][t]["episodes"] for t in tasks] for s in seeds])
    return k, n


def _comparison(
    results: Mapping[str, Any],
    a: str,
    b: str,
    tasks: Sequence[str],
    alternative: str = "two-sided",
    null: float = 0.0,
) -> Optional[Dict[str, Any]]:
    """Paired difference of group means ``a - b`` over the seeds both samplers have."""
    ra, rb = _runs(results, a), _runs(results, b)
    seeds = sorted(set(ra) & set(rb))
    if not seeds or not tasks:
        return None
    ka, na = _counts(ra, seeds, tasks)
    kb, nb = _counts(rb, seeds, tasks)
    if not np.array_equal(na, nb):
        return None
    est, lo, hi = panda_stats.hierarchical_bootstrap(ka, kb, na, resamples=_BOOTSTRAP, seed=0)
    diffs = [_mean_rate(ra[s], tasks) - _mean_rate(rb[s], tasks) for s in seeds]
    p = panda_stats.sign_flip_test(diffs, alternative=alternative, null=null)
    return {
        "a": a,
        "b": b,
        "seeds": seeds,
        "diffs": diffs,
        "estimate": est,
        "ci": (lo, hi),
        "p": p,
        "alternative": alternative,
        "null": null,
        "min_p": (1.0 if alternative == "two-sided" else 0.5) * 2.0 / 2 ** len(seeds),
    }


def endpoints(results: Mapping[str, Any]) -> Dict[str, Any]:
    """Primary: low-resource mean of cosine warming minus random (two-sided). Secondary,
    Holm-corrected together: high-resource non-inferiority of cosine warming to random (one-sided,
    H0: difference <= -NI_MARGIN) and cosine warming minus tau5 on the low-resource mean."""
    high, low = _groups(results["config"])
    primary = _comparison(results, "cosine_warm", "random", low)
    ni = _comparison(results, "cosine_warm", "random", high, "greater", -NI_MARGIN)
    vs_tau5 = _comparison(results, "cosine_warm", "tau5", low)
    secondary = [c for c in (ni, vs_tau5) if c is not None]
    if secondary:
        for c, adj in zip(secondary, panda_stats.holm([c["p"] for c in secondary])):
            c["p_holm"] = float(adj)
    return {"primary": primary, "non_inferiority": ni, "vs_tau5": vs_tau5}


# -- page pieces ----------------------------------------------------------------------------------


def _pts(x: float) -> str:
    return f"{100 * x:+.1f}"


def _p(p: float) -> str:
    return f"{p:.3f}" if p >= 0.001 else f"{p:.1e}"


def _rests_on(n: int) -> str:
    return "one seed" if n == 1 else f"{n} seeds"


def _success_table(results: Mapping[str, Any]) -> List[str]:
    cfg = results["config"]
    high, low = _groups(cfg)
    tasks = [*high, *low]
    head = ["sampler", "seeds", *tasks, "high mean", "low mean"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in cfg["samplers"]:
        runs = _runs(results, s)
        if not runs:
            continue

        def cell(values: List[float]) -> str:
            m = f"{100 * np.mean(values):.0f}"
            if len(values) < 2:
                return m
            return f"{m} ({100 * min(values):.0f}-{100 * max(values):.0f})"

        row = [f"`{s}`", str(len(runs))]
        row += [cell([r["per_task"][t]["rate"] for r in runs.values()]) for t in tasks]
        row += [cell([_mean_rate(r, g) for r in runs.values()]) if g else "-" for g in (high, low)]
        lines.append("| " + " | ".join(row) + " |")
    return lines


def _wilson_table(results: Mapping[str, Any]) -> List[str]:
    cfg = results["config"]
    high, low = _groups(cfg)
    tasks = [*high, *low]
    lines = [
        "| sampler | seed | " + " | ".join(tasks) + " | train s | eval s |",
        "|" + "---|" * (len(tasks) + 4),
    ]
    for s in cfg["samplers"]:
        for seed, r in sorted(_runs(results, s).items()):
            cells = []
            for t in tasks:
                k, n = r["per_task"][t]["successes"], r["per_task"][t]["episodes"]
                lo, hi = panda_stats.wilson(k, n)
                cells.append(f"{k}/{n} [{100 * lo:.0f}, {100 * hi:.0f}]")
            lines.append(
                f"| `{s}` | {seed} | " + " | ".join(cells) + f" | {r['train_seconds']:.0f} | "
                f"{r['eval_seconds']:.0f} |"
            )
    return lines


def _endpoint_lines(ep: Mapping[str, Any]) -> List[str]:
    lines = [
        "| endpoint | seeds | per-seed differences (points) | mean (points) | 95% hierarchical "
        "bootstrap | exact sign-flip p | Holm p |",
        "|---|---|---|---|---|---|---|",
    ]
    rows = [
        ("primary", "low-resource mean, cosine warming - random", ep["primary"]),
        (
            "secondary",
            f"high-resource mean, cosine warming - random (non-inferiority, margin "
            f"{100 * NI_MARGIN:.0f} points, one-sided)",
            ep["non_inferiority"],
        ),
        ("secondary", "low-resource mean, cosine warming - tau 5", ep["vs_tau5"]),
    ]
    for kind, label, c in rows:
        if c is None:
            lines.append(f"| {kind}: {label} | - | not run | - | - | - | - |")
            continue
        diffs = ", ".join(f"{100 * d:+.0f}" for d in c["diffs"])
        holm = _p(c["p_holm"]) if "p_holm" in c else "-"
        lines.append(
            f"| {kind}: {label} | {len(c['seeds'])} | {diffs} | {_pts(c['estimate'])} | "
            f"[{_pts(c['ci'][0])}, {_pts(c['ci'][1])}] | {_p(c['p'])} (smallest possible "
            f"{_p(c['min_p'])}) | {holm} |"
        )
    return lines


def _gate_lines(gate: Mapping[str, Any]) -> List[str]:
    from tempsample_rs.experiments.panda import GATE_RANDOM_MAX, GATE_TAU5_MIN

    if gate["passed"] is None:
        return ["The gate needs seed-0 runs of `random` and `tau5`; they were not run."]
    rows = [
        f"- `{t}`: random {100 * v['random']:.0f}%, tau 5 {100 * v['tau5']:.0f}% -> "
        + ("passes" if v["passes"] else "fails")
        for t, v in gate["tasks"].items()
    ]
    verdict = (
        "**The gate holds**: the suite can show a sampling effect on the low-resource tasks."
        if gate["passed"]
        else "**The gate fails**: on no low-resource task does random stay at or below "
        f"{100 * GATE_RANDOM_MAX:.0f}% while tau 5 reaches {100 * GATE_TAU5_MIN:.0f}%, so the "
        "comparison below is not testable with this suite at this setting."
    )
    return [
        f"Gate (seed {gate['seed']}, one run each of `random` and `tau5`, final evaluation): "
        f"valid if on at least one low-resource task random <= {100 * GATE_RANDOM_MAX:.0f}% and "
        f"tau 5 >= {100 * GATE_TAU5_MIN:.0f}%.",
        "",
        *rows,
        "",
        verdict,
    ]


def calibration_table(cal: Mapping[str, Any]) -> str:
    """The calibration search: one row per tried (steps, demos) setting."""
    lines = [
        "| steps | low-resource demos | per low-resource task: random / tau 5 (%) | gate | "
        "high-resource tasks: random / tau 5 (%) | run wall time, random / tau 5 (min) |"
    ]
    lines.append("|---|---|---|---|---|---|")
    for t in cal["tried"]:
        g = t["gate"]

        def cells(group: Mapping[str, Any]) -> str:
            return "; ".join(
                f"{task} {100 * v['random']:.0f} / {100 * v['tau5']:.0f}"
                for task, v in group.items()
            )

        verdict = {True: "holds", False: "fails", None: "-"}[g["passed"]]
        wall = g.get("run_seconds", {})
        walls = " / ".join(f"{wall[s] / 60:.0f}" for s in ("random", "tau5") if s in wall)
        lines.append(
            f"| {t['steps']} | {t['demos_low']} | {cells(g['tasks'])} | {verdict} | "
            f"{cells(g.get('high_tasks', {}))} | {walls or '-'} |"
        )
    return "\n".join(lines)


def _calibration_lines(cal: Optional[Mapping[str, Any]], cfg: Mapping[str, Any]) -> List[str]:
    if cal is None:
        return [
            "No calibration search was recorded for this setup (`--calibrate` was not run); the "
            "gate above is checked on this page's own runs."
        ]
    chosen = cal["chosen"]
    out = [
        f"Calibration search (`--calibrate`, seed {cal['seed']}; the run wall times are those of "
        "the invocation that trained them, on 2 worker processes of the shared machine), "
        "settings tried in order until the gate held:",
        "",
        calibration_table(cal),
        "",
    ]
    if chosen:
        same = chosen["demos_low"] == cfg["demos_low"] and chosen["steps"] == cfg["steps"]
        out.append(
            f"Chosen: {chosen['demos_low']} low-resource demos, {chosen['steps']} steps"
            + ("; this page uses it." if same else "; **this page uses another setting**.")
        )
    else:
        from tempsample_rs.experiments.panda import CALIBRATE_DEMOS, CALIBRATE_STEPS

        grid = cal.get("grid", {})
        tried = {(t["steps"], t["demos_low"]) for t in cal["tried"]}
        untried = [
            f"{n} demos / {s} steps"
            for s in CALIBRATE_STEPS
            for n in CALIBRATE_DEMOS
            if (s, n) not in tried
        ]
        out.append(
            "No tried setting passed the gate"
            + (
                f" (searched: demos {grid.get('demos_low')} x steps {grid.get('steps')}). Not "
                f"tried from the default search range: {', '.join(untried)}."
                if untried
                else "."
            )
        )
    return out


def _environment(results: Mapping[str, Any]) -> str:
    from tempsample_rs.experiments.panda import _environment as env

    return env()


def _cost_line(results: Mapping[str, Any], wall_seconds: float) -> str:
    from tempsample_rs.experiments.panda import _first_wall

    return (
        f"Wall time: {wall_seconds / 60:.1f} min ({len(results['runs'])} runs, "
        f"{results['cached']} reused from the cache{_first_wall(results)}; "
        f"{results.get('demos_recorded', 0)} demos recorded by this invocation). "
        f"Machine: {_environment(results)}."
    )


def _setup_lines(results: Mapping[str, Any]) -> List[str]:
    from tempsample_rs.experiments.panda import SAMPLERS, _low_share

    cfg = results["config"]
    high, low = _groups(cfg)
    per_seed = results.get("data_per_seed") or {"0": results["data"]}
    lines = [
        "| task | group | training demos per seed | frames per seed |",
        "|---|---|---|---|",
    ]
    for t in [*high, *low]:
        frames = [d[t]["frames"] for d in per_seed.values() if t in d]
        demos = {d[t]["demos"] for d in per_seed.values() if t in d}
        rng = f"{min(frames)}" if min(frames) == max(frames) else f"{min(frames)}-{max(frames)}"
        lines.append(
            f"| {t} | {'low' if t in low else 'high'} | {'/'.join(map(str, sorted(demos)))} | "
            f"{rng} |"
        )
    lr = f"AdamW lr {cfg['lr']:g}, " + (
        "constant after a 100-step warm-up"
        if cfg["lr_schedule"] == "constant"
        else "100-step warm-up, then cosine to 10%"
    )
    disjoint = (
        "each training seed has its own disjoint slice of the low-resource demos (seed s: demos "
        f"{cfg['demos_low']}s .. {cfg['demos_low']}(s+1)-1 of the recorded pool)"
        if cfg["disjoint_low"]
        else "every seed trains on the same demos"
    )
    lines += [
        "",
        f"Training: one BC policy per (sampler, seed): MLP {cfg['layers']} x {cfg['hidden']} on "
        f"the last {cfg['obs_horizon']} observations (+ relative features) and a task one-hot -> "
        f"{cfg['chunk']} actions, L1 loss; {lr}; {cfg['steps']} steps x batch "
        f"{cfg['batch_size']} for every sampler. A seed sets the initialisation, the sample "
        f"stream and the demos: {disjoint}. Evaluation: {cfg['episodes']} episodes per task at "
        f"the end and {cfg['curve_episodes']} at "
        + ", ".join(f"{100 * p:.0f}%" for p in cfg["curve_points"])
        + f" of training, on the same initial states for every policy (episode k from seed "
        f"{cfg['eval_seed']} + k). Held-out BC loss: {cfg['val_demos']} demos per task recorded "
        f"from seed {cfg['val_seed']} (never trained on), every {cfg['val_every']} steps.",
        "",
        "Samplers (share of all training samples that go to the low-resource tasks, over seed "
        f"{cfg['seeds'][0]}'s store):",
        "",
    ]
    for s in cfg["samplers"]:
        if not _runs(results, s):
            continue
        share = _low_share(results, s)
        lines.append(f"- `{s}`: {SAMPLERS[s]}; low-resource share {100 * share:.1f}%")
    return lines


def _protocol_line(results: Mapping[str, Any]) -> str:
    cfg = results["config"]
    from tempsample_rs.experiments.panda import PAIRED_SAMPLERS, PandaConfig

    full = PandaConfig()
    n_paired = min(
        (len(_runs(results, s)) for s in PAIRED_SAMPLERS if _runs(results, s)), default=0
    )
    others = [s for s in cfg["samplers"] if s not in PAIRED_SAMPLERS and _runs(results, s)]
    n_other = min((len(_runs(results, s)) for s in others), default=0)
    reduced = []
    if n_paired < len(full.seeds):
        reduced.append(
            f"random / tau 5 / cosine warming rest on {_rests_on(n_paired)} (full protocol: "
            f"{len(full.seeds)})"
        )
    if others and n_other < len(full.seeds):
        reduced.append(
            f"{', '.join(others)} rest on {_rests_on(n_other)} (full protocol: {len(full.seeds)})"
        )
    missing = [s for s in full.samplers if s not in cfg["samplers"] or not _runs(results, s)]
    if missing:
        reduced.append(f"not run: {', '.join(f'`{s}`' for s in missing)}")
    if cfg["episodes"] < full.episodes:
        reduced.append(f"{cfg['episodes']} final episodes per task (full: {full.episodes})")
    if cfg["curve_episodes"] < full.curve_episodes or len(cfg["curve_points"]) < len(
        full.curve_points
    ):
        reduced.append(
            f"{cfg['curve_episodes']} curve episodes at {len(cfg['curve_points'])} points "
            f"(full: {full.curve_episodes} at {len(full.curve_points)})"
        )
    if not reduced:
        return (
            "Protocol: the full one (>= 6 seeds for random / tau 5 / cosine warming, 40 final "
            "and 10 curve episodes per task)."
        )
    return "**Reduced protocol** (compute): " + "; ".join(reduced) + "."


def _reading(
    results: Mapping[str, Any], ep: Mapping[str, Any], gate: Mapping[str, Any]
) -> List[str]:
    out: List[str] = []
    if gate["passed"] is False:
        out.append(
            "- The calibration gate fails at this setting: the low-resource tasks cannot show a "
            "sampling effect, so the endpoints below are not testable with this suite."
        )
    pr = ep["primary"]
    if pr is None:
        out.append("- Primary endpoint: not run (needs `random` and `cosine_warm`).")
    else:
        n = len(pr["seeds"])
        lo, hi = pr["ci"]
        sep = lo > 0 or hi < 0
        sig = pr["p"] < 0.05
        text = (
            f"- Primary (rests on {_rests_on(n)}): cosine warming minus random on the "
            f"low-resource mean is {_pts(pr['estimate'])} points, 95% hierarchical bootstrap "
            f"[{_pts(lo)}, {_pts(hi)}], exact sign-flip p = {_p(pr['p'])}. "
        )
        if pr["min_p"] >= 0.05:
            text += (
                f"With {n} seeds the sign-flip test cannot go below p = {_p(pr['min_p'])}, so "
                "no difference can be declared significant at 5% with it; "
            )
        if sep and sig:
            text += "the difference is separated from zero by both the interval and the test."
        elif sep:
            text += "the interval excludes zero but the test does not reject; not conclusive."
        else:
            text += "the interval includes zero: not separated from random."
        out.append(text)
    ni = ep["non_inferiority"]
    if ni is not None:
        ok = ni["ci"][0] > -NI_MARGIN and ni.get("p_holm", ni["p"]) < 0.05
        out.append(
            f"- High-resource non-inferiority (margin {100 * NI_MARGIN:.0f} points, rests on "
            f"{_rests_on(len(ni['seeds']))}): difference {_pts(ni['estimate'])} points, interval "
            f"[{_pts(ni['ci'][0])}, {_pts(ni['ci'][1])}], Holm p = {_p(ni['p_holm'])}: "
            + ("non-inferior." if ok else "non-inferiority not shown.")
        )
    vt = ep["vs_tau5"]
    if vt is not None:
        out.append(
            f"- Cosine warming minus tau 5, low-resource mean (rests on "
            f"{_rests_on(len(vt['seeds']))}): {_pts(vt['estimate'])} points, interval "
            f"[{_pts(vt['ci'][0])}, {_pts(vt['ci'][1])}], Holm p = {_p(vt['p_holm'])}."
        )
    cfg = results["config"]
    out += _curve_reading(results) + _loss_reading(results)
    others = [s for s in cfg["samplers"] if s not in ("random", "tau5", "cosine_warm")]
    for s in others:
        runs = _runs(results, s)
        if runs and len(runs) == 1:
            out.append(f"- `{s}` rests on one seed: its row is an observation, not a comparison.")
    return out


_ABLATIONS = (
    (
        "panda-schedules",
        "the paper's schedule table (cosine / linear / exponential x warming / decay)",
        "tempsample experiment panda --samplers cosine_warm,cosine_decay,linear_warm,"
        "linear_decay,exp_warm,exp_decay --page-name panda-schedules",
    ),
    (
        "panda-imbalance",
        "the imbalance ratio (200 / 100 / 50 high-resource demos)",
        "tempsample experiment panda --imbalance 200,100,50 --samplers random,tau5,cosine_warm",
    ),
)


def _ablation_lines(out: Path) -> List[str]:
    lines = []
    for name, what, command in _ABLATIONS:
        if (out / f"{name}.md").exists():
            lines.append(f"- {what}: [{name}.md]({name}.md)")
        else:
            lines.append(f"- {what}: **not run** on this suite (compute); command: `{command}`")
    return lines


def _curve_reading(results: Mapping[str, Any]) -> List[str]:
    """Best mean success over samplers per task at each curve point and at the end."""
    cfg = results["config"]
    points = [f"{100 * p:.0f}%" for p in cfg["curve_points"]] + ["end"]
    best: Dict[str, List[float]] = {}
    for s in cfg["samplers"]:
        runs = [r for r in _runs(results, s).values() if r["curve"]["per_task"]]
        if not runs or len(runs[0]["curve"]["per_task"]) != len(cfg["curve_points"]):
            continue
        for t in cfg["tasks"]:
            ys = np.mean(
                [[c[t]["rate"] for c in r["curve"]["per_task"]] + [r["per_task"][t]["rate"]]
                 for r in runs],
                axis=0,
            )  # fmt: skip
            best[t] = list(np.maximum(best.get(t, ys), ys))
    if not best:
        return []
    cells = "; ".join(f"{t} " + " / ".join(f"{100 * v:.0f}" for v in best[t]) for t in cfg["tasks"])
    return [
        f"- Best success of any sampler (%, mean over its seeds) at {' / '.join(points)} of "
        f"training: {cells}."
    ]


def _loss_reading(results: Mapping[str, Any]) -> List[str]:
    """Held-out loss at the end per group, and where a sampler's loss rose from its minimum."""
    high, low = _groups(results["config"])
    parts, rises = [], []
    for s in results["config"]["samplers"]:
        runs = [r for r in _runs(results, s).values() if r["val_loss"]["steps"]]
        if not runs:
            continue
        steps = runs[0]["val_loss"]["steps"]
        curves = {
            g: np.mean([[r["val_loss"]["tasks"][t] for t in tasks] for r in runs], axis=(0, 1))
            for g, tasks in (("high", high), ("low", low))
            if tasks
        }
        parts.append(
            f"`{s}` " + " / ".join(f"{curves[g][-1]:.4f}" for g in ("high", "low") if g in curves)
        )
        for g, c in curves.items():
            i = int(np.argmin(c))
            if i < len(c) - 1 and c[-1] > c[i] * 1.02:
                rises.append(
                    f"`{s}` {g}-resource: lowest at step {steps[i]}, "
                    f"{100 * (c[-1] / c[i] - 1):.0f}% higher at the end"
                )
    if not parts:
        return []
    out = [
        "- Held-out BC loss at the end, high / low-resource mean (lower is better): "
        + ", ".join(parts)
        + "."
    ]
    out.append(
        "- Rising held-out loss (over-fitting or forgetting, > 2% above its minimum): "
        + ("; ".join(rises) if rises else "none: every sampler's group losses end at their lowest")
        + "."
    )
    return out


# -- plots ----------------------------------------------------------------------------------------


def _plot_curves(results: Mapping[str, Any], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = results["config"]
    high, low = _groups(cfg)
    tasks = [*high, *low]
    fig, axes = plt.subplots(2, len(tasks), figsize=(3.6 * len(tasks), 6.4), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for i, s in enumerate(cfg["samplers"]):
        runs = list(_runs(results, s).values())
        if not runs:
            continue
        for j, t in enumerate(tasks):
            # success: curve points (first curve_episodes) and the final evaluation
            xs = [p * 100 for p in cfg["curve_points"]] + [100.0]
            ys = []
            for r in runs:
                curve = [c[t]["rate"] for c in r["curve"]["per_task"]]
                if len(curve) != len(cfg["curve_points"]):
                    break
                ys.append(curve + [r["per_task"][t]["rate"]])
            if ys:
                ax = axes[0][j]
                ax.plot(xs, 100 * np.mean(ys, axis=0), "o-", color=cmap(i), label=s, lw=1.4)
            # held-out loss
            steps = runs[0]["val_loss"]["steps"]
            losses = [r["val_loss"]["tasks"][t] for r in runs if r["val_loss"]["steps"] == steps]
            if steps and losses:
                axes[1][j].plot(steps, np.mean(losses, axis=0), color=cmap(i), label=s, lw=1.2)
    for j, t in enumerate(tasks):
        group = "low" if t in low else "high"
        axes[0][j].set_title(f"{t} ({group})", fontsize=10)
        axes[0][j].set_ylim(-3, 103)
        axes[0][j].set_xlabel("% of training")
        axes[1][j].set_xlabel("step")
        axes[1][j].set_yscale("log")
    axes[0][0].set_ylabel("success (%), mean over seeds")
    axes[1][0].set_ylabel("held-out BC loss (L1), mean over seeds")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# -- pages ----------------------------------------------------------------------------------------


def write_page(
    results: Mapping[str, Any],
    out_dir: os.PathLike | str,
    command: str,
    wall_seconds: float,
    name: str = "panda",
    calibration: Optional[Mapping[str, Any]] = None,
    title: str = "Temperature sampling on the Panda placing suite",
    note: Optional[str] = None,
) -> str:
    """Write ``<out_dir>/<name>.md`` and ``<name>-curves.png``; returns the page path."""
    from tempsample_rs.experiments.panda import gate_check

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png = out / f"{name}-curves.png"
    _plot_curves(results, str(png))
    cfg = results["config"]
    gate = gate_check(results)
    ep = endpoints(results)
    lines = [f"# {title}", ""]
    if note:
        lines += [note, ""]
    lines += [
        "Generated by:",
        "",
        "```",
        command,
        "```",
        "",
        _cost_line(results, wall_seconds),
        "",
        _protocol_line(results),
        "",
        "## Reading",
        "",
        *_reading(results, ep, gate),
        "",
        "## Calibration",
        "",
        *_gate_lines(gate),
        "",
        *_calibration_lines(calibration, cfg),
        "",
        "## Setup",
        "",
        *_setup_lines(results),
        "",
        "## Success per task",
        "",
        "Final evaluation, % (mean over seeds; min-max over seeds in brackets); group means weight "
        "each task equally.",
        "",
        *_success_table(results),
        "",
        "## Paired endpoints (the training seed is the unit)",
        "",
        "Per seed: group mean of cosine warming minus that of the other sampler on the same seed "
        "(same initialisation, sample stream and demos). Interval: percentile, "
        f"{_BOOTSTRAP} replicates resampling the seeds, then each seed's episodes per task. "
        "p: exact sign-flip test over all sign patterns of the per-seed differences (two-sided; "
        "non-inferiority one-sided against -margin). Holm: over the two secondary endpoints.",
        "",
        *_endpoint_lines(ep),
        "",
        "## Curves",
        "",
        f"Success per task over training (the curve points on the first {cfg['curve_episodes']} "
        "initial states, the last point the final evaluation) and held-out BC loss per task:",
        "",
        f"![success and held-out loss per task]({png.name})",
        "",
        "## Ablations",
        "",
        *_ablation_lines(out),
        "",
        "## Per seed and task (Wilson 95% intervals)",
        "",
        "Successes / episodes [Wilson 95%]; these intervals cover the episodes of one seed only.",
        "",
        *_wilson_table(results),
        "",
    ]
    page = out / f"{name}.md"
    page.write_text("\n".join(lines))
    return str(page)


def write_calibration_page(
    cal: Mapping[str, Any],
    out_dir: os.PathLike | str,
    command: str,
    wall_seconds: float,
    name: str = "panda-calibration",
) -> str:
    """The calibration search on its own page."""
    from tempsample_rs.experiments.panda import _environment as env

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Calibration of the Panda placing suite",
        "",
        "Generated by:",
        "",
        "```",
        command,
        "```",
        "",
        f"Wall time: {wall_seconds / 60:.1f} min. Machine: {env()}.",
        "",
        *_calibration_lines(cal, cal["chosen"] or {"demos_low": None, "steps": None}),
        "",
        "Each row rests on one seed of each sampler.",
        "",
    ]
    page = out / f"{name}.md"
    page.write_text("\n".join(lines))
    return str(page)


def write_imbalance_page(
    by_count: Mapping[int, Mapping[str, Any]],
    out_dir: os.PathLike | str,
    command: str,
    wall_seconds: float,
    name: str = "panda-imbalance",
) -> str:
    """The imbalance ablation: the same samplers at several high-resource demo counts."""
    from tempsample_rs.experiments.panda import _environment as env

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    first = next(iter(by_count.values()))
    cfg = first["config"]
    high, low = _groups(cfg)
    lines = [
        "# Imbalance ablation on the Panda placing suite",
        "",
        "Generated by:",
        "",
        "```",
        command,
        "```",
        "",
        f"Wall time: {wall_seconds / 60:.1f} min. Machine: {env()}.",
        "",
        f"High-resource demos per task varied against {cfg['demos_low']} low-resource demos "
        "per task and seed; everything else as on `panda.md`.",
        "",
        "| high-resource demos | sampler | seeds | high mean | low mean | low: cosine warming - "
        "random (points, 95% bootstrap, sign-flip p) |",
        "|---|---|---|---|---|---|",
    ]
    for n, res in by_count.items():
        ep = endpoints(res)
        pr = ep["primary"]
        for s in res["config"]["samplers"]:
            runs = _runs(res, s)
            if not runs:
                continue
            hm = np.mean([_mean_rate(r, high) for r in runs.values()])
            lm = np.mean([_mean_rate(r, low) for r in runs.values()])
            diff = (
                f"{_pts(pr['estimate'])} [{_pts(pr['ci'][0])}, {_pts(pr['ci'][1])}], p "
                f"{_p(pr['p'])}"
                if pr is not None and s == "cosine_warm"
                else ""
            )
            lines.append(
                f"| {n} | `{s}` | {len(runs)} | {100 * hm:.0f} | {100 * lm:.0f} | {diff} |"
            )
    lines.append("")
    page = out / f"{name}.md"
    page.write_text("\n".join(lines))
    return str(page)
