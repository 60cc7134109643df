"""`dualtrack show` writes a picture of every shipped mission."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest

from flight.cli.main import main
from flight.mission import load_mission
from sitl.harness.plot import FlownPath, plot_mission
from tests.conftest import SHIPPED_MISSIONS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("path", SHIPPED_MISSIONS, ids=lambda p: p.stem)
def test_show_writes_a_png_for_every_shipped_mission(path, tmp_path, capsys):
    out = tmp_path / "views" / f"{path.stem}.png"
    assert main(["show", str(path), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 400 and image.shape[1] > 1000
    assert np.std(image[..., :3]) > 0.05  # something was drawn
    printed = capsys.readouterr().out
    assert path.stem in printed and str(out) in printed


def test_show_refuses_a_non_png_output(tmp_path, capsys):
    assert main(["show", str(SHIPPED_MISSIONS[0]), "--out", str(tmp_path / "x.jpg")]) == 2
    assert ".png" in capsys.readouterr().err


def test_flown_path_coloured_by_policy(tmp_path):
    mission = load_mission(SHIPPED_MISSIONS[0])
    t = np.linspace(0, 1, 50)[:, None]
    path = mission.start_ned + t * (mission.goal_ned - mission.start_ned) + [0.0, 0.0, -0.0]
    policy = ["trt"] * 20 + ["cva"] * 10 + ["trt"] * 20
    out = plot_mission(mission, tmp_path / "flown.png", paths=[FlownPath("dual", path, policy)])
    assert out.read_bytes()[:8] == PNG_MAGIC
