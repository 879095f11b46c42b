"""XDG pair inference: the naive path, the engine in fp32 and in bf16, against a measured roofline.

    python benchmarks/bench_xdg.py                                # CPU: base@280, base@560
    python benchmarks/bench_xdg.py --configs base@560 --images 11 --degree 10 --naive-pairs all
    python benchmarks/bench_xdg.py --device cuda --configs base@560 --dtypes bf16   # a GPU

First the roofline: a GEMM of each of the model's own linear shapes (qkv, proj, fc1, fc2 on
the token count of one engine forward) is timed in fp32 and in bf16 (weights already bf16)
on the same threads, and their FLOP-weighted rate is the measured roofline of that precision;
it is measured again after the runs and the better of the two is used.
Then, per config@resolution, on one pair graph:

(a) naive, shaped like the reference: one pair at a time, both orders as full backbone passes
    (``XDGClassifier.predict``, fp32), LoRA unmerged, both images decoded for every pair;
(b) the engine (``xdg_filter.engine.PairEngine``) in each ``--dtypes``: prefix cache, merged
    LoRA, batched both-order passes, thread-pool decoding, its construction (copy, merge, cast)
    included in its time; with ``--compile`` the reduced precisions also through
    ``torch.compile``. Each engine runs the graph twice, a fresh engine each time: the first
    run makes the kernels of its shapes (oneDNN's per-shape bf16 kernels, inductor's compile)
    and is printed apart; the table gives the second, a long run's steady ms/pair.

The pair graph: ``--images`` images on a ring, each paired with its ``--degree`` nearest, in a
shuffled database order; images are random 640 x 480 JPEGs on disk; the model is XDG with every
weight random, the head sharpened. The naive path has no state across pairs, so it is timed on
``--naive-pairs`` evenly spaced pairs. TFLOP/s counts the FLOPs each path executes (matmuls
and attention, FLOPs = 2 MACs): for the engine each image's prefix once, blocks alt_start+1 ..
last-1 for 4 views per pair, the last block's keys/values only; "%roof" divides by the
measured roofline of the path's precision, "%peak" (CUDA) by the device's bf16 dense peak.
max|dp| is against the fp32 engine (the naive row: naive fp32 against engine fp32).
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
from xdg_filter.engine.threads import set_compute_threads  # noqa: E402
from xdg_filter.model.da3 import DA3_CONFIGS  # noqa: E402
from xdg_filter.model.precision import cpu_has_native_bf16, precision_name, resolve_dtype  # noqa: E402
from xdg_filter.model.preprocess import load_image, to_tensor  # noqa: E402
from xdg_filter.model.random_weights import randomise_  # noqa: E402
from xdg_filter.model.xdg import XDGClassifier, XDGConfig  # noqa: E402

# (config@resolution, images, degree, naive pairs): about 5 minutes in all on 2 shared cores,
# where one naive DA3-Base pair at 560 takes about 40 s. The engine's gain barely depends on the
# degree (the per-image prefix is 12/degree of a pair's ~26 view-blocks), so small graphs stand
# in for large ones; --images/--degree/--naive-pairs scale up.
CPU_DEFAULTS = [("base@280", 6, 4, 1), ("base@560", 4, 2, 1)]
CUDA_DEFAULTS = [(f"{c}@{r}", 64, 10, 32) for c in ("small", "base") for r in (280, 560)]
LINEARS = ("qkv", "proj", "fc1", "fc2")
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


def block_flops(config, tokens: int, views: int, group: int) -> float:
    """One block over ``views`` views of ``tokens`` tokens, attention over groups of ``group``
    views: linears 24 D^2 per token, attention 4 (group n)^2 D per group."""
    d = config.embed_dim
    return 24 * d * d * tokens * views + 4 * (group * tokens) ** 2 * d * (views // group)


def flops_per_pair(backbone: str, resolution: int) -> float:
    """Matmul + attention FLOPs of the uncached model for one pair in both orders (4 views)."""
    config = DA3_CONFIGS[backbone]
    patches = (resolution // config.patch_size) ** 2
    total = 4 * 2 * patches * 3 * config.patch_size**2 * config.embed_dim  # patch embedding
    for i in range(config.depth):
        glob = i >= config.alt_start and i % 2 == 1
        total += block_flops(config, patches + 1, 4, 2 if glob else 1)
    return float(total)


def engine_flops(backbone: str, resolution: int, images: int, pairs: int) -> float:
    """The FLOPs the engine executes for ``pairs`` pairs of ``images`` images (ample cache):
    per image the patch embedding, blocks 0 .. alt_start-1 once and block alt_start for both
    roles; per pair blocks alt_start+1 .. last-1 on 4 views, and of the last block the keys and
    values of every token (its queries, attention and MLP for token 0 only are negligible)."""
    config = DA3_CONFIGS[backbone]
    d, patches = config.embed_dim, (resolution // config.patch_size) ** 2
    n = patches + 1
    per_image = 2 * patches * 3 * config.patch_size**2 * d
    per_image += sum(block_flops(config, n, 1, 1) for _ in range(config.alt_start))
    per_image += block_flops(config, n, 2, 1)
    last = max(config.out_layers)
    per_pair = 4 * 4 * d * d * n  # the last block's k and v for 4 views
    for i in range(config.alt_start + 1, last):
        per_pair += block_flops(config, n, 4, 2 if i % 2 == 1 else 1)
    return float(images * per_image + pairs * per_pair)


def gemm_roofline(backbone: str, tokens: int, dtype: torch.dtype, device, reps: int = 5):
    """TFLOP/s of the model's linear shapes on ``tokens`` rows in ``dtype`` (weights already
    in it): total FLOPs over the sum of each shape's best time of ``reps``."""
    config = DA3_CONFIGS[backbone]
    d = config.embed_dim
    shapes = {"qkv": (d, 3 * d), "proj": (d, d), "fc1": (d, 4 * d), "fc2": (4 * d, d)}
    flops = seconds = 0.0
    with torch.inference_mode():
        for fan_in, fan_out in (shapes[name] for name in LINEARS):
            x = torch.randn(tokens, fan_in, device=device).to(dtype)
            weight = (0.02 * torch.randn(fan_out, fan_in, device=device)).to(dtype)
            bias = torch.zeros(fan_out, device=device, dtype=dtype)
            best = float("inf")
            for _ in range(reps + 1):  # the first is a warm-up
                _sync(device)
                start = time.perf_counter()
                torch.nn.functional.linear(x, weight, bias)
                _sync(device)
                best = min(best, time.perf_counter() - start)
            flops += 2 * tokens * fan_in * fan_out
            seconds += best
    return flops / seconds / 1e12


def _sync(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def naive(model, folder: Path, pairs, resolution: int) -> dict:
    p = {}
    for key, a, b in pairs:
        images = [to_tensor(load_image(folder / name, resolution)) for name in (a, b)]
        p[key] = model.predict(torch.stack(images)[None]).item()
    return p


def engine(model, folder: Path, pairs, resolution: int, args, dtype, compile=False):
    if dtype == "fp32":  # a bf16 engine turned TF32 on for the process: fp32 means fp32 here
        torch.set_float32_matmul_precision("highest")
    run = PairEngine(
        model, batch_size=args.batch_size, cache_mem=args.cache_mem, dtype=dtype, compile=compile
    )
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
    parser.add_argument("--configs", nargs="*", help="e.g. base@560 (default: per device)")
    parser.add_argument("--images", type=int, help="images in the graph (default per config)")
    parser.add_argument("--degree", type=int, help="pairs per image (default per config)")
    parser.add_argument("--naive-pairs", help="pairs timed on the naive path, 0, or 'all'")
    parser.add_argument("--batch-size", type=int, help="engine pairs per forward (default auto)")
    parser.add_argument("--cache-mem", type=int, help="engine prefix-cache bytes (default auto)")
    parser.add_argument("--workers", type=int, default=4, help="engine decode threads")
    parser.add_argument(
        "--dtypes",
        nargs="*",
        default=["fp32", "bf16"],
        choices=["fp32", "bf16", "fp16", "auto"],
        help="engine dtypes (auto: what --dtype auto picks on this device)",
    )
    parser.add_argument("--compile", action="store_true", help="also bf16/fp16 compiled")
    parser.add_argument("--peak-tflops", type=float, help="device bf16 dense peak")
    parser.add_argument("--target-ms", type=float, help="print ms/pair against this target")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cpu":
        set_compute_threads()
    defaults = CUDA_DEFAULTS if device.type == "cuda" else CPU_DEFAULTS
    wanted = args.configs or [c for c, *_ in defaults]
    sizes = {c: rest for c, *rest in defaults}
    peak = peak_tflops(device, args.peak_tflops)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"device: {name}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    if "auto" in args.dtypes:
        picked = precision_name(resolve_dtype(device, "auto"))
        print(f"--dtype auto here is {picked}" + native_bf16_note(device))
        args.dtypes = list(dict.fromkeys(picked if d == "auto" else d for d in args.dtypes))
    header = ["config", "graph", "path", "ms/pair", "pairs/s", "peak-MiB", "TFLOP/s", "%roof"]
    header += ["max|dp|", "speedup"]
    header += ["%peak"] if device.type == "cuda" else []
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
        model.inference_dtype = "fp32"
        batch = PairEngine(model, batch_size=args.batch_size).batch_size_for(resolution)
        tokens = batch * 4 * ((resolution // DA3_CONFIGS[backbone].patch_size) ** 2 + 1)
        roof = {d: gemm_roofline(backbone, tokens, _DTYPE[d], device) for d in args.dtypes}
        print(f"{spec}: measured GEMM roofline at {tokens} tokens, before: "
              + ", ".join(f"{d} {r:.2f} TFLOP/s" for d, r in roof.items()), flush=True)  # fmt: skip
        graph = f"{images}img x{min(degree, images - 1)} ={len(pairs)}p"
        runs = [(d, False) for d in args.dtypes]
        runs += [(d, True) for d in args.dtypes if args.compile and d != "fp32"]
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            write_images(folder, images)
            warm = ring_graph(3, 2)[:1]  # the naive path's first-call overheads off the clock
            results = {}
            if sample:
                naive(model, folder, warm, resolution)
                p, seconds, mem = timed(device, naive, model, folder, sample, resolution)
                results["naive fp32"] = (p, seconds / len(sample), mem, "fp32", len(sample))
            for dtype, compiled in runs:
                label = f"engine {dtype}" + (" compiled" if compiled else "")
                # First over the same graph, so that the timed run meets kernels already
                # made for its shapes (oneDNN makes a bf16/AMX kernel per GEMM shape on first
                # use, inductor compiles): the table gives a long run's steady ms/pair, the
                # line printed here what a first batch of new shapes costs on top.
                start = time.perf_counter()
                engine(model, folder, pairs, resolution, args, dtype, compiled)
                first = time.perf_counter() - start
                (p, run), seconds, mem = timed(
                    device, engine, model, folder, pairs, resolution, args, dtype, compiled
                )
                print(f"{spec}: {label}: first run {first:.1f} s, then {seconds:.1f} s "
                      f"({len(pairs)} pairs, a fresh engine each time)", flush=True)  # fmt: skip
                results[label] = (p, seconds / len(pairs), mem, dtype, len(pairs))
        # Measured again after the runs, and the better of the two kept: a roofline is what the
        # GEMMs can do here, and a single measurement taken while the clock or another tenant
        # held the cores back would make every fraction look better than it is.
        after = {d: gemm_roofline(backbone, tokens, _DTYPE[d], device) for d in args.dtypes}
        roof = {d: max(roof[d], after[d]) for d in roof}
        print(f"{spec}: measured GEMM roofline at {tokens} tokens, after: "
              + ", ".join(f"{d} {r:.2f} TFLOP/s" for d, r in after.items())
              + "; %roof uses the better of the two", flush=True)  # fmt: skip
        reference = results.get("engine fp32", results.get("naive fp32"))[0]
        naive_per = results["naive fp32"][1] if "naive fp32" in results else None
        for label, (p, per, mem, dtype, count) in results.items():
            if label.startswith("naive"):
                flops = flops_per_pair(backbone, resolution)
            else:
                flops = engine_flops(backbone, resolution, images, len(pairs)) / len(pairs)
            tflops = flops / per / 1e12
            dp = max(abs(p[k] - reference[k]) for k in p)
            row = [spec, graph, f"{label} ({count}p)", f"{1000 * per:.0f}", f"{1 / per:.2f}"]
            row += [f"{mem / 2**20:.0f}", f"{tflops:.3f}"]
            row += [f"{100 * tflops / roof[dtype]:.0f}%" if dtype in roof else "?"]
            row += [f"{dp:.1e}", f"{naive_per / per:.2f}x" if naive_per else "-"]
            if device.type == "cuda":
                row += [f"{100 * tflops / peak:.1f}%" if peak else "?"]
            rows.append(row)
            print("  ".join(row), flush=True)
            if args.target_ms and not label.startswith("naive"):
                verdict = "meets" if 1000 * per <= args.target_ms else "misses"
                print(f"{spec} {label}: {1000 * per:.2f} ms/pair {verdict} {args.target_ms} ms")
        ratio = _ratio(results, "engine bf16", "engine fp32")
        if ratio:
            print(f"{spec}: engine bf16 is {ratio:.2f}x engine fp32")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    print()
    for row in [header, *rows]:
        print("| " + " | ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) + " |")


_DTYPE = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def native_bf16_note(device: torch.device) -> str:
    if device.type != "cpu":
        return ""
    if cpu_has_native_bf16():
        return " (this CPU has AMX-BF16 or AVX512-BF16)"
    return " (this CPU has neither AMX-BF16 nor AVX512-BF16: bf16 would be emulated, slower)"


def _ratio(results, faster: str, slower: str) -> float | None:
    if faster in results and slower in results:
        return results[slower][1] / results[faster][1]
    return None


if __name__ == "__main__":
    main()
