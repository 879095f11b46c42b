"""XDG pair inference: the reference-shaped naive path against the engine, on one pair graph.

    python benchmarks/bench_xdg.py                               # CPU defaults: a few minutes
    python benchmarks/bench_xdg.py --configs base@560 --images 11 --degree 10 --naive-pairs all
    python benchmarks/bench_xdg.py --device cuda --images 64 --degree 10    # GPU

The pair graph: ``--images`` images on a ring, each paired with its ``--degree`` nearest
(every image has ``degree`` pairs), listed in a shuffled database order. Images are random
640 x 480 JPEGs on disk; models are XDG with every weight random (LoRA adapters included, the
head sharpened so that p(match) differs between pairs).

(a) naive, shaped like the reference: one pair at a time, both orders as full backbone passes
    (``XDGClassifier.predict``), LoRA unmerged, both images decoded for every pair;
(b) the engine (``xdg_filter.engine.PairEngine``): prefix cache, merged LoRA, batched both-order
    passes, thread-pool decoding, its construction (copy + LoRA merge) included in its time.

The naive path has no state across pairs, so its ms/pair is measured on ``--naive-pairs``
evenly spaced pairs of the graph (all with ``all``), and max |dp| is over those pairs. Peak
memory is the process RSS (CPU) or the allocated CUDA memory while a path runs, weights included.
TFLOP/s counts the FLOPs of the uncached model (4 view passes per pair), so the cache shows as
extra speed; peak is the device's bf16 dense peak (``--peak-tflops`` to override).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from xdg_filter.engine import FolderImages, PairEngine  # noqa: E402
from xdg_filter.model.da3 import DA3_CONFIGS  # noqa: E402
from xdg_filter.model.preprocess import load_image, to_tensor  # noqa: E402
from xdg_filter.model.random_weights import randomise_  # noqa: E402
from xdg_filter.model.xdg import XDGClassifier, XDGConfig  # noqa: E402

# (config@resolution, images, degree, naive pairs): ~8 minutes in all on 2 shared cores, where
# one naive DA3-Base pair at 560 takes about 2 minutes. The speedup barely depends on the
# degree (the per-image prefix is 12/degree of a pair's ~26 view-blocks), so small graphs stand
# in for large ones; --images/--degree/--naive-pairs scale up.
CPU_DEFAULTS = [("small@224", 11, 10, 4), ("base@224", 6, 5, 2), ("small@560", 4, 3, 1)]
CPU_DEFAULTS += [("base@560", 3, 2, 1)]
CUDA_DEFAULTS = [(f"{c}@{r}", 64, 10, 32) for c in ("small", "base") for r in (224, 560)]
BF16_DENSE_PEAK_TFLOPS = {"H100": 989.0, "H200": 989.0, "A100": 312.0, "4090": 165.2}
BF16_DENSE_PEAK_TFLOPS |= {"L40S": 362.0, "A10": 125.0, "L4": 121.0, "3090": 71.0}


def random_xdg(backbone: str, seed: int = 0) -> XDGClassifier:
    """Every weight random (norms and LayerScales near 1), the head sharpened."""
    torch.manual_seed(seed)
    model = randomise_(XDGClassifier(XDGConfig(backbone=backbone)), seed).eval()
    with torch.no_grad():
        model.classifier.proj[4].weight.mul_(50)
    return model


def ring_graph(num_images: int, degree: int, seed: int = 0) -> list[tuple[int, str, str]]:
    """(key, name_a, name_b): image i with its ``degree`` nearest on a ring, shuffled."""
    degree = min(degree, num_images - 1)
    pairs = set()
    for i in range(num_images):
        for step in range(1, degree // 2 + 1):
            pairs.add(tuple(sorted((i, (i + step) % num_images))))
        if degree % 2:  # odd degree: the opposite image too (num_images even)
            pairs.add(tuple(sorted((i, (i + num_images // 2) % num_images))))
    order = np.random.default_rng(seed).permutation(len(pairs))
    listed = sorted(pairs)
    return [(k, f"{listed[i][0]:04d}.jpg", f"{listed[i][1]:04d}.jpg") for k, i in enumerate(order)]


def write_images(folder: Path, num_images: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for i in range(num_images):
        base = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)  # smooth, compressible
        image = Image.fromarray(base).resize((640, 480), Image.Resampling.BICUBIC)
        image.save(folder / f"{i:04d}.jpg", quality=90)


class PeakMemory:
    """Peak CUDA allocation, or process RSS sampled every 2 ms on the CPU (weights included)."""

    def __init__(self, device: torch.device):
        self.device, self.peak = device, 0

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
        else:
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self):
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, _rss())

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak = torch.cuda.max_memory_allocated(self.device)
        else:
            self._stop.set()
            self._thread.join()
            self.peak = max(self.peak, _rss())


def _rss() -> int:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def flops_per_pair(backbone: str, resolution: int) -> float:
    """Matmul + attention FLOPs of the uncached model for one pair in both orders (4 views)."""
    config = DA3_CONFIGS[backbone]
    d, patches = config.embed_dim, (resolution // config.patch_size) ** 2
    n = patches + 1
    total = 4 * 2 * patches * 3 * config.patch_size**2 * d  # patch embedding
    for i in range(config.depth):
        total += 4 * 24 * d * d * n  # qkv, proj, fc1, fc2 for 4 views
        glob = i >= config.alt_start and i % 2 == 1
        total += 2 * 4 * (2 * n) ** 2 * d if glob else 4 * 4 * n * n * d
    return float(total)


def naive(model, folder: Path, pairs, resolution: int) -> dict:
    p = {}
    for key, a, b in pairs:
        images = [to_tensor(load_image(folder / name, resolution)) for name in (a, b)]
        p[key] = model.predict(torch.stack(images)[None]).item()
    return p


def engine(model, folder: Path, pairs, resolution: int, args) -> tuple[dict, PairEngine]:
    run = PairEngine(model, batch_size=args.batch_size, cache_mem=args.cache_mem)
    with FolderImages(folder, resolution, workers=args.workers) as images:
        outcomes = [o for batch in run.score(pairs, images) for o in batch]
    return {o.key: o.p_match for o in outcomes}, run


def timed(device, fn, *args):
    with PeakMemory(device) as memory:
        start = time.perf_counter()
        result = fn(*args)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        seconds = time.perf_counter() - start
    return result, seconds, memory.peak


def peak_tflops(device: torch.device, override: float | None) -> float | None:
    if override or device.type != "cuda":
        return override
    name = torch.cuda.get_device_name(device)
    return next((v for k, v in BF16_DENSE_PEAK_TFLOPS.items() if k in name), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--configs", nargs="*", help="e.g. base@560 (default: all four)")
    parser.add_argument("--images", type=int, help="images in the graph (default per config)")
    parser.add_argument("--degree", type=int, help="pairs per image (default per config)")
    parser.add_argument("--naive-pairs", help="pairs timed on the naive path, or 'all'")
    parser.add_argument("--batch-size", type=int, help="engine pairs per forward (default auto)")
    parser.add_argument("--cache-mem", type=int, help="engine prefix-cache bytes (default auto)")
    parser.add_argument("--workers", type=int, default=4, help="engine decode threads")
    parser.add_argument("--dtype", default="auto", help="autocast: auto (bf16 on CUDA), fp32")
    parser.add_argument("--peak-tflops", type=float, help="device bf16 dense peak")
    args = parser.parse_args()
    device = torch.device(args.device)
    defaults = CUDA_DEFAULTS if device.type == "cuda" else CPU_DEFAULTS
    wanted = args.configs or [c for c, *_ in defaults]
    sizes = {c: rest for c, *rest in defaults}
    peak = peak_tflops(device, args.peak_tflops)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"device: {name}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    columns = "config graph path ms/pair pairs/s peak-MiB max|dp| speedup"
    header = columns.split() + (["TFLOP/s", "%peak"] if device.type == "cuda" else [])
    rows = []
    for spec in wanted:
        backbone, resolution = spec.split("@")[0], int(spec.split("@")[1])
        images, degree, naive_count = sizes.get(spec, (11, 10, 4))
        images, degree = args.images or images, args.degree or degree
        pairs = ring_graph(images, degree)
        if args.naive_pairs:
            naive_count = len(pairs) if args.naive_pairs == "all" else int(args.naive_pairs)
        sample = pairs[:: max(1, len(pairs) // max(1, naive_count))][:naive_count]
        model = random_xdg(backbone).to(device)
        model.inference_dtype = args.dtype
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            write_images(folder, images)
            warm = ring_graph(3, 2)[:1]  # first-call overheads (allocator, kernels) off the clock
            naive(model, folder, warm, resolution)
            engine(model, folder, warm, resolution, args)
            p_naive, t_naive, m_naive = timed(device, naive, model, folder, sample, resolution)
            (p_engine, run), t_engine, m_engine = timed(
                device, engine, model, folder, pairs, resolution, args
            )
        dp = max(abs(p_naive[k] - p_engine[k]) for k in p_naive)
        graph = f"{images}img x{min(degree, images - 1)} ={len(pairs)}p"
        per_naive, per_engine = t_naive / len(sample), t_engine / len(pairs)
        for path, per, mem in (
            (f"naive({len(sample)}p)", per_naive, m_naive),
            (f"engine(b{run.batch_size_for(resolution)})", per_engine, m_engine),
        ):
            row = [spec, graph, path, f"{1000 * per:.1f}", f"{1 / per:.2f}", f"{mem / 2**20:.0f}"]
            row += [f"{dp:.1e}", f"{per_naive / per:.2f}x"]
            if device.type == "cuda":
                tflops = flops_per_pair(backbone, resolution) / per / 1e12
                row += [f"{tflops:.1f}", f"{100 * tflops / peak:.0f}%" if peak else "?"]
            rows.append(row)
            print("  ".join(row), flush=True)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    print()
    for row in [header, *rows]:
        print("| " + " | ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) + " |")


if __name__ == "__main__":
    main()
