"""``tempsample remix``: learn ReMix task weights and write them as a JSON weights file.

``tempsample remix parity --out weights.json`` trains the sparse-parity reference model (base
mixture, best validation checkpoint), runs the DRO proxy, and writes the averaged weights, which
``TaskMixture.weights(load_remix_weights("weights.json"))`` consumes. Other settings register
themselves: if ``tempsample_rs.experiments.<name>`` defines ``add_remix_parser(subparsers)``, it is
called with this command's sub-subparsers (the Panda experiment plugs in this way).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict
from typing import Any

from tempsample_rs.commands import optional_modules

__all__ = ["add_parser", "run_parity"]

_PLUGGABLE = ["panda"]


def add_parser(subparsers: Any) -> None:
    from tempsample_rs.commands.experiment import add_parity_config_args

    p = subparsers.add_parser(
        "remix",
        help="learn ReMix task weights (reference model + group DRO) into a JSON file",
        description=__doc__.split("\n\n")[0],
    )
    sub = p.add_subparsers(dest="setting", metavar="SETTING")
    q = sub.add_parser(
        "parity",
        help="ReMix weights for the sparse-parity setting",
        description="Train the reference (proportional mixture, best validation loss), run the "
        "DRO proxy against it, and write the averaged task weights.",
    )
    q.add_argument("--out", required=True, help="weights JSON to write")
    q.add_argument("--seed", type=int, default=0, help="problem, init and sample-stream seed")
    add_parity_config_args(q)
    q.set_defaults(func=run_parity)
    for module in optional_modules("tempsample_rs.experiments", _PLUGGABLE):
        if hasattr(module, "add_remix_parser"):
            module.add_remix_parser(sub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_parity(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from tempsample_rs.commands.experiment import config_from_args
    from tempsample_rs.experiments import parity, remix

    t0 = time.perf_counter()
    torch.set_num_threads(max(1, args.threads))
    config = config_from_args(args)
    problem = parity.ParityProblem(config, args.seed)
    ref_result, best = parity.train_run(problem, "random", args.seed, keep_best_validation=True)
    assert best is not None
    reference = best.restore(parity.make_model(config, problem.num_inputs, args.seed))
    dro = parity.run_remix_weights(problem, reference, args.seed)
    wall = time.perf_counter() - t0
    remix.save_remix_weights(
        args.out,
        dro.average_alpha,
        problem.task_names,
        config={"experiment": "parity", "seed": args.seed, **asdict(config)},
        extra={
            "final_alpha": dro.final_alpha.tolist(),
            "base_alpha": (problem.sizes / problem.sizes.sum()).tolist(),
            "reference_best_step": best.best_step,
            "reference_best_val_loss": best.best_loss,
            "alpha_history": {"steps": dro.history_steps, "alpha": dro.history_alpha.tolist()},
            "wall_s": wall,
        },
    )
    w = remix.load_remix_weights(args.out)
    print(
        f"wrote {args.out}: weights {np.round(w, 4).tolist()} (reference best at step "
        f"{best.best_step}, final reference accuracy {ref_result.test_acc[-1].mean():.3f}; "
        f"{wall:.1f} s)",
        file=sys.stderr,
    )
    return 0
