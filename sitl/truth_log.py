"""The SITL's ground-truth log (`dualtrack sitl --log DIR`): what really happened, so that the metrics of
a flight come from the simulator and not from what the flight process believed.

DIR/truth.csv   one row per simulation step: time, true position, velocity, attitude, clearance to the
                nearest obstacle, armed, mode, landed state, crashed
DIR/events.jsonl  one JSON object per event (mode changes, failsafes, crash, arming)
DIR/meta.json   the mission file, the vehicle model, the faults, the seed, the home position
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl.vehicle import VehicleState

COLUMNS = (
    "t_s",
    "n_m",
    "e_m",
    "d_m",
    "vn_mps",
    "ve_mps",
    "vd_mps",
    "qw",
    "qx",
    "qy",
    "qz",
    "clearance_m",
    "armed",
    "mode",
    "landed",
    "crashed",
)


class TruthLog:
    def __init__(self, folder: str | Path, meta: dict):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "meta.json").write_text(json.dumps(meta, indent=2, default=str), encoding="utf-8")
        self._rows = open(self.folder / "truth.csv", "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._csv = csv.writer(self._rows)
        self._csv.writerow(COLUMNS)
        self._events = open(self.folder / "events.jsonl", "w", encoding="utf-8")  # noqa: SIM115

    def row(self, state: VehicleState, clearance_m: float, armed: bool, mode: str, landed: int, crashed: bool) -> None:
        p, v, q = state.position_ned, state.velocity_ned, state.quaternion_wxyz
        self._csv.writerow(
            [
                f"{state.t_s:.4f}",
                *(f"{x:.4f}" for x in p),
                *(f"{x:.4f}" for x in v),
                *(f"{x:.6f}" for x in q),
                f"{clearance_m:.4f}",
                int(armed),
                mode,
                landed,
                int(crashed),
            ]
        )

    def event(self, t_s: float, kind: str, text: str) -> None:
        self._events.write(json.dumps({"t_s": round(t_s, 4), "kind": kind, "text": text}) + "\n")
        self._events.flush()

    def close(self) -> None:
        self._rows.close()
        self._events.close()


@dataclass(frozen=True)
class Truth:
    """A ground-truth log read back: arrays by column, and the events."""

    t_s: np.ndarray
    position_ned: np.ndarray  # (K, 3)
    velocity_ned: np.ndarray  # (K, 3)
    clearance_m: np.ndarray
    armed: np.ndarray
    mode: np.ndarray
    crashed: bool
    events: list[dict]
    meta: dict


def read_truth(folder: str | Path) -> Truth:
    folder = Path(folder)
    with open(folder / "truth.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    col = lambda name: np.array([float(r[name]) for r in rows])  # noqa: E731
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text(encoding="utf-8").splitlines() if line]
    return Truth(
        t_s=col("t_s"),
        position_ned=np.stack([col("n_m"), col("e_m"), col("d_m")], axis=1) if rows else np.zeros((0, 3)),
        velocity_ned=np.stack([col("vn_mps"), col("ve_mps"), col("vd_mps")], axis=1) if rows else np.zeros((0, 3)),
        clearance_m=col("clearance_m"),
        armed=col("armed").astype(bool),
        mode=np.array([r["mode"] for r in rows]),
        crashed=any(e["kind"] == "crash" for e in events),
        events=events,
        meta=json.loads((folder / "meta.json").read_text(encoding="utf-8")),
    )
