"""Checkpoints: accepted layouts, strict loading, refused files, resolution, description."""

from __future__ import annotations

import argparse
import builtins
import hashlib
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from helpers.random_models import randomise_

from xdg_filter.cli_extras import weights_command
from xdg_filter.errors import ExitCode, WeightsError
from xdg_filter.model.da3 import DA3Backbone
from xdg_filter.model.weights import read_checkpoint
from xdg_filter.model.xdg import XDGClassifier, XDGConfig
from xdg_filter.weights import (
    HF_REPO_ID,
    WEIGHTS_ENV,
    default_cache_path,
    describe_weights,
    download_weights,
    find_weights,
    resolve_weights,
)


@pytest.fixture(scope="module")
def state_dict(small_xdg) -> dict[str, torch.Tensor]:
    return small_xdg.state_dict()


def assert_same_weights(model: XDGClassifier, state_dict) -> None:
    loaded = model.state_dict()
    assert loaded.keys() == state_dict.keys()
    assert all(torch.equal(loaded[k], v) for k, v in state_dict.items())


@pytest.mark.parametrize("layout", ["raw", "dec", "state_dict", "model"])
def test_a_checkpoint_round_trips_through_each_layout(tmp_path, state_dict, layout):
    path = tmp_path / "xdg.pth"
    torch.save(state_dict if layout == "raw" else {layout: state_dict, "epoch": 3}, path)
    model = XDGClassifier.from_checkpoint(path, device="cpu")
    assert not model.training and model.config.backbone == "small"
    assert_same_weights(model, state_dict)


@pytest.mark.parametrize("prefix", ["module.", "model.", "model.module."])
def test_ddp_and_lightning_key_prefixes_are_stripped(tmp_path, state_dict, prefix):
    path = tmp_path / "xdg.ckpt"
    prefixed = {prefix + k: v for k, v in state_dict.items()}
    hparams = argparse.Namespace(lr=1e-4)  # Lightning pickles these; safe to allow
    torch.save({"state_dict": prefixed, "hyper_parameters": hparams}, path)
    assert_same_weights(XDGClassifier.from_checkpoint(path, device="cpu"), state_dict)


def test_a_safetensors_checkpoint_loads(tmp_path, state_dict):
    safetensors = pytest.importorskip("safetensors.torch")
    path = tmp_path / "xdg.safetensors"
    safetensors.save_file({k: v.contiguous() for k, v in state_dict.items()}, str(path))
    assert_same_weights(XDGClassifier.from_checkpoint(path, device="cpu"), state_dict)


def test_missing_and_unexpected_keys_are_listed(tmp_path, state_dict):
    broken = dict(state_dict)
    del broken["classifier.proj.4.weight"]
    broken["classifier.extra.weight"] = torch.zeros(2)
    torch.save(broken, tmp_path / "xdg.pth")
    with pytest.raises(WeightsError) as err:
        XDGClassifier.from_checkpoint(tmp_path / "xdg.pth")
    message = str(err.value)
    assert "missing keys (1): classifier.proj.4.weight" in message
    assert "unexpected keys (1): classifier.extra.weight" in message


def test_mismatched_shapes_are_listed(tmp_path, state_dict):
    broken = dict(state_dict)
    broken["raw_agg_mlp.2.bias"] = torch.zeros(5)
    torch.save(broken, tmp_path / "xdg.pth")
    with pytest.raises(WeightsError, match=r"raw_agg_mlp\.2\.bias: checkpoint \(5,\)"):
        XDGClassifier.from_checkpoint(tmp_path / "xdg.pth")


def test_a_checkpoint_for_another_backbone_size_does_not_load(tmp_path, state_dict):
    torch.save(state_dict, tmp_path / "xdg.pth")
    with pytest.raises(WeightsError, match="shape mismatches"):
        XDGClassifier.from_checkpoint(tmp_path / "xdg.pth", config=XDGConfig(backbone="base"))


def test_a_truncated_file_is_reported_as_corrupted(tmp_path, state_dict):
    path = tmp_path / "xdg.pth"
    torch.save({"dec": {k: state_dict[k] for k in list(state_dict)[:5]}}, path)
    path.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(WeightsError, match="corrupted or truncated"):
        read_checkpoint(path)


def test_a_file_that_is_not_a_checkpoint_is_refused(tmp_path):
    path = tmp_path / "xdg.pth"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(WeightsError, match="cannot read"):
        read_checkpoint(path)
    # A line of text: torch's weights-only unpickler raised KeyError on it (a traceback).
    path.write_text("junk\n")
    with pytest.raises(WeightsError, match="not a valid checkpoint"):
        read_checkpoint(path)


class _WritesAFileWhenUnpickled:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (builtins.open, (self.marker, "w"))


@pytest.mark.parametrize("zipfile", [True, False])
def test_a_checkpoint_that_runs_code_on_load_is_refused(tmp_path, state_dict, zipfile):
    marker = tmp_path / "code_ran"
    path = tmp_path / "xdg.pth"
    payload = {"dec": {"raw_agg_mlp.0.bias": torch.zeros(1)}}
    payload["hook"] = _WritesAFileWhenUnpickled(marker)
    torch.save(payload, path, _use_new_zipfile_serialization=zipfile)
    with pytest.raises(WeightsError, match="refusing to load"):
        XDGClassifier.from_checkpoint(path)
    assert not marker.exists()


def test_a_missing_file_is_a_weights_error(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        read_checkpoint(tmp_path / "nope.pth")


UNREADABLE = Path("/proc/self/mem")  # a file whose every read fails with EIO


@pytest.mark.skipif(not UNREADABLE.is_file(), reason="needs Linux /proc")
def test_a_file_that_cannot_be_read_is_a_weights_error():
    with pytest.raises(WeightsError, match="cannot read /proc/self/mem: Input/output error"):
        read_checkpoint(UNREADABLE)


@pytest.mark.parametrize("layout", ["only", "extra", "dec"])
def test_a_state_dict_with_keys_that_are_not_strings_is_refused(tmp_path, state_dict, layout):
    path = tmp_path / "xdg.pth"
    odd = {1: torch.zeros(2)} if layout == "only" else {**state_dict, 2: torch.zeros(2)}
    torch.save({"dec": odd} if layout == "dec" else odd, path)
    with pytest.raises(WeightsError, match="keys that are not strings: [12]"):
        XDGClassifier.from_checkpoint(path)


# --- the official DA3 hub checkpoint as the backbone of a fresh model --------------------------


def da3_hub_checkpoint(tmp_path, seed=4):
    torch.manual_seed(seed)
    vit = randomise_(DA3Backbone("small"), seed).eval()
    hub = {f"model.backbone.pretrained.{k}": v for k, v in vit.state_dict().items()}
    hub["model.head.scratch.output_conv.weight"] = torch.zeros(3)  # ignored: not backbone
    hub["model.cam_dec.fc.weight"] = torch.zeros(3)
    path = tmp_path / "model.pth"
    torch.save(hub, path)
    return vit, path


def test_a_da3_hub_checkpoint_becomes_the_backbone_of_a_fresh_model(tmp_path):
    vit, path = da3_hub_checkpoint(tmp_path)
    model = XDGClassifier.from_da3_checkpoint(path)
    assert model.config.backbone == "small"
    qkv = model.da3.blocks[0].attn.qkv
    assert torch.equal(qkv.linear.weight, vit.blocks[0].attn.qkv.weight)
    assert not qkv.lora_b.weight.any()  # zero-initialised: the adapters start as the identity
    x = torch.rand(1, 2, 3, 56, 56)
    with torch.inference_mode():
        for ours, official in zip(model.eval().da3(x), vit(x), strict=True):
            torch.testing.assert_close(ours, official, rtol=0, atol=0)


def test_a_da3_hub_checkpoint_missing_a_backbone_key_is_listed(tmp_path):
    _, path = da3_hub_checkpoint(tmp_path)
    hub = torch.load(path, weights_only=True)
    del hub["model.backbone.pretrained.blocks.3.mlp.fc2.weight"]
    torch.save(hub, path)
    with pytest.raises(WeightsError, match=r"missing keys \(1\): blocks\.3\.mlp\.fc2\.linear"):
        XDGClassifier.from_da3_checkpoint(path)


def test_a_da3_hub_checkpoint_is_not_taken_for_an_xdg_checkpoint(tmp_path):
    _, path = da3_hub_checkpoint(tmp_path)
    with pytest.raises(WeightsError, match="from_da3_checkpoint"):
        XDGClassifier.from_checkpoint(path)


# --- resolution: --weights > $XDG_FILTER_WEIGHTS > user cache ----------------------------------


@pytest.fixture
def home(tmp_path, monkeypatch):
    """An empty user cache and no XDG_FILTER_WEIGHTS."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv(WEIGHTS_ENV, raising=False)
    return tmp_path


def touch(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x")
    return path


def test_the_flag_wins_over_the_variable_and_the_cache(home, monkeypatch):
    flag, env = touch(home / "flag.pth"), touch(home / "env.pth")
    touch(default_cache_path())
    monkeypatch.setenv(WEIGHTS_ENV, str(env))
    assert find_weights(flag).path == flag and find_weights(flag).source == "--weights"
    assert find_weights().path == env and find_weights().source == WEIGHTS_ENV
    monkeypatch.delenv(WEIGHTS_ENV)
    assert find_weights().path == default_cache_path() == home / "cache/xdg-filter/xdg.pth"


def test_a_named_file_that_does_not_exist_is_an_error_not_a_fallback(home, monkeypatch):
    touch(default_cache_path())
    with pytest.raises(WeightsError, match="--weights .*not found"):
        find_weights(home / "typo.pth")
    monkeypatch.setenv(WEIGHTS_ENV, str(home / "typo.pth"))
    with pytest.raises(WeightsError, match=f"{WEIGHTS_ENV}=.*not found"):
        find_weights()


def test_no_weights_anywhere_says_how_to_get_them(home):
    assert find_weights() is None
    with pytest.raises(WeightsError) as err:
        resolve_weights()
    message = str(err.value)
    assert str(default_cache_path()) in message
    assert f"https://huggingface.co/{HF_REPO_ID}/resolve/" in message
    assert "--weights PATH" in message and WEIGHTS_ENV in message


def test_describe_lists_where_it_looks_and_how_to_get_the_file(home):
    text = describe_weights()
    assert "--weights PATH" in text and WEIGHTS_ENV in text and str(default_cache_path()) in text
    assert "found: nothing" in text and "huggingface.co" in text


def test_describe_reports_parameters_and_fingerprint_of_what_it_found(home, state_dict):
    path = default_cache_path()
    path.parent.mkdir(parents=True)
    torch.save(state_dict, path)
    text = describe_weights()
    parameters = sum(v.numel() for v in state_dict.values())
    assert f"found: {path} (from user cache)" in text
    assert f"{parameters:,} parameters" in text and "DA3-small" in text
    assert f"sha256 {hashlib.sha256(path.read_bytes()).hexdigest()[:16]}" in text
    assert "loads strictly: yes" in text


def test_describe_reports_a_cached_file_that_does_not_load(home):
    touch(default_cache_path())
    assert "not loadable: cannot read" in describe_weights()


def test_describe_refuses_a_named_file_that_does_not_load(home, monkeypatch):
    bad = touch(home / "bad.pth")
    with pytest.raises(WeightsError, match="cannot read"):
        describe_weights(bad)
    monkeypatch.setenv(WEIGHTS_ENV, str(bad))
    with pytest.raises(WeightsError, match="cannot read"):
        describe_weights()


def assert_weights_command_fails(weights: str, message: str) -> None:
    run = CliRunner().invoke(weights_command, ["--weights", weights])
    assert run.exit_code == ExitCode.WEIGHTS, run.output
    assert message in run.stderr and "Traceback" not in run.stderr


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "named.pth: file not found"),
        ({1: torch.zeros(2)}, "keys that are not strings"),
        (torch.zeros(2), "no state dict found"),
    ],
)
def test_weights_command_exits_11_when_the_named_file_does_not_load(home, content, message):
    if content is not None:
        torch.save(content, home / "named.pth")
    assert_weights_command_fails(str(home / "named.pth"), message)


def test_weights_command_exits_11_for_an_empty_name(home):
    assert_weights_command_fails("", "--weights .: file not found")


@pytest.mark.skipif(not UNREADABLE.is_file(), reason="needs Linux /proc")
def test_weights_command_exits_11_for_a_file_that_cannot_be_read(home):
    assert_weights_command_fails(str(UNREADABLE), "cannot read /proc/self/mem")


def test_weights_command_reports_and_exits_0_when_nothing_is_named_or_found(home):
    run = CliRunner().invoke(weights_command, [])
    assert run.exit_code == 0 and "found: nothing" in run.stdout


def test_download_without_network_or_hub_package_says_what_to_do(home, monkeypatch):
    try:
        import huggingface_hub.constants
    except ImportError:
        pass
    else:  # installed: make sure no network is tried
        monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
        monkeypatch.setenv("HF_HUB_OFFLINE", "1")
        monkeypatch.setenv("HF_HOME", str(home / "hf"))
    with pytest.raises(WeightsError) as err:
        download_weights()
    assert "huggingface.co" in str(err.value) and str(default_cache_path()) in str(err.value)
    assert not default_cache_path().exists()
