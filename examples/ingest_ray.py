"""Ingest LeRobot or RLDS datasets with Ray: one Ray task per unit, then one assemble.

The same part-per-unit ingest as ``tempsample ingest ... --workers N``, spread over a Ray
cluster: the driver plans the units (runs of TFRecord or LeRobot data files), each unit is a
Ray task that writes one part store under ``--parts-dir``, and the driver assembles the parts
into ``--out`` with shards hard-linked. ``--parts-dir`` and ``--out`` must be shared storage
that every node and the driver see (NFS, Lustre, a mounted bucket...), ideally one filesystem
so that assemble links instead of copying. The result is the store a single process writes.

    pip install 'tempsample_rs[distributed]'      # ray
    # on one machine (a local Ray instance):
    python examples/ingest_ray.py rlds /data/bridge/0.1.0 --out stores/bridge --num-cpus 8
    # on a cluster (ray start --head on the head node, ray start --address=... on the others):
    python examples/ingest_ray.py rlds /shared/openx/droid/1.0.0 --out /shared/stores/droid \\
        --address auto
    python examples/ingest_ray.py lerobot koch=/shared/koch aloha=/shared/aloha \\
        --out /shared/stores/mix --unit-mib 256

Sources are the same ``[NAME=]DIR`` arguments as ``tempsample ingest``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

from tempsample_rs.assemble import assemble_stores
from tempsample_rs.extras import require
from tempsample_rs.ingest import parts as P

ray = require("ray", "examples/ingest_ray.py")


@ray.remote
def ingest_unit_task(reader: Any, unit: P.Unit, part: str, options: Dict[str, Any]) -> Any:
    """One unit into one part store (runs on any node)."""
    return P.ingest_unit(reader, unit, part, **options)


def open_readers(fmt: str, sources: List[str]) -> List[Any]:
    if fmt == "rlds":
        from tempsample_rs.ingest.rlds import RLDSReader as Reader
    else:
        from tempsample_rs.ingest.lerobot import LeRobotReader as Reader
    readers = []
    for spec in sources:
        name, sep, path = spec.partition("=")
        readers.append(Reader(path, name) if sep and "/" not in name else Reader(spec))
    return readers


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("format", choices=["rlds", "lerobot"])
    p.add_argument("sources", nargs="+", metavar="[NAME=]DIR")
    p.add_argument("--out", required=True, help="store directory to create (shared storage)")
    p.add_argument("--parts-dir", default=None, help="where parts go (default: <out>.parts)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: local Ray)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of a local Ray instance")
    p.add_argument("--unit-mib", type=float, default=64, help="least source MiB per unit")
    p.add_argument("--features", default=None, help="'all', 'common' or a comma list")
    p.add_argument("--overwrite", action="store_true", help="replace a store at --out")
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    if args.address:
        ray.init(address=args.address)
    else:
        ray.init(num_cpus=args.num_cpus, include_dashboard=False)
    readers = open_readers(args.format, args.sources)
    features: Any = args.features
    if features not in (None, "all", "common"):
        features = [f.strip() for f in features.split(",") if f.strip()]
    schema = P.resolve_schema(readers, features)
    units = P.plan_units(readers, max(1, int(args.unit_mib * 2**20)))
    out = Path(args.out)
    parts_dir = Path(args.parts_dir) if args.parts_dir else P.default_parts_dir(out)
    if parts_dir.exists():
        shutil.rmtree(parts_dir)
    parts_dir.mkdir(parents=True)
    why = P.dropped_reasons(readers, schema, features)
    # Each reader is put into the object store once, not once per unit.
    refs = [ray.put(r) for r in readers]
    paths = [str(parts_dir / f"part-{k:06d}") for k in range(len(units))]
    futures = [
        ingest_unit_task.remote(
            refs[u.source],
            u,
            paths[k],
            {"features": list(schema), "namespace": True, "dropped_why": why[u.source]},
        )
        for k, u in enumerate(units)
    ]
    results = ray.get(futures)
    t_parts = time.perf_counter() - t0
    parts = [path for path, r in zip(paths, results) if r is not None]
    report = assemble_stores(parts, out, overwrite=args.overwrite, progress=False)
    shutil.rmtree(parts_dir)
    frames = sum(r["frames"] for r in results if r is not None)
    print(
        f"{len(units)} units on Ray ({ray.cluster_resources().get('CPU', 0):.0f} CPUs): "
        f"{frames:,} frames in {t_parts:.1f} s, assembled in "
        f"{time.perf_counter() - t0 - t_parts:.2f} s"
    )
    print(report.summary())
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
