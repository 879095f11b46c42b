"""bf16 against fp32 on a checkpoint whose p(match) spread over [0, 1]: |dp| and flipped decisions.

    python benchmarks/bf16_accuracy.py                               # CPU: random Base, head fitted
    python benchmarks/bf16_accuracy.py --weights xdg.pth --fit none --device cuda

A random checkpoint puts every p near one value (0.47 for bench_xdg's), where bf16 rounding
cannot show in the decisions. So the last layer of the head (``classifier.proj[4]``, 768 -> 2)
is fitted on the frozen fp32 features of the demo scene's labelled pairs (label 1 when both
cameras see the same building copy, ``Scene.copy_fractions``): ``--fit mean-difference`` (the
default) or ``--fit logistic`` (a worst case; see ``fit_last_layer``). Fine-tuning the whole
model with ``xdg-filter train`` from random weights did not separate the pairs in one epoch
(17 minutes on 2 shared cores, validation AP 0.48), so it is not what this uses. Every pair of
the demo's images is then scored by the engine in fp32 and in each bf16 set-up (``VARIANTS``)
at each resolution (the head fitted at the first); printed: the spread of p, max and median
|dp| and the keep/remove decisions that differ at tau. The fp32 p are the fitted head applied
to the fp32 features of the same pass.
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
from xdg_filter.model.da3 import BlockState  # noqa: E402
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


class BF16ResidualEngine(PairEngine):
    """Benchmark-only: the whole backbone in bf16, the residual stream and cache included, no
    autocast (25 % faster than the engine's bf16 at 560 px on 2 cores)."""

    def __init__(self, model):
        super().__init__(model, dtype="fp32")
        self.da3.to(torch.bfloat16)

    def role_tokens(self, images):
        images = images.float() / 255 if images.dtype == torch.uint8 else images.float()
        images = ((images - self.model.mean) / self.model.std).to(torch.bfloat16)
        alt_start = self.da3.config.alt_start
        state = self.da3.run_blocks(self.da3.embed(images[:, None]), alt_start)
        both_roles = BlockState(state.tokens.expand(-1, 2, -1, -1), state.grid, alt_start)
        return self.da3.run_blocks(both_roles, alt_start + 1).tokens


def reference_autocast_engine(model) -> PairEngine:
    """The reference's GPU recipe: fp32 weights under bf16 autocast (re-cast every call)."""
    engine = PairEngine(model, dtype="fp32")
    engine.amp = torch.bfloat16
    return engine


class Fp32PartsEngine(PairEngine):
    """Benchmark-only: the engine's bf16, but some parts in full fp32 (fp32 weights, autocast
    off): where does the bf16 error come from? ``blocks``: block indices; ``embed``: the
    patch and position embedding; ``attention``: every SDPA call (on fp32 q, k, v)."""

    def __init__(self, model, blocks=(), embed=False, attention=False, **engine_options):
        super().__init__(model, dtype="bf16", **engine_options)
        fp32 = PairEngine(model, dtype="fp32").da3  # LoRA merged the same way, never cast
        if embed:  # the patch embedding and the position embedding added to it
            self.da3.patch_embed.float().load_state_dict(fp32.patch_embed.state_dict())
            self.da3.embed = _without_autocast(self.da3.embed)
        for i in blocks:
            part = self.da3.blocks[i]
            part.float().load_state_dict(fp32.blocks[i].state_dict())
            part.forward = _without_autocast(part.forward)
            part.forward_queries = _without_autocast(part.forward_queries)
        if attention:
            for block in self.da3.blocks:
                block.attn.forward = _with_fp32_attention(block.attn.forward)
                block.attn.forward_queries = _with_fp32_attention(block.attn.forward_queries)


def bf16_rounded_weights_engine(model) -> PairEngine:
    """fp32 throughout, but every matmul weight rounded to bf16 and back: the part of the bf16
    error that the weights alone make (the engine's and the reference's bf16 use these
    values)."""
    engine = PairEngine(model, dtype="fp32")
    with torch.no_grad():
        for module in engine.da3.modules():
            if isinstance(module, (torch.nn.Linear, torch.nn.Conv2d)):
                module.weight.copy_(module.weight.bfloat16().float())
    return engine


def _without_autocast(forward):
    """``forward`` on fp32 inputs with autocast off."""

    def run(*args, **kwargs):
        floats = [a.float() if torch.is_tensor(a) and a.is_floating_point() else a for a in args]
        with torch.autocast(floats[0].device.type, enabled=False):
            return forward(*floats, **kwargs)

    return run


def _with_fp32_attention(forward):
    """``forward`` (an attention module's) with its SDPA call run on fp32 q, k, v, autocast off;
    everything else in it as before. The module calls ``F.scaled_dot_product_attention``, so
    that name is swapped for the duration of the call (a benchmark runs one call at a time)."""
    sdpa = torch.nn.functional.scaled_dot_product_attention

    def fp32(q, k, v, *rest, **options):
        with torch.autocast(q.device.type, enabled=False):
            return sdpa(q.float(), k.float(), v.float(), *rest, **options).to(q.dtype)

    def run(*args, **kwargs):
        torch.nn.functional.scaled_dot_product_attention = fp32
        try:
            return forward(*args, **kwargs)
        finally:
            torch.nn.functional.scaled_dot_product_attention = sdpa

    return run


DEFAULT_VARIANTS = {
    "bf16 (engine: bf16 matmuls, fp32 residual)": lambda model: PairEngine(model, dtype="bf16"),
    "bf16 residual stream": BF16ResidualEngine,
    "fp32 weights under bf16 autocast (reference)": reference_autocast_engine,
    "bf16 compiled (the engine under torch.compile)": lambda model: PairEngine(
        model, dtype="bf16", compile=True
    ),
}
# Where the error comes from: run on request (--variants "NAME" ...).
PARTS_VARIANTS = {
    "bf16, attention (SDPA) in fp32": lambda model: Fp32PartsEngine(model, attention=True),
    "bf16, patch embedding + blocks 0-3 in fp32": lambda model: Fp32PartsEngine(
        model, blocks=range(4), embed=True
    ),
    "bf16, blocks 8-11 in fp32": lambda model: Fp32PartsEngine(model, blocks=range(8, 12)),
    "fp32, matmul weights rounded to bf16": bf16_rounded_weights_engine,
}
VARIANTS = {**DEFAULT_VARIANTS, **PARTS_VARIANTS}


def score(model, images: Path, pairs, resolution: int, variant: str):
    """p(match) per pair, and the features entering the head's last layer (fp32)."""
    if variant == "fp32":  # a bf16 engine turned TF32 on for the process (CUDA): not here
        torch.set_float32_matmul_precision("highest")
    engine = PairEngine(model, dtype="fp32") if variant == "fp32" else VARIANTS[variant](model)
    features = []
    if variant != "fp32":
        # Only fp32's features are read, and a hook that appends to a list would make a
        # compiled pass recompile on every batch (until dynamo's recompile limit: then eager).
        with FolderImages(images, resolution) as source:
            p = {o.key: o.p_match for batch in engine.score(pairs, source) for o in batch}
        return np.array([p[k] for k, _, _ in pairs]), None
    last = engine.model.classifier.proj[-1]
    hook = last.register_forward_hook(lambda module, inputs, out: features.append(inputs[0]))
    with FolderImages(images, resolution) as source:
        p = {o.key: o.p_match for batch in engine.score(pairs, source) for o in batch}
    hook.remove()
    # The engine runs pairs in its own order; each batch's rows follow the outcome order.
    keys = list(p)
    by_key = dict(zip(keys, torch.cat(features).float().cpu(), strict=True))
    return np.array([p[k] for k, _, _ in pairs]), torch.stack([by_key[k] for k, _, _ in pairs])


def fit_last_layer(model: XDGClassifier, features: torch.Tensor, labels, fit: str, steps: int):
    """Write a 2-class last layer fitted to ``labels`` on ``features``.

    'mean-difference': the direction between the two classes' mean features (the directions
    in which pairs really differ), scaled so that 90 % of the logits lie within +-4 and
    centred on the median -- a head that separates without amplifying the directions in
    which features barely vary. 'logistic': logistic regression on standardised features
    (``steps`` Adam steps from zero), which divides by each feature's spread and so amplifies
    the directions where random-weight features barely differ between pairs: a worst case.
    """
    y = torch.tensor(labels, dtype=torch.float32)
    if fit == "mean-difference":
        weight = features[y == 1].mean(0) - features[y == 0].mean(0)
        logits = features @ weight
        weight = weight * 4 / (logits - logits.median()).abs().quantile(0.9)
        bias = -(features @ weight).median()
    else:
        mean, std = features.mean(0), features.std(0) + 1e-6
        x = (features - mean) / std
        w = torch.zeros(x.shape[1], requires_grad=True)
        b = torch.zeros((), requires_grad=True)
        optimiser = torch.optim.Adam([w, b], lr=0.01)
        for _ in range(steps):
            optimiser.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(x @ w + b, y)
            loss.backward()
            optimiser.step()
        weight, bias = (w / std).detach(), (b - (w * mean / std).sum()).detach()
    with torch.no_grad():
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
    parser.add_argument(
        "--fit", choices=["mean-difference", "logistic", "none"], default="mean-difference"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--images", type=int, default=12, help="demo cameras (pairs: n(n-1)/2)")
    parser.add_argument("--resolutions", type=int, nargs="*", default=[280, 560])
    parser.add_argument("--steps", type=int, default=40, help="logistic-regression steps")
    parser.add_argument(
        "--variants",
        nargs="*",
        default=list(DEFAULT_VARIANTS),
        help=f"bf16 set-ups: {list(VARIANTS)}",
    )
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
            if args.fit != "none" and resolution == args.resolutions[0]:
                fit_last_layer(model, features, [r[2] for r in rows], args.fit, args.steps)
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
