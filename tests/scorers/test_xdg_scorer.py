"""The XDG scorer: pairs + image folder -> p(match) by pair_id, with clear image failures."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

import xdg_filter.scorers.xdg as xdg_scorer
from xdg_filter.colmap.database import CandidatePair, image_pair_to_pair_id
from xdg_filter.errors import ExitCode, ImageError, WeightsError, XdgFilterError
from xdg_filter.model.preprocess import load_image, to_tensor
from xdg_filter.model.xdg import XDGClassifier, XDGConfig
from xdg_filter.scorers import ScorerOptions
from xdg_filter.scorers.base import Scorer, ScoringInputs
from xdg_filter.scorers.xdg import XDGScorer

R = 56  # 4 x 4 patches: the scorer's behaviour, not the model's numerics, is under test
NAMES = {1: "a.png", 2: "b.jpg", 3: "sub/c.png"}


@pytest.fixture(scope="module")
def model() -> XDGClassifier:
    """A Small XDG model whose head is sharpened, so every pair gets a clearly different p."""
    torch.manual_seed(0)
    model = XDGClassifier(XDGConfig(backbone="small")).eval()
    model.inference_dtype = "fp32"  # expected_p's precision
    with torch.no_grad():
        model.classifier.proj[4].weight.mul_(50)
    return model


@pytest.fixture
def images(tmp_path):
    folder = tmp_path / "images"
    rng = np.random.default_rng(0)
    for i, name in NAMES.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        pixels = rng.integers(0, 256, (90 + 10 * i, 120, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / name)
    return folder


def pair(i: int, j: int) -> CandidatePair:
    return CandidatePair(image_pair_to_pair_id(i, j), i, j, NAMES[i], NAMES[j], 100, 50, 2)


CANDIDATES = [pair(1, 2), pair(1, 3), pair(2, 3)]


def inputs(folder, candidates=CANDIDATES) -> ScoringInputs:
    return ScoringInputs(candidates, folder.parent / "database.db", folder, dict(NAMES))


def expected_p(model, folder, candidates) -> dict[int, float]:
    """p(match) of each candidate, from the model called directly on the preprocessed pair."""
    pairs = [
        torch.stack([to_tensor(load_image(folder / name, R)) for name in (c.name1, c.name2)])
        for c in candidates
    ]
    p = model.predict(torch.stack(pairs)).tolist()
    return {c.pair_id: value for c, value in zip(candidates, p, strict=True)}


def test_it_is_a_scorer_named_xdg(model):
    scorer = XDGScorer(model=model, resolution=R)
    assert isinstance(scorer, Scorer) and scorer.name == "xdg"


def test_every_candidate_gets_its_own_p_match_keyed_by_pair_id(model, images):
    scores = XDGScorer(model=model, resolution=R, batch_size=2, dtype="fp32").score(inputs(images))
    assert scores.unscored == {}
    expected = expected_p(model, images, CANDIDATES)
    assert scores.p_match.keys() == expected.keys()
    assert all(scores.p_match[k] == pytest.approx(p, abs=1e-5) for k, p in expected.items())
    assert len({round(p, 3) for p in expected.values()}) == 3  # a shifted score would show


def test_scores_do_not_depend_on_the_batch_size(model, images):
    one = XDGScorer(model=model, resolution=R, batch_size=1, dtype="fp32")
    three = XDGScorer(model=model, resolution=R, batch_size=3, dtype="fp32")
    one, three = one.score(inputs(images)).p_match, three.score(inputs(images)).p_match
    assert one.keys() == three.keys()
    assert all(one[k] == pytest.approx(three[k], abs=1e-5) for k in one)


def test_each_image_is_decoded_once_per_run(model, images, monkeypatch):
    decoded = []

    def counting_load_image(path, resolution):
        decoded.append(path.name)
        return load_image(path, resolution)

    monkeypatch.setattr(xdg_scorer, "load_image", counting_load_image)
    XDGScorer(model=model, resolution=R, batch_size=1).score(inputs(images))
    assert sorted(decoded) == ["a.png", "b.jpg", "c.png"]


def test_a_missing_image_is_an_error_naming_the_file(model, images):
    (images / "b.jpg").unlink()
    with pytest.raises(ImageError, match="b.jpg"):
        XDGScorer(model=model, resolution=R).score(inputs(images))


def test_skip_unreadable_leaves_those_pairs_unscored_with_the_reason(model, images):
    (images / "b.jpg").write_bytes(b"not an image")
    scores = XDGScorer(model=model, resolution=R, skip_unreadable=True).score(inputs(images))
    bad = {pair(1, 2).pair_id, pair(2, 3).pair_id}
    assert set(scores.unscored) == bad
    assert all("b.jpg" in reason for reason in scores.unscored.values())
    assert set(scores.p_match) == {pair(1, 3).pair_id}


def test_without_the_image_folder_it_asks_for_images(model, images):
    no_folder = ScoringInputs(CANDIDATES, images.parent / "database.db", None)
    with pytest.raises(ImageError, match="--images"):
        XDGScorer(model=model, resolution=R).score(no_folder)


@pytest.mark.parametrize("resolution", [100, 0])
def test_a_resolution_off_the_patch_grid_is_a_usage_error(model, resolution):
    with pytest.raises(XdgFilterError, match="multiple of 14") as err:
        XDGScorer(model=model, resolution=resolution)
    assert err.value.code == ExitCode.USAGE


def test_an_unknown_device_is_a_usage_error(tmp_path):
    with pytest.raises(XdgFilterError, match="use auto, cpu, cuda") as err:
        XDGScorer(weights=tmp_path / "xdg.pth", device="gpu0")
    assert err.value.code == ExitCode.USAGE


def test_weights_given_as_a_path_are_loaded_and_used(model, images, tmp_path):
    path = tmp_path / "xdg.pth"
    torch.save({"dec": model.state_dict()}, path)
    scorer = XDGScorer.from_options(
        ScorerOptions(weights=path, device="cpu", resolution=R, dtype="fp32"), required=True
    )
    scores = scorer.score(inputs(images, CANDIDATES[:1]))
    assert str(path) in scorer.note
    expected = expected_p(model, images, CANDIDATES[:1])
    assert scores.p_match == pytest.approx(expected, abs=1e-5)


def test_auto_without_weights_says_how_to_get_them(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("XDG_FILTER_WEIGHTS", raising=False)
    with pytest.raises(WeightsError, match="--scorer auto") as err:
        XDGScorer.from_options(ScorerOptions(), required=False)
    assert "huggingface.co" in str(err.value)
    with pytest.raises(WeightsError, match="no XDG weights found"):
        XDGScorer.from_options(ScorerOptions(), required=True)


def test_auto_with_a_misnamed_weights_file_reports_that_file(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_FILTER_WEIGHTS", str(tmp_path / "typo.pth"))
    with pytest.raises(WeightsError, match="XDG_FILTER_WEIGHTS=.*typo.pth: file not found"):
        XDGScorer.from_options(ScorerOptions(), required=False)
