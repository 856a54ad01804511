"""Suite-wide fixtures and rules (the helpers themselves are in ``tests/support/``).

Tests that need the real material in ``../shared`` (meshes, audio, golden vectors) use the
``shared_file`` fixture, which skips with a clear reason when it is absent; every test that uses it
(directly or through another fixture) is marked ``shared`` automatically. The core suite must pass
without ../shared, on fixtures the project generates itself. Under CI (``CI`` set) a missing
../shared is an error, so that CI never goes green with the golden tests skipped.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from scantalk.geometry.mesh import Mesh
from tests.support.meshes import icosphere
from tests.support.shared import REPO_ROOT, SHARED, shared_available, shared_path

# Operator tests must not share a cache with the user's real cache.
os.environ.setdefault("SCANTALK_CACHE_DIR", str(REPO_ROOT / ".pytest_cache" / "scantalk-operators"))


def pytest_configure(config: pytest.Config) -> None:
    if os.environ.get("CI") and not shared_available() and not os.environ.get("SCANTALK_ALLOW_NO_SHARED"):
        raise pytest.UsageError(
            f"CI is set but the shared test material is missing ({SHARED}): the tests marked 'shared' "
            "(golden vectors of the published model, real meshes and audio) would all be skipped and the run "
            "would look green without them. Provide ../shared (or SCANTALK_SHARED=/path), or set "
            "SCANTALK_ALLOW_NO_SHARED=1 to run the core suite alone on purpose."
        )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark ``shared`` every test that uses the ``shared_file`` fixture, directly or through a fixture."""
    for item in items:
        if "shared_file" in getattr(item, "fixturenames", ()) and item.get_closest_marker("shared") is None:
            item.add_marker(pytest.mark.shared)


@pytest.fixture(scope="session")
def shared_file():
    """``shared_file('data/meshes/flame/FLAME_sample.ply')`` -> Path, or skip."""
    return shared_path


@pytest.fixture
def sphere() -> tuple[np.ndarray, np.ndarray]:
    """A 642-vertex closed sphere of radius 0.1 m."""
    return icosphere(3, 0.1)


@pytest.fixture(scope="module")
def tiny_model_dir(tmp_path_factory) -> Path:
    """A small random-initialised ScanTalk (log-mel audio, width 8) saved in our format."""
    import torch

    from scantalk.nn.audio import AudioEncoderConfig
    from scantalk.nn.checkpoint import save_checkpoint
    from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig

    torch.manual_seed(0)
    cfg = ScanTalkConfig(
        latent=8, width=8, n_block=2, mlp_hidden=(8, 8), k_eig=16, temporal_layers=1,
        audio=AudioEncoderConfig(kind="mel", mel_dim=16),
    )
    model = ScanTalk(cfg)
    with torch.no_grad():  # the reference zero-initialises the last layer: give it some motion
        model.decoder.last_lin.weight.normal_(0, 1e-2)
    return save_checkpoint(model, tmp_path_factory.mktemp("model") / "tiny")


@pytest.fixture(scope="module")
def face() -> Mesh:
    """A procedural head (about 600 vertices) in the model frame."""
    from scantalk.data.synthetic.head import procedural_head

    return procedural_head(seed=3, resolution=600)
