"""A small behaviour-cloning loop with resumable, distributed, temperature-sampled data.

Single process:
    python examples/train_bc.py --out runs/bc --steps 300
Two ranks on CPU (gloo), killable and resumable at any point:
    torchrun --nproc_per_node=2 examples/train_bc.py --out runs/bc --steps 300
Re-running the same command resumes from the last checkpoint (model, optimiser and data state
together), on any number of ranks that divides the global batch.

Without ``--store`` a synthetic imbalanced store is built in ``OUT/store`` (rank 0 writes it).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import tempsample_rs as ts
import torch
import torch.distributed as dist
from tempsample_rs.torch import TemperatureSampledDataset

OBS, ACT, HORIZON = 10, 4, 8


def synthetic_store(path: Path) -> ts.Store:
    """Three skills with a fixed linear obs -> action map each; one dominates the data.
    Observations drift smoothly, so the next actions are predictable from the current state."""
    if (path / "manifest.json").exists():
        return ts.Store.open(path)
    rng = np.random.default_rng(0)
    maps = rng.normal(size=(3, OBS, ACT)).astype(np.float32)
    features = {
        "observation.state": {"dtype": "float32", "shape": [OBS]},
        "action": {"dtype": "float32", "shape": [ACT]},
    }
    with ts.StoreWriter(path, features=features) as w:
        for task, demos in [("pick_place", 300), ("open_drawer", 12), ("press_button", 12)]:
            k = ["pick_place", "open_drawer", "press_button"].index(task)
            for _ in range(demos):
                t = int(rng.integers(40, 80))
                drift = rng.normal(scale=0.1, size=(t, OBS)).cumsum(axis=0)
                obs = (rng.normal(size=OBS) + drift).astype(np.float32)
                w.add_episode(task, {"observation.state": obs, "action": obs @ maps[k]})
    return ts.Store.open(path)


class Policy(torch.nn.Module):
    def __init__(self, num_tasks: int):
        super().__init__()
        self.num_tasks = num_tasks
        self.net = torch.nn.Sequential(
            torch.nn.Linear(2 * OBS + num_tasks, 128),
            torch.nn.ReLU(),
            torch.nn.Linear(128, HORIZON * ACT),
        )

    def forward(self, obs_history, task_index):
        task = torch.nn.functional.one_hot(task_index, self.num_tasks).float()
        x = torch.cat([obs_history.flatten(1), task], dim=1)
        return self.net(x).view(-1, HORIZON, ACT)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", help="a tempsample store (default: synthetic, in OUT/store)")
    parser.add_argument("--out", default="runs/bc", help="checkpoints and store go here")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--global-batch", type=int, default=64)
    parser.add_argument("--schedule", default="cosine:1:5")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--checkpoint-every", type=int, default=50)
    parser.add_argument(
        "--stop-after", type=int, help="exit after this many steps (simulates a preemption)"
    )
    args = parser.parse_args()

    distributed = "WORLD_SIZE" in os.environ
    if distributed:
        dist.init_process_group("gloo")
    rank = dist.get_rank() if distributed else 0
    world = dist.get_world_size() if distributed else 1
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.store:
        store = ts.Store.open(args.store)
    else:
        if rank == 0:
            synthetic_store(out / "store")
        if distributed:
            dist.barrier()
        store = ts.Store.open(out / "store")

    if args.global_batch % world:
        raise SystemExit(f"--global-batch {args.global_batch} must be divisible by {world} ranks")
    ds = TemperatureSampledDataset(
        store,
        args.schedule,
        batch_size=args.global_batch // world,
        total_steps=args.steps,
        seed=0,
        deltas={"observation.state": [-1, 0], "action": list(range(HORIZON))},
    )
    torch.manual_seed(0)
    model = Policy(store.num_tasks)
    if distributed:
        model = torch.nn.parallel.DistributedDataParallel(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    ckpt_path = out / "checkpoint.pt"
    if ckpt_path.exists():
        ckpt = torch.load(ckpt_path, weights_only=False)
        (model.module if distributed else model).load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        ds.load_state_dict(ckpt["data"])  # elastic: any world size with the same global batch
        if rank == 0:
            print(f"resumed at step {ckpt['data']['step']} (saved with {ckpt['world']} ranks)")

    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=args.workers)
    t0 = time.perf_counter()
    for batch in loader:
        step = int(batch["step"])
        pred = model(batch["observation.state"], batch["task_index"])
        valid = (~batch["action_is_pad"]).unsqueeze(-1).float()
        loss = ((pred - batch["action"]) ** 2 * valid).sum() / valid.sum().clamp(min=1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        done = step + 1
        if rank == 0 and (done % args.checkpoint_every == 0 or done == args.steps):
            tasks = np.bincount(batch["task_index"].numpy(), minlength=store.num_tasks)
            print(f"step {done:5d}  loss {loss.item():.4f}  tasks in batch {tasks.tolist()}")
            state = {
                "model": (model.module if distributed else model).state_dict(),
                "optimizer": opt.state_dict(),
                "data": ds.state_dict(step=done),
                "world": world,
            }
            tmp = ckpt_path.with_suffix(".tmp")
            torch.save(state, tmp)
            os.replace(tmp, ckpt_path)  # atomic: a kill never leaves half a checkpoint
        if args.stop_after is not None and done >= args.stop_after:
            break
    if rank == 0:
        print(f"finished {args.steps} steps in {time.perf_counter() - t0:.1f} s")
    if distributed:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
