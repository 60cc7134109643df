"""Every policy file in policies/models loads against the current code (layout, version, sizes) and
has its model card: a change to the observation that forgets to retrain fails here, not in flight. The
candidates kept in policies/candidates (trained, measured, not shipped) load too, and each was exported
from a clean commit, as its card says."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest

from policies.observations import ObservationConfig
from policies.runtime import PolicyModel

MODELS = sorted((Path(__file__).resolve().parents[1] / "policies" / "models").glob("*.onnx"))
CANDIDATES = sorted((Path(__file__).resolve().parents[1] / "policies" / "candidates").rglob("*.onnx"))


def test_models_are_shipped():
    assert MODELS, "no policy file in policies/models"


@pytest.mark.parametrize("path", MODELS, ids=lambda p: p.stem)
def test_shipped_model_loads_and_acts(path):
    config = ObservationConfig()
    model = PolicyModel.load(path, path.stem, config)
    assert model.info.obs_version == config.version and model.obs_dim == config.obs_dim(path.stem)
    action = model.act(np.zeros(model.obs_dim, np.float32))
    assert action.shape == (3,) and np.all(np.abs(action) <= 1.0)
    card = path.with_suffix(".md")
    assert card.is_file() and "Evaluation" in card.read_text()


@pytest.mark.parametrize("path", CANDIDATES, ids=lambda p: "/".join(p.parts[-3:-1]))
def test_a_kept_candidate_loads_and_was_exported_from_a_clean_commit(path):
    config = ObservationConfig()
    model = PolicyModel.load(path, path.stem, config)
    assert model.info.obs_version == config.version and model.obs_dim == config.obs_dim(path.stem)
    metadata = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert metadata["dualtrack.git_dirty"] == "false" and len(metadata["dualtrack.git_commit"]) == 40
    card = path.with_suffix(".md").read_text()
    assert "Evaluation" in card and "with uncommitted changes" not in card and "not shipped" in card
