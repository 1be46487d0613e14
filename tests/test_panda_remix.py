"""ReMix for the Panda BC experiment (tempsample_rs.experiments.panda_remix), at tiny scale."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import tempsample_rs as ts  # noqa: E402
from conftest import build_store  # noqa: E402
from tempsample_rs.cli import main  # noqa: E402
from tempsample_rs.experiments import panda_remix, remix  # noqa: E402
from tempsample_rs.policy import PolicyConfig, train_policy  # noqa: E402

TINY = dict(hidden=16, layers=1, batch_size=8, steps=12, chunk=4, execute=2, warmup_steps=2)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_split_keeps_every_task_in_training(tmp_path):
    store = build_store(tmp_path / "store", demos=(("pick", 12), ("drawer", 3), ("one", 1)))
    train, val = panda_remix.split_episodes(store, 0.25, seed=0)
    assert np.intersect1d(train, val).size == 0
    assert len(train) + len(val) == store.num_episodes
    per_task_val = np.bincount(store.episode_tasks[val], minlength=store.num_tasks)
    per_task_train = np.bincount(store.episode_tasks[train], minlength=store.num_tasks)
    names = store.task_names
    assert per_task_val[names.index("pick")] == 3 and per_task_val[names.index("drawer")] == 1
    assert per_task_val[names.index("one")] == 0 and np.all(per_task_train >= 1)
    again, _ = panda_remix.split_episodes(store, 0.25, seed=0)
    np.testing.assert_array_equal(train, again)


def test_proxy_loss_is_masked_binned_nll(tmp_path):
    store = build_store(tmp_path / "store")
    config = PolicyConfig(**TINY)
    stats = panda_remix.normalization_stats(store)
    norm = panda_remix.proxy_normalizer(store, stats)
    train, _ = panda_remix.split_episodes(store, 0.2, 0)
    stream = panda_remix.EpisodeStream(store, train, norm, config, config.steps, seed=0)
    batch, tasks = stream.batch(0)
    np.testing.assert_array_equal(batch["task_index"].numpy(), tasks)
    # Actions are min-max normalised to [-1, 1] from store.stats.
    a = store.stats["features"]["action"]
    assert float(batch["action"].min()) >= -1 - 1e-6 and float(batch["action"].max()) <= 1 + 1e-6
    assert np.asarray(a["min"]).shape == (2,)
    model = panda_remix.BinnedBCPolicy(3, 2, store.num_tasks, config, stats, num_bins=5)
    logits = model(batch["observation.state"], batch["task_index"])
    assert logits.shape == (8, 4, 2, 5)
    got = panda_remix.per_sample_nll(model, batch)
    # numpy reference: NLL per (sample, step, dim), summed over dims, mean over unpadded steps.
    lp = torch.log_softmax(logits, -1).detach().numpy()
    bins = remix.discretize_actions(batch["action"].numpy(), 5)
    nll = -np.take_along_axis(lp, bins[..., None], -1)[..., 0].sum(-1)
    valid = ~batch["action_is_pad"].numpy()
    want = (nll * valid).sum(1) / np.maximum(valid.sum(1), 1)
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-5)


def test_cli_remix_panda_on_a_store_writes_weights_that_train(tmp_path):
    store = build_store(tmp_path / "store")
    out = tmp_path / "w.json"
    rc = main(["remix", "panda", "--store", str(store.path), "--out", str(out), "--no-relative",
               "--remix-steps", "12", "--batch-size", "8", "--hidden", "16", "--layers", "1",
               "--chunk", "4", "--obs-horizon", "2", "--remix-bins", "8",
               "--remix-eval-every", "4", "--remix-val-fraction", "0.2", "--quiet"])  # fmt: skip
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == remix.WEIGHTS_FORMAT and doc["config"]["experiment"] == "panda"
    assert [t["name"] for t in doc["tasks"]] == store.task_names
    assert doc["reference_best_step"] in doc["reference_val_curve"]["steps"]
    assert doc["reference_val_curve"]["steps"] == [4, 8, 12]
    assert len(doc["alpha_history"]["alpha"]) == 4  # step 0 and every 4 steps
    assert sum(doc["base_alpha"]) == pytest.approx(1.0)
    w = remix.load_remix_weights(out, store.task_names)
    assert w.sum() == pytest.approx(1.0) and np.all(w > 0)
    result = train_policy(store, ts.TaskMixture.weights(w), PolicyConfig(**TINY), progress=False)
    assert result.step == TINY["steps"] and np.isfinite(result.losses[-1])
