"""The demo scene, rendered and matched once per test session (about 30-60 s on 2 cores)."""

from __future__ import annotations

import pytest

from xdg_filter.demo.build import DemoScene, build_demo


@pytest.fixture(scope="session")
def demo_scene(tmp_path_factory) -> DemoScene:
    return build_demo(tmp_path_factory.mktemp("demo") / "scene")
