"""Image decode throughput: ``Store.gather`` of image features vs Pillow, simplejpeg, OpenCV.

Run (about a minute with the defaults)::

    PYTHONPATH=python python benchmarks/bench_images.py [--sizes 96x96,224x224,480x640]
        [--images 256] [--repeats 5] [--dir /tmp/tempsample-bench-images]

For each size and encoding (JPEG quality 95, Pillow's default 4:2:0 chroma subsampling; PNG
from Pillow, default compression) a store holds ``--images`` camera-like frames (gradients, a
moving square, mild noise) written as Pillow's bytes, stored as they are. Timed, best of
``--repeats``, in images per second:

* ours: ``store.gather(all ids, features="cam", out=...)`` on 1 and 2 threads: decode into
  the preallocated ``uint8 [B, H, W, C]`` batch (zune-jpeg / zune-png, GIL released);
* Pillow (libjpeg-turbo / zlib): ``np.asarray(Image.open(BytesIO(b)))`` per image;
* simplejpeg (libjpeg-turbo, JPEG only): ``decode_jpeg(b)`` per image;
* OpenCV: ``cv2.imdecode(buf, IMREAD_UNCHANGED)`` per image (BGR order, no conversion);
* each baseline also on 2 threads (a ``ThreadPoolExecutor``; all three release the GIL).

Ratios are ours over the fastest single-thread baseline (the issue's goals: >= 1.0x on one
thread, >= 1.7x on two) and over the fastest 2-thread baseline. The machine's CPU model, core
count and the vector path of our decoder are printed first. Numbers on a shared machine are
noisy: run it twice.
"""

from __future__ import annotations

import argparse
import io
import os
import platform
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
import tempsample_rs as ts
from PIL import Image
from tempsample_rs import _core
from tempsample_rs.store import Store, StoreWriter


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def scene(t: int, h: int, w: int) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    s = max(h, w) / 96
    img = np.stack(
        [
            96 + 80 * np.sin(x / (9 * s) + t / 5),
            96 + 80 * np.cos(y / (7 * s) - t / 3),
            (x + y) * 255 / (h + w),
        ],
        -1,
    )
    side = max(4, int(10 * s))
    x0, y0 = (5 + 3 * t) % max(1, w - side), (4 + 2 * t) % max(1, h - side)
    img[y0 : y0 + side, x0 : x0 + side] = 230
    img += np.random.default_rng(t).normal(0, 3, img.shape).astype(np.float32)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def encode(frame: np.ndarray, fmt: str) -> bytes:
    buf = io.BytesIO()
    if fmt == "jpeg":
        Image.fromarray(frame).save(buf, format="JPEG", quality=95)
    else:
        Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def best_rate(fn: Callable[[], None], count: int, repeats: int) -> float:
    fn()  # warm-up: page cache, pools, lazy imports
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return count / best


def baselines(fmt: str) -> Dict[str, Callable[[bytes], np.ndarray]]:
    out: Dict[str, Callable[[bytes], np.ndarray]] = {
        "pillow": lambda b: np.asarray(Image.open(io.BytesIO(b)))
    }
    if fmt == "jpeg":
        try:
            import simplejpeg

            out["simplejpeg"] = lambda b: simplejpeg.decode_jpeg(b)
        except ImportError:
            print("simplejpeg not installed: skipped (pip install simplejpeg)")
    try:
        import cv2

        cv2.setNumThreads(1)
        out["opencv"] = lambda b: cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED)
    except ImportError:
        print("opencv not installed: skipped (pip install opencv-python-headless)")
    return out


def run_size(
    root: Path, h: int, w: int, fmt: str, n: int, repeats: int
) -> Dict[str, Optional[float]]:
    frames = [scene(t, h, w) for t in range(n)]
    blobs = [encode(f, fmt) for f in frames]
    path = root / f"{fmt}-{h}x{w}"
    feats = {"cam": {"dtype": "image", "shape": [h, w, 3], "encoding": fmt}}
    with StoreWriter(path, feats, fsync=False, stats=False, overwrite=True) as wr:
        wr.add_episode("t", {"cam": blobs})
    store = Store.open(path)
    idx = np.arange(n)
    out = store.gather(idx, features="cam")
    # The decoded pixels agree with Pillow's (JPEG: within the IDCT/upsampling differences).
    ref = np.asarray(Image.open(io.BytesIO(blobs[0])))
    assert np.abs(out["cam"][0].astype(int) - ref).max() <= 4

    rates: Dict[str, Optional[float]] = {}
    for threads in (1, 2):
        rates[f"ours_{threads}t"] = best_rate(
            lambda: store.gather(idx, features="cam", out=out, threads=threads), n, repeats
        )
    pool = ThreadPoolExecutor(2)
    for name, dec in baselines(fmt).items():
        rates[f"{name}_1t"] = best_rate(lambda: [dec(b) for b in blobs], n, repeats)
        rates[f"{name}_2t"] = best_rate(
            lambda: list(pool.map(dec, blobs, chunksize=16)), n, repeats
        )
    pool.shutdown()
    return {
        "bytes_per_image": float(np.mean([len(b) for b in blobs])),
        **rates,
    }


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="96x96,224x224,480x640", help="HxW list")
    p.add_argument("--images", type=int, default=256, help="images per store")
    p.add_argument("--repeats", type=int, default=5, help="timed runs; the best counts")
    p.add_argument("--dir", default="/tmp/tempsample-bench-images")
    args = p.parse_args(argv)
    root = Path(args.dir)
    root.mkdir(parents=True, exist_ok=True)
    print(f"cpu: {cpu_model()} ({os.cpu_count()} logical cores)")
    print(f"tempsample_rs {ts.__version__}: image decode vector path: {_core.IMAGE_VECTOR_PATH}")
    print(f"images per run: {args.images}, best of {args.repeats}; images/s (higher is better)")
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    try:
        for fmt in ("jpeg", "png"):
            for h, w in sizes:
                r = run_size(root, h, w, fmt, args.images, args.repeats)
                base1 = {k: v for k, v in r.items() if k.endswith("_1t") and "ours" not in k}
                base2 = {k: v for k, v in r.items() if k.endswith("_2t") and "ours" not in k}
                best1 = max(base1, key=lambda k: base1[k])
                best2 = max(base2, key=lambda k: base2[k])
                print(f"\n{fmt} {h}x{w} ({r['bytes_per_image']:,.0f} B/image)")
                for k, v in r.items():
                    if k != "bytes_per_image":
                        print(f"  {k:<14} {v:>11,.0f}")
                o1, o2 = r["ours_1t"], r["ours_2t"]
                print(
                    f"  ratio ours 1 thread / best 1-thread baseline ({best1}): "
                    f"{o1 / base1[best1]:.2f}x (goal >= 1.0)"
                )
                print(
                    f"  ratio ours 2 threads / best 1-thread baseline ({best1}): "
                    f"{o2 / base1[best1]:.2f}x (goal >= 1.7)"
                )
                print(
                    f"  ratio ours 2 threads / best 2-thread baseline ({best2}): "
                    f"{o2 / base2[best2]:.2f}x"
                )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
