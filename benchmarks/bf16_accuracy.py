"""bf16 against fp32 on a checkpoint whose p(match) spread over [0, 1]: |dp| and flipped decisions.

    python benchmarks/bf16_accuracy.py                               # CPU: random Base, head fitted
    python benchmarks/bf16_accuracy.py --weights xdg.pth --no-fit --device cuda

A random checkpoint puts every p near one value (0.47 for bench_xdg's), where bf16 rounding
cannot show in the decisions. So the last layer of the head (``classifier.proj[4]``, 768 -> 2)
is fitted, by logistic regression on the frozen fp32 features of the demo scene's labelled
pairs (label 1 when both cameras see the same building copy, ``Scene.copy_fractions``), with
early stopping so that the logits spread over about +-4 instead of saturating. (Fine-tuning
the whole model with ``xdg-filter train`` from random weights did not separate the pairs in one
epoch of 17 minutes on 2 shared cores: validation AP 0.48.) Every pair of the demo's images is
then scored by the engine in fp32 and in bf16, at each resolution (the head fitted at the
first); printed: the spread of p, max and median |dp| and the keep/remove decisions that differ
at tau. fp32 p are the fitted head applied to the fp32 features of the same pass.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from xdg_filter.demo.scene import SceneOptions, make_scene  # noqa: E402
from xdg_filter.engine import FolderImages, PairEngine  # noqa: E402
from xdg_filter.engine.threads import set_compute_threads  # noqa: E402
from xdg_filter.model.random_weights import randomise_  # noqa: E402
from xdg_filter.model.xdg import MATCH_CLASS, XDGClassifier, XDGConfig  # noqa: E402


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


VARIANTS = {
    # The engine's bf16: weights cast once, bf16 residual stream.
    "bf16": ("bf16", False),
    # Linear weights bf16 under autocast, everything else (residual, norms) fp32.
    "bf16, fp32 residual": ("fp32", True),
    # The reference's GPU recipe: fp32 weights under bf16 autocast (fp32 residual stream).
    "bf16 autocast (reference)": ("fp32", False),
}


def engine_for(model, variant: str) -> PairEngine:
    if variant == "fp32":
        return PairEngine(model, dtype="fp32")
    dtype, bf16_linears = VARIANTS[variant]
    engine = PairEngine(model, dtype=dtype)
    if dtype == "fp32":  # the two autocast variants (benchmark-only set-ups)
        engine.amp = torch.bfloat16
        for module in engine.da3.modules():
            if bf16_linears and isinstance(module, torch.nn.Linear):
                module.to(torch.bfloat16)
    return engine


def score(model, images: Path, pairs, resolution: int, variant: str):
    """p(match) per pair, and the features entering the head's last layer (fp32)."""
    engine = engine_for(model, variant)
    features = []
    last = engine.model.classifier.proj[-1]
    hook = last.register_forward_hook(lambda module, inputs, out: features.append(inputs[0]))
    with FolderImages(images, resolution) as source:
        p = {o.key: o.p_match for batch in engine.score(pairs, source) for o in batch}
    hook.remove()
    # The engine runs pairs in its own order; each batch's rows follow the outcome order.
    keys = list(p)
    by_key = dict(zip(keys, torch.cat(features).float().cpu(), strict=True))
    return np.array([p[k] for k, _, _ in pairs]), torch.stack([by_key[k] for k, _, _ in pairs])


def fit_last_layer(model: XDGClassifier, features: torch.Tensor, labels, steps: int) -> None:
    """Logistic regression of ``labels`` on ``features``, ``steps`` Adam steps from zero (early
    stopping keeps the logits moderate), written into the 2-class last layer."""
    mean, std = features.mean(0), features.std(0) + 1e-6
    x = (features - mean) / std
    y = torch.tensor(labels, dtype=torch.float32)
    w = torch.zeros(x.shape[1], requires_grad=True)
    b = torch.zeros((), requires_grad=True)
    optimiser = torch.optim.Adam([w, b], lr=0.01)
    for _ in range(steps):
        optimiser.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(x @ w + b, y)
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        weight, bias = w / std, b - (w * mean / std).sum()
        last = model.classifier.proj[-1]
        # softmax over (z0, z1) = sigmoid(z1 - z0): put half the logit on each class.
        signs = torch.tensor([-0.5, 0.5]) * (1 if MATCH_CLASS == 1 else -1)
        last.weight.copy_(signs[:, None] * weight)
        last.bias.copy_(signs * bias)


def head_p(model: XDGClassifier, features: torch.Tensor) -> np.ndarray:
    """The head's last layer on captured features: p(match) in fp32."""
    last = model.classifier.proj[-1]
    with torch.no_grad():
        logits = torch.nn.functional.linear(features, last.weight.cpu(), last.bias.cpu())
    return logits.softmax(-1)[:, MATCH_CLASS].numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", type=Path, help="an XDG checkpoint (default: random Base)")
    parser.add_argument("--no-fit", action="store_true", help="keep the checkpoint's head")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--images", type=int, default=12, help="demo cameras (pairs: n(n-1)/2)")
    parser.add_argument("--resolutions", type=int, nargs="*", default=[280, 560])
    parser.add_argument("--steps", type=int, default=40, help="logistic-regression steps")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), help="bf16 set-ups")
    parser.add_argument("--tau", type=float, default=0.8)
    args = parser.parse_args()
    if args.device == "cpu":
        set_compute_threads()
    if args.weights:
        model = XDGClassifier.from_checkpoint(args.weights, device=args.device)
    else:
        model = randomise_(XDGClassifier(XDGConfig(backbone="base")), seed=0).to(args.device)
    model.eval()
    with tempfile.TemporaryDirectory() as tmp:
        images = Path(tmp) / "images"
        rows = render_demo(images, args.images)
        pairs = [(k, a, b) for k, (a, b, _) in enumerate(rows)]
        print(f"{len(pairs)} pairs of {args.images} demo images, {sum(r[2] for r in rows)} true")
        header = "| px | bf16 set-up | p quantiles 0/10/50/90/100 % (fp32) | max abs(dp) |"
        header += f" median abs(dp) | decisions flipped at tau {args.tau} |"
        lines = [header, "|---|---|---|---|---|---|"]
        for resolution in args.resolutions:
            p32, features = score(model, images, pairs, resolution, "fp32")
            if not args.no_fit and resolution == args.resolutions[0]:
                fit_last_layer(model, features, [r[2] for r in rows], args.steps)
            p32 = head_p(model, features)  # with the fitted head (else: equal to the engine's)
            spread = "/".join(f"{q:.2f}" for q in np.quantile(p32, [0, 0.1, 0.5, 0.9, 1]))
            for variant in args.variants:
                p16, _ = score(model, images, pairs, resolution, variant)
                dp = np.abs(p16 - p32)
                flips = int(np.sum((p32 >= args.tau) != (p16 >= args.tau)))
                lines.append(
                    f"| {resolution} | {variant} | {spread} | {dp.max():.1e} "
                    f"| {np.median(dp):.1e} | {flips} of {len(pairs)} |"
                )
                print(lines[-1], flush=True)
        print("\n".join(["", *lines]))


if __name__ == "__main__":
    main()
