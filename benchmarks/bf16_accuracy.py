"""bf16 against fp32 on a checkpoint whose p(match) spread over [0, 1]: |dp| and flipped decisions.

    python benchmarks/bf16_accuracy.py                       # CPU: about 15 minutes on 2 cores
    python benchmarks/bf16_accuracy.py --weights xdg.pth --resolutions 560 --device cuda

A random checkpoint puts every p near one value (0.47 for bench_xdg's), where bf16 rounding
cannot show in the decisions. So, unless ``--weights`` is given, this makes a checkpoint that
separates pairs: a DA3-Base XDG with every weight random is fine-tuned for a few epochs by
``xdg-filter train`` (at 56 px, lr 1e-3) on the demo scene's labelled pairs (label 1 when two
cameras see the same building copy: ``Scene.copy_fractions``). It then scores every pair of
the demo's images with the engine in fp32 and in bf16, at each resolution, and prints the
spread of p, max and median |dp| and how many keep/remove decisions differ at tau.
"""

from __future__ import annotations

import argparse
import itertools
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from xdg_filter.demo.scene import SceneOptions, make_scene  # noqa: E402
from xdg_filter.engine import FolderImages, PairEngine  # noqa: E402
from xdg_filter.model.random_weights import randomise_  # noqa: E402
from xdg_filter.model.xdg import XDGClassifier, XDGConfig  # noqa: E402


def render_demo(folder: Path, num_images: int) -> list[tuple[str, str, int]]:
    """The demo's images in ``folder`` and every pair of them with its label."""
    scene = make_scene(SceneOptions(num_images=num_images, supersampling=1))
    folder.mkdir(parents=True, exist_ok=True)
    copy_seen = {}
    for camera in scene.cameras:
        cv2.imwrite(str(folder / camera.name), scene.render(camera))
        copy_seen[camera.name] = int(np.argmax(scene.copy_fractions(camera)))
    names = sorted(copy_seen)
    return [(a, b, int(copy_seen[a] == copy_seen[b])) for a, b in itertools.combinations(names, 2)]


def fine_tune(work: Path, images: Path, rows, args) -> Path:
    """A random DA3-Base XDG fine-tuned by ``xdg-filter train``; returns its last checkpoint."""
    init = work / "random_base.pth"
    model = randomise_(XDGClassifier(XDGConfig(backbone="base")), seed=0)
    torch.save(model.state_dict(), init)
    pairs = work / "pairs.txt"
    pairs.write_text("".join(f"{a} {b} {label}\n" for a, b, label in rows))
    out = work / "run"
    command = [sys.executable, "-m", "xdg_filter", "train", "--init", str(init)]
    command += ["--train", f"{images}:{pairs}", "--val", f"{images}:{pairs}", "--out", str(out)]
    command += ["--epochs", str(args.epochs), "--lr", str(args.lr), "--batch-size", "4"]
    command += ["--resolution", str(args.train_resolution), "--device", "cpu", "--workers", "0"]
    print("$", " ".join(command), flush=True)
    subprocess.run(command, check=True, cwd=Path(__file__).resolve().parents[1])
    return sorted((out / "checkpoints").glob("epoch_*.pth"))[-1]


def score(model, images: Path, pairs, resolution: int, dtype: str) -> np.ndarray:
    engine = PairEngine(model, dtype=dtype)
    with FolderImages(images, resolution) as source:
        p = {o.key: o.p_match for batch in engine.score(pairs, source) for o in batch}
    return np.array([p[key] for key, _, _ in pairs])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", type=Path, help="an XDG checkpoint (default: fine-tune one)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--images", type=int, default=12, help="demo cameras (pairs: n(n-1)/2)")
    parser.add_argument("--resolutions", type=int, nargs="*", default=[280, 560])
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--train-resolution", type=int, default=56)
    parser.add_argument("--tau", type=float, default=0.8)
    parser.add_argument("--keep", type=Path, help="copy the fine-tuned checkpoint here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        images = work / "images"
        rows = render_demo(images, args.images)
        weights = args.weights or fine_tune(work, images, rows, args)
        if args.keep and not args.weights:
            args.keep.write_bytes(weights.read_bytes())
        model = XDGClassifier.from_checkpoint(weights, device=args.device)
        pairs = [(k, a, b) for k, (a, b, _) in enumerate(rows)]
        print(f"{len(pairs)} pairs of {args.images} demo images, {sum(r[2] for r in rows)} true")
        header = "| px | p quantiles 0/10/50/90/100 % (fp32) | max abs(dp) | median abs(dp) |"
        lines = [header + f" decisions flipped at tau {args.tau} |", "|---|---|---|---|---|"]
        for resolution in args.resolutions:
            fp32 = score(model, images, pairs, resolution, "fp32")
            bf16 = score(model, images, pairs, resolution, "bf16")
            dp = np.abs(bf16 - fp32)
            flips = int(np.sum((fp32 >= args.tau) != (bf16 >= args.tau)))
            spread = "/".join(f"{q:.2f}" for q in np.quantile(fp32, [0, 0.1, 0.5, 0.9, 1]))
            lines.append(
                f"| {resolution} | {spread} | {dp.max():.1e} | {np.median(dp):.1e} "
                f"| {flips} of {len(pairs)} |"
            )
            print(lines[-1], flush=True)
        print("\n".join(["", *lines]))


if __name__ == "__main__":
    main()
