"""Where the XDG engine's time goes: torch.profiler over ``--scorer xdg``'s engine, by category.

    python benchmarks/profile_xdg.py                       # base @ 280 and 560, fp32 and bf16
    python benchmarks/profile_xdg.py --configs base@560 --dtypes bf16 --images 4

One pair graph (``--images`` on a ring, each paired with its 2 nearest) of random 640 x 480
JPEGs, decoded by the engine's ``FolderImages`` threads as in a real run, scored once to warm
up and once under ``torch.profiler``. The aten ops' self time (on the calling thread; an op's
intra-op threads count once) is grouped into GEMMs, attention, norms, GELU, the RoPE and
residual elementwise ops, copies and casts, and the prefix cache's gathers; "Python and
waiting" is the wall time no op accounts for (interpreter, dispatch, waiting for a decode).
Decode + resize is timed apart, per image, on one thread.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_xdg import random_xdg, ring_graph, write_images  # noqa: E402

from xdg_filter.engine import FolderImages, PairEngine  # noqa: E402
from xdg_filter.engine.threads import set_compute_threads  # noqa: E402
from xdg_filter.model.preprocess import load_image  # noqa: E402

CATEGORIES = {  # aten op names (self time) by category
    "GEMMs (linear, patch conv)": ("addmm", "mm", "bmm", "mkldnn_convolution"),
    "attention (SDPA)": (
        "_scaled_dot_product_flash_attention_for_cpu",
        "_scaled_dot_product_flash_attention",
        "_scaled_dot_product_efficient_attention",
        "_scaled_dot_product_cudnn_attention",
    ),
    "LayerNorm": ("native_layer_norm",),
    "GELU": ("gelu",),
    "RoPE + residual elementwise": ("mul", "add", "neg", "cat", "index_select", "sub", "div"),
    "copies and casts": ("copy_", "_to_copy", "clone"),
    "prefix cache gathers": ("stack", "index"),
}
CATEGORY_OF = {f"aten::{op}": label for label, ops in CATEGORIES.items() for op in ops}


def profile_run(model, folder: Path, pairs, resolution: int, dtype: str):
    engine = PairEngine(model, batch_size=4, dtype=dtype)
    with FolderImages(folder, resolution) as images:  # warm-up (allocator, oneDNN kernels)
        list(engine.score(pairs[:1], images))
    with FolderImages(folder, resolution) as images:
        start = time.perf_counter()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            list(engine.score(pairs, images))
        wall = time.perf_counter() - start
    by_category: dict[str, float] = defaultdict(float)
    for event in prof.key_averages():
        if event.key.startswith("aten::"):
            label = CATEGORY_OF.get(event.key, "other aten ops")
            by_category[label] += event.self_cpu_time_total / 1e6
    by_category["Python and waiting"] = max(0.0, wall - sum(by_category.values()))
    return wall, by_category


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", nargs="*", default=["base@280", "base@560"])
    parser.add_argument("--dtypes", nargs="*", default=["fp32", "bf16"])
    parser.add_argument("--images", type=int, default=3)
    args = parser.parse_args()
    set_compute_threads()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    table = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_images(folder, args.images)
        pairs = ring_graph(args.images, 2)
        for spec in args.configs:
            backbone, resolution = spec.split("@")[0], int(spec.split("@")[1])
            model = random_xdg(backbone)
            start = time.perf_counter()
            for i in range(args.images):
                load_image(folder / f"{i:04d}.jpg", resolution)
            decode = (time.perf_counter() - start) / args.images
            for dtype in args.dtypes:
                wall, parts = profile_run(model, folder, pairs, resolution, dtype)
                parts["decode + resize, per image (apart)"] = decode * args.images
                table[f"{spec} {dtype}"] = (wall / len(pairs), wall, parts)
                print(f"{spec} {dtype}: {1000 * wall / len(pairs):.0f} ms/pair", flush=True)
    labels = [*CATEGORIES, "other aten ops", "Python and waiting"]
    labels.append("decode + resize, per image (apart)")
    runs = list(table)
    print("\n| share of the engine's wall time | " + " | ".join(runs) + " |")
    print("|---" * (len(runs) + 1) + "|")
    print("| ms/pair | " + " | ".join(f"{1000 * table[r][0]:.0f}" for r in runs) + " |")
    for label in labels:
        cells = [f"{100 * table[r][2].get(label, 0.0) / table[r][1]:.1f} %" for r in runs]
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
